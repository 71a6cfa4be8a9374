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

After 1, with a reference model (``register_view``): each view is registered to
it by open3d's point-to-plane ICP, since the poses a real cell reports are
off by the arm's repeatability, a hand-eye calibration offset and per-view
jitter. The reference is the workpiece's initial surface: grinding only
removes material, so every part of a view that has not been cut lies on it,
and the robust (Tukey) kernel and the correspondence distance leave out the
faces cut deeper than that. A registration is accepted only when enough of
the view matches (``min_fitness``), tightly (``max_rmse_mm``), with a
plausible correction (``max_shift_mm``, ``max_turn_deg``); otherwise the
view keeps its reported pose and the report says why.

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
class RegistrationConfig:
    enabled: bool = True
    max_mm: float = 1.0            # correspondence distance
    tukey_mm: float = 0.3          # robust kernel width
    max_points: int = 3000         # the view is thinned to about this many points for the ICP
    iterations: int = 30
    min_fitness: float = 0.3       # fraction of the view's points matched
    max_rmse_mm: float = 0.3
    max_shift_mm: float = 1.5      # largest displacement of a view point by the correction
    max_turn_deg: float = 0.5
    drop_rejected: bool = False    # leave a view whose registration was rejected out
    max_normal_deg: float = 0.0    # > 0: a view point whose normal differs more from the model's is a cut face
    rounds: int = 2                # segment the view against the model, ICP, again from the result
    correction_min_views: int = 2  # accepted views needed to re-estimate the sensor pose's correction
    reference: str = "initial"     # later observations of an episode: initial surface | previous fused cloud

    @classmethod
    def from_settings(cls, cfg: dict) -> "RegistrationConfig":
        r = dict(cfg)
        return cls(enabled=bool(r["enabled"]), max_mm=float(r["max_mm"]), tukey_mm=float(r["tukey_mm"]),
                   max_points=int(r["max_points"]), iterations=int(r["iterations"]),
                   min_fitness=float(r["min_fitness"]), max_rmse_mm=float(r["max_rmse_mm"]),
                   max_shift_mm=float(r["max_shift_mm"]), max_turn_deg=float(r["max_turn_deg"]),
                   drop_rejected=bool(r["drop_rejected"]), max_normal_deg=float(r["max_normal_deg"]),
                   rounds=int(r["rounds"]), correction_min_views=int(r["correction_min_views"]),
                   reference=_choice(r["reference"], ("initial", "previous"), "vision.registration.reference"))


def _choice(value, allowed: tuple[str, ...], name: str) -> str:
    if value not in allowed:
        raise ValueError(f"{name}: {value!r} is not one of {', '.join(allowed)}")
    return str(value)


class Reference:
    """A registration target: points with normals (P, mm) in an open3d cloud."""

    def __init__(self, points: np.ndarray, normal_radius_mm: float = 1.5):
        import open3d as o3d
        self.pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
        self.pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius_mm, max_nn=30))

    @classmethod
    def of_workpiece(cls, wp, spacing_mm: float = 0.25) -> "Reference":
        """The initial (uncut) surface, without the held base face (never seen)."""
        pts = wp.initial_surface(spacing_mm)
        return cls(pts[pts[:, 0] > float(wp.bounds()[0][0]) + 1e-6])

    @classmethod
    def of_cloud(cls, points: np.ndarray, base_x_mm: float = 0.0, voxel_mm: float = 0.5) -> "Reference":
        """A fused cloud (the previous observation's model: it follows the
        cuts made before it), without the base face fusion closed it with
        (samples, not measurements)."""
        pts = np.asarray(points, dtype=np.float64)
        return cls(pts[pts[:, 0] > base_x_mm + voxel_mm / 2])


def register_view(points: np.ndarray, reference: Reference, cfg: RegistrationConfig) -> tuple[np.ndarray, dict]:
    """One view's points (P, mm) registered to the reference: the corrected
    points (unchanged when rejected) and a report {accepted, fitness,
    rmse_mm, shift_mm, turn_deg, reason}."""
    t, report = register_transform(points, reference, cfg)
    if not report["accepted"]:
        return points, report
    pts = np.asarray(points, dtype=np.float64)
    return pts @ t[:3, :3].T + t[:3, 3], report


def register_transform(points: np.ndarray, reference: Reference, cfg: RegistrationConfig) -> tuple[np.ndarray, dict]:
    """The correction (4x4, P, mm) that registers a view to the reference
    (identity when rejected) and its report.

    Only the part of the view that lies on the model takes part: points
    within ``max_mm`` of it whose normal agrees with the model's within
    ``max_normal_deg``. A face cut since the model was made is either deeper
    than ``max_mm`` or, near its rim where it is shallow, inclined to the
    surface it cut (a flat on a cylinder, a chamfer on a box), so it is left
    out instead of dragging the view onto itself; the ICP runs on the rest,
    ``rounds`` times from its own result. ``fitness`` is the share of the
    whole view matched."""
    import open3d as o3d
    reg = o3d.pipelines.registration
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    report = {"accepted": False, "fitness": 0.0, "rmse_mm": 0.0, "shift_mm": 0.0, "turn_deg": 0.0, "reason": ""}
    if len(src.points) < 20:
        report["reason"] = f"{len(src.points)} points: too few to register"
        return np.eye(4), report
    if cfg.max_normal_deg > 0:
        src.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=1.5, max_nn=30))
    if cfg.max_points and len(src.points) > cfg.max_points:
        # every k-th point: real samples (voxel means would cut the corners off)
        src = src.uniform_down_sample(int(np.ceil(len(src.points) / cfg.max_points)))
    src_pts = np.asarray(src.points)
    model_pts, model_n = np.asarray(reference.pcd.points), np.asarray(reference.pcd.normals)
    est = reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=cfg.tukey_mm))
    t = np.eye(4)
    on_model = np.ones(len(src_pts), dtype=bool)
    res = None
    for _ in range(max(1, cfg.rounds)):
        if cfg.max_normal_deg > 0:
            moved = src_pts @ t[:3, :3].T + t[:3, 3]
            d2, idx = shape.nearest_sq(moved, model_pts)
            agree = np.abs((np.asarray(src.normals) @ t[:3, :3].T * model_n[idx[:, 0]]).sum(axis=1))
            on_model = (d2[:, 0] <= cfg.max_mm ** 2) & (agree >= np.cos(np.radians(cfg.max_normal_deg)))
        if on_model.sum() < 20:
            break
        part = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src_pts[on_model]))
        res = reg.registration_icp(part, reference.pcd, cfg.max_mm, t, est,
                                   reg.ICPConvergenceCriteria(max_iteration=cfg.iterations))
        t = _observable(np.asarray(res.transformation), part, reference, cfg)
    if res is None:
        report["reason"] = (f"{int(on_model.sum())} of {len(src_pts)} points on the model: "
                            "the view does not match the model")
        return np.eye(4), report
    fitness = float(res.fitness) * float(on_model.mean())
    moved = src_pts @ t[:3, :3].T + t[:3, 3]
    shift = float(np.linalg.norm(moved - src_pts, axis=1).max())
    turn = float(np.degrees(np.linalg.norm(geometry.matrix_to_rotvec(t[:3, :3]))))
    report.update(fitness=fitness, rmse_mm=float(res.inlier_rmse), shift_mm=shift, turn_deg=turn)
    if fitness < cfg.min_fitness:
        report["reason"] = f"fitness {fitness:.2f} < {cfg.min_fitness}: the view does not match the model"
    elif res.inlier_rmse > cfg.max_rmse_mm:
        report["reason"] = f"inlier rmse {res.inlier_rmse:.3f} mm > {cfg.max_rmse_mm}"
    elif shift > cfg.max_shift_mm or turn > cfg.max_turn_deg:
        report["reason"] = (f"correction {shift:.2f} mm / {turn:.2f} deg over {cfg.max_shift_mm} mm / "
                            f"{cfg.max_turn_deg} deg: implausible for a calibrated cell")
    else:
        report["accepted"] = True
        return t, report
    return np.eye(4), report


def pose_matrix(pose) -> np.ndarray:
    """[X, Y, Z (m), rx, ry, rz] -> 4x4 with the translation in mm."""
    pose = np.asarray(pose, dtype=float)
    m = np.eye(4)
    m[:3, :3] = geometry.rotvec_to_matrix(pose[3:])
    m[:3, 3] = pose[:3] / geometry.MM
    return m


def matrix_pose(m: np.ndarray) -> np.ndarray:
    return np.concatenate([m[:3, 3] * geometry.MM, geometry.matrix_to_rotvec(m[:3, :3])])


@dataclass
class SensorCorrection:
    """What the registrations learnt of the sensor's reported pose: a rigid
    correction in the world (mm), reported -> true. The cell's largest pose
    error is the hand-eye calibration's, fixed per cell, so what the views
    of an uncut part measured of it holds for the views of the cut part
    later, where little of the model is left to register to."""
    matrix: np.ndarray = field(default_factory=lambda: np.eye(4))
    views: int = 0               # accepted registrations it was estimated from (0: none, identity)

    def summary(self) -> dict:
        """What the reply and the status say of it: its size (mm, deg at the origin of the world)."""
        return {"views": int(self.views), "shift_mm": round(float(np.linalg.norm(self.matrix[:3, 3])), 4),
                "turn_deg": round(float(np.degrees(np.linalg.norm(geometry.matrix_to_rotvec(self.matrix[:3, :3])))), 4)}

    def apply(self, view: View) -> View:
        if not self.views:
            return view
        return view._replace(sensor_pose=matrix_pose(self.matrix @ pose_matrix(view.sensor_pose)))

    @classmethod
    def estimate(cls, views: list[View], transforms: list[np.ndarray | None], prior: "SensorCorrection") -> "SensorCorrection":
        """From the accepted views' corrections t_i (in P, of views already
        corrected by ``prior``): each says the world was off by
        F_i t_i F_i^-1, F_i the follower's pose; their mean (rotation vectors
        and translations: the corrections are small) composed with the prior."""
        world = [pose_matrix(v.follower_pose) @ t @ np.linalg.inv(pose_matrix(v.follower_pose))
                 for v, t in zip(views, transforms) if t is not None]
        if not world:
            return prior
        rot = np.mean([geometry.matrix_to_rotvec(w[:3, :3]) for w in world], axis=0)
        m = np.eye(4)
        m[:3, :3] = geometry.rotvec_to_matrix(rot)
        m[:3, 3] = np.mean([w[:3, 3] for w in world], axis=0)
        return cls(matrix=m @ prior.matrix, views=len(world))


def _observable(t: np.ndarray, src, reference: Reference, cfg: RegistrationConfig) -> np.ndarray:
    """The ICP's correction without its components along directions the
    model does not constrain (a turn about a cylinder's axis, a slide along
    it): there the fit is flat and ICP wanders on noise. The directions come
    from the point-to-plane information matrix sum J^T J, J = [p x n, n],
    rotations scaled by the view's size so that they compare with
    translations."""
    pts = np.asarray(src.points) @ t[:3, :3].T + t[:3, 3]
    d2, idx = shape.nearest_sq(pts, np.asarray(reference.pcd.points))
    near = d2[:, 0] <= cfg.max_mm ** 2
    if near.sum() < 6:
        return t
    p, n = pts[near], np.asarray(reference.pcd.normals)[idx[near, 0]]
    size = float(np.sqrt((p ** 2).sum(axis=1).mean())) or 1.0
    jac = np.hstack([np.cross(p, n) / size, n])          # twist scaled: (rad * size, mm)
    lam, vec = np.linalg.eigh(jac.T @ jac)
    keep = vec[:, lam > 1e-2 * lam.max()]
    scale = np.array([size] * 3 + [1.0] * 3)
    twist = np.concatenate([geometry.matrix_to_rotvec(t[:3, :3]), t[:3, 3]]) * scale
    twist = (keep @ (keep.T @ twist)) / scale
    out = np.eye(4)
    out[:3, :3] = geometry.rotvec_to_matrix(twist[:3])
    out[:3, 3] = twist[3:]
    return out


@dataclass
class Fused:
    points: np.ndarray                 # (N, 3) float32, P, mm
    counts: dict = field(default_factory=dict)   # points left after each stage
    compute_s: float = 0.0
    registration: list = field(default_factory=list)   # one report per view (register_view); empty: not registered
    correction: SensorCorrection = field(default_factory=SensorCorrection)   # for the next observation


def view_in_workpiece_frame(view: View) -> np.ndarray:
    """A view's points in P (mm): sensor -> world -> P."""
    pts = np.asarray(view.points, dtype=np.float64).reshape(-1, 3)
    world = geometry.transform_points(pts, np.asarray(view.sensor_pose, dtype=float))
    return geometry.inverse_transform_points(world, np.asarray(view.follower_pose, dtype=float))


def _finite(p: np.ndarray) -> np.ndarray:
    return p[np.isfinite(p).all(axis=1)]


def _crop(p: np.ndarray, cfg: FusionConfig) -> np.ndarray:
    return p[np.all((p >= cfg.crop_lo) & (p <= cfg.crop_hi), axis=1)]


def fuse(views: list[View], cfg: FusionConfig, reference: Reference | None = None,
         registration: RegistrationConfig | None = None, correction: SensorCorrection | None = None) -> Fused:
    """The views fused into one cloud in P; with a reference (and
    registration enabled) each view is registered to it first, its sensor
    pose corrected by what earlier registrations learnt (``correction``)."""
    import open3d as o3d
    t0 = time.perf_counter()
    counts: dict[str, int] = {}
    registering = reference is not None and registration is not None and registration.enabled
    prior = correction if correction is not None and registering else SensorCorrection()
    reported = views
    views = [prior.apply(v) for v in reported]
    parts = [view_in_workpiece_frame(v) for v in views]
    parts = [_finite(p) for p in parts]
    counts["captured"] = sum(len(p) for p in parts)
    parts = [_crop(p, cfg) for p in parts]
    counts["cropped"] = sum(len(p) for p in parts)
    reports: list[dict] = []
    learnt = prior
    if registering:
        assert reference is not None and registration is not None
        done = [register_transform(p, reference, registration) for p in parts]
        reports = [r for _, r in done]
        if sum(r["accepted"] for r in reports) >= registration.correction_min_views:
            learnt = SensorCorrection.estimate(views, [t if r["accepted"] else None for t, r in done], prior)
        parts = [p @ t[:3, :3].T + t[:3, 3] for p, (t, _) in zip(parts, done)]
        if learnt is not prior:
            # a rejected view shares the sensor's hand-eye error with the
            # accepted ones: place it with what they just learnt of it
            for i, r in enumerate(reports):
                if not r["accepted"]:
                    parts[i] = _crop(_finite(view_in_workpiece_frame(learnt.apply(reported[i]))), cfg)
                    r["placed_by"] = "correction"
        parts = [p for p, r in zip(parts, reports) if r["accepted"] or not registration.drop_rejected]
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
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
    return Fused(points=out.astype(np.float32), counts=counts, compute_s=time.perf_counter() - t0,
                 registration=reports, correction=learnt)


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
