"""The episode state machine against a fake cell: no bus, no physics engine.

The fake cell keeps a point cloud of a block and cuts it with every plane it
grinds; its clock advances by what each port "takes", so time accounting can
be checked exactly."""
from __future__ import annotations

import math

import numpy as np
import pytest

from decompgrind.services.sequencer import methods
from decompgrind.services.sequencer.episode import (EpisodeResult, SegmentRecord, Episode, EpisodeConfig, MoveOutcome, Observation, Plan,
                                                    SegmentOutcome, cut_cloud, leading_face, random_plane,
                                                    should_stop)

# Block 0..20 along X, +-5 in Y and Z; target: x <= 12 and y <= 3.
TARGET = [np.array([0.0, 0.0, 12.0]), np.array([math.pi / 2, 0.0, 3.0])]
OBSERVE_S, MOVE_S, MM_PER_S = 50.0, 2.0, 1.0


def block_cloud() -> np.ndarray:
    g = np.linspace(-5, 5, 11)
    x = np.linspace(0, 20, 21)
    xx, yy, zz = np.meshgrid(x, g, g, indexing="ij")
    return np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1)


def excess_error(cloud: np.ndarray) -> float:
    """Mean squared distance beyond the target faces (0 at the target)."""
    out = np.zeros(len(cloud))
    for plane in TARGET:
        n = np.array([math.cos(plane[1]) * math.cos(plane[0]), math.cos(plane[1]) * math.sin(plane[0]),
                      math.sin(plane[1])])
        out += np.clip(cloud @ n - plane[2], 0, None) ** 2
    return float(out.mean()) + 0.01


class FakeCell:
    def __init__(self, force_limit_at: set[int] = frozenset(), fail_at: dict[int, str] | None = None,
                 plan_steps: list[np.ndarray] | None = None):
        self.t = 0.0
        self.cloud = block_cloud()
        self.calls: list[str] = []
        self.requests: list[dict] = []
        self.statuses: list[dict] = []
        self.episodes: list[dict] = []
        self.force_limit_at = set(force_limit_at)
        self.fail_at = fail_at or {}
        self.plan_steps = plan_steps
        self.plans = 0
        self.overcut_ok: list[bool] = []

    def reset(self, workpiece, seed):
        self.calls.append("reset")
        self.t = 100.0     # the cell clock need not start at zero
        self.cloud = block_cloud()
        return self.t

    def observe(self):
        self.calls.append("observe")
        self.t += OBSERVE_S
        return Observation(cloud=self.cloud.copy(), t=self.t, id=str(len(self.calls)))

    def plan(self, cloud, horizon, seed, overcut_ok=False):
        self.calls.append("plan")
        self.plans += 1
        self.overcut_ok.append(overcut_ok)
        if self.plan_steps is not None:
            return Plan(planes=np.array(self.plan_steps[:horizon]), plan_s=0.3)
        # the two faces with the most excess, deepest first, at most 4 mm a cut;
        # at the target it keeps trimming slivers, as a planner on a noisy cloud does
        order = sorted(TARGET, key=lambda p: -(leading_face(cloud, p) - p[2]))[:horizon]
        planes = [np.array([p[0], p[1], min(leading_face(cloud, p) - 0.2, max(p[2], leading_face(cloud, p) - 4.0))])
                  for p in order]
        return Plan(planes=np.array(planes), plan_s=0.3)

    def approach(self, plane, lead_mm):
        self.calls.append("approach")
        self.t += MOVE_S
        return MoveOutcome(ok=True, reason="reached", t=self.t)

    def grind(self, request):
        out = self._grind(request)
        if out.reason not in self.fail_at.values():     # every ground segment touched the part
            out.figures.setdefault("samples", 1000)
            out.figures.setdefault("contact_samples", 900)
        return out

    def _grind(self, request):
        index = len(self.requests)
        self.requests.append(request)
        self.calls.append("grind")
        plane = np.array(request["plane"])
        depth = max(0.0, leading_face(self.cloud, plane) - plane[2])
        if index in self.fail_at:
            return SegmentOutcome(request["id"], self.fail_at[index], False, {"duration_s": 0.1})
        if index in self.force_limit_at:
            half = plane.copy()
            half[2] = plane[2] + depth / 2
            self.cloud = cut_cloud(self.cloud, half)
            took = depth / 2 / MM_PER_S
            self.t += took
            return SegmentOutcome(request["id"], "force_limit", False,
                                  {"duration_s": took, "ft_max": 9.5, "in_limit_ratio": 0.9})
        if request.get("method") == "hybrid" or "timeout_s" in request and request["timeout_s"] < depth / MM_PER_S:
            took = request.get("duration_s", request["timeout_s"])
            part = plane.copy()
            part[2] = plane[2] + max(0.0, depth - took * MM_PER_S)
            self.cloud = cut_cloud(self.cloud, part)
            self.t += took
            reason = "duration_elapsed" if request.get("method") == "hybrid" else "timeout"
            return SegmentOutcome(request["id"], reason, True, {"duration_s": took, "ft_max": 4.0, "in_limit_ratio": 1.0})
        self.cloud = cut_cloud(self.cloud, plane)
        took = depth / MM_PER_S
        self.t += took
        return SegmentOutcome(request["id"], "surface_reached", True,
                              {"duration_s": took, "ft_max": 4.2, "in_limit_ratio": 1.0})

    def clock(self):
        return self.t

    def status(self, msg):
        self.statuses.append(msg)

    def episode(self, msg):
        self.episodes.append(msg)


def config(method="proposed", **kw) -> EpisodeConfig:
    return EpisodeConfig(workpiece="block", method=methods.get(method), seed=kw.pop("seed", 3),
                         episode_id="ep", **kw)


# --- the termination rule ------------------------------------------------------

def test_stop_needs_a_decrease_first():
    # flat from the start (nothing removed): never stops on the rule
    assert not should_stop([10.0, 10.0], [True, True], 0.05)
    assert not should_stop([10.0, 10.2, 10.3], [True, True, True], 0.05)


def test_stop_when_change_below_fraction_of_initial():
    assert not should_stop([10.0, 4.0], [True, True], 0.05)          # big decrease: keep going
    assert should_stop([10.0, 4.0, 3.6], [True, True, True], 0.05)   # 0.4 < 0.5
    assert not should_stop([10.0, 4.0, 3.4], [True, True, True], 0.05)  # 0.6 >= 0.5


def test_restart_after_force_limit_cannot_stop():
    assert not should_stop([10.0, 4.0, 3.9], [True, True, False], 0.05)
    assert should_stop([10.0, 4.0, 3.9, 3.8], [True, True, False, True], 0.05)


# --- the loop ----------------------------------------------------------------------

def test_observes_every_two_planning_steps_and_converges():
    cell = FakeCell()
    res = Episode(cell, config(), excess_error).run()
    assert res.ok and res.end == "converged"
    seq = [c for c in cell.calls if c in ("observe", "grind")]
    # observe, then exactly two grinds between consecutive observations
    assert seq[0] == "observe" and seq[-1] == "observe"
    runs = "".join("o" if c == "observe" else "g" for c in seq).split("o")[1:-1]
    assert runs and all(r == "gg" for r in runs[:1])
    assert all(len(r) <= 2 for r in runs)
    assert cell.calls.count("plan") == len(runs)
    assert res.final_error < res.initial_error
    assert res.final_error == pytest.approx(excess_error(cell.cloud))
    # segments go to the controller as the method's control mode
    assert all(r["method"] == "policy" for r in cell.requests)
    assert cell.episodes[0]["state"] == "start" and cell.episodes[-1]["state"] == "end"
    # the fresh part's plan must fit the target; once ground, it may lie below it
    assert cell.overcut_ok[0] is False and all(cell.overcut_ok[1:]) and len(cell.overcut_ok) > 1


def test_time_accounting_lockstep_charges_planning():
    cell = FakeCell()
    res = Episode(cell, config(planning_time_s=5.5), excess_error).run()
    plans = cell.calls.count("plan")
    observes = cell.calls.count("observe")
    assert res.planning_time_s == pytest.approx(5.5 * plans)
    assert res.observation_time_s == pytest.approx(OBSERVE_S * observes)
    cell_elapsed = cell.t - 100.0
    assert res.execution_time_s == pytest.approx(cell_elapsed + 5.5 * plans)
    moves = cell.calls.count("approach")
    assert res.execution_time_s == pytest.approx(res.observation_time_s + res.planning_time_s
                                                 + res.grinding_time_s + MOVE_S * moves)
    # the curve is in execution time and ends at the end
    assert res.curve[0][0] == pytest.approx(OBSERVE_S)
    assert res.curve[-1][0] == pytest.approx(res.execution_time_s)


def test_time_accounting_wall_does_not_charge_twice():
    cell = FakeCell()
    res = Episode(cell, config(lockstep=False, planning_time_s=5.5), excess_error).run()
    assert res.execution_time_s == pytest.approx(cell.t - 100.0)
    assert res.planning_time_s == pytest.approx(0.3 * cell.calls.count("plan"))   # measured, reported only


def test_force_limit_restarts_from_observation():
    cell = FakeCell(force_limit_at={0})
    res = Episode(cell, config(), excess_error).run()
    assert res.ok
    first = cell.calls.index("grind")
    # the force-limited first segment is followed by an observation, not the second plane
    assert cell.calls[first + 1] == "observe"
    assert res.force_limit_stops == 1
    assert res.in_limit_segment_ratio == pytest.approx(1 - 1 / len(res.segments))
    assert 0.9 < res.in_limit_sample_ratio < 1.0
    assert res.ft_max == pytest.approx(9.5)


def test_fault_aborts_the_episode():
    cell = FakeCell(fail_at={1: "estop"})
    res = Episode(cell, config(), excess_error).run()
    assert not res.ok and "estop" in res.end
    assert cell.episodes[-1]["state"] == "end"        # the recorder still sees the end
    assert cell.statuses[-1]["phase"] == "done"


def test_target_error_ends_rq3():
    cell = FakeCell()
    first = Episode(cell, config(), excess_error).run()
    target = first.initial_error - 0.5 * (first.initial_error - first.final_error)
    cell2 = FakeCell()
    res = Episode(cell2, config(target_error=target), excess_error).run()
    assert res.end == "target_error" and res.final_error <= target
    assert res.updates <= first.updates


def test_max_updates_guard():
    # a planner that always plans a plane beyond the shape except a sliver: it never converges
    cell = FakeCell(plan_steps=[np.array([0.0, 0.0, 19.9]), np.array([0.0, 0.0, 19.8])])
    res = Episode(cell, config(max_updates=3), excess_error).run()
    assert res.end in ("max_updates", "nothing_to_remove")
    assert res.updates <= 3


def test_plane_beyond_the_shape_is_not_ground():
    cell = FakeCell(plan_steps=[np.array([0.0, 0.0, 25.0]), np.array([0.0, 0.0, 30.0])])
    res = Episode(cell, config(), excess_error).run()
    assert res.end == "nothing_to_remove" and not cell.requests


def test_segment_requests_per_method():
    cell = FakeCell()
    Episode(cell, config("demo-speed-1", speed_mm_s=3.7), excess_error).run()
    assert all(r["method"] == "speed" and r["speed_mm_s"] == 3.7 for r in cell.requests)
    cell = FakeCell()
    Episode(cell, config("csp-hyb", hybrid_duration_s=4.0, hybrid_force_n=6.0), excess_error).run()
    assert all(r["method"] == "hybrid" and r["duration_s"] == 4.0 and r["force_n"] == 6.0 for r in cell.requests)
    with pytest.raises(ValueError, match="speed"):
        config("demo-speed-2").check()


def test_rand_hyb_is_seeded_and_never_plans():
    a, b, c = FakeCell(), FakeCell(), FakeCell()
    ra = Episode(a, config("rand-hyb", seed=5, max_updates=3), excess_error).run()
    rb = Episode(b, config("rand-hyb", seed=5, max_updates=3), excess_error).run()
    Episode(c, config("rand-hyb", seed=6, max_updates=3), excess_error).run()
    assert "plan" not in a.calls
    assert [r["plane"] for r in a.requests] == [r["plane"] for r in b.requests]
    assert [r["plane"] for r in a.requests] != [r["plane"] for r in c.requests]
    assert ra.to_dict() == rb.to_dict()
    assert ra.planning_time_s == 0.0


def test_random_plane_cuts_into_the_shape():
    rng = np.random.default_rng(0)
    cloud = block_cloud()
    for _ in range(50):
        plane = random_plane(cloud, rng, math.radians(80), math.radians(80), 4.0)
        depth = leading_face(cloud, plane) - plane[2]
        assert 0.0 < depth <= 4.0 + 1e-9


def test_single_protocol_grinds_the_target_once():
    cell = FakeCell()
    cfg = config(protocol="single", faces=np.array([[0.0, 0.0, 0.5]]), lead_mm=20.0)
    res = Episode(cell, cfg, excess_error).run()
    assert cell.calls == ["reset", "approach", "grind"]
    assert res.end == "surface_reached" and res.execution_time_s == pytest.approx(19.5)
    assert res.initial_error is None and res.in_limit_segment_ratio == 1.0


def test_single_protocol_force_limit_is_final():
    cell = FakeCell(force_limit_at={0})
    res = Episode(cell, config(protocol="single", faces=np.array([[0.0, 0.0, 0.5]]), lead_mm=20.0),
                  excess_error).run()
    assert res.end == "force_limit" and len(cell.requests) == 1 and res.in_limit_segment_ratio == 0.0


def test_replay_grinds_for_the_demonstrations_durations():
    cell = FakeCell()
    replay = [([0.0, 0.0, 12.0], 3.0), ([math.pi / 2, 0.0, 3.0], 1.5)]
    res = Episode(cell, config("bcil", replay=replay), excess_error).run()
    assert "plan" not in cell.calls
    assert [r["timeout_s"] for r in cell.requests] == [3.0, 1.5]
    # the controller's plane is the floor, not the demonstration's: BCIL stops on time
    assert cell.requests[0]["plane"][2] == pytest.approx(0.5)
    assert all(s.reason == "timeout" for s in res.segments)
    # evaluation observations are not execution time
    assert res.observation_time_s == 0.0
    assert res.execution_time_s == pytest.approx(3.0 + 1.5 + 2 * MOVE_S)


def test_faces_demonstration_grinds_each_face_to_its_plane():
    cell = FakeCell()
    res = Episode(cell, config("demonstrate-faces", faces=np.array(TARGET)), excess_error).run()
    assert [r["method"] for r in cell.requests] == ["demonstrate", "demonstrate"]
    assert [r["plane"] for r in cell.requests] == [list(map(float, p)) for p in TARGET]
    assert res.final_error == pytest.approx(0.01)


def test_status_stream_names_every_phase():
    cell = FakeCell()
    Episode(cell, config(), excess_error).run()
    phases = {s["phase"] for s in cell.statuses}
    assert {"reset", "observe", "plan", "approach", "grind", "done"} <= phases
    assert all(s["elapsed_s"] >= 0 for s in cell.statuses)
    ks = [s["k"] for s in cell.statuses]
    assert ks == sorted(ks)


def test_segments_that_never_touch_the_part_are_not_in_limit():
    """A policy that does nothing scores 0 % in-limit, not 100 % (issue 15)."""
    res = EpisodeResult(id="e", workpiece="WP-S1", method="proposed", seed=0, protocol="single")
    res.segments = [SegmentRecord("e/0", [0, 0, 0], 20.0, "timeout", {"samples": 1000, "contact_samples": 0,
                                                                     "in_limit_ratio": 0.0}, 1.0)]
    assert res.in_limit_segment_ratio == 0.0 and res.in_limit_sample_ratio == 0.0 and res.contact_ratio == 0.0
    res.segments.append(SegmentRecord("e/1", [0, 0, 0], 20.0, "surface_reached",
                                      {"samples": 1000, "contact_samples": 800, "in_limit_ratio": 1.0}, 2.0))
    assert res.in_limit_segment_ratio == 1.0 and res.contact_ratio == pytest.approx(0.4)
    assert res.to_dict()["segments_in_contact"] == 1
