"""LCFA dataset: MCAP recordings in the documented raw format -> policy-rate pairs.

The recordings here are written with mcap's Writer exactly as the recorder
writes raw channels (topic = full key, msgpack payloads of the shared codec,
seq/episode markers), from a demonstrator-like signal: a person who feels
the tangential force with a 0.15 s delay and integrates the error to 4 N
into the normal force on the leader, a follower that follows the leader's
force with a lag, and a belt whose friction differs per workpiece.
Other LCFA tests import ``write_demonstrations`` and the ``one_thread``
fixture from here.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from mcap.writer import Writer

from decompgrind.services.lcfa.cpu import threads_limited
from decompgrind.services.lcfa.dataset import DatasetError, build_dataset, episode_sequences, read_recording
from decompgrind.services.lcfa.stream import Decimator, decimate
from decompgrind.shared import codec

CELL = "cell0"
RATE = 1000


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """The LCFA tests compute on one thread, as the service does (on a small
    shared machine the BLAS and torch pools only fight each other), and give
    the rest of the session its thread pools back."""
    with threads_limited(1):
        yield


def demonstration(seed: int, friction: float, duration_s: float = 6.0, height_mm: float = 20.0) -> dict:
    """1 kHz follower and leader z = [x0, x1, dx0, dx1, f0, f1] of one demonstration."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * RATE)
    dt = 1.0 / RATE
    delay = int(0.15 * RATE)
    f_hand = f_n = 0.0
    x = -(height_mm + 2.0) * 1e-3
    ft_hist = np.zeros(n)
    fol = np.zeros((n, 6))
    lea = np.zeros((n, 6))
    for k in range(n):
        contact = x >= -height_mm * 1e-3
        ft = friction * f_n * (1 + 0.03 * rng.standard_normal()) if contact else 0.0
        ft_hist[k] = ft
        felt = ft_hist[k - delay] if k >= delay else 0.0
        # the person pushes toward the belt until contact, then regulates F_T to 4 N
        f_hand += dt * (6.0 * (4.0 - felt) if contact else 4.0) + 0.02 * rng.standard_normal()
        f_hand = max(f_hand, 0.0)
        f_n += dt / 0.03 * ((f_hand if contact else 0.0) - f_n)
        v = 2e-3 if not contact else 0.12e-3 * f_n / friction
        x += v * dt
        fol[k] = [x + 2e-6 * rng.standard_normal(), 1e-6 * rng.standard_normal(), v, 0.0,
                  -f_n + 0.05 * rng.standard_normal(), ft + 0.05 * rng.standard_normal()]
        lea[k] = [x + f_hand / 2e4, 0.0, v, 0.0, f_hand, -ft_hist[k - 20] if k >= 20 else 0.0]
    return {"follower": fol, "leader": lea}


def write_recording(path: Path, episodes: list[dict], leader: bool = True, gap_ticks: int = 5000,
                    start_seq: int = 0) -> Path:
    """Episodes (dicts with follower, leader, id, workpiece, method and,
    optionally, ``modes``: the controller's mode per tick, written as
    follower commands) into one raw MCAP file."""
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test_lcfa")
        schemas = {name: w.register_schema(name, "", b"") for name in ("ArmState", "Episode", "ArmCommand")}
        topic = lambda rel: f"grind/{CELL}/{rel}"
        chans = {"follower": w.register_channel(topic("hw/follower/state"), "msgpack", schemas["ArmState"]),
                 "episode": w.register_channel(topic("seq/episode"), "msgpack", schemas["Episode"])}
        if leader:
            chans["leader"] = w.register_channel(topic("hw/leader/state"), "msgpack", schemas["ArmState"])
        if any("modes" in ep for ep in episodes):
            chans["command"] = w.register_channel(topic("hw/follower/command"), "msgpack", schemas["ArmCommand"])
        seq = start_seq

        def put(chan: str, t: float, msg: dict) -> None:
            ns = int(round(t * 1e9))
            w.add_message(chans[chan], log_time=ns, data=codec.encode(msg), publish_time=ns)

        for ep in episodes:
            t0 = seq / RATE
            marker = {"id": ep["id"], "workpiece": ep.get("workpiece", "WP-T1"),
                      "method": ep.get("method", "demonstrate"), "seed": 0}
            put("episode", t0, {**marker, "state": "start", "t": t0})
            for k in range(len(ep["follower"])):
                t = seq / RATE
                for arm in ("follower", "leader") if leader else ("follower",):
                    z = ep[arm][k]
                    put(arm, t, {"t": t, "seq": seq, "x": list(z[0:2]), "dx": list(z[2:4]), "f": list(z[4:6]),
                                 "pose": [float(z[0]), 0.0, 0.0, 0.0, 0.0, 0.0]})
                if "modes" in ep:
                    put("command", t, {"t": t, "seq": seq, "u": [0.0, 0.0], "pose_target": [0.0] * 6,
                                       "mode": ep["modes"][k]})
                seq += 1
            put("episode", seq / RATE, {**marker, "state": "end", "t": seq / RATE})
            seq += gap_ticks   # the lockstep clock jumps while the next episode is prepared
        w.finish()
    return path


def write_demonstrations(folder: Path, per_workpiece: int = 3, duration_s: float = 6.0) -> list[Path]:
    """The paper's collection, shrunk: demonstrations on a slim soft and a wide
    hard workpiece, one file per workpiece."""
    paths = []
    for w, (name, friction, height) in enumerate((("WP-T1", 0.45, 20.0), ("WP-T2", 0.8, 2.0))):
        eps = [{**demonstration(100 * w + i, friction * (1 + 0.05 * i), duration_s, height),
                "id": f"{name}-{i}", "workpiece": name} for i in range(per_workpiece)]
        paths.append(write_recording(folder / f"{name}.mcap", eps))
    return paths


# --- stream ------------------------------------------------------------------

def test_decimator_averages_each_policy_period_and_marks_fresh_after_gaps():
    dec = Decimator(50)
    out = [dec.push(seq, np.full(6, float(seq))) for seq in range(10, 210)]
    steps = [s for s in out if s is not None]
    assert [s.seq for s in steps] == [50, 100, 150, 200]
    assert steps[0].fresh and not any(s.fresh for s in steps[1:])
    np.testing.assert_allclose(steps[0].z, np.mean(np.arange(10, 51)))        # partial first block
    np.testing.assert_allclose(steps[1].z, np.mean(np.arange(51, 101)))
    # a gap of 50 ticks is tolerated (lost samples), a gap of 51 starts a new sequence
    assert dec.push(250, np.zeros(6)).fresh is False
    assert dec.push(301, np.zeros(6)) is None and dec.push(350, np.zeros(6)).fresh is True
    assert dec.breaks == 1
    # a seq that goes backwards (simulator reset) also starts a new sequence
    assert dec.push(0, np.zeros(6)).fresh is True and dec.breaks == 2


def test_decimator_phase_picks_other_ticks():
    steps = decimate(np.arange(0, 200), np.zeros((200, 6)), 50, phase=20)
    assert [s.seq for s in steps] == [20, 70, 120, 170]
    with pytest.raises(ValueError):
        Decimator(50, phase=50)


# --- reading recordings ------------------------------------------------------

def test_decimator_keeps_the_policy_rate_when_the_stream_skips_seqs():
    """The ur backend's seq is the robot's cycle: a late loop reads every
    second or third one. The policy still steps once per 25 cycles of robot
    time, at the first state past each multiple, averaging what it read."""
    dec = Decimator(25)
    rng = np.random.default_rng(1)
    seqs, s = [], 0
    while s < 1000:
        seqs.append(s)
        s += int(rng.integers(1, 4))            # 1 to 3 robot cycles per loop cycle
    steps = [p for p in (dec.push(q, np.full(6, float(q))) for q in seqs) if p is not None]
    assert [p.seq // 25 for p in steps] == list(range(len(steps))) and len(steps) == seqs[-1] // 25 + 1
    assert all(p.seq - p.seq % 25 <= p.seq < p.seq - p.seq % 25 + 3 for p in steps)
    assert dec.breaks == 0 and not any(p.fresh for p in steps[1:])
    # a consecutive stream steps exactly on the multiples, as before
    dec = Decimator(25)
    assert [p.seq for p in (dec.push(q, np.zeros(6)) for q in range(101)) if p is not None] == [0, 25, 50, 75, 100]


def test_read_recording_splits_episodes_and_skips_non_demonstrations(tmp_path):
    demo = demonstration(1, 0.5, duration_s=1.0)
    eps = [{**demo, "id": "a"}, {**demo, "id": "b", "method": "policy"}, {**demo, "id": "c"}]
    rec = read_recording(write_recording(tmp_path / "r.mcap", eps))
    assert [e.episode_id for e in rec.episodes] == ["a", "c"]
    assert rec.skipped == {"episodes of method 'policy'": 1}
    assert all(len(e.follower_seq) == 1000 and len(e.leader_seq) == 1000 for e in rec.episodes)
    np.testing.assert_allclose(rec.episodes[0].follower_z, demo["follower"])
    np.testing.assert_allclose(rec.episodes[1].leader_z, demo["leader"])
    assert len(rec.sha256) == 64


def test_pairs_are_follower_window_to_next_leader_step(tmp_path):
    demo = demonstration(2, 0.5, duration_s=2.0)
    rec = read_recording(write_recording(tmp_path / "r.mcap", [{**demo, "id": "a"}], start_seq=1000))
    (seq,) = episode_sequences(rec.episodes[0], 50, phase=0)
    assert len(seq.inputs) == 40                      # 2 s at 20 Hz
    # input at step t: mean of the follower's states in (k-50, k]; target: leader's mean over (k, k+50]
    np.testing.assert_allclose(seq.inputs[3], demo["follower"][101:151].mean(0))
    np.testing.assert_allclose(seq.targets[3], demo["leader"][151:201].mean(0))
    assert np.isnan(seq.targets[-1]).all()            # the last step has no next leader step


def test_demonstrated_only_keeps_targets_where_the_controller_demonstrated(tmp_path):
    """A continuous demonstration: the controller's moves between faces stay
    in the inputs (the recurrent state sees them, as in service) but are not
    targets; the person's stretches are."""
    demo = demonstration(4, 0.5, duration_s=3.0)
    modes = ["move"] * 1000 + ["demonstrate"] * 1000 + ["retract"] * 1000
    path = write_recording(tmp_path / "r.mcap", [{**demo, "id": "a", "modes": modes}])
    rec = read_recording(path, demonstrated_only=True)
    (seq,) = episode_sequences(rec.episodes[0], 50, phase=0)
    assert len(seq.inputs) == 60                       # every tick is still an input
    has_target = np.isfinite(seq.targets).all(axis=1)
    steps = np.arange(60) * 50                         # step t answers tick 50 t; its target is tick 50 (t + 1)
    expected = (steps >= 1000) & (steps + 50 < 2000)
    np.testing.assert_array_equal(has_target, expected)
    np.testing.assert_allclose(seq.targets[25], demo["leader"][1251:1301].mean(0))
    # by default, or without commands (an older recording), every tick is a target
    for rec in (read_recording(path), read_recording(write_recording(tmp_path / "old.mcap", [{**demo, "id": "a"}]),
                                                     demonstrated_only=True)):
        (seq,) = episode_sequences(rec.episodes[0], 50, phase=0)
        assert np.isfinite(seq.targets).all(axis=1).sum() == 59


def test_end_at_demonstration_drops_the_retract_but_keeps_the_approach(tmp_path):
    """The controller's retract after the segment is neither input nor
    target; the approach before it stays (inputs and targets)."""
    demo = demonstration(4, 0.5, duration_s=3.0)
    modes = ["move"] * 1000 + ["demonstrate"] * 1000 + ["retract"] * 1000
    path = write_recording(tmp_path / "r.mcap", [{**demo, "id": "a", "modes": modes}])
    (seq,) = episode_sequences(read_recording(path, end_at_demonstration=True).episodes[0], 50, phase=0)
    last_demonstrated = 1999
    assert len(seq.inputs) == 39                       # steps 0..38: step t's target tick 50 (t + 1) <= 1999
    assert (np.arange(len(seq.inputs)) * 50 + 50 <= last_demonstrated).all()
    assert np.isfinite(seq.targets).all()              # the approach (ticks < 1000) keeps its targets
    np.testing.assert_allclose(seq.targets[5], demo["leader"][251:301].mean(0))
    (whole,) = episode_sequences(read_recording(path).episodes[0], 50, phase=0)
    assert len(whole.inputs) == 60                     # without it, the retract is in the data


def test_recording_without_leader_states_fails_clearly(tmp_path):
    path = write_recording(tmp_path / "follower-only.mcap", [{**demonstration(3, 0.5, 0.5), "id": "a"}],
                           leader=False)
    with pytest.raises(DatasetError, match=r"follower-only\.mcap: no leader states on grind/cell0/hw/leader/state"):
        read_recording(path)


def test_damaged_recording_fails_clearly(tmp_path):
    good = write_recording(tmp_path / "good.mcap", [{**demonstration(4, 0.5, 0.5), "id": "a"}])
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(DatasetError, match=r"bad\.mcap: not a readable MCAP recording"):
        read_recording(bad)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(good.read_bytes()[:20])
    with pytest.raises(DatasetError, match=r"truncated\.mcap"):
        read_recording(truncated)


def test_dataset_splits_validation_by_episode(tmp_path):
    paths = write_demonstrations(tmp_path, per_workpiece=3, duration_s=1.0)
    ds = build_dataset(paths, decimation=50, phases=5, val_fraction=0.34, seed=1)
    assert len(ds.train_episodes) == 4 and len(ds.val_episodes) == 2
    assert not set(ds.train_episodes) & set(ds.val_episodes)
    val_ids = {s.episode for s in ds.val}
    train_ids = {s.episode for s in ds.train}
    assert not val_ids & train_ids
    assert {s.phase for s in ds.val} == {0} and {s.phase for s in ds.train} == {0, 10, 20, 30, 40}
    assert [r["sha256"] for r in ds.recordings] == [read_recording(p).sha256 for p in paths]
    assert (ds.output_lo <= ds.output_hi).all()
    # the first seconds of each episode are free-space approach (no force), contact follows
    assert ds.output_hi[4] > 1.0 and ds.output_lo[4] < 0.5
