"""The simulated cell (services/simhw) as an arm backend, over Zenoh.

States arrive on ``hw/{leader,follower}/state`` (validated by the runtime:
a malformed state never reaches the loop); commands go out on
``hw/{leader,follower}/command``. In lockstep a tick is complete when both
arms have reported the same (seq, t); simhw re-sends a tick it is still
waiting on, and a reset starts again at seq 0, so the pair (seq, t), not
seq alone, tells a new tick from a repeat.
"""
from __future__ import annotations

import threading
import time

from ..backend import ArmBackend


class SimhwBackend(ArmBackend):
    features = frozenset({"lockstep", "operator", "protective_stop"})

    def __init__(self, node):
        self.node = node
        self.cond = threading.Condition()
        self.latest: list[dict | None] = [None, None]
        self.arrivals = 0          # complete pairs seen
        self.consumed = 0          # complete pairs handed to read()
        self._last_pair = None
        self.last_arrival = 0.0
        self.repeats = 0
        self._woken = False
        self.pubs = None

    def connect(self) -> None:
        self.pubs = (self.node.publisher("hw/leader/command"), self.node.publisher("hw/follower/command"))
        self.node.subscribe("hw/leader/state", self._on_state(0))
        self.node.subscribe("hw/follower/state", self._on_state(1))

    def _on_state(self, arm: int):
        def on_state(msg: dict) -> None:
            with self.cond:
                self.latest[arm] = msg
                other = self.latest[1 - arm]
                if other is not None and other["seq"] == msg["seq"] and other["t"] == msg["t"]:
                    key = (msg["seq"], msg["t"])
                    if key == self._last_pair:
                        self.repeats += 1
                    self._last_pair = key
                    self.arrivals += 1
                    self.last_arrival = time.monotonic()
                    self.cond.notify_all()
        return on_state

    def read(self, timeout: float) -> tuple[dict, dict] | None:
        with self.cond:
            if self.node.clock == "lockstep":
                ready = self.cond.wait_for(lambda: self.arrivals > self.consumed or self._woken, timeout)
                self._woken = False
                if not ready or self.arrivals == self.consumed:
                    return None
                self.consumed = self.arrivals
            leader, follower = self.latest
            if leader is None or follower is None:
                return None
            return leader, follower

    def wake(self) -> None:
        """Make a blocked read() return early (a request or an e-stop came)."""
        with self.cond:
            self._woken = True
            self.cond.notify_all()

    def send(self, leader_cmd: dict, follower_cmd: dict) -> tuple[dict, dict]:
        self.pubs[0].put(leader_cmd)
        self.pubs[1].put(follower_cmd)
        return leader_cmd, follower_cmd

    def stop(self) -> None:
        # simhw brakes an arm whose command stream stops; the loop has
        # already sent brake commands by the time it calls this.
        pass

    def disconnect(self) -> None:
        self.pubs = None

    def status(self) -> dict:
        return {"state_pairs": self.arrivals, "repeated_ticks": self.repeats}
