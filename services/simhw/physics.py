"""Arm dynamics, belt contact and the removal law of the simulated cell.

Pure functions and small classes, no I/O. The 1 kHz path works on plain
floats with the math module: numpy calls on two-element arrays cost more
than the arithmetic they do.

Per controlled axis (0 = normal X, 1 = tangential Z):  m a = u + f_ext - b v,
integrated with semi-implicit Euler. Belt contact (follower only): the
leading face of the workpiece, at n.p = s (mm, frame P) with n the plane
normal that faces the belt, is at world X = X_P + s/1000; its penetration
d = X_P + s/1000 past the belt (X = 0) gives F_N = k_e d + c_e dd/dt (>= 0). Material recedes at
ds/dt = S_g F_N / (k_r A(s)), i.e. F_N = k_r Vdot / S_g, and the belt drags
with F_T = lambda F_N (plus belt noise). See docs/simhw.md for the choice of
k_r(density) and lambda(area, density).
"""
from __future__ import annotations

import math

import numpy as np

from decompgrind.shared.rotation import quat_from_rotvec, quat_mul, quat_to_rotvec


class Material:
    """The removal law of one workpiece (density rho) on one belt."""

    __slots__ = ("density", "k_r", "belt_speed", "stiffness", "damping", "_lambda_scale", "_area_gain", "_area_inv2")

    def __init__(self, material_cfg: dict, belt_cfg: dict, density: float):
        m = material_cfg
        self.density = float(density)
        excess = self.density - m["density_ref"]
        self.k_r = m["k_r"] * (1.0 + m["k_r_density_gain"] * excess)
        if self.k_r <= 0:
            raise ValueError(f"material: k_r is {self.k_r} for density {density}; it must stay positive")
        self.belt_speed = float(belt_cfg["speed_m_s"])
        self.stiffness = float(belt_cfg["stiffness_n_m"])
        self.damping = float(belt_cfg["damping_ns_m"])
        self._lambda_scale = m["lambda0"] * (1.0 + m["lambda_density_gain"] * excess)
        self._area_gain = m["lambda_area_gain"]
        self._area_inv2 = 1.0 / (m["lambda_area_mm2"] ** 2)

    def ratio(self, area_mm2: float) -> float:
        """lambda = F_T / F_N at contact area A: it grows with the area and
        saturates (a wide contact drags more per unit of normal force), so
        that a person keeping F_T constant presses less on wide, dense parts."""
        return self._lambda_scale * (1.0 + self._area_gain * (1.0 - math.exp(-area_mm2 * area_mm2 * self._area_inv2)))

    def removal_rate(self, normal_force: float) -> float:
        """Vdot (mm^3/s) removed by a normal force (N): S_g F_N / k_r."""
        return self.belt_speed * normal_force / self.k_r

    def normal_force_for(self, vdot_mm3_s: float) -> float:
        """F_N = k_r Vdot / S_g: the force a removal rate needs."""
        return self.k_r * vdot_mm3_s / self.belt_speed

    def steady_forces(self, area_mm2: float, feed_mm_s: float) -> tuple[float, float]:
        """(F_N, F_T) when a flat face of area A is fed at a constant speed."""
        fn = self.normal_force_for(area_mm2 * feed_mm_s)
        return fn, self.ratio(area_mm2) * fn

    def feed_for_tangential(self, area_mm2: float, ft: float) -> float:
        """Normal feed speed (mm/s) at which a flat face of area A sees F_T = ft."""
        fn = ft / self.ratio(area_mm2)
        return self.removal_rate(fn) / area_mm2


class Belt:
    """The abrasive belt's condition: the grit dulls with use, so the
    removal per unit of normal force (S_g in F_N = k_r Vdot / S_g) falls with
    the volume the belt has removed, from 1 toward ``wear_floor`` with the
    scale ``wear_volume_mm3`` (an exponential approach to a plateau, the
    shape belt-wear studies report); a belt change restores it."""

    __slots__ = ("floor", "scale", "start", "used")

    def __init__(self, belt_cfg: dict):
        self.floor = float(belt_cfg.get("wear_floor", 1.0))
        self.scale = float(belt_cfg.get("wear_volume_mm3", 0.0))
        self.start = float(belt_cfg.get("wear_start_mm3", 0.0))
        if not 0.0 < self.floor <= 1.0 or self.scale < 0 or self.start < 0:
            raise ValueError(f"belt: wear_floor ({self.floor}) must be in (0, 1], wear_volume_mm3 ({self.scale}) "
                             f"and wear_start_mm3 ({self.start}) >= 0")
        self.used = self.start

    def grit(self) -> float:
        """Removal rate relative to a fresh belt."""
        if self.scale <= 0.0 or self.floor >= 1.0:
            return 1.0
        return self.floor + (1.0 - self.floor) * math.exp(-self.used / self.scale)

    def wear(self, removed_mm3: float) -> None:
        self.used += removed_mm3

    def change(self) -> None:
        """A new belt."""
        self.used = 0.0


class NoiseStream:
    """Standard normals drawn in blocks from one seeded Generator and handed
    out a fixed number per step, so the stream (and every run) depends only
    on the seed and the step count, never on what happened in the step."""

    __slots__ = ("rng", "per_step", "block_steps", "buf", "pos")

    def __init__(self, seed: int | list[int], per_step: int, block_steps: int = 1024):
        self.rng = np.random.default_rng(seed)
        self.per_step = per_step
        self.block_steps = block_steps
        self.buf: list[float] = []
        self.pos = 0

    def take(self) -> int:
        """Offset of this step's ``per_step`` normals in ``self.buf``."""
        pos = self.pos
        if pos + self.per_step > len(self.buf):
            self.buf = self.rng.standard_normal(self.per_step * self.block_steps).tolist()
            pos = 0
        self.pos = pos + self.per_step
        return pos


def coloured_gain(bandwidth_hz: float, dt: float) -> tuple[float, float]:
    """(a, c) of the first-order filter y <- a y + c w (w standard normal) whose
    output has unit variance and the given bandwidth."""
    a = math.exp(-2.0 * math.pi * bandwidth_hz * dt)
    return a, math.sqrt(max(0.0, 1.0 - a * a))


# --- rotations as unit quaternions (w, x, y, z), plain floats (shared/rotation.py)

def quat_step_toward(q, target, max_angle: float):
    """Rotate q toward target by at most max_angle (rad); returns (q, arrived)."""
    tw, tx, ty, tz = target
    w, x, y, z = q
    # error = target * conj(q)
    ew = tw * w + tx * x + ty * y + tz * z
    ex = -tw * x + tx * w - ty * z + tz * y
    ey = -tw * y + tx * z + ty * w - tz * x
    ez = -tw * z - tx * y + ty * x + tz * w
    if ew < 0:
        ew, ex, ey, ez = -ew, -ex, -ey, -ez
    norm_v = math.sqrt(ex * ex + ey * ey + ez * ez)
    angle = 2.0 * math.atan2(norm_v, ew)
    if angle <= max_angle or norm_v < 1e-15:
        return target, True
    s = math.sin(0.5 * max_angle) / norm_v
    step = (math.cos(0.5 * max_angle), ex * s, ey * s, ez * s)
    w, x, y, z = quat_mul(step, q)
    n = 1.0 / math.sqrt(w * w + x * x + y * y + z * z)
    return (w * n, x * n, y * n, z * n), False


def belt_travel(q) -> tuple[float, float, float]:
    """The belt's running direction (world +Z, the way F_T drags the part)
    in P: the third row of R, i.e. R^T e_z."""
    w, x, y, z = q
    return (2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y))


def belt_normal(q) -> tuple[float, float, float]:
    """The unit normal n in P that the rotation q (P -> world) turns onto
    world +X: the first row of R, i.e. R^T e_x."""
    w, x, y, z = q
    return (1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y))


class Arm:
    """One arm's two controlled axes plus the tool pose.

    X (axis 0) and Z (axis 1) follow m a = u + f_ext - b v. Y and the tool
    orientation are position-controlled by the robot itself: they follow
    ``pose_target`` with rate limits. A braked arm (protective stop or
    e-stop) decelerates at ``brake`` to rest and holds, whatever u is."""

    __slots__ = ("mass", "damping", "brake", "rot_rate", "y_rate",
                 "x0", "x1", "v0", "v1", "y", "q", "braked",
                 "_target_rv", "_target_q", "_settled", "_rv", "_rv_of")

    def __init__(self, mass: float, damping: float, brake: float, rot_rate: float, y_rate: float):
        self.mass, self.damping, self.brake = mass, damping, brake
        self.rot_rate, self.y_rate = rot_rate, y_rate
        self.place((0.0, 0.0, 0.0, 0.0, 0.0, 0.0))

    def place(self, pose) -> None:
        """Put the arm at rest at a pose [X, Y, Z, rx, ry, rz]."""
        self.x0, self.y, self.x1 = float(pose[0]), float(pose[1]), float(pose[2])
        self.v0 = self.v1 = 0.0
        rv = (float(pose[3]), float(pose[4]), float(pose[5]))
        self.q = quat_from_rotvec(rv)
        self._target_rv, self._target_q, self._settled = rv, self.q, True
        self._rv_of = None        # the q whose rotation vector _rv is (see pose)
        self.braked = False

    def step(self, u0: float, u1: float, f0: float, f1: float, dt: float) -> None:
        if self.braked:
            dv = self.brake * dt
            self.v0 = 0.0 if abs(self.v0) <= dv else self.v0 - math.copysign(dv, self.v0)
            self.v1 = 0.0 if abs(self.v1) <= dv else self.v1 - math.copysign(dv, self.v1)
        else:
            inv_m = dt / self.mass
            self.v0 += (u0 + f0 - self.damping * self.v0) * inv_m
            self.v1 += (u1 + f1 - self.damping * self.v1) * inv_m
        self.x0 += self.v0 * dt
        self.x1 += self.v1 * dt

    def track(self, pose_target, dt: float) -> bool:
        """Move Y and the orientation toward the target; True when the
        orientation changed this step."""
        if not self.braked:
            dy = pose_target[1] - self.y
            step_y = self.y_rate * dt
            self.y = pose_target[1] if abs(dy) <= step_y else self.y + math.copysign(step_y, dy)
        rv = (pose_target[3], pose_target[4], pose_target[5])
        if rv != self._target_rv:
            self._target_rv, self._target_q, self._settled = rv, quat_from_rotvec(rv), False
        if self._settled or self.braked:
            return False
        self.q, self._settled = quat_step_toward(self.q, self._target_q, self.rot_rate * dt)
        return True

    @property
    def settled(self) -> bool:
        return self._settled

    def pose(self) -> list[float]:
        # q is replaced, never changed in place, whenever the arm turns: its
        # rotation vector is computed once per orientation, not every tick
        if self._rv_of is not self.q:
            self._rv, self._rv_of = quat_to_rotvec(self.q), self.q
        rx, ry, rz = self._rv
        return [self.x0, self.y, self.x1, rx, ry, rz]
