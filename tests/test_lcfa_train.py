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


def test_a_further_initialisation_only_when_no_checkpoint_passes_and_reproduces(recordings, tmp_path):
    """train_and_select trains initialisation after initialisation (same
    split, another seed) until a checkpoint passes the closed-loop check and
    reproduces the demonstrated F_T; the verdicts here are given, the
    training and the files real."""
    from pathlib import Path
    ds = build_dataset(recordings, decimation=50, phases=1, seed=0)
    arch = model.Architecture(hidden=8, layers=1)
    tcfg = train.TrainConfig(window=10, epochs=3, patience=3, seed=0, device="cpu")
    trained_seeds: list[int] = []

    def train_fn(cfg, i):
        trained_seeds.append(cfg.seed)
        return train.train_policy(ds, arch, cfg)

    def verdicts(pattern):
        judged: list[str] = []

        def judge_fn(cands):
            out = []
            for label, path in cands:
                judged.append(label)
                passed, reproduces = pattern(label)
                out.append((label, path, {"passed": passed, "reproduces_demonstrations": {
                    "holds": reproduces, "tolerance_n": 1.0, "parts": {}}, "summary": "", "runs": 1, "failed": 0}))
                if passed and reproduces:
                    break
            return out
        return judge_fn, judged

    def run(pattern, inits=3):
        trained_seeds.clear()
        out = tmp_path / f"m{len(list(tmp_path.iterdir()))}.pt"
        judge_fn, judged = verdicts(pattern)
        result, ev, log, code = train.train_and_select(ds, arch, tcfg, inits, out, {"decimation": 50}, lambda r: {},
                                                       train_fn, judge_fn, lambda text: None)
        left = sorted(p.name for p in Path(out.parent).glob(out.stem + ".init*"))
        return result, ev, log, code, judged, out, left

    # the first initialisation's checkpoints fail, the second's best passes and reproduces
    second = lambda label: label == "best validation loss, initialisation 2"
    result, ev, log, code, judged, out, left = run(lambda label: (second(label), second(label)))
    assert code == 0 and trained_seeds == [0, train.init_seed(0, 1)] and len(log) == 2
    assert judged[-1] == "best validation loss, initialisation 2" and out.exists() and not left
    assert result.val_loss == log[1]["val_loss"]
    # nothing passes: all three initialisations, the first kept and marked failed (exit 3)
    result, ev, log, code, judged, out, left = run(lambda label: (False, False))
    assert code == 3 and len(trained_seeds) == 3 and judged[0] == "best validation loss" and not left
    # passes but never reproduces: all three, the first that passes kept (exit 0)
    result, ev, log, code, judged, out, left = run(lambda label: (label.endswith("initialisation 3"), False))
    assert code == 0 and len(trained_seeds) == 3 and ev["passed"] and result.val_loss == log[2]["val_loss"]
    # no judge (--no-eval): one initialisation, whatever --inits says
    trained_seeds.clear()
    _r, ev, log, code = train.train_and_select(ds, arch, tcfg, 3, tmp_path / "plain.pt", {}, lambda r: {},
                                               train_fn, None, lambda text: None)
    assert ev is None and code == 0 and trained_seeds == [0]


def test_an_interrupted_training_of_several_initialisations_resumes_with_the_next(recordings, tmp_path):
    """Killed while its second initialisation trains, a training resumes
    from the log of the first (its candidates' verdicts read back from their
    files, not judged again) and keeps the first's checkpoint when nothing
    later is better: the result names that initialisation's figures."""
    ds = build_dataset(recordings, decimation=50, phases=1, seed=0)
    arch = model.Architecture(hidden=8, layers=1)
    tcfg = train.TrainConfig(window=10, epochs=3, patience=3, seed=0, device="cpu")
    out = tmp_path / "m.pt"
    trained: list[int] = []
    judged: list[str] = []
    progress: dict = {}

    class Killed(Exception):
        pass

    def train_fn(cfg, i):
        if i == 1 and not progress.get("resumed"):
            raise Killed()
        trained.append(i)
        return train.train_policy(ds, arch, cfg)

    def judge_fn(cands):   # the first initialisation's best passes without reproducing; nothing else passes
        tried = []
        for label, path in cands:
            judged.append(label)
            ev = {"passed": label == "best validation loss", "summary": "", "runs": 1, "failed": 0,
                  "reproduces_demonstrations": {"holds": False, "tolerance_n": 1.0, "parts": {}}}
            model.store_evaluation(path, ev)
            tried.append((label, path, ev))
        return tried

    def on_init(i, log):
        progress["init"], progress["earlier"] = i, [dict(e) for e in log]

    with pytest.raises(Killed):
        train.train_and_select(ds, arch, tcfg, 2, out, {"decimation": 50}, train.training_figures, train_fn,
                               judge_fn, lambda text: None, None, on_init)
    assert progress["init"] == 1 and len(progress["earlier"]) == 1 and trained == [0]
    first = progress["earlier"][0]
    assert all(out.with_name(c["file"]).exists() for c in first["candidates"])
    judged.clear()
    progress["resumed"] = True
    result, ev, log, code = train.train_and_select(ds, arch, tcfg, 2, out, {"decimation": 50}, train.training_figures,
                                                   train_fn, judge_fn, lambda text: None, progress["earlier"], on_init)
    assert trained == [0, 1] and all(label.endswith("initialisation 2") for label in judged)   # not judged again
    assert code == 0
    assert ev["passed"] and len(log) == 2 and result.val_loss == pytest.approx(first["val_loss"])
    assert result.best_epoch == first["best_epoch"] and model.load_checkpoint(out).evaluation["passed"]
    assert not list(tmp_path.glob("m.init*"))                        # every candidate file removed
    # a candidate the log names but whose file is gone: a clear refusal, nothing trained
    trained.clear()
    with pytest.raises(model.CheckpointError, match="no such checkpoint"):
        train.train_and_select(ds, arch, tcfg, 2, tmp_path / "gone.pt", {}, train.training_figures, train_fn,
                               judge_fn, lambda text: None, progress["earlier"], on_init)
    assert trained == []


def test_reproduces_demonstrations_is_judged_on_the_training_parts_only():
    from decompgrind.services.lcfa.evaluate import reproduces_demonstrations
    rows = [{"workpiece": "WP-T1", "ft_mean": 3.0}, {"workpiece": "WP-T2", "ft_mean": 4.4},
            {"workpiece": "WP-S5", "ft_mean": 9.0}]
    shown = {"WP-T1": 3.5, "WP-T2": 3.5}
    got = reproduces_demonstrations({"rows": rows}, shown)
    assert got["holds"] and set(got["parts"]) == {"WP-T1", "WP-T2"}      # WP-S5's 9 N does not count
    assert not reproduces_demonstrations({"rows": rows}, {**shown, "WP-T2": 3.3})["holds"]   # 1.1 N off
    assert not reproduces_demonstrations({"rows": rows[2:]}, shown)["holds"]                # no training part run
    # with the demonstrated F_N: one F_N held on both parts fails on the one shown another
    rows = [{**rows[0], "fn_mean": 5.0}, {**rows[1], "fn_mean": 5.0}]
    assert reproduces_demonstrations({"rows": rows}, shown, {"WP-T1": 5.5, "WP-T2": 5.2})["holds"]
    got = reproduces_demonstrations({"rows": rows}, shown, {"WP-T1": 7.4, "WP-T2": 5.3})
    assert not got["holds"] and not got["parts"]["WP-T1"]["within"] and got["parts"]["WP-T2"]["within"]
