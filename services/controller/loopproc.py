"""The 1 kHz loop in a process of its own (``controller.realtime.loop_process``).

Every Zenoh callback, every decode and every status answer of the
controller's process shares the GIL with its loop (issue 19: that is what
kept the loop's p99 at 70-250 us and let a 4 MB query stall it). Here the
loop runs ``ControllerCore`` (core.py) in a child process that has no Zenoh
session at all; the bus-facing process keeps the session, the simhw
backend's subscriptions and command writer, and the queryables. What
crosses between them (``controller.realtime.loop_exchange``):

- ``"shm"`` (the default): the arm states and each tick's command,
  ctl/state and ctl/event through shared memory (exchange.py: a seqlock
  slot the loop reads on its own thread, a ring the bus side drains, a
  pipe byte to wake the reader); the rest, below, over the socket pair;
- ``"socket"``: everything as plain messages over one socket pair:

- bus -> loop: each new arm state pair (sent from the Zenoh callback that
  completes it, with its arrival number and time), setpoints (already
  validated), e-stops, lcfa's liveliness, segment and move jobs, and the
  runtime's rejection counters of the arm state keys when they change;
- loop -> bus: one message per tick (its command pair, ctl/event and
  ctl/state messages and job replies: one pickle, one write), each
  second's raw timing window (the bus side summarises it into ctl/stats:
  numpy's percentiles would hold the loop's GIL), and a status snapshot
  every 0.1 s.

The child is forked in ``prepare`` (before the Zenoh session opens, so it
holds no Zenoh thread and inherits the realtime settings). In the child a
reader thread feeds the core's inbox (and, over the socket, the latest
pair; from shared memory the loop thread reads the pair itself); the loop thread
paces (wall) or waits for each new pair (lockstep) and calls
``core.update`` exactly as the single-process loop does, so a lockstep run
takes the same decisions in the same order: the core is the same, and
each tick's pair reaches it before the tick is answered. Either side
stops when the other goes (end of file on the socket): without the loop
no command leaves, and simhw brakes an arm whose commands go stale.

The simhw backend only: the UR backend's arms live in the controller's
process and are read and written by the loop itself.
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import select
import signal
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

from decompgrind.shared import realtime
from decompgrind.shared.settings import SettingsError

from . import safety
from .core import ArmPair, ControllerCore, Job
from .exchange import Exchange, command_from_record, command_record

log = logging.getLogger("decompgrind.controller")
STATUS_EVERY_S = 0.1

_child: tuple[Any, Connection, Exchange | None] | None = None   # (the loop process, its socket, shared memory)


# --- the child: the loop ----------------------------------------------------------

class LoopSide:
    def __init__(self, cfg: dict, clock: str, conn: Connection, exchange: Exchange | None = None):
        self.cfg, self.clock, self.conn = cfg, clock, conn
        self.exchange = exchange           # None: the arm states and each tick's output cross the socket
        self.core = ControllerCore(cfg, clock)
        self.period = cfg["period_s"]
        self.rejected: dict[str, int] = {}
        self.last_rejection: dict[str, str] = {}
        self.core.watch_rejections(self.rejected, self.last_rejection)
        self.pair_cond = threading.Condition()
        self.pair: ArmPair | None = None
        self.jobs: dict[Job, int] = {}
        self.jobs_lock = threading.Lock()
        self.send_lock = threading.Lock()
        self.stopping = threading.Event()

    def send(self, item: tuple) -> None:
        with self.send_lock:
            self.conn.send(item)

    def read(self) -> None:
        """The reader thread: everything from the bus into the inbox."""
        inbox = self.core.inbox
        try:
            while True:
                item = self.conn.recv()
                what = item[0]
                if what == "arms":
                    _, leader, follower, arrival, received = item
                    with self.pair_cond:
                        self.pair = ArmPair.from_msgs(leader, follower, arrival, received)
                        self.pair_cond.notify_all()
                elif what == "setpoint":
                    try:
                        inbox.put_setpoint(item[1])
                    except Exception:          # checked on the bus side already
                        pass
                elif what == "estop":
                    inbox.put_estop(item[1])
                elif what == "alive":
                    inbox.put_lcfa_alive(item[1])
                elif what == "job":
                    _, job_id, kind, request = item
                    with self.jobs_lock:        # the loop may answer it before submit returns
                        self.jobs[inbox.submit(kind, request)] = job_id
                elif what == "rejected":
                    self.rejected.update(item[1])
                    self.last_rejection.update(item[2])
                elif what == "stop":
                    break
        except (EOFError, OSError):
            pass
        self.stopping.set()
        with self.pair_cond:
            self.pair_cond.notify_all()
        inbox.close()

    def latest_pair(self) -> ArmPair | None:
        """The latest pair: from shared memory, read on the loop's own thread, or
        as the reader thread last set it."""
        if self.exchange is not None:
            got = self.exchange.read_states()
            if got is not None:
                self.pair = ArmPair.from_msgs(*got)
        return self.pair

    def wait_pair(self, seen: int | None, timeout_s: float) -> ArmPair | None:
        """Lockstep: wait until a pair other than arrival ``seen`` came (or the timeout, or stopping)."""
        if self.exchange is None:
            with self.pair_cond:
                def ready() -> bool:
                    return self.stopping.is_set() or (self.pair is not None and self.pair.arrival != seen)
                self.pair_cond.wait_for(ready, timeout_s)
                return self.pair
        fd = self.exchange.state_r
        deadline = time.monotonic() + timeout_s
        while True:
            pair = self.latest_pair()
            left = deadline - time.monotonic()
            if self.stopping.is_set() or (pair is not None and pair.arrival != seen) or left <= 0:
                return pair
            if select.select([fd], [], [], left)[0]:
                try:
                    os.read(fd, 65536)     # the pokes; the slot holds the pair
                except BlockingIOError:
                    pass

    def publish(self, out) -> None:
        """One tick's output as one message: a record in shared memory, or one
        pickle and one write on the socket (replies always: they are rare, and
        may be large)."""
        cmd = out.command                  # a CommandPair: the bus side hands it to the backend's write
        answered: tuple = ()
        if out.replies:
            with self.jobs_lock:
                answered = tuple((self.jobs.pop(job, -1), reply, error) for job, reply, error in out.replies)
            out.replies = []
        if cmd is None and not out.events and out.state is None and not answered:
            return
        if (self.exchange is not None and not answered
                and self.exchange.put_out((command_record(cmd), out.events, out.state))):
            return
        self.send(("out", cmd, out.events, out.state, answered))

    def run(self) -> None:
        from .telemetry import Stats     # the same per-second summary as the single-process loop
        reader = threading.Thread(target=self.read, daemon=True, name="loop-reader")
        reader.start()
        # each second's raw window goes to the bus side, which summarises it (numpy) off this GIL
        stats = Stats(None, self.period, forward=lambda window: self.send(("stats", window)))
        realtime.freeze_gc()
        rt = self.cfg["realtime"]
        if self.clock == "wall" and rt["loop_above_zenoh"]:
            realtime.raise_this_thread(rt["fifo_priority"])
        try:
            if self.clock == "lockstep":
                self._lockstep(stats)
            else:
                self._wall(stats)
        finally:
            out = self.core.stop()
            try:
                self.publish(out)
            except OSError:
                pass
            stats.close()

    def _status(self, now: float, next_status: float, pacer=None) -> float:
        if now < next_status:
            return next_status
        st = self.core.status()
        if pacer is not None:
            st.update({"pacer_cycles": pacer.cycles, "deadline_misses": pacer.misses})
        st["loop_process"] = os.getpid()
        st["loop_exchange"] = "socket" if self.exchange is None else "shm"
        if self.exchange is not None:
            st["exchange_fallbacks"] = self.exchange.fallbacks
        self.send(("status", st))
        return now + STATUS_EVERY_S

    def _wall(self, stats) -> None:
        pacer = realtime.Pacer(self.period)
        late, next_status = 0.0, 0.0
        while not self.stopping.is_set():
            start, cpu0 = time.perf_counter(), time.thread_time()
            now = time.monotonic()
            out = self.core.update(now, self.period, self.latest_pair())
            p0 = time.perf_counter()
            if out.events:     # status first: an event never outruns the status that explains it
                next_status = self._status(now, 0.0, pacer)
            self.publish(out)
            if out.command is not None:      # "write": the hand-off to the bus process
                end = time.perf_counter()
                stats.add(end - start, time.thread_time() - cpu0, late, end - p0)
            stats.maybe_flush(now, self.core.t_cell, pacer.misses, pacer.cycles, self.core.summary())
            next_status = self._status(now, next_status, pacer)
            late = pacer.wait()

    def _lockstep(self, stats) -> None:
        wait_s = self.cfg["lockstep_setpoint_wait_s"]
        seen, next_status = None, 0.0
        while not self.stopping.is_set():
            pair = self.wait_pair(seen, 0.05)
            seen = pair.arrival if pair is not None else None
            start, cpu0 = time.perf_counter(), time.thread_time()
            now = time.monotonic()
            out = self.core.update(now, self.period, pair)
            if out.wait_setpoint is not None:
                self.publish(out)
                self.core.inbox.wait_setpoint(out.wait_setpoint, wait_s, self.stopping.is_set)
                out = self.core.update(time.monotonic(), self.period, pair)
            if out.events:
                next_status = self._status(now, 0.0)
            self.publish(out)
            if out.command is not None:
                stats.add(time.perf_counter() - start, time.thread_time() - cpu0, 0.0, 0.0)
            stats.maybe_flush(now, self.core.t_cell, 0, self.core.cycles, self.core.summary())
            next_status = self._status(now, next_status)


def _child_main(cfg: dict, clock: str, conn: Connection, parent_end: Connection,
                exchange: Exchange | None) -> None:
    parent_end.close()
    if exchange is not None:
        exchange.close_fds(exchange.state_w, exchange.out_r)     # the bus side's ends
    signal.signal(signal.SIGINT, signal.SIG_IGN)      # the bus side stops us (or its end of the socket does)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        LoopSide(cfg, clock, conn, exchange).run()
    except Exception:
        log.exception("controller loop process failed")
        os._exit(1)
    os._exit(0)


def start(settings: dict) -> None:
    """Fork the loop process (from ``prepare``, before Zenoh starts any thread)."""
    global _child
    cfg = settings["controller"]
    ctx = multiprocessing.get_context("fork")
    bus_end, loop_end = ctx.Pipe(duplex=True)
    exchange = Exchange() if cfg["realtime"]["loop_exchange"] == "shm" else None
    proc = ctx.Process(target=_child_main, args=(cfg, settings["clock"], loop_end, bus_end, exchange),
                       name="controller-loop", daemon=True)
    proc.start()
    loop_end.close()
    if exchange is not None:
        exchange.close_fds(exchange.state_r, exchange.out_w)     # the loop side's ends
    _child = (proc, bus_end, exchange)


# --- the parent: the bus ----------------------------------------------------------

class BusSide:
    """The controller's bus-facing process around the loop process."""

    def __init__(self, node, proc: multiprocessing.Process, conn: Connection, exchange: Exchange | None = None):
        from .backends.simhw import SimhwBackend
        from .settings import check_settings
        self.node, self.proc, self.conn, self.exchange = node, proc, conn, exchange
        self.cfg = cfg = node.cfg
        check_settings(cfg)
        self.send_lock = threading.Lock()
        self.forward_lock = threading.Lock()
        if node.clock == "lockstep":     # each tick's command must go out, in order: no writer thread
            cfg = {**cfg, "realtime": {**cfg["realtime"], "write_thread": False}}
        self.backend = SimhwBackend(cfg, node)
        self.pub_state = node.publisher("ctl/state")
        self.pub_event = node.publisher("ctl/event")
        self.pub_stats = node.publisher("ctl/stats")
        self.waiting: dict[int, tuple[threading.Event, list]] = {}
        self.next_job = 0
        self.jobs_lock = threading.Lock()
        self.loop_status: dict[str, Any] = {}
        from .telemetry import Stats
        self.stats = Stats(self.pub_stats, cfg["period_s"])     # summarises the loop's windows here
        self.forwarded = 0
        self.loop_died = False

    def send(self, item: tuple) -> None:
        with self.send_lock:
            self.conn.send(item)

    # -- Zenoh threads
    def _forwarding_state_handler(self, arm: int):
        inner = self.backend._on_state(arm)
        backend = self.backend
        sent = [0]

        def on_state(msg: dict) -> None:
            with self.forward_lock:                 # the two arms' callbacks may run on two threads
                inner(msg)
                with backend.lock:
                    pair, arrival, wall = backend._pair, backend._pair_arrival, backend._pair_wall
                if pair is None or arrival == sent[0]:
                    return
                sent[0] = arrival                   # this state completed a pair: hand it on at once, in order
                try:
                    if self.exchange is not None:   # lockstep's loop waits for each pair: poke it
                        self.exchange.put_states(pair[0], pair[1], arrival, wall, self.node.clock == "lockstep")
                    else:
                        self.send(("arms", pair[0], pair[1], arrival, wall))
                    self.forwarded += 1
                except OSError:
                    pass
        return on_state

    def on_setpoint(self, msg: dict) -> None:
        safety.check_setpoint(msg, self.cfg)        # BadMessage: counted as rejected, never forwarded
        self.send(("setpoint", msg))

    def _submit(self, kind: str, request: dict) -> dict:
        from decompgrind.shared.runtime import ReplyError
        done = threading.Event()
        slot: list[Any] = []
        with self.jobs_lock:
            job_id = self.next_job
            self.next_job += 1
            self.waiting[job_id] = (done, slot)
        self.send(("job", job_id, kind, request))
        while not done.wait(0.2):
            if self.node.stopping.is_set() or not self.proc.is_alive():
                raise ReplyError("controller is stopping")
        reply, error = slot
        if error is not None:
            raise ReplyError(error)
        return reply

    def status(self) -> dict:
        out = dict(self.loop_status)
        out.update({"stats": self.stats.last, "backend": self.cfg["backend"],
                    "capabilities": self.backend.capabilities.to_dict(), "pairs_forwarded": self.forwarded})
        out.update(self.backend.status())
        return out

    # -- the bus process's own threads
    def _out(self, cmd, events: list, state: dict | None, answered) -> None:
        if cmd is not None:
            self.backend.write(time.monotonic(), cmd)
        for msg in events:
            self.pub_event.put(msg)
        if state is not None:
            self.pub_state.put(state)
        for job_id, reply, error in answered:
            with self.jobs_lock:
                waiter = self.waiting.pop(job_id, None)
            if waiter is not None:
                waiter[1].extend((reply, error))
                waiter[0].set()

    def _handle(self, item: tuple) -> None:
        what = item[0]
        if what == "out":
            self._out(*item[1:])
        elif what == "stats":
            self.stats.jobs.put(item[1])
        elif what == "status":
            # a snapshot every 0.1 s (and with every tick that has events) from
            # the loop's own thread: the systemd watchdog's proof that it cycles
            self.loop_status = item[1]
            self.node.progress()

    def _drain_ring(self) -> None:
        assert self.exchange is not None
        self.exchange.drain_out_pipe()
        for cmd, events, state in self.exchange.take_out():
            self._out(command_from_record(cmd), events, state, ())

    def _receive(self) -> None:
        """Everything the loop sends: commands out, messages published, replies
        answered. The ring first: the loop put its records there before anything
        it sent on the socket after them."""
        from multiprocessing.connection import wait
        ring = self.exchange.out_r if self.exchange is not None else None
        try:
            while True:
                if ring is None:
                    self._handle(self.conn.recv())
                    continue
                wait([self.conn, ring])
                # a status snapshot the loop sent before a tick's events is
                # taken first, so that status is never older than an event
                # published after it; everything else keeps its order
                later = []
                while self.conn.poll(0):
                    item = self.conn.recv()
                    self._handle(item) if item[0] == "status" else later.append(item)
                self._drain_ring()
                for item in later:
                    self._handle(item)
        except (EOFError, OSError):
            pass
        if not self.node.stopping.is_set():
            log.error("the controller's loop process is gone: stopping")
            self.loop_died = True
            self.node.stopping.set()

    def _watch_rejections(self) -> None:
        last: dict[str, int] = {}
        while not self.node.stopping.wait(0.005):
            now = {k: self.node.rejected.get(k, 0) for k in safety.ARM_STATE_KEYS}
            if now != last:
                last = now
                try:
                    self.send(("rejected", now, {k: self.node.last_rejection.get(k, "") for k in now}))
                except OSError:
                    return

    def run(self) -> None:
        node = self.node
        # the backend's connect(), with its state callbacks wrapped to forward each pair
        self.backend.pubs = (node.publisher("hw/leader/command"), node.publisher("hw/follower/command"))
        if self.backend.write_thread:
            from .backends.simhw import CommandWriter
            self.backend.writer = CommandWriter(self.backend.pubs)
        node.subscribe("hw/leader/state", self._forwarding_state_handler(0))
        node.subscribe("hw/follower/state", self._forwarding_state_handler(1))
        node.subscribe("lcfa/setpoint", self.on_setpoint)
        node.subscribe("safety/estop", lambda msg: self.send(("estop", msg["reason"])))
        node.watch("lcfa", lambda alive: self.send(("alive", alive)))
        node.serve("ctl/segment", lambda req: self._submit("segment", req))
        node.serve("ctl/move", lambda req: self._submit("move", req))
        node.status_extra = self.status
        threads = [threading.Thread(target=self._receive, daemon=True, name="bus-receive"),
                   threading.Thread(target=self._watch_rejections, daemon=True, name="bus-rejections")]
        for t in threads:
            t.start()
        node.announce()
        try:
            node.wait()
        finally:
            try:
                self.send(("stop",))
            except OSError:
                pass
            self.proc.join(5)
            if self.proc.is_alive():
                self.proc.kill()
            self.backend.disconnect()
            self.stats.close()
            with self.jobs_lock:
                for done, slot in self.waiting.values():
                    slot.extend((None, "controller stopped"))
                    done.set()
        if self.loop_died:          # a failure, so that the launcher (or systemd) restarts the controller
            raise SystemExit("the controller's loop process is gone")


def run(node) -> None:
    """``service.run`` with ``controller.realtime.loop_process`` set."""
    if _child is None:
        raise SettingsError("controller.realtime.loop_process: the loop process was not started "
                            "(prepare() starts it before the Zenoh session opens)")
    BusSide(node, *_child).run()
