"""Tables and figures of the experiment from stored runs (no cell needed)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from decompgrind.services.sequencer import figures
from decompgrind.services.sequencer.experiment import STUDIES, cell_figures, rq3_target, tables_for


def run(method, wp, seed, time_s, error=None, stops=0, segments=2, protocol="loop", initial=20.0):
    return {"id": f"{wp}.{method}.s{seed}", "method": method, "workpiece": wp, "seed": seed, "protocol": protocol,
            "ok": True, "end": "converged" if not stops else "force_limit", "execution_time_s": time_s,
            "final_error": error, "initial_error": initial if error is not None else None,
            "force_limit_stops": stops, "in_limit_segment_ratio": 1 - stops / segments,
            "in_limit_sample_ratio": 1.0 if not stops else 0.95, "ft_max": 9.4 if stops else 4.5,
            "curve": [[50.0, initial], [time_s, error]] if error is not None else [],
            "segments": [{}] * segments}


def test_cell_figures_mean_std_and_in_limit():
    rs = [run("proposed", "WP-E1", 0, 180.0, 1.0), run("proposed", "WP-E1", 1, 184.0, 1.2),
          run("proposed", "WP-E1", 2, 182.0, 1.1, stops=1, segments=4)]
    c = cell_figures(rs, "loop")
    assert c["time_mean"] == pytest.approx(182.0)
    assert c["time_std"] == pytest.approx(np.std([180, 184, 182]))
    assert c["in_limit_pct"] == pytest.approx(100 * (1 + 1 + 0.75) / 3)
    assert c["error_mean"] == pytest.approx(1.1)
    assert c["seeds"] == [0, 1, 2]


def test_single_protocol_force_limit_has_no_time():
    rs = [run("demo-speed-1", "WP-S2", s, 4.0, stops=1, segments=1, protocol="single") for s in range(3)]
    c = cell_figures(rs, "single")
    assert math.isnan(c["time_mean"]) and c["in_limit_pct"] == 0.0


def test_target_study_run_that_never_reached_the_target_has_no_time():
    reached = [{**run("demo-speed-2", "WP-E1", s, 350.0, 0.9), "end": "target_error"} for s in range(2)]
    c = cell_figures(reached, "loop", needs_target=True)
    assert c["time_mean"] == pytest.approx(350.0)
    guard = {**run("demo-speed-1", "WP-E1", 2, 999.7, 7.5, stops=10, segments=10), "end": "max_updates"}
    c = cell_figures(reached + [guard], "loop", needs_target=True)
    assert math.isnan(c["time_mean"]) and c["ends"] == ["target_error", "target_error", "max_updates"]
    assert cell_figures([guard], "loop")["time_mean"] == pytest.approx(999.7)   # RQ1: its own ending


def test_rq3_target_is_a_fifth_of_the_way_back_from_the_final_error():
    rs = [run("proposed", "WP-E1", s, 180.0, error=e, initial=21.0) for s, e in enumerate((0.9, 1.0, 1.1))]
    assert rq3_target(rs) == pytest.approx(1.0 + 0.2 * (21.0 - 1.0))


def test_table_markdown_and_csv_carry_ours_and_the_papers(tmp_path):
    study = STUDIES["rq2"]
    runs = []
    for s in range(3):
        runs.append(run("proposed", "WP-S1", s, 5.2 + 0.1 * s, protocol="single", segments=1))
        runs.append(run("demo-speed-1", "WP-S2", s, 3.0, stops=1, segments=1, protocol="single"))
    out = tables_for(study, runs, tmp_path, None)
    md = (tmp_path / "table_simple_grinding.md").read_text()
    assert "5.3 +- 0.1; 100 [5.3 +- 0.1; 100]" in md
    assert "-; 0 [-; 0]" in md
    csv = (tmp_path / "table_simple_grinding.csv").read_text().splitlines()
    assert csv[0].startswith("method,workpiece,reps,execution_time_mean_s")
    row = next(r for r in csv if r.startswith("proposed,WP-S1"))
    assert row.split(",")[3] == "5.3000"
    assert out["cells"]["proposed"]["WP-S1"]["n"] == 3


def test_figures_are_written(tmp_path):
    study = STUDIES["rq1"]
    runs_dir = tmp_path / "runs"
    runs_dir.mkdir()
    runs = [run(m, w, 0, 100.0 + i, error=1.0 + i) for i, m in enumerate(study.methods) for w in study.workpieces]
    rng = np.random.default_rng(0)
    for m in study.methods:
        for w in study.workpieces:
            np.save(runs_dir / f"{m}__{w}__s0.cloud.npy", rng.uniform(0, 10, (200, 3)).astype(np.float32))
    made = figures.for_study(study, runs, tmp_path, runs_dir)
    assert {p.name for p in made} == {"fig_shape_error.png", "fig_result_shape.png", "table_result_shape.png"}
    assert all(p.stat().st_size > 5000 for p in made)
    # RQ2's force figure: F_T and F_N traces of repetition 0
    t = np.arange(0, 10, 0.01)
    trace = np.column_stack([t, np.where(t > 1, 10.0, 0.0), np.where(t > 1, 4.0, 0.0)]).astype(np.float32)
    np.save(runs_dir / "proposed__WP-S1__s0.forces.npy", trace)
    made = figures.for_study(STUDIES["rq2"], [run("proposed", "WP-S1", 0, 5.0, protocol="single")], tmp_path,
                             runs_dir)
    assert [p.name for p in made] == ["fig_force.png"]


def target_run(end, errors):
    return {"method": "proposed", "workpiece": "WP-E1", "end": end,
            "curve": [[60.0 * i, e] for i, e in enumerate(errors)]}


def test_a_run_that_reached_its_target_answers_a_new_target_only_if_it_stops_at_the_same_observation():
    from decompgrind.services.sequencer.experiment import answers_target
    r = target_run("target_error", [21.9, 8.0, 1.2])     # made for a target in [1.2, 8.0)
    assert answers_target(r, 4.6) and answers_target(r, 1.2) and answers_target(r, 7.9)
    assert not answers_target(r, 8.0)    # would have stopped one observation earlier
    assert not answers_target(r, 1.0)    # would have gone on grinding
    assert not answers_target(r, 30.0)   # the first observation is never checked, the second would have stopped it


def test_a_run_that_never_reached_its_target_answers_only_a_target_it_would_not_reach_either():
    from decompgrind.services.sequencer.experiment import answers_target
    r = target_run("max_updates", [21.9, 19.7, 17.6, 15.3])
    assert answers_target(r, 4.6) and answers_target(r, 15.2)
    assert not answers_target(r, 15.3)


def test_stored_runs_made_for_another_target_are_rerun_or_relabelled(tmp_path):
    import json
    from decompgrind.services.sequencer.experiment import Experiment
    exp = Experiment(out=tmp_path, assets=None, say=lambda _t: None)
    d = exp.runs_dir("rq3")
    d.mkdir(parents=True)
    (d / "proposed__WP-E1__s0.json").write_text(json.dumps(
        {**target_run("target_error", [21.9, 8.0, 1.2]), "target_error": 4.5}))
    assert exp.is_done("rq3", "proposed", "WP-E1", 0, {"WP-E1": 4.5})
    assert not exp.is_done("rq3", "proposed", "WP-E1", 0, {"WP-E1": 1.0})
    assert not exp.is_done("rq3", "proposed", "WP-E1", 1, {"WP-E1": 4.5})    # never run
    assert exp.is_done("rq3", "proposed", "WP-E1", 0, {"WP-E1": 4.7})
    stored = json.loads((d / "proposed__WP-E1__s0.json").read_text())
    assert stored["target_error"] == 4.7 and stored["made_for_target_error"] == 4.5
    assert exp.is_done("rq1", "proposed", "WP-E1", 0, None) is False


def test_tables_only_rebuilds_from_stored_runs_and_leaves_out_runs_made_for_another_target(tmp_path):
    import json
    from decompgrind.services.sequencer.experiment import Experiment
    said = []
    exp = Experiment(out=tmp_path, assets=None, reps=1, tables_only=True, say=said.append)
    for w in ("WP-E1", "WP-E2", "WP-E3"):
        exp.save_run("rq1", {**run("proposed", w, 0, 300.0, error=1.0, initial=21.0), "end": "converged"})
    target = 1.0 + 0.2 * (21.0 - 1.0)          # 5.0
    exp.save_run("rq3", {**run("proposed", "WP-E1", 0, 200.0, error=4.0, initial=21.0), "end": "target_error",
                         "curve": [[60.0, 21.0], [120.0, 9.0], [200.0, 4.0]], "target_error": target})
    exp.save_run("rq3", {**run("proposed", "WP-E2", 0, 250.0, error=8.0, initial=21.0), "end": "target_error",
                         "curve": [[60.0, 21.0], [250.0, 8.0]], "target_error": 8.5})   # stops too early for 5.0
    summary = exp.study("rq3")
    assert summary["targets"]["WP-E1"] == pytest.approx(target)
    assert set(summary["cells"]["proposed"]) == {"WP-E1"}           # WP-E2's run answers another target
    assert any("left out of the tables, stale" in s and "proposed/WP-E2/s0" in s for s in said)
    assert any("runs missing (--tables-only" in s for s in said)
    assert (tmp_path / "table_all_execution_time.md").exists()
    # nothing was run: the stale run is still on disk as it was
    assert json.loads(exp.run_file("rq3", "proposed", "WP-E2", 0).read_text())["target_error"] == 8.5


def test_stored_runs_made_with_another_policy_are_rerun(tmp_path):
    import json
    from decompgrind.services.sequencer.assets import Assets
    from decompgrind.services.sequencer.experiment import Experiment
    assets = Assets(tmp_path / "models")
    # as if the demonstrations had been collected: the policy's file follows from their provenance
    assets.collected = lambda _set: True
    assets.provenance = lambda training_set: {"set": training_set, "recordings": ["sha-of-a-demo"]}
    info = assets.model_path("wp-t").with_suffix(".json")
    info.parent.mkdir(parents=True)
    info.write_text(json.dumps({"model_id": "lcfa-now"}))
    exp = Experiment(out=tmp_path, assets=assets, say=lambda _t: None)
    d = exp.runs_dir("rq1")
    d.mkdir(parents=True)
    for seed, model_id in ((0, "lcfa-now"), (1, "lcfa-before"), (2, None)):
        r = {**target_run("converged", [21.9, 8.0, 1.2]), "seed": seed}
        if model_id:
            r["model_id"] = model_id
        (d / f"proposed__WP-E1__s{seed}.json").write_text(json.dumps(r))
    assert exp.is_done("rq1", "proposed", "WP-E1", 0, None)
    assert not exp.is_done("rq1", "proposed", "WP-E1", 1, None)     # the policy was retrained since
    assert exp.is_done("rq1", "proposed", "WP-E1", 2, None)         # made before runs kept their policy's id
    (d / "csp-hyb__WP-E1__s0.json").write_text(json.dumps({**target_run("converged", [21.9, 1.0]),
                                                           "method": "csp-hyb", "model_id": ""}))
    assert exp.is_done("rq1", "csp-hyb", "WP-E1", 0, None)          # no policy, nothing to compare


def test_seeds_split_a_study_over_streams(tmp_path):
    from decompgrind.services.sequencer.experiment import STUDIES, Experiment, main
    exp = Experiment(out=tmp_path, assets=None, reps=3, only_methods=("proposed-wpe",), only_seeds=(1, 2))
    assert exp.plan(STUDIES["rq4"]) == [("proposed-wpe", "WP-E2", 1, None), ("proposed-wpe", "WP-E2", 2, None)]
    assert [s for _, _, s, _t in Experiment(out=tmp_path, assets=None, reps=2,
                                        only_methods=("proposed-wpe",)).plan(STUDIES["rq4"])] == [0, 1]
    for bad in ("3", "x", "-1"):       # outside 0..reps-1, or not a number: refused before anything runs
        with pytest.raises(SystemExit) as stop:
            main(["rq4", "--reps", "3", "--seeds", bad, "--out", str(tmp_path / "out")])
        assert stop.value.code == 2
    assert not (tmp_path / "out").exists()


def test_training_seeds_give_each_learned_method_one_policy_per_seed(tmp_path, monkeypatch):
    """--train-seeds: a learned method runs every episode seed with each
    training seed's policy (its own file, its own stored runs); a method
    without a policy runs once; a cell reports the spread between policies."""
    from decompgrind.services.sequencer.assets import Assets
    from decompgrind.services.sequencer.experiment import Experiment, cell_figures, run_stem
    # the provenance without demonstrations on disk: the set and the recipe decide the file
    monkeypatch.setattr(Assets, "provenance", lambda self, ts: {"set": ts, "recipe": self.recipe(ts)})
    assets = Assets(tmp_path / "models", train_args=["--epochs", "150"])
    exp = Experiment(out=tmp_path, assets=assets, reps=2, train_seeds=(0, 1, 2),
                     only_methods=("proposed", "csp-hyb"), only_workpieces=("WP-E1",))
    plan = exp.plan(STUDIES["rq1"])
    assert sorted(k for k in plan if k[0] == "csp-hyb") == [("csp-hyb", "WP-E1", 0, None), ("csp-hyb", "WP-E1", 1, None)]
    assert sorted(k[2:] for k in plan if k[0] == "proposed") == [(s, t) for s in (0, 1) for t in (0, 1, 2)]
    seeded = exp.assets_for(2)
    assert seeded.train_args == ["--epochs", "150", "--seed", "2"] and assets.train_args == ["--epochs", "150"]
    assert len({exp.assets_for(t).model_path("wp-t") for t in (0, 1, 2)}) == 3     # three policies, three files
    assert exp.run_file("rq1", "proposed", "WP-E1", 1, 2).name == "proposed__WP-E1__s1__t2.json"
    assert run_stem("csp-hyb", "WP-E1", 0) == "csp-hyb__WP-E1__s0"
    # policy 0 slow, policy 1 fast: the pooled std hides which; the policies' spread says it
    runs = [{**run("proposed", "WP-S2", s, 200.0 + 100.0 * (t == 0) + s, protocol="single"), "train_seed": t}
            for t in (0, 1) for s in (0, 1)]
    c = cell_figures(runs, "single")
    assert c["policies"] == [0, 1] and c["policy_time_means"] == [300.5, 200.5]
    assert c["time_policy_std"] == pytest.approx(50.0)
    assert "policies" not in cell_figures(runs[:2], "single")     # one policy: no between-policy figure
    table = tables_for(STUDIES["rq2"], runs, tmp_path, None)
    assert "250.5 +- 50.0 [pol sd 50.0 over 2]" in (tmp_path / "table_simple_grinding.md").read_text()
    assert table["cells"]["proposed"]["WP-S2"]["n"] == 4
    # policy 0 stopped by the force limit once: the pooled cell is '-', each policy's own time is shown
    runs[0]["force_limit_stops"] = 1
    tables_for(STUDIES["rq2"], runs, tmp_path, None)
    assert "- [per policy: -, 200.5]" in (tmp_path / "table_simple_grinding.md").read_text()


def test_the_summary_gives_the_wall_time_of_the_runs_behind_the_tables_by_engine(tmp_path):
    from decompgrind.services.sequencer.experiment import Experiment
    exp = Experiment(out=tmp_path, assets=None, reps=2, tables_only=True, say=lambda _t: None)
    # a run from before the in-process engine names none: it is the bus's
    exp.save_run("rq2", {**run("demo-speed-1", "WP-S1", 0, 5.3, protocol="single"), "wall_s": 5.25})
    exp.save_run("rq2", {**run("demo-speed-1", "WP-S1", 1, 5.3, protocol="single"), "wall_s": 0.5,
                         "engine": "inprocess"})
    exp.study("rq2")
    timing = exp.timing["rq2"]
    assert timing["tables"] == {"bus": {"runs": 1, "wall_s": 5.25}, "inprocess": {"runs": 1, "wall_s": 0.5}}
    assert timing["episodes"] == 0 and timing["engine"] == "bus"        # --tables-only ran nothing
