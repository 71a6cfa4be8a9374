"""The controller bound in-process: its ``ControllerCore`` on the lockstep
protocol, driven by direct calls.

The core decides (services/controller/core.py); this is the loop around
it that services/controller/service.py runs over Zenoh, without threads:
a ``ctl/segment`` or ``ctl/move`` handler submits the job to the core's
inbox and calls ``update`` until the job is answered, each call in the
order of docs/architecture.md, "Clocks":

1. simhw has published tick k (lcfa answered a policy tick during that
   publication: its setpoint is in the inbox); the pair is new;
2. ``update`` asks for the setpoint of the policy tick when it needs one:
   ``Inbox.wait_setpoint`` with no wait (it came, or nothing will bring it:
   the bus path's wait that times out), then ``update`` again;
3. the command pair goes to simhw, which steps and publishes tick k+1;
4. the next ``update`` reads tick k+1 and answers the job then (the bus
   path's deferred reply).
"""
from __future__ import annotations

import time

from decompgrind.services.controller.core import ArmPair, ControllerCore, JobFailed
from decompgrind.shared.runtime import ReplyError
from decompgrind.shared.settings import SettingsError

from .bus import LocalNode


class InprocessController:
    def __init__(self, node: LocalNode):
        self.node, self.cfg = node, node.cfg
        if self.cfg["backend"] != "simhw":
            raise SettingsError(f"engine inprocess: controller.backend = {self.cfg['backend']}: only the simulated "
                                "cell (simhw) runs in-process")
        self.core = ControllerCore(self.cfg, "lockstep")
        self.period = self.cfg["period_s"]
        self.pub_cmd = (node.publisher("hw/leader/command"), node.publisher("hw/follower/command"))
        self.pub_state = node.publisher("ctl/state")
        self.pub_event = node.publisher("ctl/event")
        self.latest: list[dict | None] = [None, None]
        self.arms: ArmPair | None = None
        self.arrivals = 0
        node.subscribe("hw/leader/state", self._on_state(0))
        node.subscribe("hw/follower/state", self._on_state(1))
        node.subscribe("lcfa/setpoint", self.core.inbox.put_setpoint)
        node.subscribe("safety/estop", lambda msg: self.core.inbox.put_estop(msg["reason"]))
        node.serve("ctl/segment", lambda req: self.run_job("segment", req))
        node.serve("ctl/move", lambda req: self.run_job("move", req))
        node.status_extra = lambda: {**self.core.status(), "backend": self.cfg["backend"], "engine": "inprocess"}

    def _on_state(self, arm: int):
        # a tick is complete when both arms reported the same (seq, t), as in the simhw backend
        def on_state(msg: dict) -> None:
            self.latest[arm] = msg
            other = self.latest[1 - arm]
            if other is not None and other["seq"] == msg["seq"] and other["t"] == msg["t"]:
                self.arrivals += 1
                self.arms = ArmPair.from_msgs(self.latest[0], self.latest[1], self.arrivals, time.monotonic())
        return on_state

    def on_lcfa(self, alive: bool) -> None:
        self.core.inbox.put_lcfa_alive(alive)

    def update(self) -> None:
        core = self.core
        core.state_wanted = bool(self.pub_state.subscribers or self.pub_state.taps)
        out = core.update(time.monotonic(), self.period, self.arms)
        if out.wait_setpoint is not None:
            self._emit(out)
            core.inbox.wait_setpoint(out.wait_setpoint, 0.0)
            out = core.update(time.monotonic(), self.period, self.arms)
        self._emit(out)

    def _emit(self, out) -> None:
        if out.command is not None:
            leader_cmd, follower_cmd = out.command.to_msgs()
            self.pub_cmd[0].put(leader_cmd)
            self.pub_cmd[1].put(follower_cmd)      # simhw steps and publishes the next tick here
        for msg in out.events:
            self.pub_event.put(msg)
        if out.state is not None:
            self.pub_state.put(out.state)
        out.answer_jobs()

    def run_job(self, kind: str, request: dict) -> dict:
        job = self.core.inbox.submit(kind, request)
        arrivals = -1
        while not job.done:
            if self.arrivals == arrivals and self.core.sup.job is not None:
                # simhw did not step on the last command (it refused the pair): over
                # Zenoh the job would end peer_lost after lockstep_state_wait_s
                raise ReplyError(f"{kind}: simhw did not step on the controller's command")
            arrivals = self.arrivals
            self.update()
        try:
            return job.wait()
        except JobFailed as exc:
            raise ReplyError(str(exc)) from None
