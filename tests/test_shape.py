"""shared/shape.py: the Chamfer discrepancy (error) and the geometric cutting
model G_O / G_r on point clouds."""
from __future__ import annotations

import math

import numpy as np
import pytest

from decompgrind.shared import shape, workpiece
from decompgrind.shared.geometry import normal, plane_from_nd


def brute_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    d2 = ((a[:, None, :] - b[None, :, :]) ** 2).sum(-1)
    return float(d2.min(1).mean() + d2.min(0).mean())


def test_chamfer_matches_brute_force_reference():
    rng = np.random.default_rng(3)
    for n, m in ((1, 1), (7, 300), (500, 40), (400, 400)):
        a = rng.normal(0, 5, (n, 3))
        b = rng.normal(1, 3, (m, 3))
        assert shape.chamfer(a, b) == pytest.approx(brute_chamfer(a, b), rel=1e-9, abs=1e-12)


def test_chamfer_properties():
    rng = np.random.default_rng(4)
    a = rng.uniform(-10, 10, (300, 3))
    assert shape.chamfer(a, a) == 0.0
    b = a + np.array([0.3, 0.0, 0.0])    # a pure shift d: every nearest distance <= d
    assert 0 < shape.chamfer(a, b) <= 2 * 0.3 ** 2 + 1e-12
    c = rng.uniform(-10, 10, (200, 3))
    assert shape.chamfer(a, c) == pytest.approx(shape.chamfer(c, a))   # symmetric
    with pytest.raises(shape.ShapeError, match="NaN"):
        shape.chamfer(np.array([[0.0, np.nan, 0.0]]), a)
    with pytest.raises(shape.ShapeError, match="0 points"):
        shape.chamfer(np.zeros((0, 3)), a)


@pytest.mark.parametrize("name", ["WP-E1", "WP-E2", "WP-E3"])
def test_cut_conserves_volume(name):
    wp = workpiece.load(name)
    solid = wp.initial_surface(0.7)
    v0 = shape.volume(solid)
    assert v0 == pytest.approx(wp.volume(spacing_mm=0.2), rel=0.02)   # the hull is the solid (convex parts)
    rng = np.random.default_rng(5)
    lo, hi = wp.bounds()
    for _ in range(6):
        theta, psi = rng.uniform(-1.3, 1.3, 2)
        n = normal(theta, psi)
        s = solid @ n
        x = rng.uniform(s.min() + 0.2 * (s.max() - s.min()), s.max() - 0.05 * (s.max() - s.min()))
        cut = shape.cut(solid, [theta, psi, x])
        v_next, v_removed = shape.volume(cut.next), shape.volume(cut.removed)
        assert v_removed == pytest.approx(cut.volume_removed, rel=1e-9)
        assert v_next + v_removed == pytest.approx(v0, rel=1e-9)
        assert cut.height == pytest.approx(s.max() - x)
        assert (cut.next @ n <= x + 1e-9).all() and (cut.removed @ n >= x - 1e-9).all()


def test_cut_volume_matches_the_workpiece_voxels():
    """Volumes from clouds agree with an independent estimate (voxel counting
    of the analytic solid) for a tilted cut."""
    wp = workpiece.load("WP-E1")
    row = wp.target_planes[1]
    cut = shape.cut(wp.initial_surface(0.5), plane_from_nd(row))
    lo, hi = wp.bounds()
    g = 0.2
    axes = [np.arange(lo[i] + g / 2, hi[i], g) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    removed = float((grid @ row[:3] > row[3]).sum()) * g ** 3
    assert cut.volume_removed == pytest.approx(removed, rel=0.01)


def test_cut_face_is_sampled_inside_the_section():
    wp = workpiece.load("WP-E1")   # box 20 x 22 x 22
    solid = wp.initial_surface(0.5)
    cut = shape.cut(solid, [0.0, 0.0, 12.0])
    face = cut.face
    assert np.allclose(face[:, 0], 12.0)
    assert (np.abs(face[:, 1:]) <= 11.0 + 1e-9).all()
    # it covers the 22 x 22 section at about the cloud's spacing, corners included
    spacing = shape.surface_spacing(solid)
    assert len(face) == pytest.approx(22 * 22 / spacing ** 2, rel=0.25)
    for corner in ([12, 11, 11], [12, -11, 11], [12, 11, -11], [12, -11, -11]):
        assert np.min(np.linalg.norm(face - np.array(corner, dtype=float), axis=1)) < 1e-6
    # a plane that misses the solid removes nothing
    miss = shape.cut(solid, [0.0, 0.0, 25.0])
    assert len(miss.removed) == 0 and miss.volume_removed == 0.0 and len(miss.next) == len(solid)


def test_without_face_points_the_chamfer_is_badly_wrong():
    wp = workpiece.load("WP-E3")
    target = wp.target_surface(0.5)
    with_faces = without = wp.initial_surface(0.5)
    for row in wp.target_planes:
        with_faces = shape.cut(with_faces, plane_from_nd(row)).next
        without = without[without @ row[:3] <= row[3]]
    assert shape.chamfer(without, target) > 10 * shape.chamfer(with_faces, target)


def test_cut_by_target_faces_leaves_the_target():
    """Cutting with every target face leaves a cloud on the target's surface:
    each target face is in the cloud, and the Chamfer is down to the sampling."""
    for name in ("WP-E1", "WP-E2", "WP-E3"):
        wp = workpiece.load(name)
        cloud = wp.initial_surface(0.5)
        for row in wp.target_planes:
            cloud = shape.cut(cloud, plane_from_nd(row)).next
        target = wp.target_surface(0.5)
        assert shape.chamfer(cloud, target) < 0.15, name
        for row in wp.target_planes:
            on_face = target[np.abs(target @ row[:3] - row[3]) < 1e-6]
            d2, _ = shape.nearest_sq(on_face, cloud)
            assert d2.max() < 0.5 ** 2, f"{name}: face {row} not in the cloud"


def test_removal_cost_is_mean_section_area():
    """eta = k_c V / h: for a straight cut of a box, V / h is the section area."""
    wp = workpiece.load("WP-E1")
    solid = wp.initial_surface(0.5)
    v, h = shape.removal(solid, [0.0, 0.0, 17.0])
    assert h == pytest.approx(3.0)
    assert v == pytest.approx(3.0 * 22 * 22, rel=1e-6)
    assert shape.removal_cost(solid, [0.0, 0.0, 17.0], k_c=0.01) == pytest.approx(0.01 * 22 * 22, rel=1e-6)
    assert shape.removal_cost(solid, [0.0, 0.0, 30.0], k_c=0.01) == 0.0


def test_flat_or_bad_clouds_are_refused():
    flat = np.column_stack([np.zeros(50), np.random.default_rng(0).uniform(-1, 1, (50, 2))])
    with pytest.raises(shape.ShapeError, match="flat"):
        shape.convex_hull(flat)
    with pytest.raises(shape.ShapeError, match="at least 4"):
        shape.cut(np.zeros((2, 3)), [0, 0, 0])
    with pytest.raises(shape.ShapeError, match="NaN"):
        shape.volume(np.full((10, 3), math.nan))
