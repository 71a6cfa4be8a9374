"""Fusion and filtering of sensor views into one cloud in the workpiece frame P.

Pure functions, no I/O. For each view the points (sensor frame, mm) go to the
world with the sensor's pose and from the world into P with the follower's
pose at the capture (shared/geometry.py); then, on the union of the views:

1. crop to the workpiece's initial bounds plus a margin (drops the tool,
   the flange and the background a real sensor also sees);
2. outlier removal: open3d's statistical filter (or the radius filter) on
   the raw points (``outliers_first = false``: on the voxel means, after 3);
3. voxel downsampling (one point per ``voxel_mm`` cell, the mean of the
   cell's points: it also averages the views' noise where they overlap);
4. closing the held base face: it is behind the tool flange, so the cloud is
   completed with samples of the plane x = base_x inside the outline of the
   cloud's lowest points, so that the cloud stands for the whole solid.

Filtering before downsampling is a measured choice (docs/vision.md,
``decompgrind bench vision --compare``): filtering the voxel means instead is
about 3x faster but lets clustered stray returns through (they average into
voxels of their own).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from decompgrind.shared import geometry, shape


class View(NamedTuple):
    """One capture: points in the sensor frame (mm), the sensor's pose
    (sensor -> world) and the follower's pose (P -> world) at the capture,
    both [X, Y, Z (m), rx, ry, rz]; cell time and the time the view took."""
    points: np.ndarray
    sensor_pose: np.ndarray
    follower_pose: np.ndarray
    t: float = 0.0
    dwell_s: float = 0.0


@dataclass
class FusionConfig:
    crop_lo: np.ndarray
    crop_hi: np.ndarray
    voxel_mm: float = 0.5
    outliers: str = "statistical"
    outlier_neighbors: int = 16
    outlier_std: float = 2.5
    outlier_radius_mm: float = 1.5
    close_base: bool = True
    base_x_mm: float = 0.0
    outliers_first: bool = True

    @classmethod
    def from_settings(cls, cfg: dict, bounds: tuple[np.ndarray, np.ndarray] | None) -> "FusionConfig":
        """``bounds``: the workpiece's initial bounds in P (None: the crop box)."""
        if bounds is not None:
            lo = np.asarray(bounds[0], dtype=float) - cfg["crop_margin_mm"]
            hi = np.asarray(bounds[1], dtype=float) + cfg["crop_margin_mm"]
        else:
            lo, hi = (np.asarray(v, dtype=float) for v in cfg["crop_box_mm"])
        if cfg["outliers"] not in ("statistical", "radius", "none"):
            raise ValueError(f"vision.outliers: {cfg['outliers']!r} is not one of statistical, radius, none")
        return cls(crop_lo=lo, crop_hi=hi, voxel_mm=float(cfg["voxel_mm"]), outliers=cfg["outliers"],
                   outlier_neighbors=int(cfg["outlier_neighbors"]), outlier_std=float(cfg["outlier_std"]),
                   outlier_radius_mm=float(cfg["outlier_radius_mm"]), close_base=bool(cfg["close_base"]),
                   base_x_mm=float(cfg["base_x_mm"]), outliers_first=bool(cfg["outliers_first"]))


@dataclass
class Fused:
    points: np.ndarray                 # (N, 3) float32, P, mm
    counts: dict = field(default_factory=dict)   # points left after each stage
    compute_s: float = 0.0


def view_in_workpiece_frame(view: View) -> np.ndarray:
    """A view's points in P (mm): sensor -> world -> P."""
    pts = np.asarray(view.points, dtype=np.float64).reshape(-1, 3)
    world = geometry.transform_points(pts, np.asarray(view.sensor_pose, dtype=float))
    return geometry.inverse_transform_points(world, np.asarray(view.follower_pose, dtype=float))


def fuse(views: list[View], cfg: FusionConfig) -> Fused:
    import open3d as o3d
    t0 = time.perf_counter()
    counts: dict[str, int] = {}
    parts = [view_in_workpiece_frame(v) for v in views]
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    pts = pts[np.isfinite(pts).all(axis=1)]
    counts["captured"] = len(pts)
    pts = pts[np.all((pts >= cfg.crop_lo) & (pts <= cfg.crop_hi), axis=1)]
    counts["cropped"] = len(pts)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    if cfg.outliers_first:
        pcd = _remove_outliers(pcd, cfg)
        counts["filtered"] = len(pcd.points)
    if cfg.voxel_mm > 0 and len(pcd.points):
        pcd = pcd.voxel_down_sample(cfg.voxel_mm)
    counts["downsampled"] = len(pcd.points)
    if not cfg.outliers_first:
        pcd = _remove_outliers(pcd, cfg)
        counts["filtered"] = len(pcd.points)
    out = np.asarray(pcd.points)
    if cfg.close_base and len(out) >= 4:
        out = np.concatenate([out, base_face(out, cfg.base_x_mm, cfg.voxel_mm or shape.surface_spacing(out))])
    counts["closed"] = len(out)
    return Fused(points=out.astype(np.float32), counts=counts, compute_s=time.perf_counter() - t0)


def _remove_outliers(pcd, cfg: FusionConfig):
    if cfg.outliers == "statistical" and len(pcd.points) > cfg.outlier_neighbors:
        pcd, _ = pcd.remove_statistical_outlier(nb_neighbors=cfg.outlier_neighbors, std_ratio=cfg.outlier_std)
    elif cfg.outliers == "radius" and len(pcd.points):
        pcd, _ = pcd.remove_radius_outlier(nb_points=cfg.outlier_neighbors, radius=cfg.outlier_radius_mm)
    return pcd


def base_face(points: np.ndarray, base_x: float, spacing: float) -> np.ndarray:
    """Samples of the held base face on the plane x = base_x, ``spacing``
    apart: inside the outline of the cloud's lowest band of points (the
    walls' bottom edges, ``2 spacing`` thick; noise keeps a plain hull
    section from finding it), outline included."""
    points = np.asarray(points, dtype=np.float64)
    low = points[points[:, 0] <= points[:, 0].min() + 2 * spacing][:, 1:]
    outline = convex_hull_2d(low)
    if len(outline) < 3:
        return np.zeros((0, 3))
    lo, hi = outline.min(0), outline.max(0)
    gy, gz = np.meshgrid(np.arange(lo[0] + spacing / 2, hi[0], spacing), np.arange(lo[1] + spacing / 2, hi[1], spacing))
    grid = np.column_stack([gy.ravel(), gz.ravel()])
    edge = np.roll(outline, -1, axis=0) - outline
    # counter-clockwise outline: inside is left of every edge
    inside = ((edge[:, 0] * (grid[:, None, 1] - outline[:, 1]) - edge[:, 1] * (grid[:, None, 0] - outline[:, 0])) >= 0).all(1)
    ring = [outline]
    for p, d in zip(outline, edge):
        steps = int(np.linalg.norm(d) // spacing)
        if steps > 1:
            ring.append(p + (np.arange(1, steps)[:, None] / steps) * d)
    yz = np.concatenate([grid[inside]] + ring)
    return np.column_stack([np.full(len(yz), float(base_x)), yz])


def convex_hull_2d(p: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull of 2-D points (Andrew's monotone chain)."""
    p = np.unique(np.asarray(p, dtype=np.float64), axis=0)
    if len(p) < 3:
        return p

    def half(points):
        out: list = []
        for q in points:
            while len(out) >= 2 and ((out[-1][0] - out[-2][0]) * (q[1] - out[-2][1])
                                     - (out[-1][1] - out[-2][1]) * (q[0] - out[-2][0])) <= 0:
                out.pop()
            out.append(q)
        return out
    lower, upper = half(p), half(p[::-1])
    return np.array(lower[:-1] + upper[:-1])
