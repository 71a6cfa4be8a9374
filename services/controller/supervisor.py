"""The controller's decisions for one cycle, with no I/O: which job runs
(a segment, a move, or nothing), the safety checks around it, and the hold
command when idle. ``service.py`` feeds it states, setpoints, requests and
e-stops and sends what it returns.

The e-stop latches: every job ends with reason ``estop``, both arms brake,
and new segments and moves are refused until an ``Estop`` message with
reason ``release`` arrives (under the lab's ACL only the operator identity
may publish one); a reset of the simulated cell keeps it latched.

An arm fault latches the same way (reason ``fault``): an arm reports a
protective stop, or its states are out of range or rejected
(``safety.ArmMonitor``). It clears by itself once the arms are healthy
again for ``arm_fault.clear_s``, e.g. after the arm was
unlocked (simhw: ``hw/unlock``; a UR: the dashboard's unlock).
"""
from __future__ import annotations

from dataclasses import dataclass

from .law import Gains
from .modes import Arm, Commands, Hold, Inputs, Setpoint
from .safety import ArmMonitor, CommandGuard, PolicyFreshness, force_over_limit
from .segment import Event, MoveRun, PolicyView, SegmentRun, StepResult, contact_offset_mm

RELEASE = "release"


class Refused(Exception):
    """A request the controller cannot start (the text says why)."""


@dataclass(slots=True)
class Cycle:
    """What one step produced: commands to send, events to publish, and the
    reply of the job that just finished (with its kind: segment or move)."""
    commands: Commands
    events: list[Event]
    reply: dict | None
    reply_kind: str | None
    mode: str
    segment: str | None
    c_con_mm: float | None
    err_mm: float | None
    replaced: str | None


class Supervisor:
    def __init__(self, cfg: dict, clock: str):
        self.cfg = cfg
        self.clock = clock
        self.g = Gains.from_settings(cfg)
        self.guard = CommandGuard(cfg, self.g)
        self.freshness = PolicyFreshness(cfg, clock)
        self.period = cfg["period_s"]
        self.no_policy_wait_s = cfg["no_policy_periods"] * cfg["decimation"] * cfg["period_s"]
        self.job: SegmentRun | MoveRun | None = None
        self.job_kind: str | None = None
        self.idle: Hold | None = None
        self.estopped = False
        self.estop_reason = ""
        self.monitor = ArmMonitor(cfg)
        self.fault = ""                 # latched arm fault: why
        self.faults = 0
        self.lcfa_alive = False
        self.setpoint: Setpoint | None = None
        self._policy_phase_wall: float | None = None
        self.segments_done = 0
        self.moves_done = 0
        self.last_reason = ""
        self._replacing = False
        self.lead_limited = 0           # cycles whose policy reference was bounded (ctl/stats)

    # -- inputs from the outside world
    def estop(self, reason: str) -> list[Event]:
        if reason == RELEASE:
            if self.estopped:
                self.estopped, self.estop_reason = False, ""
                return [Event("estop_released", "")]
            return []
        first = not self.estopped
        self.estopped, self.estop_reason = True, reason
        return [Event("estop", reason)] if first and self.job is None else []

    def watch_arms(self, leader: Arm | None, follower: Arm | None, rejected, last_rejection,
                   wall_now: float) -> list[Event]:
        """Every loop pass: latch an arm fault, or clear it once the arms
        have been healthy for ``arm_fault.clear_s``."""
        problem = self.monitor.check(leader, follower, rejected, last_rejection, wall_now)
        if problem and not self.fault:
            self.fault = problem
            self.faults += 1
            return [Event("fault", problem)]
        if self.fault and self.monitor.healthy(wall_now):
            was, self.fault = self.fault, ""
            self.idle = None            # hold where the arms are now
            return [Event("fault_cleared", f"arms healthy again after: {was}")]
        return []

    @property
    def active(self) -> bool:
        """A job is running: the arms are commanded (in lockstep, ticks are answered)."""
        return self.job is not None

    def needs_setpoint(self, k: int) -> bool:
        """Lockstep: this tick must wait for the setpoint of its policy tick
        (``freshness.due_tick(k)``), not yet held."""
        return (isinstance(self.job, SegmentRun) and self.job.needs_policy
                and (self.setpoint is None or self.setpoint.seq != self.freshness.due_tick(k)))

    def start_segment(self, request: dict, t: float, leader: Arm, follower: Arm) -> dict | None:
        """Start a segment; returns an immediate reply when it is refused for a
        reason the segment protocol names (estop, no_policy), raises Refused
        when it cannot be started at all."""
        if self.job is not None:
            raise Refused(f"busy: {self.job_kind} {getattr(self.job, 'id', '')} is running")
        if self.estopped:
            return {"id": request["id"], "ok": False, "reason": "estop", "figures": {"detail": self.estop_reason}}
        if self.fault:
            return {"id": request["id"], "ok": False, "reason": "fault", "figures": {"detail": self.fault}}
        if request["method"] == "policy" and not self.lcfa_alive:
            return {"id": request["id"], "ok": False, "reason": "no_policy",
                    "figures": {"detail": "lcfa is not alive"}}
        self.job, self.job_kind = SegmentRun(request, self.cfg, self.g, t, leader, follower), "segment"
        self._policy_phase_wall = None
        self.idle = None
        return None

    def start_move(self, request: dict, t: float, leader: Arm, follower: Arm) -> dict | None:
        if self.job is not None:
            raise Refused(f"busy: {self.job_kind} {getattr(self.job, 'id', '')} is running")
        if self.estopped:
            return {"ok": False, "reason": "estop", "t": t}
        if self.fault:
            return {"ok": False, "reason": "fault", "t": t}
        pose = request["pose"]
        if not self.guard.inside("follower", pose):
            lo, hi = self.guard.box["follower"]
            raise Refused(f"pose {list(pose[:3])} outside the follower's workspace {list(lo)}..{list(hi)}")
        self.job, self.job_kind = MoveRun(request, self.cfg, self.g, t, leader, follower), "move"
        self.idle = None
        return None

    # -- the cycle
    def step(self, t: float, leader: Arm, follower: Arm, wall_now: float, waited_out: bool = False) -> Cycle:
        dt = self.period
        events: list[Event] = []
        job = self.job
        if job is None:
            if self.idle is None:
                self.idle = Hold(self.g, leader, follower)
            inp = Inputs(leader, follower, None)
            stopped = self.estopped or bool(self.fault)
            cmds = (self.guard.brake(leader, follower) if stopped else self.idle.update(t, dt, inp))
            checked, problem = self.guard.check(cmds, leader, follower)
            self._note_replacement(problem, events)
            mode = "estop" if self.estopped else "fault" if self.fault else "idle"
            return Cycle(checked, events, None, None, mode, None,
                         contact_offset_mm(follower.pose), None, problem)

        # safety first: e-stop, arm faults, force limit
        stop = None
        if self.estopped:
            stop = ("estop", self.estop_reason)
        elif self.fault:
            stop = ("fault", self.fault)
        elif leader.stopped or follower.stopped:
            stop = ("fault", f"{'follower' if follower.stopped else 'leader'} reports a protective stop")
        elif force_over_limit(follower, job.ft_limit):
            stop = ("force_limit", f"|F_T| = {abs(follower.f[1]):.2f} N > {job.ft_limit} N")

        policy = None
        setpoint = None
        if isinstance(job, SegmentRun) and job.needs_policy:
            if self._policy_phase_wall is None:
                self._policy_phase_wall = wall_now
            fresh = self.freshness.fresh(self.setpoint, follower.seq, wall_now) and not waited_out
            if not fresh and self.clock == "wall" and not job.policy_seen:
                waited_out = waited_out or wall_now - self._policy_phase_wall > self.no_policy_wait_s
            policy = PolicyView(fresh=fresh, alive=self.lcfa_alive, waited_out=waited_out)
            setpoint = self.setpoint if fresh else None
        result: StepResult = job.step(t, dt, Inputs(leader, follower, setpoint), policy, stop)
        events += result.events
        self.lead_limited += result.lead_limited
        checked, problem = self.guard.check(result.commands, leader, follower)
        self._note_replacement(problem, events)
        kind, segment = self.job_kind, getattr(job, "id", None)
        reply = result.reply
        if reply is not None:
            reply.setdefault("t", t)        # when the job ended (a segment: after its retract)
            self.last_reason = reply["reason"]
            if kind == "segment":
                self.segments_done += 1
            else:
                self.moves_done += 1
            self.job, self.job_kind = None, None
            self.idle = None
        return Cycle(checked, events, reply, kind if reply is not None else None, checked.mode, segment,
                     result.c_con_mm, result.err_mm, problem)

    def _note_replacement(self, problem: str | None, events: list[Event]) -> None:
        """One event when commands start being replaced (all are counted)."""
        if problem and not self._replacing:
            events.append(Event("command_replaced", problem))
        self._replacing = problem is not None

    def abandon(self, reason: str, t: float) -> tuple[str | None, dict | None]:
        """The arms are gone or were reset under the job: finish it without
        stepping it. Returns (kind, reply), (None, None) when idle."""
        job, kind = self.job, self.job_kind
        if job is None:
            return None, None
        self.job, self.job_kind, self.idle = None, None, None
        self.last_reason = reason
        if isinstance(job, SegmentRun):
            if job.reason is None:
                job.reason = reason
            reply = job.make_reply()
            reply["reason"], reply["ok"], reply["t"] = reason, False, t
            return kind, reply
        return kind, {"ok": False, "reason": reason, "t": t}

    def cell_reset(self, t: float) -> tuple[str | None, dict | None]:
        """The (simulated) cell was reset: arms at a new pose. An e-stop stays
        latched (only the operator's release clears it). A job that was
        running ends with reason fault."""
        self.idle = None
        return self.abandon("fault", t)
