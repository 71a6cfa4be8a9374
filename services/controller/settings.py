"""Controller settings (section ``[controller]``).

Per-axis values are ``[normal X, tangential Z]``. Lengths in settings are in
millimetres where the name says ``_mm``, otherwise SI (m, m/s, N, kg).
``check_settings`` refuses a section the loop cannot run with, naming the field.
"""
import math
from collections.abc import Mapping
from typing import Any

from decompgrind.shared.settings import SettingsError

DEFAULTS = {
    # Control period: 1 kHz on simhw; UR e-series RTDE runs at 500 Hz (0.002).
    "period_s": 0.001,
    # Arm backend: "simhw" (the simulated cell over Zenoh) or "ur" (ur-rtde).
    "backend": "simhw",
    # The paper's gains for (hybrid), per axis [X, Z].
    "kp": [360.0, 360.0],
    "kd": [120.0, 120.0],
    "kf": [1.0, 1.0],
    # J in (hybrid), per axis (kg). One J for both arms: then the position
    # terms cancel in u_l + u_f and force balance is exact at rest whatever
    # the two arms weigh (simhw: leader 1.5 kg, follower 2.5 kg). The static
    # position gap under a balanced load F is 2 F / (J Kp): 2.8 mm per N here.
    "inertia_kg": [2.0, 2.0],
    # Tangential force limit (the paper's 9 N): over it the segment stops.
    "ft_limit_n": 9.0,
    # A normal force over this counts as contact (segment figures, events).
    "contact_n": 0.3,
    # Segment termination (bi_error): |c_con.x - c*.x| < eps_mm for more than eps_steps steps.
    "eps_mm": 0.05,
    "eps_steps": 10,
    # Policy: lcfa answers every `decimation` follower states (50 = 20 Hz at 1 kHz).
    "decimation": 50,
    # A setpoint older than this many policy periods is stale (wall clock;
    # lockstep and the ur backend: cycles of the arms' clock since its state).
    "stale_policy_periods": 2.0,
    # No setpoint within this many policy periods of the policy phase's start: no_policy.
    "no_policy_periods": 10.0,
    # Lockstep: how long (wall) to wait for the setpoint of tick k before calling
    # it stale. Simulated time is frozen while waiting, so this only catches a
    # hung peer; liveliness loss ends the wait at once.
    "lockstep_setpoint_wait_s": 5.0,
    # A request that comes before the first arm state waits this long (wall) for it.
    "first_state_wait_s": 5.0,
    # The arms are lost when no state came for this long (wall clock) ...
    "stale_state_s": 0.1,
    # ... or, in lockstep, when the next tick did not come for this long.
    "lockstep_state_wait_s": 10.0,
    # After a stale or lost policy: hold this long (cell time), then retract.
    "policy_hold_s": 0.02,
    # After any segment ending the follower retracts along -X by this much.
    "retract_mm": 5.0,
    # Gamma_sur^-1: leading face this far before the belt at the approach pose.
    "clearance_mm": 2.0,
    # Estop: both arms brake; the reply waits until they are at rest (or this long),
    # but at least brake_min_s (cell time), in which a later e-stop message
    # still names the reason.
    "brake_timeout_s": 0.5,
    "brake_min_s": 0.05,
    "rest_speed_mm_s": 0.5,
    "move": {
        "speed_mm_s": 80.0,          # translation speed of the reference (MoveL default 250, capped below limits.dx_max_m_s)
        "accel_mm_s2": 1200.0,       # its acceleration limit (MoveL default)
        "turn_rad_s": 1.05,          # orientation turn rate (MoveJ default 60 deg/s; simhw's arms turn at most this)
        "safe_x_mm": -40.0,          # X where no workpiece in any orientation touches the belt
        "tolerance_mm": 0.2,         # position tolerance at the end of a move
        "tolerance_rad": 0.01,       # orientation tolerance
        "settle_speed_mm_s": 1.0,    # a move is done when slower than this
        "default_timeout_s": 30.0,
    },
    "speed": {
        "default_speed_mm_s": 0.4,   # Demo-Speed when a request gives none
        # Demo-Speed is a robot at a set speed: a stiff servo, not the law's soft PD
        "stiffness_n_m": 20000.0,
        "damping_ns_m": 400.0,
    },
    "hybrid": {
        "force_n": 4.0,              # default normal force reference
        "force_max_n": 8.0,          # a request's force_n is clipped to this
        "damping_ns_m": 50.0,        # virtual leader damping (the speed limit bounds the approach)
        "max_speed_mm_s": 5.0,       # virtual leader's speed limit
    },
    # How far and how fast the policy's reference may lead the follower, per
    # axis [X, Z] (safety.ReferenceBound): the lead a balanced contact
    # explains, 2 |F_f| / (J Kp) = 2.8 mm per N, plus the margin, never more
    # than the static gap at the force limit (25 mm at 9 N), growing at most
    # at the rate (a budget per policy period). Margin, rate, force lead and
    # speed are the 99.9th percentiles of the WP-T demonstrations
    # (demonstrated ticks, 20 Hz), rounded up: a policy that leads as a
    # person did is hardly bounded (docs/lcfa.md, "Reference bound").
    "policy_bound": {"enabled": True, "lead_margin_mm": [6.0, 8.0], "lead_max_mm": 25.0,
                     "lead_rate_mm_s": [20.0, 40.0], "force_lead_max_n": [1.5, 4.0],
                     "speed_max_mm_s": [25.0, 90.0]},
    "limits": {
        "u_max_n": [60.0, 60.0],              # force-dimension command per axis
        "dx_max_m_s": [0.1, 0.1],             # measured speed above this: brake
        # [X, Y, Z] of each arm's pose. The follower's base face never passes
        # the belt (X = 0); the leader may lead it by the static gap.
        "follower_workspace_min_m": [-0.3, -0.2, -0.2],
        "follower_workspace_max_m": [0.0, 0.2, 0.2],
        "leader_workspace_min_m": [-0.3, -0.2, -0.25],
        "leader_workspace_max_m": [0.08, 0.2, 0.25],
        "setpoint_f_max_n": 50.0,             # |z_l_hat force| above this: rejected
    },
    # ctl/state every n-th cycle (1 = every cycle, 1 kHz).
    "state_every": 1,
    "ur": {
        "leader_host": "192.168.1.10",        # UR3e
        "follower_host": "192.168.1.11",      # UR5e
        "frequency_hz": 500.0,
        # Admittance: the force-dimension command u drives a virtual mass
        # m dv/dt = u + f_ext - d v per axis; v goes to the robot with speedL.
        "virtual_mass_kg": [10.0, 10.0],
        "virtual_damping_ns_m": [50.0, 50.0],
        "speedl_accel_m_s2": 1.0,
        "speed_max_m_s": 0.05,
        # Orientation and width (Y) follow pose_target with this gain (1/s).
        "pose_gain": 2.0,
        "turn_max_rad_s": 0.3,
        # Robot base -> cell world, [X, Y, Z (m), rx, ry, rz] per arm.
        "leader_base_to_world": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        "follower_base_to_world": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        # TCP = workpiece frame P (follower) / handle (leader), from the flange.
        "leader_tcp": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        "follower_tcp": [0.0, 0.0, 0.1, 0.0, 0.0, 0.0],
        "follower_payload_kg": 0.5,
        "follower_payload_cog_m": [0.0, 0.0, 0.05],
        "leader_payload_kg": 0.0,
        "leader_payload_cog_m": [0.0, 0.0, 0.0],
        # +1 when getActualTCPForce reports the force the environment puts on
        # the tool (what ArmState.f means); -1 when it reports the opposite.
        "force_sign": 1.0,
        "watchdog_hz": 100.0,
        "stop_decel_m_s2": 10.0,
        "zero_ft_at_start": True,
    },
    # loop_above_zenoh: with fifo_priority P the loop thread runs at P + 1, above
    # the Zenoh threads that inherited P (they then wait for the loop, not it for them).
    # gil_switch_interval_s: every Zenoh put lets the GIL go, and getting it back
    # waits for whichever Python thread took it, up to this long (CPython's
    # default is 5 ms, five control periods); 0 keeps CPython's default.
    # write_thread: on the wall clock the simhw backend's commands leave on a
    # writer thread, so the loop never waits inside a Zenoh put
    "realtime": {"fifo_priority": 0, "cpus": [], "mlockall": False, "loop_above_zenoh": True,
                 "gil_switch_interval_s": 0.0002, "write_thread": True,
                 # the loop in a process of its own, off the GIL of the one that talks to Zenoh
                 # (loopproc.py); with the simhw backend only: the UR backend's arms (ur_rtde)
                 # live in the loop's own process, so its loop stays in the controller's
                 "loop_process": True,
                 # how the loop process and the bus process exchange states, commands and
                 # messages: "shm" (shared memory, exchange.py) or "socket" (a socket pair)
                 "loop_exchange": "shm"},
    # The arms' own state is a fault (the job ends, both arms brake, new jobs
    # are refused) while an arm reports a protective stop, a state is rejected,
    # or a pose is this far outside limits.*_workspace; it clears once the
    # arms have been healthy for clear_s (docs/reliability.md, "Arm faults").
    "arm_fault": {"state_margin_m": 0.05, "clear_s": 0.2},
}


LOOP_EXCHANGES = ("shm", "socket")


def switch_interval_ok(value: Any) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and 0 <= value <= 0.1


def check_settings(cfg: Mapping[str, Any]) -> None:
    """Refuse settings the loop cannot run with, naming the field."""
    def positive(name: str, value: Any) -> None:
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise SettingsError(f"controller.{name}: expected a positive number, got {value!r}")
    for name in ("kp", "kd", "kf", "inertia_kg"):
        value = cfg[name]
        if not (isinstance(value, list) and len(value) == 2):
            raise SettingsError(f"controller.{name}: expected [X, Z], got {value!r}")
        for v in value:
            positive(name, v)
    for name in ("period_s", "ft_limit_n", "eps_mm", "decimation", "stale_policy_periods"):
        positive(name, cfg[name])
    for arm in ("leader", "follower"):
        lo, hi = cfg["limits"][f"{arm}_workspace_min_m"], cfg["limits"][f"{arm}_workspace_max_m"]
        if len(lo) != 3 or len(hi) != 3 or any(a >= b for a, b in zip(lo, hi)):
            raise SettingsError(f"controller.limits.{arm}_workspace_*: expected [X, Y, Z] with min < max")
    if cfg["realtime"].get("loop_exchange", "shm") not in LOOP_EXCHANGES:
        raise SettingsError(f"controller.realtime.loop_exchange: expected one of {', '.join(LOOP_EXCHANGES)}, "
                            f"got {cfg['realtime']['loop_exchange']!r}")
    if not switch_interval_ok(cfg["realtime"]["gil_switch_interval_s"]):
        raise SettingsError("controller.realtime.gil_switch_interval_s: expected 0 (CPython's default) "
                            f"or seconds up to 0.1, got {cfg['realtime']['gil_switch_interval_s']!r}")
