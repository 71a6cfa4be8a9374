"""`decompgrind experiment robustness`: what each of the simulated cell's
imperfections costs the DecompGrind loop, and whether it recovers.

The cell departs from the method's models in three ways (docs/simhw.md):
the plant (a crowned, exit-edge-rounded cut and a wearing belt, against
GCSP's plane removal model), the views (reported poses with a real cell's
errors, registered by vision), and the demonstrator (who feels the leader's
handle, late and imprecisely, and differs from person to person: it only
reaches Proposed, through the demonstrations its LCFA policy is trained on).
Each condition switches them on or off with simhw/vision settings:

- ``none``: all three off (the idealised cell of the first sessions);
- ``plant``, ``views``, ``demonstrator``: that one alone on;
- ``views-unregistered``: the pose errors on, vision's registration off;
- ``all``: the defaults (every imperfection on).

For Proposed the demonstrator on/off picks the policy: one trained on
demonstrations collected with the demonstrator of that condition (the
experiment's recipe and ``--train-seed``, services/sequencer/assets.py):
demonstrator on, the experiment's own (``--models`` is the experiment's
folder, so it is RQ1's policy of that training seed); off, one trained on
demonstrations under ``<models>/demonstrator-off``. With
``--model`` one given WP-T policy (RQ1's: trained on the default cell, the
demonstrator on) serves every condition instead: then the demonstrator is on
in every Proposed row, through the policy, and Proposed's ``demonstrator``
row is not run either. For CSP-Hyb the demonstrator does not matter, so its
``demonstrator`` row is its ``none`` row and is not run twice. CSP-Hyb grinds
each plane for the mean demonstrated time per plane of the WP-T
demonstrations (as in RQ1: Assets.hybrid_duration), those next to the policy.

Every run is kept as JSON under <out>/runs/ and reused; the table
<out>/robustness.md (shape error reached, execution time, in-limit, contact ratio, per
condition, method and workpiece; mean +- std over the seeds that ran) is
rebuilt from whatever is stored, naming the cells not run.
"""
from __future__ import annotations

import argparse
from collections import Counter
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from decompgrind.shared.settings import REPO_ROOT

from .assets import WP_E, AssetError, Assets
from .experiment import EXPERIMENT_TRAINING
from .report import json_ready
from .runner import CellSession, RunFailed, lcfa_model_override

PLANT_OFF = ["simhw.belt.crown_mm=0.0", "simhw.belt.exit_edge_mm=0.0", "simhw.belt.wear_floor=1.0"]
VIEWS_OFF = [f"simhw.sensor.pose_errors.{k}=0.0"
             for k in ("repeatability_mm", "jitter_mm", "jitter_deg", "handeye_mm", "handeye_deg")]
REGISTRATION_OFF = ["vision.registration.enabled=false"]
DEMONSTRATOR_OFF = ['simhw.demonstrator.feel="follower"', "simhw.demonstrator.persons=0",
                    "simhw.demonstrator.perception_rel=0.0"]
# condition -> (settings of the episodes, demonstrator on for the policy's demonstrations)
CONDITIONS: dict[str, tuple[list[str], bool]] = {
    "none": (PLANT_OFF + VIEWS_OFF, False),
    "plant": (VIEWS_OFF, False),
    "views": (PLANT_OFF, False),
    "views-unregistered": (PLANT_OFF + REGISTRATION_OFF, False),
    "demonstrator": (PLANT_OFF + VIEWS_OFF, True),
    "all": ([], True),
}
METHODS = ("csp-hyb", "proposed")


def demonstrator_matters(method: str, fixed_policy: bool = False) -> bool:
    """Whether the demonstrator on/off changes this method's runs: only
    Proposed's, through the policy, and not when one policy serves all."""
    return method == "proposed" and not fixed_policy


def plan(conditions, methods, workpieces, seeds, fixed_policy: bool = False) -> list[tuple[str, str, str, int]]:
    """(condition, method, workpiece, seed) to run; a method's demonstrator
    row is its none row where the demonstrator does not reach it."""
    out = []
    for c in conditions:
        for m in methods:
            if c == "demonstrator" and not demonstrator_matters(m, fixed_policy):
                continue
            out += [(c, m, w, s) for w in workpieces for s in seeds]
    return out


class Study:
    def __init__(self, out: Path, models: Path, clock: str = "lockstep", log_dir: Path | None = None,
                 say=print, engine: str = "bus", model: Path | None = None, train_seed: int = 0):
        self.out, self.models, self.clock, self.log_dir, self.say = Path(out), Path(models), clock, log_dir, say
        self.engine = engine            # bus: a process set over Zenoh; inprocess: services/engine
        self.model = Path(model).resolve() if model else None   # one policy for every condition
        self.train_seed = train_seed

    def run_file(self, cond: str, method: str, wp: str, seed: int) -> Path:
        return self.out / "runs" / f"{cond}__{method}__{wp}__s{seed}.json"

    def policy(self, demonstrator_on: bool) -> Path:
        """The WP-T policy trained on demonstrations of this demonstrator
        (the given one with --model)."""
        if self.model is not None:
            return self.model
        return self.assets(demonstrator_on).model("wp-t")

    def assets(self, demonstrator_on: bool) -> Assets:
        if self.model is not None:      # the demonstrations beside the given policy
            return Assets(self.model.parent, clock=self.clock, log=self.say, engine=self.engine)
        root = self.models if demonstrator_on else self.models / "demonstrator-off"
        return Assets(root, clock=self.clock, train_args=[*EXPERIMENT_TRAINING, "--seed", str(self.train_seed)],
                      log=self.say,
                      overrides=[] if demonstrator_on else list(DEMONSTRATOR_OFF), log_dir=self.log_dir,
                      engine=self.engine)

    def options(self, method: str) -> dict:
        """CSP-Hyb's duration per plane, as in RQ1 (experiment.py options)."""
        if method != "csp-hyb":
            return {}
        return {"hybrid_duration_s": self.assets(True).hybrid_duration()}

    def execute(self, todo: list[tuple[str, str, str, int]]) -> None:
        pending = [t for t in todo if not self.run_file(*t).exists()]
        fixed = self.model is not None
        if fixed and any(m == "proposed" for _c, m, _w, _s in pending):
            from decompgrind.services.lcfa.evaluate import refuse_failed
            refused = refuse_failed(self.model)
            if refused:
                raise AssetError(refused)
        # one cell per (condition, policy); episodes one at a time
        groups: dict[tuple[str, bool], list] = {}
        for c, m, w, s in pending:
            groups.setdefault((c, CONDITIONS[c][1] if demonstrator_matters(m, fixed) else False), []).append((m, w, s))
        total, done = len(pending), 0
        for (cond, demo_on), items in groups.items():
            policy = self.policy(demo_on) if any(m == "proposed" for m, _, _ in items) else None
            overrides = CONDITIONS[cond][0] + lcfa_model_override(policy)
            self.say(f"[robustness] {cond}: {len(items)} runs, settings {' '.join(CONDITIONS[cond][0]) or '(defaults)'}"
                     + (f", LCFA {policy}" if policy else ""))
            cell = self.open_cell(overrides)
            try:
                for m, w, s in items:
                    t0 = time.monotonic()
                    done += 1
                    label = f"[robustness {done}/{total}] {cond} {m} {w} seed {s}"
                    self.say(f"{label} ...")
                    try:
                        res = cell.run(w, m, s, "loop", self.options(m), model=str(policy) if m == "proposed" else None)
                    except RunFailed as exc:
                        res = {"workpiece": w, "method": m, "seed": s, "ok": False, "end": f"run failed: {exc}",
                               "execution_time_s": math.nan, "segments": [], "in_limit_segment_ratio": 0.0,
                               "curve": []}
                    res.pop("final_cloud", None)
                    res.update(condition=cond, settings=CONDITIONS[cond][0], wall_s=time.monotonic() - t0,
                               engine=self.engine, policy=str(policy) if m == "proposed" and policy else "")
                    self.save(cond, res)
                    self.say(f"{label}: {res['end']}, {res['execution_time_s']:.1f} s, error "
                             f"{res.get('final_error', math.nan):.3f}, in-limit "
                             f"{100 * res['in_limit_segment_ratio']:.0f} % (wall {res['wall_s']:.0f} s)")
            finally:
                cell.__exit__(None, None, None)

    def open_cell(self, overrides: list[str]) -> CellSession:
        """A started cell (process set or in-process engine); a start that
        fails (a loaded host can time out the first Zenoh connection) is
        cleaned up and tried once more."""
        from decompgrind.services.engine.engine import cell_class
        for attempt in (1, 2):
            cell = cell_class(self.engine)(clock=self.clock, overrides=overrides, log_dir=self.log_dir)
            try:
                return cell.__enter__()
            except Exception as exc:
                cell.__exit__(None, None, None)
                if attempt == 2:
                    raise
                self.say(f"[robustness] the process set did not start ({exc}); once more")
        raise AssertionError("unreachable")

    def save(self, cond: str, res: dict) -> None:
        path = self.run_file(cond, res["method"], res["workpiece"], res["seed"])
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(json_ready(res), indent=1))

    def runs(self) -> list[dict]:
        d = self.out / "runs"
        return [json.loads(p.read_text()) for p in sorted(d.glob("*.json"))] if d.exists() else []


def cell_text(runs: list[dict]) -> str:
    if not runs:
        return "not run"
    err = [r.get("final_error", math.nan) for r in runs]
    t = [r["execution_time_s"] for r in runs]
    lim = [100 * r["in_limit_segment_ratio"] for r in runs]
    contact = [100 * r.get("contact_ratio", math.nan) for r in runs]

    def ms(v, d):
        v = np.asarray(v, dtype=float)
        return f"{v.mean():.{d}f}" + (f" +- {v.std():.{d}f}" if len(v) > 1 else "")
    failed = [r["end"] for r in runs if not r.get("ok", False)]
    text = f"{ms(err, 3)} ({ms(t, 1)} s; {ms(lim, 0)} %; contact {ms(contact, 0)} %)"
    why = "" if not failed else failed[0] if len(failed[0]) <= 90 else failed[0][:90] + "..."   # the run file has all
    return text + (f" [{len(failed)} of {len(runs)}: {why}]" if failed else "") + (f" n={len(runs)}" if len(runs) > 1 else "")


def table(runs: list[dict], conditions, methods, workpieces, fixed_policy: bool = False) -> str:
    lines = ["| condition | method | " + " | ".join(workpieces) + " |",
             "|---|---|" + "---|" * len(workpieces)]
    for c in conditions:
        for m in methods:
            src = "none" if c == "demonstrator" and not demonstrator_matters(m, fixed_policy) else c
            cells = [cell_text([r for r in runs if r["condition"] == src and r["method"] == m and r["workpiece"] == w])
                     for w in workpieces]
            note = (" (= none: the policy's demonstrator in every row)" if src != c and m == "proposed"
                    else " (= none: no demonstrations)" if src != c else "")
            lines.append(f"| {c} | {m}{note} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_table(runs: list[dict], seed: int, conditions, methods, workpieces) -> str:
    """Each run of one episode seed, a row: how it ended, where the time
    went, its segments' ends, the deepest cut below the target, and the
    shape error each observation read (the first before any grinding)."""
    lines = ["| method | part | condition | end | error reached (mm^2) | time (s) | obs / plan / grind (s) | "
             "in-limit | contact | F_T max (N) | below target (mm) | segments (ends) | error after each observation |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    order = {c: i for i, c in enumerate(conditions)}
    chosen = [r for r in runs if r.get("seed") == seed and r["condition"] in order and r["method"] in methods
              and r["workpiece"] in workpieces]
    chosen.sort(key=lambda r: (list(methods).index(r["method"]), list(workpieces).index(r["workpiece"]),
                               order[r["condition"]]))
    for r in chosen:
        ends = Counter(seg["reason"] for seg in r.get("segments", []))
        seg_text = f"{len(r.get('segments', []))} (" + ", ".join(f"{n} {k}" for k, n in ends.items()) + ")"
        curve = " -> ".join(f"{e:.3f}" for _t, e in r.get("curve", []))
        end = r["end"] if len(r["end"]) <= 60 else r["end"][:60] + "..."
        lines.append(
            f"| {r['method']} | {r['workpiece']} | {r['condition']} | {end} | {r.get('final_error', math.nan):.3f} "
            f"| {r['execution_time_s']:.1f} | {r.get('observation_time_s', math.nan):.1f} / "
            f"{r.get('planning_time_s', math.nan):.1f} / {r.get('grinding_time_s', math.nan):.1f} "
            f"| {100 * r['in_limit_segment_ratio']:.0f} % | {100 * r.get('contact_ratio', math.nan):.0f} % "
            f"| {r.get('ft_max', math.nan):.2f} | {r.get('overcut_mm', 0.0):.2f} | {seg_text} | {curve} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="decompgrind experiment robustness", description=__doc__.split("\n\n")[0])
    parser.add_argument("--conditions", default=",".join(CONDITIONS), help="comma-separated subset of: "
                        + ", ".join(CONDITIONS))
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--workpieces", default=",".join(WP_E))
    parser.add_argument("--seeds", default="0", help="comma-separated episode seeds")
    parser.add_argument("--out", default=str(REPO_ROOT / "results" / "robustness"))
    parser.add_argument("--models", default=str(REPO_ROOT / "models"),
                        help="the experiment's policies and demonstrations (demonstrator on: RQ1's policy); the "
                             "demonstrator-off policy and its demonstrations go in demonstrator-off/ under it")
    parser.add_argument("--train-seed", type=int, default=0,
                        help="training seed of the WP-T policies (default 0, the experiment's first)")
    parser.add_argument("--model", help="one WP-T policy for Proposed in every condition (RQ1's; its WP-T "
                        "demonstrations beside it in demos/ give CSP-Hyb's duration); not trained here")
    parser.add_argument("--log-dir", help="service logs")
    parser.add_argument("--tables-only", action="store_true", help="rebuild the table from the stored runs")
    from decompgrind.services.engine.engine import add_engine_arg, check_engine_args
    add_engine_arg(parser)
    args = parser.parse_args(argv)
    check_engine_args(parser, args)
    conds = [c for c in args.conditions.split(",") if c]
    bad = [c for c in conds if c not in CONDITIONS]
    if bad:
        parser.error(f"--conditions: unknown {', '.join(bad)} (known: {', '.join(CONDITIONS)})")
    meths = [m for m in args.methods.split(",") if m]
    if any(m not in METHODS for m in meths):
        parser.error(f"--methods {args.methods!r}: each one of {', '.join(METHODS)}")
    wps = [w for w in args.workpieces.split(",") if w]
    if any(w not in WP_E for w in wps):
        parser.error(f"--workpieces {args.workpieces!r}: each one of {', '.join(WP_E)}")
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds {args.seeds!r}: comma-separated integers expected")
    say = lambda text: print(text, file=sys.stderr, flush=True)
    if args.model and not Path(args.model).is_file():
        parser.error(f"--model {args.model!r}: no such checkpoint")
    study = Study(Path(args.out), Path(args.models), log_dir=Path(args.log_dir) if args.log_dir else None, say=say,
                  engine=args.engine, model=Path(args.model) if args.model else None, train_seed=args.train_seed)
    if not args.tables_only:
        try:
            study.execute(plan(conds, meths, wps, seeds, fixed_policy=study.model is not None))
        except AssetError as exc:
            print(f"decompgrind experiment robustness: {exc}", file=sys.stderr)
            return 2
    runs = study.runs()
    text = table(runs, list(CONDITIONS), list(METHODS), list(WP_E), fixed_policy=study.model is not None)
    first = min((r["seed"] for r in runs), default=0)
    text += (f"\nPer run, episode seed {first}:\n\n"
             + run_table(runs, first, list(CONDITIONS), list(METHODS), list(WP_E)))
    study.out.mkdir(parents=True, exist_ok=True)
    (study.out / "robustness.md").write_text(text)
    print(text)
    return 0
