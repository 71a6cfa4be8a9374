"""Jobs the controller executes: one grinding segment, or one move.

A segment (``ctl/segment``) is: approach (the safe path to
Gamma_sur^-1(c*)) -> grind with the requested method until an ending ->
retract along -X -> reply with the reason and the figures. A move
(``ctl/move``) is the safe path to a pose. Both are pure state machines
stepped once per control cycle by the supervisor; they never do I/O.

A segment with ``duration_s`` (the hybrid baselines, after the paper: "grinds
the cutting surface for a fixed duration") grinds that long; when it reached
the plane is its figure ``surface_reached_s`` (-1: never), not its ending.

Segment termination (bi_error): c_con = Gamma_sur(follower pose) has
``c_con.x = -X / 1 mm`` (``shared/geometry.pose_to_surface``). The segment
ends when ``c_con.x - c*.x < eps_mm`` for more than ``eps_steps``
consecutive steps. The paper's test is two-sided (|c_con - c*| < eps); a
face that crosses the 0.1 mm band in fewer than eps_steps steps (a fast
segment) would then never end, and the follower would grind on past the
plane, so a plane passed counts as a plane reached.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from decompgrind.shared import geometry

from . import modes
from .law import Gains
from .safety import ReferenceBound
from .modes import MM, Arm, Commands, Inputs

OK_REASONS = ("surface_reached", "duration_elapsed")


def contact_offset_mm(pose: Sequence[float]) -> float:
    """c_con.x of Gamma_sur (geometry.pose_to_surface) without the rotation
    work: the belt plane X = 0 seen from P lies at n.p = -X."""
    return -pose[0] / MM


def braked(cfg: dict, elapsed: float, leader: Arm, follower: Arm) -> bool:
    """A brake is over when both arms are at rest, but not before
    ``brake_min_s`` (an arm stopped by the e-stop itself can be at rest
    before the e-stop message arrives here; the job's reason must still say
    estop), and at the latest after ``brake_timeout_s``."""
    if elapsed >= cfg["brake_timeout_s"]:
        return True
    rest = cfg["rest_speed_mm_s"] * MM
    return elapsed >= cfg["brake_min_s"] and all(abs(v) < rest for v in follower.dx + leader.dx)


class SurfaceReached:
    """bi_error along X: reached (or passed) for more than ``steps`` steps."""

    def __init__(self, target_mm: float, eps_mm: float, steps: int):
        self.target, self.eps, self.steps = float(target_mm), float(eps_mm), int(steps)
        self.count = 0

    def update(self, c_con_mm: float) -> bool:
        self.count = self.count + 1 if c_con_mm - self.target < self.eps else 0
        return self.count > self.steps


class Figures:
    """Running figures of one segment's grinding phase."""

    def __init__(self, ft_limit_n: float, contact_n: float):
        self.ft_limit, self.contact_n = ft_limit_n, contact_n
        self.t_start: float | None = None
        self.t_end: float | None = None
        self.samples = self.contact_samples = self.in_limit = 0
        self.ft_max = self.ft_sum = self.fn_sum = 0.0
        self.first_contact_mm: float | None = None
        self.deepest_mm: float | None = None
        self.sync_sq = self.balance_sq = 0.0
        self.surface_reached_s: float | None = None   # grinding time when the plane was reached
        self.lead_limited = 0                          # cycles whose policy reference was bounded

    def add(self, t: float, leader_z: Sequence[float], follower: Arm, c_con_mm: float) -> bool:
        """Account one step; returns True on the first contact."""
        if self.t_start is None:
            self.t_start = t
        self.t_end = t
        self.samples += 1
        ft = abs(follower.f[1])
        fn = -follower.f[0]
        self.ft_max = max(self.ft_max, ft)
        dx0, dx1 = leader_z[0] - follower.x[0], leader_z[1] - follower.x[1]
        df0, df1 = leader_z[4] + follower.f[0], leader_z[5] + follower.f[1]
        self.sync_sq += dx0 * dx0 + dx1 * dx1
        self.balance_sq += df0 * df0 + df1 * df1
        first = False
        if fn > self.contact_n:
            self.contact_samples += 1
            self.ft_sum += ft
            self.fn_sum += fn
            self.in_limit += ft < self.ft_limit
            if self.first_contact_mm is None:
                self.first_contact_mm = c_con_mm
                first = True
        if self.first_contact_mm is not None:
            self.deepest_mm = c_con_mm if self.deepest_mm is None else min(self.deepest_mm, c_con_mm)
        return first

    def result(self) -> dict:
        n, c = self.samples, self.contact_samples
        return {
            "duration_s": (self.t_end - self.t_start) if self.t_start is not None and self.t_end is not None else 0.0,
            "ft_max": self.ft_max,
            "ft_mean": self.ft_sum / c if c else 0.0,
            "fn_mean": self.fn_sum / c if c else 0.0,
            # over the samples in contact; a segment that never touched the part is in no limit
            "in_limit_ratio": self.in_limit / c if c else 0.0,
            "contact_ratio": c / n if n else 0.0,
            "surface_reached_s": self.surface_reached_s if self.surface_reached_s is not None else -1.0,
            "lead_limited_cycles": self.lead_limited,
            "removed_depth_mm": max(0.0, self.first_contact_mm - self.deepest_mm)
                                 if self.first_contact_mm is not None and self.deepest_mm is not None else 0.0,
            "t_start": self.t_start if self.t_start is not None else 0.0,
            "t_end": self.t_end if self.t_end is not None else 0.0,
            "samples": n,
            "contact_samples": c,
            # bilateral quality: RMS |x_l - x_f| (mm) and RMS |F_l + F_f| (N) over both axes
            "sync_rms_mm": math.sqrt(self.sync_sq / n) / MM if n else 0.0,
            "balance_rms_n": math.sqrt(self.balance_sq / n) if n else 0.0,
        }


@dataclass(slots=True)
class Event:
    kind: str
    detail: str = ""


@dataclass(slots=True)
class StepResult:
    commands: Commands
    events: list[Event] = field(default_factory=list)
    reply: dict | None = None           # set once, when the job has finished
    c_con_mm: float | None = None
    err_mm: float | None = None
    lead_limited: bool = False          # the policy's reference was bounded this cycle


@dataclass(slots=True)
class PolicyView:
    """What the supervisor tells a policy segment each step."""
    fresh: bool            # the setpoint in Inputs may be used
    alive: bool            # lcfa's liveliness token is present
    waited_out: bool = False   # no setpoint came in time (lockstep: for a policy tick;
                               # wall: within no_policy_periods of the policy phase's start)


def approach_pose(plane: Sequence[float], lead_mm: float | None, clearance_mm: float, follower: Arm,
                  tol_rad: float) -> tuple[float, ...]:
    """Gamma_sur^-1(c*) at the follower's current Z. Without a known leading
    face and with the tool already facing the plane, the follower never moves
    toward the belt here (where the face is is not known); the grinding mode
    advances it."""
    pose = tuple(float(v) for v in geometry.surface_to_pose(np.asarray(plane, dtype=float), lead_mm, clearance_mm,
                                                            z_m=follower.pose[2]))
    if lead_mm is None and modes.rotation_angle(follower.pose[3:], pose[3:]) < tol_rad:
        pose = (min(pose[0], follower.pose[0]),) + pose[1:]
    return pose


class SegmentRun:
    """One ``ctl/segment`` request, from approach to the reply."""

    def __init__(self, request: dict, cfg: dict, g: Gains, t: float, leader: Arm, follower: Arm):
        self.req, self.cfg, self.g = request, cfg, g
        self.id = request["id"]
        self.method = request["method"]
        self.plane = tuple(request["plane"])
        self.t0 = t
        self.timeout_s = float(request["timeout_s"])
        limit = cfg["ft_limit_n"]
        if request.get("ft_limit_n") is not None:
            limit = min(limit, float(request["ft_limit_n"]))   # lower only
        self.ft_limit = limit
        self.figures = Figures(limit, cfg["contact_n"])
        self.termination = SurfaceReached(self.plane[2], cfg["eps_mm"], cfg["eps_steps"])
        mv = cfg["move"]
        self.target_pose = approach_pose(self.plane, request.get("lead_mm"), cfg["clearance_mm"], follower,
                                         mv["tolerance_rad"])
        self.phase = "approach"
        # the phase's mode: a MoveTo (approach, retract; its .done ends the phase), Hold, Brake or a grinding mode
        self.mode: Any = modes.MoveTo(g, mv, t, leader, follower, self.target_pose, name="approach")
        self.reason: str | None = None
        self.detail = ""
        self.t_phase = t
        self.policy_started: float | None = None
        self.policy_seen = False
        self._last_z_l: tuple[float, ...] | None = None
        # with a duration the segment grinds that long, whether or not the plane is reached
        self.duration_s = None if request.get("duration_s") is None else float(request["duration_s"])
        self._lead_event_t = -math.inf

    # -- phase changes
    def _start_grinding(self, t: float, leader: Arm, follower: Arm) -> list[Event]:
        self.phase, self.t_phase = "grind", t
        pose = self.target_pose
        if self.method == "demonstrate":
            self.mode = modes.Demonstrate(self.g, pose)
        elif self.method == "policy":
            self.mode = modes.ExecutePolicy(self.g, pose, ReferenceBound(self.cfg, self.g))
        elif self.method == "hybrid":
            hy = self.cfg["hybrid"]
            force = self.req.get("force_n")
            force = hy["force_n"] if force is None else min(float(force), hy["force_max_n"])
            self.mode = modes.Hybrid(self.g, pose, follower, force, hy["damping_ns_m"], hy["max_speed_mm_s"] * MM)
        elif self.method == "speed":
            speed = self.req.get("speed_mm_s")
            speed = self.cfg["speed"]["default_speed_mm_s"] if speed is None else float(speed)
            sp = self.cfg["speed"]
            self.mode = modes.ConstantSpeed(self.g, pose, t, follower, speed * MM, sp["stiffness_n_m"], sp["damping_ns_m"])
        else:  # the schema admits only the four methods
            raise ValueError(f"unknown method {self.method!r}")
        return [Event("segment_started", f"method={self.method} plane={list(self.plane)}")]

    def end(self, t: float, reason: str, leader: Arm, follower: Arm, detail: str = "") -> list[Event]:
        """Stop grinding now: estop brakes, a lost or stale policy holds first,
        everything else retracts at once."""
        if self.reason is not None:
            if reason == "estop" and self.reason == "fault" and self.phase == "brake":
                # the arms stopped on the e-stop before its message reached us
                self.reason, self.detail = reason, detail
                return [Event(reason, detail)]
            return []
        self.reason, self.detail = reason, detail
        events = [Event(reason, detail)]
        if reason in ("estop", "fault", "peer_lost"):
            self.phase, self.t_phase = "brake", t
            self.mode = modes.Brake(self.g, leader, follower)
        elif reason in ("stale_policy", "policy_lost"):
            self.phase, self.t_phase = "hold", t
            self.mode = modes.Hold(self.g, leader, follower)
        else:
            self._start_retract(t, leader, follower)
        return events

    def _start_retract(self, t: float, leader: Arm, follower: Arm) -> None:
        self.phase, self.t_phase = "retract", t
        back = self.cfg["retract_mm"] * MM
        target = (follower.pose[0] - back,) + tuple(follower.pose[1:])
        self.mode = modes.MoveTo(self.g, self.cfg["move"], t, leader, follower, target, name="retract")

    def make_reply(self) -> dict:
        figures = self.figures.result()
        figures["method"] = self.method
        if self.detail:
            figures["detail"] = self.detail
        return {"id": self.id, "ok": self.reason in OK_REASONS, "reason": self.reason, "figures": figures}

    # -- the step
    def step(self, t: float, dt: float, inp: Inputs, policy: PolicyView | None = None,
             stop: tuple[str, str] | None = None) -> StepResult:
        """One cycle. ``stop``: (reason, detail) of a safety stop found this
        cycle (e-stop, arm fault, force limit); the sample that caused it is
        still counted in the figures."""
        f, l = inp.follower, inp.leader
        events: list[Event] = []
        c_con = contact_offset_mm(f.pose)
        if stop is not None:
            if self.phase == "grind" and self.reason is None:
                self.figures.add(t, self._last_z_l or l.z(), f, c_con)
            events += self.end(t, stop[0], l, f, stop[1])
        if self.reason is None and t - self.t0 > self.timeout_s:
            events += self.end(t, "timeout", l, f, f"{self.timeout_s} s")
        if self.phase == "approach" and self.mode.done:
            events += self._start_grinding(t, l, f)
        if self.phase == "grind" and self.method == "policy" and policy is not None:
            events += self._check_policy(t, inp, policy)
        if self.phase == "grind":
            if self.method != "policy" or (policy is not None and policy.fresh):
                cmds = self.mode.update(t, dt, inp)
            else:
                cmds = self.mode.update(t, dt, Inputs(l, f, None))
            self._last_z_l = cmds.z_l
            limited = bool(getattr(self.mode, "limited", False))
            if limited:
                self.figures.lead_limited += 1
                if t - self._lead_event_t >= 1.0:     # one event a second at most; every cycle is counted
                    events.append(Event("lead_limited", self.mode.bound.what))
                    self._lead_event_t = t
            if self.figures.add(t, cmds.z_l, f, c_con):
                events.append(Event("contact", f"c_con={c_con:.3f} mm"))
            reached = self.termination.update(c_con)
            if reached and self.figures.surface_reached_s is None:
                self.figures.surface_reached_s = t - self.t_phase
            if self.duration_s is None:
                if reached:
                    events += self.end(t, "surface_reached", l, f, f"c_con={c_con:.3f} mm")
            elif t - self.t_phase >= self.duration_s:
                # a fixed duration (the hybrid baselines): the plane reached is a figure, not an ending
                events += self.end(t, "duration_elapsed", l, f, f"{self.duration_s} s")
            return StepResult(cmds, events, None, c_con, c_con - self.plane[2], limited)
        if self.phase == "hold" and t - self.t_phase >= self.cfg["policy_hold_s"]:
            self._start_retract(t, l, f)
        cmds = self.mode.update(t, dt, inp)
        reply = None
        if self.phase == "retract" and self.mode.done:
            self.phase = "done"
        elif self.phase == "retract" and t - self.t_phase > self.cfg["move"]["default_timeout_s"]:
            self.detail = (self.detail + "; " if self.detail else "") + "retract timed out"
            self.phase = "done"
        elif self.phase == "brake" and braked(self.cfg, t - self.t_phase, l, f):
            self.phase = "done"
        if self.phase == "done":
            reply = self.make_reply()
            events.append(Event("segment_ended", f"reason={self.reason}"))
        return StepResult(cmds, events, reply, c_con, c_con - self.plane[2])

    def _check_policy(self, t: float, inp: Inputs, policy: PolicyView) -> list[Event]:
        l, f = inp.leader, inp.follower
        if self.policy_started is None:
            self.policy_started = t
        if not policy.alive:
            return self.end(t, "policy_lost", l, f, "lcfa liveliness token gone")
        if policy.fresh:
            self.policy_seen = True
            return []
        if self.policy_seen:
            return self.end(t, "stale_policy", l, f, "setpoint older than the staleness limit")
        if policy.waited_out:
            return self.end(t, "no_policy", l, f, "no setpoint for the policy tick")
        return []

    @property
    def needs_policy(self) -> bool:
        """Grinding on the policy: the loop must supply setpoints."""
        return self.phase == "grind" and self.method == "policy" and self.reason is None


class MoveRun:
    """One ``ctl/move`` request: the safe path to a pose."""

    def __init__(self, request: dict, cfg: dict, g: Gains, t: float, leader: Arm, follower: Arm):
        self.cfg, self.g, self.t0 = cfg, g, t
        self.target = tuple(request["pose"])
        timeout = request.get("timeout_s")
        self.timeout_s = cfg["move"]["default_timeout_s"] if timeout is None else float(timeout)
        self.ft_limit = cfg["ft_limit_n"]
        self.mode: Any = modes.MoveTo(g, cfg["move"], t, leader, follower, self.target)   # then Hold or Brake
        self.reason: str | None = None
        self.phase = "move"
        self.t_phase = t

    def end(self, t: float, reason: str, leader: Arm, follower: Arm, detail: str = "") -> list[Event]:
        if self.reason is not None:
            if reason == "estop" and self.reason == "fault" and self.phase == "brake":
                self.reason = reason
                return [Event(reason, detail)]
            return []
        self.reason = reason
        self.t_phase = t
        if reason == "force_limit":
            self.phase = "retract"
            back = self.cfg["retract_mm"] * MM
            target = (follower.pose[0] - back,) + tuple(follower.pose[1:])
            self.mode = modes.MoveTo(self.g, self.cfg["move"], t, leader, follower, target, name="retract")
        elif reason in ("estop", "fault", "peer_lost"):
            self.phase = "brake"
            self.mode = modes.Brake(self.g, leader, follower)
        else:
            self.phase = "hold"
            self.mode = modes.Hold(self.g, leader, follower)
        return [Event(reason, detail)]

    def step(self, t: float, dt: float, inp: Inputs, policy: PolicyView | None = None,
             stop: tuple[str, str] | None = None) -> StepResult:
        events: list[Event] = []
        l, f = inp.leader, inp.follower
        if stop is not None:
            events += self.end(t, stop[0], l, f, stop[1])
        if self.reason is None and t - self.t0 > self.timeout_s:
            events += self.end(t, "timeout", l, f, f"{self.timeout_s} s")
        cmds = self.mode.update(t, dt, inp)
        reply = None
        if self.phase == "move" and self.mode.done:
            self.reason, self.phase = "reached", "done"
        elif self.phase == "retract" and (self.mode.done or t - self.t_phase > self.cfg["move"]["default_timeout_s"]):
            self.phase = "done"
        elif self.phase == "brake" and braked(self.cfg, t - self.t_phase, l, f):
            self.phase = "done"
        elif self.phase == "hold":
            self.phase = "done"
        if self.phase == "done":
            reply = {"ok": self.reason == "reached", "reason": self.reason, "t": t}
            events.append(Event("move_ended", f"reason={self.reason}"))
        return StepResult(cmds, events, reply, contact_offset_mm(f.pose), None)
