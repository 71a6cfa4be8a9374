"""`decompgrind eval`: a policy judged in closed loop, as LeRobot's eval.

    decompgrind eval --model models/lcfa.pt [--workpieces WP-S1,...] [--seeds 0,1] [--store] [--json]

Each part is ground once per seed on its target plane (RQ2's single
protocol: no observation, no planner) by the policy served by the lcfa
process in the lockstep simulated cell, over the full process set. Per part:
the end reason, the contact ratio (share of the grinding time with F_N
above the controller's contact threshold), mean and max F_T and F_N, the
F_T tracking error against the demonstrations' mean F_T, in-limit and the
duration. A run passes when it reaches the plane, is in contact for most of
its grinding time and never comes over the force limit; the policy passes
when every run does.

The cell is an argument (``engine``): anything with ``run(workpiece, method,
seed, protocol, options, model, forces)`` returning the sequencer's result,
entered per model; by default the lockstep process set over Zenoh
(sequencer.runner.Cell), and an in-process engine (docs/architecture.md)
can be passed instead.
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import sys
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Callable

import numpy as np

WP_S = ("WP-S1", "WP-S2", "WP-S3", "WP-S4", "WP-S5")
CONTACT_N = 0.3            # the controller's contact_n
CONTACT_MIN = 0.5          # a run in contact for less than half its grinding time has not ground
FT_LIMIT_N = 9.0           # the paper's force limit (the controller's ft_limit_n)
PAPER_FT_N = 4.0           # the paper's target F_T, when the demonstrations are not at hand
# a part's segment ends after this much grinding (cell time): twice the
# paper's slowest Proposed part (WP-S5, 27.8 s)
TIMEOUT_S = 60.0

Engine = Callable[[Path], AbstractContextManager]


def lockstep_cell(model: Path, **kw) -> AbstractContextManager:
    """The default engine: the lockstep process set serving ``model``."""
    from decompgrind.services.engine.engine import open_cell
    return open_cell(kw.pop("engine", "bus"), model, **kw)


def demonstration_forces(recordings: list[dict]) -> dict | None:
    """Mean F_T and F_N over the contact ticks of the demonstrations a policy
    was trained on (None when the files are gone)."""
    from .dataset import DatasetError, read_recording
    ft, fn, n = 0.0, 0.0, 0
    per_workpiece: dict[str, list[float]] = {}
    fn_per_workpiece: dict[str, list[float]] = {}
    for rec in recordings:
        try:
            episodes = read_recording(rec["path"], demonstrated_only=True).episodes
        except DatasetError:
            return None
        for ep in episodes:
            z = ep.follower_z
            if ep.demonstrated is not None:
                z = z[np.isin(ep.follower_seq, np.fromiter(ep.demonstrated, dtype=np.int64))]
            contact = -z[:, 4] > CONTACT_N
            if contact.any():
                ft += float(np.abs(z[contact, 5]).sum())
                fn += float(-z[contact, 4].sum())
                n += int(contact.sum())
                per_workpiece.setdefault(ep.workpiece, []).append(float(np.abs(z[contact, 5]).mean()))
                fn_per_workpiece.setdefault(ep.workpiece, []).append(float(-z[contact, 4].mean()))
    if not n:
        return None
    return {"ft_mean": ft / n, "fn_mean": fn / n, "contact_s": n / 1000.0,
            "ft_mean_per_workpiece": {w: float(np.mean(v)) for w, v in sorted(per_workpiece.items())},
            "fn_mean_per_workpiece": {w: float(np.mean(v)) for w, v in sorted(fn_per_workpiece.items())}}


def part_row(res: dict, ft_target: float, ft_limit: float = FT_LIMIT_N) -> dict:
    """One run's figures and verdict."""
    seg = (res.get("segments") or [{}])[0]
    f = seg.get("figures") or {}
    samples = int(f.get("samples", 0))
    contact = int(f.get("contact_samples", 0))
    ratio = contact / samples if samples else 0.0
    reason = seg.get("reason") or res.get("end") or "none"
    ft_rms = math.nan
    forces = res.get("forces")
    if forces is not None and len(forces):
        tr = np.asarray(forces, dtype=float)
        inside = (tr[:, 0] >= f.get("t_start", 0.0)) & (tr[:, 0] <= f.get("t_end", 0.0)) & (tr[:, 1] > CONTACT_N)
        if inside.any():
            ft_rms = float(np.sqrt(np.mean((np.abs(tr[inside, 2]) - ft_target) ** 2)))
    over = reason == "force_limit" or float(f.get("ft_max", 0.0)) >= ft_limit
    problems = []
    if reason != "surface_reached":
        problems.append(f"ended {reason}")
    if ratio < CONTACT_MIN:
        problems.append(f"in contact {100 * ratio:.0f} % of the time")
    if over:
        problems.append(f"F_T max {float(f.get('ft_max', 0.0)):.1f} N")
    return {"workpiece": res.get("workpiece"), "seed": res.get("seed"), "end": reason,
            "contact_ratio": ratio, "ft_mean": float(f.get("ft_mean", 0.0)), "ft_max": float(f.get("ft_max", 0.0)),
            "fn_mean": float(f.get("fn_mean", 0.0)), "fn_max": _fn_max(res, f),
            "ft_error": float(f.get("ft_mean", 0.0)) - ft_target if contact else math.nan, "ft_rms_error": ft_rms,
            "in_limit": float(f.get("in_limit_ratio", 0.0)) if contact else 0.0,
            "duration_s": float(f.get("duration_s", 0.0)), "surface_reached_s": f.get("surface_reached_s"),
            "lead_limited_cycles": int(f.get("lead_limited_cycles", 0)),
            "passed": not problems, "problems": problems}


def _fn_max(res: dict, f: dict) -> float:
    forces = res.get("forces")
    if forces is None or not len(forces):
        return math.nan
    tr = np.asarray(forces, dtype=float)
    inside = (tr[:, 0] >= f.get("t_start", 0.0)) & (tr[:, 0] <= f.get("t_end", 0.0))
    return float(tr[inside, 1].max()) if inside.any() else 0.0


def adaptation(rows: list[dict], ft_target: float) -> dict:
    """The paper's RQ2 claim on WP-S1..S5: F_T held near the demonstrations'
    on every part (within 1 N), and F_N lower on the larger, denser parts
    (WP-S2..S5, where the same F_N gives more F_T) than on WP-S1."""
    by = {}
    for r in rows:
        by.setdefault(r["workpiece"], []).append(r)
    mean = lambda wp, k: float(np.mean([r[k] for r in by[wp]]))
    parts = [w for w in WP_S if w in by]
    within = {w: abs(mean(w, "ft_mean") - ft_target) <= 1.0 for w in parts}
    lower = {w: mean(w, "fn_mean") < mean("WP-S1", "fn_mean") for w in parts[1:]} if "WP-S1" in by else {}
    return {"ft_within_1n": within, "fn_lower_than_wp_s1": lower,
            "holds": bool(parts) and all(within.values()) and all(lower.values())}


def evaluate(model: str | Path, workpieces: list[str], seeds: list[int], engine: Engine | str = "bus",
             say: Callable[[str], None] = lambda text: None, timeout_s: float = TIMEOUT_S) -> dict:
    """Run every (part, seed) and judge it; the policy's evaluation record."""
    from .model import load_checkpoint
    model = Path(model).resolve()
    ck = load_checkpoint(model)
    demo = ck.training.get("demonstrations") or demonstration_forces(ck.recordings)
    ft_target, source = (demo["ft_mean"], "demonstrations") if demo else (PAPER_FT_N, "paper")
    rows = []
    if isinstance(engine, str):     # an engine by name (services/engine: bus | inprocess)
        engine = functools.partial(lockstep_cell, engine=engine)
    with engine(model) as cell:
        for wp in workpieces:
            for seed in seeds:
                res = cell.run(wp, "proposed", seed, "single", {"segment_timeout_s": float(timeout_s)},
                               model=str(model), forces=True)
                row = part_row(res, ft_target)
                rows.append(row)
                say(f"[eval {ck.model_id}] {wp} seed {seed}: {row['end']}, contact {100 * row['contact_ratio']:.0f} %, "
                    f"F_T {row['ft_mean']:.2f} (max {row['ft_max']:.2f}) N, F_N {row['fn_mean']:.2f} N, "
                    f"{row['duration_s']:.1f} s: {'pass' if row['passed'] else 'FAIL (' + '; '.join(row['problems']) + ')'}")
    failed = [r for r in rows if not r["passed"]]
    return {"model_id": ck.model_id, "passed": bool(rows) and not failed, "runs": len(rows), "failed": len(failed),
            "ft_target": ft_target, "ft_target_source": source,
            "criteria": {"end": "surface_reached", "contact_ratio_min": CONTACT_MIN, "ft_max_below": FT_LIMIT_N,
                         "timeout_s": float(timeout_s)},
            "workpieces": list(workpieces), "seeds": list(seeds), "rows": rows,
            "adaptation": adaptation(rows, ft_target),
            "summary": "passed" if rows and not failed else "failed: " + "; ".join(
                f"{r['workpiece']} s{r['seed']} {', '.join(r['problems'])}" for r in failed)}


def training_parts(recordings: list[dict]) -> list[str]:
    """The workpieces a policy's demonstrations were made on (from the files' episodes)."""
    from .dataset import DatasetError, read_recording
    parts: set[str] = set()
    for rec in recordings:
        try:
            parts.update(ep.workpiece for ep in read_recording(rec["path"]).episodes)
        except DatasetError:
            continue
    return sorted(parts)


DEMO_FT_TOLERANCE_N = 1.0    # the and the paper's "F_T held within 1 N"


def reproduces_demonstrations(evaluation: dict, demonstrated: dict[str, float],
                              demonstrated_fn: dict[str, float] | None = None,
                              tolerance_n: float = DEMO_FT_TOLERANCE_N) -> dict:
    """Whether the policy grinds each part it was shown with the forces it
    was shown there: mean F_T, and mean F_N where given, each within
    ``tolerance_n`` of the demonstrations' on that part (the parts differ in
    the F_N their F_T takes, so a policy that holds one F_N everywhere fails
    on one of them). Judged on the training parts only, so that no part a
    result is reported on (WP-S1..S5, RQ2) selects the policy."""
    fn = demonstrated_fn or {}
    by: dict[str, list[dict]] = {}
    for r in evaluation.get("rows", []):
        if r["workpiece"] in demonstrated:
            by.setdefault(r["workpiece"], []).append(r)
    parts = {}
    for w, rows in sorted(by.items()):
        ft = float(np.mean([r["ft_mean"] for r in rows]))
        p = {"ft_mean": ft, "demonstrated": demonstrated[w], "within": abs(ft - demonstrated[w]) <= tolerance_n}
        if w in fn:
            f = float(np.mean([r["fn_mean"] for r in rows]))
            p.update(fn_mean=f, demonstrated_fn=fn[w], within=p["within"] and abs(f - fn[w]) <= tolerance_n)
        parts[w] = p
    return {"holds": bool(parts) and all(p["within"] for p in parts.values()), "tolerance_n": tolerance_n,
            "parts": parts}


def describe_failure(model: str | Path, evaluation: dict) -> str:
    return (f"{model}: policy {evaluation.get('model_id')} failed its closed-loop evaluation "
            f"({evaluation.get('failed')} of {evaluation.get('runs')} runs: {evaluation.get('summary')})")


def refuse_failed(model: str | Path | None, force: bool = False) -> str | None:
    """For grind, demo and experiment: an error naming the model and its
    figures when its stored evaluation failed (None: passed, not evaluated,
    or forced)."""
    if model is None or force:
        return None
    from .model import CheckpointError, read_evaluation
    try:
        evaluation = read_evaluation(model)
    except CheckpointError as exc:
        return str(exc)
    if evaluation is None or evaluation.get("passed"):
        return None
    return describe_failure(model, evaluation) + "; --force runs it anyway"


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="decompgrind eval", description=__doc__.split("\n\n")[0],
                                     epilog="example: decompgrind eval --model models/lcfa.pt --store --json")
    parser.add_argument("--model", required=True, help="LCFA checkpoint (.pt)")
    parser.add_argument("--workpieces", help="comma-separated parts (default: the policy's training parts and "
                        "WP-S1..S5)")
    parser.add_argument("--seeds", default="0", help="comma-separated episode seeds (default 0)")
    parser.add_argument("--timeout-s", type=float, default=TIMEOUT_S, help="cell seconds a part may take")
    from decompgrind.services.engine.engine import add_engine_arg
    add_engine_arg(parser)
    parser.add_argument("--store", action="store_true", help="write the evaluation into the checkpoint's provenance")
    parser.add_argument("--json", action="store_true", help="print the evaluation as one JSON object")
    args = parser.parse_args(argv)
    from .model import CheckpointError, json_plain, load_checkpoint, store_evaluation
    try:
        ck = load_checkpoint(args.model)
        seeds = [int(v) for v in args.seeds.split(",")]
    except CheckpointError as exc:
        print(f"decompgrind eval: {exc}", file=sys.stderr)
        return 2
    except ValueError:
        print(f"decompgrind eval: --seeds {args.seeds!r}: comma-separated integers expected", file=sys.stderr)
        return 2
    parts = args.workpieces.split(",") if args.workpieces else training_parts(ck.recordings) + list(WP_S)
    from decompgrind.shared import workpiece as workpiece_mod
    for wp in parts:
        try:
            workpiece_mod.load(wp)
        except Exception as exc:   # the loader's errors name the part
            print(f"decompgrind eval: --workpieces: {wp}: {exc}", file=sys.stderr)
            return 2
    say = lambda text: print(text, file=sys.stderr, flush=True)
    from decompgrind.services.sequencer.runner import RunFailed
    try:
        result = evaluate(args.model, parts, seeds, say=say, timeout_s=args.timeout_s,
                          engine=args.engine)
    except RunFailed as exc:
        print(f"decompgrind eval: {exc}", file=sys.stderr)
        return 1
    if args.store:
        store_evaluation(args.model, result)
    if args.json:
        print(json.dumps(json_plain(result)))
    else:
        print(f"{args.model}: {ck.model_id}: {result['summary']} (F_T target {result['ft_target']:.2f} N from the "
              f"{result['ft_target_source']})")
    return 0 if result["passed"] else 3
