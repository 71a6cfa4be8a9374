"""LCFA training on demonstrator-like recordings: the policy learns what a
trivial predictor cannot, and the checkpoint carries what it was made from."""
from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest

from decompgrind.services.lcfa import model, train
from decompgrind.services.lcfa.dataset import build_dataset, read_recording
from decompgrind.services.lcfa.policy import Policy
from decompgrind.shared import provenance

from test_lcfa_dataset import one_thread, write_demonstrations  # noqa: F401 (fixture)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    return write_demonstrations(tmp_path_factory.mktemp("demos"), per_workpiece=3, duration_s=6.0)


@pytest.fixture(scope="module")
def trained(recordings, tmp_path_factory):
    """`decompgrind train` on the recordings: a small model, CPU."""
    out = tmp_path_factory.mktemp("model") / "lcfa.pt"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = train.main(["--recordings", str(recordings[0].parent / "*.mcap"), "--out", str(out),
                           "--hidden", "32", "--layers", "2", "--window", "10", "--epochs", "100",
                           "--phases", "5", "--patience", "20", "--device", "cpu", "--threads", "1", "--json", "--quiet", "--no-eval",
                           "--set", "lcfa.train.lr=0.005"])
    assert code == 0
    return out, json.loads(buf.getvalue())


def test_validation_loss_far_below_trivial_predictors(trained):
    _path, result = trained
    # loss units: squared error of each z_l number over its spread, averaged. The mean
    # predictor scores ~1 by construction; the bilateral mirror (z_l = z_f with forces
    # negated) knows the contact but not the person's delayed reaction to F_T; the skip
    # alone is the policy with a silent network. Measured here: about 80x below the mean
    # predictor, 7x below the mirror, 30x below the skip; f0 RMSE about 0.3 N.
    assert result["held_out"] and result["val_episodes"] == 1
    assert result["val_loss"] < result["baseline_mean_loss"] / 20, result
    assert result["val_loss"] < result["baseline_mirror_loss"] / 3, result
    assert result["val_loss"] < result["baseline_skip_loss"] / 5, result   # the network, not just the skip
    # the number that matters for the controller: the normal force on the leader (f0), in N
    assert result["val_rmse"][4] < 0.5, result


def test_checkpoint_names_its_recordings_commit_and_settings(trained, recordings):
    path, result = trained
    ck = model.load_checkpoint(path)
    assert ck.model_id == result["model_id"]
    assert sorted(r["sha256"] for r in ck.recordings) == sorted(provenance.sha256_file(p) for p in recordings)
    assert ck.settings["window"] == 10 and ck.settings["decimation"] == 50 and ck.settings["period_s"] == 0.001
    assert ck.git_commit == provenance.git_commit() or ck.git_commit.startswith(provenance.git_commit().split("-")[0])
    assert ck.training["best_epoch"] >= 1 and ck.training["val_loss"] == pytest.approx(result["val_loss"])


def test_served_policy_reproduces_the_trained_network(trained, recordings):
    """Stepping the fused policy tick by tick over a validation sequence gives
    the loss the trainer measured on the whole sequence at once."""
    path, result = trained
    ck = model.load_checkpoint(path)
    ds = build_dataset(recordings, decimation=50, phases=1, val_fraction=0.2, seed=0)
    ep = ds.val_episodes[0].split("#")[1]
    seq = next(s for s in ds.val if s.episode == ep)
    policy = Policy(ck, device="cpu", decimation=50, clip_margin=10.0)   # wide: nothing clipped
    rec = next(e for r in recordings for e in read_recording(r).episodes if e.episode_id == ep)
    outs = [policy.push(int(s), z) for s, z in zip(rec.follower_seq, rec.follower_z)]
    pred = np.array([o.z_l_hat for o in outs if o is not None])
    assert len(pred) == len(seq.inputs) and policy.resets == 1 and policy.clipped == 0
    ok = np.isfinite(seq.targets).all(axis=1)
    loss = float((((pred[ok] - seq.targets[ok]) / ck.norm.zl_std) ** 2).mean())
    assert loss == pytest.approx(result["val_loss"], rel=1e-3)


def test_train_refuses_recordings_without_leader_clearly(tmp_path, capsys):
    from test_lcfa_dataset import demonstration, write_recording
    write_recording(tmp_path / "no-leader.mcap", [{**demonstration(0, 0.5, 1.0), "id": "a"}], leader=False)
    code = train.main(["--recordings", str(tmp_path / "*.mcap"), "--out", str(tmp_path / "m.pt"), "--quiet", "--no-eval"])
    assert code == 2
    assert "no-leader.mcap: no leader states" in capsys.readouterr().err
    assert not (tmp_path / "m.pt").exists()
    assert train.main(["--recordings", str(tmp_path / "nothing-*.mcap"), "--out", str(tmp_path / "m.pt")]) == 2
    assert "no recordings match" in capsys.readouterr().err


def test_a_killed_training_leaves_its_best_checkpoint_and_resumes_where_it_stopped(recordings, tmp_path):
    """SIGKILLed after a few epochs, `train` has left the best epoch so far
    at --out (a valid checkpoint) and its state beside it; `--resume` goes
    on to the same result as a run that was never stopped."""
    import os
    import signal
    import subprocess
    import sys

    def cmd(out, *extra):
        return [sys.executable, "-m", "decompgrind.services.cli", "train", "--recordings", str(recordings[0].parent / "*.mcap"),
                "--out", str(out), "--hidden", "16", "--layers", "1", "--window", "10", "--epochs", "12",
                "--phases", "2", "--patience", "50", "--device", "cpu", "--threads", "1", "--no-eval", "--json", *extra]

    whole = tmp_path / "whole.pt"
    done = subprocess.run(cmd(whole), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    reference = json.loads(done.stdout.strip().splitlines()[-1])
    assert not train.resume_file(whole).exists()                  # finished: nothing left to resume

    out = tmp_path / "cut.pt"
    proc = subprocess.Popen(cmd(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    for line in proc.stderr:
        if line.startswith("epoch") and int(line.split()[1].split("/")[0]) >= 3:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(30)
    ck = model.load_checkpoint(out)                               # the best epoch so far, loadable
    assert ck.training["partial"] and 1 <= ck.training["best_epoch"] < 12
    state = train.resume_file(out)
    assert state.exists()
    resumed = subprocess.run(cmd(out, "--resume"), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert "resuming from epoch" in resumed.stderr
    result = json.loads(resumed.stdout.strip().splitlines()[-1])
    assert result["epochs_run"] == 12 and result["best_epoch"] == reference["best_epoch"]
    assert result["val_loss"] == pytest.approx(reference["val_loss"], rel=1e-5)
    assert result["model_id"] == reference["model_id"]             # the same weights, bit for bit
    again = subprocess.run(cmd(out, "--resume"), capture_output=True, text=True, timeout=300)
    assert again.returncode == 2 and "no training to resume" in again.stderr


def test_resume_refuses_other_settings(recordings, tmp_path):
    out = tmp_path / "m.pt"
    base = ["--recordings", str(recordings[0].parent / "*.mcap"), "--out", str(out), "--hidden", "8", "--layers", "1",
            "--epochs", "1", "--device", "cpu", "--threads", "1", "--quiet", "--no-eval"]
    assert train.main(base) == 0
    torch_state = {"identity": {"architecture": {}, "recordings": [], "settings": {}}}
    import torch
    torch.save(torch_state, train.resume_file(out))
    assert train.main(base + ["--resume"]) == 2


def test_several_initialisations_keep_the_lowest_validation_loss(recordings, tmp_path):
    """--inits N trains N initialisations on the seed's split and keeps the
    one with the lowest validation loss; each is the run its own seed gives."""
    def run(out, *extra):
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = train.main(["--recordings", str(recordings[0].parent / "*.mcap"), "--out", str(out),
                               "--hidden", "8", "--layers", "1", "--window", "10", "--epochs", "6", "--phases", "2",
                               "--device", "cpu", "--threads", "1", "--json", "--quiet", "--no-eval", *extra])
        assert code == 0
        return json.loads(buf.getvalue())
    three = run(tmp_path / "three.pt", "--inits", "3")
    inits = three["initialisations"]
    assert [i["seed"] for i in inits] == [0, train.init_seed(0, 1), train.init_seed(0, 2)]
    losses = [i["val_loss"] for i in inits]
    assert len(set(losses)) == 3                       # other weights, other losses
    assert three["val_loss"] == min(losses) and three["kept_initialisation"] == losses.index(min(losses))
    # the first initialisation is the one-initialisation run of the same seed
    one = run(tmp_path / "one.pt")
    assert one["val_loss"] == pytest.approx(losses[0], rel=1e-12) and "initialisations" not in one
    assert model.load_checkpoint(tmp_path / "three.pt").settings["inits"] == 3
    assert "inits" not in model.load_checkpoint(tmp_path / "one.pt").settings
    with contextlib.redirect_stderr(io.StringIO()):
        assert train.main(["--recordings", str(recordings[0].parent / "*.mcap"), "--out", str(tmp_path / "x.pt"),
                           "--inits", "2", "--resume", "--quiet", "--no-eval"]) == 2
