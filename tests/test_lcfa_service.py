"""The lcfa service over real Zenoh: one setpoint per policy tick, answering
the tick's seq, equal to the offline policy on the same stream; malformed
states counted and never acted on; no model -> up, silent, says why."""
from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest
import torch
import zenoh

from decompgrind.services.lcfa import model
from decompgrind.services.lcfa.model import Architecture, LCFANet, Normalization
from decompgrind.services.lcfa.policy import Policy
from decompgrind.services.lcfa.service import load_policy
from decompgrind.services.lcfa.stream import arm_z
from decompgrind.shared import codec

from conftest import zquery
from test_lcfa_dataset import one_thread  # noqa: F401 (fixture)

STATE = "grind/cell0/hw/follower/state"
SETPOINT = "grind/cell0/lcfa/setpoint"


def state(seq: int, rng: np.random.Generator) -> dict:
    return {"t": seq / 1000.0, "seq": seq, "x": [-0.01 + 1e-6 * seq, 0.0], "dx": [1e-3, 0.0],
            "f": [-8.0 + rng.normal(), 4.0 + 0.5 * rng.normal()], "pose": [-0.01, 0.0, 0.0, 0.0, 0.0, 0.0]}


def small_checkpoint(path, seed: int = 0, out_range: float = 50.0, settings: dict | None = None) -> str:
    torch.manual_seed(seed)
    net = LCFANet(Architecture(hidden=24, layers=2))
    norm = Normalization(in_mean=np.array([-0.01, 0, 1e-3, 0, -8, 4]), in_std=np.array([0.01, 1e-3, 1e-3, 1e-3, 2, 1]),
                         out_mean=np.array([0, 0, 0, 0, 8.0, -4.0]), out_std=np.array([1e-3, 1e-3, 1e-3, 1e-3, 1, 1]), zl_std=np.ones(6),
                         skip=np.array([1.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    model.save_checkpoint(path, net, norm, np.full(6, -out_range), np.full(6, out_range),
                          settings or {"decimation": 50}, [])
    return str(path)


class Setpoints:
    def __init__(self, session: zenoh.Session):
        self.items: list[dict] = []
        self.cond = threading.Condition()
        self.sub = session.declare_subscriber(SETPOINT, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        with self.cond:
            self.items.append(codec.decode(sample.payload.to_bytes()))
            self.cond.notify_all()

    def wait_for(self, n: int, timeout: float = 30.0) -> list[dict]:
        with self.cond:
            self.cond.wait_for(lambda: len(self.items) >= n, timeout)
            return list(self.items)


# --- the pure policy -----------------------------------------------------------

def test_policy_suppresses_non_finite_and_clips_out_of_range(tmp_path):
    ck = model.load_checkpoint(small_checkpoint(tmp_path / "m.pt", out_range=0.5))
    policy = Policy(ck, device="cpu", decimation=50, clip_margin=0.0)
    rng = np.random.default_rng(0)
    outs = [policy.push(s, arm_z(state(s, rng))) for s in range(0, 501)]
    outs = [o for o in outs if o is not None]
    assert [o.seq for o in outs] == list(range(0, 501, 50))
    assert all(((o.z_l_hat >= policy.lo) & (o.z_l_hat <= policy.hi)).all() for o in outs)
    assert policy.clipped > 0          # the leader forces (about 8 N, -4 N) are outside this model's +-0.5 range

    class Broken:                       # an engine that goes numerically wrong
        def step(self, z):
            return np.full(6, math.nan)

        def reset(self):
            pass
    policy.engine = Broken()
    assert policy.push(550, arm_z(state(550, rng))) is None
    assert policy.suppressed == 1


def test_policy_is_served_at_the_rate_it_was_trained_at_whatever_the_tick(tmp_path):
    """The rate is decimation x period: simhw's 1 kHz policy at decimation 50
    is the UR's 500 Hz one at decimation 25 (both 20 Hz)."""
    legacy = model.load_checkpoint(small_checkpoint(tmp_path / "legacy.pt"))     # no period: 1 kHz demonstrations
    assert Policy(legacy, device="cpu", decimation=25, period_s=0.002).decimator.decimation == 25
    with pytest.raises(ValueError, match=r"legacy\.pt: trained at 20 Hz \(decimation 50 x 1 ms\), "
                                         r"served at 40 Hz \(decimation 25 x 1 ms\): the policy would run at the wrong rate"):
        Policy(legacy, device="cpu", decimation=25)
    ur = model.load_checkpoint(small_checkpoint(tmp_path / "ur.pt", settings={"decimation": 25, "period_s": 0.002}))
    Policy(ur, device="cpu", decimation=50, period_s=0.001)
    with pytest.raises(ValueError, match=r"trained at 20 Hz \(decimation 25 x 2 ms\), served at 10 Hz"):
        Policy(ur, device="cpu", decimation=50, period_s=0.002)
    for bad in (0.0, -0.001, math.nan, "0.002"):
        with pytest.raises(ValueError, match="lcfa.period_s must be a positive number of seconds"):
            Policy(ur, device="cpu", decimation=25, period_s=bad)


# --- the service over Zenoh ------------------------------------------------------

def publish_states(session: zenoh.Session, seqs, rng, extra: list[bytes] = ()) -> None:
    pub = session.declare_publisher(STATE, congestion_control=zenoh.CongestionControl.BLOCK)
    for payload in extra:
        pub.put(payload)
    for seq in seqs:
        pub.put(codec.encode(state(seq, rng)))
    pub.undeclare()


def test_service_answers_each_policy_tick_like_the_offline_policy(tmp_path, router, start_service, zsession):
    path = small_checkpoint(tmp_path / "m.pt")
    start_service("lcfa", "--clock", "lockstep", "--set", f'lcfa.model="{path}"', "--set", 'lcfa.device="cpu"')
    setpoints = Setpoints(zsession)
    # the stream: the cell's tick 0 before a reset (re-sent once), then the
    # reset cell's 0..299 (the same seq 0, another state: a new stream), then
    # the clock jumps (an observation), then 2000..2150
    seqs = [0] + list(range(0, 300)) + list(range(2000, 2151))
    rng = np.random.default_rng(5)
    messages = [state(s, rng) for s in seqs]
    messages.insert(1, messages[0])          # the re-sent waiting tick: a duplicate
    bad = [b"\x93not a map", codec.encode({**messages[10], "f": [math.nan, 0.0]}),
           codec.encode({k: v for k, v in messages[10].items() if k != "pose"})]
    pub = zsession.declare_publisher(STATE, congestion_control=zenoh.CongestionControl.BLOCK)
    for payload in bad:
        pub.put(payload)
    for i, msg in enumerate(messages):
        pub.put(codec.encode(msg))
        if msg["seq"] == 100:
            pub.put(codec.encode(msg))       # a duplicate of seq 100
    pub.undeclare()

    offline = Policy(model.load_checkpoint(path), device="cpu", decimation=50)
    expected = [o for o in (offline.push(m["seq"], arm_z(m)) for m in messages[:1] + messages[2:]) if o is not None]
    got = setpoints.wait_for(len(expected))
    assert [g["seq"] for g in got] == [o.seq for o in expected] == [0, 0, 50, 100, 150, 200, 250, 2000, 2050, 2100, 2150]
    assert expected[1].fresh                  # the reset cell's stream started over
    for g, o in zip(got, expected):
        np.testing.assert_allclose(g["z_l_hat"], o.z_l_hat, rtol=0, atol=1e-12)
        assert g["t_state"] == g["seq"] / 1000.0 and g["t"] == g["t_state"]    # lockstep: no time passes
        assert g["model_id"] == offline.model_id
    status = zquery(zsession, "grind/cell0/lcfa/status")
    assert status["model"] == offline.model_id and status["device"] == "cpu"
    assert status["rejected"]["hw/follower/state"] == 3        # the malformed ones
    assert status["repeated_ticks_ignored"] == 2               # the re-sent ticks: not stepped, not warned of
    assert status["resets"] == 3 and status["published"] == 11 and status["suppressed"] == 0


def test_unusable_model_settings_give_a_reason(tmp_path):
    base = {"device": "cpu", "decimation": 50, "clip_margin": 0.1, "period_s": 0.001}
    (tmp_path / "broken.pt").write_bytes(b"garbage")
    for setting, reason in (("", "no model configured"), ("models/does-not-exist.pt", "does not exist"),
                            (str(tmp_path / "broken.pt"), "broken.pt: not a readable checkpoint")):
        policy, why = load_policy({**base, "model": setting})
        assert policy is None and reason in why, why
    policy, why = load_policy({**base, "model": small_checkpoint(tmp_path / "ok.pt")})
    assert policy is not None and why == ""
    policy, why = load_policy({**base, "model": str(tmp_path / "ok.pt"), "decimation": 20})
    assert policy is None and "trained at 20 Hz (decimation 50 x 1 ms), served at 50 Hz" in why and "\n" not in why
    # the ur backend's settings (ursim's controller_overrides): the same 20 Hz at 500 Hz
    policy, why = load_policy({**base, "model": str(tmp_path / "ok.pt"), "decimation": 25, "period_s": 0.002})
    assert policy is not None and why == "", why


def test_service_without_a_usable_model_stays_up_and_silent(tmp_path, router, start_service, zsession):
    (tmp_path / "broken.pt").write_bytes(b"garbage")
    svc = start_service("lcfa", "--clock", "lockstep", "--set", f'lcfa.model="{tmp_path / "broken.pt"}"')
    setpoints = Setpoints(zsession)
    publish_states(zsession, range(0, 201), np.random.default_rng(0))
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        status = zquery(zsession, "grind/cell0/lcfa/status")
        if status["received"].get("hw/follower/state", 0) >= 201:
            break
        time.sleep(0.1)
    assert status["model"] is None and "broken.pt: not a readable checkpoint" in status["reason"], status
    assert status["received"]["hw/follower/state"] == 201
    time.sleep(0.5)   # anything the service had sent would have arrived by now
    assert setpoints.items == [] and svc.alive()
