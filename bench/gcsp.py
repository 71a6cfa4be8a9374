"""`decompgrind bench gcsp`: planning time per update (H = 2) and plan quality.

States: for each WP-E workpiece, the initial solid and the solid after the
first one and two target faces, each observed as the cell observes it
(simhw's simulated sensor, default tour, fused by the vision service's
fusion; the target sampled 0.5 mm apart, as the sequencer does). Every state
is planned ``--repeats`` times with the service's search (the full update:
the per-plan precomputation, the search, and the exact cost terms of the
chosen plan), and once with the reference search (many times more
evaluations, plus broad random CEM starts) on the same problem. Plan
quality is the fast plan's objective value over the reference's (1.0: as
good; below 1: better). When torch sees CUDA, the timing is repeated there.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np

WORKPIECES = ("WP-E1", "WP-E2", "WP-E3")


def observe(wp, cuts, seed: int) -> np.ndarray:
    """A simulated observation: simhw's sensor renders the default tour of
    the cut solid, the vision service's fusion turns it into a cloud in P."""
    from decompgrind.services.vision import fusion, settings as vision_settings
    from decompgrind.services.vision.sources import RenderSource, capture_tour
    views = capture_tour(RenderSource(wp, cuts, seed))
    cfg = fusion.FusionConfig.from_settings(vision_settings.DEFAULTS, wp.bounds())
    return fusion.fuse(views, cfg).points


def states(per_workpiece: int = 3, seed: int = 0, names: tuple[str, ...] = WORKPIECES,
           target_spacing: float = 0.5):
    """(label, observed cloud, target cloud, target planes) for the benchmark
    and the planning tests: each workpiece with its first j target faces cut."""
    from decompgrind.shared import workpiece
    out = []
    for name in names:
        wp = workpiece.load(name)
        target = wp.target_surface(target_spacing)
        for j in range(per_workpiece):
            cuts = [(row[:3], row[3]) for row in wp.target_planes[:j]]
            out.append((f"{name}/{j} faces cut", observe(wp, cuts, seed + j), target, wp.target_planes))
    return out


def _stats(samples: list[float]) -> dict:
    a = np.asarray(samples, dtype=float)
    return {"median": float(np.median(a)), "p90": float(np.percentile(a, 90)), "max": float(a.max()), "n": int(a.size)}


def run(cfg: dict, repeats: int, reference_scale: int, quick: bool,
        device: str | None = None, log=print) -> dict:
    import torch
    from decompgrind.services.gcsp import planner
    cfg = dict(cfg)
    if device:
        cfg["device"] = device
    per = 1 if quick else 3
    plan_s, ratios, exact_ratios, rows = [], [], [], []
    for label, cloud, target, _planes in states(per):
        planner.plan_update(cloud, target, cfg, seed=0)   # warm-up (kernels, allocations)
        times, costs = [], []
        for r in range(repeats):
            p = planner.plan_update(cloud, target, cfg, seed=r)
            times.append(p.plan_s)
            costs.append(p.cost)
        plan_s += times
        problem = planner.make_problem(cloud, target, cfg)
        fast = planner.plan(problem, seed=0)
        t0 = time.perf_counter()
        ref = planner.reference_plan(problem, seed=1, scale=reference_scale)
        ref_s = time.perf_counter() - t0
        ratio = fast.cost / ref.cost
        ratios.append(ratio)
        fast_exact = planner.exact_terms(cloud, target, fast.planes, cfg)["cost"]
        ref_exact = planner.exact_terms(cloud, target, ref.planes, cfg)["cost"]
        exact_ratios.append(fast_exact / ref_exact)
        row = {"state": label, "plan_s_median": float(np.median(times)), "cost": fast.cost, "reference_cost": ref.cost,
               "ratio": ratio, "exact_ratio": fast_exact / ref_exact, "evaluations": fast.evaluations,
               "reference_evaluations": ref.evaluations, "reference_s": ref_s}
        rows.append(row)
        log(f"  {label:18s} plan {row['plan_s_median']:.3f} s  cost {fast.cost:8.4f}  reference {ref.cost:8.4f} "
            f"({ref.evaluations} evals, {ref_s:.1f} s)  ratio {ratio:.4f}  exact-model ratio {row['exact_ratio']:.4f}")
    out = {
        "plan_s": _stats(plan_s),
        "cost_ratio_to_reference": {"median": float(np.median(ratios)), "max": float(np.max(ratios))},
        "exact_cost_ratio_to_reference": {"median": float(np.median(exact_ratios)), "max": float(np.max(exact_ratios))},
        "device": str(planner.pick_device(cfg["device"])),
        "torch_threads": torch.get_num_threads(),
        "horizon": int(cfg["horizon"]),
        "states": rows,
    }
    return out


def main(argv: list[str] | None = None) -> int:
    import torch
    from decompgrind.services.gcsp import settings as gcsp_settings
    parser = argparse.ArgumentParser(prog="decompgrind bench gcsp", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--repeats", type=int, default=5, help="timed plans per state")
    parser.add_argument("--reference-scale", type=int, default=8, help="how much longer the reference search is")
    parser.add_argument("--quick", action="store_true", help="one state per workpiece")
    parser.add_argument("--device", choices=("cpu", "cuda", "auto"), default=None)
    args = parser.parse_args(argv)
    cfg = dict(gcsp_settings.DEFAULTS)
    log = (lambda *_a, **_k: None) if args.json else print
    if not args.json:
        print(f"gcsp: H={cfg['horizon']}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    result = run(cfg, args.repeats, args.reference_scale, args.quick, args.device, log)
    if torch.cuda.is_available() and (args.device or "auto") != "cpu" and result["device"] != "cpu":
        result["cuda"] = {"plan_s": result["plan_s"], "name": torch.cuda.get_device_name(0)}
        cpu = run(cfg, args.repeats, args.reference_scale, True, "cpu", log)
        result["cpu"] = {"plan_s": cpu["plan_s"]}
    if args.json:
        print(json.dumps(result))
    else:
        p = result["plan_s"]
        print(f"plan_s ({result['device']}): median {p['median']:.3f} s, p90 {p['p90']:.3f} s, max {p['max']:.3f} s "
              f"over {p['n']} plans (goal: median <= 0.5 s)")
        c = result["cost_ratio_to_reference"]
        print(f"cost / reference cost: median {c['median']:.4f}, max {c['max']:.4f} (goal: <= 1.02)")
        e = result["exact_cost_ratio_to_reference"]
        print(f"same, costs recomputed with the exact cutting model (shared/shape.py): median {e['median']:.4f}, "
              f"max {e['max']:.4f}")
        if "cuda" in result:
            print(f"CUDA ({result['cuda']['name']}): median {p['median']:.3f} s; CPU median "
                  f"{result['cpu']['plan_s']['median']:.3f} s")
    return 0
