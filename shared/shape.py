"""Shape error and the geometric cutting model on point clouds.

Shared by vision, gcsp, the sequencer and the experiments. Units: mm, frame P.

- ``chamfer(a, b)``: the paper's shape error (error): the squared, symmetric,
  mean Chamfer discrepancy between two point clouds (mm^2).
- ``cut(points, plane)``: the geometric cutting model (geome). G_O is
  ``cut(...).next`` and G_r is ``cut(...).removed``: the plane
  c = [theta, psi, x] removes material with n.p > x. Both clouds get points on
  the new cut face, sampled inside the cloud's convex hull on the plane and
  including the exact corners of that cross-section; without them the next
  shape's cloud would have a hole where the face is and its Chamfer to the
  target would be badly wrong.
- ``removal(points, plane)``: the removed volume V (mm^3) and the vertical
  height h (mm) of the removal shape: its extent along n, from the plane to
  the leading face (what the belt has to grind through).

The solid a surface cloud stands for is taken as its convex hull: a convex
part cut by planes stays convex, so for the shipped workpieces (boxes and
cylinders) the hull is the solid itself. Volumes are hull volumes, which
makes V(O) = V(next) + V(removed) hold to rounding.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import normal


class ShapeError(ValueError):
    """A cloud the cutting model cannot work with (empty, NaN, flat)."""


def _check_cloud(name: str, points: np.ndarray, min_points: int = 1) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ShapeError(f"{name}: expected an (N, 3) array, got shape {points.shape}")
    if len(points) < min_points:
        raise ShapeError(f"{name}: {len(points)} points, need at least {min_points}")
    if not np.isfinite(points).all():
        raise ShapeError(f"{name}: contains NaN or inf")
    return points


# --- nearest neighbours and the Chamfer discrepancy ---------------------------

def nearest_sq(query: np.ndarray, ref: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Squared distances (N, k) and indices (N, k) of the k nearest ``ref``
    points of each ``query`` point, nearest first (a KD-tree, open3d)."""
    import open3d as o3d
    ref = np.ascontiguousarray(ref, dtype=np.float64)
    query = np.ascontiguousarray(query, dtype=np.float64)
    k = min(k, len(ref))
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(ref))
    nns.knn_index()
    idx, d2 = nns.knn_search(o3d.core.Tensor(query), k)
    return d2.numpy(), idx.numpy()


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Squared symmetric mean Chamfer discrepancy (error), mm^2:
    mean_a min_b |a-b|^2 + mean_b min_a |a-b|^2."""
    a = _check_cloud("a", a)
    b = _check_cloud("b", b)
    return float(nearest_sq(a, b)[0].mean() + nearest_sq(b, a)[0].mean())


# --- convex hull ------------------------------------------------------------

@dataclass
class Hull:
    """The convex hull of a cloud: vertices, triangles and the outward facet
    planes [n, d] (inside: n.p <= d)."""
    vertices: np.ndarray      # (V, 3)
    triangles: np.ndarray     # (F, 3) indices into vertices
    planes: np.ndarray        # (F, 4) unit outward normal, offset
    volume: float             # mm^3
    area: float               # mm^2
    facet_areas: np.ndarray   # (F,) mm^2, one per plane

    def signed_distance(self, p: np.ndarray) -> np.ndarray:
        """max over facets of n.p - d: <= 0 inside; exact distance outside
        near a facet, exact (negated) distance inside."""
        p = np.asarray(p, dtype=np.float64)
        return (p @ self.planes[:, :3].T - self.planes[:, 3]).max(axis=1)

    def contains(self, p: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        return self.signed_distance(p) <= tol

    def edges(self) -> np.ndarray:
        """Unique vertex pairs (E, 2) of the triangle edges."""
        t = self.triangles
        e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
        e.sort(axis=1)
        return np.unique(e, axis=0)


def convex_hull(points: np.ndarray) -> Hull:
    """Convex hull (qhull through open3d); ShapeError for clouds that span
    no volume."""
    import open3d as o3d
    points = _check_cloud("cloud", points, min_points=4)
    span = points.max(0) - points.min(0)
    if (span < 1e-6).any():
        raise ShapeError(f"cloud: flat (extent {span.round(6).tolist()} mm): it spans no volume")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    try:
        mesh, _ = pcd.compute_convex_hull(joggle_inputs=False)
    except RuntimeError as exc:  # qhull: coplanar or otherwise degenerate input
        raise ShapeError(f"cloud: no convex hull ({str(exc).splitlines()[0]})") from None
    v = np.asarray(mesh.vertices)
    t = np.asarray(mesh.triangles)
    if len(t) < 4:
        raise ShapeError("cloud: no convex hull (degenerate)")
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    cross = np.cross(b - a, c - a)
    area2 = np.linalg.norm(cross, axis=1)
    keep = area2 > 1e-12
    n = cross[keep] / area2[keep, None]
    # qhull's winding is not guaranteed: orient every facet away from the centroid
    centroid = v.mean(axis=0)
    flip = ((a[keep] - centroid) * n).sum(1) < 0
    n[flip] *= -1
    d = (n * a[keep]).sum(1)
    # divergence theorem on the triangles (signed by the outward orientation)
    signed = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    orient = np.sign(((a - centroid) * cross).sum(1))
    volume = float(abs((signed * orient).sum()))
    return Hull(vertices=v, triangles=t, planes=np.column_stack([n, d]), volume=volume,
                area=float(area2.sum() / 2), facet_areas=area2[keep] / 2)


def volume(points: np.ndarray) -> float:
    """Volume (mm^3) of the solid a surface cloud stands for (its convex hull)."""
    return convex_hull(points).volume


def surface_spacing(points: np.ndarray, hull: Hull | None = None) -> float:
    """Mean point spacing of a surface cloud: sqrt(hull area / points)."""
    hull = hull or convex_hull(points)
    return math.sqrt(hull.area / len(points))


# --- the cutting model --------------------------------------------------------

def plane_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane with normal n."""
    helper = np.array([0.0, 0.0, 1.0]) if abs(n[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def section(hull: Hull, n: np.ndarray, x: float) -> np.ndarray:
    """Corners of the cross-section of the hull with the plane n.p = x, in
    order around it (K, 3); empty when the plane misses the hull."""
    s = hull.vertices @ n - x
    e = hull.edges()
    si, sj = s[e[:, 0]], s[e[:, 1]]
    crossing = (si * sj < 0)
    vi, vj = hull.vertices[e[crossing, 0]], hull.vertices[e[crossing, 1]]
    frac = (si[crossing] / (si[crossing] - sj[crossing]))[:, None]
    corners = np.concatenate([vi + frac * (vj - vi), hull.vertices[np.abs(s) < 1e-9]])
    if len(corners) < 3:
        return np.zeros((0, 3))
    u, w = plane_basis(n)
    centre = corners.mean(axis=0)
    ang = np.arctan2((corners - centre) @ w, (corners - centre) @ u)
    corners = corners[np.argsort(ang)]
    # drop duplicates (a vertex on the plane is reached through several edges)
    step = np.linalg.norm(np.diff(corners, axis=0, append=corners[:1]), axis=1)
    return corners[step > 1e-9] if (step > 1e-9).sum() >= 3 else corners


def face_samples(hull: Hull, n: np.ndarray, x: float, spacing: float) -> np.ndarray:
    """Points on the cut face (the plane n.p = x inside the hull) about
    ``spacing`` apart: a grid over the interior, its boundary, its corners."""
    corners = section(hull, n, x)
    if len(corners) < 3:
        return np.zeros((0, 3))
    u, w = plane_basis(n)
    origin = n * x
    cu, cw = (corners - origin) @ u, (corners - origin) @ w
    gu = np.arange(cu.min() + spacing / 2, cu.max(), spacing)
    gw = np.arange(cw.min() + spacing / 2, cw.max(), spacing)
    a, b = np.meshgrid(gu, gw)
    grid = origin + a.reshape(-1, 1) * u + b.reshape(-1, 1) * w
    # inside every facet except those lying in the cut plane itself
    grid = grid[hull.contains(grid, tol=1e-9)]
    boundary = [corners]
    for p, q in zip(corners, np.roll(corners, -1, axis=0)):
        steps = int(np.linalg.norm(q - p) // spacing)
        if steps > 1:
            f = np.arange(1, steps)[:, None] / steps
            boundary.append(p + f * (q - p))
    return np.concatenate([grid] + boundary)


@dataclass
class Cut:
    next: np.ndarray        # G_O: the remaining shape's cloud (kept points + face)
    removed: np.ndarray     # G_r: the removal shape's cloud (removed points + face)
    face: np.ndarray        # the cut face samples (in both)
    volume_removed: float   # V, mm^3 (hull volume of the removal shape)
    height: float           # h, mm: extent of the removal shape along n


def cut(points: np.ndarray, plane: np.ndarray | list, spacing: float | None = None) -> Cut:
    """Cut a surface cloud with c = [theta, psi, x] (removes n.p > x).
    ``spacing`` of the face samples defaults to the cloud's own spacing, so
    that the face weighs in the Chamfer mean as much as an observed face."""
    points = _check_cloud("cloud", points, min_points=4)
    theta, psi, x = (float(v) for v in plane)
    n = normal(theta, psi)
    hull = convex_hull(points)
    spacing = spacing or surface_spacing(points, hull)
    s = points @ n
    above = s > x
    if not above.any():
        return Cut(next=points, removed=np.zeros((0, 3)), face=np.zeros((0, 3)), volume_removed=0.0, height=0.0)
    face = face_samples(hull, n, x, spacing)
    removed = np.concatenate([points[above], face])
    kept = np.concatenate([points[~above], face])
    height = float(s.max() - x)
    try:
        v_removed = convex_hull(removed).volume
    except ShapeError:   # a sliver too thin for qhull: no volume to speak of
        v_removed = 0.0
    return Cut(next=kept, removed=removed, face=face, volume_removed=v_removed, height=height)


def removal(points: np.ndarray, plane: np.ndarray | list) -> tuple[float, float]:
    """(V mm^3, h mm) of the removal shape that plane c cuts off the cloud."""
    c = cut(points, plane)
    return c.volume_removed, c.height


def removal_cost(points: np.ndarray, plane: np.ndarray | list, k_c: float) -> float:
    """The removal term of (cost): eta = k_c V / h (0 when nothing is removed)."""
    v, h = removal(points, plane)
    return k_c * v / h if h > 0 else 0.0
