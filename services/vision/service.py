"""`decompgrind run vision`: one observation per vision/observe query.

vision/observe {views?, workpiece?, episode?}: for each viewpoint of the tour the
source captures a view (simulated cell: ctl/move, then hw/sensor/capture);
the views are fused and filtered in P (fusion.py), published on vision/cloud
{t, id, points, frame "P", views}, kept as the latest cloud, and the reply is
{id, n, compute_s, tour_s, t}. ``workpiece`` (a shipped name or a TOML
path; default the ``vision.workpiece`` setting) gives the crop bounds.
``episode`` (any string; the sequencer sends one per hw/reset) keeps what
registration learns between the observations of one episode: the
correction of the sensor's pose, and the last fused cloud as the model when
``registration.reference = "previous"``. A new episode starts afresh, so a
run stays a function of its seed; without one nothing is carried.
tour_s is the observation's motion and capture time: in lockstep the cell
time from the first capture to the end of the last (the captures charge
their dwell), on the wall clock the elapsed time of the whole tour;
compute_s is the wall time of fusion and filtering.

A failed move or capture, or an observation left with no points, gets an
error reply that says why; the service keeps serving. Observations run one
at a time.
"""
from __future__ import annotations

import logging
import threading
import time

import numpy as np

from decompgrind.shared import workpiece as workpieces
from decompgrind.shared.runtime import Node, ReplyError
from decompgrind.shared.settings import SettingsError

from .fusion import FusionConfig, Fused, Reference, RegistrationConfig, SensorCorrection, fuse
from .sources import FileSource, SimSource, Source, SourceError, capture_tour

log = logging.getLogger("decompgrind.vision")


def set_threads(n: int) -> None:
    """open3d's thread cap for this process (vision.threads; 0 leaves its
    default). One thread makes its ICP repeatable."""
    if n < 0:
        raise SettingsError(f"vision.threads: {n}: 0 (open3d's default) or more")
    if n:
        import open3d as o3d
        o3d.utility.set_max_threads(n)


def make_source(node: Node, cfg: dict) -> Source:
    if cfg["source"] == "sim":
        return SimSource(node, cfg)
    if cfg["source"] == "files":
        if not cfg["files_dir"]:
            raise SettingsError("vision.files_dir: required when vision.source = files")
        try:
            return FileSource(cfg["files_dir"])
        except SourceError as exc:
            raise SettingsError(f"vision.files_dir: {exc}") from None
    raise SettingsError(f"vision.source: {cfg['source']!r} is not one of sim, files")


class Vision:
    def __init__(self, node: Node):
        self.node, self.cfg = node, node.cfg
        set_threads(int(self.cfg["threads"]))
        self.source = make_source(node, self.cfg)
        FusionConfig.from_settings(self.cfg, None)   # refuse bad filter settings at start
        self.cloud_pub = node.publisher("vision/cloud")
        self.lock = threading.Lock()
        self.observations = 0
        self.failed = 0
        self.latest: dict | None = None      # the last published cloud message
        self.last_counts: dict = {}
        self.registration = RegistrationConfig.from_settings(self.cfg["registration"])
        self.registered = self.rejected = 0
        self.last_registration: list[dict] = []
        self._workpieces: dict[str, workpieces.Workpiece] = {}
        self._references: dict[str, Reference] = {}
        # (episode, workpiece) -> (sensor pose correction, last fused points)
        self._episode: tuple[tuple[str, str], SensorCorrection, np.ndarray | None] | None = None

    def workpiece(self, name: str) -> workpieces.Workpiece | None:
        if not name:
            return None
        if name not in self._workpieces:
            try:
                self._workpieces[name] = workpieces.load(name)
            except workpieces.WorkpieceError as exc:
                raise ReplyError(f"vision/observe: workpiece: {exc}") from None
        return self._workpieces[name]

    def bounds(self, name: str) -> tuple[np.ndarray, np.ndarray] | None:
        wp = self.workpiece(name)
        return None if wp is None else wp.bounds()

    def reference(self, name: str) -> Reference | None:
        """The registration model: the workpiece's initial surface (none
        without a workpiece, or with registration off)."""
        wp = self.workpiece(name)
        if wp is None or not self.registration.enabled:
            return None
        if name not in self._references:
            self._references[name] = Reference.of_workpiece(wp)
        return self._references[name]

    def carried(self, key: tuple[str, str] | None, name: str) -> tuple[Reference | None, SensorCorrection, str]:
        """The model and the pose correction for this observation: within an
        episode what the previous one left, else the initial surface and none."""
        initial = self.reference(name)
        if key is None or self._episode is None or self._episode[0] != key or initial is None:
            return initial, SensorCorrection(), "initial"
        _, correction, previous = self._episode
        if self.registration.reference == "previous" and previous is not None:
            return Reference.of_cloud(previous, self.cfg["base_x_mm"], self.cfg["voxel_mm"]), correction, "previous"
        return initial, correction, "initial"

    def observe(self, req: dict) -> dict:
        name = req.get("workpiece") or self.cfg["workpiece"]
        if not isinstance(name, str):
            raise ReplyError("vision/observe: workpiece: expected a name or a path")
        episode = req.get("episode")
        if episode is not None and not isinstance(episode, str):
            raise ReplyError("vision/observe: episode: expected a string")
        key = (episode, name) if episode else None
        fusion_cfg = FusionConfig.from_settings(self.cfg, self.bounds(name))
        n = req.get("views") or self.cfg["views"] or None
        with self.lock:
            started = time.monotonic()
            try:
                views = capture_tour(self.source, n)
            except SourceError as exc:
                self.failed += 1
                raise ReplyError(f"vision/observe: {exc}") from None
            reference, correction, reference_kind = self.carried(key, name)
            fused: Fused = fuse(views, fusion_cfg, reference, self.registration, correction)
            if key is not None:
                self._episode = (key, fused.correction, fused.points)
            self.last_counts = fused.counts
            self.last_registration = fused.registration
            for i, r in enumerate(fused.registration):
                if r["accepted"]:
                    self.registered += 1
                else:
                    self.rejected += 1
                    log.warning("view %d: registration rejected (%s); %s", i, r["reason"],
                                "left out" if self.registration.drop_rejected else
                                f"placed by the sensor correction {fused.correction.views} accepted views measured"
                                if r.get("placed_by") == "correction" else
                                f"kept at its reported pose, corrected as {correction.views} views of this episode measured"
                                if correction.views else "kept at its reported pose")
            if len(fused.points) == 0:
                self.failed += 1
                raise ReplyError(f"vision/observe: no points left after filtering ({fused.counts})")
            t_end = max(v.t for v in views)
            if self.node.clock == "lockstep":   # cell time: the captures charge their dwell
                tour_s = t_end - min(v.t - v.dwell_s for v in views)
            else:                               # wall: what the tour really took
                tour_s = time.monotonic() - started - fused.compute_s
            self.observations += 1
            cloud_id = f"obs{self.observations:04d}-t{t_end:.3f}"
            msg = {"t": t_end, "id": cloud_id, "points": fused.points, "frame": "P", "views": len(views)}
            self.cloud_pub.put(msg)
            self.latest = msg
        log.info("observation %s: %d views, %d points, fusion %.3f s, tour %.1f s (cell)",
                 cloud_id, len(views), len(fused.points), fused.compute_s, tour_s)
        return {"id": cloud_id, "n": int(len(fused.points)), "compute_s": float(fused.compute_s),
                "tour_s": float(max(tour_s, 0.0)), "t": float(t_end), "views": len(views),
                "counts": {k: int(v) for k, v in fused.counts.items()},
                "registration": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items()}
                                 for r in fused.registration],
                "reference": reference_kind if fused.registration else "", "correction": fused.correction.summary()}

    def status(self) -> dict:
        return {"observations": self.observations, "failed": self.failed, "source": self.cfg["source"],
                "latest": None if self.latest is None else {"id": self.latest["id"], "n": len(self.latest["points"])},
                "last_counts": self.last_counts, "views_registered": self.registered,
                "views_rejected": self.rejected, "last_registration": self.last_registration,
                "correction": None if self._episode is None else self._episode[1].summary()}


def run(node: Node) -> None:
    vision = Vision(node)
    node.serve("vision/observe", vision.observe)
    node.status_extra = vision.status
    node.announce()
    node.wait()
