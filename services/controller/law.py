"""The paper's hybrid bilateral law (hybrid), per axis, as pure functions.

    u_f = 1/2 J [Kp (x_l - x_f) + Kd (dx_l - dx_f)] + 1/2 Kf (F_l + F_f)
    u_l = 1/2 J [Kp (x_f - x_l) + Kd (dx_f - dx_l)] + 1/2 Kf (F_l + F_f)

Axis 0 is the normal X (into the belt), axis 1 the tangential Z.

Sign convention. ``F`` is ``ArmState.f``, the *external* force on each arm in
world axes: on the follower in contact ``f = (-F_N, +F_T)`` (the belt pushes
back along -X and drags along +Z), on the leader the operator's hand force.
Each arm obeys ``m a = u + f - b v``. Split into a difference mode
``x_d = x_l - x_f`` and a common mode ``x_c = (x_l + x_f) / 2``:

- difference: ``m a_d = -J (Kp x_d + Kd v_d) + (f_l - f_f) - b v_d``. With
  J = m this is an overdamped position servo (poles near -3 and -117 rad/s
  for Kp = 360, Kd = 120), so x_l = x_f in free motion; under a balanced load f_l = -f_f = F it settles at the static gap
  ``x_d = 2 F / (J Kp)`` (:func:`static_gap`).
- common: ``m a_c = (1 + Kf) / 2 (f_l + f_f) - b v_c``. The pair can only be
  at rest when ``f_l + f_f = 0``: force balance. The force term must carry a
  plus sign with ``f`` as the external force; with a minus sign (Kf = 1) the
  common mode would feel no force at all and the operator could not push.

So the operator pushing the leader into the belt with ``+F`` along X comes to
rest with the follower pressing ``F_N = F``, and feels the belt's drag
``F_T`` back along -Z: the haptic feedback of bilateral control.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

AXES = (0, 1)
Vec2 = tuple[float, float]


@dataclass(frozen=True)
class Gains:
    kp: Vec2
    kd: Vec2
    kf: Vec2
    j: Vec2

    @classmethod
    def from_settings(cls, cfg: dict) -> "Gains":
        def pair(name: str) -> Vec2:
            value = cfg[name]
            return (float(value[0]), float(value[1]))
        return cls(kp=pair("kp"), kd=pair("kd"), kf=pair("kf"), j=pair("inertia_kg"))


def follower_input(g: Gains, x_l: Sequence[float], dx_l: Sequence[float], f_l: Sequence[float],
                   x_f: Sequence[float], dx_f: Sequence[float], f_f: Sequence[float]) -> Vec2:
    """u_f of (hybrid): the follower pulled toward the leader, plus half the force sum."""
    return (
        0.5 * g.j[0] * (g.kp[0] * (x_l[0] - x_f[0]) + g.kd[0] * (dx_l[0] - dx_f[0])) + 0.5 * g.kf[0] * (f_l[0] + f_f[0]),
        0.5 * g.j[1] * (g.kp[1] * (x_l[1] - x_f[1]) + g.kd[1] * (dx_l[1] - dx_f[1])) + 0.5 * g.kf[1] * (f_l[1] + f_f[1]),
    )


def leader_input(g: Gains, x_l: Sequence[float], dx_l: Sequence[float], f_l: Sequence[float],
                 x_f: Sequence[float], dx_f: Sequence[float], f_f: Sequence[float]) -> Vec2:
    """u_l, the mirror of :func:`follower_input`: the same law with the roles swapped."""
    return follower_input(g, x_f, dx_f, f_f, x_l, dx_l, f_l)


def tracking_input(g: Gains, x_ref: Sequence[float], dx_ref: Sequence[float],
                   x: Sequence[float], dx: Sequence[float]) -> Vec2:
    """(hybrid) against a rigid virtual leader on a reference trajectory.

    A rigid leader takes whatever reaction the arm puts on it (its force is
    ``-f``), so the force term cancels and what is left is the law's own PD
    servo: used for hold, moves, retracts and the constant-speed baseline.
    """
    return (
        0.5 * g.j[0] * (g.kp[0] * (x_ref[0] - x[0]) + g.kd[0] * (dx_ref[0] - dx[0])),
        0.5 * g.j[1] * (g.kp[1] * (x_ref[1] - x[1]) + g.kd[1] * (dx_ref[1] - dx[1])),
    )


def brake_input(g: Gains, dx: Sequence[float]) -> Vec2:
    """The law's velocity term alone against a leader at rest: damps the arm to a stop."""
    return (-0.5 * g.j[0] * g.kd[0] * dx[0], -0.5 * g.j[1] * g.kd[1] * dx[1])


def static_gap(g: Gains, force: float, axis: int = 0) -> float:
    """x_l - x_f at rest under a balanced load f_l = -f_f = force (metres)."""
    return 2.0 * force / (g.j[axis] * g.kp[axis])


class VirtualLeader:
    """A simulated leader arm of mass J for the force-limited hybrid baseline.

    Along X a virtual hand presses with the force reference (minus a virtual
    damping that bounds the free approach speed); along Z the virtual leader
    stays rigid at the starting position. It is coupled to the follower by
    (hybrid) exactly like a real leader, so at rest the force balance gives
    F_N = the reference.
    """

    def __init__(self, g: Gains, x0: Sequence[float], force_n: float, damping_ns_m: float, max_speed_m_s: float):
        self.g = g
        self.force_n = float(force_n)
        self.damping = float(damping_ns_m)
        self.max_speed = float(max_speed_m_s)
        self.x = [float(x0[0]), float(x0[1])]
        self.dx = [0.0, 0.0]
        self.z_hold = float(x0[1])

    def hand_force(self, f_f: Sequence[float]) -> Vec2:
        return (self.force_n - self.damping * self.dx[0], -f_f[1])

    def step(self, dt: float, x_f: Sequence[float], dx_f: Sequence[float], f_f: Sequence[float]) -> tuple[Vec2, Vec2, Vec2]:
        """Advance the virtual leader by dt; returns its (x, dx, f) for the follower's law."""
        f_l = self.hand_force(f_f)
        u_l = leader_input(self.g, self.x, self.dx, f_l, x_f, dx_f, f_f)
        # semi-implicit Euler on X; Z is rigid (position-held)
        acc = (u_l[0] + f_l[0]) / self.g.j[0]
        v = self.dx[0] + acc * dt
        v = max(-self.max_speed, min(self.max_speed, v))
        self.dx[0] = v
        self.x[0] += v * dt
        self.x[1], self.dx[1] = self.z_hold, 0.0
        return (self.x[0], self.x[1]), (self.dx[0], self.dx[1]), f_l
