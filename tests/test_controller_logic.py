"""The controller's pure logic without a bus: the bilateral law's sign
conventions on a two-mass plant, the modes, the safety checks and whole
segments stepped by the supervisor against a small belt model."""
from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from decompgrind.services.controller import law, modes, safety, segment, supervisor
from decompgrind.services.controller.settings import DEFAULTS
from decompgrind.shared import geometry, rotation

DT = 1e-3


def settings(**overrides) -> dict:
    cfg = copy.deepcopy(DEFAULTS)
    for key, value in overrides.items():
        cfg[key] = value
    return cfg


class Cell:
    """Two arms (m a = u + f - b v per axis, as simhw) and a belt: the follower's
    leading face (offset ``face_mm`` in P along X) meets the belt at X = 0,
    F_N = k_e * penetration, the face recedes at ``removal`` mm/s per newton,
    F_T = lam * F_N. Y and the orientation follow pose_target at once."""

    def __init__(self, follower_pose, face_mm=20.0, m_l=1.5, m_f=2.5, b=5.0, k_e=20000.0, lam=0.5,
                 removal=0.0, operator=None):
        self.m = (m_l, m_f)
        self.b, self.k_e, self.lam, self.removal = b, k_e, lam, removal
        self.face_mm = face_mm
        self.pose = [list(map(float, follower_pose)), list(map(float, follower_pose))]
        self.v = [[0.0, 0.0], [0.0, 0.0]]
        self.operator = operator or (lambda t, leader: (0.0, 0.0))
        self.t = 0.0
        self.seq = 0
        self.stopped = False          # the arms report a protective stop

    def contact(self):
        pen = self.pose[1][0] + self.face_mm * 1e-3
        fn = self.k_e * pen if pen > 0 else 0.0
        return fn, self.lam * fn

    def arms(self):
        fn, ft = self.contact()
        out = []
        for i in (0, 1):
            p = self.pose[i]
            out.append(modes.Arm(self.t, self.seq, (p[0], p[2]), tuple(self.v[i]), (0.0, 0.0), tuple(p)))
        leader = out[0]
        leader.f = tuple(self.operator(self.t, leader))
        out[1].f = (-fn, ft)
        out[0].stopped = out[1].stopped = self.stopped
        return out[0], out[1]

    def step(self, cmds: modes.Commands):
        leader, follower = self.arms()
        fn, _ = self.contact()
        for i, (u, f, target) in enumerate(((cmds.u_l, leader.f, cmds.pose_l), (cmds.u_f, follower.f, cmds.pose_f))):
            for axis, world in ((0, 0), (1, 2)):
                self.v[i][axis] += (u[axis] + f[axis] - self.b * self.v[i][axis]) / self.m[i] * DT
                self.pose[i][world] += self.v[i][axis] * DT
            self.pose[i][1] = target[1]
            self.pose[i][3:] = target[3:]
        self.face_mm -= self.removal * fn * DT
        self.t += DT
        self.seq += 1


def holding_hand(force_x, z0=0.0, k=800.0, d=40.0):
    """An operator pressing along X and holding Z with a hand impedance."""
    return lambda t, leader: (force_x(t) if callable(force_x) else force_x, -k * (leader.x[1] - z0) - d * leader.dx[1])


GAINS = law.Gains.from_settings(DEFAULTS)


def run_mode(cell, mode, seconds):
    trace = []
    for _ in range(int(seconds / DT)):
        leader, follower = cell.arms()
        cmds = mode.update(cell.t, DT, modes.Inputs(leader, follower))
        trace.append((leader, follower, cmds))
        cell.step(cmds)
    return trace


# --- the law -----------------------------------------------------------------------

def test_bilateral_law_balances_forces_and_leaves_the_static_gap():
    start = (-0.0205, 0.0, 0.0, 0.0, 0.0, 0.0)          # face 0.5 mm before the belt
    cell = Cell(start, operator=holding_hand(5.0))
    trace = run_mode(cell, modes.Demonstrate(GAINS, start), 4.0)
    leader, follower, _ = trace[-1]
    fn, ft = -follower.f[0], follower.f[1]
    assert fn == pytest.approx(5.0, abs=0.02)                      # the follower presses what the hand pushes
    assert abs(leader.f[0] + follower.f[0]) < 0.02                 # F_l + F_f = 0 along X
    assert abs(leader.f[1] + follower.f[1]) < 0.02                 # ... and along Z: the hand feels the drag
    assert ft == pytest.approx(2.5, abs=0.02)
    # static gap 2F/(J Kp) along X, and the drag pulls the follower ahead along Z
    assert leader.x[0] - follower.x[0] == pytest.approx(law.static_gap(GAINS, 5.0), rel=0.01)
    assert leader.x[1] - follower.x[1] == pytest.approx(-law.static_gap(GAINS, ft, 1), rel=0.01)


def test_a_minus_sign_on_the_force_term_would_lose_force_balance():
    start = (-0.0205, 0.0, 0.0, 0.0, 0.0, 0.0)
    flipped = law.Gains(GAINS.kp, GAINS.kd, (-1.0, -1.0), GAINS.j)
    cell = Cell(start, operator=holding_hand(5.0))
    leader, follower, _ = run_mode(cell, modes.Demonstrate(flipped, start), 4.0)[-1]
    assert abs(leader.f[0] + follower.f[0]) > 1.0


def test_free_motion_keeps_the_arms_together():
    start = (-0.05, 0.0, 0.0, 0.0, 0.0, 0.0)
    push = lambda t: 2.0 * math.sin(2 * math.pi * 0.5 * t) if t < 4.0 else 0.0
    cell = Cell(start, operator=holding_hand(push))
    trace = run_mode(cell, modes.Demonstrate(GAINS, start), 6.0)
    gaps = np.array([l.x[0] - f.x[0] for l, f, _ in trace[:4000]])
    moved = max(abs(l.x[0] - start[0]) for l, _, _ in trace)
    assert moved > 0.005                                            # the operator really moved the pair
    assert np.sqrt(np.mean(gaps ** 2)) < law.static_gap(GAINS, 2.0)  # never worse than the gap at full force
    leader, follower, _ = trace[-1]
    assert abs(leader.x[0] - follower.x[0]) < 1e-4                  # released: back in sync


def test_static_gap_formula():
    assert law.static_gap(GAINS, 5.0) == pytest.approx(2 * 5.0 / (2.0 * 360.0))


# --- modes -------------------------------------------------------------------------

def test_move_to_pose_turns_only_behind_the_safe_x():
    cfg = settings()
    start = (-0.022, 0.0, 0.0, 0.0, 0.0, 0.0)
    target = (-0.025, 0.01, 0.02, 0.0, 0.0, 0.6)
    cell = Cell(start, face_mm=20.0)
    leader, follower = cell.arms()
    move = modes.MoveTo(GAINS, cfg["move"], 0.0, leader, follower, target)
    safe_x = cfg["move"]["safe_x_mm"] * 1e-3
    for _ in range(20000):
        leader, follower = cell.arms()
        cmds = move.update(cell.t, DT, modes.Inputs(leader, follower))
        turning = (modes.rotation_angle(cmds.pose_f[3:], start[3:]) > 1e-6
                   and modes.rotation_angle(cmds.pose_f[3:], target[3:]) > 1e-6)
        if turning or abs(cmds.pose_f[1] - start[1]) > 1e-6 and abs(cmds.pose_f[1] - target[1]) > 1e-6:
            assert follower.x[0] < safe_x + 0.5e-3, "turned or slid near the belt"
        assert cell.contact()[0] == 0.0
        cell.step(cmds)
        if move.done:
            break
    assert move.done
    for _ in range(1000):                 # the leader, mirrored, arrives too
        leader, follower = cell.arms()
        cell.step(move.update(cell.t, DT, modes.Inputs(leader, follower)))
    leader, follower = cell.arms()
    assert follower.x == pytest.approx((target[0], target[2]), abs=2e-4)
    assert leader.x == pytest.approx((target[0], target[2]), abs=2e-4)
    assert modes.rotation_angle(follower.pose[3:], target[3:]) < 1e-3


def test_hybrid_presses_with_the_force_reference():
    start = (-0.0205, 0.0, 0.0, 0.0, 0.0, 0.0)
    cell = Cell(start)
    leader, follower = cell.arms()
    mode = modes.Hybrid(GAINS, start, follower, force_n=4.0, damping_ns_m=50.0, max_speed_m_s=5e-3)
    trace = run_mode(cell, mode, 4.0)
    assert -trace[-1][1].f[0] == pytest.approx(4.0, abs=0.05)
    assert max(-f.f[0] for _, f, _ in trace) < 4.0 * 1.05           # bounded: no overshoot on contact


def test_constant_speed_feeds_the_follower():
    start = (-0.05, 0.0, 0.0, 0.0, 0.0, 0.0)
    cell = Cell(start)
    leader, follower = cell.arms()
    trace = run_mode(cell, modes.ConstantSpeed(GAINS, start, 0.0, follower, 2e-3, 20000.0, 400.0), 3.0)
    assert trace[-1][1].dx[0] == pytest.approx(2e-3, rel=0.01)
    assert trace[-1][1].x[1] == pytest.approx(0.0, abs=1e-6)


def test_quaternion_helpers_match_geometry():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        ra, rb = geometry.rotvec_to_matrix(a), geometry.rotvec_to_matrix(b)
        cos = (np.trace(ra.T @ rb) - 1) / 2
        assert modes.rotation_angle(a, b) == pytest.approx(math.acos(max(-1, min(1, cos))), abs=1e-6)
        back = rotation.quat_to_rotvec(rotation.quat_from_rotvec(a))
        assert np.allclose(geometry.rotvec_to_matrix(back), ra, atol=1e-9)


# --- termination, figures, safety ---------------------------------------------------

def test_surface_reached_needs_more_than_eps_steps():
    term = segment.SurfaceReached(18.0, 0.05, 10)
    assert not any(term.update(18.2) for _ in range(50))
    assert [term.update(18.03) for _ in range(11)] == [False] * 10 + [True]
    term = segment.SurfaceReached(18.0, 0.05, 10)
    for _ in range(8):
        term.update(18.0)
    assert not term.update(18.06)            # left the band: the count starts again
    assert not any(term.update(18.0) for _ in range(10))
    assert term.update(17.9)                 # passed the plane: still reached


def test_contact_offset_is_gamma_sur_x():
    rng = np.random.default_rng(2)
    for _ in range(20):
        pose = np.concatenate([rng.uniform(-0.05, 0.0, 3), rng.normal(size=3)])
        assert segment.contact_offset_mm(tuple(pose)) == pytest.approx(geometry.pose_to_surface(pose)[2])


def test_command_guard_replaces_bad_commands_by_a_brake():
    cfg = settings()
    guard = safety.CommandGuard(cfg, GAINS)
    arm = modes.Arm(0.0, 0, (-0.02, 0.0), (0.01, 0.0), (0.0, 0.0), (-0.02, 0.0, 0.0, 0.0, 0.0, 0.0))
    good = modes.Commands((1.0, 0.0), (1.0, 0.0), arm.pose, arm.pose, arm.z(), "hold")
    assert guard.check(good, arm, arm) == (good, None)
    for bad_u in ((math.nan, 0.0), (0.0, math.inf), (math.inf, -math.inf), (500.0, 0.0)):
        cmds, problem = guard.check(modes.Commands((0.0, 0.0), bad_u, arm.pose, arm.pose, arm.z(), "hold"), arm, arm)
        assert problem and cmds.u_f == law.brake_input(GAINS, arm.dx)
    ahead = modes.Commands((0.0, 0.0), (0.0, 0.0), arm.pose, (0.01,) + arm.pose[1:], arm.z(), "demonstrate")
    assert guard.check(ahead, arm, arm)[1] is None          # X of a pose target is only the law's reference
    wide = modes.Commands((0.0, 0.0), (0.0, 0.0), arm.pose, (-0.02, 0.5) + arm.pose[2:], arm.z(), "hold")
    assert guard.check(wide, arm, arm)[1]                   # Y is followed: it must be inside
    beyond = modes.Arm(0.0, 0, (0.001, 0.0), (0.0, 0.0), (0.0, 0.0), (0.001, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert guard.check(modes.Commands((0.0, 0.0), (1.0, 0.0), arm.pose, beyond.pose, arm.z(), "hold"), arm, beyond)[1]
    assert guard.check(modes.Commands((0.0, 0.0), (-1.0, 0.0), arm.pose, beyond.pose, arm.z(), "hold"), arm, beyond)[1] is None
    fast = modes.Arm(0.0, 0, (-0.02, 0.0), (0.5, 0.0), (0.0, 0.0), arm.pose)
    assert guard.check(modes.Commands((0.0, 0.0), (5.0, 0.0), arm.pose, arm.pose, arm.z(), "hold"), arm, fast)[1]
    nan_pose = modes.Commands((0.0, 0.0), (0.0, 0.0), arm.pose, (-0.02, 0.0, 0.0, math.inf, -math.inf, 0.0), arm.z(), "hold")
    assert guard.check(nan_pose, arm, arm)[1] == "follower: non-finite command"
    assert guard.replaced == 8


def test_setpoint_limits():
    cfg = settings()
    ok = {"z_l_hat": (-0.02, 0.0, 0.001, 0.0, 5.0, -4.0)}
    safety.check_setpoint(ok, cfg)
    for bad in ((1.0, 0.0, 0, 0, 0, 0), (-0.02, 0.0, 5.0, 0, 0, 0), (-0.02, 0.0, 0, 0, 500.0, 0)):
        with pytest.raises(safety.BadMessage):
            safety.check_setpoint({"z_l_hat": bad}, cfg)


def test_policy_freshness_by_clock():
    cfg = settings()
    sp = modes.Setpoint(100, 0.1, (0,) * 6, "m", received_wall=10.0)
    wall = safety.PolicyFreshness(cfg, "wall")
    assert wall.fresh(sp, 0, 10.09) and not wall.fresh(sp, 0, 10.11)
    lock = safety.PolicyFreshness(cfg, "lockstep")
    assert lock.fresh(sp, 200, 1e9) and not lock.fresh(sp, 201, 0.0)
    # the ur backend: the robot's cycles since the state, whatever the wall clock did
    ur = safety.PolicyFreshness({**cfg, "backend": "ur"}, "wall")
    assert ur.fresh(sp, 200, 1e9) and not ur.fresh(sp, 201, 10.0) and not ur.fresh(sp, 99, 10.0)
    assert lock.due_tick(150) == 150 and lock.due_tick(199) == 150


# --- whole segments through the supervisor ------------------------------------------

def run_supervisor(sup, cell, max_s, on_step=None, waited_out=lambda sup, k: False):
    """Step until the running job replies; returns (reply, cycles)."""
    cycles = []
    for _ in range(int(max_s / DT)):
        leader, follower = cell.arms()
        if on_step is not None:
            on_step(sup, cell, leader, follower)
        cycle = sup.step(cell.t, leader, follower, wall_now=cell.t, waited_out=waited_out(sup, follower.seq))
        cycles.append((cell.t, leader, follower, cycle))
        cell.step(cycle.commands)
        if cycle.reply is not None:
            return cycle.reply, cycles
    raise AssertionError(f"no reply within {max_s} s")


def request(method, **extra):
    return {"id": "s1", "method": method, "plane": (0.0, 0.0, 19.5), "timeout_s": 60.0, "lead_mm": 20.0, **extra}


def test_speed_segment_reaches_the_surface_and_retracts():
    cfg = settings()
    cell = Cell((-0.03, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0, removal=0.25)
    sup = supervisor.Supervisor(cfg, "lockstep")
    leader, follower = cell.arms()
    assert sup.start_segment(request("speed", speed_mm_s=1.0, plane=(0.0, 0.0, 18.5)), cell.t, leader, follower) is None
    reply, cycles = run_supervisor(sup, cell, 30.0)
    assert reply["reason"] == "surface_reached" and reply["ok"]
    fig = reply["figures"]
    # The contact plane stops within eps of c*. The face sits a penetration
    # F_N / k_e beyond it, which is what removed_depth_mm (the contact plane's
    # advance since first contact) counts on top of the material removed.
    end_fn = -next(f.f[0] for t, _, f, _ in cycles if t >= fig["t_end"])
    assert end_fn == pytest.approx(1.0 / 0.25, rel=0.1)              # steady feed: F_N = feed / removal rate
    face_travel = 20.0 - cell.face_mm
    penetration_mm = end_fn / cell.k_e * 1e3
    assert fig["removed_depth_mm"] == pytest.approx(face_travel + penetration_mm, abs=0.03)
    assert 1.5 - 0.05 - penetration_mm - 0.05 < face_travel < 1.5
    assert 0 < fig["ft_max"] < 9.0 and fig["in_limit_ratio"] == 1.0
    kinds = [e.kind for _, _, _, c in cycles for e in c.events]
    assert kinds.index("segment_started") < kinds.index("contact") < kinds.index("surface_reached") < kinds.index("segment_ended")
    t_end = fig["t_end"]
    x_end = next(f.x[0] for t, _, f, _ in cycles if t >= t_end)
    assert cycles[-1][2].x[0] == pytest.approx(x_end - cfg["retract_mm"] * 1e-3, abs=3e-4)
    assert not sup.active


def test_speed_segment_too_fast_stops_on_the_force_limit():
    cfg = settings()
    cell = Cell((-0.022, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0, removal=0.05)
    sup = supervisor.Supervisor(cfg, "lockstep")
    leader, follower = cell.arms()
    sup.start_segment(request("speed", speed_mm_s=3.0, plane=(0.0, 0.0, 18.0)), cell.t, leader, follower)
    reply, cycles = run_supervisor(sup, cell, 30.0)
    assert reply["reason"] == "force_limit" and not reply["ok"]
    t_stop = next(t for t, _, _, c in cycles if any(e.kind == "force_limit" for e in c.events))
    after = [(t, f) for t, _, f, _ in cycles if t >= t_stop]
    assert after[-1][1].x[0] < after[0][1].x[0] - 4e-3              # retracted
    assert max(f.f[1] for t, f in after if t > t_stop + 0.1) < 9.0   # and the force went away


def scripted_policy(force_n, stop_after_s=None, model_lost_at=None):
    """A policy that publishes, every decimation ticks, a leader pressing with
    ``force_n`` along X (x_l_hat = x_f + the static gap) and holding Z at 0,
    taking the belt's drag; optionally it stops."""
    def on_step(sup, cell, leader, follower):
        if stop_after_s is not None and cell.t > stop_after_s:
            return
        if model_lost_at is not None and cell.t > model_lost_at:
            sup.lcfa_alive = False
            return
        if follower.seq % 50 == 0:
            gap = law.static_gap(GAINS, force_n)
            z = (follower.x[0] + gap, 0.0, follower.dx[0], 0.0, force_n, -follower.f[1])
            sup.setpoint = modes.Setpoint(follower.seq, follower.t, z, "scripted", cell.t)
    return on_step


def test_lockstep_policy_tick_waits_for_the_setpoint_of_its_policy_tick():
    """A segment that starts between policy ticks waits for the setpoint of
    the policy tick before it (not whichever has arrived), so a lockstep
    episode never depends on how fast a setpoint travelled."""
    cfg = settings()
    cell = Cell((-0.022, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0)
    sup = supervisor.Supervisor(cfg, "lockstep")
    sup.lcfa_alive = True
    leader, follower = cell.arms()
    assert not sup.needs_setpoint(51)                 # no policy job: nothing to wait for
    sup.start_segment(request("policy", plane=(0.0, 0.0, 18.0)), cell.t, leader, follower)
    assert not sup.needs_setpoint(51)                 # approaching: the policy does not drive yet
    sup.job.phase = "grind"                           # in contact, say from tick 51 on
    assert sup.freshness.due_tick(51) == 50 and sup.freshness.due_tick(100) == 100
    assert sup.needs_setpoint(51)                      # none held
    for held in (0, 10450):                           # an older policy tick's, a previous episode's
        sup.setpoint = modes.Setpoint(held, held / 1000, (0,) * 6, "m", 0.0)
        assert sup.needs_setpoint(51), held
    sup.setpoint = modes.Setpoint(50, 0.05, (0,) * 6, "m", 0.0)
    assert not any(sup.needs_setpoint(k) for k in range(50, 100))
    assert sup.needs_setpoint(100)


def lockstep_wait(sup, k):
    """The loop's lockstep rule: a policy tick whose setpoint did not come is waited out."""
    return sup.needs_setpoint(k)


def test_policy_segment_grinds_and_retracts_when_the_setpoints_stop():
    cfg = settings()
    cell = Cell((-0.022, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0, removal=0.05)
    sup = supervisor.Supervisor(cfg, "lockstep")
    sup.lcfa_alive = True
    leader, follower = cell.arms()
    sup.start_segment(request("policy", plane=(0.0, 0.0, 18.0)), cell.t, leader, follower)
    reply, cycles = run_supervisor(sup, cell, 30.0, scripted_policy(4.0, stop_after_s=3.0), lockstep_wait)
    assert reply["reason"] == "stale_policy"
    t_stale = next(t for t, _, _, c in cycles if any(e.kind == "stale_policy" for e in c.events))
    assert 3.0 < t_stale <= 3.05 + DT
    retract_t = next(t for t, _, _, c in cycles if c.mode == "retract")
    assert retract_t - t_stale < 0.1
    fns = [-f.f[0] for t, _, f, _ in cycles if 2.0 < t < 3.0]
    assert np.mean(fns) == pytest.approx(4.0, abs=0.3)               # pressed what the policy asked
    assert max(f.f[1] for _, _, f, _ in cycles) < 9.0


def test_policy_segment_retracts_when_lcfa_is_lost():
    cfg = settings()
    cell = Cell((-0.022, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0, removal=0.05)
    sup = supervisor.Supervisor(cfg, "lockstep")
    sup.lcfa_alive = True
    leader, follower = cell.arms()
    sup.start_segment(request("policy", plane=(0.0, 0.0, 18.0)), cell.t, leader, follower)
    reply, cycles = run_supervisor(sup, cell, 30.0, scripted_policy(4.0, model_lost_at=2.5), lockstep_wait)
    assert reply["reason"] == "policy_lost"
    t_lost = next(t for t, _, _, c in cycles if any(e.kind == "policy_lost" for e in c.events))
    assert next(t for t, _, _, c in cycles if c.mode == "retract") - t_lost < 0.1


def test_policy_segment_refused_or_ended_without_a_policy():
    cfg = settings()
    cell = Cell((-0.022, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0)
    sup = supervisor.Supervisor(cfg, "wall")
    leader, follower = cell.arms()
    reply = sup.start_segment(request("policy"), cell.t, leader, follower)
    assert reply["reason"] == "no_policy" and not sup.active
    sup.lcfa_alive = True                                   # alive, but never answers
    assert sup.start_segment(request("policy"), cell.t, leader, follower) is None
    reply, _ = run_supervisor(sup, cell, 30.0)
    assert reply["reason"] == "no_policy"


def test_estop_brakes_latches_and_releases():
    cfg = settings()
    cell = Cell((-0.022, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0, removal=0.25)
    sup = supervisor.Supervisor(cfg, "lockstep")
    leader, follower = cell.arms()
    sup.start_segment(request("speed", speed_mm_s=1.0), cell.t, leader, follower)

    def press_estop(sup, cell, leader, follower):
        if abs(cell.t - 1.0) < DT / 2:
            sup.estop("test")
    reply, cycles = run_supervisor(sup, cell, 10.0, press_estop)
    assert reply["reason"] == "estop"
    assert all(c.mode == "brake" for t, _, _, c in cycles if t > 1.0 + DT)
    assert abs(cycles[-1][2].dx[0]) < cfg["rest_speed_mm_s"] * 1e-3
    leader, follower = cell.arms()
    assert sup.start_segment(request("speed"), cell.t, leader, follower)["reason"] == "estop"
    assert sup.start_move({"pose": follower.pose}, cell.t, leader, follower)["reason"] == "estop"
    assert sup.step(cell.t, leader, follower, 0.0).mode == "estop"
    sup.estop(supervisor.RELEASE)
    assert sup.start_segment(request("speed"), cell.t, leader, follower) is None


def test_arms_stopped_by_the_estop_before_its_message_still_end_with_estop():
    cfg = settings()
    cell = Cell((-0.022, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0, removal=0.25)
    sup = supervisor.Supervisor(cfg, "lockstep")
    leader, follower = cell.arms()
    sup.start_segment(request("speed", speed_mm_s=1.0), cell.t, leader, follower)

    def stop_then_estop(sup, cell, leader, follower):
        if cell.t >= 1.0:
            cell.stopped = True                 # the arms stop first (simhw got the e-stop first) ...
        if abs(cell.t - 1.02) < DT / 2:
            sup.estop("button")                 # ... and the message reaches the controller 20 ms later
    reply, cycles = run_supervisor(sup, cell, 10.0, stop_then_estop)
    assert reply["reason"] == "estop"
    kinds = [e.kind for _, _, _, c in cycles for e in c.events]
    assert kinds.index("fault") < kinds.index("estop")
    # a stop that is not an e-stop stays a fault
    cell = Cell((-0.022, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0, removal=0.25)
    sup = supervisor.Supervisor(cfg, "lockstep")
    leader, follower = cell.arms()
    sup.start_segment(request("speed", speed_mm_s=1.0), cell.t, leader, follower)
    reply, _ = run_supervisor(sup, cell, 10.0, lambda sup, cell, l, f: setattr(cell, "stopped", cell.t >= 1.0))
    assert reply["reason"] == "fault"


def test_busy_and_out_of_workspace_requests_are_refused():
    cfg = settings()
    cell = Cell((-0.03, 0.0, 0.0, 0.0, 0.0, 0.0))
    sup = supervisor.Supervisor(cfg, "lockstep")
    leader, follower = cell.arms()
    with pytest.raises(supervisor.Refused):
        sup.start_move({"pose": (0.05, 0.0, 0.0, 0.0, 0.0, 0.0)}, 0.0, leader, follower)
    sup.start_move({"pose": (-0.04, 0.0, 0.0, 0.0, 0.0, 0.0)}, 0.0, leader, follower)
    with pytest.raises(supervisor.Refused):
        sup.start_segment(request("speed"), 0.0, leader, follower)
    reply, _ = run_supervisor(sup, cell, 10.0)
    assert reply == {"ok": True, "reason": "reached", "t": pytest.approx(reply["t"])}


def test_settings_the_loop_cannot_run_with_are_refused():
    from decompgrind.services.controller.settings import check_settings
    from decompgrind.shared.settings import SettingsError
    check_settings(settings())
    for field, value in (("kp", [360.0]), ("inertia_kg", [2.0, -1.0]), ("period_s", 0.0), ("ft_limit_n", math.nan)):
        with pytest.raises(SettingsError, match=field):
            check_settings(settings(**{field: value}))
    bad = settings()
    bad["limits"]["follower_workspace_min_m"] = [0.1, -0.2, -0.2]
    with pytest.raises(SettingsError, match="workspace"):
        check_settings(bad)
    for value in (-1e-4, math.inf, "fast"):
        bad = settings()
        bad["realtime"]["gil_switch_interval_s"] = value
        with pytest.raises(SettingsError, match="gil_switch_interval_s"):
            check_settings(bad)


def test_prepare_shortens_the_gil_switch_interval_for_the_loop():
    import sys
    from decompgrind.services.controller.service import prepare
    before = sys.getswitchinterval()
    try:
        # the loop in this process: prepare would otherwise fork the loop process
        single = settings(realtime={**DEFAULTS["realtime"], "loop_process": False})
        got = prepare({"controller": single})
        assert got["gil_switch_interval_s"] == pytest.approx(settings()["realtime"]["gil_switch_interval_s"])
        assert sys.getswitchinterval() == pytest.approx(got["gil_switch_interval_s"]) and got["gil_switch_interval_s"] < before
    finally:
        sys.setswitchinterval(before)


# --- the hybrid baselines' fixed duration and the policy's reference bound ----------

def test_hybrid_segment_grinds_for_its_duration_and_only_records_the_plane():
    """The paper's CSP-Hyb / Rand-Hyb grind each plane for a fixed duration:
    the plane reached is a figure (surface_reached_s), not the ending."""
    cfg = settings()
    cell = Cell((-0.0205, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0, removal=0.25)
    sup = supervisor.Supervisor(cfg, "lockstep")
    leader, follower = cell.arms()
    sup.start_segment(request("hybrid", plane=(0.0, 0.0, 19.5), duration_s=4.0), cell.t, leader, follower)
    reply, cycles = run_supervisor(sup, cell, 30.0)
    fig = reply["figures"]
    assert reply["reason"] == "duration_elapsed" and reply["ok"], reply
    assert fig["duration_s"] == pytest.approx(4.0, abs=0.01)
    assert 0 < fig["surface_reached_s"] < 4.0                        # the plane came first ...
    assert 20.0 - cell.face_mm > 0.5 + 0.2                          # ... and it ground on past it
    kinds = [e.kind for _, _, _, c in cycles for e in c.events]
    assert "surface_reached" not in kinds and "duration_elapsed" in kinds
    assert fig["contact_ratio"] > 0.5 and fig["in_limit_ratio"] == 1.0


def test_a_segment_that_never_touches_the_part_is_not_in_limit():
    cfg = settings()
    cell = Cell((-0.06, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0)
    sup = supervisor.Supervisor(cfg, "lockstep")
    leader, follower = cell.arms()
    sup.start_segment(request("speed", speed_mm_s=1.0, plane=(0.0, 0.0, 19.5), timeout_s=1.0), cell.t, leader, follower)
    reply, _ = run_supervisor(sup, cell, 30.0)
    assert reply["reason"] == "timeout"
    assert reply["figures"]["contact_samples"] == 0
    assert reply["figures"]["in_limit_ratio"] == 0.0 and reply["figures"]["contact_ratio"] == 0.0


def jumping_policy(jump_m, force_n=7.0):
    """A policy whose reference lies ``jump_m`` ahead of the follower from its
    first setpoint on (what the 20-epoch demo policy did), pressing force_n."""
    def on_step(sup, cell, leader, follower):
        if follower.seq % 50 == 0:
            z = (follower.x[0] + jump_m, 0.0, 0.0, 0.0, force_n, -follower.f[1])
            sup.setpoint = modes.Setpoint(follower.seq, follower.t, z, "jumping", cell.t)
    return on_step


def approach(bound_on: bool):
    cfg = settings()
    cfg["policy_bound"] = dict(cfg["policy_bound"], enabled=bound_on)
    cell = Cell((-0.030, 0.0, 0.0, 0.0, 0.0, 0.0), face_mm=20.0, removal=0.05)   # 10 mm from the belt
    sup = supervisor.Supervisor(cfg, "lockstep")
    sup.lcfa_alive = True
    leader, follower = cell.arms()
    sup.start_segment(request("policy", plane=(0.0, 0.0, 18.0), timeout_s=4.0), cell.t, leader, follower)
    reply, cycles = run_supervisor(sup, cell, 30.0, jumping_policy(0.022), lockstep_wait)
    grind = [(t, f, c) for t, _, f, c in cycles if c.mode == "policy"]
    speed = max(f.dx[0] for _, f, _ in grind)
    return reply, cycles, grind, speed, sup


def test_a_policy_that_jumps_22_mm_is_bounded_relative_to_the_follower():
    reply, cycles, grind, speed, sup = approach(True)
    b = DEFAULTS["policy_bound"]
    # free-space approach speed of (hybrid) with the bounded reference
    v_bound = (b["speed_max_mm_s"][0] + GAINS.kp[0] / GAINS.kd[0] * b["lead_margin_mm"][0]
               + b["force_lead_max_n"][0] / (GAINS.j[0] * GAINS.kd[0]) * 1e3) * 1e-3
    assert speed < 1.2 * v_bound, (speed, v_bound)
    assert reply["reason"] != "force_limit" and max(f.f[1] for _, f, _ in grind) < 9.0
    assert any(-f.f[0] > 1.0 for _, f, _ in grind)                   # it did reach the part and press
    assert reply["figures"]["lead_limited_cycles"] > 0 and sup.lead_limited == reply["figures"]["lead_limited_cycles"]
    kinds = [e.kind for _, _, _, c in cycles for e in c.events]
    assert 1 <= kinds.count("lead_limited") <= 5                     # counted every cycle, told once a second
    # the same policy without the bound lunges
    _, _, _, unbounded, _ = approach(False)
    assert unbounded > 2.0 * speed and unbounded > 0.05, (unbounded, speed)


def test_reference_bound_lets_the_lead_of_a_balanced_contact_through():
    cfg = settings()
    cfg["policy_bound"] = dict(cfg["policy_bound"], enabled=True)
    bound = safety.ReferenceBound(cfg, GAINS)
    fn = 7.0
    gap = law.static_gap(GAINS, fn)
    follower = modes.Arm(0.0, 0, (-0.02, 0.0), (0.003, 0.0), (-fn, 2.0), (-0.02, 0, 0, 0, 0, 0))
    z = (follower.x[0] + gap, 0.0, 0.003, 0.0, fn, -2.0)
    out = z
    for _ in range(int(2.0 / DT)):        # the lead ramps up at its rate, then holds
        out = bound.apply(z, follower, DT)
    assert out == pytest.approx(z) and not bound.limited
    bound.reset()
    first = bound.apply(z, follower, DT)  # a segment's first cycle: the lead starts at the follower
    assert first[0] - follower.x[0] == pytest.approx(DEFAULTS["policy_bound"]["lead_rate_mm_s"][0] * 1e-3 * DT)
    assert bound.limited and "lead" in bound.what


def test_reference_bound_budgets_the_lead_growth_per_policy_period():
    """The policy's reference is a 20 Hz staircase and the rate comes from
    the demonstrations' lead growth between policy ticks: a tick that steps
    the lead by rate x policy period is let through at once, a bigger step is
    cut to it, and the sustained growth stays at the rate."""
    cfg = settings()
    cfg["policy_bound"] = dict(cfg["policy_bound"], enabled=True)
    bound = safety.ReferenceBound(cfg, GAINS)
    period = cfg["decimation"]
    step_m = cfg["policy_bound"]["lead_rate_mm_s"][0] * 1e-3 * period * DT     # 1 mm at 20 mm/s, 20 Hz
    fn = 7.0                            # a contact whose cap (25 mm) never binds here
    follower = modes.Arm(0.0, 0, (-0.02, 0.0), (0.0, 0.0), (-fn, 2.0), (-0.02, 0, 0, 0, 0, 0))

    def ticks(leads_m):
        """Hold each lead for one policy period; the cycles bounded per tick."""
        bounded = []
        for lead in leads_m:
            z = (follower.x[0] + lead, 0.0, 0.0, 0.0, fn, -2.0)
            n = 0
            for _ in range(period):
                out = bound.apply(z, follower, DT)
                n += bound.limited
            bounded.append((n, out[0] - follower.x[0]))
        return bounded

    bound.reset()
    ticks([0.0])                        # a period at rest fills the budget
    steps = ticks([step_m * (i + 1) for i in range(10)])
    assert all(n == 0 for n, _ in steps)                              # the staircase at the rate passes untouched
    assert steps[-1][1] == pytest.approx(10 * step_m)
    bound.reset()
    ticks([0.0])
    (n, lead), = ticks([3 * step_m])[-1:]
    assert n == period and lead == pytest.approx(2 * step_m, rel=0.02)   # one full budget and one period's refill
    # sustained: 10 mm asked at once is reached at the rate, not sooner
    bound.reset()
    ramp = ticks([0.010] * 12)
    assert ramp[8][1] < 0.010 - 0.5 * step_m and ramp[-1][1] == pytest.approx(0.010)
