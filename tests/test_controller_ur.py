"""The UR backend against a test double of ur_rtde.

The double is built from the installed ur_rtde pybind modules: every call
the backend makes is bound against the real method's signature (parsed from
its pybind docstring: names, arity, defaults, positional-only ``argN``) and
its arguments are type-checked, and a method that the real class does not
have is an AttributeError. So a misspelt method, a wrong arity or a wrong
argument type in the backend fails these tests, as it would on a robot.
Behind that API a small simulated robot moves at the commanded tool speed,
reports a biased F/T reading (which zeroFtSensor must remove) and can press
on a wall."""
from __future__ import annotations

import ast
import copy
import datetime
import functools
import inspect
import math
import re

import numpy as np
import pytest
import rtde_control
import rtde_receive

from decompgrind.services.controller import modes, supervisor
from decompgrind.services.controller.backend import BackendError
from decompgrind.services.controller.backends import make_backend
from decompgrind.services.controller.backends.ur import UrBackend
from decompgrind.services.controller.core import ArmCommand, CommandPair
from decompgrind.services.controller.settings import DEFAULTS
from decompgrind.shared import geometry
from decompgrind.shared.settings import SettingsError

REAL_CONTROL = rtde_control.RTDEControlInterface
REAL_RECEIVE = rtde_receive.RTDEReceiveInterface


# --- the real API, from the pybind docstrings ----------------------------------------

def _split_top(text: str) -> list[str]:
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch in "[(<{":
            depth += 1
        elif ch in "])>}":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    if cur.strip():
        parts.append(cur)
    return parts


def _default(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text           # e.g. <Flags.FLAG_UPLOAD_SCRIPT: 1>: a default exists, its value does not matter


@functools.lru_cache(maxsize=None)
def signatures(cls, name: str) -> list[inspect.Signature]:
    doc = getattr(cls, name).__doc__ or ""
    sigs = []
    for line in doc.splitlines():
        line = re.sub(r"^\d+\. ", "", line.strip())
        if not line.startswith(f"{name}(") or line.startswith(f"{name}(*args"):
            continue
        inner = line[len(name) + 1: line.rindex(") ->")]
        params = []
        for part in _split_top(inner):
            pname, _, rest = part.strip().partition(":")
            if pname == "self":
                continue
            annotation, eq, default = rest.partition(" = ")
            kind = (inspect.Parameter.POSITIONAL_ONLY if re.fullmatch(r"arg\d+", pname)
                    else inspect.Parameter.POSITIONAL_OR_KEYWORD)
            params.append(inspect.Parameter(pname, kind, annotation=annotation.strip(),
                                            default=_default(default) if eq else inspect.Parameter.empty))
        sigs.append(inspect.Signature(params))
    assert sigs, f"no signature found for {cls.__name__}.{name}"
    return sigs


def _type_ok(annotation: str, value) -> bool:
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
    if annotation == "float":
        return number(value)
    if annotation == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if annotation == "bool":
        return isinstance(value, bool)
    if annotation == "str":
        return isinstance(value, str)
    if annotation in ("list[float]", "list[int]"):
        return isinstance(value, (list, tuple)) and all(number(v) for v in value)
    if annotation == "datetime.timedelta":
        return isinstance(value, datetime.timedelta)
    return True


def checked_call(cls, name: str, impl, args, kwargs):
    errors = []
    for sig in signatures(cls, name):
        try:
            bound = sig.bind(*args, **kwargs)
        except TypeError as exc:
            errors.append(str(exc))
            continue
        bad = [p for p, v in bound.arguments.items() if not _type_ok(sig.parameters[p].annotation, v)]
        if bad:
            errors.append(f"wrong type for {bad}")
            continue
        return impl(*args, **kwargs)
    raise TypeError(f"{cls.__name__}.{name}{args}{kwargs} matches no real signature: {'; '.join(errors)}")


class Strict:
    """The real class's API in front of a simulated robot."""

    def __init__(self, real, sim, *args, **kwargs):
        checked_call(real, "__init__", lambda *a, **k: None, args, kwargs)
        self._real, self._sim = real, sim

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        if not hasattr(self._real, name):
            raise AttributeError(f"{self._real.__name__} has no method {name!r}")
        impl = getattr(self._sim, name, None)
        if impl is None:
            raise AssertionError(f"the test double does not simulate {self._real.__name__}.{name}")
        return lambda *args, **kwargs: checked_call(self._real, name, impl, args, kwargs)


# --- a simulated robot behind it --------------------------------------------------------

class Clock:
    """Simulated steady clock, advanced by waitPeriod; steps every robot."""

    def __init__(self, dt: float):
        self.now, self.dt, self.robots = 0.0, dt, []

    def advance_to(self, t: float) -> None:
        while self.now + 1e-12 < t:
            step = min(self.dt, t - self.now)
            for robot in self.robots:
                robot.integrate(step)
            self.now += step


class SimRobot:
    def __init__(self, clock: Clock, pose_b, bias=(1.5, -0.7, 3.0), wall=None, drag=0.5):
        self.clock = clock
        clock.robots.append(self)
        self.pose = np.asarray(pose_b, dtype=float)
        self.speed = np.zeros(6)
        self.cmd = np.zeros(6)
        self.bias = np.array(list(bias) + [0.0, 0.0, 0.0])
        self.offset = np.zeros(6)
        self.wall = wall                 # (n_b, d, k, t_b): F = -k (n.p - d) n when n.p > d, drag along t
        self.drag = drag
        self.calls: list[str] = []
        self.protective = False
        self.safety_mode = 1
        self.connected = True
        self.speedl = []

    # motion and sensing
    def integrate(self, dt: float) -> None:
        self.speed = self.cmd.copy()
        self.pose[:3] += self.speed[:3] * dt
        if np.linalg.norm(self.speed[3:]) > 0:
            r = geometry.rotvec_to_matrix(self.speed[3:] * dt) @ geometry.rotvec_to_matrix(self.pose[3:])
            self.pose[3:] = geometry.matrix_to_rotvec(r)

    def raw_force(self) -> np.ndarray:
        f = self.bias.copy()
        if self.wall is not None:
            n, d, k, t = self.wall
            pen = float(n @ self.pose[:3]) - d
            if pen > 0:
                f[:3] += -k * pen * n + self.drag * k * pen * t
        return f

    # RTDEControlInterface
    def setTcp(self, tcp):
        self.calls.append("setTcp")
        return True

    def setPayload(self, mass, cog):
        self.calls.append("setPayload")
        self.payload = (mass, list(cog))
        return True

    def zeroFtSensor(self):
        self.calls.append("zeroFtSensor")
        self.offset = self.raw_force()
        return True

    def setWatchdog(self, min_frequency=10.0):
        self.calls.append("setWatchdog")
        self.watchdog_hz = min_frequency
        return True

    def kickWatchdog(self):
        self.kicks = getattr(self, "kicks", 0) + 1
        return True

    def speedL(self, xd, acceleration=0.25, time=0.0):
        if self.protective:
            return False
        self.cmd = np.asarray(xd, dtype=float)
        self.speedl.append(list(xd))
        return True

    def speedStop(self, a=10.0):
        self.calls.append("speedStop")
        self.cmd = np.zeros(6)
        return True

    def servoStop(self, a=10.0):
        self.calls.append("servoStop")
        return True

    def initPeriod(self):
        return datetime.timedelta(seconds=self.clock.now)

    def waitPeriod(self, t_start):
        self.clock.advance_to(t_start.total_seconds() + self.clock.dt)

    def isConnected(self):
        return self.connected

    def isProgramRunning(self):
        return self.connected

    def stopScript(self):
        self.calls.append("stopScript")

    def disconnect(self):
        self.calls.append("disconnect")

    # RTDEReceiveInterface
    def getTimestamp(self):
        return self.clock.now

    def getActualTCPPose(self):
        return self.pose.tolist()

    def getActualTCPSpeed(self):
        return self.speed.tolist()

    def getActualTCPForce(self):
        return (self.raw_force() - self.offset).tolist()

    def isProtectiveStopped(self):
        return self.protective

    def isEmergencyStopped(self):
        return False

    def getSafetyMode(self):
        return 3 if self.protective else self.safety_mode


# --- fixtures -----------------------------------------------------------------------------

BASE_ROT = (0.0, 0.0, math.pi / 2)      # both robots' bases turned 90 degrees about Z in the cell


def ur_settings(**ur) -> dict:
    cfg = copy.deepcopy(DEFAULTS)
    cfg["period_s"] = 0.002
    cfg["ur"]["leader_base_to_world"] = [0.0, 0.3, 0.0, *BASE_ROT]
    cfg["ur"]["follower_base_to_world"] = [0.0, -0.3, 0.0, *BASE_ROT]
    cfg["ur"]["virtual_mass_kg"] = list(cfg["inertia_kg"])
    cfg["ur"].update(ur)
    return cfg


def world_to_base(cfg, arm, pose_w):
    """Where a robot's TCP must be (its base frame) for a world pose."""
    base = np.asarray(cfg["ur"][f"{arm}_base_to_world"], dtype=float)
    r_bw = geometry.rotvec_to_matrix(base[3:])
    p = r_bw.T @ (np.asarray(pose_w[:3]) - base[:3])
    r = r_bw.T @ geometry.rotvec_to_matrix(pose_w[3:])
    return np.concatenate([p, geometry.matrix_to_rotvec(r)])


def make_cell(cfg, follower_world=(-0.022, 0.0, 0.0, 0.0, 0.0, 0.0), lead_mm=20.0, wall_k=20000.0):
    """Two simulated robots; the follower's workpiece face meets the belt at world X = 0."""
    clock = Clock(cfg["period_s"])
    base_f = np.asarray(cfg["ur"]["follower_base_to_world"], dtype=float)
    r_bw = geometry.rotvec_to_matrix(base_f[3:])
    n_b = r_bw.T @ np.array([1.0, 0.0, 0.0])           # world +X in the follower's base
    t_b = r_bw.T @ np.array([0.0, 0.0, 1.0])           # belt motion (+Z world)
    d = -(base_f[0] + lead_mm * 1e-3)
    robots = {
        cfg["ur"]["leader_host"]: SimRobot(clock, world_to_base(cfg, "leader", follower_world)),
        cfg["ur"]["follower_host"]: SimRobot(clock, world_to_base(cfg, "follower", follower_world),
                                             wall=(n_b, d, wall_k, t_b)),
    }
    interfaces = (lambda host, frequency: Strict(REAL_CONTROL, robots[host], host, frequency),
                  lambda host, frequency: Strict(REAL_RECEIVE, robots[host], host, frequency))
    backend = UrBackend(cfg, None, interfaces=interfaces)
    backend.test_clock = clock            # the loop's time read() is given (read_msgs)
    return backend, robots[cfg["ur"]["leader_host"]], robots[cfg["ur"]["follower_host"]], clock


def read_msgs(backend) -> tuple[dict, dict]:
    """read() at the double's time, as the two ArmState messages."""
    return backend.read(backend.test_clock.now).to_msgs()


def send(backend, leader_cmd: dict, follower_cmd: dict) -> tuple[dict, dict]:
    """write() of two ArmCommand-shaped dicts; what was sent, as dicts."""
    pair = CommandPair(follower_cmd["t"], follower_cmd["seq"], follower_cmd.get("mode", ""),
                       *(ArmCommand(tuple(c["u"]), tuple(c["pose_target"])) for c in (leader_cmd, follower_cmd)))
    sent = backend.write(backend.test_clock.now, pair)
    return tuple({"u": list(c.u), "dx_cmd": list(c.dx_cmd) if c.dx_cmd else None, "held": c.held}
                 for c in (sent.leader, sent.follower))


# --- the double itself --------------------------------------------------------------------

def test_the_double_holds_the_backend_to_the_real_api():
    cfg = ur_settings()
    clock = Clock(0.002)
    robot = SimRobot(clock, np.zeros(6))
    control = Strict(REAL_CONTROL, robot, "10.0.0.1", 500.0)
    assert control.speedL([0.0] * 6, 0.5, 0.0) is True
    with pytest.raises(TypeError):
        control.speedL([0.0] * 6, 0.5, 0.0, 1.0)              # arity
    with pytest.raises(TypeError):
        control.speedL(xd=[0.0] * 6, accel=0.5)                # keyword name
    with pytest.raises(TypeError):
        control.setPayload(mass=1.0, cog=[0.0, 0.0, 0.0])      # pybind's arg0/arg1 are positional only
    with pytest.raises(TypeError):
        control.speedL("fast")                                 # argument type
    with pytest.raises(AttributeError):
        control.speedl([0.0] * 6)                              # no such method on the real class
    with pytest.raises(AssertionError):
        control.moveL([0.0] * 6)                               # real, but not simulated: extend the double
    with pytest.raises(TypeError):
        Strict(REAL_RECEIVE, robot, "10.0.0.1", 500.0, ["actual_q"], False, False, 0, 1)   # constructor arity
    receive = Strict(REAL_RECEIVE, robot, "10.0.0.1", 500.0)
    assert len(receive.getActualTCPForce()) == 6
    assert cfg["period_s"] == 0.002


# --- the backend --------------------------------------------------------------------------

def test_connect_sets_tcp_and_payload_zeroes_the_ft_sensor_and_arms_the_watchdog():
    cfg = ur_settings()
    backend, leader, follower, _ = make_cell(cfg)
    backend.connect()
    for robot in (leader, follower):
        assert robot.calls[:3] == ["setTcp", "setPayload", "zeroFtSensor"]
        assert "setWatchdog" not in robot.calls        # not before the loop runs (tests/test_rtde_cell.py)
    assert follower.payload == (cfg["ur"]["follower_payload_kg"], cfg["ur"]["follower_payload_cog_m"])
    lstate, fstate = read_msgs(backend)
    for _ in range(100):
        send(backend, {"t": 0.0, "seq": 0, "u": [0.0, 0.0], "pose_target": lstate["pose"]},
             {"t": 0.0, "seq": 0, "u": [0.0, 0.0], "pose_target": fstate["pose"]})
    for robot in (leader, follower):
        assert robot.calls[3] == "setWatchdog" and robot.watchdog_hz == cfg["ur"]["watchdog_hz"]
    assert fstate["f"] == pytest.approx([0.0, 0.0], abs=1e-9)      # the bias is gone: zeroed at start
    assert fstate["pose"] == pytest.approx([-0.022, 0.0, 0.0, 0.0, 0.0, 0.0], abs=1e-9)
    assert not fstate["stopped"] and not lstate["stopped"]


def test_force_commands_become_admittance_speeds_in_each_robots_base_frame():
    cfg = ur_settings()
    backend, leader, follower, clock = make_cell(cfg, follower_world=(-0.05, 0.0, 0.0, 0.0, 0.0, 0.0))
    backend.connect()
    u = 0.1          # N along world +X on the follower (2 mm/s: stays clear of the belt), nothing on the leader
    for k in range(1000):
        lstate, fstate = read_msgs(backend)
        pose = fstate["pose"]
        send(backend, {"t": 0.0, "seq": k, "u": [0.0, 0.0], "pose_target": lstate["pose"]},
                     {"t": 0.0, "seq": k, "u": [u, 0.0], "pose_target": pose})
        backend.wait_period()
    d = cfg["ur"]["virtual_damping_ns_m"][0]
    v_w = u / d                                          # steady state of M dv/dt = u - D v
    assert fstate["dx"][0] == pytest.approx(v_w, rel=1e-3)
    # base turned +90 deg about Z: world +X is the base's -Y
    assert follower.speedl[-1][:3] == pytest.approx([0.0, -v_w, 0.0], abs=1e-9)
    assert leader.speedl[-1] == pytest.approx([0.0] * 6, abs=1e-9)
    assert follower.kicks == 1000 and backend.misses == 0
    assert clock.now == pytest.approx(1000 * 0.002)


def test_speed_limit_caps_the_admittance_and_reports_the_applied_force():
    cfg = ur_settings(speed_max_m_s=0.01)
    backend, _, follower, _ = make_cell(cfg, follower_world=(-0.1, 0.0, 0.0, 0.0, 0.0, 0.0))
    backend.connect()
    for k in range(500):
        lstate, fstate = read_msgs(backend)
        _, applied = send(backend, {"t": 0.0, "seq": k, "u": [0.0, 0.0], "pose_target": lstate["pose"]},
                                  {"t": 0.0, "seq": k, "u": [40.0, 0.0], "pose_target": fstate["pose"]})
        backend.wait_period()
    assert max(abs(v) for v in follower.speedl[-1][:3]) == pytest.approx(0.01)
    assert applied["dx_cmd"][0] == pytest.approx(0.01)
    assert applied["u"][0] == pytest.approx(cfg["ur"]["virtual_damping_ns_m"][0] * 0.01, rel=1e-6)


def run_loop(backend, sup, seconds, on_cycle=None):
    replies = []
    for _ in range(int(seconds / backend.period)):
        lmsg, fmsg = read_msgs(backend)
        leader, follower = modes.Arm.from_msg(lmsg), modes.Arm.from_msg(fmsg)
        cyc = sup.step(follower.t, leader, follower, wall_now=follower.t)
        c = cyc.commands
        send(backend, {"t": follower.t, "seq": follower.seq, "u": c.u_l, "pose_target": c.pose_l},
                     {"t": follower.t, "seq": follower.seq, "u": c.u_f, "pose_target": c.pose_f})
        backend.wait_period()
        if on_cycle is not None:
            on_cycle(leader, follower, cyc)
        if cyc.reply is not None:
            replies.append(cyc.reply)
            return replies, follower
    return replies, follower


def test_hybrid_segment_on_the_ur_doubles_presses_with_the_force_reference():
    cfg = ur_settings()
    backend, _, follower_robot, _ = make_cell(cfg)
    backend.connect()
    sup = supervisor.Supervisor(cfg, "wall")
    lmsg, fmsg = read_msgs(backend)
    request = {"id": "h", "method": "hybrid", "plane": (0.0, 0.0, 15.0), "timeout_s": 30.0,
               "lead_mm": 20.0, "force_n": 4.0, "duration_s": 3.0}
    assert sup.start_segment(request, fmsg["t"], modes.Arm.from_msg(lmsg), modes.Arm.from_msg(fmsg)) is None
    forces = []
    replies, follower = run_loop(backend, sup, 20.0, lambda l, f, c: forces.append((f.t, -f.f[0], c.mode)))
    assert replies and replies[0]["reason"] == "duration_elapsed" and replies[0]["ok"]
    pressing = [fn for t, fn, mode in forces if mode == "hybrid"]
    assert pressing[-1] == pytest.approx(4.0, abs=0.2)               # the force balance of (hybrid) on the UR plant
    assert forces[-1][1] == pytest.approx(0.0, abs=1e-6)             # and retracted out of contact at the end


def move_5mm(cfg, offset_n=(0.0, 0.0), skips=(1,), seed=0):
    """A 5 mm retract on the doubles, the follower's F/T reading offset by
    ``offset_n`` (world [X, Z]) after zeroing, the loop reading every k-th
    robot cycle (k drawn from ``skips``; 0: the same package twice).
    Returns (reason, robot seconds, loop cycles)."""
    import random
    backend, _, follower_robot, clock = make_cell(cfg, follower_world=(-0.05, 0.0, 0.0, 0.0, 0.0, 0.0))
    backend.connect()
    # world X is the base's -Y, world Z its Z (BASE_ROT)
    follower_robot.offset = follower_robot.offset - np.array([0.0, -offset_n[0], offset_n[1], 0.0, 0.0, 0.0])
    sup = supervisor.Supervisor(cfg, "wall")
    lmsg, fmsg = read_msgs(backend)
    assert fmsg["f"] == pytest.approx(list(offset_n), abs=1e-9)
    target = (fmsg["pose"][0] - 0.005, 0.0, 0.0, 0.0, 0.0, 0.0)
    sup.start_move({"pose": target, "timeout_s": 10.0}, fmsg["t"], modes.Arm.from_msg(lmsg), modes.Arm.from_msg(fmsg))
    rng, t0 = random.Random(seed), fmsg["t"]
    for n in range(1, 100000):
        lmsg, fmsg = read_msgs(backend)
        leader, follower = modes.Arm.from_msg(lmsg), modes.Arm.from_msg(fmsg)
        cyc = sup.step(follower.t, leader, follower, wall_now=follower.t)
        c = cyc.commands
        send(backend, {"t": follower.t, "seq": follower.seq, "u": c.u_l, "pose_target": c.pose_l},
             {"t": follower.t, "seq": follower.seq, "u": c.u_f, "pose_target": c.pose_f, "mode": c.mode})
        clock.advance_to(clock.now + rng.choice(skips) * cfg["period_s"])
        if cyc.reply is not None:
            return cyc.reply["reason"], follower.t - t0, n
    raise AssertionError("the move never ended")


def test_a_move_settles_whatever_offset_the_ft_sensor_kept_after_zeroing():
    # the tracking PD (J Kp / 2 = 360 N/m) against an offset f that the
    # admittance took for a push held the arm f / 360 off: 0.2 mm, the
    # move's tolerance, at 0.072 N (ursim zeroes on one sample of its
    # sigma 0.05 N noise; a real sensor's offset is larger): the move timed
    # out (approach failed: timeout, docs/hardware.md)
    cfg = ur_settings(virtual_mass_kg=[10.0, 10.0])
    reason, robot_s, _ = move_5mm(cfg)
    assert reason == "reached" and robot_s < 1.0, robot_s
    for offset in ((0.3, 0.0), (-0.3, 0.0), (0.0, 0.3), (1.0, -1.0)):
        got = move_5mm(cfg, offset)
        assert got[0] == "reached" and got[1] == pytest.approx(robot_s, abs=0.01), (offset, got, robot_s)


def test_a_move_takes_the_same_robot_time_however_many_packages_the_loop_read():
    # the loop reads every k-th robot package when it is late, the same one
    # twice when it is early (0); the robot runs on at the last speedL. An
    # admittance stepping one period per loop cycle took 0.62, 1.23, 0.88 and
    # 1.79 s for this move at k = 2, 3, (0, 1), 5 (0.75 s every cycle)
    cfg = ur_settings(virtual_mass_kg=[10.0, 10.0])
    reason, robot_s, cycles = move_5mm(cfg)
    assert reason == "reached" and cycles == pytest.approx(robot_s / cfg["period_s"], abs=1), (robot_s, cycles)
    for skips in ((2,), (3,), (0, 1), (5,), (0, 1, 2, 3, 4)):
        got = move_5mm(cfg, skips=skips)
        assert got[0] == "reached" and got[1] == pytest.approx(robot_s, abs=0.03), (skips, got, robot_s)


def test_position_modes_are_the_modes_without_a_force_term():
    from decompgrind.services.controller.backends.ur import POSITION_MODES
    assert {modes.Hold.name, modes.Brake.name, modes.MoveTo.name, "approach", "retract"} == POSITION_MODES
    grinding = {modes.Demonstrate.name, modes.ExecutePolicy.name, modes.Hybrid.name, modes.ConstantSpeed.name}
    assert not grinding & POSITION_MODES


def test_protective_stop_is_reported_and_stops_both_arms():
    cfg = ur_settings()
    backend, leader_robot, follower_robot, _ = make_cell(cfg, follower_world=(-0.05, 0.0, 0.0, 0.0, 0.0, 0.0))
    backend.connect()
    sup = supervisor.Supervisor(cfg, "wall")
    lmsg, fmsg = read_msgs(backend)
    sup.start_move({"pose": (-0.08, 0.0, 0.0, 0.0, 0.0, 0.0)}, fmsg["t"], modes.Arm.from_msg(lmsg), modes.Arm.from_msg(fmsg))

    def trip(leader, follower, cyc):
        if follower.t > 0.3:
            follower_robot.protective = True
    replies, follower = run_loop(backend, sup, 5.0, trip)
    assert replies[0]["reason"] == "fault" and not replies[0]["ok"]
    assert follower.stopped
    events = backend.take_events()
    assert events and events[0][0] == "protective_stop" and "follower" in events[0][1]
    assert "speedStop" in follower_robot.calls and "speedStop" in leader_robot.calls
    n = len(follower_robot.speedl)
    read_msgs(backend)
    send(backend, {"t": 0.0, "seq": 0, "u": [1.0, 0.0], "pose_target": lmsg["pose"]},
                 {"t": 0.0, "seq": 0, "u": [1.0, 0.0], "pose_target": fmsg["pose"]})
    assert len(follower_robot.speedl) == n                           # a stopped arm gets no speed
    follower_robot.protective = False
    read_msgs(backend)
    assert backend.take_events()[0] == ("protective_stop", "follower: cleared, safety mode 1")


def test_lost_connection_raises_and_stops():
    cfg = ur_settings()
    backend, leader_robot, follower_robot, _ = make_cell(cfg)
    backend.connect()
    read_msgs(backend)
    leader_robot.connected = False
    with pytest.raises(BackendError, match="connection lost"):
        read_msgs(backend)
    assert "speedStop" in follower_robot.calls and "servoStop" in follower_robot.calls
    backend.disconnect()
    assert follower_robot.calls[-3:] == ["stopScript", "disconnect", "disconnect"]   # control, then receive


def test_a_late_cycle_is_a_deadline_miss():
    cfg = ur_settings()
    backend, _, _, clock = make_cell(cfg)
    backend.connect()
    lmsg, fmsg = read_msgs(backend)
    send(backend, {"t": 0.0, "seq": 0, "u": [0.0, 0.0], "pose_target": lmsg["pose"]},
                 {"t": 0.0, "seq": 0, "u": [0.0, 0.0], "pose_target": fmsg["pose"]})
    assert backend.wait_period() == 0.0 and backend.misses == 0
    read_msgs(backend)
    clock.advance_to(clock.now + 0.003)               # the work took 3 ms of a 2 ms period
    assert backend.wait_period() == pytest.approx(0.001)
    assert backend.misses == 1


def test_the_period_must_match_the_rtde_rate():
    cfg = ur_settings()
    cfg["period_s"] = 0.001
    with pytest.raises(SettingsError, match="500"):
        UrBackend(cfg)
    assert isinstance(make_backend("ur", ur_settings(), None), UrBackend)
    with pytest.raises(SettingsError):
        make_backend("kuka", cfg, None)
