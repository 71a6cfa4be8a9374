"""The controller in the simulated cell, over Zenoh, every piece its own OS
process (router, simhw, controller, and for the policy tests a small
setpoint publisher standing in for lcfa), on the lockstep clock so that the
results do not depend on the machine's load."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest
import zenoh

from conftest import REPO, zquery
from decompgrind.services.controller import law, safety
from decompgrind.services.controller.modes import rotation_angle
from decompgrind.services.controller.settings import DEFAULTS
from decompgrind.shared import codec

CELL = "grind/cell0"
LOCKSTEP = ("--clock", "lockstep")
GAINS = law.Gains.from_settings(DEFAULTS)
LIMIT = DEFAULTS["ft_limit_n"]


class Tap:
    """Collects ctl/state and ctl/event in the test process."""

    def __init__(self, session: zenoh.Session):
        self.states: list[dict] = []
        self.events: list[dict] = []
        self.lock = threading.Lock()
        self.follower: list[dict] = []
        self.subs = [session.declare_subscriber(f"{CELL}/ctl/state", self._add(self.states)),
                     session.declare_subscriber(f"{CELL}/ctl/event", self._add(self.events)),
                     session.declare_subscriber(f"{CELL}/hw/follower/state", self._add(self.follower))]

    def _add(self, into):
        def on_sample(sample):
            with self.lock:
                into.append(codec.decode(sample.payload.to_bytes()))
        return on_sample

    def settle(self, seconds: float = 0.5) -> None:
        """Let the last samples of a finished job arrive."""
        time.sleep(seconds)

    def kinds(self) -> list[str]:
        with self.lock:
            return [e["kind"] for e in self.events]

    def event_time(self, kind: str) -> float:
        with self.lock:
            return next(e["t"] for e in self.events if e["kind"] == kind)

    def wait_event(self, kind: str, timeout: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with self.lock:
                for e in self.events:
                    if e["kind"] == kind:
                        return e
            time.sleep(0.02)
        raise TimeoutError(f"no {kind} event within {timeout} s; events: {self.kinds()}")

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        unknown = set(self.kinds()) - set(safety.EVENT_KINDS)
        assert not unknown, f"ctl/event kinds not in safety.EVENT_KINDS: {unknown}"


@pytest.fixture
def cell(start_service, zsession):
    """simhw and the controller on the lockstep clock, and a tap on ctl/*."""
    def start(workpiece: str, *controller_args: str):
        start_service("simhw", *LOCKSTEP, "--set", f'simhw.workpiece="{workpiece}"')
        ctl = start_service("controller", *LOCKSTEP, *controller_args)
        zquery(zsession, f"{CELL}/hw/reset", {"workpiece": workpiece, "seed": 3}, 30)
        return ctl, Tap(zsession)
    yield start


def segment(session, timeout=240.0, **request):
    return zquery(session, f"{CELL}/ctl/segment", request, timeout)


def status(session) -> dict:
    return zquery(session, f"{CELL}/controller/status", {}, 10)


def test_speed_segment_on_wp_s1_reaches_the_surface(cell, zsession):
    _, tap = cell("WP-S1")
    reply = segment(zsession, id="s1", method="speed", plane=[0.0, 0.0, 19.5], timeout_s=60.0,
                    lead_mm=20.0, speed_mm_s=1.0)
    assert reply["reason"] == "surface_reached" and reply["ok"], reply
    fig = reply["figures"]
    assert 0.3 < fig["removed_depth_mm"] < 0.55
    assert fig["in_limit_ratio"] == 1.0 and 0 < fig["ft_max"] < LIMIT
    assert fig["duration_s"] == pytest.approx(fig["t_end"] - fig["t_start"])
    tap.settle()
    kinds = tap.kinds()
    assert kinds.index("segment_started") < kinds.index("contact") < kinds.index("surface_reached") < kinds.index("segment_ended")
    # after the ending the follower retracted by retract_mm along -X
    at_end = next(s for s in tap.states if s["t"] >= fig["t_end"])
    assert tap.states[-1]["z_f"][0] == pytest.approx(at_end["z_f"][0] - DEFAULTS["retract_mm"] * 1e-3, abs=3e-4)
    assert abs(at_end["c_con"] - 19.5) < DEFAULTS["eps_mm"]
    st = status(zsession)
    assert st["segments"] == 1 and st["last_reason"] == "surface_reached" and st["mode"] == "idle"
    tap.close()


def test_move_turns_the_workpiece_only_behind_the_safe_x(cell, zsession):
    _, tap = cell("WP-S1")
    target = [-0.05, 0.0, 0.01, 0.0, 0.6, 0.0]
    reply = zquery(zsession, f"{CELL}/ctl/move", {"pose": target, "timeout_s": 30.0}, 120)
    assert reply["ok"] and reply["reason"] == "reached", reply
    tap.settle()
    moving = [s for s in tap.states if s["mode"] == "move"]
    assert moving and moving[-1]["z_f"][0] == pytest.approx(target[0], abs=3e-4)
    assert moving[-1]["z_f"][1] == pytest.approx(target[2], abs=3e-4)
    # the tool turned: the follower's own state reports its pose
    assert rotation_angle(tap.follower[-1]["pose"][3:], target[3:]) < 0.02
    assert tap.follower[-1]["pose"][1] == pytest.approx(target[1], abs=3e-4)
    refused = None
    try:
        zquery(zsession, f"{CELL}/ctl/move", {"pose": [0.05, 0.0, 0.0, 0.0, 0.0, 0.0]}, 30)
    except Exception as exc:
        refused = str(exc)
    assert refused and "workspace" in refused
    tap.close()


def test_too_fast_for_the_workpiece_stops_on_the_force_limit_and_retracts(cell, zsession):
    _, tap = cell("WP-S1")
    reply = segment(zsession, id="fast", method="speed", plane=[0.0, 0.0, 15.0], timeout_s=60.0,
                    lead_mm=20.0, speed_mm_s=8.0)
    assert reply["reason"] == "force_limit" and not reply["ok"], reply
    assert reply["figures"]["ft_max"] > LIMIT
    tap.settle()
    t_stop = tap.event_time("force_limit")
    after = [s for s in tap.states if s["t"] >= t_stop]
    assert after[-1]["z_f"][0] < after[0]["z_f"][0] - 0.9 * DEFAULTS["retract_mm"] * 1e-3
    assert all(abs(s["z_f"][4]) < 0.05 + 0.2 for s in after[-100:])      # out of contact at the end
    assert tap.kinds().index("force_limit") < tap.kinds().index("segment_ended")
    tap.close()


def test_demonstration_on_wp_t1_keeps_the_arms_synchronised_and_balanced(cell, zsession):
    _, tap = cell("WP-T1")
    reply = segment(zsession, id="demo", method="demonstrate", plane=[0.0, 0.0, 12.0], timeout_s=60.0, lead_mm=20.0)
    assert reply["reason"] == "surface_reached", reply
    tap.settle()
    fig = reply["figures"]
    grind = [s for s in tap.states if fig["t_start"] <= s["t"] <= fig["t_end"]]
    contact = [s for s in grind if -s["z_f"][4] > 1.0]
    assert len(contact) > 500
    z_f = np.array([s["z_f"] for s in contact])
    z_l = np.array([s["z_l"] for s in contact])
    gap = z_l[:, :2] - z_f[:, :2]
    balance = z_l[:, 4:] + z_f[:, 4:]
    fn = -z_f[:, 4]
    ft = z_f[:, 5]
    rms_gap_mm = float(np.sqrt(np.mean(np.sum(gap ** 2, axis=1)))) * 1e3
    rms_balance = float(np.sqrt(np.mean(np.sum(balance ** 2, axis=1))))
    # The law leaves a static gap 2F/(J Kp) per axis under a balanced load F
    # (2.8 mm per N at J = 2 kg, Kp = 360): the bound is that gap at the
    # largest forces seen. Most of the gap is that static part; the rest is
    # the position servo's slow pole (about -3 rad/s for Kp = 360, Kd = 120)
    # lagging the demonstrator's force ramps.
    bound_mm = math.hypot(law.static_gap(GAINS, fn.max()), law.static_gap(GAINS, abs(ft).max(), 1)) * 1e3
    predicted = (z_l[:, 4:] - z_f[:, 4:]) / (np.array(GAINS.j) * np.array(GAINS.kp))
    residual_mm = float(np.sqrt(np.mean(np.sum((gap - predicted) ** 2, axis=1)))) * 1e3
    print(f"\ndemonstration WP-T1: F_N mean {fn.mean():.2f} N, F_T mean {ft.mean():.2f} N; "
          f"RMS |x_l - x_f| = {rms_gap_mm:.2f} mm (bound {bound_mm:.2f} mm), "
          f"RMS of (x_l - x_f) - (F_l - F_f)/(J Kp) = {residual_mm:.3f} mm, RMS |F_l + F_f| = {rms_balance:.3f} N")
    assert rms_gap_mm < bound_mm
    assert residual_mm < 0.35 * rms_gap_mm
    assert rms_balance < 0.1 * fn.mean()
    assert fig["sync_rms_mm"] > 0 and fig["balance_rms_n"] > 0
    assert abs(ft.mean() - 4.0) < 1.5                                      # the demonstrator's 4 N
    tap.close()


def test_estop_stops_at_once_and_latches_through_a_reset_until_released(cell, zsession):
    _, tap = cell("WP-S1")
    result = {}
    worker = threading.Thread(target=lambda: result.update(segment(
        zsession, id="long", method="speed", plane=[0.0, 0.0, 15.0], timeout_s=120.0, lead_mm=20.0, speed_mm_s=0.4)))
    worker.start()
    tap.wait_event("segment_started")
    zsession.put(f"{CELL}/safety/estop", codec.encode({"reason": "test button"}))
    worker.join(60)
    assert result["reason"] == "estop" and not result["ok"]
    tap.settle()
    t_estop = tap.event_time("estop")
    after = [s for s in tap.states if s["t"] >= t_estop]
    assert after and all(s["mode"] == "brake" for s in after)      # from the very tick of the e-stop
    assert abs(after[-1]["z_f"][2]) < DEFAULTS["rest_speed_mm_s"] * 1e-3 * 2
    refused = segment(zsession, id="again", method="speed", plane=[0.0, 0.0, 19.5], timeout_s=30.0, lead_mm=20.0)
    assert refused["reason"] == "estop"
    st = status(zsession)
    assert st["estop"] and st["estop_reason"] == "test button"
    zquery(zsession, f"{CELL}/hw/reset", {"workpiece": "WP-S1", "seed": 4}, 30)
    # a reset of the simulated cell keeps the e-stop latched: only the release clears it
    refused = segment(zsession, id="reset", method="speed", plane=[0.0, 0.0, 19.5], timeout_s=30.0, lead_mm=20.0)
    assert refused["reason"] == "estop" and status(zsession)["estop"]
    zsession.put(f"{CELL}/safety/estop", codec.encode({"reason": "release"}))
    deadline = time.monotonic() + 10
    while status(zsession)["estop"] and time.monotonic() < deadline:
        time.sleep(0.1)
    ok = segment(zsession, id="after", method="speed", plane=[0.0, 0.0, 19.8], timeout_s=30.0, lead_mm=20.0, speed_mm_s=1.0)
    assert ok["reason"] == "surface_reached"
    tap.close()


SETPOINT_PUBLISHER = textwrap.dedent('''
    """Stands in for lcfa: holds grind/<cell>/alive/lcfa and answers every
    follower state with seq % DECIMATION == 0, and the first one past a
    multiple that never came (as lcfa's Decimator: a late ur loop reads every
    second or third robot cycle), with a leader pressing FORCE newtons."""
    import sys, time, threading
    import zenoh
    sys.path.insert(0, {repo!r})
    from decompgrind.shared import codec
    endpoint, force, gap, decimation = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
    conf = zenoh.Config.from_file({repo!r} + "/deploy/zenoh/client.json5")
    conf.insert_json5("connect/endpoints", '["' + endpoint + '"]')
    with zenoh.open(conf) as s:
        pub = s.declare_publisher("grind/cell0/lcfa/setpoint", express=True, priority=zenoh.Priority.REAL_TIME)
        last = [None]
        def on_state(sample):
            st = codec.decode(sample.payload.to_bytes())
            k, prev = st["seq"], last[0]
            last[0] = k
            if k % decimation and (prev is None or k // decimation == prev // decimation):
                return
            x, dx, f = st["x"], st["dx"], st["f"]
            z = [x[0] + gap, 0.0, dx[0], 0.0, force, -f[1]]
            pub.put(codec.encode({{"t": st["t"], "seq": st["seq"], "t_state": st["t"], "z_l_hat": z,
                                   "model_id": "scripted"}}))
        sub = s.declare_subscriber("grind/cell0/hw/follower/state", on_state)
        token = s.liveliness().declare_token("grind/cell0/alive/lcfa")
        print("ready", flush=True)
        while True:
            time.sleep(1)
''')


@pytest.fixture
def setpoint_publisher(router, tmp_path):
    script = tmp_path / "setpoints.py"
    script.write_text(SETPOINT_PUBLISHER.format(repo=str(REPO)))
    procs = []

    def start(force: float, gap: float | None = None, decimation: int = DEFAULTS["decimation"]):
        """A leader pressing ``force`` N, ``gap`` m ahead (the static gap of
        that force by default), at every ``decimation``-th follower state."""
        gap = law.static_gap(GAINS, force) if gap is None else gap
        proc = subprocess.Popen([sys.executable, str(script), router, str(force), str(gap), str(decimation)],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(proc)
        assert proc.stdout.readline().strip() == b"ready"
        return proc
    yield start
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def wait_status(session, predicate, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = status(session)
        if predicate(st):
            return st
        time.sleep(0.1)
    raise TimeoutError(f"controller status never matched: {st}")


def test_kill_9_of_the_policy_mid_segment_retracts_within_100_ms(cell, zsession, setpoint_publisher):
    _, tap = cell("WP-S1")
    publisher = setpoint_publisher(3.0)
    wait_status(zsession, lambda st: st["lcfa_alive"])
    result = {}
    worker = threading.Thread(target=lambda: result.update(segment(
        zsession, id="pol", method="policy", plane=[0.0, 0.0, 5.0], timeout_s=120.0, lead_mm=20.0)))
    worker.start()
    tap.wait_event("contact")
    time.sleep(1.0)
    os.kill(publisher.pid, signal.SIGKILL)
    worker.join(60)
    assert result["reason"] == "policy_lost", result
    tap.settle()
    t_lost = tap.event_time("policy_lost")
    t_retract = next(s["t"] for s in tap.states if s["t"] >= t_lost and s["mode"] == "retract")
    assert t_retract - t_lost <= 0.1
    backing_off = [s for s in tap.states if t_retract + 0.05 <= s["t"] <= t_retract + 0.3]
    assert all(s["z_f"][2] < 0 for s in backing_off[-50:])                 # moving back along -X
    assert max(abs(s["z_f"][5]) for s in tap.states) < LIMIT
    pressed = [-s["z_f"][4] for s in tap.states if s["mode"] == "policy" and -s["z_f"][4] > 0.5]
    assert np.mean(pressed[-200:]) == pytest.approx(3.0, abs=0.6)           # it did grind on the policy
    tap.close()


def test_a_policy_that_jumps_22_mm_ahead_is_bounded_over_zenoh(cell, zsession, setpoint_publisher):
    """The 20-epoch demo policy put its reference 22 mm ahead of the follower
    at a segment's start and the follower lunged into the belt at 70 mm/s
    (docs/results.md, "The demo"); bounded, it approaches at the speed a
    demonstration shows and F_T stays under the limit."""
    _, tap = cell("WP-S1")                                     # the bound is on by default
    setpoint_publisher(7.0, gap=0.022)
    wait_status(zsession, lambda st: st["lcfa_alive"])
    reply = segment(zsession, id="jump", method="policy", plane=[0.0, 0.0, 12.0], timeout_s=3.0, lead_mm=20.0)
    tap.settle()
    assert reply["reason"] in ("timeout", "surface_reached"), reply   # never the force limit
    fig = reply["figures"]
    assert fig["contact_samples"] > 0 and fig["lead_limited_cycles"] > 0
    t0, t1 = fig["t_start"], fig["t_end"]
    grinding = [s for s in tap.follower if t0 <= s["t"] <= t1]
    assert len(grinding) > 500
    b = DEFAULTS["policy_bound"]
    v_bound = (b["speed_max_mm_s"][0] + GAINS.kp[0] / GAINS.kd[0] * b["lead_margin_mm"][0]
               + b["force_lead_max_n"][0] / (GAINS.j[0] * GAINS.kd[0]) * 1e3) * 1e-3
    v_max, ft_max = max(s["dx"][0] for s in grinding), max(abs(s["f"][1]) for s in grinding)
    print(f"22 mm jump over Zenoh: approach {v_max * 1e3:.1f} mm/s (bound {v_bound * 1e3:.1f}), F_T max {ft_max:.2f} N, "
          f"{fig['lead_limited_cycles']} of {fig['samples']} cycles bounded, end {reply['reason']}")
    assert v_max < v_bound                                          # unbounded: 76 mm/s (test_controller_logic)
    assert ft_max < LIMIT
    events = [e for e in tap.events if e["kind"] == "lead_limited"]
    assert events and events[0]["segment"] == "jump" and "lead" in events[0]["detail"]
    st = wait_status(zsession, lambda st: st["stats"].get("lead_limited", 0) >= fig["lead_limited_cycles"])
    assert st["stats"]["lead_limited"] == fig["lead_limited_cycles"]
    tap.close()


def test_malformed_and_non_finite_setpoints_are_rejected_and_counted(cell, zsession):
    _, tap = cell("WP-S1", "--set", "controller.lockstep_setpoint_wait_s=1.0")
    token = zsession.liveliness().declare_token(f"{CELL}/alive/lcfa")
    wait_status(zsession, lambda st: st["lcfa_alive"])
    key = f"{CELL}/lcfa/setpoint"
    good = {"t": 0.0, "seq": 0, "t_state": 0.0, "z_l_hat": [-0.02, 0.0, 0.0, 0.0, 3.0, 0.0], "model_id": "m"}
    bad = [
        b"\xc1 not msgpack",
        codec.encode({**good, "z_l_hat": [math.nan] * 6}),
        codec.encode({**good, "z_l_hat": [-0.02, 0.0, 0.0, 0.0, math.inf, 0.0]}),
        codec.encode({**good, "z_l_hat": [-0.02, 0.0]}),
        codec.encode({**good, "z_l_hat": [5.0, 0.0, 0.0, 0.0, 3.0, 0.0]}),       # outside the workspace
        codec.encode({**good, "z_l_hat": [-0.02, 0.0, 0.0, 0.0, 900.0, 0.0]}),   # force over the limit
        codec.encode({k: v for k, v in good.items() if k != "seq"}),
    ]
    for payload in bad:
        zsession.put(key, payload)
    st = wait_status(zsession, lambda st: st["rejected"].get("lcfa/setpoint", 0) >= len(bad))
    assert st["rejected"]["lcfa/setpoint"] == len(bad)
    # none of them reached the law: a policy segment sees no setpoint at all
    reply = segment(zsession, id="nothing", method="policy", plane=[0.0, 0.0, 19.0], timeout_s=30.0, lead_mm=20.0)
    assert reply["reason"] == "no_policy", reply
    assert reply["figures"]["contact_samples"] == 0
    token.undeclare()
    tap.close()
