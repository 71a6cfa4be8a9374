"""`bench sim`'s policy segment measures a segment a policy grinds to the
plane, not one the controller spends braking until its timeout (the
constant-force policy once copied the follower's Z: the belt ran it off
along Z and every tick took the guard's and the bound's slow path)."""
from __future__ import annotations

from decompgrind.bench import sim


def test_the_bench_policy_segment_reaches_the_surface(tmp_path):
    policy = sim.constant_force_policy(str(tmp_path / "p.pt"), hidden=16, layers=1)
    fig = sim.median_of(1, sim.inprocess_segment, sim.POLICY_SEGMENT, policy)
    assert fig["reason"] == "surface_reached"
    assert 4.0 < fig["sim_s"] < 20.0            # WP-S1's 19.5 mm at about 6 N (8.3 s measured)


def test_compare_runs_names_what_differs(tmp_path):
    import json
    from decompgrind.bench import compare_runs
    run = {"end": "surface_reached", "execution_time_s": 5.4, "grinding_time_s": 5.4, "ft_max": 4.4,
           "in_limit_segment_ratio": 1.0, "contact_ratio": 0.9, "segments": [{"figures": {"ft_mean": 3.4}}]}
    for folder, wall, ft in (("bus", 30.0, 3.4), ("local", 3.0, 3.4)):
        d = tmp_path / folder / "runs" / "rq2"
        d.mkdir(parents=True)
        (d / "a.json").write_text(json.dumps({**run, "wall_s": wall}))
        (d / "b.json").write_text(json.dumps({**run, "wall_s": wall, "segments": [{"figures": {"ft_mean": ft + (folder == "local")}}]}))
    out = compare_runs.compare(tmp_path / "bus", tmp_path / "local", "rq2")
    assert out["compared"] == 2 and out["identical"] == 1
    assert out["different"] == [{"run": "b", "differ": ["segments"]}] and out["wall_ratio"] == 10.0
