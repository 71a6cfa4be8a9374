"""ursim settings. ``cell`` is simhw's own settings section (the same
defaults, so the plant is simhw's plant); set its fields with
``--set ursim.cell.workpiece="WP-S2"`` and so on."""
import copy

from decompgrind.services.simhw.settings import DEFAULTS as _SIMHW

_ROBOT = {
    "frequency_hz": 500.0,            # e-series RTDE rate; the program runs one pass per cycle
    "controller_version": [5, 15, 0, 0],  # PolyScope 5.15: e-series (> 3), so ur_rtde runs at 500 Hz
    "stop_decel_m_s2": 10.0,          # speedStop's deceleration until a client gives one
    "safety_decel_m_s2": 2.0,         # protective / emergency stop: the tool brakes at this
    "tcp_speed_limit_m_s": 0.25,      # safety configuration: TCP speed limit (speedL is scaled to it)
    # the F/T sensor's offset at start-up, which zeroFtSensor must remove (N, N m)
    "ft_bias": [1.5, -0.8, 2.0, 0.02, -0.01, 0.0],
}

DEFAULTS = {
    # which robots this process runs, each on its own address (ur_rtde fixes the ports)
    "arms": ["leader", "follower"],
    "leader_host": "127.0.0.2",
    "follower_host": "127.0.0.3",
    # robot base -> cell world, [X, Y, Z (m), rx, ry, rz]: must be what controller.ur says
    "leader_base_to_world": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    "follower_base_to_world": [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    "leader_model": "UR3", "follower_model": "UR5",
    # a loop that wakes late runs the cycles it owes, at most this many at
    # once; beyond that the plant loses the time (as simhw's wall pacer does).
    # 1: never catch up. Owed cycles run with the last speedL, blind: on the
    # loaded 2-core host a policy segment's tool ran 5 cycles (10 ms) at
    # 29 mm/s into WP-S1 between two states the controller saw, F_N 9.7 ->
    # 18 N and F_T over the 9 N limit (docs/hardware.md); a real arm's plant
    # is never late, only the emulator's loop is
    "catch_up_cycles": 1,
    "robot": _ROBOT,
    "cell": copy.deepcopy(_SIMHW),
}


def controller_overrides(cfg: dict) -> list[str]:
    """The settings that put the controller (and lcfa) on the ur backend
    against these simulated robots: their addresses, the RTDE period, the
    20 Hz policy at 500 Hz, and the admittance mass equal to the law's J."""
    hz = float(cfg["robot"]["frequency_hz"])
    return [
        'controller.backend="ur"',
        f"controller.period_s={1.0 / hz!r}",
        f"controller.ur.frequency_hz={hz!r}",
        f'controller.ur.leader_host="{cfg["leader_host"]}"',
        f'controller.ur.follower_host="{cfg["follower_host"]}"',
        f"controller.ur.leader_base_to_world={list(map(float, cfg['leader_base_to_world']))!r}",
        f"controller.ur.follower_base_to_world={list(map(float, cfg['follower_base_to_world']))!r}",
        f"controller.decimation={round(hz / 20)}",
        f"lcfa.decimation={round(hz / 20)}",
        f"lcfa.period_s={1.0 / hz!r}",
    ]
