"""`decompgrind bench gcsp`: planning time per update (H = 2) and plan quality.

States: for each WP-E workpiece, the initial solid and the solid after the
first one and two target faces, each observed as the cell observes it
(simhw's simulated sensor, default tour, fused by the vision service's
fusion; the target sampled 0.5 mm apart, as the sequencer does). Every state
is planned ``--repeats`` times with the service's search (the full update:
the per-plan precomputation, the search, and the exact cost terms of the
chosen plan; the target's own precomputation is cached, as in an episode,
and the first plan of a new target is reported apart), and once with the
reference search (about 40 times the evaluations, plus broad random CEM
starts) on the same problem. Plan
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


def run(cfg: dict, repeats: int, reference_scale: int, quick: bool, device: str | None = None, log=print,
        with_reference: bool = True, compare: bool = False) -> dict:
    import os
    import torch
    from decompgrind.services.gcsp import planner
    cfg = dict(cfg)
    if device:
        cfg["device"] = device
    per = 1 if quick else 3
    load_before = os.getloadavg()[0]
    plan_s, cpu_s, cold_s, ratios, exact_ratios, cem_ratios, rows = [], [], [], [], [], [], []
    for label, cloud, target, planes in states(per):
        planner.clear_target_cache()
        t0 = time.perf_counter()
        planner.plan_update(cloud, target, cfg, seed=0, target_planes=planes)   # cold: a new target
        cold_s.append(time.perf_counter() - t0)
        times, cpus = [], []
        for r in range(repeats):
            c0 = time.process_time()
            p = planner.plan_update(cloud, target, cfg, seed=r, target_planes=planes)
            cpus.append(time.process_time() - c0)
            times.append(p.plan_s)
        plan_s += times
        cpu_s += cpus
        row = {"state": label, "plan_s_median": float(np.median(times)), "cpu_s_median": float(np.median(cpus)),
               "cost": p.cost, "evaluations": p.evaluations}
        if with_reference:
            problem = planner.make_problem(cloud, target, cfg, planes)
            fast = planner.plan(problem, seed=0)
            t0 = time.perf_counter()
            ref = planner.reference_plan(problem, seed=1, scale=reference_scale)
            ref_s = time.perf_counter() - t0
            fast_exact = planner.exact_terms(cloud, target, fast.planes, cfg)["cost"]
            ref_exact = planner.exact_terms(cloud, target, ref.planes, cfg)["cost"]
            ratios.append(fast.cost / ref.cost)
            exact_ratios.append(fast_exact / ref_exact)
            row.update(cost=fast.cost, reference_cost=ref.cost, ratio=ratios[-1], exact_ratio=exact_ratios[-1],
                       evaluations=fast.evaluations, reference_evaluations=ref.evaluations, reference_s=ref_s)
            if compare:   # plain CEM from random starts with the same budget of evaluations
                problem.evaluations = 0
                iterations = max(1, (fast.evaluations // 2 - 1) // int(cfg["refine_population"]))
                cem = planner.cem_plan(problem, seed=0, starts=2, population=int(cfg["refine_population"]),
                                       iterations=iterations)
                cem_ratios.append(cem.cost / ref.cost)
                row.update(cem_ratio=cem_ratios[-1], cem_evaluations=cem.evaluations)
        rows.append(row)
        text = f"  {label:18s} plan {row['plan_s_median']:.3f} s (CPU {row['cpu_s_median']:.3f} s)"
        if with_reference:
            text += (f"  cost {row['cost']:.4f}  reference {row['reference_cost']:.4f} "
                     f"({row['reference_evaluations']} vs {row['evaluations']} evaluations, {ref_s:.0f} s)  "
                     f"ratio {row['ratio']:.4f}  exact-model ratio {row['exact_ratio']:.4f}")
        if compare and with_reference:
            text += f"  plain CEM ({row['cem_evaluations']} evaluations) ratio {row['cem_ratio']:.4f}"
        log(text)
    out = {
        "plan_s": _stats(plan_s),
        "plan_cpu_s": _stats(cpu_s),
        "cold_plan_s": _stats(cold_s),
        "device": str(planner.pick_device(cfg["device"])),
        "torch_threads": int(cfg["threads"]) or torch.get_num_threads(),
        "horizon": int(cfg["horizon"]),
        "load_average": [load_before, os.getloadavg()[0]],
        "states": rows,
    }
    if with_reference:
        out["cost_ratio_to_reference"] = {"median": float(np.median(ratios)), "max": float(np.max(ratios))}
        out["exact_cost_ratio_to_reference"] = {"median": float(np.median(exact_ratios)),
                                                "max": float(np.max(exact_ratios))}
    if cem_ratios:
        out["cem_cost_ratio_to_reference"] = {"median": float(np.median(cem_ratios)), "max": float(np.max(cem_ratios))}
    return out


def main(argv: list[str] | None = None) -> int:
    import torch
    from decompgrind.services.gcsp import settings as gcsp_settings
    parser = argparse.ArgumentParser(prog="decompgrind bench gcsp", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--repeats", type=int, default=5, help="timed plans per state")
    parser.add_argument("--reference-scale", type=int, default=4,
                        help="reference search: this many times the directions and populations (about 40x the evaluations at 4)")
    parser.add_argument("--quick", action="store_true", help="one state per workpiece")
    parser.add_argument("--compare", action="store_true", help="also plain CEM with the same number of evaluations")
    parser.add_argument("--device", choices=("cpu", "cuda", "auto"), default=None)
    args = parser.parse_args(argv)
    cfg = dict(gcsp_settings.DEFAULTS)
    log = (lambda *_a, **_k: None) if args.json else print
    if not args.json:
        print(f"gcsp: H={cfg['horizon']}, torch {torch.__version__}")
    result = run(cfg, args.repeats, args.reference_scale, args.quick, args.device, log, compare=args.compare)
    if torch.cuda.is_available() and result["device"] != "cpu":
        # the run above was on CUDA: time the CPU too, for the comparison
        cpu = run(cfg, args.repeats, args.reference_scale, args.quick, "cpu", log, with_reference=False)
        result["cuda"] = {"plan_s": result["plan_s"], "name": torch.cuda.get_device_name(0)}
        result["cpu"] = {"plan_s": cpu["plan_s"], "plan_cpu_s": cpu["plan_cpu_s"]}
    if args.json:
        print(json.dumps(result))
    else:
        p, c, k = result["plan_s"], result["plan_cpu_s"], result["cold_plan_s"]
        print(f"plan_s ({result['device']}, {result['torch_threads']} thread(s)): median {p['median']:.3f} s, "
              f"p90 {p['p90']:.3f} s, max {p['max']:.3f} s over {p['n']} updates (goal: median <= 0.5 s); "
              f"CPU median {c['median']:.3f} s; first plan of a new target median {k['median']:.3f} s; "
              f"load average {result['load_average'][0]:.1f} -> {result['load_average'][1]:.1f}")
        r = result["cost_ratio_to_reference"]
        print(f"cost / reference cost: median {r['median']:.4f}, max {r['max']:.4f} (goal: <= 1.02)")
        e = result["exact_cost_ratio_to_reference"]
        print(f"the same two plans' costs with the exact cutting model (shared/shape.py): median {e['median']:.4f}, "
              f"max {e['max']:.4f}")
        if "cem_cost_ratio_to_reference" in result:
            m = result["cem_cost_ratio_to_reference"]
            print(f"plain CEM, same evaluations: median {m['median']:.4f}, max {m['max']:.4f}")
        if "cuda" in result:
            print(f"CUDA ({result['cuda']['name']}): median {p['median']:.3f} s; CPU median "
                  f"{result['cpu']['plan_s']['median']:.3f} s")
    return 0
