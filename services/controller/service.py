"""`decompgrind run controller`: the thin loop around the controller's core.

One loop for every clock and backend (ros2_control's read / update / write):

    arms = backend.read(t)               # backend.py: the arm-backend interface
    out = core.update(t, period, arms)   # core.py: every decision, no I/O
    backend.write(t, out.command)
    publish ctl/event, ctl/state; answer the jobs that ended
    clock.wait()                         # clock.py: wall pacer, the backend's period (UR), lockstep

- ``prepare(settings)`` applies the realtime settings (SCHED_FIFO, CPU
  affinity, mlockall; all off by default) before the Zenoh session opens, so
  Zenoh's threads inherit them.
- Zenoh's callback threads only fill the core's inbox (setpoints, e-stops,
  lcfa's liveliness, segment and move requests); ``ctl/segment`` and
  ``ctl/move`` handlers then wait for the job's reply (the client needs a
  query timeout longer than the job).
- Published: ``ctl/state`` every cycle that commands the arms (mode, z_f,
  z_l, plane, c_con, err), ``ctl/event``, and ``ctl/stats`` once a second
  (telemetry.py: compute time p50/p99/max, deadline misses, wake-up
  lateness, the backend write's time), computed off the loop's thread. Log
  lines go through a queue to a thread: nothing is logged synchronously in
  the loop.
- The e-stop latches until ``safety/estop {reason: "release"}``; a reset of
  the simulated cell keeps it. An arm fault (protective stop, a state out of
  range or rejected by the runtime) latches until the arms are healthy
  again (supervisor.py).
- ``controller.realtime.loop_process`` (default on, simhw backend): the
  loop runs in a process of its own, forked in ``prepare`` (loopproc.py);
  this process keeps the bus. The UR backend's loop stays here.
"""
from __future__ import annotations

import logging
import time

from decompgrind.shared import realtime
from decompgrind.shared.runtime import Node, ReplyError
from decompgrind.shared.settings import SettingsError

from .backend import ArmBackend, BackendError
from .backends import make_backend
from .clock import WallClock, make_clock
from .core import ArmPair, ControllerCore, JobFailed, TickOutput
from .settings import switch_interval_ok
from .telemetry import QueuedLogging, Stats

log = logging.getLogger("decompgrind.controller")


def prepare(cfg: dict) -> dict:
    rt = cfg["controller"]["realtime"]
    got = realtime.prepare(rt["fifo_priority"], rt["cpus"] or None, rt["mlockall"])
    si = rt["gil_switch_interval_s"]
    # a bad value is refused by check_settings, with its name, once the node is up
    got["gil_switch_interval_s"] = realtime.gil_switch_interval(si if switch_interval_ok(si) else 0.0)
    log.info("realtime: %s", got)
    if uses_loop_process(cfg["controller"]):
        from . import loopproc     # the loop in a process of its own, forked before Zenoh starts
        loopproc.start(cfg)
    return got


def uses_loop_process(cfg: dict) -> bool:
    """``realtime.loop_process`` applies to the simhw backend; the UR backend's
    arms are read and written by the loop itself, in the controller's process."""
    return bool(cfg["realtime"].get("loop_process")) and cfg["backend"] == "simhw"


class Controller:
    def __init__(self, node: Node, backend: ArmBackend | None = None):
        self.node = node
        self.cfg = cfg = node.cfg
        self.core = ControllerCore(cfg, node.clock)
        self.core.watch_rejections(node.rejected, node.last_rejection)   # a rejected arm state is a fault
        self.lockstep = node.clock == "lockstep"
        self.period = cfg["period_s"]
        if backend is None:
            settings = cfg
            if self.lockstep:     # each tick's command must go out, in order: no writer thread
                settings = {**cfg, "realtime": {**cfg["realtime"], "write_thread": False}}
            backend = make_backend(cfg["backend"], settings, node)
        self.backend = backend
        self.clock = make_clock(node.clock, self.period, backend, cfg["backend"])
        self.core.inbox.waker = self.clock.wake
        self.pub_state = node.publisher("ctl/state")
        self.pub_event = node.publisher("ctl/event")
        self.stats = Stats(node.publisher("ctl/stats"), self.period)
        self.pub_arm_states = None
        self._published_seq: int | None = None
        if backend.capabilities.publishes_state:
            self.pub_arm_states = (node.publisher("hw/leader/state"), node.publisher("hw/follower/state"))
        self.write_s = 0.0
        inbox = self.core.inbox
        node.subscribe("lcfa/setpoint", inbox.put_setpoint)
        node.subscribe("safety/estop", lambda msg: inbox.put_estop(msg["reason"]))
        node.watch("lcfa", inbox.put_lcfa_alive)
        node.serve("ctl/segment", lambda request: self._submit("segment", request))
        node.serve("ctl/move", lambda request: self._submit("move", request))
        node.status_extra = self.status

    def _submit(self, kind: str, request: dict) -> dict:
        """A Zenoh query thread: hand the request to the loop, wait for its reply."""
        try:
            return self.core.inbox.submit(kind, request).wait(self.node.stopping.is_set)
        except JobFailed as exc:
            raise ReplyError(str(exc)) from None

    # -- the loop --------------------------------------------------------------------
    def run(self) -> None:
        try:
            self.backend.connect()
        except BackendError as exc:
            raise SettingsError(f"controller.backend = {self.cfg['backend']}: {exc}") from None
        self.node.announce()
        with QueuedLogging():
            realtime.freeze_gc()
            if not self.lockstep and self.cfg["realtime"]["loop_above_zenoh"]:
                realtime.raise_this_thread(self.cfg["realtime"]["fifo_priority"])
            try:
                self.loop()
            finally:
                self.backend.stop()
                self.backend.disconnect()
                self.core.stop().answer_jobs()
                self.stats.close()

    def loop(self) -> None:
        core, backend, clock, period = self.core, self.backend, self.clock, self.period
        setpoint_wait_s = self.cfg["lockstep_setpoint_wait_s"]
        stopping = self.node.stopping.is_set
        late = 0.0
        while not stopping():
            self.node.progress()      # the systemd watchdog's proof that this loop cycles
            start, cpu0 = time.perf_counter(), time.thread_time()
            now = time.monotonic()
            try:
                arms = backend.read(now)
                out = core.update(now, period, arms)
                if out.wait_setpoint is not None:
                    # lockstep: the tick waits for its policy tick's setpoint
                    self.publish(out, arms)
                    core.inbox.wait_setpoint(out.wait_setpoint, setpoint_wait_s, stopping)
                    start, cpu0 = time.perf_counter(), time.thread_time()
                    now = time.monotonic()
                    out = core.update(now, period, arms)
                if out.command is not None:
                    w0 = time.perf_counter()
                    backend.write(now, out.command)
                    self.write_s = time.perf_counter() - w0
                self.publish(out, arms)
                if out.command is not None:
                    self.stats.add(time.perf_counter() - start, time.thread_time() - cpu0, late, self.write_s)
            except BackendError as exc:
                self.backend_fault(str(exc), now)
                time.sleep(0.1)      # the arms are unreachable: retry gently
                continue
            cycles = clock.pacer.cycles if isinstance(clock, WallClock) else core.cycles
            self.stats.maybe_flush(now, core.t_cell, clock.misses, cycles, core.summary())
            late = clock.wait()

    def publish(self, out: TickOutput, arms: ArmPair | None) -> None:
        if out.new_arms and self.pub_arm_states is not None and arms is not None:
            leader, follower = arms.to_msgs()
            # seq is the robot's cycle (ur backend): a package the loop read
            # twice is one state, published once (lcfa would count a duplicate)
            if follower["seq"] != self._published_seq:
                self._published_seq = follower["seq"]
                self.pub_arm_states[0].put(leader)
                self.pub_arm_states[1].put(follower)
        for msg in out.events:
            self.pub_event.put(msg)
        for kind, detail in self.backend.take_events():
            self.pub_event.put(self.core.event(kind, detail, out.segment))
        if out.state is not None:
            self.pub_state.put(out.state)
        out.answer_jobs()

    def backend_fault(self, why: str, now: float) -> None:
        """The backend failed: stop the arms, end the job with reason fault."""
        self.backend.stop()
        for kind, detail in self.backend.take_events():
            self.pub_event.put(self.core.event(kind, detail))
        out = self.core.fault(why, now)
        if out.events:
            log.error("arm backend: %s", why)
        self.publish(out, None)

    def status(self) -> dict:
        out = self.core.status()
        out.update({"backend": self.cfg["backend"], "capabilities": self.backend.capabilities.to_dict(),
                    "stats": self.stats.last})
        out.update(self.clock.status())
        out.update(self.backend.status())
        return out


def run(node: Node) -> None:
    if uses_loop_process(node.cfg):
        from . import loopproc
        return loopproc.run(node)
    Controller(node).run()
