"""`decompgrind collect` on the simulated cell: real processes over Zenoh
(router, simhw, controller, sequencer, recorder in lockstep), real MCAP
files, and the dataset built from them."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from decompgrind.services.lcfa.dataset import build_dataset, episode_sequences, expand, read_recording

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).with_name("decompgrind")


def collect(out: Path, *args: str, timeout: float = 900) -> dict:
    proc = subprocess.run([str(BIN), "collect", "--out", str(out), "--json", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "[collect 1/" in proc.stderr          # progress is shown
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_collect_records_demonstrations_the_dataset_reads(tmp_path):
    result = collect(tmp_path / "demos", "--workpiece", "WP-T2", "--episodes", "1", "--seed", "3")
    (episode,) = result["episodes"]
    assert episode["id"] == "WP-T2.demonstrate.s3" and episode["end"] == "surface_reached"
    (path,) = result["files"]                       # one file per demonstration
    rec = read_recording(path)
    (ep,) = rec.episodes
    assert ep.workpiece == "WP-T2" and ep.episode_id == episode["id"]
    # the raw streams at the control rate, one state per tick on both arms (the episode
    # markers may fall between the two arms' states of one tick)
    assert len(ep.follower_seq) > 1000 and abs(len(ep.follower_seq) - len(ep.leader_seq)) <= 1
    assert (np.diff(ep.follower_seq) == 1).all()
    (seq,) = episode_sequences(ep, 50, 0)
    assert len(seq.inputs) == int((ep.follower_seq % 50 == 0).sum())
    # contact: the follower feels the belt (f0 = -F_N), the demonstrator keeps F_T near 4 N
    contact = -seq.inputs[:, 4] > 1.0
    assert contact.sum() > 40
    assert 2.5 < seq.inputs[contact, 5].mean() < 5.5
    # the files between episodes hold no demonstration and are skipped, not fatal
    ds = build_dataset(expand([str(tmp_path / "demos")]), decimation=50)
    assert ds.summary()["train_episodes"] == 1 and ds.summary()["skipped_files"] >= 1


def test_collect_refuses_bad_arguments_before_starting_anything(tmp_path):
    for args, message in ((["--endpoint", "tcp/127.0.0.1:1", "--perturb", "0.3"], "--perturb sets the simulated belt"),
                          (["--perturb", "2"], "--perturb must be in [0, 1]"),
                          (["--episodes", "0"], "--episodes must be at least 1")):
        proc = subprocess.run([str(BIN), "collect", "--workpiece", "WP-T1", "--episodes", "1", *args], cwd=REPO,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and message in proc.stderr, (args, proc.stderr)
    for extra in ([], ["--continuous"]):
        proc = subprocess.run([str(BIN), "collect", "--workpiece", "WP-NOPE", "--episodes", "1", *extra],
                              cwd=REPO, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2 and "WP-NOPE" in proc.stderr, proc.stderr


@pytest.mark.slow
def test_collected_demonstrations_train_a_policy_far_better_than_trivial(tmp_path):
    """The issue's first proof: collect in simulation, train, compare."""
    out = tmp_path / "demos"
    collect(out, "--workpiece", "WP-T1", "--workpiece", "WP-T2", "--episodes", "3")
    proc = subprocess.run([str(BIN), "train", "--recordings", str(out), "--out", str(tmp_path / "m.pt"),
                           "--hidden", "64", "--layers", "2", "--epochs", "150", "--phases", "5",
                           "--threads", "1", "--quiet", "--json", "--set", "lcfa.train.lr=0.003",
                           "--set", "lcfa.train.patience=40", "--set", "lcfa.train.val_fraction=0.34"],
                          cwd=REPO, capture_output=True, text=True, timeout=3600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    res = json.loads(proc.stdout.strip().splitlines()[-1])
    assert res["val_episodes"] == 2 and res["held_out"]
    assert res["val_loss"] < res["baseline_mean_loss"] / 5, res
    assert res["val_loss"] < res["baseline_mirror_loss"] / 20, res
    assert res["val_rmse"][4] < 0.6, res            # leader normal force within 0.6 N RMS
