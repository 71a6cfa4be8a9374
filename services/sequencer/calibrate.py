"""Fit the simulator's removal resistance to the paper's Demo-Speed rows.

    python -m decompgrind.services.sequencer.calibrate [--iterations 3] [--json]

Only Table simple_grinding's Demo-Speed rows are fitted; the Proposed rows
are left as predictions. What is fitted is the removal coefficient k_r at
the two densities the demonstrations use (simhw.material.k_r at 30 % and,
through k_r_density_gain, at 60 %); the shape of lambda(area, density) and
everything else stay as simhw defines them.

Why these two numbers: the demonstrator keeps F_T near 4 N, and
F_T = lambda k_r A v / S_g, so the demonstration speed on a flat face is
v = 4 S_g / (lambda(A, rho) k_r(rho) A): Demo-Speed-1's speed is set by
k_r(30 %) (WP-T1), Demo-Speed-2's by k_r(60 %) (WP-T2). Demo-Speed-1's time
on WP-S1 and Demo-Speed-2's times on WP-S1..S5 are each the distance fed at
that speed, so they pin the two speeds; everything else in those rows (which
runs the force limit stops) is a check, not a fit.

Each iteration runs the whole chain over Zenoh, exactly as the experiment
does: 5 demonstrations on each of WP-T1 and WP-T2 (the simulated
demonstrator through bilateral control), the demonstration speeds measured
from their recordings, then Demo-Speed-1 and -2 on WP-S1..S5 (RQ2's single
protocol). The update scales each k_r by the ratio of the simulated to the
paper's times (a time is inversely proportional to the speed, and the speed
to k_r), which converges in two or three iterations.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from decompgrind.shared import settings as settings_mod

from .assets import Assets
from .experiment import PAPER, WP_S

DENSITY_T1, DENSITY_T2 = 0.30, 0.60


def paper_time(method: str, workpiece: str) -> float | None:
    return PAPER["rq2"][method][workpiece][0]


def fit_step(k_r: float, gain: float, density_ref: float, times: dict[tuple[str, str], float]) -> tuple[float, float, dict]:
    """One multiplicative update of (k_r, k_r_density_gain) from simulated
    Demo-Speed times: k_r(rho) scales with paper time / simulated time
    (a Demo-Speed time is the distance over the demonstration speed, and that
    speed is inversely proportional to k_r, so the time is proportional to
    k_r). Demo-Speed-1 fits k_r(30 %) on WP-S1, Demo-Speed-2 fits k_r(60 %)
    on every WP-S it completed (geometric mean of the ratios)."""
    r1 = [paper_time("demo-speed-1", w) / t for (m, w), t in times.items()
          if m == "demo-speed-1" and paper_time(m, w) is not None and t is not None]
    r2 = [paper_time("demo-speed-2", w) / t for (m, w), t in times.items()
          if m == "demo-speed-2" and paper_time(m, w) is not None and t is not None]
    if not r1 or not r2:
        raise RuntimeError(f"calibration needs Demo-Speed-1 on WP-S1 and Demo-Speed-2 completed; got {times}")
    ratio1 = float(np.exp(np.mean(np.log(r1))))
    ratio2 = float(np.exp(np.mean(np.log(r2))))
    kr_30 = k_r * (1 + gain * (DENSITY_T1 - density_ref)) * ratio1
    kr_60 = k_r * (1 + gain * (DENSITY_T2 - density_ref)) * ratio2
    # back to the parametrisation k_r(rho) = k_r (1 + gain (rho - density_ref))
    new_gain = (kr_60 / kr_30 - 1) / ((DENSITY_T2 - density_ref) - (DENSITY_T1 - density_ref) * kr_60 / kr_30)
    new_k_r = kr_30 / (1 + new_gain * (DENSITY_T1 - density_ref))
    return new_k_r, new_gain, {"ratio_speed_1": ratio1, "ratio_speed_2": ratio2}


def evaluate(k_r: float, gain: float, work: Path, say, log_dir: Path | None, engine: str = "bus") -> dict:
    """Demonstrations, their speeds, and the Demo-Speed rows at these constants
    (on a process set, or the in-process engine: services/engine)."""
    from decompgrind.services.engine.engine import cell_class
    overrides = [f"simhw.material.k_r={k_r!r}", f"simhw.material.k_r_density_gain={gain!r}"]
    assets = Assets(work, overrides=overrides, log=say, log_dir=log_dir, engine=engine)
    speeds = {"demo-speed-1": assets.demo_speed("WP-T1"), "demo-speed-2": assets.demo_speed("WP-T2")}
    rows: dict = {}
    with cell_class(engine)(overrides=overrides, log_dir=log_dir) as cell:
        for method, speed in speeds.items():
            for w in WP_S:
                res = cell.run(w, method, 0, "single", {"speed_mm_s": speed})
                stopped = res["force_limit_stops"] > 0
                rows[(method, w)] = {"time_s": None if stopped else res["execution_time_s"],
                                     "in_limit": not stopped, "ft_max": res["ft_max"], "end": res["end"]}
                took = "-" if stopped else f"{res['execution_time_s']:.1f} s"
                say(f"  {method} {w}: {took} (paper {paper_time(method, w) or '-'}), max F_T {res['ft_max']:.2f} N")
    return {"k_r": k_r, "k_r_density_gain": gain, "speeds_mm_s": speeds,
            "demo_speeds": json.loads((work / "demo-speeds.json").read_text()), "rows": rows}


def agreement(rows: dict) -> dict:
    """How the Demo-Speed rows compare: relative time error per cell and the
    in-limit pattern (the paper: Demo-Speed-1 stops on WP-S2..S5)."""
    out = {"time_rel_err": {}, "in_limit_matches": 0, "cells": 0}
    for (method, w), row in rows.items():
        p = PAPER["rq2"][method][w]
        out["cells"] += 1
        out["in_limit_matches"] += int(row["in_limit"] == (p[2] == 100))
        if p[0] is not None and row["time_s"] is not None:
            out["time_rel_err"][f"{method}/{w}"] = (row["time_s"] - p[0]) / p[0]
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="python -m decompgrind.services.sequencer.calibrate",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--k-r", type=float, help="start value (default: simhw's default)")
    parser.add_argument("--gain", type=float, help="start k_r_density_gain (default: simhw's default)")
    parser.add_argument("--log-dir")
    parser.add_argument("--keep", help="keep each iteration's demonstrations under this folder")
    parser.add_argument("--json", action="store_true")
    from decompgrind.services.engine.engine import add_engine_arg, check_engine_args
    add_engine_arg(parser)
    args = parser.parse_args(argv)
    check_engine_args(parser, args)
    say = lambda text: print(text, file=sys.stderr, flush=True)
    material = settings_mod.load("simhw")["simhw"]["material"]
    k_r = args.k_r if args.k_r is not None else material["k_r"]
    gain = args.gain if args.gain is not None else material["k_r_density_gain"]
    ref = material["density_ref"]
    history = []
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="calibrate-"))
    started = time.monotonic()
    try:
        for it in range(args.iterations + 1):
            say(f"[calibrate {it}] k_r = {k_r:.5f}, k_r_density_gain = {gain:.4f}")
            ev = evaluate(k_r, gain, root / f"iter{it}", say, Path(args.log_dir) if args.log_dir else None, args.engine)
            ev["agreement"] = agreement(ev["rows"])
            history.append(ev)
            if it == args.iterations:
                break
            times = {key: row["time_s"] for key, row in ev["rows"].items()}
            k_r, gain, ratios = fit_step(k_r, gain, ref, times)
            ev["update"] = ratios
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)
    final = history[-1]
    out = {"k_r": final["k_r"], "k_r_density_gain": final["k_r_density_gain"],
           "speeds_mm_s": final["speeds_mm_s"], "agreement": final["agreement"], "wall_s": time.monotonic() - started,
           "history": [{"k_r": h["k_r"], "k_r_density_gain": h["k_r_density_gain"], "speeds_mm_s": h["speeds_mm_s"],
                        "rows": {f"{m}/{w}": r for (m, w), r in h["rows"].items()},
                        "agreement": h["agreement"]} for h in history]}
    if args.json:
        print(json.dumps(out))
    else:
        print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
