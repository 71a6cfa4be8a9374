"""`decompgrind run sequencer`: the DecompGrind loop as a service.

A thin loop around ``episode.Episode``: its ports are Zenoh queries
(hw/reset, vision/observe, gcsp/plan, ctl/move, ctl/segment) and the cloud
that vision publishes on vision/cloud. ``seq/run`` runs one whole episode
and answers with its result; progress goes out on ``seq/status`` and the
episode's start and end on ``seq/episode`` (the recorder splits files there).
One episode at a time: a second request while one runs gets an error reply.
"""
from __future__ import annotations

import logging
import math
import threading
from dataclasses import fields
from typing import Any

import numpy as np

from decompgrind.shared import geometry, shape
from decompgrind.shared import workpiece as workpiece_mod
from decompgrind.shared.runtime import Node, QueryFailed, ReplyError

from . import methods
from .episode import (Episode, EpisodeAborted, EpisodeConfig, MoveOutcome, Observation, Plan, SegmentOutcome,
                      leading_face)

log = logging.getLogger("decompgrind.sequencer")

# RunRequest.options -> EpisodeConfig fields a caller may set (name -> type)
OPTIONS: dict[str, type] = {
    "target_error": float, "speed_mm_s": float, "hybrid_duration_s": float, "hybrid_force_n": float,
    "max_updates": int, "max_time_s": float, "segment_timeout_s": float, "planning_time_s": float,
    "ft_limit_n": float, "termination_fraction": float, "random_depth_mm": float,
}


class Target:
    """What the sequencer knows of a workpiece: its target as a cloud (for
    the shape error and the planner), its faces as cutting surfaces, and the
    initial leading face along the first face's normal."""

    def __init__(self, name: str, spacing_mm: float):
        self.wp = workpiece_mod.load(name)
        self.cloud = np.ascontiguousarray(self.wp.target_surface(spacing_mm), dtype=np.float64)
        self.planes_nd = np.asarray(self.wp.target_planes, dtype=np.float64).reshape(-1, 4)
        self.faces = np.array([geometry.plane_from_nd(row) for row in self.planes_nd]).reshape(-1, 3)
        initial = self.wp.initial_surface(spacing_mm)
        self.lead_mm = leading_face(initial, self.faces[0]) if len(self.faces) else None

    def error(self, cloud: np.ndarray) -> float:
        return shape.chamfer(cloud, self.cloud)


def build_config(req: dict, settings: dict, lockstep: bool, target: Target) -> EpisodeConfig:
    """A RunRequest and the sequencer's settings -> the episode's config;
    ValueError names what is wrong."""
    method = methods.get(req["method"])
    s = settings
    hybrid_force = s["hybrid_force_n"] if s["hybrid_force_n"] > 0 else None
    cfg = EpisodeConfig(
        workpiece=req["workpiece"], method=method, seed=int(req["seed"]),
        episode_id=f"{target.wp.name}.{method.name}.s{int(req['seed'])}",
        protocol=req.get("protocol") or "loop", lockstep=lockstep,
        planning_time_s=s["planning_time_s"], horizon=s["horizon"], observe_every=s["observe_every"],
        termination_fraction=s["termination_fraction"], max_updates=s["max_updates"], max_time_s=s["max_time_s"],
        segment_timeout_s=s["segment_timeout_s"], hybrid_duration_s=s["hybrid_duration_s"],
        hybrid_force_n=hybrid_force, random_theta_max=math.radians(s["random_theta_max_deg"]),
        random_psi_max=math.radians(s["random_psi_max_deg"]), random_depth_mm=s["random_depth_mm"],
        floor_mm=s["floor_mm"], faces=target.faces, lead_mm=target.lead_mm)
    known = {f.name for f in fields(EpisodeConfig)}
    for name, value in (req.get("options") or {}).items():
        if name == "replay":
            cfg.replay = parse_replay(value)
            continue
        if name == "faces":
            cfg.faces = parse_planes(value)
            continue
        if name not in OPTIONS or name not in known:
            raise ValueError(f"options.{name}: unknown (known: faces, replay, {', '.join(sorted(OPTIONS))})")
        kind = OPTIONS[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"options.{name}: expected a finite number, got {value!r}")
        if kind is int and value != int(value):
            raise ValueError(f"options.{name}: expected an integer, got {value!r}")
        if value < 0:
            raise ValueError(f"options.{name}: must not be negative ({value!r})")
        setattr(cfg, name, kind(value))
    cfg.check()
    return cfg


def parse_planes(value: Any) -> np.ndarray:
    """Faces to grind in this order: [[theta, psi, x], ...]."""
    if not isinstance(value, (list, tuple)) or not value or len(value) > 256:
        raise ValueError("options.faces: expected a non-empty list of [theta, psi, x]")
    for i, row in enumerate(value):
        if (not isinstance(row, (list, tuple)) or len(row) != 3
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in row)):
            raise ValueError(f"options.faces[{i}]: expected 3 finite numbers [theta, psi, x]")
    return np.array(value, dtype=float)


def parse_replay(value: Any) -> list[tuple[list[float], float]]:
    """A demonstration to replay: [[theta, psi, x, duration_s], ...]."""
    if not isinstance(value, (list, tuple)) or not value or len(value) > 256:
        raise ValueError("options.replay: expected a non-empty list of [theta, psi, x, duration_s]")
    out = []
    for i, row in enumerate(value):
        if (not isinstance(row, (list, tuple)) or len(row) != 4
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in row)):
            raise ValueError(f"options.replay[{i}]: expected 4 finite numbers [theta, psi, x, duration_s]")
        if not 0 < row[3] <= 1e4:
            raise ValueError(f"options.replay[{i}]: duration {row[3]} s outside (0, 10000]")
        out.append(([float(v) for v in row[:3]], float(row[3])))
    return out


class BusPorts:
    """The episode's ports over Zenoh. The cell clock is the latest time any
    reply or controller event reported (the sequencer has no clock of its own)."""

    def __init__(self, node: Node, settings: dict, target: Target):
        self.node, self.s, self.target = node, settings, target
        self._t = 0.0
        self._just_reset = False
        self._clouds: dict[str, np.ndarray] = {}
        self._cloud_ready = threading.Condition()
        self.status_pub = node.publisher("seq/status")
        self.episode_pub = node.publisher("seq/episode")

    # fed by the service's subscriptions
    def on_cloud(self, msg: dict) -> None:
        with self._cloud_ready:
            self._clouds[msg["id"]] = np.array(msg["points"], dtype=np.float64)
            while len(self._clouds) > 4:
                self._clouds.pop(next(iter(self._clouds)))
            self._cloud_ready.notify_all()

    def on_event(self, msg: dict) -> None:
        self._advance(msg["t"])

    def _advance(self, t: float) -> None:
        if t > self._t:
            self._t = float(t)

    def _query(self, rel: str, request: dict, timeout: float) -> dict:
        try:
            return self.node.query(rel, request, timeout=timeout)
        except QueryFailed as exc:
            raise EpisodeAborted(str(exc)) from None

    # -- the ports
    def reset(self, workpiece: str, seed: int) -> float:
        reply = self._query("hw/reset", {"workpiece": workpiece, "seed": int(seed)}, self.s["query_timeout_s"])
        if not reply["ok"]:
            raise EpisodeAborted(f"hw/reset refused {workpiece}")
        self._t = float(reply["t"])      # a reset may move the cell clock back
        self._just_reset = True
        self._workpiece = workpiece      # vision crops to it and registers the views to its model
        # vision carries what it learns of the poses within one episode only, so that a run stays a function of its seed
        self._episode_key = f"{workpiece}/s{int(seed)}/{getattr(self, '_episode_key_n', 0) + 1}"
        self._episode_key_n = getattr(self, "_episode_key_n", 0) + 1
        return self._t

    def observe(self) -> Observation:
        req = {"views": int(self.s["observe_views"])} if self.s["observe_views"] > 0 else {}
        if getattr(self, "_workpiece", None):
            req["workpiece"] = self._workpiece
            req["episode"] = self._episode_key
        try:
            reply = self._query("vision/observe", req, self.s["query_timeout_s"])
        except EpisodeAborted as exc:
            if not (self._just_reset and "failed: fault" in str(exc)):
                raise
            # the same race as in approach(), met by vision's first viewpoint move
            log.warning("first observation after the reset failed (%s); asking again", exc)
            reply = self._query("vision/observe", req, self.s["query_timeout_s"])
        self._just_reset = False
        cloud_id = reply["id"]
        with self._cloud_ready:
            if not self._cloud_ready.wait_for(lambda: cloud_id in self._clouds, timeout=self.s["cloud_wait_s"]):
                raise EpisodeAborted(f"vision/cloud {cloud_id} did not arrive within {self.s['cloud_wait_s']} s")
            cloud = self._clouds.pop(cloud_id)
        if len(cloud) == 0:
            raise EpisodeAborted(f"vision/cloud {cloud_id} is empty")
        self._advance(reply["t"])
        return Observation(cloud=cloud, t=self._t, id=cloud_id)

    def plan(self, cloud: np.ndarray, horizon: int, seed: int, overcut_ok: bool = False) -> Plan:
        req = {"cloud": np.ascontiguousarray(cloud, dtype=np.float32),
               "target": np.ascontiguousarray(self.target.cloud, dtype=np.float32),
               "horizon": int(horizon), "seed": int(seed)}
        if overcut_ok:
            req["overcut_ok"] = True
        if len(self.target.planes_nd):
            req["target_planes"] = self.target.planes_nd
        reply = self._query("gcsp/plan", req, self.s["query_timeout_s"])
        return Plan(planes=np.asarray(reply["planes"], dtype=float), predicted_error=reply["predicted_error"],
                    plan_s=reply["plan_s"], overcut_mm=float(reply.get("overcut_mm", 0.0)))

    def approach(self, plane: np.ndarray, lead_mm: float) -> MoveOutcome:
        pose = geometry.surface_to_pose(plane, lead_mm, self.s["clearance_mm"])
        req = {"pose": [float(v) for v in pose]}
        reply = self._query("ctl/move", req, self.s["query_timeout_s"])
        if not reply["ok"] and reply["reason"] == "fault" and self._just_reset:
            # The controller can take a move before it has seen the reset
            # cell's first state; it then ends that move with "fault" (the cell
            # was reset during a job). Nothing moved: ask once more.
            log.warning("first move after the reset ended with fault; asking again")
            reply = self._query("ctl/move", req, self.s["query_timeout_s"])
        self._just_reset = False
        self._advance(reply["t"])
        return MoveOutcome(ok=reply["ok"], reason=reply["reason"], t=self._t)

    def grind(self, request: dict) -> SegmentOutcome:
        timeout = request["timeout_s"] * self.s["segment_wall_factor"] + 60.0
        reply = self._query("ctl/segment", request, timeout)
        figures = dict(reply["figures"])
        if isinstance(figures.get("t_end"), (int, float)):
            self._advance(figures["t_end"])
        if isinstance(reply.get("t"), (int, float)):
            # the end of the retract: the segment's own time, whenever its ctl/event arrives
            self._advance(reply["t"])
        return SegmentOutcome(id=reply["id"], reason=reply["reason"], ok=reply["ok"], figures=figures)

    def clock(self) -> float:
        return self._t

    def status(self, msg: dict) -> None:
        self.status_pub.put(msg)

    def episode(self, msg: dict) -> None:
        self.episode_pub.put(msg)


class Sequencer:
    def __init__(self, node: Node):
        self.node = node
        self.s = node.cfg
        self.lock = threading.Lock()
        self.alive: dict[str, bool] = {}
        self.current: Episode | None = None
        self.episodes = 0
        self.last: dict | None = None
        self.ports: BusPorts | None = None

    def on_alive(self, service: str):
        def update(alive: bool) -> None:
            self.alive[service] = alive
        return update

    def needed(self, method: methods.Method, protocol: str) -> list[str]:
        out = ["controller"]
        if protocol == "loop":
            out.append("vision")
            if method.planes == "gcsp":
                out.append("gcsp")
        if method.needs_policy:
            out.append("lcfa")
        return out

    def run(self, req: dict) -> dict:
        if not self.lock.acquire(blocking=False):
            raise ReplyError(f"busy: episode {self.current.cfg.episode_id if self.current else '?'} is running")
        try:
            try:
                target = Target(req["workpiece"], self.s["target_spacing_mm"])
                cfg = build_config(req, self.s, self.node.clock == "lockstep", target)
            except (ValueError, workpiece_mod.WorkpieceError) as exc:
                raise ReplyError(str(exc)) from None
            missing = [s for s in self.needed(cfg.method, cfg.protocol) if not self.alive.get(s)]
            if missing:
                raise ReplyError(f"method {cfg.method.name} needs {', '.join(missing)}, which {'is' if len(missing) == 1 else 'are'} not running")
            ports = self.ports
            ports.target = target
            episode = Episode(ports, cfg, target.error)
            self.current = episode
            log.info("episode %s: %s on %s, seed %d", cfg.episode_id, cfg.method.name, target.wp.name, cfg.seed)
            result = episode.run()
            self.episodes += 1
            out = result.to_dict(with_cloud=True)
            out["model"] = req.get("model") or ""
            self.last = {k: out[k] for k in ("id", "ok", "end", "execution_time_s", "final_error")}
            log.info("episode %s ended (%s): %.1f s, error %s", cfg.episode_id, result.end,
                     result.execution_time_s, result.final_error)
            return {"result": out}
        finally:
            self.current = None
            self.lock.release()

    def status(self) -> dict:
        cur = self.current
        return {"episodes": self.episodes, "running": cur.cfg.episode_id if cur else None,
                "phase": cur.phase if cur else "idle", "alive": dict(self.alive), "last": self.last}


def serve(node: Node) -> Sequencer:
    """The sequencer on a node: its ports, subscriptions, watches and seq/run
    (the bus and the in-process engine, services/engine, both call this)."""
    seq = Sequencer(node)
    seq.ports = BusPorts(node, node.cfg, target=None)
    node.subscribe("vision/cloud", seq.ports.on_cloud)
    node.subscribe("ctl/event", seq.ports.on_event)
    for service in node.graph.services["sequencer"].watches:
        node.watch(service, seq.on_alive(service))
    node.serve("seq/run", seq.run)
    node.status_extra = seq.status
    node.announce()
    return seq


def run(node: Node) -> None:
    serve(node)
    node.wait()
