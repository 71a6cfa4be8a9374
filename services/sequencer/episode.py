"""One DecompGrind episode as a plain state machine with injected ports.

    observe -> plan (H planes) -> for each of the first `observe_every` planes:
        approach (Gamma_sur^-1) -> grind the segment -> ... -> observe -> ...

The ports (``Ports``) are the only way out: the service binds them to Zenoh
queries, the unit tests to fakes. Nothing here sleeps, reads a clock of its
own or touches the bus, so an episode is a pure function of what the ports
answer.

Rules taken from the paper ("Experiment", "Experimental Results"):

- Observation every two planning steps: plan with H = 2, execute both
  planes, then observe again (``observe_every``).
- Termination of cutting-plane methods: after the shape error has decreased
  once, stop when its change between two consecutive observations (that is,
  over two consecutive planning updates) is below 5 % of the initial error.
  An observation that follows a force-limit stop is a restart, not a
  completed update: it can count as the decrease but cannot end the episode.
- A force-limit stop ends the current pair of planes; the loop restarts from
  observation.
- RQ3 ends instead when the error reaches a target (``target_error``).
- Guards: at most ``max_updates`` observations and ``max_time_s`` of
  execution time.
- Execution time = observation + planning + motion + grinding in the cell's
  clock. In lockstep the cell clock does not move while the planner thinks,
  so planning is charged as the constant ``planning_time_s``; on the wall
  clock it has already passed on the cell clock and is not charged twice.
  Observations made only to evaluate a method that does not observe (BCIL's
  first and last, RQ2's none) are not part of its execution time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol, Sequence

import numpy as np

from decompgrind.shared import geometry

from .methods import Method

# How a segment may end without ending the episode.
NORMAL_ENDS = ("surface_reached", "duration_elapsed", "timeout")
FORCE_LIMIT = "force_limit"
PROTOCOLS = ("loop", "single")
# A plane that removes less than this (mm along its normal) is not ground.
MIN_CUT_MM = 0.05


# --- what the ports answer -------------------------------------------------

@dataclass
class Observation:
    cloud: np.ndarray            # (N, 3) mm in the workpiece frame P
    t: float                     # cell time when the observation ended
    id: str = ""


@dataclass
class Plan:
    planes: np.ndarray           # (H, 3): [theta, psi, x] per planning step
    predicted_error: float = math.nan
    plan_s: float = 0.0          # the planner's own compute time (s)
    overcut_mm: float = 0.0      # how far the part lies below the target (planned on: overcut_ok)


@dataclass
class MoveOutcome:
    ok: bool
    reason: str
    t: float


@dataclass
class SegmentOutcome:
    id: str
    reason: str
    ok: bool
    figures: dict


class Ports(Protocol):
    def reset(self, workpiece: str, seed: int) -> float: ...
    def observe(self) -> Observation: ...
    def plan(self, cloud: np.ndarray, horizon: int, seed: int, overcut_ok: bool = False) -> Plan: ...
    def approach(self, plane: np.ndarray, lead_mm: float) -> MoveOutcome: ...
    def grind(self, request: dict) -> SegmentOutcome: ...
    def clock(self) -> float: ...
    def status(self, msg: dict) -> None: ...
    def episode(self, msg: dict) -> None: ...


# --- configuration -----------------------------------------------------------

@dataclass
class EpisodeConfig:
    workpiece: str
    method: Method
    seed: int = 0
    episode_id: str = ""
    protocol: str = "loop"               # loop | single (RQ2: the target plane once)
    lockstep: bool = True
    planning_time_s: float = 5.5         # charged per plan in lockstep (paper: 5.5 +- 4.3 s)
    horizon: int = 2
    observe_every: int = 2
    termination_fraction: float = 0.05
    target_error: float | None = None    # RQ3: stop when the error is at or below this
    max_updates: int = 10
    max_time_s: float = 3000.0
    segment_timeout_s: float = 120.0
    ft_limit_n: float | None = None
    speed_mm_s: float | None = None      # Demo-Speed
    hybrid_duration_s: float = 10.0      # CSP-Hyb / Rand-Hyb
    hybrid_force_n: float | None = None
    random_theta_max: float = math.radians(80.0)
    random_psi_max: float = math.radians(80.0)
    random_depth_mm: float = 4.0
    floor_mm: float = 0.5                # replay: never grind closer than this to the held base
    faces: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))   # target faces c = [theta, psi, x]
    lead_mm: float | None = None         # single protocol: the initial leading face along the plane
    replay: Sequence[tuple[Sequence[float], float]] = ()  # BCIL: (plane, duration_s) of the demonstration

    def check(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol {self.protocol!r}: expected one of {', '.join(PROTOCOLS)}")
        if not 1 <= self.observe_every <= self.horizon:
            raise ValueError(f"observe_every {self.observe_every} must be between 1 and the horizon {self.horizon}")
        m = self.method
        if m.control == "speed" and not self.speed_mm_s:
            raise ValueError(f"method {m.name}: needs speed_mm_s (the demonstration speed)")
        if self.protocol == "single" and len(self.faces) == 0:
            raise ValueError("protocol single: needs the target plane (faces)")
        if m.planes == "faces" and len(self.faces) == 0:
            raise ValueError(f"method {m.name}: needs the target's faces")
        if m.planes == "replay" and self.protocol == "loop" and not self.replay:
            raise ValueError(f"method {m.name}: needs a demonstration to replay (plane sequence and durations)")


# --- the result ------------------------------------------------------------------

@dataclass
class SegmentRecord:
    id: str
    plane: list[float]
    lead_mm: float
    reason: str
    figures: dict
    t_end: float


@dataclass
class EpisodeResult:
    id: str
    workpiece: str
    method: str
    seed: int
    protocol: str
    ok: bool = False
    end: str = ""                        # why the episode ended
    execution_time_s: float = 0.0
    observation_time_s: float = 0.0
    planning_time_s: float = 0.0
    grinding_time_s: float = 0.0         # sum of the segments' durations
    updates: int = 0                     # observations after the first
    planning_steps: int = 0
    initial_error: float | None = None
    final_error: float | None = None
    curve: list[tuple[float, float]] = field(default_factory=list)   # (execution time, shape error)
    segments: list[SegmentRecord] = field(default_factory=list)
    final_cloud: np.ndarray | None = None
    overcut_mm: float = 0.0              # the deepest cut below the target a plan saw (0: never over-cut)

    @property
    def force_limit_stops(self) -> int:
        return sum(1 for s in self.segments if s.reason == FORCE_LIMIT)

    @property
    def contact_segments(self) -> list[SegmentRecord]:
        """The segments that touched the part (a contact sample at least)."""
        return [s for s in self.segments if int(s.figures.get("contact_samples", 0)) > 0]

    @property
    def in_limit_segment_ratio(self) -> float:
        """The tables' in-limit force ratio: the share of the segments in
        contact that ended without a force-limit stop. A segment that never
        touched the part is in no limit: a policy that does nothing scores 0."""
        touched = self.contact_segments
        stops = sum(1 for s in touched if s.reason == FORCE_LIMIT)
        return 1.0 - stops / len(touched) if touched else 0.0

    @property
    def in_limit_sample_ratio(self) -> float:
        """The share of all contact samples with |F_T| under the limit."""
        num = den = 0.0
        for s in self.contact_segments:
            c = int(s.figures.get("contact_samples", 0))
            num += c * float(s.figures.get("in_limit_ratio", 0.0))
            den += c
        return num / den if den > 0 else 0.0

    @property
    def contact_ratio(self) -> float:
        """The share of the grinding time in contact (F_N over the controller's contact_n)."""
        n = sum(int(s.figures.get("samples", 0)) for s in self.segments)
        c = sum(int(s.figures.get("contact_samples", 0)) for s in self.segments)
        return c / n if n else 0.0

    @property
    def ft_max(self) -> float:
        return max((float(s.figures.get("ft_max", 0.0)) for s in self.segments), default=0.0)

    @classmethod
    def failed(cls, workpiece: str, method: str, seed: int, protocol: str, why: str) -> dict[str, Any]:
        """The result map of a run that gave no episode (its process set
        failed): no segments, and NaN where a time or force was never measured."""
        out = cls(f"{workpiece}.{method}.s{seed}", workpiece, method, seed, protocol, end=f"run failed: {why}",
                  execution_time_s=math.nan).to_dict()
        out["ft_max"] = math.nan
        return out

    def to_dict(self, with_cloud: bool = False) -> dict[str, Any]:
        out = {
            "id": self.id, "workpiece": self.workpiece, "method": self.method, "seed": self.seed,
            "protocol": self.protocol, "ok": self.ok, "end": self.end,
            "execution_time_s": self.execution_time_s, "observation_time_s": self.observation_time_s,
            "planning_time_s": self.planning_time_s, "grinding_time_s": self.grinding_time_s,
            "updates": self.updates, "planning_steps": self.planning_steps,
            "initial_error": self.initial_error, "final_error": self.final_error,
            "curve": [[float(t), float(e)] for t, e in self.curve],
            "segments": [{"id": s.id, "plane": s.plane, "lead_mm": s.lead_mm, "reason": s.reason,
                          "figures": s.figures, "t_end": s.t_end} for s in self.segments],
            "force_limit_stops": self.force_limit_stops,
            "in_limit_segment_ratio": self.in_limit_segment_ratio,
            "in_limit_sample_ratio": self.in_limit_sample_ratio,
            "contact_ratio": self.contact_ratio,
            "segments_in_contact": len(self.contact_segments),
            "ft_max": self.ft_max,
            "overcut_mm": self.overcut_mm,
        }
        if with_cloud and self.final_cloud is not None:
            out["final_cloud"] = np.ascontiguousarray(self.final_cloud, dtype=np.float32)
        return out


# --- pure helpers --------------------------------------------------------------

def should_stop(errors: Sequence[float], completed: Sequence[bool], fraction: float) -> bool:
    """The paper's termination rule for cutting-plane methods.

    ``errors[0]`` is the initial error, ``errors[i]`` the error at the i-th
    observation after it; ``completed[i]`` says whether the planes before
    observation i were all ground (False after a force-limit restart).
    Stop when the error has decreased at least once and the change between
    the last two observations is below ``fraction`` of the initial error,
    the last observation closing a completed update."""
    if len(errors) < 2 or not completed[-1]:
        return False
    decreased = any(b < a for a, b in zip(errors, errors[1:]))
    return decreased and abs(errors[-1] - errors[-2]) < fraction * errors[0]


def leading_face(cloud: np.ndarray, plane: Sequence[float]) -> float:
    """max n.p over the shape: where the shape first touches a belt parallel
    to the plane (mm along the plane's normal)."""
    n = geometry.normal(float(plane[0]), float(plane[1]))
    return float(np.max(np.asarray(cloud, dtype=float) @ n))


def trailing_face(cloud: np.ndarray, plane: Sequence[float]) -> float:
    n = geometry.normal(float(plane[0]), float(plane[1]))
    return float(np.min(np.asarray(cloud, dtype=float) @ n))


def cut_cloud(cloud: np.ndarray, plane: Sequence[float]) -> np.ndarray:
    """The points a plane keeps (n.p <= x): the next shape's estimate for
    choosing the next approach, not for the shape error."""
    n = geometry.normal(float(plane[0]), float(plane[1]))
    keep = np.asarray(cloud, dtype=float) @ n <= float(plane[2])
    return cloud[keep] if keep.any() else cloud


def random_plane(cloud: np.ndarray, rng: np.random.Generator, theta_max: float, psi_max: float,
                 depth_mm: float) -> np.ndarray:
    """Rand-Hyb: a random orientation within the planner's limits, cutting a
    random depth (up to ``depth_mm``, at most 90 % of the extent) into the shape."""
    theta = rng.uniform(-theta_max, theta_max)
    psi = rng.uniform(-psi_max, psi_max)
    plane = np.array([theta, psi, 0.0])
    lead, trail = leading_face(cloud, plane), trailing_face(cloud, plane)
    depth = rng.uniform(0.0, 1.0) * min(depth_mm, 0.9 * (lead - trail))
    plane[2] = lead - max(depth, 2 * MIN_CUT_MM)
    return plane


# --- the state machine ------------------------------------------------------------

class EpisodeAborted(Exception):
    """A segment or move ended in a way that ends the episode (fault, e-stop, ...)."""


class Episode:
    def __init__(self, ports: Ports, cfg: EpisodeConfig, shape_error: Callable[[np.ndarray], float]):
        cfg.check()
        self.ports, self.cfg, self.shape_error = ports, cfg, shape_error
        m = cfg.method
        self.result = EpisodeResult(id=cfg.episode_id, workpiece=cfg.workpiece, method=m.name, seed=cfg.seed,
                                    protocol=cfg.protocol)
        self.rng = np.random.default_rng(cfg.seed)
        self.k = 0                      # planning step
        self.phase = "idle"
        self._t0 = 0.0
        self._charged = 0.0             # planning charged on top of the cell clock (lockstep)
        self._uncounted = 0.0           # evaluation-only observation time
        self._errors: list[float] = []  # for the termination rule
        self._completed: list[bool] = []

    @property
    def marker_method(self) -> str:
        """The method the episode markers name. Recordings are read by how
        the leader was driven: every demonstration (whichever planes it
        follows) is marked "demonstrate", the name training data is selected by."""
        return "demonstrate" if self.cfg.method.control == "demonstrate" else self.cfg.method.name

    # -- time
    def elapsed(self) -> float:
        return self.ports.clock() - self._t0 + self._charged - self._uncounted

    def _status(self, phase: str) -> None:
        self.phase = phase
        err = self._errors[-1] if self._errors else None
        self.ports.status({"t": self.ports.clock(), "k": self.k, "phase": phase, "method": self.cfg.method.name,
                           "episode": self.cfg.episode_id, "shape_error": err, "elapsed_s": max(0.0, self.elapsed())})

    # -- steps
    def _observe(self, completed: bool, counted: bool = True) -> Observation:
        self._status("observe")
        before = self.ports.clock()
        obs = self.ports.observe()
        took = max(0.0, obs.t - before)
        if counted:
            self.result.observation_time_s += took
        else:
            self._uncounted += took
        err = float(self.shape_error(obs.cloud))
        if self._errors:
            self.result.updates += 1
        else:
            self.result.initial_error = err
        self._errors.append(err)
        self._completed.append(completed)
        self.result.final_error = err
        self.result.final_cloud = obs.cloud
        self.result.curve.append((max(0.0, self.elapsed()), err))
        return obs

    def _plan(self, cloud: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        if cfg.method.planes == "random":
            return np.array([random_plane(cloud, self.rng, cfg.random_theta_max, cfg.random_psi_max,
                                          cfg.random_depth_mm) for _ in range(cfg.observe_every)])
        self._status("plan")
        # once a segment has ground, the part may be cut below the target
        # somewhere (a fixed duration overshoots): plan on for the rest
        plan = self.ports.plan(cloud, cfg.horizon, int(cfg.seed * 1000 + self.k),
                               overcut_ok=bool(self.result.segments))
        self.result.overcut_mm = max(self.result.overcut_mm, plan.overcut_mm)
        charge = cfg.planning_time_s if cfg.lockstep else float(plan.plan_s)
        if cfg.lockstep:
            self._charged += charge
        self.result.planning_time_s += charge
        planes = np.asarray(plan.planes, dtype=float).reshape(-1, 3)
        if len(planes) < cfg.observe_every:
            raise EpisodeAborted(f"planner returned {len(planes)} planes, need {cfg.observe_every}")
        return planes[:cfg.observe_every]

    def _segment_request(self, plane: np.ndarray, lead: float, timeout_s: float) -> dict:
        cfg, m = self.cfg, self.cfg.method
        req: dict[str, Any] = {"id": f"{cfg.episode_id}/{len(self.result.segments)}", "method": m.control,
                               "plane": [float(v) for v in plane], "timeout_s": float(timeout_s),
                               "lead_mm": float(lead)}
        if m.control == "hybrid":
            req["duration_s"] = float(cfg.hybrid_duration_s)
            if cfg.hybrid_force_n is not None:
                req["force_n"] = float(cfg.hybrid_force_n)
        elif m.control == "speed":
            req["speed_mm_s"] = float(cfg.speed_mm_s)
        if cfg.ft_limit_n is not None:
            req["ft_limit_n"] = float(cfg.ft_limit_n)
        return req

    def _grind(self, plane: np.ndarray, lead: float, timeout_s: float | None = None) -> SegmentRecord:
        """Approach the plane, grind it; returns the segment's record."""
        self._status("approach")
        move = self.ports.approach(plane, lead)
        if not move.ok:
            raise EpisodeAborted(f"approach failed: {move.reason}")
        self._status("grind")
        req = self._segment_request(plane, lead, self.cfg.segment_timeout_s if timeout_s is None else timeout_s)
        out = self.ports.grind(req)
        figures = dict(out.figures)
        rec = SegmentRecord(id=req["id"], plane=req["plane"], lead_mm=lead, reason=out.reason, figures=figures,
                            t_end=self.ports.clock())
        self.result.segments.append(rec)
        self.result.grinding_time_s += float(figures.get("duration_s", 0.0))
        self.k += 1
        self.result.planning_steps = self.k
        if out.reason != FORCE_LIMIT and out.reason not in NORMAL_ENDS:
            raise EpisodeAborted(f"segment {req['id']} ended: {out.reason}")
        return rec

    # -- protocols
    def run(self) -> EpisodeResult:
        cfg, res = self.cfg, self.result
        self._status("reset")
        self.ports.reset(cfg.workpiece, cfg.seed)
        self._t0 = self.ports.clock()
        self.ports.episode({"id": cfg.episode_id, "state": "start", "workpiece": cfg.workpiece,
                            "method": self.marker_method, "seed": cfg.seed, "t": self._t0})
        try:
            if cfg.protocol == "single":
                self._run_single()
            elif cfg.method.planes in ("replay", "faces"):
                self._run_sequence()
            else:
                self._run_loop()
            res.ok = True
        except EpisodeAborted as exc:
            res.ok, res.end = False, f"aborted: {exc}"
        res.execution_time_s = max(0.0, self.elapsed())
        if cfg.protocol == "single":
            res.execution_time_s = res.grinding_time_s
        self._status("done")
        self.ports.episode({"id": cfg.episode_id, "state": "end", "workpiece": cfg.workpiece,
                            "method": self.marker_method, "seed": cfg.seed, "t": self.ports.clock()})
        return res

    def _run_single(self) -> None:
        """RQ2: the target plane once, no observation or planning; the
        execution time is the grinding time, a force-limit stop ends it."""
        plane = np.asarray(self.cfg.faces[0], dtype=float)
        lead = float(self.cfg.lead_mm) if self.cfg.lead_mm is not None else float(plane[2])
        rec = self._grind(plane, lead)
        self.result.end = rec.reason

    def _run_loop(self) -> None:
        cfg, res = self.cfg, self.result
        obs = self._observe(completed=True)
        while True:
            if res.updates >= cfg.max_updates:
                res.end = "max_updates"
                return
            if self.elapsed() >= cfg.max_time_s:
                res.end = "max_time"
                return
            planes = self._plan(obs.cloud)
            shape = obs.cloud
            completed, ground = True, 0
            for plane in planes:
                lead = leading_face(shape, plane)
                if lead - plane[2] < MIN_CUT_MM:
                    continue   # nothing of the shape lies beyond this plane
                rec = self._grind(plane, lead)
                ground += 1
                if rec.reason == FORCE_LIMIT:
                    completed = False
                    break      # restart from observation
                shape = cut_cloud(shape, plane)
            if ground == 0:
                res.end = "nothing_to_remove"
                return
            obs = self._observe(completed=completed)
            if cfg.target_error is not None and self._errors[-1] <= cfg.target_error:
                res.end = "target_error"
                return
            if cfg.target_error is None and should_stop(self._errors, self._completed, cfg.termination_fraction):
                res.end = "converged"
                return

    def _run_sequence(self) -> None:
        """No planner: the target's faces (a continuous demonstration) or a
        demonstration's plane sequence (BCIL), without observing in between.
        The first and last observations only evaluate the shape."""
        cfg, res = self.cfg, self.result
        obs = self._observe(completed=True, counted=False)
        shape = obs.cloud
        if cfg.method.planes == "faces":
            steps = [(np.asarray(f, dtype=float), None) for f in cfg.faces]
        else:
            steps = [(np.asarray(p, dtype=float), float(d)) for p, d in cfg.replay]
        for plane, duration in steps:
            lead = leading_face(shape, plane)
            if duration is None:
                if lead - plane[2] < MIN_CUT_MM:
                    continue
                target = plane
            else:
                # BCIL grinds for the demonstration's time, not to a plane: the
                # only plane the controller gets is the floor above the held base.
                target = plane.copy()
                target[2] = trailing_face(shape, plane) + cfg.floor_mm
            rec = self._grind(target, lead, timeout_s=duration)
            if rec.reason == "surface_reached" and duration is None:
                shape = cut_cloud(shape, plane)
        self._observe(completed=True, counted=False)
        res.end = "sequence_done"
