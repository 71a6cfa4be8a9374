"""Safety checks the controller runs every cycle, as pure functions and
small classes (no I/O).

- :func:`force_over_limit`: |F_T| of the follower over the limit (the
  paper's 9 N) stops the segment and retracts.
- :class:`PolicyFreshness`: a setpoint older than ``stale_policy_periods``
  policy periods is stale (wall clock; in lockstep, ticks of cell time, and
  the loop waits for the setpoint of each policy tick; on the ur backend,
  cycles of the robot's own clock).
- :class:`CommandGuard`: every command is finite and within the force,
  velocity and workspace limits, or it is not sent: both arms get a brake
  command instead, and the replacement is counted.
- :func:`check_setpoint`: a setpoint outside the workspace, speed or force
  limits is refused before it can reach the law.
- :class:`ReferenceBound`: how far, and how fast, the policy's reference may
  lead the follower (a lunge is a valid setpoint that is too far ahead).
- :class:`ArmMonitor`: the controller's own arms are healthy: no protective
  stop reported, every state in range (its workspace plus a margin), none
  rejected by the runtime's schema check. Anything else is a fault
  (supervisor.py latches it until the arms are healthy again).

The e-stop latch and the policy liveliness live in ``supervisor.py``; the
event kinds every component may publish on ``ctl/event`` are listed here.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

from . import law
from .law import Gains
from .modes import Arm, Commands, Setpoint, with_xz
from decompgrind.shared.codec import BadMessage

EVENT_KINDS = (
    "armed", "segment_started", "contact", "surface_reached", "duration_elapsed", "segment_ended",
    "force_limit", "stale_policy", "policy_lost", "no_policy", "estop", "estop_released", "fault",
    "peer_lost", "command_replaced", "move_started", "move_ended", "protective_stop", "timeout",
    "lead_limited", "fault_cleared",
)
ARM_STATE_KEYS = ("hw/leader/state", "hw/follower/state")


def force_over_limit(follower: Arm, limit_n: float) -> bool:
    """The paper's stop rule: the tangential (Z) force over the limit."""
    return abs(follower.f[1]) > limit_n


class PolicyFreshness:
    """Decides whether the latest setpoint may drive the follower."""

    def __init__(self, cfg: dict, clock: str):
        self.clock = clock
        # the ur backend's seq is the robot's own cycle (backends/ur.py): a
        # setpoint's age is the robot time since the state it answers, which
        # on real arms is wall time. The wall clock also counted what ursim's
        # starved plant lost: ticks 50 ms of robot time apart arrived 160 ms
        # apart (p50; p99 365 ms) at load 11-13, lcfa's answer 3.5 ms after
        # its state (p99 38 ms) (docs/hardware.md)
        self.robot_clock = clock == "lockstep" or cfg["backend"] == "ur"
        self.decimation = int(cfg["decimation"])
        self.max_age_ticks = cfg["stale_policy_periods"] * self.decimation
        self.max_age_s = self.max_age_ticks * cfg["period_s"]

    def fresh(self, sp: Setpoint | None, k: int, wall_now: float) -> bool:
        if sp is None:
            return False
        if self.robot_clock:
            return 0 <= k - sp.seq <= self.max_age_ticks
        return wall_now - sp.received_wall <= self.max_age_s

    def due_tick(self, k: int) -> int:
        """Lockstep: the policy tick whose setpoint drives tick k (the latest
        at or before it). Also a segment that starts between policy ticks
        waits for it, so that what drives it never depends on how fast the
        setpoint travelled."""
        return k - k % self.decimation


def check_setpoint(msg: dict, cfg: dict) -> None:
    """Raise BadMessage for a setpoint that no arm may follow (the schema has
    already checked types and finiteness)."""
    z = msg["z_l_hat"]
    lim = cfg["limits"]
    lo, hi = lim["leader_workspace_min_m"], lim["leader_workspace_max_m"]
    for axis, world in ((0, 0), (1, 2)):
        if not lo[world] <= z[axis] <= hi[world]:
            raise BadMessage(f"z_l_hat x[{axis}] = {z[axis]} m outside the workspace [{lo[world]}, {hi[world]}]")
        if abs(z[2 + axis]) > lim["dx_max_m_s"][axis]:
            raise BadMessage(f"z_l_hat dx[{axis}] = {z[2 + axis]} m/s over the limit {lim['dx_max_m_s'][axis]}")
        if abs(z[4 + axis]) > lim["setpoint_f_max_n"]:
            raise BadMessage(f"z_l_hat f[{axis}] = {z[4 + axis]} N over the limit {lim['setpoint_f_max_n']}")


def _clamp(v: float, lo: float, hi: float) -> float:
    """``max(lo, min(hi, v))`` spelled out, the same comparisons in the same
    order (so the same value, NaN and signed zeros included) without two
    builtin calls: the brake and the reference bound clamp on every cycle."""
    v = v if v < hi else hi
    return v if v > lo else lo


def _bound(v: float, lo: float, hi: float) -> float:
    """``min(max(v, lo), hi)`` spelled out (the other order than _clamp's)."""
    v = lo if lo > v else v
    return hi if hi < v else v


def _describe(kind: str, a: int, before: float, after: float) -> str:
    """One change of ReferenceBound's, as its ``what`` says it."""
    if kind == "x":
        return f"x[{a}] lead {before * 1e3:.1f} -> {after * 1e3:.1f} mm"
    if kind == "dx":
        return f"dx[{a}] {before * 1e3:.1f} -> {after * 1e3:.1f} mm/s"
    return f"F_l[{a}] + F_f[{a}] {before:.2f} -> {after:.2f} N"


def _finite(values: Sequence[float]) -> bool:
    # A sum is non-finite when any term is (NaN and inf propagate; +inf + -inf
    # is NaN) or when the terms are astronomically large, which no limit allows
    # either: one C-level pass instead of a Python loop on the 1 kHz path.
    return math.isfinite(sum(values))


class ArmMonitor:
    """Is what the arms report usable? ``check`` returns the problem, or None.

    A state the runtime rejected (out of the schema's range, non-finite)
    never reaches the loop, so the monitor also watches the rejection
    counters of the arm state keys: states that keep coming but are all
    refused must stop the arms, not leave the loop on the last good one.
    Healthy again means no problem for ``clear_s`` (wall clock)."""

    def __init__(self, cfg: dict):
        lim, af = cfg["limits"], cfg["arm_fault"]
        margin = float(af["state_margin_m"])
        self.box = {arm: (tuple(float(v) - margin for v in lim[f"{arm}_workspace_min_m"]),
                          tuple(float(v) + margin for v in lim[f"{arm}_workspace_max_m"]))
                    for arm in ("leader", "follower")}
        self.clear_s = float(af["clear_s"])
        self._rejected: tuple[int, int] | None = None     # counts of ARM_STATE_KEYS at the last check
        self._last_problem = -math.inf

    def _arm(self, name: str, arm: Arm) -> str | None:
        if arm.protective:
            return f"{name} protective stop: {arm.protective}"
        lo, hi = self.box[name]
        pose = arm.pose
        if lo[0] <= pose[0] <= hi[0] and lo[1] <= pose[1] <= hi[1] and lo[2] <= pose[2] <= hi[2]:
            return None
        for i, p in enumerate(pose[:3]):
            if not lo[i] <= p <= hi[i]:           # NaN included
                return f"{name} state {'XYZ'[i]} = {p:.4f} m outside [{lo[i]:.3f}, {hi[i]:.3f}]"
        return None

    def check(self, leader: Arm | None, follower: Arm | None, rejected: Mapping[str, int],
              last_rejection: Mapping[str, str], wall_now: float) -> str | None:
        problem = None
        counts = (rejected.get(ARM_STATE_KEYS[0], 0), rejected.get(ARM_STATE_KEYS[1], 0))
        before = self._rejected
        if before is not None and counts != before:     # what was rejected before the first check is not ours
            for key, now, then in zip(ARM_STATE_KEYS, counts, before):
                if now > then:
                    problem = f"{key} rejected: {last_rejection.get(key, '')}"
                    break
        self._rejected = counts
        if problem is None and follower is not None and leader is not None:
            problem = self._arm("follower", follower) or self._arm("leader", leader)
        if problem is not None:
            self._last_problem = wall_now
        return problem

    def healthy(self, wall_now: float) -> bool:
        return wall_now - self._last_problem >= self.clear_s


class CommandGuard:
    """The last gate before the arms. ``check`` returns the commands to send
    and, when they had to be replaced by a brake, the reason."""

    def __init__(self, cfg: dict, g: Gains):
        lim = cfg["limits"]
        self.g = g
        self.u_max = tuple(float(v) for v in lim["u_max_n"])
        self.dx_max = tuple(float(v) for v in lim["dx_max_m_s"])
        self.box = {arm: (tuple(float(v) for v in lim[f"{arm}_workspace_min_m"]),
                          tuple(float(v) for v in lim[f"{arm}_workspace_max_m"]))
                    for arm in ("leader", "follower")}
        self.replaced = 0
        self.last_reason = ""

    def _arm_problem(self, name: str, u: Sequence[float], pose: Sequence[float], arm: Arm) -> str | None:
        if not (math.isfinite(u[0] + u[1]) and _finite(pose)):
            return f"{name}: non-finite command"
        lo, hi = self.box[name]
        u_max, dx_max = self.u_max, self.dx_max
        for axis, world in ((0, 0), (1, 2)):
            ua, va, x = u[axis], arm.dx[axis], arm.x[axis]
            if abs(ua) > u_max[axis]:
                return f"{name}: u[{axis}] = {ua:.1f} N over {u_max[axis]}"
            if abs(va) > dx_max[axis] and ua * va > 0:
                return f"{name}: speed {va:.3f} m/s over {dx_max[axis]} on axis {axis}"
            if (x < lo[world] and ua < 0) or (x > hi[world] and ua > 0):
                return f"{name}: x[{axis}] = {x:.4f} m outside the workspace, pushed further out"
        # Of the pose target the arm follows Y and the orientation; its X and Z
        # only report the law's reference (the force command drives them).
        if not lo[1] <= pose[1] <= hi[1]:
            return f"{name}: pose target Y = {pose[1]:.4f} m outside the workspace"
        return None

    def brake(self, leader: Arm, follower: Arm, mode: str = "brake") -> Commands:
        m0, m1 = self.u_max[0], self.u_max[1]

        def clipped(u: Sequence[float]) -> tuple[float, float]:
            return (_clamp(u[0], -m0, m0), _clamp(u[1], -m1, m1))
        return Commands(clipped(law.brake_input(self.g, leader.dx)), clipped(law.brake_input(self.g, follower.dx)),
                        self.clamp_pose("leader", with_xz(leader.pose, leader.x)),
                        self.clamp_pose("follower", with_xz(follower.pose, follower.x)),
                        leader.z(), mode)

    def clamp_pose(self, arm: str, pose: Sequence[float]) -> tuple[float, ...]:
        lo, hi = self.box[arm]
        return (_clamp(pose[0], lo[0], hi[0]), _clamp(pose[1], lo[1], hi[1]),
                _clamp(pose[2], lo[2], hi[2])) + tuple(pose[3:])

    def inside(self, arm: str, pose: Sequence[float]) -> bool:
        lo, hi = self.box[arm]
        return all(lo[i] <= pose[i] <= hi[i] for i in range(3))

    def check(self, cmds: Commands, leader: Arm, follower: Arm) -> tuple[Commands, str | None]:
        problem = (self._arm_problem("follower", cmds.u_f, cmds.pose_f, follower)
                   or self._arm_problem("leader", cmds.u_l, cmds.pose_l, leader))
        if problem is None:
            return cmds, None
        self.replaced += 1
        self.last_reason = problem
        return self.brake(leader, follower, mode=cmds.mode), problem


class ReferenceBound:
    """Bounds the policy's reference z_l_hat relative to the follower, per
    axis, every cycle (settings ``controller.policy_bound``).

    In (hybrid) the follower is pulled by J/2 Kp (x_l - x_f) + Kf/2 (F_l + F_f)
    and damped only by J/2 Kd (dx_l - dx_f); a policy whose x_l jumps ahead
    (22 mm at a segment's start: 8 N of pull) sends the follower into the belt
    at 70 mm/s. A balanced contact explains a lead of 2 |F_f| / (J Kp) (the
    static gap, law.static_gap), so the lead is bounded by that plus
    ``lead_margin_mm``, by ``lead_max_mm`` in any case, and may grow by at
    most ``lead_rate_mm_s``; the force lead |F_l + F_f| by ``force_lead_max_n``;
    the reference speed |dx_l| by ``speed_max_mm_s``. Shrinking is never
    delayed. In free space the follower then approaches at about
    speed_max + (Kp / Kd) lead_margin + force_lead_max / (J Kd) at most, and
    the lead a person's demonstration shows is never bounded.

    The rate is a budget per policy period, not per cycle: the policy's
    reference is a 20 Hz staircase, and the demonstrations' lead growth (the
    rate's source) is measured between policy ticks, so a tick may step the
    lead by rate x policy period at once (1 mm on X) when the budget has
    refilled. A per-cycle rate ramped every such step over up to 50 cycles
    and counted a demonstrator-like policy as bounded in a third of its
    cycles (docs/lcfa.md, "Reference bound"). The budget starts empty at a
    segment's start, where a lunge begins.
    """

    def __init__(self, cfg: dict, g: Gains):
        b = cfg["policy_bound"]
        self.on = bool(b["enabled"])
        self.margin = tuple(v * 1e-3 for v in b["lead_margin_mm"])
        self.lead_max = b["lead_max_mm"] * 1e-3
        self.rate = tuple(v * 1e-3 for v in b["lead_rate_mm_s"])
        policy_period = cfg["decimation"] * cfg["period_s"]
        self.budget_max = tuple(r * policy_period for r in self.rate)
        self.f_lead = tuple(float(v) for v in b["force_lead_max_n"])
        self.v_max = tuple(v * 1e-3 for v in b["speed_max_mm_s"])
        self.gap_per_n = tuple(2.0 / (g.j[a] * g.kp[a]) for a in (0, 1))
        self.lead = [0.0, 0.0]        # the bounded lead of the last cycle
        self.budget = [0.0, 0.0]      # how far the lead may still grow now (metres)
        self.limited = False          # whether the last cycle changed the reference
        # what the last cycle changed, as (kind, axis, before, after): formatted
        # only when read (``what``, once a second at most) while a policy's
        # reference may be bounded on nearly every cycle
        self._what: list[tuple[str, int, float, float]] = []

    def reset(self) -> None:
        """The reference starts at the follower (a segment's start, after a hold),
        with no growth budget."""
        self.lead = [0.0, 0.0]
        self.budget = [0.0, 0.0]

    def apply(self, z: Sequence[float], follower: Arm, dt: float) -> tuple[float, ...]:
        if not self.on:
            self.limited = False
            return tuple(z)
        out = list(z)
        what: list[tuple[str, int, float, float]] = []
        # min/max spelled out as in _clamp (the same comparisons in the same order)
        for a in (0, 1):
            budget = self.budget[a] + self.rate[a] * dt
            budget_max = self.budget_max[a]
            budget = budget_max if budget_max < budget else budget   # min(budget, budget_max)
            want = z[a] - follower.x[a]
            prev = self.lead[a]
            cap = self.margin[a] + self.gap_per_n[a] * abs(follower.f[a])
            cap = cap if cap < self.lead_max else self.lead_max   # min(lead_max, cap)
            prev_lo = 0.0 if 0.0 < prev else prev          # min(prev, 0.0)
            prev_hi = 0.0 if 0.0 > prev else prev          # max(prev, 0.0)
            lead = _bound(want, prev_lo - budget, prev_hi + budget)
            lead = _bound(lead, -cap, cap)
            grown = lead - prev_hi                         # max(lead - prev_hi, prev_lo - lead, 0.0)
            if prev_lo - lead > grown:
                grown = prev_lo - lead
            if 0.0 > grown:
                grown = 0.0
            self.budget[a] = budget - grown
            if abs(lead - want) > 1e-9:
                what.append(("x", a, want, lead))
            self.lead[a] = lead
            out[a] = follower.x[a] + lead
            v = _bound(z[2 + a], -self.v_max[a], self.v_max[a])
            if v != z[2 + a]:
                what.append(("dx", a, z[2 + a], v))
            out[2 + a] = v
            imbalance = z[4 + a] + follower.f[a]
            held = _bound(imbalance, -self.f_lead[a], self.f_lead[a])
            if held != imbalance:
                what.append(("f", a, imbalance, held))
            out[4 + a] = held - follower.f[a]
        self.limited = bool(what)
        self._what = what
        return tuple(out)

    @property
    def what(self) -> str:
        """How the last cycle's reference was bounded ("" when it was not)."""
        return "; ".join(_describe(*change) for change in self._what)
