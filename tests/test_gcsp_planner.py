"""The GCSP planner as plain functions (no bus): the batched model against the
exact cutting model, plan-and-cut to the target, the target constraint, the
candidate limits and bad input.

Clouds are observations as the cell makes them: simhw's simulated sensor
renders the default tour, the vision service's fusion fuses it
(bench/gcsp.py ``observe``). The sensor-noise floor of a workpiece is the
shape error of such an observation of the target solid itself."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from decompgrind.bench.gcsp import observe
from decompgrind.services.gcsp import planner
from decompgrind.services.gcsp.settings import DEFAULTS
from decompgrind.shared import geometry, shape, workpiece
from decompgrind.shared.geometry import normal, plane_from_nd

CFG = dict(DEFAULTS)
MIN_VOLUME = 0.5      # mm^3: a plane that removes less is not executed (a sliver of noise)
ANGLE_TOL_DEG = 1.0   # planned planes vs target faces
OFFSET_TOL_MM = 0.3
FLOOR_FACTOR = 1.3    # plan-and-cut ends within this factor of the noise floor


def faces(wp) -> list[tuple[np.ndarray, float]]:
    return [(row[:3], row[3]) for row in wp.target_planes]


@pytest.fixture(scope="module")
def e1():
    wp = workpiece.load("WP-E1")
    return wp, observe(wp, [], seed=0).astype(np.float64), wp.target_surface(0.5)


def to_t(normals, offsets):
    return (torch.tensor(np.asarray(normals), dtype=torch.float32),
            torch.tensor(np.asarray(offsets), dtype=torch.float32))


def test_batched_scores_match_one_at_a_time(e1):
    wp, cloud, target = e1
    problem = planner.make_problem(cloud, target, CFG)
    rng = np.random.default_rng(0)
    th, ps = rng.uniform(-1.2, 1.2, (2, 6, 2))
    n = np.stack([normal(a, b) for a, b in zip(th.ravel(), ps.ravel())]).reshape(6, 2, 3)
    x = np.array([[rng.uniform(*np.sort(cloud @ v)[[len(cloud) // 3, -1]]) for v in row] for row in n])
    batch = problem.evaluate(*to_t(n, x))
    for i in range(6):
        one = problem.evaluate(*to_t(n[i:i + 1], x[i:i + 1]))
        for field in ("chamfer", "removal", "volume", "height", "cost"):
            assert torch.allclose(getattr(one, field)[0], getattr(batch, field)[i], rtol=1e-4, atol=1e-4), field


def test_model_matches_the_exact_cutting_model(e1):
    """The planner's batched geometry (thinned clouds, grids, convex clipping)
    against shared.shape on the full cloud, for two-cut sequences."""
    wp, cloud, target = e1
    problem = planner.make_problem(cloud, target, CFG)
    rows = wp.target_planes
    seqs = [(rows[0], rows[1]), (rows[1], rows[3]), (rows[4], rows[2])]
    rng = np.random.default_rng(1)
    for _ in range(3):   # and arbitrary planes, 1-3 mm off the target
        pick = rng.choice(len(rows), 2, replace=False)
        seqs.append(tuple(np.concatenate([rows[j][:3], [rows[j][3] + rng.uniform(1, 3)]]) for j in pick))
    for seq in seqs:
        planes = np.array([plane_from_nd(r) for r in seq])
        n = np.array([[normal(c[0], c[1]) for c in planes]])
        model = problem.evaluate(*to_t(n, planes[None, :, 2]))
        exact = planner.exact_terms(cloud, target, planes, CFG)
        for h in range(2):
            assert float(model.chamfer[0, h]) == pytest.approx(exact["chamfer"][h], rel=0.12, abs=0.15)
            assert float(model.volume[0, h]) == pytest.approx(exact["volume"][h], rel=0.05, abs=5.0)
            assert float(model.height[0, h]) == pytest.approx(exact["height"][h], abs=0.25)


def plan_and_cut(wp, cloud, target, cfg, max_updates=8):
    """Repeated plan (H = 2) and geometric cut of the cloud (no robot); returns
    the final cloud and the executed planes."""
    executed = []
    for k in range(max_updates):
        p = planner.plan_update(cloud, target, cfg, seed=k, target_planes=wp.target_planes)
        removed = 0.0
        for c, v in zip(p.planes, p.volume):
            n = normal(c[0], c[1])
            assert (target @ n).max() - c[2] <= cfg["target_tolerance_mm"] + 1e-4, "cut into the target"
            if v > MIN_VOLUME:
                cloud = shape.cut(cloud, c).next
                executed.append((c, v))
                removed += v
        if removed == 0.0:
            break
    return cloud, executed


def nearest_face(wp, plane) -> tuple[int, float, float]:
    n = normal(plane[0], plane[1])
    ang = np.degrees(np.arccos(np.clip(wp.target_planes[:, :3] @ n, -1, 1)))
    j = int(np.argmin(ang))
    return j, float(ang[j]), float(plane[2] - wp.target_planes[j, 3])


def noise_floor(wp, target) -> float:
    return shape.chamfer(observe(wp, faces(wp), seed=7), target)


def test_frustum_plans_converge_to_the_target_faces(e1):
    """Box -> frustum (WP-E1): every executed plane is a target face (within
    ANGLE_TOL_DEG and OFFSET_TOL_MM), every face gets cut, and the shape
    error ends at the sensor-noise floor."""
    wp, cloud, target = e1
    final, executed = plan_and_cut(wp, cloud, target, CFG)
    matched = set()
    for plane, volume in executed:
        j, ang, off = nearest_face(wp, plane)
        if volume > 20.0:   # a real cut, not a finishing pass over the observation's noise
            assert ang < ANGLE_TOL_DEG and abs(off) < OFFSET_TOL_MM, (plane, volume, j, ang, off)
        matched.add(j)
    assert matched == set(range(len(wp.target_planes)))
    floor = noise_floor(wp, target)
    assert shape.chamfer(final, target) < FLOOR_FACTOR * floor


@pytest.mark.parametrize("name", ["WP-E2", "WP-E3"])
def test_plan_and_cut_reaches_the_noise_floor(name):
    wp = workpiece.load(name)
    target = wp.target_surface(0.5)
    cloud = observe(wp, [], seed=0).astype(np.float64)
    start = shape.chamfer(cloud, target)
    final, executed = plan_and_cut(wp, cloud, target, CFG)
    floor = noise_floor(wp, target)
    err = shape.chamfer(final, target)
    assert err < FLOOR_FACTOR * floor, (start, err, floor, len(executed))
    assert {nearest_face(wp, p)[0] for p, v in executed if v > 20.0} == set(range(len(wp.target_planes)))


def test_the_cost_alone_would_cut_into_the_target(e1):
    """Early on, cutting a little into the target lowers the Chamfer (the
    other faces dominate it): the constraint x >= max n.t - tol is needed."""
    wp, cloud, target = e1
    unconstrained = dict(CFG, target_tolerance_mm=5.0)
    p = planner.plan(planner.make_problem(cloud, target, unconstrained, wp.target_planes), horizon=1)
    c = p.planes[0]
    assert (target @ normal(c[0], c[1])).max() - c[2] > 0.1
    p = planner.plan(planner.make_problem(cloud, target, CFG, wp.target_planes), horizon=1)
    c = p.planes[0]
    assert (target @ normal(c[0], c[1])).max() - c[2] <= CFG["target_tolerance_mm"] + 1e-4


def test_planes_stay_within_the_angle_limits(e1):
    wp, cloud, target = e1
    cfg = dict(CFG, theta_range_deg=[-30.0, 30.0], psi_range_deg=[-10.0, 40.0])
    p = planner.plan(planner.make_problem(cloud, target, cfg, wp.target_planes))
    for theta, psi, _x in p.planes:
        assert -30.0 - 1e-3 <= math.degrees(theta) <= 30.0 + 1e-3
        assert -10.0 - 1e-3 <= math.degrees(psi) <= 40.0 + 1e-3


def test_target_face_normals_are_found_from_points_alone(e1):
    wp, cloud, target = e1
    problem = planner.make_problem(cloud, target, CFG)      # no target_planes
    found = problem.target_normals
    for row in wp.target_planes:
        assert np.degrees(np.arccos(np.clip(found @ row[:3], -1, 1))).min() < 2.0


def test_plan_without_target_planes_still_finds_a_target_face(e1):
    wp, cloud, target = e1
    p = planner.plan(planner.make_problem(cloud, target, CFG), horizon=2, seed=3)
    for plane in p.planes:
        _, ang, off = nearest_face(wp, plane)
        assert ang < 3.0 and abs(off) < 0.5


def test_planned_planes_map_to_approach_poses_and_back(e1):
    """Gamma_sur^-1 (shared/geometry.py) of each planned plane, at the
    reply's leading face, puts that plane parallel to the belt; Gamma_sur of
    that pose gives the plane back, at the approach clearance."""
    wp, cloud, target = e1
    p = planner.plan_update(cloud, target, CFG, target_planes=wp.target_planes)
    for plane, lead in zip(p.planes, p.lead):
        pose = geometry.surface_to_pose(plane, lead_mm=lead, clearance_mm=2.0)
        back = geometry.pose_to_surface(pose)
        assert np.allclose(normal(back[0], back[1]), normal(plane[0], plane[1]), atol=1e-9)
        assert back[2] == pytest.approx(max(lead, plane[2]) + 2.0)
        assert lead >= plane[2]     # the plane is inside the part: there is something to grind


def test_bad_input_is_refused_with_a_reason(e1):
    wp, cloud, target = e1
    cases = [
        (np.zeros((0, 3)), target, "cloud: empty"),
        (np.where(np.arange(len(cloud))[:, None] == 3, np.nan, cloud), target, "cloud: contains NaN"),
        (cloud, target + np.array([0.0, 40.0, 0.0]), "target does not fit inside the workpiece"),
        (cloud[:5], target, "too few"),
        (cloud[:, :2], target, r"expected an \(N, 3\) array"),
        (np.column_stack([np.zeros(100), np.random.default_rng(0).normal(size=(100, 2))]), target, "flat|fit"),
    ]
    for c, t, match in cases:
        with pytest.raises(planner.PlanError, match=match):
            planner.make_problem(c, t, CFG)


def test_a_part_ground_below_the_target_is_planned_on_only_when_asked(e1):
    """A fixed-duration segment can grind past its plane: the part then lies
    below the target on that face. A fresh part must fit (else the target or
    its frame is wrong); a ground one (overcut_ok) is planned on for what is
    left above the target, the depth reported, up to overcut_max_mm."""
    wp, cloud, target = e1
    top = target[:, 0].max()
    ground = cloud[cloud[:, 0] <= top - 2.0]                # 2 mm below the target on +X
    with pytest.raises(planner.PlanError, match="target does not fit inside the workpiece"):
        planner.make_problem(ground, target, CFG)
    p = planner.plan_update(ground, target, CFG, horizon=2, target_planes=wp.target_planes, overcut_ok=True)
    assert p.extra["overcut_mm"] == pytest.approx(2.0, abs=0.3)
    assert p.predicted_error < p.initial_error                # what is left above the target is still cut
    for theta, psi, x in p.planes:                            # and no plane cuts into the target
        n = np.array([np.cos(psi) * np.cos(theta), np.cos(psi) * np.sin(theta), np.sin(psi)])
        assert (target @ n).max() - x <= 0.02 + 1e-4
    with pytest.raises(planner.PlanError, match="overcut_max_mm"):
        planner.make_problem(cloud[cloud[:, 0] <= top - 6.0], target, CFG, overcut_ok=True)
    assert planner.plan_update(cloud, target, CFG, horizon=1, target_planes=wp.target_planes).extra["overcut_mm"] == 0.0


def test_device_setting():
    assert planner.pick_device("cpu").type == "cpu"
    assert planner.pick_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(planner.PlanError, match="CUDA"):
            planner.pick_device("cuda")
