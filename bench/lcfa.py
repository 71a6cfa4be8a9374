"""`decompgrind bench lcfa`: one policy step of the paper-size LCFA policy on ONE CPU core.

Torch's and BLAS's thread pools are capped at one thread (``--cpu N`` also
pins the process to core N). In the same run it times the fused step the service
uses on CPU (services/lcfa/step.py: one matrix-vector product per layer),
the plain torch module stepped once per tick with its state carried (with
oneDNN, torch's default, and without), and the service's whole per-state
path (decimation, step, clipping). The paper reports 1.47 +- 3.4 ms per
inference step on an RTX 4090; the goal here is median <= 1.5 ms and
p99 <= 3 ms on one core. ``max_rate_hz`` is the fastest policy rate at
which 99 % of steps end within their period (1000 / p99 ms). ``step_cpu_ms``
is the step's CPU time (the wall time without other processes' slices, for
a shared machine; compare ``load_avg_1min``). With a GPU the
torch module's step on CUDA is timed too.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

from decompgrind.services.lcfa import settings as lcfa_settings
from decompgrind.services.lcfa.cpu import limit_threads, pin
from decompgrind.services.lcfa.model import Architecture, Checkpoint, LCFANet, Normalization, load_checkpoint
from decompgrind.services.lcfa.policy import Policy
from decompgrind.services.lcfa.step import FusedStep, TorchStep
from decompgrind.shared import realtime

GOAL_MEDIAN_MS, GOAL_P99_MS = 1.5, 3.0


def stats_ms(samples_s: list[float]) -> dict:
    ms = np.asarray(samples_s) * 1e3
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "max": float(ms.max()),
            "mean": float(ms.mean()), "n": int(ms.size)}


def time_steps(engine, zs: np.ndarray, n: int, warmup: int, cpu_times: list | None = None) -> list[float]:
    """Wall time per step; with ``cpu_times``, also the thread's CPU time per
    step (what the step costs the core, whatever else the machine runs)."""
    engine.reset()
    for k in range(warmup):
        engine.step(zs[k % len(zs)])
    out = []
    clock, cpu_clock = time.perf_counter, time.thread_time
    for k in range(n):
        z = zs[k % len(zs)]
        c0 = cpu_clock()
        t0 = clock()
        engine.step(z)
        out.append(clock() - t0)
        if cpu_times is not None:
            cpu_times.append(cpu_clock() - c0)
    return out


def random_checkpoint(hidden: int, layers: int) -> Checkpoint:
    """Paper-size weights with trained-like magnitudes and a realistic normalisation."""
    torch.manual_seed(0)
    arch = Architecture(hidden=hidden, layers=layers)
    net = LCFANet(arch).eval()
    norm = Normalization(in_mean=np.array([-0.01, 0.0, 1e-3, 0.0, -8.0, 4.0]),
                         in_std=np.array([0.006, 1e-4, 1e-3, 1e-4, 3.0, 1.5]), out_mean=np.zeros(6),
                         out_std=np.array([1e-4, 1e-5, 1e-4, 1e-5, 1.0, 0.5]),
                         zl_std=np.array([0.006, 1e-4, 1e-3, 1e-4, 3.0, 1.5]),
                         skip=np.array([1.0, 0.0, 1.0, 0.0, 0.0, 0.0]))
    return Checkpoint(path=None, model_id=f"random-{layers}x{hidden}", arch=arch, net=net, norm=norm,
                      output_lo=np.array([-0.03, -1e-3, -0.01, -1e-3, 0.0, -10.0]),
                      output_hi=np.array([0.0, 1e-3, 0.01, 1e-3, 20.0, 0.0]), settings={"decimation": 50},
                      git_commit="", recordings=[], training={})


def inputs(norm: Normalization, n: int = 512) -> np.ndarray:
    rng = np.random.default_rng(1)
    return norm.in_mean + norm.in_std * rng.normal(size=(n, 6))


def service_path(ckpt: Checkpoint, zs: np.ndarray, ticks: int) -> tuple[list[float], list[float]]:
    """Policy.push for every 1 kHz state: (times at policy ticks, times of the other states)."""
    policy = Policy(ckpt, device="cpu", decimation=50, clip_margin=0.1)
    at_tick, between = [], []
    clock = time.perf_counter
    for seq in range(ticks * 50):
        z = zs[seq % len(zs)]
        t0 = clock()
        policy.push(seq, z)
        dt = clock() - t0
        (at_tick if seq % 50 == 0 else between).append(dt)
    return at_tick[5:], between[100:]


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="decompgrind bench lcfa", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--steps", type=int, default=3000, help="timed fused steps")
    parser.add_argument("--torch-steps", type=int, default=300, help="timed torch-module steps (slow)")
    parser.add_argument("--ticks", type=int, default=200, help="policy ticks through the service path")
    parser.add_argument("--model", help="a checkpoint to time (default: random paper-size weights)")
    parser.add_argument("--hidden", type=int, default=lcfa_settings.DEFAULTS["hidden"])
    parser.add_argument("--layers", type=int, default=lcfa_settings.DEFAULTS["layers"])
    parser.add_argument("--cpu", type=int, help="pin to this core (default: one thread, wherever the scheduler "
                                                "puts it: pinned, a loaded core cannot be left)")
    parser.add_argument("--fifo", type=int, default=0, metavar="P",
                        help="time under SCHED_FIFO priority P, as the service runs with lcfa.fifo_priority")
    args = parser.parse_args(argv)

    affinity = pin([args.cpu] if args.cpu is not None else [])
    threads = limit_threads(1)
    fifo = realtime.prepare(fifo_priority=args.fifo)["fifo"] if args.fifo > 0 else False
    try:
        ckpt = load_checkpoint(args.model) if args.model else random_checkpoint(args.hidden, args.layers)
    except ValueError as exc:
        print(f"decompgrind bench lcfa: {exc}", file=sys.stderr)
        return 2
    zs = inputs(ckpt.norm)
    warm = max(20, args.steps // 10)
    fused_cpu: list[float] = []
    fused = stats_ms(time_steps(FusedStep(ckpt.net, ckpt.norm), zs, args.steps, warm, fused_cpu))
    module = TorchStep(ckpt.net, ckpt.norm, "cpu")
    torch_default = stats_ms(time_steps(module, zs, args.torch_steps, 20))
    onednn = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = False
    try:
        torch_plain = stats_ms(time_steps(module, zs, args.torch_steps, 20))
    finally:
        torch.backends.mkldnn.enabled = onednn
    at_tick, between = service_path(ckpt, zs, args.ticks)
    result = {
        "model": ckpt.model_id, "architecture": ckpt.arch.describe(), "cpu": affinity, "threads": threads,
        "fifo_priority": args.fifo if fifo else 0,
        "step_ms": fused, "step_cpu_ms": stats_ms(fused_cpu), "torch_module_step_ms": torch_default, "torch_module_no_onednn_step_ms": torch_plain,
        "speedup_vs_torch_module": torch_default["median"] / fused["median"],
        "max_rate_hz": 1000.0 / fused["p99"], "throughput_hz": 1000.0 / fused["mean"],
        "service_tick_ms": stats_ms(at_tick), "service_state_us": {k: (v * 1e3 if k != "n" else v)
                                                                   for k, v in stats_ms(between).items()},
        "goal": {"median_ms": GOAL_MEDIAN_MS, "p99_ms": GOAL_P99_MS},
        "meets_goal": fused["median"] <= GOAL_MEDIAN_MS and fused["p99"] <= GOAL_P99_MS,
        "paper_ms": {"mean": 1.47, "std": 3.4, "device": "RTX 4090"},
        "load_avg_1min": os.getloadavg()[0], "cpus_online": os.cpu_count(),
    }
    if torch.cuda.is_available():
        gpu = TorchStep(ckpt.net, ckpt.norm, "cuda")
        result["cuda_step_ms"] = stats_ms(time_steps(gpu, zs, args.steps, warm))
        result["cuda_device"] = torch.cuda.get_device_name()
    if args.json:
        print(json.dumps(result))
        return 0
    f, t, p = fused, torch_default, torch_plain
    print(f"lcfa policy step, {ckpt.arch.describe()} ({ckpt.model_id}), one core (cpu {affinity}), "
          f"load {result['load_avg_1min']:.1f}")
    print(f"  fused step:           median {f['median']:.3f} ms  p99 {f['p99']:.3f} ms  max {f['max']:.3f} ms "
          f"({f['n']} steps)")
    c = result["step_cpu_ms"]
    print(f"  fused step, CPU time: median {c['median']:.3f} ms  p99 {c['p99']:.3f} ms (time on the core, "
          f"without other processes' slices)")
    print(f"  torch module:         median {t['median']:.3f} ms  p99 {t['p99']:.3f} ms  "
          f"({result['speedup_vs_torch_module']:.1f}x slower than fused)")
    print(f"  torch module, no oneDNN: median {p['median']:.3f} ms  p99 {p['p99']:.3f} ms")
    s, b = result["service_tick_ms"], result["service_state_us"]
    print(f"  service path: tick median {s['median']:.3f} ms p99 {s['p99']:.3f} ms; "
          f"other states median {b['median']:.1f} us p99 {b['p99']:.1f} us")
    print(f"  max policy rate (99 % of steps within the period): {result['max_rate_hz']:.0f} Hz "
          f"(policy runs at 20 Hz)")
    if "cuda_step_ms" in result:
        c = result["cuda_step_ms"]
        print(f"  cuda ({result['cuda_device']}): median {c['median']:.3f} ms  p99 {c['p99']:.3f} ms")
    print(f"  goal: median <= {GOAL_MEDIAN_MS} ms, p99 <= {GOAL_P99_MS} ms: "
          f"{'met' if result['meets_goal'] else 'NOT met'} (paper: 1.47 +- 3.4 ms on an RTX 4090)")
    return 0
