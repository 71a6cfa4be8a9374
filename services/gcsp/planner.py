"""Global cutting-surface planning: the MPC (csp) with cost (cost), batched.

    c*_{k:k+H-1} = argmin 1/H sum_h [ d_CD(O_{h+1}, O_target) + k_c V(O_h, c_h) / h(O_h, c_h) ]
    subject to O_{h+1} = G_O(O_h, c_h)

The paper writes C(O_target, O_h, c_h); the Chamfer term is that of the shape
the cut c_h leaves (O_{h+1}), otherwise it would not depend on c_h and H = 1
would plan nothing.

Pure logic, no I/O. ``Problem`` precomputes, once per plan, everything that
depends on the observed cloud (and, through ``TargetModel``, once per target
what depends on the target alone); ``Problem.evaluate`` then scores a batch
of B cut sequences at once with torch (CPU or CUDA):

- the solid is the convex hull of the cloud (exact for convex parts cut by
  planes); its signed distance is sampled on a grid and read by trilinear
  interpolation, so "is this point inside O_h" is one lookup plus a dot
  product per earlier cut (convex clipping);
- a cut face is a grid over the bounding rectangle of the plane's section of
  the hull, kept where inside O_h; each face sample weighs as much observed
  area as a cloud point, so the Chamfer means match ``shared.shape.cut``;
- distances are to the sampled surfaces (normal offset to the nearest
  sample's tangent plane, plus the overshoot beyond its patch), not to the
  samples: docs/gcsp.md says why;
- distances to the target come from a grid of each cell's nearest target
  samples; from the target to O_h: the nearest kept cloud sample from a
  sorted k-NN list, or a cut face when the target point's projection onto
  it is inside O_h;
- V from interior samples with a linear partial-cell weight (smooth in x),
  h from the leading face along n.

``plan`` searches: candidate normals from the target's faces and a
Fibonacci hemisphere, each placed touching the target (x = max n.t); best
single cuts (near duplicates suppressed); a beam over sequences (first cuts
from the best singles, later ones from those and the target's faces); CEM
refinement of the best sequence, taken only when clearly better.
``reference_plan`` is the much longer search the benchmark compares with,
``cem_plan`` the plain-CEM baseline. The constraint "never cut into the
target" is exact: x >= max_t n.t - tol, the support function of the
target's hull.
"""
from __future__ import annotations

import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from decompgrind.shared import shape
from decompgrind.shared.geometry import normal


class PlanError(ValueError):
    """Input the planner refuses, with the reason."""


# --- small helpers -----------------------------------------------------------

@contextmanager
def torch_threads(n: int):
    """Run with n intra-op threads (0: leave torch's choice), restoring after.
    One thread is the default: on a loaded 2-core machine torch's second
    thread costs up to 10x in spin-waits (docs/gcsp.md)."""
    before = torch.get_num_threads()
    if n and n != before:
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        if n and n != before:
            torch.set_num_threads(before)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise PlanError("gcsp.device = cuda, but torch sees no CUDA device")
    return torch.device(name)


def fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    r = np.sqrt(1 - z * z)
    phi = math.pi * (3 - math.sqrt(5)) * i
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def normals_from_angles(theta: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
    cp = torch.cos(psi)
    return torch.stack([cp * torch.cos(theta), cp * torch.sin(theta), torch.sin(psi)], dim=-1)


def angles_from_normals(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    psi = torch.asin(n[..., 2].clamp(-1.0, 1.0))
    theta = torch.atan2(n[..., 1], n[..., 0])
    return theta, psi


def thin(points: np.ndarray, max_points: int) -> np.ndarray:
    """Voxel-thin a surface cloud to about ``max_points`` (bigger voxels until it fits)."""
    if len(points) <= max_points:
        return points
    import open3d as o3d
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    hull = shape.convex_hull(points)
    voxel = math.sqrt(hull.area / max_points)
    for _ in range(20):
        out = np.asarray(pcd.voxel_down_sample(voxel).points)
        if len(out) <= max_points:
            return out
        voxel *= 1.1
    return out


def plane_basis_t(n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched version of shape.plane_basis: unit u, w spanning n's plane."""
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=n.dtype, device=n.device).expand_as(n)
    ey = torch.tensor([0.0, 1.0, 0.0], dtype=n.dtype, device=n.device).expand_as(n)
    helper = torch.where((n[..., 2].abs() < 0.9)[..., None], ez, ey)
    u = torch.linalg.cross(n, helper)
    u = u / u.norm(dim=-1, keepdim=True)
    return u, torch.linalg.cross(n, u)


def bounding_planes(hull: shape.Hull, cell_deg: float = 6.0) -> np.ndarray:
    """The hull's facets merged by direction: facets whose normals fall in one
    cell of a latitude-longitude grid of the sphere (``cell_deg`` cells)
    become one plane, the area-weighted mean normal at the hull's support
    offset. The result contains the hull and is within R (1 - cos(cell/2))
    of it where the surface curves (0.02 mm at R = 12 mm); a noisy flat face
    becomes one plane. A cylinder's ~1100 facets shrink to ~200, and the
    signed-distance grid costs cells x planes."""
    n, v = hull.planes[:, :3], hull.vertices
    step = math.radians(cell_deg)
    lat = np.arcsin(np.clip(n[:, 2], -1, 1))
    ring = np.round((lat + math.pi / 2) / step)
    per_ring = np.maximum(1, np.round(2 * math.pi * np.cos(ring * step - math.pi / 2) / step))
    lon = np.round((np.arctan2(n[:, 1], n[:, 0]) + math.pi) / (2 * math.pi) * per_ring) % per_ring
    _, which = np.unique(ring * 10000 + lon, return_inverse=True)
    sums = np.zeros((which.max() + 1, 3))
    np.add.at(sums, which, n * hull.facet_areas[:, None])
    normals = sums / np.linalg.norm(sums, axis=1, keepdims=True)
    return np.column_stack([normals, (v @ normals.T).max(axis=0)])


def surface_normals(points: np.ndarray, k: int = 12) -> np.ndarray:
    """Unit normals of a surface cloud (local PCA; the sign does not matter here)."""
    import open3d as o3d
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(k))
    return np.asarray(pcd.normals)


def surface_d2(q: torch.Tensor, p: torch.Tensor, n: torch.Tensor, r: float) -> torch.Tensor:
    """Squared distance from q to the surface patch of sample p (unit normal
    n, radius r): the normal offset, plus the tangential overshoot beyond r."""
    d = q - p
    a = (d * n).sum(-1)
    b = ((d * d).sum(-1) - a * a).clamp(min=0).sqrt()
    return a * a + (b - r).clamp(min=0) ** 2


# --- the model ---------------------------------------------------------------

@dataclass
class Terms:
    """Scores of B sequences of H cuts."""
    chamfer: torch.Tensor   # (B, H): d_CD(O_{h+1}, target)
    removal: torch.Tensor   # (B, H): k_c V_h / h_h
    volume: torch.Tensor    # (B, H): V_h, mm^3
    height: torch.Tensor    # (B, H): h_h, mm
    lead: torch.Tensor      # (B, H): max n_h.p over O_h (the leading face before cut h)
    cost: torch.Tensor      # (B,): the objective (csp)
    forward: torch.Tensor   # (B, H): the Chamfer's mean over O_{h+1} of the distance to the target
    backward: torch.Tensor  # (B, H): ... and its mean over the target of the distance to O_{h+1}


@dataclass
class TargetModel:
    """What depends on the target alone: built once per target and kept
    (an episode plans every update against the same target)."""
    hull: shape.Hull               # its support function bounds every cut
    points: torch.Tensor           # (M, 3) thinned target samples
    normals: torch.Tensor          # (M, 3) their surface normals
    radius: float                  # a sample's patch radius (~ spacing)
    vertices: torch.Tensor         # hull vertices, for the support function
    grid_lo: torch.Tensor          # nearest-sample grid over the target's box + margin
    grid_g: float
    grid_dims: torch.Tensor
    cell_targets: torch.Tensor     # (cells, 8) nearest samples of each cell centre
    face_normals: np.ndarray       # (F, 3) directions of the target's flat faces


_TARGETS: dict = {}


def clear_target_cache() -> None:
    _TARGETS.clear()


def target_model(target: np.ndarray, planes: np.ndarray | None, cfg: dict, device: torch.device) -> TargetModel:
    key = (hash(np.ascontiguousarray(target).tobytes()), None if planes is None else np.asarray(planes).tobytes(),
           cfg["max_target_points"], cfg["grid_cells"], str(device))
    if key in _TARGETS:
        return _TARGETS[key]
    T = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)
    hull = shape.convex_hull(target)
    target_p = thin(target, int(cfg["max_target_points"]))
    normals = surface_normals(target_p)
    lo, hi = target.min(0), target.max(0)
    margin = 0.15 * float((hi - lo).max())
    lo, hi = lo - margin, hi + margin
    g = (float(np.prod(hi - lo)) / float(cfg["grid_cells"])) ** (1 / 3)
    dims = np.maximum(np.ceil((hi - lo) / g).astype(int) + 1, 2)
    axes = [lo[i] + g * np.arange(dims[i]) for i in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    _, nn_idx = shape.nearest_sq(centres, target_p, k=8)
    model = TargetModel(
        hull=hull, points=T(target_p), normals=T(normals), radius=0.75 * math.sqrt(hull.area / len(target_p)),
        vertices=T(hull.vertices), grid_lo=T(lo), grid_g=g, grid_dims=torch.as_tensor(dims, device=device),
        cell_targets=torch.as_tensor(nn_idx, dtype=torch.long, device=device),
        face_normals=face_directions(target_p, normals, planes))
    if len(_TARGETS) >= 4:
        _TARGETS.pop(next(iter(_TARGETS)))
    _TARGETS[key] = model
    return model


def face_directions(points: np.ndarray, normals: np.ndarray, planes: np.ndarray | None) -> np.ndarray:
    """Directions of the target's flat faces: the given planes, or the
    sample normals binned on a sphere and averaged."""
    if planes is not None and len(planes):
        n = np.asarray(planes, dtype=float)[:, :3]
        return n / np.linalg.norm(n, axis=1, keepdims=True)
    nrm = np.array(normals, dtype=float)
    inward = ((points - points.mean(0)) * nrm).sum(1) < 0
    nrm[inward] *= -1
    bins = fibonacci_sphere(2000)
    which = np.argmax(nrm @ bins.T, axis=1)
    counts = np.bincount(which, minlength=len(bins))
    chosen: list[np.ndarray] = []
    min_count = max(5, int(0.01 * len(nrm)))
    cos_merge = math.cos(math.radians(10))
    for b in np.argsort(-counts)[:200]:
        if counts[b] < min_count:
            break
        m = nrm[(nrm @ bins[b]) > cos_merge].mean(0)
        m /= np.linalg.norm(m)
        if all(float(m @ c) < cos_merge for c in chosen):
            chosen.append(m)
    return np.array(chosen) if chosen else np.zeros((0, 3))


class Problem:
    """Everything that depends only on the observed cloud and the target."""

    def __init__(self, cloud: np.ndarray, target: np.ndarray, cfg: dict, device: torch.device | str = "cpu",
                 target_planes: np.ndarray | None = None, overcut_ok: bool = False):
        self.cfg = cfg
        self.device = dev = torch.device(device)
        cloud, target, self.overcut_mm = self._validate(cloud, target, cfg, overcut_ok)
        self.k_c = float(cfg["k_c"])
        self.tol = float(cfg["target_tolerance_mm"])
        tm = self.tm = target_model(target, target_planes, cfg, dev)
        self.target, self.target_normals_p, self.target_r = tm.points, tm.normals, tm.radius
        self.target_vertices, self.target_normals = tm.vertices, tm.face_normals
        self.target_np = tm.points.double().cpu().numpy()

        cloud_p = thin(cloud, int(cfg["max_cloud_points"]))
        self.hull = hull = shape.convex_hull(cloud_p)
        self.cloud_np = cloud_p
        self.rho = len(cloud_p) / hull.area   # cloud points per mm^2 of surface
        T = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=dev)
        self.cloud = T(cloud_p)
        self.hull_vertices = T(hull.vertices)
        self.hull_edges = torch.as_tensor(hull.edges(), dtype=torch.long, device=dev)

        # Distances are to the sampled *surfaces* (docs/gcsp.md): the normal
        # offset to the nearest sample's tangent plane, plus how far beyond the
        # sample's own patch (radius ~ spacing) the point lies along it. On
        # discrete samples alone the Chamfer's floor depends on how two sample
        # grids happen to line up, by as much as the effects being compared.
        cloud_normals = T(surface_normals(cloud_p))
        cloud_r = 0.75 * math.sqrt(hull.area / len(cloud_p))
        _, idx = shape.nearest_sq(cloud_p, self.target_np)
        self.d_cloud = surface_d2(self.cloud, self.target[idx[:, 0]], self.target_normals_p[idx[:, 0]], self.target_r)
        # target -> cloud: the k nearest cloud samples of each target point
        d2, idx = shape.nearest_sq(self.target_np, cloud_p, k=int(cfg["knn"]))
        self.knn_idx = torch.as_tensor(idx, dtype=torch.long, device=dev)
        self.knn_d2 = surface_d2(self.target[:, None, :], self.cloud[self.knn_idx], cloud_normals[self.knn_idx], cloud_r)
        self.knn_far = T(d2[:, -1])     # beyond the list: at least this far

        # the hull's signed distance on a grid over its bounds (+ margin)
        lo, hi = hull.vertices.min(0), hull.vertices.max(0)
        g = (float(np.prod(hi - lo)) / float(cfg["grid_cells"])) ** (1 / 3)
        lo, hi = lo - 2 * g, hi + 2 * g
        dims = np.maximum(np.ceil((hi - lo) / g).astype(int) + 1, 2)
        self.grid_lo, self.grid_g, self.grid_dims = T(lo), g, torch.as_tensor(dims, device=dev)
        axes = [T(lo[i] + g * np.arange(dims[i])) for i in range(3)]
        centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        planes = T(bounding_planes(hull))
        sdf = torch.empty(len(centres), dtype=torch.float32, device=dev)
        for s in range(0, len(centres), 8192):   # chunks: cells x facets at once would be large
            sdf[s:s + 8192] = (centres[s:s + 8192] @ planes[:, :3].T - planes[:, 3]).max(dim=1).values
        self.sdf_grid = sdf.reshape(*dims.tolist())[None, None]    # (1, 1, nx, ny, nz)

        # interior samples for V, each with its inside fraction
        gv = (hull.volume / float(cfg["volume_samples"])) ** (1 / 3)
        axes = [T(np.arange(lo[i] + gv / 2, hi[i], gv)) for i in range(3)]
        pts = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, 3)
        sd = (pts @ planes[:, :3].T - planes[:, 3]).max(dim=1).values
        keep = sd < gv
        self.vol_pts = pts[keep]
        self.vol_w = (0.5 - sd[keep] / gv).clamp(0.0, 1.0)
        self.vol_g = gv
        self.evaluations = 0

    @staticmethod
    def _validate(cloud: np.ndarray, target: np.ndarray, cfg: dict,
                  overcut_ok: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
        """The inputs as float64 arrays, and how far the target sticks out of
        the cloud's bounds (mm, 0 within fit_tolerance_mm). A fresh part's
        target must fit (else the target or its frame is wrong); a part
        already ground (``overcut_ok``) may have been cut below it, and the
        planner plans on for what is left above it."""
        for name, arr in (("cloud", cloud), ("target", target)):
            arr = np.asarray(arr)
            if arr.ndim != 2 or arr.shape[1] != 3:
                raise PlanError(f"{name}: expected an (N, 3) array, got shape {arr.shape}")
            if len(arr) == 0:
                raise PlanError(f"{name}: empty")
            if not np.isfinite(arr).all():
                raise PlanError(f"{name}: contains NaN or inf")
            if len(arr) < 10:
                raise PlanError(f"{name}: {len(arr)} points, too few to describe a solid (need at least 10)")
        cloud = np.asarray(cloud, dtype=np.float64)
        target = np.asarray(target, dtype=np.float64)
        lo, hi = cloud.min(0), cloud.max(0)
        tol = float(cfg["fit_tolerance_mm"])
        out = np.maximum(lo - target, target - hi).max(axis=1)
        overcut = float(out.max()) if (out > tol).any() else 0.0
        if overcut and (not overcut_ok or overcut > float(cfg["overcut_max_mm"])):
            raise PlanError(
                f"target does not fit inside the workpiece: {int((out > tol).sum())} of {len(target)} target "
                f"points lie outside the cloud's bounds by more than {tol} mm (up to {out.max():.2f} mm); "
                f"cloud bounds {lo.round(2).tolist()}..{hi.round(2).tolist()}, target bounds "
                f"{target.min(0).round(2).tolist()}..{target.max(0).round(2).tolist()}"
                + (f"; more than overcut_max_mm {cfg['overcut_max_mm']} below it on a ground part" if overcut_ok else ""))
        for name, arr in (("cloud", cloud), ("target", target)):
            span = arr.max(0) - arr.min(0)
            if (span < 1e-3).any():
                raise PlanError(f"{name}: flat (extent {span.round(4).tolist()} mm): it spans no volume")
        return cloud, target, overcut

    # -- lookups
    def _norm_coords(self, p: torch.Tensor) -> torch.Tensor:
        rel = (p - self.grid_lo) / (self.grid_g * (self.grid_dims - 1).to(p.dtype)) * 2 - 1
        return rel.flip(-1)   # grid_sample wants (W, H, D) = (z, y, x) order

    def hull_sdf(self, p: torch.Tensor) -> torch.Tensor:
        shape_ = p.shape[:-1]
        grid = self._norm_coords(p.reshape(1, 1, 1, -1, 3))
        out = F.grid_sample(self.sdf_grid, grid, mode="bilinear", padding_mode="border", align_corners=True)
        return out.reshape(shape_)

    def target_d2(self, p: torch.Tensor) -> torch.Tensor:
        """Squared distance to the target surface, from the cell's 8 nearest samples."""
        tm = self.tm
        idx = torch.round((p - tm.grid_lo) / tm.grid_g).long()
        dims = tm.grid_dims
        idx = torch.minimum(idx.clamp(min=0), dims - 1)
        flat = (idx[..., 0] * dims[1] + idx[..., 1]) * dims[2] + idx[..., 2]
        cand = tm.cell_targets[flat]                             # (..., 8)
        return surface_d2(p[..., None, :], self.target[cand], self.target_normals_p[cand], self.target_r).min(-1).values

    def support(self, n: torch.Tensor) -> torch.Tensor:
        """max over the target of n.t: a cut at x >= this removes no target."""
        return (n @ self.target_vertices.T).max(dim=-1).values

    def cloud_extent(self, n: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        s = n @ self.hull_vertices.T
        return s.min(dim=-1).values, s.max(dim=-1).values

    # -- faces
    def _face(self, n: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Cut-face samples (B, G*G, 3), inside-the-hull mask, weight per sample."""
        G = int(self.cfg["face_samples"])
        u, w = plane_basis_t(n)                                     # (B, 3)
        sv = self.hull_vertices @ n.T - x                            # (Nv, B)
        e = self.hull_edges
        si, sj = sv[e[:, 0]], sv[e[:, 1]]                            # (E, B)
        cross = (si * sj) < 0
        t = (si / torch.where(cross, si - sj, torch.ones_like(si))).clamp(0, 1)
        vi, vj = self.hull_vertices[e[:, 0]], self.hull_vertices[e[:, 1]]   # (E, 3)
        pts = vi[:, None] + t[..., None] * (vj - vi)[:, None]       # (E, B, 3)
        pu, pw = (pts * u).sum(-1), (pts * w).sum(-1)               # (E, B)
        big = torch.tensor(1e9, dtype=pu.dtype, device=pu.device)
        umin = torch.where(cross, pu, big).min(0).values
        umax = torch.where(cross, pu, -big).max(0).values
        wmin = torch.where(cross, pw, big).min(0).values
        wmax = torch.where(cross, pw, -big).max(0).values
        has = cross.any(0)
        umin, umax = torch.where(has, umin, 0), torch.where(has, umax, 0)
        wmin, wmax = torch.where(has, wmin, 0), torch.where(has, wmax, 0)
        frac = (torch.arange(G, dtype=n.dtype, device=n.device) + 0.5) / G
        a = umin[:, None] + (umax - umin)[:, None] * frac           # (B, G)
        b = wmin[:, None] + (wmax - wmin)[:, None] * frac
        grid = (x[:, None, None, None] * n[:, None, None, :]
                + a[:, :, None, None] * u[:, None, None, :]
                + b[:, None, :, None] * w[:, None, None, :]).reshape(len(n), G * G, 3)
        inside = (self.hull_sdf(grid) <= 0) & has[:, None]
        weight = (umax - umin) * (wmax - wmin) / (G * G) * self.rho
        return grid, inside, weight

    # -- scoring
    @torch.no_grad()
    def evaluate(self, normals: torch.Tensor, offsets: torch.Tensor) -> Terms:
        """Score B sequences: normals (B, H, 3) unit, offsets (B, H) mm."""
        B, H = offsets.shape
        n, x = normals.to(self.device, torch.float32), offsets.to(self.device, torch.float32)
        self.evaluations += B
        s_cloud = torch.einsum("bhc,dc->bhd", n, self.cloud)                  # (B, H, D)
        below = s_cloud <= x[..., None]
        faces = [self._face(n[:, i], x[:, i]) for i in range(H)]
        face_d2 = [self.target_d2(f[0]) for f in faces]                       # (B, G2)
        # n_l . (face i samples) for every pair, to clip faces by the other cuts
        face_s = [[(faces[i][0] * n[:, l, None, :]).sum(-1) for l in range(H)] for i in range(H)]
        gap = torch.einsum("bhc,mc->bhm", n, self.target) - x[..., None]     # (B, H, M)
        proj = [self.target[None] - gap[:, i, :, None] * n[:, i, None, :] for i in range(H)]
        proj_in = [self.hull_sdf(p) <= 0 for p in proj]
        proj_s = [[(proj[i] * n[:, l, None, :]).sum(-1) for l in range(H)] for i in range(H)]
        vol_s = torch.einsum("bhc,qc->bhq", n, self.vol_pts)                  # (B, H, Q)
        gv = self.vol_g
        kept_prev = torch.ones(B, s_cloud.shape[-1], dtype=torch.bool, device=self.device)
        occ_prev = self.vol_w.expand(B, -1)
        inf = torch.tensor(float("inf"), device=self.device)
        out = {k: [] for k in ("chamfer", "removal", "volume", "height", "lead", "forward", "backward")}
        for j in range(H):
            # removal of cut j from O_j (before it)
            lead = torch.where(kept_prev, s_cloud[:, j], -inf).max(-1).values
            for i in range(j):
                present = faces[i][1] & torch.stack([face_s[i][l] <= x[:, l, None] + 1e-4
                                                     for l in range(j) if l != i] or
                                                    [torch.ones_like(faces[i][1])]).all(0)
                lead = torch.maximum(lead, torch.where(present, face_s[i][j], -inf).max(-1).values)
            height = (lead - x[:, j]).clamp(min=0)
            frac = ((vol_s[:, j] - x[:, j, None]) / gv + 0.5).clamp(0, 1)
            volume = (occ_prev * frac).sum(-1) * gv ** 3
            removal = torch.where(height > 1e-3, self.k_c * volume / height.clamp(min=1e-3),
                                  torch.zeros_like(volume))
            occ_prev = occ_prev * (1 - frac)
            # the shape after cut j: kept cloud + faces 0..j clipped by the other cuts
            kept = kept_prev & below[:, j]
            sum1 = (kept * self.d_cloud).sum(-1)
            cnt1 = kept.sum(-1).to(torch.float32)
            d_t = torch.where(kept[:, self.knn_idx], self.knn_d2, inf).min(-1).values   # (B, M)
            d_t = torch.where(torch.isinf(d_t), self.knn_far, d_t)
            for i in range(j + 1):
                others = [l for l in range(j + 1) if l != i]
                present = faces[i][1]
                p_in = proj_in[i]
                for l in others:
                    present = present & (face_s[i][l] <= x[:, l, None] + 1e-4)
                    p_in = p_in & (proj_s[i][l] <= x[:, l, None] + 1e-4)
                w = faces[i][2][:, None]
                sum1 = sum1 + (w * present * face_d2[i]).sum(-1)
                cnt1 = cnt1 + (w * present).sum(-1)
                d_t = torch.minimum(d_t, torch.where(p_in, gap[:, i] ** 2, inf))
            forward, backward = sum1 / cnt1.clamp(min=1e-9), d_t.mean(-1)
            chamfer = forward + backward
            kept_prev = kept
            for k, v in (("chamfer", chamfer), ("removal", removal), ("volume", volume),
                         ("height", height), ("lead", lead), ("forward", forward), ("backward", backward)):
                out[k].append(v)
        st = {k: torch.stack(v, dim=1) for k, v in out.items()}
        cost = (st["chamfer"] + st["removal"]).mean(1)
        return Terms(cost=cost, **st)

    def evaluate_batched(self, normals: torch.Tensor, offsets: torch.Tensor) -> Terms:
        bs = int(self.cfg["batch"])
        parts = [self.evaluate(normals[s:s + bs], offsets[s:s + bs]) for s in range(0, len(offsets), bs)]
        return Terms(**{k: torch.cat([getattr(p, k) for p in parts]) for k in Terms.__dataclass_fields__})

    def current_error(self) -> float:
        """The model's d_CD(O_k, target), before any cut."""
        return float(self.d_cloud.mean() + self.knn_d2.min(-1).values.mean())

    # -- candidate limits
    def clamp_angles(self, theta: torch.Tensor, psi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        t0, t1 = (math.radians(v) for v in self.cfg["theta_range_deg"])
        p0, p1 = (math.radians(v) for v in self.cfg["psi_range_deg"])
        return theta.clamp(t0, t1), psi.clamp(p0, p1)

    def within_limits(self, n: torch.Tensor) -> torch.Tensor:
        theta, psi = angles_from_normals(n)
        t0, t1 = (math.radians(v) for v in self.cfg["theta_range_deg"])
        p0, p1 = (math.radians(v) for v in self.cfg["psi_range_deg"])
        eps = 1e-6
        return (theta >= t0 - eps) & (theta <= t1 + eps) & (psi >= p0 - eps) & (psi <= p1 + eps)

    def place(self, n: torch.Tensor, depth: torch.Tensor | float = 0.0) -> torch.Tensor:
        """Offsets x for normals n: ``depth`` above the target's support
        (>= -tolerance), inside the cloud's extent along n."""
        lo, hi = self.cloud_extent(n)
        x = self.support(n) + torch.as_tensor(depth, dtype=n.dtype, device=n.device).clamp(min=-self.tol)
        return torch.minimum(torch.maximum(x, lo), hi)


# --- the search ----------------------------------------------------------------

@dataclass
class Plan:
    planes: np.ndarray        # (H, 3) [theta, psi, x]
    chamfer: np.ndarray       # (H,)
    removal: np.ndarray       # (H,)
    volume: np.ndarray        # (H,)
    height: np.ndarray        # (H,)
    lead: np.ndarray          # (H,) leading face before each cut (for Gamma_sur^-1)
    cost: float
    initial_error: float      # the model's d_CD of the current shape
    evaluations: int
    plan_s: float
    device: str
    extra: dict = field(default_factory=dict)

    @property
    def predicted_error(self) -> float:
        return float(self.chamfer[-1])


def _nms(normals: torch.Tensor, order: torch.Tensor, k: int, min_deg: float) -> list[int]:
    """Best-first indices, skipping any within ``min_deg`` of a chosen one."""
    cos = math.cos(math.radians(min_deg))
    normals = normals.cpu()   # a few hundred scalar reads: not worth a GPU round trip each
    chosen: list[int] = []
    for i in order.tolist():
        if all(float(normals[i] @ normals[c]) < cos for c in chosen):
            chosen.append(i)
            if len(chosen) == k:
                break
    return chosen


def _candidate_normals(problem: Problem, n_fib: int) -> torch.Tensor:
    fib = fibonacci_sphere(2 * n_fib)
    cand = np.concatenate([problem.target_normals, fib[fib[:, 0] >= -1e-9]])
    n = torch.as_tensor(cand, dtype=torch.float32, device=problem.device)
    return n[problem.within_limits(n)]


def _useful(problem: Problem, n: torch.Tensor) -> torch.Tensor:
    """Normals whose target-touching cut removes something."""
    _, hi = problem.cloud_extent(n)
    return problem.place(n) < hi - 1e-3


def _sequences(problem: Problem, first: torch.Tensor, pool: torch.Tensor, H: int, beam: int
               ) -> tuple[torch.Tensor, torch.Tensor, Terms]:
    """Beam search over sequences of cuts, each touching the target: the
    first cut from ``first``, every later one from ``pool``; the best
    ``beam`` prefixes are extended at each depth."""
    dirs = torch.cat([first, pool])
    seqs = torch.arange(len(first), device=problem.device)[:, None]
    later = torch.arange(len(first), len(dirs), device=problem.device)
    for depth in range(1, H):
        a = seqs.repeat_interleave(len(later), 0)
        b = later.repeat(len(seqs))[:, None]
        ext = torch.cat([a, b], 1)
        # the same direction twice is a no-op
        same = (dirs[ext[:, -1:]] * dirs[ext[:, :-1]]).sum(-1) > 1 - 1e-6
        ext = ext[~same.any(1)]
        if depth < H - 1:
            terms = problem.evaluate_batched(dirs[ext], problem.place(dirs[ext]))
            seqs = ext[torch.argsort(terms.cost)[:beam]]
        else:
            seqs = ext
    n = dirs[seqs]
    x = problem.place(n)
    return n, x, problem.evaluate_batched(n, x)


def _cem(problem: Problem, theta: torch.Tensor, psi: torch.Tensor, depth: torch.Tensor, sigma: list[float],
         population: int, iterations: int, gen: torch.Generator, best_cost: float | None = None):
    """Cross-entropy refinement around one sequence (angles and depth above the
    target). Returns the best (normals, offsets, terms index-0 view)."""
    dev = problem.device
    H = len(theta)
    mean = torch.stack([theta, psi, depth], -1)                     # (H, 3)
    std = torch.tensor([math.radians(sigma[0]), math.radians(sigma[1]), sigma[2]], device=dev).expand(H, 3).clone()
    n0 = normals_from_angles(theta, psi)[None]
    x0 = problem.place(n0, depth[None])
    best = (n0, x0, problem.evaluate(n0, x0))
    n_elite = max(2, population // 8)
    for _ in range(iterations):
        z = torch.randn(population, H, 3, generator=gen, device="cpu").to(dev)
        smp = mean + z * std
        th, ps = problem.clamp_angles(smp[..., 0], smp[..., 1])
        dep = smp[..., 2].clamp(min=-problem.tol)
        n = normals_from_angles(th, ps)
        x = problem.place(n, dep)
        terms = problem.evaluate_batched(n, x)
        order = torch.argsort(terms.cost)
        if float(terms.cost[order[0]]) < float(best[2].cost[0]):
            i = order[:1]
            best = (n[i], x[i], Terms(**{k: getattr(terms, k)[i] for k in Terms.__dataclass_fields__}))
        elite = torch.stack([th, ps, x - problem.support(n)], -1)[order[:n_elite]]
        mean = elite.mean(0)
        std = elite.std(0).clamp(min=1e-4) * 0.7 + std * 0.3
    return best


def _finish(problem: Problem, n: torch.Tensor, x: torch.Tensor, terms: Terms, t0: float, extra: dict) -> Plan:
    theta, psi = angles_from_normals(n[0])
    planes = torch.stack([theta, psi, x[0]], -1).double().cpu().numpy()
    g = lambda k: getattr(terms, k)[0].double().cpu().numpy()
    return Plan(planes=planes, chamfer=g("chamfer"), removal=g("removal"), volume=g("volume"),
                height=g("height"), lead=g("lead"), cost=float(terms.cost[0]),
                initial_error=problem.current_error(), evaluations=problem.evaluations,
                plan_s=time.perf_counter() - t0, device=str(problem.device), extra=extra)


def _best(candidates: list[tuple[torch.Tensor, torch.Tensor, Terms]]):
    return min(candidates, key=lambda c: float(c[2].cost[0]))


def _pick(n: torch.Tensor, x: torch.Tensor, terms: Terms, i: torch.Tensor):
    return n[i], x[i], Terms(**{k: getattr(terms, k)[i] for k in Terms.__dataclass_fields__})


def search(problem: Problem, H: int, seed: int, directions: int, candidates: int, first: int, refine_starts: int,
           population: int, iterations: int, margin: float) -> tuple[torch.Tensor, torch.Tensor, Terms]:
    cfg = problem.cfg
    gen = torch.Generator().manual_seed(int(seed))
    cand = _candidate_normals(problem, directions)
    cand = cand[_useful(problem, cand)]
    if len(cand) == 0:   # nothing left to remove within the limits: the best is a no-op
        n = normal_t(problem, [1.0, 0.0, 0.0]).expand(1, H, 3)
        _, hi = problem.cloud_extent(n)
        return n, hi, problem.evaluate(n, hi)
    singles = problem.evaluate_batched(cand[:, None], problem.place(cand[:, None]))
    order = torch.argsort(singles.cost)
    suppress = float(cfg["suppress_deg"])
    top = _nms(cand, order, candidates, suppress)
    firsts = cand[top[:first]]
    # Later cuts also from every target face: one face can dominate the single
    # cuts' ranking (all of the best singles are variants of it), while the
    # best second cut is the one that looked small alone.
    faces = torch.as_tensor(problem.target_normals, dtype=cand.dtype, device=cand.device).reshape(-1, 3)
    faces = faces[problem.within_limits(faces)] if len(faces) else faces
    faces = faces[_useful(problem, faces)] if len(faces) else faces
    pool = torch.cat([faces, cand[top]])
    keep = _nms(pool, torch.arange(len(pool), device=pool.device), len(pool), 1.0)
    pool = pool[keep]
    if H == 1 or len(pool) < 2:   # one useful direction: later cuts repeat it (no-ops)
        n = cand[top][:, None].expand(-1, H, 3)
        x = problem.place(n)
        terms = problem.evaluate_batched(n, x)
    else:
        n, x, terms = _sequences(problem, firsts, pool, H, beam=len(firsts))
    order = torch.argsort(terms.cost)
    candidate = _pick(n, x, terms, order[:1])
    refined = []
    for r in order[:refine_starts].tolist():
        th, ps = angles_from_normals(n[r])
        depth = x[r] - problem.support(n[r])
        refined.append(_cem(problem, th, ps, depth, cfg["refine_sigma"], population, iterations, gen))
    if not refined:
        return candidate
    # A sequence of cuts touching the target along its face normals is the
    # geometric answer; the refinement replaces it only when clearly better,
    # not when it fits the observation's noise (docs/gcsp.md).
    best = _best(refined)
    keep_if = float(candidate[2].cost[0]) * (1.0 - margin)
    return best if float(best[2].cost[0]) < keep_if else candidate


def normal_t(problem: Problem, v: list[float]) -> torch.Tensor:
    return torch.tensor(v, dtype=torch.float32, device=problem.device)


def plan(problem: Problem, horizon: int | None = None, seed: int = 0) -> Plan:
    """The fast search (the service's default)."""
    t0 = time.perf_counter()
    cfg = problem.cfg
    H = int(horizon or cfg["horizon"])
    with torch_threads(int(cfg["threads"])):
        n, x, terms = search(problem, H, seed, int(cfg["directions"]), int(cfg["candidates"]),
                             int(cfg["first_candidates"]), int(cfg["refine_starts"]), int(cfg["refine_population"]),
                             int(cfg["refine_iterations"]), float(cfg["refine_margin"]))
    return _finish(problem, n, x, terms, t0, {"search": "fast"})


def reference_plan(problem: Problem, horizon: int | None = None, seed: int = 0, scale: int = 8) -> Plan:
    """A much longer search for the benchmark: ``scale`` times the directions,
    three times the candidates (all their ordered pairs), many more refinement
    starts, populations and iterations, plus CEM runs from broad random starts."""
    t0 = time.perf_counter()
    cfg = problem.cfg
    H = int(horizon or cfg["horizon"])
    with torch_threads(int(cfg["threads"])):
        results = [search(problem, H, seed, scale * int(cfg["directions"]), 3 * int(cfg["candidates"]),
                          3 * int(cfg["candidates"]), 4 * int(cfg["refine_starts"]), scale * int(cfg["refine_population"]),
                          3 * int(cfg["refine_iterations"]), margin=0.0)]
        gen = torch.Generator().manual_seed(int(seed) + 1)
        t0r, t1r = (math.radians(v) for v in cfg["theta_range_deg"])
        p0r, p1r = (math.radians(v) for v in cfg["psi_range_deg"])
        for _ in range(scale // 2):
            th = torch.rand(H, generator=gen) * (t1r - t0r) + t0r
            ps = torch.rand(H, generator=gen) * (p1r - p0r) + p0r
            results.append(_cem(problem, th.to(problem.device), ps.to(problem.device),
                                torch.zeros(H, device=problem.device), [30.0, 30.0, 2.0],
                                scale * int(cfg["refine_population"]), 6 * int(cfg["refine_iterations"]), gen))
    n, x, terms = _best(results)
    return _finish(problem, n, x, terms, t0, {"search": "reference"})


def cem_plan(problem: Problem, horizon: int | None = None, seed: int = 0, starts: int = 2, population: int = 48,
             iterations: int = 3) -> Plan:
    """Plain CEM from broad random starts, without the target's face
    normals: the baseline the search is compared with (docs/gcsp.md)."""
    t0 = time.perf_counter()
    cfg = problem.cfg
    H = int(horizon or cfg["horizon"])
    gen = torch.Generator().manual_seed(int(seed))
    t0r, t1r = (math.radians(v) for v in cfg["theta_range_deg"])
    p0r, p1r = (math.radians(v) for v in cfg["psi_range_deg"])
    results = []
    with torch_threads(int(cfg["threads"])):
        for _ in range(starts):
            th = torch.rand(H, generator=gen) * (t1r - t0r) + t0r
            ps = torch.rand(H, generator=gen) * (p1r - p0r) + p0r
            results.append(_cem(problem, th.to(problem.device), ps.to(problem.device),
                                torch.zeros(H, device=problem.device), [30.0, 30.0, 2.0], population, iterations, gen))
    n, x, terms = _best(results)
    return _finish(problem, n, x, terms, t0, {"search": "cem"})


def make_problem(cloud: np.ndarray, target: np.ndarray, cfg: dict, target_planes: np.ndarray | None = None,
                 overcut_ok: bool = False) -> Problem:
    with torch_threads(int(cfg["threads"])):
        try:
            return Problem(cloud, target, cfg, pick_device(cfg["device"]), target_planes, overcut_ok)
        except shape.ShapeError as exc:   # e.g. a cloud on one tilted plane: no solid to cut
            raise PlanError(str(exc)) from None


def exact_terms(cloud: np.ndarray, target: np.ndarray, planes: np.ndarray, cfg: dict) -> dict:
    """The cost terms of a plan recomputed with the exact cutting model
    (shared.shape: convex clipping of the full cloud, hull volumes, Chamfer on
    all points): what the reply reports."""
    k_c = float(cfg["k_c"])
    o = np.asarray(cloud, dtype=np.float64)
    out = {"chamfer": [], "removal": [], "volume": [], "height": [], "lead": []}
    for c in np.asarray(planes, dtype=np.float64):
        n = normal(c[0], c[1])
        out["lead"].append(float((o @ n).max()))
        cu = shape.cut(o, c)
        o = cu.next
        out["chamfer"].append(shape.chamfer(o, target))
        out["volume"].append(cu.volume_removed)
        out["height"].append(cu.height)
        out["removal"].append(k_c * cu.volume_removed / cu.height if cu.height > 1e-3 else 0.0)
    out = {k: np.array(v) for k, v in out.items()}
    out["cost"] = float(np.mean(out["chamfer"] + out["removal"]))
    return out


def plan_update(cloud: np.ndarray, target: np.ndarray, cfg: dict, horizon: int | None = None, seed: int = 0,
                target_planes: np.ndarray | None = None, overcut_ok: bool = False) -> Plan:
    """One GCSP update as the service runs it: precompute, search, and report
    the chosen plan's terms with the exact model. ``plan_s`` covers it all."""
    t0 = time.perf_counter()
    with torch_threads(int(cfg["threads"])):
        problem = make_problem(cloud, target, cfg, target_planes, overcut_ok)
        p = plan(problem, horizon, seed)
    p.extra["overcut_mm"] = problem.overcut_mm
    exact = exact_terms(cloud, target, p.planes, cfg)
    p.extra.update(model_chamfer=p.chamfer.tolist(), model_removal=p.removal.tolist(), model_cost=p.cost)
    p.chamfer, p.removal, p.volume, p.height, p.lead = (exact[k] for k in ("chamfer", "removal", "volume", "height", "lead"))
    p.extra["exact_cost"] = exact["cost"]
    p.plan_s = time.perf_counter() - t0
    return p
