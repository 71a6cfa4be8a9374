"""What leaves the control loop off its thread: ``Stats`` (ctl/stats, once
a second, percentiles computed on a helper thread) and ``QueuedLogging``
(every log record through a queue to a listener thread: nothing is logged
synchronously in the loop)."""
from __future__ import annotations

import logging
import logging.handlers
import math
import queue
import threading
import time
from array import array

import numpy as np

from decompgrind.shared import realtime


class Stats:
    """Per-cycle compute time and wake-up lateness, summarised once a second
    on a helper thread (percentiles cost more than a cycle's budget).
    ``forward``: no thread here; each second's raw window goes to
    ``forward(window)`` instead, for ``summarise`` on another process's
    thread (the loop process: numpy there would hold the loop's GIL)."""

    def __init__(self, publisher, period_s: float, capacity: int = 8192, forward=None):
        self.pub, self.period = publisher, period_s
        self.capacity = capacity
        self.compute = array("d", bytes(8 * capacity))
        self.cpu = array("d", bytes(8 * capacity))
        self.late = array("d", bytes(8 * capacity))
        self.write = array("d", bytes(8 * capacity))
        self.n = 0
        self.window_start = time.monotonic()
        self.misses_at_start = 0
        self.jobs: queue.SimpleQueue = queue.SimpleQueue()
        self.last: dict = {}
        self.forward = forward
        if forward is None:
            self.thread = threading.Thread(target=self._work, daemon=True, name="ctl-stats")
            self.thread.start()

    def add(self, compute_s: float, cpu_s: float, late_s: float, write_s: float) -> None:
        """One cycle: wall time of its work, CPU time of the loop's thread for
        it (the same minus preemption), how late the cycle woke up, and the
        wall time of the backend's write (the commands leaving the process:
        where a loop that waits, rather than works, waits)."""
        if self.n < self.capacity:
            self.compute[self.n] = compute_s
            self.cpu[self.n] = cpu_s
            self.late[self.n] = late_s
            self.write[self.n] = write_s
            self.n += 1

    def maybe_flush(self, now: float, t_cell: float, misses: int, cycles: int, extra: dict) -> None:
        if now - self.window_start < 1.0:
            return
        n = self.n
        window = (self.compute[:n], self.cpu[:n], self.late[:n], self.write[:n], now - self.window_start,
                  misses - self.misses_at_start, t_cell, misses, cycles, extra)
        if self.forward is not None:
            self.forward(window)
        else:
            self.jobs.put(window)
        self.n, self.window_start, self.misses_at_start = 0, now, misses

    def summarise(self, window: tuple) -> dict:
        """One ``ctl/stats`` message from a window ``maybe_flush`` made."""
        compute, cpu, late, write, seconds, misses, t_cell, total_misses, cycles, extra = window
        n = len(compute)
        # numpy on the raw buffers: this thread holds the GIL for as short a time as possible
        cpt, cpu_us, lat, write_us = (realtime.percentiles(np.frombuffer(a, dtype=np.float64) * 1e6)
                                      for a in (compute, cpu, late, write))
        msg = {"t": t_cell, "window_s": seconds, "cycles": n, "period_s": self.period,
               "compute_us": cpt, "cpu_us": cpu_us, "lateness_us": lat, "write_us": write_us,
               "deadline_misses": misses,
               "miss_rate": misses / n if n else 0.0, "total_misses": total_misses,
               "total_cycles": cycles, **extra}
        return {k: ({kk: (vv if math.isfinite(vv) else 0.0) for kk, vv in v.items()} if isinstance(v, dict) else v)
                for k, v in msg.items()}

    def _work(self) -> None:
        while True:
            job = self.jobs.get()
            if job is None:
                return
            msg = self.last = self.summarise(job)
            try:
                self.pub.put(msg)
            except Exception:   # session closing
                return

    def close(self) -> None:
        self.jobs.put(None)


class QueuedLogging:
    """Route every log record through a queue to a listener thread."""

    def __enter__(self):
        root = logging.getLogger()
        self.handlers = root.handlers[:]
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.listener = logging.handlers.QueueListener(self.q, *self.handlers, respect_handler_level=True)
        root.handlers = [logging.handlers.QueueHandler(self.q)]
        self.listener.start()
        return self

    def __exit__(self, *exc):
        self.listener.stop()
        logging.getLogger().handlers = self.handlers
