"""Protective limits of the simulated arms, like a UR's safety system: no
I/O, one check per tick, hooked into ``Cell.step``.

A UR protective-stops when its safety limits are violated (TCP force, TCP
speed, safety planes, joint torque) and stays stopped until someone unlocks
it (the teach pendant or the dashboard's "unlock protective stop"). The same
here, per arm:

- before the step, a command whose force-dimension input is over
  ``command_force_n`` on an axis (what the drives could not deliver) is not
  applied: the arm stops instead;
- after the step, the arm stops when the external force on its tool is over
  ``force_n`` (follower: |(F_N, F_T)| of the belt contact; leader: the
  hand's), its tool speed |(dx0, dx1)| over ``tcp_speed_m_s``, or its tool
  position outside the box ``workspace_min_m``..``workspace_max_m`` [X, Y,
  Z] while moving further out (an arm stopped outside may be brought back).

A stopped arm brakes to rest and holds (``Arm.braked``); its state says
``stopped: true`` and ``protective: <why>``, and the cell's status names it.
``unlock(arm)`` clears the latch once the arm is at rest: the explicit step
a person takes on a real arm (simhw serves it as ``hw/unlock``). A reset of
the simulated cell (new arms at the safe pose) clears it too.
"""
from __future__ import annotations

import math

ARMS = ("leader", "follower")


class Protection:
    def __init__(self, cfg: dict):
        self.command_force_n = float(cfg["command_force_n"])
        self.force_n = float(cfg["force_n"])
        self.speed = float(cfg["tcp_speed_m_s"])
        self.lo = tuple(float(v) for v in cfg["workspace_min_m"])
        self.hi = tuple(float(v) for v in cfg["workspace_max_m"])
        self.rest_m_s = float(cfg["rest_m_s"])
        if self.command_force_n <= 0 or self.force_n <= 0 or self.speed <= 0 or len(self.lo) != 3 \
                or len(self.hi) != 3 or any(a >= b for a, b in zip(self.lo, self.hi)):
            raise ValueError("simhw.protective: positive limits and a [X, Y, Z] box with min < max expected")
        self.reasons: dict[str, str] = {}
        self.stops = 0
        self._last: dict[str, tuple[float, float, float]] = {}   # tool position at the last check

    @property
    def active(self) -> bool:
        return bool(self.reasons)

    def clear(self) -> None:
        self.reasons.clear()
        self._last.clear()

    def _stop(self, arm: str, why: str) -> None:
        if arm not in self.reasons:
            self.reasons[arm] = why
            self.stops += 1

    def gate(self, cmd_leader, cmd_follower):
        """The commands the step may apply: None (brake) for a stopped arm
        and for a command no drive could follow (which stops the arm)."""
        lim = self.command_force_n
        if (not self.reasons and cmd_leader is not None and cmd_follower is not None
                and abs(cmd_leader.u0) <= lim and abs(cmd_leader.u1) <= lim
                and abs(cmd_follower.u0) <= lim and abs(cmd_follower.u1) <= lim):
            return cmd_leader, cmd_follower      # the 1 kHz case: both arms free, both commands within the limit
        out = []
        for arm, cmd in zip(ARMS, (cmd_leader, cmd_follower)):
            if cmd is not None and arm not in self.reasons:
                for axis, u in enumerate((cmd.u0, cmd.u1)):
                    if not abs(u) <= self.command_force_n:      # NaN included
                        self._stop(arm, f"command u[{axis}] = {u:.1f} N over the drive limit {self.command_force_n} N")
                        break
            out.append(None if arm in self.reasons else cmd)
        return out[0], out[1]

    def check(self, arm_name: str, arm, force: tuple[float, float]) -> None:
        """After the step: stop ``arm`` (physics.Arm) past a limit."""
        here = (arm.x0, arm.y, arm.x1)
        before = self._last.get(arm_name, here)
        self._last[arm_name] = here
        if arm_name in self.reasons:
            arm.braked = True
            return
        why = None
        f = math.hypot(force[0], force[1])
        v = math.hypot(arm.v0, arm.v1)
        if not f <= self.force_n:
            why = f"tool force {f:.1f} N over {self.force_n} N"
        elif not v <= self.speed:
            why = f"tool speed {v:.3f} m/s over {self.speed} m/s"
        elif not (self.lo[0] <= here[0] <= self.hi[0] and self.lo[1] <= here[1] <= self.hi[1]
                  and self.lo[2] <= here[2] <= self.hi[2]):
            # outside the box (or not finite): which axis, and whether moving further out
            for axis in range(3):
                p, moved = here[axis], here[axis] - before[axis]
                if (p < self.lo[axis] and moved < 0.0) or (p > self.hi[axis] and moved > 0.0) or not math.isfinite(p):
                    why = f"tool {'XYZ'[axis]} = {p:.4f} m outside the box [{self.lo[axis]}, {self.hi[axis]}]"
                    break
        if why is not None:
            self._stop(arm_name, why)
            arm.braked = True

    def annotate(self, states) -> None:
        """Add ``protective: why`` to the published state of a stopped arm."""
        for arm, msg in zip(ARMS, states):
            why = self.reasons.get(arm)
            if why is not None:
                msg["protective"] = why
                msg["stopped"] = True

    def unlock(self, arm_name: str, arm) -> str | None:
        """Clear an arm's protective stop; the reason it cannot be, or None."""
        if arm_name not in self.reasons:
            return None
        if math.hypot(arm.v0, arm.v1) > self.rest_m_s:
            return f"{arm_name} is still braking ({math.hypot(arm.v0, arm.v1):.3f} m/s)"
        del self.reasons[arm_name]
        arm.braked = False
        return None

    def status(self) -> dict:
        return {"protective": dict(self.reasons), "protective_stops": self.stops}
