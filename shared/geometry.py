"""Cutting planes and the conversions between robot state and surfaces.

A cutting surface c = [theta, psi, x] is a plane in the workpiece frame P
(millimetres) with unit normal n(theta, psi) and offset x: material with
n.p > x is removed. theta turns the normal about P's Z axis, psi tilts it
toward P's Z axis; c = [0, 0, x] is the plane x = const across a part whose
free end points along +X.

World frame: the belt's working surface is X = 0, the belt runs along +Z,
the follower pushes the workpiece along +X into it. Poses are
[X, Y, Z (m), rx, ry, rz (rotation vector, rad)] of P in the world.
"""
from __future__ import annotations

import math

import numpy as np

MM = 1e-3


def normal(theta: float, psi: float) -> np.ndarray:
    return np.array([math.cos(psi) * math.cos(theta), math.cos(psi) * math.sin(theta), math.sin(psi)])


def angles(n: np.ndarray) -> tuple[float, float]:
    """Inverse of ``normal`` for a unit vector."""
    n = np.asarray(n, dtype=float) / np.linalg.norm(n)
    psi = math.asin(max(-1.0, min(1.0, n[2])))
    theta = math.atan2(n[1], n[0])
    return theta, psi


def plane_from_nd(nd: np.ndarray | list) -> np.ndarray:
    """[nx, ny, nz, d] (keep n.p <= d) -> c = [theta, psi, x] with unit n."""
    nd = np.asarray(nd, dtype=float)
    norm = np.linalg.norm(nd[:3])
    theta, psi = angles(nd[:3])
    return np.array([theta, psi, nd[3] / norm])


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    rv = np.asarray(rv, dtype=float)
    angle = float(np.linalg.norm(rv))
    if angle < 1e-12:
        return np.eye(3)
    k = rv / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def matrix_to_rotvec(r: np.ndarray) -> np.ndarray:
    cos = max(-1.0, min(1.0, (np.trace(r) - 1) / 2))
    angle = math.acos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    if abs(angle - math.pi) < 1e-6:
        # axis from the symmetric part
        m = (r + np.eye(3)) / 2
        axis = np.sqrt(np.clip(np.diag(m), 0, None))
        i = int(np.argmax(axis))
        axis[i] = math.sqrt(m[i, i])
        for j in range(3):
            if j != i:
                axis[j] = m[i, j] / axis[i]
        return axis / np.linalg.norm(axis) * angle
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * math.sin(angle))
    return w * angle


def rotation_to_belt(theta: float, psi: float) -> np.ndarray:
    """The tool rotation R (P -> world) with R n = +X: the plane faces the belt.
    The free rotation about the belt normal is chosen as the smallest turn."""
    n = normal(theta, psi)
    ex = np.array([1.0, 0.0, 0.0])
    axis = np.cross(n, ex)
    s = np.linalg.norm(axis)
    c = float(np.dot(n, ex))
    if s < 1e-12:
        return np.eye(3) if c > 0 else rotvec_to_matrix(np.array([0.0, 0.0, math.pi]))
    return rotvec_to_matrix(axis / s * math.atan2(s, c))


def surface_to_pose(plane: np.ndarray | list, lead_mm: float | None = None, clearance_mm: float = 2.0,
                    z_m: float = 0.0) -> np.ndarray:
    """Gamma_sur^-1: the follower pose that puts the plane parallel to the belt,
    with the workpiece's leading face (``lead_mm`` = max n.p of the current
    shape; the plane itself when unknown) ``clearance_mm`` before the belt."""
    theta, psi, x = (float(v) for v in plane)
    lead = x if lead_mm is None else max(float(lead_mm), x)
    r = rotation_to_belt(theta, psi)
    pose = np.zeros(6)
    pose[0] = -(lead + clearance_mm) * MM
    pose[2] = z_m
    pose[3:] = matrix_to_rotvec(r)
    return pose


def pose_to_surface(pose: np.ndarray | list) -> np.ndarray:
    """Gamma_sur: the contact plane (the belt surface X = 0 expressed in P)
    from the follower pose: c_con = [theta, psi, x]."""
    pose = np.asarray(pose, dtype=float)
    r = rotvec_to_matrix(pose[3:])
    n = r.T @ np.array([1.0, 0.0, 0.0])
    theta, psi = angles(n)
    return np.array([theta, psi, -pose[0] / MM])


def transform_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points in P (mm) -> world (mm) for a pose (m, rotation vector)."""
    r = rotvec_to_matrix(np.asarray(pose[3:], dtype=float))
    return points @ r.T + np.asarray(pose[:3], dtype=float) / MM


def inverse_transform_points(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World (mm) -> P (mm)."""
    r = rotvec_to_matrix(np.asarray(pose[3:], dtype=float))
    return (points - np.asarray(pose[:3], dtype=float) / MM) @ r
