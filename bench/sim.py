"""`decompgrind bench sim [--json]`: the simulated cell's costs.

- step_us (wall clock) and step_cpu_us (thread CPU time, without the
  preemptions of a shared machine): compute of one 1 kHz ``Cell.step`` including material removal, in
  two grinding scenarios (WP-S1 fed at Demo-Speed-1's 3.8 mm/s for 4.5 s:
  many bins crossed; WP-E1's top face at 0.5 mm/s for 15 s: big bins
  cleared), timed around the step alone. Goal p99 <= 100 us.
- profile_ms: one area-profile recomputation (a new tool orientation) on
  WP-E1, the biggest shipped solid.
- lockstep_realtime_factor: simulated seconds per wall second over Zenoh with
  a controller in the loop: router + simhw + the real controller service as
  separate processes, clock lockstep, one ``ctl/segment`` (method speed,
  3.8 mm/s, WP-S1, whole height). Goal >= 2. Also measured with the
  scripted player (services/simhw/player.py) as the controller:
  lockstep_player_realtime_factor.
- inprocess_realtime_factor: the same cell on the in-process engine
  (services/engine: simhw, the controller and lcfa bound by direct calls in
  one process), one policy segment on WP-S1 with the paper's 4 x 512 LSTM
  (``constant_force_policy``: every policy tick costs a trained policy's
  step). Goal >= 10. Beside it, in the same run: the speed segment above
  in-process (inprocess_speed_realtime_factor), the policy segment over
  Zenoh (lockstep_policy_realtime_factor), and inprocess_cpu_realtime_factor
  (simulated seconds per CPU second of the engine's process: what one free
  core gives on a loaded machine); inprocess.policy_2x64: the same policy
  segment with a 2 x 64 LSTM (the cell's cost without the paper-size step).
  Every segment over Zenoh also gives cpu_s (the CPU its processes, router,
  simhw, controller, lcfa and this client, spent on it, from /proc) and
  cpu_realtime_factor, so that the in-process / bus ratio is also given per
  CPU second (inprocess_vs_lockstep_{policy,speed}_cpu): on a loaded machine
  the wall-clock factors are the neighbours' as much as ours.
  load_average: os.getloadavg() before and after.
- observation_s: compute of one observation, the default tour of captures
  (ray casting, noise, frames) on WP-E1 with two cuts. Goal <= 1 s.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from decompgrind.services.simhw.cell import Cell, Command
from decompgrind.services.simhw.player import approach_commands
from decompgrind.services.simhw.sensor import default_viewpoints
from decompgrind.services.simhw.settings import DEFAULTS
from decompgrind.shared import geometry, realtime
from decompgrind.shared import workpiece as workpieces

HOLD = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def step_times(workpiece: str, speed_mm_s: float, steps: int, seed: int = 0) -> tuple[list[float], list[float], dict]:
    """Wall-clock and thread-CPU microseconds of each step (CPU time leaves
    out the preemptions of a shared machine)."""
    cfg = copy.deepcopy(DEFAULTS)
    cell = Cell(cfg, workpieces.load(workpiece), seed)
    x = -(cell.solid.s + 0.2) * 1e-3
    cell.follower.x0 = cell.leader.x0 = x
    a = cfg["arms"]
    x_ref = x
    times, cpu = [], []
    clock, cpu_clock = time.perf_counter_ns, time.thread_time_ns
    for _ in range(steps):
        lead, fol, _op = cell.states
        x_ref += speed_mm_s * 1e-6
        cl, cf = approach_commands(lead, fol, x_ref, speed_mm_s * 1e-3, a["follower_mass_kg"],
                                   a["leader_mass_kg"], a["damping_ns_m"])
        c_l, c_f = Command(cl["u"][0], cl["u"][1], HOLD), Command(cf["u"][0], cf["u"][1], HOLD)
        c0, t0 = cpu_clock(), clock()
        cell.step(c_l, c_f)
        t1, c1 = clock(), cpu_clock()
        times.append((t1 - t0) * 1e-3)
        cpu.append((c1 - c0) * 1e-3)
    return times, cpu, {"removed_mm3": cell.solid.swept_volume, "fn_last": cell.fn}


def profile_ms(repeats: int = 3) -> float:
    cell_solid = Cell(copy.deepcopy(DEFAULTS), workpieces.load("WP-E1"), 0).solid
    out = []
    for i in range(repeats):
        n = geometry.normal(0.1 * (i + 1), 0.2)
        t0 = time.perf_counter()
        cell_solid.set_normal(n)
        out.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(out))


def observation_seconds(repeats: int = 3) -> tuple[float, int]:
    cfg = copy.deepcopy(DEFAULTS)
    cell = Cell(cfg, workpieces.load("WP-E1"), 0)
    cell.solid.cuts = [(tuple(geometry.normal(0.0, math.radians(20))), 12.0), ((1.0, 0.0, 0.0), 18.0)]
    views = default_viewpoints(cfg["sensor"]["views"])
    best, points = math.inf, 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        points = 0
        for i, pose in enumerate(views):
            cell.follower.place(pose)
            points += len(cell.capture(i)["points"])
        best = min(best, time.perf_counter() - t0)
    return best, points


SEGMENT = {"id": "bench", "plane": [0.0, 0.0, 0.5], "lead_mm": 20.0, "timeout_s": 60.0}
SPEED_SEGMENT = {**SEGMENT, "method": "speed", "speed_mm_s": 3.8}
POLICY_SEGMENT = {**SEGMENT, "method": "policy"}


def constant_force_policy(path: str, hidden: int = 512, layers: int = 4, seed: int = 0) -> str:
    """A checkpoint with the paper's 4 x 512 LSTM whose head is zeroed: the
    leader estimate is the follower's motion along the normal, ahead of it by
    the gap that presses with 6 N, with a constant hand force, its Z held where the cell starts
    (as a hand holds against the belt's drag; copying the follower's Z puts
    nothing against it and the segment never ends, tests/test_lcfa_eval.py),
    so that a policy segment on WP-S1 grinds to its plane while every policy
    tick costs the full LSTM step of a trained policy of that size (the
    figure is the cell's cost, not a policy's skill)."""
    import torch
    from decompgrind.services.lcfa import model
    torch.manual_seed(seed)
    net = model.LCFANet(model.Architecture(hidden=hidden, layers=layers))
    with torch.no_grad():
        net.head.weight.zero_()
        net.head.bias.zero_()
    from decompgrind.services.controller import law
    from decompgrind.services.controller.settings import DEFAULTS as CTL
    # z_l = (x_f + the static gap that presses with 6 N, Z 0, dx_f, 0, 6 N, -F_T): what
    # tests/test_lcfa_eval.py's good policy is, with the paper's LSTM behind it
    gap = law.static_gap(law.Gains.from_settings(CTL), 6.0)
    norm = model.Normalization(in_mean=np.array([-0.01, 0, 1e-3, 0, -8, 4]),
                               in_std=np.array([0.01, 1e-3, 1e-3, 1e-3, 2, 1]),
                               out_mean=np.array([gap, 0, 0, 0, 6.0, 0.0]), out_std=np.ones(6), zl_std=np.ones(6),
                               skip=np.array([1.0, 0.0, 1.0, 0.0, 0.0, -1.0]))
    model.save_checkpoint(path, net, norm, np.full(6, -100.0), np.full(6, 100.0), {"decimation": 50}, [])
    return path


def _segment_figures(sim_s: float, wall_s: float, cpu_s: float | None, ticks: int, reply: dict) -> dict:
    out = {"realtime_factor": sim_s / wall_s, "sim_s": sim_s, "wall_s": wall_s, "ticks": ticks,
           "reason": reply.get("reason")}
    if cpu_s is not None:
        # simulated seconds per CPU second of the one process: what one free core gives
        out.update(cpu_s=cpu_s, cpu_realtime_factor=sim_s / cpu_s)
    return out


def lockstep_with_controller(request: dict = SPEED_SEGMENT, model: str | None = None) -> dict:
    from decompgrind.bench.recorder import cpu_seconds
    from decompgrind.services.launcher.procset import ProcessSet
    from decompgrind.shared import keys
    from decompgrind.shared.runtime import query
    services = ["simhw", "controller"] + (["lcfa"] if model else [])
    overrides = [f'lcfa.model="{model}"'] if model else []
    cell = ProcessSet(services, clock="lockstep", overrides=overrides)
    cell.start(timeout=300.0)        # lcfa loads torch: minutes on a loaded machine
    try:
        with cell.session() as s:
            k = lambda rel: keys.key(cell.cell, rel)
            query(s, k("hw/reset"), {"workpiece": "WP-S1", "seed": 0}, 30.0)
            before = query(s, k("simhw/status"), {}, 10.0)
            pids = {name: cell.pid(name) for name in cell.services}
            cpu0 = {name: cpu_seconds(pid) for name, pid in pids.items() if pid is not None}
            t0, c0 = time.perf_counter(), time.process_time()
            reply = query(s, k("ctl/segment"), request, 600.0)
            wall, client = time.perf_counter() - t0, time.process_time() - c0
            cpu = {name: cpu_seconds(pids[name]) - c for name, c in cpu0.items()}
            after = query(s, k("simhw/status"), {}, 10.0)
    finally:
        cell.stop()
    # the CPU the cell's processes (router, simhw, controller, lcfa) and this client spent on the segment
    out = _segment_figures(after["sim_time_s"] - before["sim_time_s"], wall, sum(cpu.values()) + client,
                           after["tick"] - before["tick"], reply)
    out["cpu_s_by_process"] = {**cpu, "client": client}
    return out


def inprocess_segment(request: dict = SPEED_SEGMENT, model: str | None = None) -> dict:
    """The same segment on the in-process engine (services/engine), one process."""
    from decompgrind.services.engine.engine import Engine
    services = ["simhw", "controller"] + (["lcfa"] if model else [])
    engine = Engine([f'lcfa.model="{model}"'] if model else [], services=services)
    try:
        engine.query("hw/reset", {"workpiece": "WP-S1", "seed": 0})
        cell = engine.sim.cell
        t_before, k_before = cell.t, cell.k
        t0, c0 = time.perf_counter(), time.process_time()
        reply = engine.query("ctl/segment", request)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        return _segment_figures(cell.t - t_before, wall, cpu, cell.k - k_before, reply)
    finally:
        engine.close()


def median_of(repeats: int, run, *args) -> dict:
    """The run with the median wall-clock factor of ``repeats`` runs, with
    every run's factors beside it (a short segment on a shared VM varies)."""
    runs = sorted((run(*args) for _ in range(max(1, repeats))), key=lambda r: r["realtime_factor"])
    out = dict(runs[len(runs) // 2])
    out["runs_realtime_factor"] = [r["realtime_factor"] for r in runs]
    out["runs_cpu_realtime_factor"] = sorted(r.get("cpu_realtime_factor", math.nan) for r in runs)
    if any(r["reason"] != runs[0]["reason"] or r["ticks"] != runs[0]["ticks"] for r in runs):
        raise RuntimeError("the same segment ended differently between runs: " + str([(r["reason"], r["ticks"]) for r in runs]))
    return out


def lockstep_with_player(ticks: int) -> dict:
    from decompgrind.services.launcher.procset import ProcessSet
    with ProcessSet(["simhw"], clock="lockstep") as cell:
        out = subprocess.run([sys.executable, "-m", "decompgrind.services.simhw.player", "--connect", cell.endpoint,
                              "--ticks", str(ticks)], capture_output=True, text=True, timeout=600)
    if out.returncode != 0:
        raise RuntimeError(f"player failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="decompgrind bench sim", description=__doc__.split("\n\n")[0])
    parser.add_argument("--scale", type=float, default=1.0, help="scale the step scenarios' length")
    parser.add_argument("--ticks", type=int, default=5000, help="lockstep ticks with the player")
    parser.add_argument("--no-bus", action="store_true", help="skip the lockstep runs over Zenoh")
    parser.add_argument("--repeats", type=int, default=5, help="in-process segments per figure (the median is kept)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)

    realtime.freeze_gc()        # as the service runs its loop
    # (workpiece, feed mm/s, steps): each stays in contact with material to the end
    scenarios = {"WP-S1@3.8mm/s": ("WP-S1", 3.8, 4500), "WP-E1@0.5mm/s": ("WP-E1", 0.5, 15000)}
    all_times, all_cpu, per = [], [], {}
    for label, (wp, speed, steps) in scenarios.items():
        times, cpu, info = step_times(wp, speed, max(100, int(steps * args.scale)))
        per[label] = {**realtime.percentiles(times), "cpu_p99": realtime.percentiles(cpu)["p99"], **info}
        all_times += times
        all_cpu += cpu
    import gc
    gc.enable()
    result = {"step_us": realtime.percentiles(all_times), "step_cpu_us": realtime.percentiles(all_cpu),
              "step_us_by_scenario": per,
              "profile_ms": profile_ms()}
    obs, points = observation_seconds()
    result.update({"observation_s": obs, "observation_points": points,
                   "observation_views": DEFAULTS["sensor"]["views"]})
    result["load_average"] = list(os.getloadavg())
    with tempfile.TemporaryDirectory() as tmp:
        policy = constant_force_policy(f"{tmp}/lcfa-4x512-constant-force.pt")
        # side by side in one run: each segment on the in-process engine, then over Zenoh
        small = constant_force_policy(f"{tmp}/lcfa-2x64-constant-force.pt", hidden=64, layers=2)
        local = {"policy": median_of(args.repeats, inprocess_segment, POLICY_SEGMENT, policy),
                 "speed": median_of(args.repeats, inprocess_segment, SPEED_SEGMENT),
                 "policy_2x64": median_of(args.repeats, inprocess_segment, POLICY_SEGMENT, small)}
        result.update({"inprocess_realtime_factor": local["policy"]["realtime_factor"],
                       "inprocess_cpu_realtime_factor": local["policy"]["cpu_realtime_factor"],
                       "inprocess_speed_realtime_factor": local["speed"]["realtime_factor"],
                       "inprocess_speed_cpu_realtime_factor": local["speed"]["cpu_realtime_factor"],
                       "inprocess": local})
        if not args.no_bus:
            try:
                ctl = lockstep_with_controller()
                result.update({"lockstep_realtime_factor": ctl["realtime_factor"], "lockstep_loop": "controller",
                               "lockstep_cpu_realtime_factor": ctl["cpu_realtime_factor"],
                               "lockstep_controller": ctl,
                               "inprocess_vs_lockstep_speed": local["speed"]["realtime_factor"] / ctl["realtime_factor"],
                               "inprocess_vs_lockstep_speed_cpu": local["speed"]["cpu_realtime_factor"]
                               / ctl["cpu_realtime_factor"]})
            except Exception as exc:   # report what failed; the player figure still comes
                result.update({"lockstep_realtime_factor": None, "lockstep_controller_error": repr(exc)})
            try:
                pol = lockstep_with_controller(POLICY_SEGMENT, policy)
                result.update({"lockstep_policy_realtime_factor": pol["realtime_factor"], "lockstep_policy": pol,
                               "lockstep_policy_cpu_realtime_factor": pol["cpu_realtime_factor"],
                               "inprocess_vs_lockstep_policy": local["policy"]["realtime_factor"]
                               / pol["realtime_factor"],
                               "inprocess_vs_lockstep_policy_cpu": local["policy"]["cpu_realtime_factor"]
                               / pol["cpu_realtime_factor"]})
            except Exception as exc:
                result.update({"lockstep_policy_realtime_factor": None, "lockstep_policy_error": repr(exc)})
            player = lockstep_with_player(args.ticks)
            result["lockstep_player_realtime_factor"] = player["realtime_factor"]
            if result.get("lockstep_realtime_factor") is None:
                result.update({"lockstep_realtime_factor": player["realtime_factor"], "lockstep_loop": "player"})
    result["load_average_after"] = list(os.getloadavg())
    if args.json:
        print(json.dumps(result))
    else:
        s = result["step_us"]
        c = result["step_cpu_us"]
        print(f"step compute: p50 {s['p50']:.1f} us  p99 {s['p99']:.1f} us  max {s['max']:.1f} us (goal p99 <= 100)")
        print(f"  thread CPU time: p50 {c['p50']:.1f} us  p99 {c['p99']:.1f} us  max {c['max']:.1f} us")
        for label, v in per.items():
            print(f"  {label}: p50 {v['p50']:.1f}  p99 {v['p99']:.1f}  max {v['max']:.1f} us (CPU p99 {v['cpu_p99']:.1f}),"
                  f" removed {v['removed_mm3']:.0f} mm^3")
        print(f"area profile (WP-E1, new orientation): {result['profile_ms']:.1f} ms")
        print(f"observation ({result['observation_views']} views, {points} points): {obs:.3f} s (goal <= 1 s)")
        print(f"load average {result['load_average']} (after: {result['load_average_after']})")
        for name, v in result["inprocess"].items():
            print(f"in-process engine, {name} segment: {v['realtime_factor']:.2f}x real time "
                  f"({v['sim_s']:.2f} s simulated in {v['wall_s']:.2f} s wall, {v['cpu_s']:.2f} s CPU: "
                  f"{v['cpu_realtime_factor']:.2f}x per CPU second; {v['reason']})"
                  + (" (goal >= 10)" if name == "policy" else ""))
        if not args.no_bus and result.get("lockstep_policy"):
            v = result["lockstep_policy"]
            print(f"lockstep over Zenoh, policy segment: {v['realtime_factor']:.2f}x real time "
                  f"({v['sim_s']:.2f} s in {v['wall_s']:.2f} s wall, {v['cpu_s']:.2f} s CPU of its processes: "
                  f"{v['cpu_realtime_factor']:.2f}x per CPU second; {v['reason']}); in-process / bus "
                  f"{result['inprocess_vs_lockstep_policy']:.1f}x wall, "
                  f"{result['inprocess_vs_lockstep_policy_cpu']:.1f}x per CPU second")
        if not args.no_bus:
            print(f"lockstep over Zenoh, {result.get('lockstep_loop')} in the loop: "
                  f"{result['lockstep_realtime_factor']:.2f}x real time (goal >= 2)")
            if "lockstep_controller" in result:
                c = result["lockstep_controller"]
                print(f"  controller segment: {c['sim_s']:.2f} s simulated in {c['wall_s']:.2f} s wall, "
                      f"{c['cpu_s']:.2f} s CPU of its processes ({c['cpu_realtime_factor']:.2f}x per CPU second; "
                      f"{c['reason']})")
            elif "lockstep_controller_error" in result:
                print(f"  controller run failed: {result['lockstep_controller_error']}")
            print(f"  scripted player: {result['lockstep_player_realtime_factor']:.2f}x real time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
