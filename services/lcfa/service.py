"""`decompgrind run lcfa`: the 20 Hz policy server.

Subscribes to ``hw/follower/state``; for every state with ``seq % decimation
== 0`` it advances the policy one step and publishes ``lcfa/setpoint`` with
the state's ``seq`` and ``t_state``: in lockstep this is exactly the tick the
controller waits for. ``t`` is the cell time the setpoint exists at: the
state's time in lockstep (computing takes no simulated time), the state's
time plus the step's compute time on the wall clock.

Started without a usable model (setting ``model = ""``, a missing file, a
checkpoint that fails its checks) it stays up, answers ``lcfa/status`` with
``{"model": null, "reason": ...}`` and publishes nothing; the controller then
refuses policy segments (``no_policy``). A duplicate follower state (simhw
re-sends the tick it waits on after each sensor capture and every
``lockstep_republish_s`` of wall time) is not stepped twice: it is ignored and
counted (``repeated_ticks_ignored``, as the controller does); a seq that
jumps or goes back, or the same seq with another state (the cell reset
while its tick 0 waited), resets the recurrent state (see stream.py).
"""
from __future__ import annotations

import logging
import threading

from decompgrind.shared import realtime
from decompgrind.shared.runtime import Node
from decompgrind.shared.settings import resolve_path

from .cpu import limit_threads, pin
from .model import CheckpointError, describe
from .policy import Policy
from .stream import arm_z

log = logging.getLogger("decompgrind.lcfa")


def prepare(settings: dict) -> None:
    """Before Zenoh starts its threads: cap the thread pools, pin and raise
    the scheduling priority if asked (threads inherit both)."""
    cfg = settings["lcfa"]
    got = limit_threads(max(1, int(cfg["threads"])))
    cpus = pin(list(cfg["cpus"]))
    rt = realtime.prepare(fifo_priority=int(cfg["fifo_priority"])) if cfg["fifo_priority"] > 0 else {"fifo": False}
    log.info("inference threads %s, affinity %s, SCHED_FIFO %s", got, cpus, rt["fifo"])


def load_policy(cfg: dict) -> tuple[Policy | None, str]:
    """The configured policy, or None and the reason it cannot be served."""
    if not cfg["model"]:
        return None, "no model configured (lcfa.model is empty)"
    path = resolve_path(cfg["model"])
    if not path.exists():
        return None, f"model file {path} does not exist (train one: decompgrind train --out {cfg['model']})"
    try:
        return Policy.load(str(path), cfg["device"], cfg["decimation"], cfg["clip_margin"], cfg["period_s"]), ""
    except (CheckpointError, ValueError) as exc:
        return None, str(exc)


class LcfaServer:
    """The thin loop: validated follower states -> Policy -> setpoints."""

    def __init__(self, node: Node):
        self.node = node
        cfg = node.cfg
        self.policy, self.reason = load_policy(cfg)
        self.lockstep = node.clock == "lockstep"
        self.last_seq: int | None = None
        self.last_z: tuple[float, ...] | None = None
        self.published = 0
        self.repeats_ignored = 0
        self._lock = threading.Lock()
        self.pub = node.publisher("lcfa/setpoint")
        if self.policy is None:
            log.warning("serving no policy: %s", self.reason)
        else:
            log.info("serving %s on %s (clip margin %.2f)", self.policy.model_id, self.policy.device,
                     cfg["clip_margin"])

    def on_state(self, msg: dict) -> None:
        seq = msg["seq"]
        z = arm_z(msg)
        with self._lock:
            if seq == self.last_seq:
                # a re-sent lockstep tick carries the same state (only its t may
                # have been charged); the same seq with another state is a new
                # stream: the cell was reset while its tick 0 was waiting
                if z == self.last_z:
                    self.repeats_ignored += 1
                    return
                if self.policy is not None:
                    self.policy.reset()
            self.last_seq, self.last_z = seq, z
            if self.policy is None:
                return
            out = self.policy.push(seq, z)
            if out is None:
                return
            t = msg["t"] if self.lockstep else msg["t"] + out.compute_s
            self.pub.put({"t": t, "seq": out.seq, "t_state": msg["t"],
                          "z_l_hat": [float(v) for v in out.z_l_hat], "model_id": self.policy.model_id})
            self.published += 1

    def status(self) -> dict:
        if self.policy is None:
            return {"model": None, "reason": self.reason, "published": 0,
                    "repeated_ticks_ignored": self.repeats_ignored}
        return {**self.policy.stats(), "reason": "", "published": self.published,
                "repeated_ticks_ignored": self.repeats_ignored,
                "checkpoint": describe(self.policy.ckpt)}


def run(node: Node) -> None:
    server = LcfaServer(node)
    node.subscribe("hw/follower/state", server.on_state)
    node.status_extra = server.status
    node.announce()
    node.wait()
