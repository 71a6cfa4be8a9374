"""Vision fusion and sources as plain functions (no bus): views of simhw's
simulated sensor fused into one cloud in P, outliers and background removed,
the held base face closed, the file source round trip."""
from __future__ import annotations

import json

import numpy as np
import pytest

from decompgrind.services.vision import fusion
from decompgrind.services.vision.settings import DEFAULTS
from decompgrind.services.vision.sources import FileSource, RenderSource, SourceError, capture_tour, write_views
from decompgrind.shared import geometry, shape, workpiece


@pytest.fixture(scope="module")
def e1_views():
    wp = workpiece.load("WP-E1")
    return wp, capture_tour(RenderSource(wp, [], seed=0))


def config(wp, **changes) -> fusion.FusionConfig:
    return fusion.FusionConfig.from_settings(dict(DEFAULTS, **changes), wp.bounds())


def test_fused_views_are_the_workpiece_in_its_own_frame(e1_views):
    wp, views = e1_views
    out = fusion.fuse(views, config(wp))
    pts = out.points
    assert pts.dtype == np.float32 and pts.shape[1] == 3
    lo, hi = wp.bounds()
    assert (pts >= lo - 0.3).all() and (pts <= hi + 0.3).all()
    truth = wp.initial_surface(0.5)
    assert shape.chamfer(pts, truth) < 0.15          # noise 0.05 mm, voxels 0.5 mm
    # every part of the surface is covered, the base face included (closed)
    d2, _ = shape.nearest_sq(truth, pts)
    assert d2.max() < 1.0
    assert out.counts["closed"] > out.counts["downsampled"]
    # voxel downsampling: about one point per voxel face of surface
    area = 2 * 22 * 22 + 4 * 20 * 22
    assert out.counts["downsampled"] < 2.5 * area / 0.5 ** 2


def box_distance(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance to a box's surface (negative inside)."""
    outside = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=1)
    inside = np.minimum(p - lo, hi - p).min(axis=1)
    return np.where(inside > 0, -inside, outside)


def test_each_view_lands_on_the_surface(e1_views):
    """The frames chain right: every view, taken at its own follower pose,
    lies on the box's surface in P, unbiased, within the depth noise."""
    wp, views = e1_views
    lo, hi = wp.bounds()
    for v in views:
        c = fusion.view_in_workpiece_frame(v)
        assert len(c) > 500
        d = box_distance(c, lo, hi)
        assert abs(np.mean(d)) < 0.01 and np.percentile(np.abs(d), 99) < 0.2   # noise sd 0.05 mm


def test_outliers_and_background_are_removed(e1_views):
    wp, views = e1_views
    rng = np.random.default_rng(1)
    noisy = []
    for v in views:
        inside = fusion.view_in_workpiece_frame(v)
        # stray returns near the part (1.5-4 mm off its surface) and a far background wall
        stray = inside[rng.choice(len(inside), 40)] + rng.normal(0, 1, (40, 3)) * 2.5
        stray = stray[shape.nearest_sq(stray, wp.initial_surface(0.25))[0][:, 0] > 1.5 ** 2]
        wall = np.column_stack([np.full(400, -30.0), rng.uniform(-40, 40, (400, 2))])
        extra_p = np.concatenate([stray, wall])
        world = geometry.transform_points(extra_p, v.follower_pose)
        extra_s = geometry.inverse_transform_points(world, v.sensor_pose)
        noisy.append(v._replace(points=np.concatenate([v.points, extra_s.astype(np.float32)])))
    clean = fusion.fuse(views, config(wp))
    dirty = fusion.fuse(noisy, config(wp))
    assert dirty.counts["captured"] > clean.counts["captured"] + 400 * len(views)
    d2, _ = shape.nearest_sq(dirty.points, wp.initial_surface(0.25))
    assert d2.max() < 1.0 ** 2                      # no stray point survived
    assert abs(len(dirty.points) - len(clean.points)) < 0.03 * len(clean.points)
    radius = fusion.fuse(noisy, config(wp, outliers="radius", outlier_neighbors=4))
    assert shape.nearest_sq(radius.points, wp.initial_surface(0.25))[0].max() < 1.0
    unfiltered = fusion.fuse(noisy, config(wp, outliers="none"))
    assert shape.nearest_sq(unfiltered.points, wp.initial_surface(0.25))[0].max() > 1.5 ** 2


def test_cut_solid_is_observed_as_cut():
    wp = workpiece.load("WP-E3")
    cuts = [(row[:3], row[3]) for row in wp.target_planes]
    pts = fusion.fuse(capture_tour(RenderSource(wp, cuts, seed=2)), config(wp)).points
    assert shape.chamfer(pts, wp.target_surface(0.5)) < 0.15


def test_without_a_workpiece_the_crop_box_applies(e1_views):
    wp, views = e1_views
    cfg = fusion.FusionConfig.from_settings(DEFAULTS, None)
    assert np.allclose(cfg.crop_lo, DEFAULTS["crop_box_mm"][0])
    tight = fusion.FusionConfig.from_settings(dict(DEFAULTS, crop_box_mm=[[10.0, -60.0, -60.0], [60.0, 60.0, 60.0]]), None)
    out = fusion.fuse(views, dataclass_replace(tight, close_base=False))
    assert out.points[:, 0].min() >= 10.0 - 1e-4
    with pytest.raises(ValueError, match="outliers"):
        fusion.FusionConfig.from_settings(dict(DEFAULTS, outliers="median"), None)


def dataclass_replace(cfg, **changes):
    import dataclasses
    return dataclasses.replace(cfg, **changes)


def test_file_source_round_trip(e1_views, tmp_path):
    wp, views = e1_views
    write_views(tmp_path / "obs", views, fmt="ply")
    src = FileSource(tmp_path / "obs")
    again = capture_tour(src)
    assert len(again) == len(views)
    for a, b in zip(views, again):
        assert np.allclose(a.points, b.points, atol=1e-4)
        assert np.allclose(a.follower_pose, b.follower_pose)
    fused = fusion.fuse(again, config(wp)).points
    direct = fusion.fuse(views, config(wp)).points
    assert shape.chamfer(fused, direct) < 1e-6
    # a real sensor's software may export metres and PCD
    write_views(tmp_path / "pcd", [v._replace(points=v.points / 1000.0) for v in views], fmt="pcd")
    meta = json.loads((tmp_path / "pcd" / "poses.json").read_text())
    meta["units"] = "m"
    (tmp_path / "pcd" / "poses.json").write_text(json.dumps(meta))
    metres = capture_tour(FileSource(tmp_path / "pcd"))
    assert np.allclose(metres[0].points, views[0].points, atol=1e-3)
    assert len(capture_tour(FileSource(tmp_path / "pcd"), 2)) == 2


def test_file_source_refuses_bad_folders(tmp_path):
    with pytest.raises(SourceError, match="no such file"):
        FileSource(tmp_path)
    (tmp_path / "poses.json").write_text("{not json")
    with pytest.raises(SourceError, match="not valid JSON"):
        FileSource(tmp_path)
    (tmp_path / "poses.json").write_text(json.dumps({"views": [{"file": "a.ply", "sensor_pose": [0] * 6,
                                                                 "follower_pose": [0, 0, 0]}]}))
    with pytest.raises(SourceError, match="follower_pose"):
        FileSource(tmp_path)
    (tmp_path / "poses.json").write_text(json.dumps({"units": "inch", "views": []}))
    with pytest.raises(SourceError, match="units"):
        FileSource(tmp_path)
    (tmp_path / "poses.json").write_text(json.dumps({"views": [{"file": "gone.ply", "sensor_pose": [0] * 6,
                                                                 "follower_pose": [0] * 6}]}))
    with pytest.raises(SourceError, match="does not exist"):
        FileSource(tmp_path).capture(0)
