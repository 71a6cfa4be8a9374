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
