"""gcsp as its own OS process over Zenoh: a plan query, the published
gcsp/planned, bad requests answered with clear errors while it keeps serving."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from conftest import zquery
from decompgrind.shared import codec, workpiece
from decompgrind.shared.runtime import QueryFailed

CELL = "grind/cell0"


@pytest.fixture(scope="module")
def wp_e3():
    wp = workpiece.load("WP-E3")
    rng = np.random.default_rng(0)
    cloud = wp.initial_surface(0.7) + rng.normal(0, 0.03, (len(wp.initial_surface(0.7)), 3))
    return wp, cloud.astype(np.float32), wp.target_surface(0.7).astype(np.float32)


def test_plan_query_replies_and_publishes(start_service, zsession, wp_e3):
    wp, cloud, target = wp_e3
    start_service("gcsp")
    got: list[dict] = []
    arrived = threading.Event()

    def on_planned(sample):
        got.append(codec.decode(sample.payload.to_bytes()))
        arrived.set()
    sub = zsession.declare_subscriber(f"{CELL}/gcsp/planned", on_planned)
    try:
        reply = zquery(zsession, f"{CELL}/gcsp/plan", {"cloud": cloud, "target": target, "horizon": 2, "seed": 1},
                       timeout=120)
        planes = np.asarray(reply["planes"])
        assert planes.shape == (2, 3) and planes.dtype == np.float64
        assert len(reply["chamfer"]) == 2 and len(reply["removal"]) == 2
        assert reply["predicted_error"] == pytest.approx(reply["chamfer"][-1])
        assert reply["predicted_error"] < reply["initial_error"]
        assert reply["plan_s"] > 0
        # each planned plane stays outside the target (tolerance 0.02 mm)
        for theta, psi, x in planes:
            n = np.array([np.cos(psi) * np.cos(theta), np.cos(psi) * np.sin(theta), np.sin(psi)])
            assert (target @ n).max() - x <= 0.02 + 1e-4
        assert arrived.wait(10)
        assert np.array_equal(np.asarray(got[0]["planes"]), planes)
    finally:
        sub.undeclare()


def test_bad_requests_get_clear_errors_and_the_service_keeps_serving(start_service, zsession, wp_e3):
    wp, cloud, target = wp_e3
    svc = start_service("gcsp")
    key = f"{CELL}/gcsp/plan"
    nan_cloud = cloud.copy()
    nan_cloud[5, 1] = np.nan
    far_target = target + np.array([0.0, 0.0, 30.0], dtype=np.float32)
    flat = np.column_stack([np.zeros(200), np.random.default_rng(1).uniform(-3, 3, (200, 2))]).astype(np.float32)
    cases = [
        ({"cloud": np.zeros((0, 3), np.float32), "target": target}, "cloud: 0 rows"),
        ({"cloud": nan_cloud, "target": target}, "NaN"),
        ({"cloud": cloud, "target": far_target}, "target does not fit inside the workpiece"),
        ({"cloud": cloud, "target": far_target, "overcut_ok": True}, "overcut_max_mm"),
        ({"cloud": cloud, "target": target, "overcut_ok": 1}, "overcut_ok"),
        ({"cloud": flat, "target": flat}, "flat"),
        ({"cloud": cloud[:, :2].copy(), "target": target}, "shape"),
    ]
    for request, expected in cases:
        with pytest.raises(QueryFailed, match=expected):
            zquery(zsession, key, request, timeout=60)
    assert svc.alive()
    reply = zquery(zsession, key, {"cloud": cloud, "target": target, "horizon": 1}, timeout=120)
    assert np.asarray(reply["planes"]).shape == (1, 3)
    status = zquery(zsession, f"{CELL}/gcsp/status")
    assert status["rejected"]["gcsp/plan"] == len(cases)
    assert status["plans"] == 1 and status["failed"] == 3
    # a part ground 2 mm below the target on +X: planned on when the request says it was ground
    ground = cloud[cloud[:, 0] <= target[:, 0].max() - 2.0]
    reply = zquery(zsession, key, {"cloud": ground, "target": target, "horizon": 1, "overcut_ok": True}, timeout=120)
    assert reply["overcut_mm"] == pytest.approx(2.0, abs=0.3)
    assert zquery(zsession, f"{CELL}/gcsp/status")["overcut"] == 1
