"""The real cell: a UR3e leader and a UR5e follower through ur-rtde.

Per arm an ``RTDEReceiveInterface`` (pose, speed, TCP force, safety state)
and an ``RTDEControlInterface`` (speedL, stops, watchdog). At connect the
TCP and payload are set and the F/T sensor is zeroed (the arms must be at
rest and out of contact: docs/hardware.md).

The controller's command is a force-dimension input u per axis (normal X,
tangential Z of the cell). A UR takes velocities, so each arm runs an
admittance with virtual mass M and damping D (settings ``ur``):

    M dv/dt = u + f_ext - D v,  v -> speedL

the same per-axis model the simulated arms follow (m a = u + f - b v), so
the law sees the same plant on both backends; J should equal M. f_ext is
the measured force in the grinding modes and 0 in the position modes
(``POSITION_MODES``), where a sensor offset would hold the arm off its
target; simhw's arms feel no offset either. The
orientation and the width Y follow ``pose_target`` with a proportional
gain. Frames: each robot's base is placed in the cell world by
``<arm>_base_to_world``; states are reported and commands taken in world
axes. The loop is paced by ``initPeriod``/``waitPeriod`` at the RTDE rate
(500 Hz on e-series), the RTDE watchdog is kicked every cycle, and any fault
(protective stop, emergency stop, lost connection) is reported as an event
and answered with speedStop/servoStop.
"""
from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

from decompgrind.shared import geometry

from decompgrind.shared.settings import SettingsError

from ..backend import ArmBackend, BackendError, Capabilities
from ..core import ArmCommand, ArmPair, CommandPair

ARMS = ("leader", "follower")
SAFETY_OK = (1, 2)            # NORMAL, REDUCED
# The controller's modes that are a position servo (modes.py: the law's
# tracking PD, or its brake, with no force term). In these the arm is a stiff
# position-controlled robot: the measured force stays out of its admittance,
# because an F/T offset f would hold the arm f / (J Kp / 2) off its target
# (0.2 mm, a move's tolerance, at 0.072 N; ursim zeroes on one noisy sample,
# sigma 0.05 N: moves that never settled, docs/hardware.md). The grinding
# modes (demonstrate, policy, hybrid, speed) keep it: the hand's and the
# belt's forces move the arms there, as on simhw.
POSITION_MODES = frozenset({"hold", "brake", "move", "approach", "retract"})
WATCHDOG_AFTER_CYCLES = 100   # the RTDE watchdogs start after this many cycles (0.2 s at 500 Hz)
SAFETY_NAMES = {1: "normal", 2: "reduced", 3: "protective stop", 4: "recovery", 5: "safeguard stop",
                6: "system emergency stop", 7: "robot emergency stop", 8: "violation", 9: "fault",
                10: "validate joint id", 11: "undefined", 12: "automatic mode safeguard stop",
                13: "system three position enabling stop"}


def _default_interfaces() -> tuple[Callable, Callable]:
    import rtde_control
    import rtde_receive
    return rtde_control.RTDEControlInterface, rtde_receive.RTDEReceiveInterface


class _Arm:
    """One robot: its two RTDE interfaces, its frame and its admittance state."""

    def __init__(self, name: str, ur: dict, control: Any, receive: Any):
        self.name, self.c, self.r = name, control, receive
        base = np.asarray(ur[f"{name}_base_to_world"], dtype=float)
        self.p_bw = base[:3]
        self.r_bw = geometry.rotvec_to_matrix(base[3:])
        self.mass = tuple(float(v) for v in ur["virtual_mass_kg"])
        self.damping = tuple(float(v) for v in ur["virtual_damping_ns_m"])
        self.v_cmd = [0.0, 0.0]
        self.faulted = False
        self.safety_reported = False
        self.pose_w = np.zeros(6)
        self.f_ext = (0.0, 0.0)       # the latest external force in world [X, Z]
        self.stamp: float | None = None   # this robot's RTDE timestamp at the latest read
        self.dt = 0.0                 # robot time since the read before: what the admittance integrates

    def advance(self, stamp: float, period: float) -> None:
        """The robot's clock at this read. A late loop reads every second or
        third package (the robot ran on at the last speedL meanwhile), a fast
        one the same package twice (dt 0)."""
        self.dt = period if self.stamp is None else max(0.0, stamp - self.stamp)
        self.stamp = stamp

    def state(self, t: float, seq: int, force_sign: float) -> dict:
        r = self.r
        pose_b = np.asarray(r.getActualTCPPose(), dtype=float)
        speed_b = np.asarray(r.getActualTCPSpeed(), dtype=float)
        wrench_b = np.asarray(r.getActualTCPForce(), dtype=float)
        rot_w = self.r_bw @ geometry.rotvec_to_matrix(pose_b[3:])
        p_w = self.r_bw @ pose_b[:3] + self.p_bw
        v_w = self.r_bw @ speed_b[:3]
        f_w = force_sign * (self.r_bw @ wrench_b[:3])
        self.f_ext = (float(f_w[0]), float(f_w[2]))
        self.pose_w = np.concatenate([p_w, geometry.matrix_to_rotvec(rot_w)])
        return {"t": t, "seq": seq, "x": [float(p_w[0]), float(p_w[2])], "dx": [float(v_w[0]), float(v_w[2])],
                "f": [float(f_w[0]), float(f_w[2])], "pose": [float(v) for v in self.pose_w],
                "stopped": self.faulted}


class UrBackend(ArmBackend):
    capabilities = Capabilities(paced=True, publishes_state=True)

    def __init__(self, settings: dict, node=None, *, interfaces: tuple[Callable, Callable] | None = None):
        """``interfaces``: (RTDEControlInterface, RTDEReceiveInterface)
        classes; ur_rtde's by default (tests pass a double of the same API)."""
        cfg = settings
        self.cfg = cfg
        self.ur = cfg["ur"]
        self.period = float(cfg["period_s"])
        rate = float(self.ur["frequency_hz"])
        if abs(rate * self.period - 1.0) > 1e-6:
            raise SettingsError(f"controller.period_s = {self.period} does not match ur.frequency_hz = {rate} "
                                f"(e-series RTDE: 500 Hz, period_s = 0.002)")
        self._interfaces = interfaces
        self.arms: list[_Arm] = []
        self.events: list[tuple[str, str]] = []
        self.t0: float | None = None      # the follower's RTDE timestamp at the first read: cell time 0
        self.reads = 0        # loop cycles that read the robots (ArmPair.arrival)
        self._period_start = None
        self.cycles = self.misses = 0
        self.connected = False
        self.watchdog_on = False
        self.sent = 0

    # -- lifecycle
    def connect(self) -> None:
        control_cls, receive_cls = self._interfaces or _default_interfaces()
        ur, rate = self.ur, float(self.ur["frequency_hz"])
        try:
            for name in ARMS:
                host = ur[f"{name}_host"]
                receive = receive_cls(host, rate)
                control = control_cls(host, rate)
                arm = _Arm(name, ur, control, receive)
                if not control.setTcp([float(v) for v in ur[f"{name}_tcp"]]):
                    raise BackendError(f"{name} ({host}): setTcp refused")
                if not control.setPayload(float(ur[f"{name}_payload_kg"]), [float(v) for v in ur[f"{name}_payload_cog_m"]]):
                    raise BackendError(f"{name} ({host}): setPayload refused")
                if ur["zero_ft_at_start"] and not control.zeroFtSensor():
                    raise BackendError(f"{name} ({host}): zeroFtSensor refused")
                self.arms.append(arm)
        except BackendError:
            self.stop()
            raise
        except RuntimeError as exc:        # ur_rtde raises RuntimeError when a robot cannot be reached
            self.stop()
            raise BackendError(f"cannot connect to the robots: {exc}") from None
        self.t0 = None
        self.connected = True

    def disconnect(self) -> None:
        self.stop()
        for arm in self.arms:
            calls = (arm.c.stopScript,) if arm.c.isConnected() else ()     # see stop()
            for call in calls + (arm.c.disconnect, arm.r.disconnect):
                try:
                    call()
                except RuntimeError:
                    pass
        self.arms = []
        self.connected = False

    def stop(self) -> None:
        """speedStop and servoStop on both arms; never raises."""
        decel = float(self.ur["stop_decel_m_s2"])
        for arm in self.arms:
            arm.v_cmd = [0.0, 0.0]
            if not arm.c.isConnected():
                # ur_rtde 1.6.5 waits for the script's "done" on a lost
                # connection too (its state is stale): speedStop would hang
                # the loop, GIL held, for its execution timeout
                continue
            for call in (arm.c.speedStop, arm.c.servoStop):
                try:
                    call(decel)
                except RuntimeError:
                    pass

    # -- the cycle
    def read(self, t: float) -> ArmPair:
        """Both robots' states, stamped with the follower robot's own clock
        (RTDE ``timestamp``) since the first read: cell time is the time the
        arms moved in. On real arms that is the wall clock's pace; ursim's
        plant loses time when its loop is starved (catch_up_cycles), and a
        loop-time stamp then counted time in which nothing moved (a WP-S1
        grind 8.6-10.4 s by the loop, 5.4 s on simhw)."""
        if not self.connected:
            raise BackendError("not connected")
        follower = self.arms[1]
        self._period_start = follower.c.initPeriod()
        stamp = float(follower.r.getTimestamp())
        if self.t0 is None:
            self.t0 = stamp
        t_cell = stamp - self.t0
        # seq is the robot's cycle, not the loop's: a late loop skips cycles,
        # and lcfa's 20 Hz (every `decimation` seqs) stays 20 Hz of robot
        # time (a starved loop at 204 cycles/s ran the policy at 8 Hz: F_N
        # 2.3 N instead of 6.9 N on WP-S1)
        seq = round(t_cell / self.period)
        states = []
        newly_faulted = False
        for arm in self.arms:
            if not (arm.r.isConnected() and arm.c.isConnected()):
                self._lost(arm, None)
            try:
                arm.advance(stamp if arm is follower else float(arm.r.getTimestamp()), self.period)
                mode = arm.r.getSafetyMode()
                unsafe = arm.r.isProtectiveStopped() or arm.r.isEmergencyStopped() or mode not in SAFETY_OK
                # the RTDE watchdog (or the pendant, or stopScript) ends ur_rtde's
                # control script with the robot in a safe mode: every command
                # after that returns False, nothing moves
                running = arm.c.isProgramRunning()
            except RuntimeError as exc:
                self._lost(arm, exc)
            stopped = unsafe or not running
            if stopped and not arm.faulted:
                self._fault(arm, self._why(mode, running))
                newly_faulted = True
            elif unsafe and arm.faulted and not arm.safety_reported:
                # the control and receive interfaces are two RTDE streams: the
                # script's stop can arrive a package before the safety mode
                arm.safety_reported = True
                self.events.append(("protective_stop", f"{arm.name}: {self._why(mode, running)}"))
            elif not stopped and arm.faulted:
                arm.faulted = False
                self.events.append(("protective_stop", f"{arm.name}: cleared, safety mode {mode}"))
            states.append(arm.state(t_cell, seq, float(self.ur["force_sign"])))
        if newly_faulted:
            self.stop()
        self.reads += 1
        return ArmPair.from_msgs(states[0], states[1], arrival=self.reads, received=t)

    def _lost(self, arm: _Arm, exc: Exception | None) -> None:
        why = "RTDE connection lost" + (f" ({exc})" if exc is not None else "")
        self._fault(arm, why)
        self.stop()
        raise BackendError(f"{arm.name}: {why}")

    @staticmethod
    def _why(mode: int, running: bool) -> str:
        if mode not in SAFETY_OK:
            return f"safety mode {mode} ({SAFETY_NAMES.get(mode, 'unknown')})"
        if not running:
            return "control script not running (stopped by the RTDE watchdog, stopScript or the pendant)"
        return f"safety mode {mode} ({SAFETY_NAMES.get(mode, 'unknown')})"

    def _fault(self, arm: _Arm, why: str) -> None:
        arm.faulted = True
        arm.safety_reported = why.startswith("safety mode") or ": safety mode" in why
        arm.v_cmd = [0.0, 0.0]
        self.events.append(("protective_stop", f"{arm.name}: {why}"))

    def _admittance(self, arm: _Arm, u, f_ext) -> tuple[list[float], list[float]]:
        """M dv/dt = u + f - D v over the robot time since the last read
        (``arm.dt``), exact for u + f held over it; returns (v, u actually
        applied after the speed limit). One period per loop cycle instead ran
        the admittance at the loop's rate: slow when the loop read every
        second or third package, and twice over one package read twice."""
        vmax = float(self.ur["speed_max_m_s"])
        dt = arm.dt
        applied = []
        for axis in (0, 1):
            m, d = arm.mass[axis], arm.damping[axis]
            # dv per N of (u + f - D v0): (1 - exp(-D dt / M)) / D, dt / M without damping
            gain = -math.expm1(-d * dt / m) / d if d != 0.0 else dt / m
            v0 = arm.v_cmd[axis]
            v = v0 + (u[axis] + f_ext[axis] - d * v0) * gain
            v_lim = max(-vmax, min(vmax, v))
            arm.v_cmd[axis] = v_lim
            applied.append(u[axis] + (v_lim - v) / gain if gain > 0 else u[axis])
        return arm.v_cmd[:], applied

    def _twist(self, arm: _Arm, v_xz, pose_target) -> list[float]:
        """World twist (X, Z from the admittance; Y and orientation toward the
        target) -> the robot's base frame, for speedL."""
        gain = float(self.ur["pose_gain"])
        vmax = float(self.ur["speed_max_m_s"])
        wmax = float(self.ur["turn_max_rad_s"])
        v_y = max(-vmax, min(vmax, gain * (pose_target[1] - arm.pose_w[1])))
        r_now = geometry.rotvec_to_matrix(arm.pose_w[3:])
        r_err = geometry.rotvec_to_matrix(np.asarray(pose_target[3:], dtype=float)) @ r_now.T
        w = gain * geometry.matrix_to_rotvec(r_err)
        norm = float(np.linalg.norm(w))
        if norm > wmax:
            w *= wmax / norm
        v_w = np.array([v_xz[0], v_y, v_xz[1]])
        rt = arm.r_bw.T
        return [float(v) for v in np.concatenate([rt @ v_w, rt @ w])]

    def write(self, t: float, commands: CommandPair) -> CommandPair:
        """speedL per arm from the admittance; returns the force each arm was
        actually given after the speed limit (``held``: a faulted arm, not moved)."""
        accel = float(self.ur["speedl_accel_m_s2"])
        out = []
        for arm, cmd in zip(self.arms, (commands.leader, commands.follower)):
            if arm.faulted:
                out.append(ArmCommand((0.0, 0.0), cmd.pose_target, held=True, dx_cmd=(0.0, 0.0)))
                continue
            u = cmd.u
            if not all(math.isfinite(v) for v in u):
                raise BackendError(f"{arm.name}: non-finite command reached the UR backend")
            f_ext = (0.0, 0.0) if commands.mode in POSITION_MODES else arm.f_ext
            v, applied = self._admittance(arm, u, f_ext)
            xd = self._twist(arm, v, cmd.pose_target)
            try:
                if not arm.c.speedL(xd, accel, 0.0):
                    # a stop that came after this cycle's read: name its cause
                    self._fault(arm, "speedL refused: " + self._why(arm.r.getSafetyMode(), arm.c.isProgramRunning()))
                    self.stop()
                arm.c.kickWatchdog()
            except RuntimeError as exc:     # ur_rtde reconnects inside the call when the link went, and throws
                self._lost(arm, exc)
            out.append(ArmCommand((applied[0], applied[1]), cmd.pose_target, dx_cmd=(v[0], v[1])))
        self.sent += 1
        if not self.watchdog_on and self.sent >= WATCHDOG_AFTER_CYCLES:
            self._start_watchdogs()
        return CommandPair(commands.t, commands.seq, commands.mode, out[0], out[1])

    def _start_watchdogs(self) -> None:
        """The RTDE watchdogs start once the loop runs, not at connect: the
        arms connect one after the other (seconds each), and a watchdog set
        on the first stopped its program before the loop kicked it once;
        the loop's first cycles (first publications) are slow too."""
        for arm in self.arms:
            if not arm.c.setWatchdog(float(self.ur["watchdog_hz"])):
                self._fault(arm, "setWatchdog refused")
                self.stop()
        self.watchdog_on = True

    def wait_period(self) -> float:
        """End the cycle: waitPeriod until the RTDE period is over. Returns
        how late the cycle's work ended past its deadline (0 when on time)."""
        follower = self.arms[1]
        self.cycles += 1
        start = self._period_start
        if start is None:
            return 0.0
        # initPeriod's value is the steady clock at the cycle's start; the
        # work is late when the deadline passed before waitPeriod is called
        elapsed = follower.c.initPeriod() - start
        late = elapsed.total_seconds() - self.period
        if late > 0:
            self.misses += 1
        follower.c.waitPeriod(start)
        return max(0.0, late)

    def take_events(self) -> list[tuple[str, str]]:
        events, self.events = self.events, []
        return events

    def status(self) -> dict:
        return {"ur_cycles": self.cycles, "ur_misses": self.misses,
                "faulted": [arm.name for arm in self.arms if arm.faulted]}
