"""`decompgrind eval` judges a policy in closed loop; grind refuses one
whose stored evaluation failed. The policies are real (small) LSTM
checkpoints whose head is silent, so what they do is their skip and output
mean: one holds the follower 10 mm back from the belt (never touches the
part), one presses with a constant 6.5 N (the demonstrator's normal force
on WP-T1). Both hold Z where the cell starts (0: the approach keeps the
follower's Z), as a demonstrator's hand does against the belt's drag; a
policy that copies the follower's Z instead puts nothing against the drag
and the belt runs the follower off along Z (docs/lcfa.md, "Reference
bound")."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from conftest import REPO
from decompgrind.services.controller import law
from decompgrind.services.controller.settings import DEFAULTS as CTL
from decompgrind.services.lcfa import evaluate, model

GAINS = law.Gains.from_settings(CTL)


def constant_policy(path, lead_m: float, force_n: float, evaluation: dict | None = None,
                    hold_z: bool = True) -> str:
    """A 1 x 8 LSTM with a zero head: z_l = (x_f + lead, 0, dx_f, 0, force, -F_T);
    ``hold_z=False``: (x_f + lead, z_f, dx_f, dz_f, force, -F_T), limp along Z."""
    arch = model.Architecture(hidden=8, layers=1)
    net = model.LCFANet(arch)
    with torch.no_grad():
        net.head.weight.zero_()
        net.head.bias.zero_()
    one = np.ones(6)
    z_skip = 0.0 if hold_z else 1.0
    norm = model.Normalization(in_mean=np.zeros(6), in_std=one, out_mean=np.array([lead_m, 0, 0, 0, force_n, 0]),
                               out_std=one, zl_std=one, skip=np.array([1.0, z_skip, 1.0, z_skip, 0.0, -1.0]))
    lo, hi = np.array([-0.3, -0.2, -0.1, -0.1, -20, -20]), np.array([0.08, 0.2, 0.1, 0.1, 20, 20])
    return model.save_checkpoint(path, net, norm, lo, hi, {"decimation": 50, "window": 20}, [],
                                 {"demonstrations": {"ft_mean": 3.5, "fn_mean": 6.5}}, evaluation)


def grind(*args):
    return subprocess.run([sys.executable, "-m", "decompgrind.services.cli", "grind", *args],
                          capture_output=True, text=True, timeout=120, cwd=REPO)


def test_grind_refuses_a_policy_whose_stored_evaluation_failed(tmp_path):
    failed = tmp_path / "limp.pt"
    constant_policy(failed, -0.01, 0.0, {"passed": False, "runs": 5, "failed": 5,
                                         "summary": "failed: WP-S1 s0 ended timeout, in contact 0 % of the time"})
    proc = grind("--workpiece", "WP-S1", "--method", "proposed", "--model", str(failed), "--json")
    assert proc.returncode == 2 and proc.stdout == ""
    line = proc.stderr.strip().splitlines()[-1]
    assert str(failed) in line and "failed its closed-loop evaluation" in line and "in contact 0 %" in line
    assert "--force" in line
    assert evaluate.refuse_failed(failed, force=True) is None
    passed = tmp_path / "ok.pt"
    constant_policy(passed, 0.018, 6.5, {"passed": True, "summary": "passed"})
    unevaluated = tmp_path / "new.pt"
    constant_policy(unevaluated, 0.018, 6.5)
    assert evaluate.refuse_failed(passed) is None and evaluate.refuse_failed(unevaluated) is None


def test_part_row_judges_the_figures():
    res = {"workpiece": "WP-S1", "seed": 0, "segments": [{"reason": "surface_reached", "figures": {
        "samples": 1000, "contact_samples": 900, "ft_mean": 3.9, "ft_max": 5.0, "fn_mean": 6.0,
        "in_limit_ratio": 1.0, "duration_s": 1.0, "t_start": 0.0, "t_end": 1.0}}]}
    row = evaluate.part_row(res, 3.5)
    assert row["passed"] and row["contact_ratio"] == 0.9 and row["ft_error"] == pytest.approx(0.4)
    limp = {"workpiece": "WP-S1", "seed": 0, "segments": [{"reason": "timeout", "figures": {
        "samples": 1000, "contact_samples": 0, "ft_mean": 0.0, "ft_max": 0.0, "fn_mean": 0.0, "in_limit_ratio": 0.0}}]}
    row = evaluate.part_row(limp, 3.5)
    assert not row["passed"] and row["in_limit"] == 0.0 and "ended timeout" in row["problems"]
    hard = {"workpiece": "WP-S2", "seed": 0, "segments": [{"reason": "force_limit", "figures": {
        "samples": 100, "contact_samples": 90, "ft_mean": 7.0, "ft_max": 9.1, "fn_mean": 9.0}}]}
    assert any("F_T max" in p for p in evaluate.part_row(hard, 3.5)["problems"])


def run_eval(path):
    proc = subprocess.run([sys.executable, "-m", "decompgrind.services.cli", "eval", "--model", str(path),
                           "--workpieces", "WP-S1", "--timeout-s", "15", "--engine", "inprocess", "--store", "--json"],
                          capture_output=True, text=True, timeout=900, cwd=REPO)
    assert proc.stdout.strip(), proc.stderr
    return proc.returncode, json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


@pytest.mark.slow
def test_eval_fails_a_policy_that_never_touches_and_grind_refuses_it(tmp_path):
    limp = tmp_path / "limp.pt"
    constant_policy(limp, -0.01, 0.0)
    code, ev, err = run_eval(limp)
    assert code == 3 and not ev["passed"], err
    row = ev["rows"][0]
    assert row["end"] != "surface_reached" and row["contact_ratio"] == 0.0 and row["in_limit"] == 0.0
    assert model.read_evaluation(limp)["passed"] is False
    proc = grind("--workpiece", "WP-S1", "--method", "proposed", "--model", str(limp))
    assert proc.returncode == 2 and "failed its closed-loop evaluation" in proc.stderr


def test_eval_passes_a_policy_that_grinds(tmp_path):
    """The constant-force policy grinds WP-S1 to the plane with the reference
    bound on (the default): the bound ramps its 18 mm lead in at the rate."""
    good = tmp_path / "good.pt"
    constant_policy(good, law.static_gap(GAINS, 6.5), 6.5)
    code, ev, err = run_eval(good)
    assert code == 0 and ev["passed"], (ev, err)
    row = ev["rows"][0]
    assert row["end"] == "surface_reached" and row["contact_ratio"] > 0.5 and row["ft_max"] < 9.0
    assert row["lead_limited_cycles"] > 0
    assert ev["ft_target"] == 3.5 and ev["ft_target_source"] == "demonstrations"
    assert model.read_evaluation(good)["passed"] is True


@pytest.mark.slow
def test_eval_fails_a_policy_that_lets_the_belt_drag_the_follower_along_z(tmp_path):
    """Copying the follower's Z (and dZ) with F_l = -F_T leaves the belt's
    drag unopposed: the follower runs along Z until its state leaves the
    workspace (with the bound; without it the policy's dZ passes the
    setpoint limit of 0.1 m/s at 0.45 s, the setpoint is refused and the
    segment ends stale_policy)."""
    limp_z = tmp_path / "limp_z.pt"
    constant_policy(limp_z, law.static_gap(GAINS, 6.5), 6.5, hold_z=False)
    code, ev, err = run_eval(limp_z)
    assert code == 3 and not ev["passed"], err
    assert ev["rows"][0]["end"] == "fault", ev["rows"][0]
