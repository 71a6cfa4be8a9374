"""The controller's cycle with no I/O, in the shape of a ros2_control
controller: ``ControllerCore.update(t, period, arms) -> TickOutput``.

Whoever runs the loop (services/controller/service.py over Zenoh, an
in-process engine, a loop in a process of its own) does the I/O around it:

    arms = backend.read(t)                       # ArmPair | None
    out = core.update(t, period, arms)           # decisions only
    if out.wait_setpoint is not None:            # lockstep: the policy tick's setpoint first
        core.inbox.wait_setpoint(out.wait_setpoint, timeout, stopping)
        ... publish out, then out = core.update(t, period, arms) again
    if out.command is not None:
        backend.write(t, out.command)
    publish out.events (ctl/event), out.state (ctl/state); out.answer_jobs()

``t`` is the loop's own monotonic clock in seconds (time.monotonic()): it
times the wall-clock watchdogs (stale arm states, a tick that does not
come, a request that came before any arm state). Cell time is the arms'
own ``t``. Inputs from other threads (setpoints, e-stops, lcfa's
liveliness, segment and move requests, a cell reset) go into
``core.inbox``, which is thread-safe; ``update`` drains it once per call,
so only the loop's thread touches the supervisor.

Clock ``"lockstep"`` (docs/architecture.md, "Clocks"): a tick is answered
only while a job runs and only once per new state pair (``ArmPair.arrival``
counts them); a policy segment first asks for the setpoint of its policy
tick (``TickOutput.wait_setpoint``); a job's reply waits for the tick its
last command steps to. Clock ``"wall"``: every call with arms commands them
(a hold when idle, a brake when e-stopped).
"""
from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from . import safety
from .law import Vec2
from .modes import Arm, Pose, Setpoint
from .settings import check_settings
from .supervisor import Refused, Supervisor

JOB_KINDS = ("segment", "move")


# --- what crosses the backend ---------------------------------------------------

@dataclass(frozen=True, slots=True)
class ArmPair:
    """Both arms' states of one tick. ``arrival`` numbers the pairs a backend
    has received (it grows by one per new pair: lockstep answers each once);
    ``received`` is the loop clock's time it arrived (the stale-state watchdog)."""
    leader: Arm
    follower: Arm
    arrival: int = 0
    received: float = 0.0

    @classmethod
    def from_msgs(cls, leader: dict[str, Any], follower: dict[str, Any], arrival: int = 0,
                  received: float = 0.0) -> ArmPair:
        """From two ``ArmState`` messages (already validated by the schema)."""
        return cls(Arm.from_msg(leader), Arm.from_msg(follower), arrival, received)

    def to_msgs(self) -> tuple[dict, dict]:
        """The two ``ArmState`` messages (hw/{leader,follower}/state)."""
        return arm_msg(self.leader), arm_msg(self.follower)


def arm_msg(arm: Arm) -> dict:
    return {"t": arm.t, "seq": arm.seq, "x": list(arm.x), "dx": list(arm.dx), "f": list(arm.f),
            "pose": list(arm.pose), "stopped": arm.stopped}


@dataclass(frozen=True, slots=True)
class ArmCommand:
    """One arm's command: the force-dimension input u per axis [X, Z] (N) and
    the pose the arm holds (orientation, width Y). ``held``: the backend did
    not move the arm (a faulted arm); ``dx_cmd``: the speed a velocity-driven
    backend commanded, when it did."""
    u: Vec2
    pose_target: Pose
    held: bool = False
    dx_cmd: Vec2 | None = None


@dataclass(frozen=True, slots=True)
class CommandPair:
    """Both arms' commands for the tick (t, seq) they answer; ``mode`` is the
    controller's mode (the simulated demonstrator's cue)."""
    t: float
    seq: int
    mode: str
    leader: ArmCommand
    follower: ArmCommand

    def to_msgs(self) -> tuple[dict, dict]:
        """The two ``ArmCommand`` messages (hw/{leader,follower}/command)."""
        def msg(c: ArmCommand) -> dict:
            return {"t": self.t, "seq": self.seq, "u": c.u, "pose_target": c.pose_target, "mode": self.mode}
        return msg(self.leader), msg(self.follower)


# --- jobs and the inbox ---------------------------------------------------------

class JobFailed(RuntimeError):
    """A segment or move that could not be started or was cut off (the text says why)."""


class Job:
    """A ``ctl/segment`` or ``ctl/move`` request on its way to the loop, and its answer."""

    def __init__(self, kind: str, request: dict):
        if kind not in JOB_KINDS:
            raise ValueError(f"job kind {kind!r} is not one of {JOB_KINDS}")
        self.kind, self.request = kind, request
        self.reply: dict | None = None
        self.error: str | None = None
        self._done = threading.Event()

    def answer(self, reply: dict | None = None, error: str | None = None) -> None:
        self.reply, self.error = reply, error
        self._done.set()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, stopping: Callable[[], bool] = lambda: False, poll_s: float = 0.2) -> dict:
        """Block until answered: the reply, or JobFailed with the reason."""
        while not self._done.wait(poll_s):
            if stopping():
                raise JobFailed("controller is stopping")
        if self.error is not None:
            raise JobFailed(self.error)
        assert self.reply is not None
        return self.reply


@dataclass(slots=True)
class Taken:
    """What the inbox held at one drain."""
    estops: list[str]
    jobs: list[Job]
    setpoint: Setpoint | None          # a setpoint newer than the last drain's, or None
    lcfa_alive: bool
    cell_reset: bool
    setpoint_timed_out: bool


class Inbox:
    """Inputs from other threads, drained by the loop once per tick.

    Every ``put_*`` is thread-safe and cheap (a lock, an assignment);
    ``put_estop`` and ``submit`` also call ``waker`` so that a loop blocked
    waiting for a tick looks at them at once. ``monotonic`` stamps setpoints
    with their arrival (the wall-clock freshness check).
    """

    def __init__(self, settings: dict[str, Any], monotonic: Callable[[], float] = time.monotonic):
        self.cfg = settings
        self.monotonic = monotonic
        self.waker: Callable[[], None] = lambda: None
        self._lock = threading.RLock()
        self._cond = threading.Condition(self._lock)     # take() holds the lock itself: no Python-level __enter__ per tick
        self._estops: list[str] = []
        self._jobs: list[Job] = []
        self._setpoint: Setpoint | None = None
        self._setpoint_new = False
        self._alive = False
        self._reset = False
        self._timed_out = False
        self._closed = False

    # -- from callbacks
    def put_setpoint(self, msg: dict[str, Any]) -> None:
        """An ``lcfa/setpoint`` message: refused (codec.BadMessage) outside the
        limits, so that it is counted as rejected and never used."""
        safety.check_setpoint(msg, self.cfg)
        sp = Setpoint.from_msg(msg, self.monotonic())
        with self._cond:
            self._setpoint, self._setpoint_new = sp, True
            self._cond.notify_all()

    def put_estop(self, reason: str) -> None:
        with self._cond:
            self._estops.append(reason)
            self._cond.notify_all()
        self.waker()

    def put_lcfa_alive(self, alive: bool) -> None:
        with self._cond:
            self._alive = bool(alive)
            self._cond.notify_all()

    def put_cell_reset(self) -> None:
        """The cell was reset (arms at a new pose; an e-stop stays latched): as
        when the arms' clock goes back."""
        with self._cond:
            self._reset = True
            self._cond.notify_all()
        self.waker()

    def submit(self, kind: str, request: dict) -> Job:
        """A segment or move request; wait on the returned Job for its reply."""
        job = Job(kind, request)
        with self._cond:
            self._jobs.append(job)
        self.waker()
        return job

    def close(self) -> None:
        """The loop is stopping: waits return."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    # -- from the loop
    def take(self) -> Taken:
        with self._lock:
            taken = Taken(self._estops, self._jobs, self._setpoint if self._setpoint_new else None,
                          self._alive, self._reset, self._timed_out)
            self._estops, self._jobs = [], []
            self._setpoint_new = self._reset = self._timed_out = False
            return taken

    def wait_setpoint(self, k: int, timeout_s: float, stopping: Callable[[], bool] = lambda: False) -> bool:
        """Lockstep: wait for the setpoint of policy tick k. False when it did
        not come in time (the next ``update`` then steps as waited out); True
        when it came or when waiting no longer makes sense (lcfa gone, an
        e-stop, stopping): the supervisor's step sorts those out."""
        deadline = self.monotonic() + timeout_s
        with self._cond:
            while True:
                sp = self._setpoint
                if sp is not None and sp.seq == k:
                    return True
                if not self._alive or self._estops or self._closed or stopping():
                    return True
                left = deadline - self.monotonic()
                if left <= 0:
                    self._timed_out = True
                    return False
                self._cond.wait(min(left, 0.05))


# --- one tick's output ----------------------------------------------------------

@dataclass(slots=True)
class TickOutput:
    """What one ``update`` decided; the loop writes, publishes and answers it.

    - ``command``: write it to the arms (None: nothing to write this call).
    - ``events``: ``CtlEvent`` messages for ctl/event, in order.
    - ``state``: the ``CtlState`` message for ctl/state, or None.
    - ``replies``: jobs that ended or were refused: ``answer_jobs()`` answers them.
    - ``wait_setpoint``: lockstep only: wait for this policy tick's setpoint
      (``Inbox.wait_setpoint``), then call ``update`` again with the same arms.
    - ``new_arms``: the pair was new (a backend that publishes its arms'
      states publishes them then); ``t``: cell time; ``segment``: the running
      segment's id (for the backend's own events).
    """
    t: float = 0.0
    command: CommandPair | None = None
    events: list[dict] = field(default_factory=list)
    state: dict | None = None
    replies: list[tuple[Job, dict | None, str | None]] = field(default_factory=list)
    wait_setpoint: int | None = None
    new_arms: bool = False
    segment: str | None = None

    def answer_jobs(self) -> None:
        for job, reply, error in self.replies:
            job.answer(reply, error)
        self.replies = []


# --- the core -------------------------------------------------------------------

class ControllerCore:
    """The controller's decisions, tick by tick. ``settings``: the
    ``[controller]`` section (refused with the field named when unusable);
    ``clock``: ``"wall"`` or ``"lockstep"``."""

    def __init__(self, settings: dict[str, Any], clock: str, monotonic: Callable[[], float] = time.monotonic):
        check_settings(settings)
        if clock not in ("wall", "lockstep"):
            raise ValueError(f"clock: {clock!r} is not one of wall, lockstep")
        self.cfg = settings
        self.clock = clock
        self.lockstep = clock == "lockstep"
        self.sup = Supervisor(settings, clock)
        self.inbox = Inbox(settings, monotonic)
        self.state_every = max(1, int(settings["state_every"]))
        # a loop whose ctl/state nobody hears (the in-process engine without a
        # recorder) turns this off: the record is then not built at all
        self.state_wanted = True
        self.cycles = 0                      # ticks commanded
        self.events = 0                      # events emitted
        self.t_cell = 0.0
        self.arms: ArmPair | None = None     # the latest pair
        self._last_t = -math.inf
        self._armed = False
        self._arrival: int | None = None     # arrival of the latest pair
        self._answered: int | None = None    # lockstep: the arrival last commanded
        self._answered_key: tuple[int, float] | None = None   # ... and its (seq, t)
        self.repeats_ignored = 0             # lockstep: re-sent ticks not answered twice
        self._waited: int | None = None      # lockstep: the arrival a setpoint wait was asked for
        self._last_tick: float | None = None  # loop time the latest pair came
        self._waiting: list[tuple[Job, float]] = []     # jobs that came before any arm state
        self._running: dict[str, Job] = {}
        self._deferred: list[tuple[str | None, dict]] = []     # lockstep: replies waiting for the next tick
        self._last_fault = ""
        # the runtime's rejection counters (Node.rejected, .last_rejection): a
        # rejected arm state is a fault (safety.ArmMonitor); the loop hands them in
        self.rejected: Mapping[str, int] = {}
        self.last_rejection: Mapping[str, str] = {}

    def watch_rejections(self, rejected: Mapping[str, int], last_rejection: Mapping[str, str]) -> None:
        """Read these (live) counters every tick: ``node.rejected`` and ``node.last_rejection``."""
        self.rejected, self.last_rejection = rejected, last_rejection

    # -- the tick
    def update(self, t: float, period: float, arms: ArmPair | None) -> TickOutput:
        """One tick at loop time ``t`` with the latest pair (None before both
        arms have reported). ``period`` is the control period the supervisor
        steps by (``settings.period_s``); it is taken from the settings, and
        passed here for the ros2_control shape and checked."""
        if abs(period - self.sup.period) > 1e-12:
            raise ValueError(f"period {period} s is not the controller's period_s {self.sup.period} s")
        out = TickOutput(t=self.t_cell)
        taken = self.inbox.take()
        if taken.setpoint is not None:
            self.sup.setpoint = taken.setpoint
        self.sup.lcfa_alive = taken.lcfa_alive
        if self._last_tick is None:
            self._last_tick = t
        new = arms is not None and arms.arrival != self._arrival
        if new:
            assert arms is not None
            self._new_arms(arms, t, out)
        if taken.cell_reset and self.arms is not None:
            self._cell_reset(self.arms.follower.t, "the cell was reset", out)
        # a reply waits for the next tick (not a re-send of the one answered)
        next_tick = (new and self.arms is not None
                     and (self.arms.follower.seq, self.arms.follower.t) != self._answered_key)
        if self.lockstep and self._deferred and (next_tick or t - self._last_tick > self.cfg["lockstep_state_wait_s"]):
            for kind, reply in self._deferred:
                self._finish(kind, out, reply)
            self._deferred.clear()
        self._take_inputs(taken, t, out)
        if self.arms is None:
            return out
        if self.lockstep:
            self._lockstep_tick(t, out, taken.setpoint_timed_out)
        else:
            self._wall_tick(t, out)
        return out

    def fault(self, why: str, t: float) -> TickOutput:
        """The backend failed (it cannot be reached, refused a command): the
        running job ends with reason fault; ``fault`` is an event once per
        distinct reason. The loop stops the arms."""
        out = TickOutput(t=self.t_cell)
        if self._last_fault != why:
            self._event(out, "fault", why)
        self._last_fault = why
        follower = self.arms.follower if self.arms is not None else None
        kind, reply = self.sup.abandon("fault", follower.t if follower is not None else 0.0)
        self._finish(kind, out, reply)
        return out

    def stop(self) -> TickOutput:
        """The loop is stopping: every job still open is answered with an error."""
        out = TickOutput(t=self.t_cell)
        for job, _ in self._waiting:
            out.replies.append((job, None, "controller stopped"))
        self._waiting = []
        for kind in list(self._running):
            self._finish(kind, out, error="controller stopped")
        self.inbox.close()
        for job in self.inbox.take().jobs:
            out.replies.append((job, None, "controller stopped"))
        return out

    def status(self) -> dict:
        """Counters for ``controller/status`` (read from any thread: reads only)."""
        sup = self.sup
        job = sup.job
        return {
            "mode": "idle" if job is None else sup.job_kind,
            "job": getattr(job, "id", None) if job is not None else None,
            "phase": getattr(job, "phase", None) if job is not None else None,
            "estop": sup.estopped, "estop_reason": sup.estop_reason,
            "fault": sup.fault, "faults": sup.faults,
            "lcfa_alive": sup.lcfa_alive,
            "cycles": self.cycles,
            "commands_replaced": sup.guard.replaced, "last_replacement": sup.guard.last_reason,
            "segments": sup.segments_done, "moves": sup.moves_done, "last_reason": sup.last_reason,
            "events": self.events, "repeated_ticks_ignored": self.repeats_ignored,
        }

    def summary(self) -> dict:
        """The fields ctl/stats adds to its timing figures."""
        return {"mode": "idle" if self.sup.job is None else self.sup.job_kind, "replaced": self.sup.guard.replaced,
                "lead_limited": self.sup.lead_limited}

    # -- steps of a tick
    def _event(self, out: TickOutput, kind: str, detail: str = "", segment: str | None = None) -> None:
        msg: dict[str, Any] = {"t": self.t_cell, "kind": kind, "detail": detail}
        if segment:
            msg["segment"] = segment
        out.events.append(msg)
        self.events += 1

    def event(self, kind: str, detail: str = "", segment: str | None = None) -> dict:
        """A ``CtlEvent`` message at the current cell time (for the backend's
        own events: protective stops, watchdog faults), counted."""
        out = TickOutput()
        self._event(out, kind, detail, segment)
        return out.events[0]

    def _finish(self, kind: str | None, out: TickOutput, reply: dict | None = None, error: str | None = None) -> None:
        job = self._running.pop(kind, None) if kind is not None else None
        if job is not None:
            out.replies.append((job, reply, error))

    def _new_arms(self, arms: ArmPair, t: float, out: TickOutput) -> None:
        follower = arms.follower
        if follower.t < self._last_t - 1e-9:
            # the simulated cell was reset (its clock restarts): arms at a
            # new pose; an e-stop stays latched
            self._cell_reset(follower.t, "the cell was reset", out)
        self.arms, self._arrival = arms, arms.arrival
        self._last_t = self.t_cell = out.t = follower.t
        self._last_tick = t
        out.new_arms = True
        if not self._armed:
            self._armed = True
            self._event(out, "armed", f"backend={self.cfg['backend']} clock={self.clock}")

    def _cell_reset(self, t_cell: float, why: str, out: TickOutput) -> None:
        self._answered_key = None            # tick (0, 0.0) is a new tick again
        kind, reply = self.sup.cell_reset(t_cell)   # an e-stop stays latched: the operator releases it
        if reply is not None:
            self._finish(kind, out, reply)
            self._event(out, "fault", f"{why} during a job")

    def _take_inputs(self, taken: Taken, t: float, out: TickOutput) -> None:
        """E-stops first, then requests (started against the latest states)."""
        for reason in taken.estops:
            for e in self.sup.estop(reason):
                self._event(out, e.kind, e.detail)
        arms = self.arms
        for e in self.sup.watch_arms(arms.leader if arms else None, arms.follower if arms else None,
                                     self.rejected, self.last_rejection, t):
            self._event(out, e.kind, e.detail, getattr(self.sup.job, "id", None))
        for job in taken.jobs:
            self._waiting.append((job, t + self.cfg["first_state_wait_s"]))
        if not self._waiting:
            return
        if self.arms is None:
            # a request can overtake the first states (e.g. just after hw/reset)
            for job, deadline in [w for w in self._waiting if w[1] < t]:
                out.replies.append((job, None, "no arm states yet: is the arm backend (simhw) running?"))
            self._waiting = [w for w in self._waiting if w[1] >= t]
            return
        leader, follower = self.arms.leader, self.arms.follower
        waiting, self._waiting = self._waiting, []
        for job, _ in waiting:
            try:
                start = self.sup.start_segment if job.kind == "segment" else self.sup.start_move
                immediate = start(job.request, follower.t, leader, follower)
            except Refused as exc:
                out.replies.append((job, None, str(exc)))
                continue
            if immediate is not None:
                out.replies.append((job, immediate, None))
                self._event(out, "segment_ended" if job.kind == "segment" else "move_ended",
                            f"refused: {immediate['reason']}", job.request.get("id"))
                continue
            self._running[job.kind] = job
            if job.kind == "move":
                self._event(out, "move_started", f"pose={list(job.request['pose'])}")

    def _wall_tick(self, t: float, out: TickOutput) -> None:
        assert self.arms is not None
        age = t - self.arms.received
        if self.sup.active and age > self.cfg["stale_state_s"]:
            kind, reply = self.sup.abandon("peer_lost", self.arms.follower.t)
            self._event(out, "peer_lost", f"no arm state for {age:.3f} s")
            self._finish(kind, out, reply)
        self._command(t, out)

    def _lockstep_tick(self, t: float, out: TickOutput, timed_out: bool) -> None:
        assert self.arms is not None and self._last_tick is not None
        if not self.sup.active:
            return
        follower = self.arms.follower
        if self._answered != self._arrival:
            key = (follower.seq, follower.t)
            if key == self._answered_key:
                # simhw re-sent the tick it waits on (its wait outlasted
                # simhw.lockstep_republish_s, e.g. under load) after this tick
                # was answered: stepping the job again on the same state would
                # count the tick twice and change the episode
                self._answered = self._arrival
                self.repeats_ignored += 1
                return
            if self._waited != self._arrival and self.sup.needs_setpoint(follower.seq):
                self._waited = self._arrival
                out.wait_setpoint = self.sup.freshness.due_tick(follower.seq)
                return
            waited_out = timed_out and self._waited == self._arrival
            self._command(t, out, waited_out)
            self._answered, self._answered_key = self._arrival, key
        elif t - self._last_tick > self.cfg["lockstep_state_wait_s"]:
            kind, reply = self.sup.abandon("peer_lost", follower.t)
            self._event(out, "peer_lost", f"no tick for {t - self._last_tick:.1f} s")
            self._finish(kind, out, reply)

    def _command(self, t: float, out: TickOutput, waited_out: bool = False) -> None:
        """One control step: the supervisor's commands, events and state record."""
        assert self.arms is not None
        leader, follower = self.arms.leader, self.arms.follower
        cyc = self.sup.step(follower.t, leader, follower, t, waited_out)
        c = cyc.commands
        seq, tc = follower.seq, follower.t
        out.command = CommandPair(tc, seq, c.mode, ArmCommand(c.u_l, c.pose_l), ArmCommand(c.u_f, c.pose_f))
        segment = out.segment = cyc.segment
        for e in cyc.events:
            self._event(out, e.kind, e.detail, segment)
        self.cycles += 1
        if self.state_wanted and self.cycles % self.state_every == 0:
            job = self.sup.job
            msg: dict[str, Any] = {"t": tc, "seq": seq, "mode": cyc.mode, "z_f": follower.z(), "z_l": c.z_l}
            if job is not None and hasattr(job, "plane"):
                msg["plane"] = job.plane
            if segment:
                msg["segment"] = segment
            if cyc.c_con_mm is not None:
                msg["c_con"] = cyc.c_con_mm
            if cyc.err_mm is not None:
                msg["err"] = cyc.err_mm
            out.state = msg
        if cyc.reply is not None:
            if self.lockstep:
                # answered once the tick this last command steps to has come, so
                # that what the caller does next (a capture, a new job) starts
                # from that tick and not from a race with it
                self._deferred.append((cyc.reply_kind, cyc.reply))
            else:
                self._finish(cyc.reply_kind, out, cyc.reply)
