"""vision as its own OS process over Zenoh: an observation of the simulated
cell (simhw + controller on the lockstep clock: ctl/move to each viewpoint,
hw/sensor/capture), the file source, and bad requests."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from conftest import zquery
from decompgrind.services.vision.sources import RenderSource, capture_tour, write_views
from decompgrind.shared import codec, shape, workpiece
from decompgrind.shared.runtime import QueryFailed

CELL = "grind/cell0"
LOCKSTEP = ("--clock", "lockstep")


class CloudTap:
    def __init__(self, session):
        self.clouds: list[dict] = []
        self.event = threading.Event()
        self.sub = session.declare_subscriber(f"{CELL}/vision/cloud", self._on)

    def _on(self, sample):
        self.clouds.append(codec.decode(sample.payload.to_bytes()))
        self.event.set()

    def wait(self, n: int, timeout: float = 20.0) -> dict:
        deadline = threading.Event()
        for _ in range(int(timeout / 0.1)):
            if len(self.clouds) >= n:
                return self.clouds[n - 1]
            deadline.wait(0.1)
        raise AssertionError(f"vision/cloud: {len(self.clouds)} clouds, expected {n}")

    def close(self):
        self.sub.undeclare()


def test_observation_of_the_simulated_cell(start_service, zsession):
    # exact reported poses: this checks the frames (registration of misplaced
    # views: tests/test_vision_registration.py)
    exact = [a for k in ("repeatability_mm", "jitter_mm", "jitter_deg", "handeye_mm", "handeye_deg")
             for a in ("--set", f"simhw.sensor.pose_errors.{k}=0.0")]
    start_service("simhw", *LOCKSTEP, "--set", 'simhw.workpiece="WP-E3"', *exact)
    start_service("controller", *LOCKSTEP)
    start_service("vision", *LOCKSTEP)
    zquery(zsession, f"{CELL}/hw/reset", {"workpiece": "WP-E3", "seed": 1}, 30)
    tap = CloudTap(zsession)
    try:
        reply = zquery(zsession, f"{CELL}/vision/observe", {"views": 3, "workpiece": "WP-E3"}, timeout=300)
        assert reply["views"] == 3 and reply["n"] > 1000
        # each view was registered to the workpiece's model, and said so
        assert len(reply["registration"]) == 3 and all(r["accepted"] for r in reply["registration"])
        assert reply["tour_s"] > 0 and reply["t"] >= reply["tour_s"]    # cell time: captures charge their dwell
        assert 0 < reply["compute_s"] < 30
        cloud = tap.wait(1)
        assert cloud["id"] == reply["id"] and cloud["frame"] == "P" and cloud["views"] == 3
        pts = cloud["points"]
        assert pts.dtype == np.float32 and len(pts) == reply["n"]
        wp = workpiece.load("WP-E3")
        # three views do not see everything, but what they see is the part, in P
        d2, _ = shape.nearest_sq(pts, wp.initial_surface(0.25))
        assert np.percentile(d2, 99) < 0.3 ** 2
        status = zquery(zsession, f"{CELL}/vision/status")
        assert status["observations"] == 1 and status["latest"]["id"] == reply["id"]
    finally:
        tap.close()


def test_file_source_and_bad_requests(start_service, zsession, tmp_path):
    wp = workpiece.load("WP-E1")
    folder = write_views(tmp_path / "captures", capture_tour(RenderSource(wp, [], seed=0)))
    svc = start_service("vision", "--set", 'vision.source="files"', "--set", f'vision.files_dir="{folder}"',
                        "--set", 'vision.workpiece="WP-E1"')
    tap = CloudTap(zsession)
    try:
        with pytest.raises(QueryFailed, match="no such workpiece"):
            zquery(zsession, f"{CELL}/vision/observe", {"workpiece": "WP-NOPE"}, timeout=60)
        with pytest.raises(QueryFailed, match="bad request"):
            zquery(zsession, f"{CELL}/vision/observe", {"views": 0}, timeout=60)
        assert svc.alive()
        reply = zquery(zsession, f"{CELL}/vision/observe", {}, timeout=60)
        assert reply["views"] == 6 and 0.0 <= reply["tour_s"] < 60.0   # wall clock: reading the files
        pts = tap.wait(1)["points"]
        assert shape.chamfer(pts, wp.initial_surface(0.5)) < 0.15
        again = zquery(zsession, f"{CELL}/vision/observe", {"views": 2}, timeout=60)
        assert again["views"] == 2 and again["id"] != reply["id"]
        # within an episode the next observation starts from the pose correction the last one learnt
        first = zquery(zsession, f"{CELL}/vision/observe", {"episode": "e1"}, timeout=60)
        second = zquery(zsession, f"{CELL}/vision/observe", {"episode": "e1"}, timeout=60)
        assert first["correction"]["views"] == 6 and second["correction"]["views"] == 6
        assert second["reference"] == "initial"
        with pytest.raises(QueryFailed, match="bad request"):
            zquery(zsession, f"{CELL}/vision/observe", {"episode": 7}, timeout=60)
        status = zquery(zsession, f"{CELL}/vision/status")
        assert status["observations"] == 4 and status["rejected"]["vision/observe"] == 3
        assert status["correction"]["views"] == 6
    finally:
        tap.close()


def test_observation_fails_clearly_without_the_cell(start_service, zsession):
    start_service("vision", "--set", "vision.move_timeout_s=2.0")
    with pytest.raises(QueryFailed, match="ctl/move"):
        zquery(zsession, f"{CELL}/vision/observe", {"views": 1}, timeout=60)
