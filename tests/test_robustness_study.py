"""The robustness study's plan and table (services/sequencer/robustness.py):
which episodes each condition needs, and a table built from stored runs
that names what was not run. The episodes themselves are the study's."""
from __future__ import annotations

from decompgrind.services.sequencer import robustness
from decompgrind.services.simhw.settings import DEFAULTS as SIM
from decompgrind.services.vision.settings import DEFAULTS as VISION
from decompgrind.shared import settings


def test_each_condition_switches_its_imperfections():
    # the settings the services would load under each condition's --set list
    sim = settings.load("simhw", overrides=robustness.CONDITIONS["none"][0] + robustness.DEMONSTRATOR_OFF)["simhw"]
    assert sim["belt"]["crown_mm"] == 0 and sim["belt"]["exit_edge_mm"] == 0 and sim["belt"]["wear_floor"] == 1.0
    assert not any(v for k, v in sim["sensor"]["pose_errors"].items() if k != "cell_seed")
    assert sim["demonstrator"]["feel"] == "follower" and sim["demonstrator"]["persons"] == 0
    vision = settings.load("vision", overrides=robustness.CONDITIONS["views-unregistered"][0])["vision"]
    assert not vision["registration"]["enabled"]
    # the defaults are the "all" condition: every imperfection on
    assert robustness.CONDITIONS["all"] == ([], True)
    assert SIM["belt"]["crown_mm"] > 0 and SIM["sensor"]["pose_errors"]["handeye_mm"] > 0
    assert SIM["demonstrator"]["feel"] == "leader" and VISION["registration"]["enabled"]


def test_plan_runs_csp_hyb_once_without_demonstrations():
    todo = robustness.plan(["none", "demonstrator", "all"], ["csp-hyb", "proposed"], ["WP-E1"], [0, 1])
    assert ("demonstrator", "csp-hyb", "WP-E1", 0) not in todo
    assert ("demonstrator", "proposed", "WP-E1", 1) in todo
    assert len(todo) == 2 * 2 + 2 + 2 * 2
    # one given policy for every condition: Proposed's demonstrator row is its none row too
    fixed = robustness.plan(["none", "demonstrator"], ["csp-hyb", "proposed"], ["WP-E1"], [0], fixed_policy=True)
    assert fixed == [("none", "csp-hyb", "WP-E1", 0), ("none", "proposed", "WP-E1", 0)]


def test_table_from_stored_runs():
    run = {"condition": "none", "method": "csp-hyb", "workpiece": "WP-E1", "seed": 0, "ok": True,
           "end": "converged", "final_error": 0.2, "execution_time_s": 250.0, "in_limit_segment_ratio": 1.0,
           "contact_ratio": 0.62}
    text = robustness.table([run], ["none", "demonstrator"], ["csp-hyb", "proposed"], ["WP-E1", "WP-E2"])
    rows = text.splitlines()
    assert "| none | csp-hyb | 0.200 (250.0 s; 100 %; contact 62 %) | not run |" in rows
    assert any(r.startswith("| demonstrator | csp-hyb (= none") and "0.200" in r for r in rows)
    assert "| none | proposed | not run | not run |" in rows
    run.update(observation_time_s=150.0, planning_time_s=20.0, grinding_time_s=40.0, ft_max=3.4, overcut_mm=0.5,
               curve=[[10.0, 22.0], [120.0, 0.2]],
               segments=[{"reason": "duration_elapsed"}, {"reason": "duration_elapsed"}, {"reason": "force_limit"}])
    per_run = robustness.run_table([run, {**run, "seed": 1}], 0, ["none"], ["csp-hyb"], ["WP-E1"]).splitlines()
    assert len(per_run) == 3 and per_run[2] == (
        "| csp-hyb | WP-E1 | none | converged | 0.200 | 250.0 | 150.0 / 20.0 / 40.0 | 100 % | 62 % | 3.40 | 0.50 "
        "| 3 (2 duration_elapsed, 1 force_limit) | 22.000 -> 0.200 |")
    fixed = robustness.table([run], ["demonstrator"], ["proposed"], ["WP-E1"], fixed_policy=True)
    assert "| demonstrator | proposed (= none: the policy's demonstrator in every row) | not run |" in fixed


def test_the_demonstrator_on_policy_is_the_experiments_of_that_training_seed(tmp_path):
    """Proposed's rows with the demonstrator on run RQ1's policy: the same
    folder and recipe as the experiment's assets for the training seed, so
    the same cached policy (by provenance); off, its own under demonstrator-off/."""
    from decompgrind.services.sequencer.assets import Assets
    from decompgrind.services.sequencer.experiment import EXPERIMENT_TRAINING
    study = robustness.Study(tmp_path / "out", tmp_path / "models", train_seed=1)
    experiment = Assets(tmp_path / "models", train_args=list(EXPERIMENT_TRAINING)).with_train_args(["--seed", "1"])
    on, off = study.assets(True), study.assets(False)
    assert on.root == experiment.root and on.recipe("wp-t") == experiment.recipe("wp-t")
    assert off.root == tmp_path / "models" / "demonstrator-off" and off.recipe("wp-t") == experiment.recipe("wp-t")
    assert off.overrides == robustness.DEMONSTRATOR_OFF and on.overrides == []
