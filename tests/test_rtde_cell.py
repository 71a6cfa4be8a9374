"""The controller on the ur backend with the real ur_rtde 1.6.5 (no double):
its RTDEControlInterface and RTDEReceiveInterface talk over loopback TCP to
two simulated UR e-series controllers (services/ursim, its own process),
which run the uploaded control script's register protocol in front of
simhw's plant. Every piece is its own OS process: router, ursim,
controller (and, for the policy segment, a setpoint publisher standing in
for lcfa). Wall clock, as on a robot.

Each test gets robots on addresses of its own (127.x.y.2 and .3: ur_rtde
fixes the ports, so an address is a robot). The RTDE watchdog runs at
1 Hz here, not the 100 Hz of a lab: this machine is shared and loaded (load
average 18 on 2 cores while these were written), the controller's loop then
stalls for tens of milliseconds, and the watchdog would stop the arms in
the middle of a test (which is what it is for, and what the tests below
provoke on purpose)."""
from __future__ import annotations

import json
import os
import random
import signal
import socket
import threading
import time

import pytest

from conftest import wait_for, zquery
from decompgrind.services.controller.settings import DEFAULTS
from decompgrind.services.ursim.settings import DEFAULTS as URSIM, controller_overrides
from test_controller_cell import Tap, setpoint_publisher  # noqa: F401 (fixture)

CELL = "grind/cell0"
LIMIT = DEFAULTS["ft_limit_n"]
WATCHDOG_HZ = 1.0


def dashboard(host: str, line: str, timeout: float = 5.0) -> str:
    """One line to a robot's dashboard server, its answer."""
    with socket.create_connection((host, 29999), timeout=timeout) as s:
        f = s.makefile("rwb", buffering=0)
        f.readline()                                  # the greeting
        f.write((line + "\n").encode())
        return f.readline().decode().strip()


def robot_status(host: str) -> dict:
    return json.loads(dashboard(host, "sim status"))


class UrCell:
    def __init__(self, hosts, ursim, controller, tap):
        self.leader, self.follower = hosts
        self.ursim, self.controller, self.tap = ursim, controller, tap


@pytest.fixture
def urcell(start_service, zsession):
    """start(workpiece, *controller --set, ursim_sets=(--set, ...)) -> UrCell:
    ursim and the controller on the ur backend, armed."""
    made = []

    def start(workpiece: str = "WP-S1", *controller_sets: str, ursim_sets: tuple[str, ...] = ()) -> UrCell:
        net = f"127.{random.randint(100, 250)}.{random.randint(0, 255)}"
        hosts = (f"{net}.2", f"{net}.3")
        cfg = {**URSIM, "leader_host": hosts[0], "follower_host": hosts[1]}
        ursim = start_service("ursim", "--set", f'ursim.leader_host="{hosts[0]}"',
                              "--set", f'ursim.follower_host="{hosts[1]}"',
                              "--set", f'ursim.cell.workpiece="{workpiece}"',
                              *[a for s in ursim_sets for a in ("--set", s)])
        sets = controller_overrides(cfg) + [f"controller.ur.watchdog_hz={WATCHDOG_HZ}", *controller_sets]
        tap = Tap(zsession)
        ctl = start_service("controller", *[a for s in sets for a in ("--set", s)])
        wait_event(tap, "armed", 30)
        # the backend arms the RTDE watchdogs once its loop runs (100 cycles)
        wait_for(lambda: all(robot_status(h)["watchdog_hz"] == WATCHDOG_HZ for h in hosts), 30,
                 "both RTDE watchdogs set", poll=0.1)
        cell = UrCell(hosts, ursim, ctl, tap)
        made.append(cell)
        return cell

    yield start
    for cell in made:
        for svc in (cell.controller, cell.ursim):
            if svc.alive():
                os.killpg(svc.proc.pid, signal.SIGCONT)
        cell.tap.close()


def wait_event(tap: Tap, kind: str, timeout: float) -> dict:
    try:
        return tap.wait_event(kind, timeout)
    except TimeoutError:
        with tap.lock:
            raise TimeoutError(f"no {kind} event within {timeout} s: "
                               f"{[(e['kind'], e.get('detail')) for e in tap.events]}") from None


def follower_states(tap: Tap) -> list[dict]:
    with tap.lock:
        return list(tap.follower)


def test_rtde_connect_sets_tcp_payload_watchdog_and_zeroes_the_sensor(urcell, zsession):
    cell = urcell()
    for host, arm in ((cell.leader, "leader"), (cell.follower, "follower")):
        st = robot_status(host)
        assert st["runtime_state"] == 2, st                      # ur_rtde's script is running
        assert st["scripts_received"] == 1 and st["counts"]["unmodelled"] == 0, st
        assert st["tcp"] == DEFAULTS["ur"][f"{arm}_tcp"]
        assert st["payload"][0] == DEFAULTS["ur"][f"{arm}_payload_kg"]
        assert st["watchdog_hz"] == WATCHDOG_HZ
        assert any("F/T sensor zeroed" in line for line in st["log"]), st["log"]
    # the sensor's bias (ursim.robot.ft_bias, 1.5 N and 2 N) is gone from what the controller reports
    wait_for(lambda: len(follower_states(cell.tap)) > 100, 10.0, "100 follower states")
    recent = follower_states(cell.tap)[-100:]
    assert all(abs(s["f"][0]) < 0.3 and abs(s["f"][1]) < 0.3 for s in recent), recent[-1]
    # a move 10 mm back along -X: the robot goes there through speedL
    start = recent[-1]["pose"]
    target = [start[0] - 0.01, 0.0, 0.0, 0.0, 0.0, 0.0]
    reply = zquery(zsession, f"{CELL}/ctl/move", {"pose": target, "timeout_s": 20.0}, 60)
    assert reply["ok"], reply
    pose = robot_status(cell.follower)["pose"]
    assert abs(pose[0] - target[0]) < 0.5e-3, pose


@pytest.mark.slow
def test_rtde_moves_settle_whatever_offset_the_ft_zeroing_left(urcell, zsession):
    # zeroFtSensor takes one sample: ursim's sensor noise at 0.3 N leaves an
    # offset of that order (a real sensor's is larger). Before the position
    # modes kept the measured force out of the admittance, the tracking PD
    # held the arm offset / 360 N/m off its target, past the 0.2 mm tolerance
    # from 0.072 N: the protective-stop test with this noise failed 3 of 3
    # (its approach never ended, no contact in 60 s), 3 of 3 pass now
    cell = urcell("WP-S1", ursim_sets=("ursim.cell.noise.f_n=0.3",))
    wait_for(lambda: len(follower_states(cell.tap)) > 200, 10.0, "200 follower states")
    offset = [sum(s["f"][i] for s in follower_states(cell.tap)[-200:]) / 200 for i in (0, 1)]
    start = follower_states(cell.tap)[-1]["pose"]
    for dx in (-0.005, 0.005):
        target = [start[0] + dx, 0.0, 0.0, 0.0, 0.0, 0.0]
        reply = zquery(zsession, f"{CELL}/ctl/move", {"pose": target, "timeout_s": 10.0}, 60)
        assert reply["ok"], (reply, offset)
        pose = robot_status(cell.follower)["pose"]
        assert abs(pose[0] - target[0]) < 0.3e-3, (pose, target, offset)


@pytest.mark.slow
def test_rtde_demonstration_segment_on_wp_s1_reaches_the_surface_under_the_force_limit(urcell, zsession):
    cell = urcell("WP-S1")
    reply = zquery(zsession, f"{CELL}/ctl/segment", {"id": "demo", "method": "demonstrate",
                   "plane": [0.0, 0.0, 19.5], "timeout_s": 60.0, "lead_mm": 20.0}, 240)
    assert reply["reason"] == "surface_reached" and reply["ok"], reply
    fig = reply["figures"]
    assert 0 < fig["ft_max"] < LIMIT and fig["in_limit_ratio"] == 1.0, fig
    assert fig["removed_depth_mm"] > 0.3, fig
    cell.tap.settle()
    kinds = cell.tap.kinds()
    assert kinds.index("segment_started") < kinds.index("contact") < kinds.index("segment_ended")
    assert "protective_stop" not in kinds and "fault" not in kinds, kinds


@pytest.mark.slow
def test_rtde_policy_segment_on_wp_s1_reaches_the_surface_under_the_force_limit(urcell, zsession,
                                                                                 setpoint_publisher):
    # the default staleness (2 policy periods of the robot's clock, 0.1 s):
    # on the wall clock it needed 0.5 s on this host, where ursim's starved
    # plant lost the time (docs/hardware.md)
    cell = urcell("WP-S1")
    setpoint_publisher(3.0, decimation=25)          # 20 Hz at the UR's 500 Hz
    wait_for(lambda: zquery(zsession, f"{CELL}/controller/status")["lcfa_alive"], 20, "lcfa's token")
    reply = zquery(zsession, f"{CELL}/ctl/segment", {"id": "pol", "method": "policy",
                   "plane": [0.0, 0.0, 19.5], "timeout_s": 90.0, "lead_mm": 20.0}, 240)
    assert reply["reason"] == "surface_reached" and reply["ok"], reply
    fig = reply["figures"]
    assert 0 < fig["ft_max"] < LIMIT and fig["in_limit_ratio"] == 1.0, fig
    assert "protective_stop" not in cell.tap.kinds(), cell.tap.kinds()


def test_rtde_watchdog_stops_both_robots_when_the_controller_is_sigstopped(urcell, zsession):
    cell = urcell()
    before = {h: robot_status(h)["counts"]["watchdog_stops"] for h in (cell.leader, cell.follower)}
    assert before == {cell.leader: 0, cell.follower: 0}
    os.kill(cell.controller.proc.pid, signal.SIGSTOP)
    t0 = time.monotonic()
    try:
        for host in (cell.leader, cell.follower):
            st = wait_for(lambda: (s := robot_status(host))["runtime_state"] == 1 and s, 5.0,
                          f"{host}: the program stopped")
            assert st["counts"]["watchdog_stops"] == 1
            assert any("RTDE watchdog" in line for line in st["log"]), st["log"]
        fired_within = time.monotonic() - t0
    finally:
        os.kill(cell.controller.proc.pid, signal.SIGCONT)
    assert fired_within < 2.0
    # the controller, running again, finds its robots stopped: a fault event, the arms held
    event = wait_for(lambda: next((e for e in list(cell.tap.events) if e["kind"] in ("protective_stop", "fault")
                                   and "script" in (e.get("detail") or "")), None), 10.0, "a fault event")
    assert "follower" in event["detail"] or "leader" in event["detail"], event
    st = zquery(zsession, f"{CELL}/controller/status")
    assert st["faulted"], st


@pytest.mark.slow
def test_rtde_protective_stop_mid_segment_is_an_event_and_brakes_both_arms(urcell, zsession):
    cell = urcell("WP-S1")
    result = {}
    worker = threading.Thread(target=lambda: result.update(zquery(
        zsession, f"{CELL}/ctl/segment", {"id": "ps", "method": "demonstrate", "plane": [0.0, 0.0, 17.0],
                                          "timeout_s": 60.0, "lead_mm": 20.0}, 240)))
    worker.start()
    wait_event(cell.tap, "contact", 60)
    assert dashboard(cell.follower, "sim protective_stop") == "ok"
    worker.join(60)
    assert result["reason"] == "fault" and not result["ok"], result
    cell.tap.settle()
    events = list(cell.tap.events)
    stops = [e for e in events if e["kind"] == "protective_stop"]
    stop = stops[0]
    assert stop["detail"].startswith("follower"), stop
    # the script's stop and the safety mode come on two RTDE streams: when the
    # stop is seen first (a refused speedL), the safety mode follows in a second event
    assert any(e["detail"].startswith("follower") and "safety mode 3" in e["detail"] for e in stops), stops
    kinds = [e["kind"] for e in events]
    assert kinds.index("protective_stop") < kinds.index("segment_ended")
    with cell.tap.lock:
        modes = [s["mode"] for s in cell.tap.states if s["t"] >= stop["t"]]
    # a fault brakes (segment.py): the stopped robot could not retract, and
    # the other one must not move away from it
    after = [m for m in modes if m != "demonstrate"]        # the event's own cycle may still be the segment's
    assert after[0] == "brake" and after[-1] == "idle" and "retract" not in after, sorted(set(modes))
    # the robot braked and holds; a real one waits for the operator to release it
    st = robot_status(cell.follower)
    assert st["safety"] == "PROTECTIVE_STOP" and max(abs(v) for v in st["twist"]) == 0.0, st
    # the other arm braked too and comes to rest, held by the idle controller
    st = wait_for(lambda: (s := robot_status(cell.leader)) and max(abs(v) for v in s["twist"][:3]) < 2e-4 and s,
                  10.0, "the leader at rest")
    assert st["safety"] == "NORMAL", st
    with cell.tap.lock:
        assert max(abs(s["z_f"][5]) for s in cell.tap.states) < LIMIT
    # released on the robot: safe again, but ur_rtde's script is not running
    # any more, so the arm stays faulted until the controller is restarted
    assert dashboard(cell.follower, "unlock protective stop") == "Protective stop releasing"
    st = robot_status(cell.follower)
    assert st["safety"] == "NORMAL" and st["runtime_state"] == 1, st
    time.sleep(0.5)
    assert "follower" in zquery(zsession, f"{CELL}/controller/status")["faulted"]


def test_rtde_controller_sigkill_leaves_the_robot_stopped_by_its_watchdog(urcell, zsession):
    cell = urcell()
    start = follower_states(cell.tap)[-1]["pose"]
    target = [start[0] - 0.03, 0.0, 0.0, 0.0, 0.0, 0.0]
    threading.Thread(target=lambda: _quiet_move(zsession, target), daemon=True).start()
    wait_for(lambda: abs(robot_status(cell.follower)["twist"][0]) > 1e-3, 10.0, "the follower moving")
    os.killpg(cell.controller.proc.pid, signal.SIGKILL)
    st = wait_for(lambda: (s := robot_status(cell.follower))["runtime_state"] == 1 and s, 5.0,
                  "the program stopped")
    assert st["counts"]["watchdog_stops"] == 1 and any("RTDE watchdog" in line for line in st["log"]), st
    wait_for(lambda: max(abs(v) for v in robot_status(cell.follower)["twist"]) == 0.0, 2.0, "the tool at rest")
    p0 = robot_status(cell.follower)["pose"]
    time.sleep(0.5)
    p1 = robot_status(cell.follower)["pose"]
    assert p0 == p1 and p1[0] > target[0] + 1e-3, (p0, p1, target)     # stopped short, and stays


def _quiet_move(session, target) -> None:
    try:
        zquery(session, f"{CELL}/ctl/move", {"pose": target, "timeout_s": 20.0}, 30)
    except Exception:
        pass                    # the controller is killed under it


def test_rtde_emergency_stop_and_a_lost_connection_are_faults(urcell, zsession):
    cell = urcell()
    assert dashboard(cell.leader, "sim estop") == "ok"
    event = wait_for(lambda: next((e for e in list(cell.tap.events) if e["kind"] == "protective_stop"
                                   and "safety mode 7" in (e.get("detail") or "")), None), 10.0,
                     "the leader's emergency stop as an event")
    assert event["detail"].startswith("leader"), event
    assert robot_status(cell.leader)["runtime_state"] == 1          # the e-stop ended the program
    # the follower's network goes: ur_rtde notices, the controller reports it and keeps trying
    assert dashboard(cell.follower, "sim disconnect 30") == "ok"
    event = wait_for(lambda: next((e for e in list(cell.tap.events) if e["kind"] == "fault"
                                   and "connection lost" in (e.get("detail") or "")), None), 20.0,
                     "the lost connection as a fault event")
    assert "follower" in event["detail"], event
    assert cell.controller.alive()
