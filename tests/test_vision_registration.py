"""Registration of misplaced views: a view whose reported pose is off by a
real cell's error is brought back onto the workpiece model; a grossly wrong
one is rejected and said so (services/vision/fusion.py)."""
from __future__ import annotations

import numpy as np
import pytest

from decompgrind.services.simhw.sensor import perturb_pose
from decompgrind.services.vision import fusion
from decompgrind.services.vision.settings import DEFAULTS
from decompgrind.services.vision.sources import RenderSource, capture_tour
from decompgrind.shared import shape, workpiece


@pytest.fixture(scope="module")
def e3():
    wp = workpiece.load("WP-E3")
    views = capture_tour(RenderSource(wp, [], seed=0), 4)
    cfg = fusion.FusionConfig.from_settings(DEFAULTS, wp.bounds())
    return wp, views, cfg, fusion.Reference.of_workpiece(wp), wp.initial_surface(0.5)


def misplace(view, dt_mm, drot_deg):
    return view._replace(follower_pose=np.asarray(perturb_pose(view.follower_pose, dt_mm, np.radians(drot_deg))))


def registration(**changes):
    return fusion.RegistrationConfig.from_settings({**DEFAULTS["registration"], **changes})


def test_a_misregistered_view_is_brought_back(e3):
    wp, views, cfg, ref, truth = e3
    exact = shape.chamfer(fusion.fuse(views, cfg).points, truth)
    bad = list(views)
    bad[2] = misplace(views[2], [0.6, -0.4, 0.3], [0.2, 0.0, -0.2])
    unregistered = shape.chamfer(fusion.fuse(bad, cfg).points, truth)
    f = fusion.fuse(bad, cfg, ref, registration())
    assert all(r["accepted"] for r in f.registration)
    assert f.registration[2]["shift_mm"] > 0.4
    registered = shape.chamfer(f.points, truth)
    assert unregistered > exact + 0.02
    assert registered < exact + 0.5 * (unregistered - exact)     # most of the excess is gone
    # views already in place stay (nearly) as good
    kept = fusion.fuse(views, cfg, ref, registration())
    assert shape.chamfer(kept.points, truth) < exact + 0.01


def test_a_grossly_wrong_view_is_rejected_and_said_so(e3):
    wp, views, cfg, ref, truth = e3
    bad = list(views)
    bad[1] = misplace(views[1], [6.0, 3.0, 0.0], [0.0, 4.0, 0.0])
    f = fusion.fuse(bad, cfg, ref, registration())
    r = f.registration[1]
    assert not r["accepted"] and r["reason"]
    assert all(x["accepted"] for i, x in enumerate(f.registration) if i != 1)
    # kept at its reported pose it puts points millimetres off the part; left out, none is
    dropped = fusion.fuse(bad, cfg, ref, registration(drop_rejected=True))
    assert len(dropped.points) < len(f.points)
    off = lambda cloud: float(np.sqrt(shape.nearest_sq(cloud, truth)[0].max()))
    assert off(dropped.points) < 1.0 < off(f.points)


def test_registration_off_or_without_a_model_fuses_as_reported(e3):
    wp, views, cfg, ref, truth = e3
    plain = fusion.fuse(views, cfg)
    assert plain.registration == []
    off = fusion.fuse(views, cfg, ref, registration(enabled=False))
    assert off.registration == [] and np.array_equal(off.points, plain.points)


def chamfer_of(f, truth):
    return shape.chamfer(f.points, truth)


@pytest.fixture(scope="module")
def e3_cell():
    """WP-E3 observed on a cell whose reported poses carry the default
    errors (hand-eye offset of cell 0), first uncut, then cut to its target."""
    from decompgrind.services.simhw.settings import DEFAULTS as SIM
    wp = workpiece.load("WP-E3")
    cfg = fusion.FusionConfig.from_settings(DEFAULTS, wp.bounds())
    cuts = [(tuple(p[:3]), float(p[3])) for p in wp.target_planes]
    sensor = {**SIM["sensor"], "pose_errors": {**SIM["sensor"]["pose_errors"], "cell_seed": 0}}
    tour = lambda c, errors: capture_tour(RenderSource(wp, c, seed=0, sensor_cfg=sensor, pose_errors=errors), 4)
    return wp, cfg, tour([], True), tour(cuts, False), tour(cuts, True), wp.target_surface(0.5)


def test_a_cut_part_is_registered_with_the_correction_learnt_uncut(e3_cell):
    wp, cfg, uncut, cut_exact, cut, truth = e3_cell
    initial = fusion.Reference.of_workpiece(wp)
    first = fusion.fuse(uncut, cfg, initial, registration())
    assert first.correction.views >= 2          # the uncut views matched and measured the sensor's error
    exact = chamfer_of(fusion.fuse(cut_exact, cfg), truth)
    unregistered = chamfer_of(fusion.fuse(cut, cfg), truth)
    alone = fusion.fuse(cut, cfg, initial, registration())
    carried = fusion.fuse(cut, cfg, initial, registration(), first.correction)
    assert unregistered > exact + 0.03
    # on its own the cut part's registration has too little model left: no better than unregistered
    assert chamfer_of(alone, truth) > exact + 0.8 * (unregistered - exact)
    # with the correction carried over most of the excess is gone
    assert chamfer_of(carried, truth) < exact + 0.5 * (unregistered - exact)


def test_a_rejected_view_is_placed_by_the_correction_its_tour_learnt(e3_cell):
    """Cell 0's hand-eye error turns the uncut WP-E3's first view by more
    than max_turn_deg: rejected, it still shares the sensor's error with the
    accepted views, so it is placed with what they learnt of it."""
    wp, cfg, uncut, _cut_exact, _cut, _truth = e3_cell
    truth = wp.initial_surface(0.5)
    f = fusion.fuse(uncut, cfg, fusion.Reference.of_workpiece(wp), registration())
    rejected = [i for i, r in enumerate(f.registration) if not r["accepted"]]
    assert rejected and f.correction.views >= 2
    off = lambda p: float(np.sqrt(shape.nearest_sq(p[np.isfinite(p).all(axis=1)], truth)[0]).mean())
    for i in rejected:
        assert f.registration[i]["placed_by"] == "correction"
        reported = off(fusion.view_in_workpiece_frame(uncut[i]))
        placed = off(fusion.view_in_workpiece_frame(f.correction.apply(uncut[i])))
        assert placed < 0.85 * reported          # measured: 0.264 -> 0.196 mm mean distance to the surface


def test_a_grossly_wrong_view_of_a_cut_part_is_rejected(e3_cell):
    wp, cfg, uncut, _cut_exact, cut, truth = e3_cell
    initial = fusion.Reference.of_workpiece(wp)
    learnt = fusion.fuse(uncut, cfg, initial, registration()).correction
    worse = list(cut)
    worse[1] = misplace(cut[1], [6.0, 3.0, 0.0], [0.0, 4.0, 0.0])
    f = fusion.fuse(worse, cfg, initial, registration(), learnt)
    assert not f.registration[1]["accepted"] and f.registration[1]["reason"]
    # what the uncut views learnt is kept, not re-estimated from a rejected view
    assert np.array_equal(f.correction.matrix, learnt.matrix)


def test_a_bad_reference_setting_is_refused():
    with pytest.raises(ValueError, match="vision.registration.reference"):
        registration(reference="latest")


def test_registration_repeats_to_the_bit_with_one_open3d_thread():
    """open3d's ICP sums in parallel in an order that changes from call to
    call; vision caps open3d at vision.threads (1 by default), so the same
    views give the same correction to the bit, and a loop episode stays a
    function of its seed (docs/engine.md, "Determinism")."""
    import subprocess
    import sys
    code = (
        "import sys, numpy as np\n"
        "from decompgrind.services.simhw.settings import DEFAULTS as SIM\n"
        "from decompgrind.services.vision import fusion, settings\n"
        "from decompgrind.services.vision.service import set_threads\n"
        "from decompgrind.services.vision.sources import RenderSource, capture_tour\n"
        "from decompgrind.shared import workpiece\n"
        "set_threads(int(sys.argv[1]))\n"
        "wp = workpiece.load('WP-E2')\n"
        "cfg = fusion.FusionConfig.from_settings(settings.DEFAULTS, wp.bounds())\n"
        "reg = fusion.RegistrationConfig.from_settings(settings.DEFAULTS['registration'])\n"
        "initial = fusion.Reference.of_workpiece(wp)\n"
        "views = capture_tour(RenderSource(wp, [], seed=0, sensor_cfg=dict(SIM['sensor']), pose_errors=True))\n"
        "ms = [fusion.fuse(views, cfg, initial, reg, fusion.SensorCorrection()).correction.matrix for _ in range(4)]\n"
        "print(sum(not np.array_equal(m, ms[0]) for m in ms[1:]))\n")
    # a process of its own: the cap is per process, and the other tests' open3d keeps its default
    out = subprocess.run([sys.executable, "-c", code, "1"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "0", out.stdout     # 0 of 3 repeats differ
