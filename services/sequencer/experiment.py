"""`decompgrind experiment {rq1,rq2,rq3,rq4,all} [--reps N]`: the paper's
experiments in simulation, with tables and figures under results/.

- RQ1 (WP-E1..E3): BCIL, BCIL-all, Rand-Hyb, CSP-Hyb, Proposed, each to its
  own ending (the 5 % rule for cutting-plane methods, the demonstration's
  duration for BCIL). Fig. shape_error (final error), Fig. result_shape
  (error vs execution time), Table result_shape (final shapes, rendered).
- RQ2 (WP-S1..S5): Demo-Speed-1, Demo-Speed-2, Proposed on the target plane
  once (no observation; the time is grinding time; a force-limit stop is
  final). Table simple_grinding, Fig. force (F_T error and F_N, t >= 3 s).
- RQ3 (WP-E1..E3): Demo-Speed-1, Demo-Speed-2, Proposed in the loop until
  the shape error reaches e_f + 0.2 (e_0 - e_f), e_0 and e_f the initial and
  final errors of Proposed in RQ1. Table all_Execution_time.
- RQ4 (WP-E2): Proposed with LCFA trained on WP-T vs on GCSP-segmented WP-E1
  demonstrations, RQ3's ending. Table com_demo.

Every episode runs over Zenoh on a lockstep process set (one per policy:
the lcfa service serves one checkpoint); repetition i uses seed i. Each
run's result is kept as JSON under results/runs/<rq>/ and reused when the
command is run again (--fresh starts over), so an interrupted experiment
resumes where it stopped. A run keeps the id of the policy it ran and is
made again when that policy was retrained. An RQ3/RQ4 run keeps the target
error it was made for; when RQ1 gains seeds the targets move, and a stored
run is kept only if its error curve shows it would have ended at the same
observation. --tables-only rebuilds tables and figures and runs nothing.
``--engine inprocess`` runs the same services in this process instead
(services/engine; ``--jobs N``: N engines side by side); each run and the
summary say which engine made them.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from decompgrind.services.engine.parallel import available_cores, run_episodes
from decompgrind.shared.settings import REPO_ROOT

from . import methods
from .assets import WP_E, AssetError, Assets
from .episode import EpisodeResult
from .report import json_ready
from .runner import RunFailed, lcfa_model_override
from decompgrind.services.lcfa.evaluate import refuse_failed

# The one recipe: `decompgrind train`'s defaults (lcfa.train settings,
# docs/lcfa.md); the command line's --epochs etc. change it for a study.
EXPERIMENT_TRAINING: list[str] = []
WP_S = ("WP-S1", "WP-S2", "WP-S3", "WP-S4", "WP-S5")
RQ3_FRACTION = 0.2
TARGET_FT_N = 4.0
FORCE_PLOT_FROM_S = 3.0
LABELS = {"proposed": "Proposed", "rand-hyb": "Rand-Hyb", "csp-hyb": "CSP-Hyb", "bcil": "BCIL",
          "bcil-all": "BCIL-all", "demo-speed-1": "Demo-Speed-1", "demo-speed-2": "Demo-Speed-2",
          "proposed-wpe": "Training WP-E"}

# The paper's figures (tables.md), for the side-by-side tables: (time, in-limit %); None = "-".
PAPER = {
    "rq2": {
        "demo-speed-1": {"WP-S1": (5.3, 0.1, 100), "WP-S2": (None, None, 0), "WP-S3": (None, None, 0),
                         "WP-S4": (None, None, 0), "WP-S5": (None, None, 0)},
        "demo-speed-2": {"WP-S1": (53.2, 0.2, 100), "WP-S2": (40.5, 0.3, 100), "WP-S3": (40.2, 0.6, 100),
                         "WP-S4": (27.6, 0.1, 100), "WP-S5": (27.5, 0.1, 100)},
        "proposed": {"WP-S1": (5.3, 0.1, 100), "WP-S2": (6.0, 0.2, 100), "WP-S3": (9.2, 0.2, 100),
                     "WP-S4": (10.9, 0.3, 100), "WP-S5": (27.8, 2.5, 100)},
    },
    "rq3": {
        "demo-speed-1": {"WP-E1": (405.7, 4.3, 20), "WP-E2": (569.4, 7.0, 16), "WP-E3": (178.7, 0.9, 100)},
        "demo-speed-2": {"WP-E1": (243.8, 3.3, 100), "WP-E2": (212.6, 1.7, 100), "WP-E3": (239.6, 0.6, 100)},
        "proposed": {"WP-E1": (182.6, 0.7, 100), "WP-E2": (192.3, 3.1, 100), "WP-E3": (180.0, 1.7, 100)},
    },
    "rq4": {"proposed-wpe": {"WP-E2": (259.3, 10.3, 60)}, "proposed": {"WP-E2": (192.3, 3.1, 100)}},
}


@dataclass
class Study:
    name: str
    title: str
    workpieces: tuple[str, ...]
    methods: tuple[str, ...]
    protocol: str = "loop"
    forces: bool = False
    needs_target: bool = False      # ends at RQ3's target error (from RQ1's Proposed)


STUDIES = {
    "rq1": Study("rq1", "RQ1: grinding performance with limited training data", WP_E,
                 ("bcil", "bcil-all", "rand-hyb", "csp-hyb", "proposed")),
    "rq2": Study("rq2", "RQ2: force adaptation on simple workpieces", WP_S,
                 ("demo-speed-1", "demo-speed-2", "proposed"), protocol="single", forces=True),
    "rq3": Study("rq3", "RQ3: time to a target shape error", WP_E,
                 ("demo-speed-1", "demo-speed-2", "proposed"), needs_target=True),
    "rq4": Study("rq4", "RQ4: workpieces used for LCFA training", ("WP-E2",),
                 ("proposed-wpe", "proposed"), needs_target=True),
}


# --- statistics and formatting ------------------------------------------------------

def mean_std(values: list[float]) -> tuple[float, float]:
    arr = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if not len(arr):
        return math.nan, math.nan
    return float(arr.mean()), float(arr.std())


def run_stem(method: str, workpiece: str, seed: int, train_seed: int | None = None) -> str:
    """A stored run's file name: the episode seed, and the training seed of
    the policy it ran (learned methods)."""
    return f"{method}__{workpiece}__s{seed}" + ("" if train_seed is None else f"__t{train_seed}")


def between_policies(values: list[float]) -> float:
    """The spread (std) of per-policy means; NaN when any policy has none
    (a '-' cell), so a spread is never computed over the lucky policies only."""
    arr = np.asarray(values, dtype=float)
    return float(arr.std()) if len(arr) > 1 and np.isfinite(arr).all() else math.nan


def fmt_ms(m: float, s: float, digits: int = 1) -> str:
    return "-" if not math.isfinite(m) else f"{m:.{digits}f} +- {s:.{digits}f}"


def rq3_target(rq1_proposed: list[dict]) -> float:
    """e_f + 0.2 (e_0 - e_f) from RQ1's Proposed runs on one workpiece."""
    e0 = mean_std([r["initial_error"] for r in rq1_proposed])[0]
    ef = mean_std([r["final_error"] for r in rq1_proposed])[0]
    return ef + RQ3_FRACTION * (e0 - ef)


def answers_target(run: dict, target: float) -> bool:
    """Whether a stored run is the episode a run with this target error
    would be. The target only decides when the loop stops: after each
    observation but the first, the episode ends once the error is at or
    below it. So a run is still valid when, under the new target, it would
    have stopped at the same observation: its last error (if it ended at
    the target) is the first one at or below the new target, or (if
    something else ended it) none is. Same seed, same episode up to there."""
    errors = [e for _t, e in run.get("curve", [])][1:]
    first = next((i for i, e in enumerate(errors) if e <= target), None)
    if run.get("end") == "target_error":
        return first is not None and first == len(errors) - 1
    return first is None


def cell_figures(runs: list[dict], protocol: str, needs_target: bool = False) -> dict:
    """Mean +- std of one (method, workpiece) cell of a table. In the single
    protocol (RQ2) a run stopped by the force limit has no time ('-' in
    the paper); the cell shows '-' when any repetition was stopped. A study
    that ends at a target error (RQ3, RQ4) has no time for a run that did
    not reach it (the episode's guard ended it first): '-' as well."""
    stopped = [r for r in runs if r["force_limit_stops"] > 0]
    times = [r["execution_time_s"] for r in runs]
    if protocol == "single" and stopped:
        times = []
    if needs_target and any(r["end"] != "target_error" for r in runs):
        times = []
    t_m, t_s = mean_std(times)
    e_m, e_s = mean_std([r.get("final_error") for r in runs])
    policies = sorted({r["train_seed"] for r in runs if r.get("train_seed") is not None})
    spread: dict = {}
    if len(policies) > 1:
        # the training seed's share of the spread: the std of each policy's own mean over the episode seeds
        per = [cell_figures([r for r in runs if r.get("train_seed") == t], protocol, needs_target) for t in policies]
        spread = {"policies": policies, "policy_time_means": [c["time_mean"] for c in per],
                  "policy_error_means": [c["error_mean"] for c in per],
                  "time_policy_std": between_policies([c["time_mean"] for c in per]),
                  "error_policy_std": between_policies([c["error_mean"] for c in per])}
    return {**spread, "n": len(runs), "time_mean": t_m, "time_std": t_s,
            "in_limit_pct": 100.0 * mean_std([r["in_limit_segment_ratio"] for r in runs])[0],
            "in_limit_samples_pct": 100.0 * mean_std([r["in_limit_sample_ratio"] for r in runs])[0],
            # older runs lack it: None, not a made-up figure
            "contact_pct": 100.0 * mean_std([r.get("contact_ratio") for r in runs])[0],
            "error_mean": e_m, "error_std": e_s,
            "initial_error": mean_std([r.get("initial_error") for r in runs])[0],
            "ft_max": max((r["ft_max"] for r in runs), default=math.nan),
            "seeds": [r["seed"] for r in runs], "ends": [r["end"] for r in runs]}


# --- the experiment -------------------------------------------------------------------

@dataclass
class Experiment:
    out: Path
    assets: Assets
    reps: int = 3
    clock: str = "lockstep"
    overrides: list[str] = field(default_factory=list)
    log_dir: Path | None = None
    only_methods: tuple[str, ...] = ()
    only_workpieces: tuple[str, ...] = ()
    only_seeds: tuple[int, ...] = ()    # a subset of 0..reps-1 (split one study's repetitions over streams or hosts)
    say: callable = print
    tables_only: bool = False       # rebuild tables and figures from the stored runs, run nothing
    force: bool = False             # run policies whose stored closed-loop evaluation failed
    engine: str = "bus"             # bus: a process set over Zenoh; inprocess: services/engine
    jobs: int = 1                   # in-process engines running episodes side by side
    # One policy per training seed and training set: a learned method runs on
    # every episode seed with each (None: one policy, lcfa's default seed).
    train_seeds: tuple[int | None, ...] = (None,)
    _assets: dict = field(default_factory=dict)
    # per study: the engine, the episodes this invocation ran and their wall time (the summary's _meta)
    timing: dict = field(default_factory=dict)

    def runs_dir(self, rq: str) -> Path:
        return self.out / "runs" / rq

    def run_file(self, rq: str, method: str, workpiece: str, seed: int, train_seed: int | None = None) -> Path:
        return self.runs_dir(rq) / f"{run_stem(method, workpiece, seed, train_seed)}.json"

    def assets_for(self, train_seed: int | None) -> Assets:
        """The assets whose policies are trained with this seed (the one
        recipe plus `--seed`; their files differ by provenance)."""
        if train_seed is None or self.assets is None:
            return self.assets
        if train_seed not in self._assets:
            self._assets[train_seed] = self.assets.with_train_args(["--seed", str(train_seed)])
        return self._assets[train_seed]

    def load_runs(self, rq: str) -> list[dict]:
        d = self.runs_dir(rq)
        return [json.loads(p.read_text()) for p in sorted(d.glob("*.json"))] if d.exists() else []

    def plan(self, study: Study) -> list[tuple[str, str, int, int | None]]:
        """(method, workpiece, episode seed, training seed: None for a method without a policy)."""
        ms = [m for m in study.methods if not self.only_methods or m in self.only_methods]
        ws = [w for w in study.workpieces if not self.only_workpieces or w in self.only_workpieces]
        seeds = [s for s in range(self.reps) if not self.only_seeds or s in self.only_seeds]
        return [(m, w, seed, t) for m in ms for w in ws for t in self.policy_seeds(m) for seed in seeds]

    def policy_seeds(self, method: str) -> tuple[int | None, ...]:
        return self.train_seeds if methods.get(method).needs_policy else (None,)

    def targets(self) -> dict[str, float]:
        """RQ3's target error per workpiece, from RQ1's Proposed runs (run them
        first when they are missing)."""
        have = [r for r in self.load_runs("rq1") if r["method"] == "proposed"]
        needed = [w for w in WP_E if not any(r["workpiece"] == w for r in have)]
        if needed and not self.tables_only:
            self.say(f"[rq3] RQ1's Proposed runs are needed for the target error: running them on {', '.join(needed)}")
            self.execute(STUDIES["rq1"], [key for key in self.plan(STUDIES["rq1"])
                                          if key[0] == "proposed" and key[1] in needed])
            have = [r for r in self.load_runs("rq1") if r["method"] == "proposed"]
        return {w: rq3_target([r for r in have if r["workpiece"] == w]) for w in WP_E
                if any(r["workpiece"] == w for r in have)}

    def model_id(self, method: str, train_seed: int | None = None) -> str | None:
        """The id of the policy the method would run now (None: no policy,
        or none trained yet)."""
        m = methods.get(method)
        assets = self.assets_for(train_seed)
        if not m.needs_policy or assets is None:
            return None
        if not assets.collected(m.model):
            return None
        info = assets.model_path(m.model).with_suffix(".json")
        return json.loads(info.read_text()).get("model_id") if info.exists() else None

    def stale(self, run: dict, targets: dict[str, float] | None) -> str | None:
        """Why a stored run no longer counts, or None: it was made with
        another policy than the one its method runs now (retrained), or for
        another target error (RQ3's targets move when RQ1 gains seeds) and
        its curve does not show that it ends the same way under the new one."""
        current = self.model_id(run["method"], run.get("train_seed"))
        if run.get("model_id") and current and run["model_id"] != current:
            return f"made with policy {run['model_id']}, not {current}"
        if targets is None:
            return None
        target = targets.get(run["workpiece"], math.nan)
        if run.get("target_error") != target and not answers_target(run, target):
            return f"made for target {run.get('target_error', 'unknown')}, not {target:.3f}"
        return None

    def is_done(self, rq: str, method: str, workpiece: str, seed: int, targets: dict[str, float] | None,
                train_seed: int | None = None) -> bool:
        """A stored run counts unless it is stale; one that answers a moved
        target is relabelled with it."""
        path = self.run_file(rq, method, workpiece, seed, train_seed)
        if not path.exists():
            return False
        run = json.loads(path.read_text())
        why = self.stale(run, targets)
        if why is not None:
            self.say(f"[{rq}] {method} {workpiece} seed {seed}: {why}: run again")
            return False
        if targets is not None and run.get("target_error") != targets[workpiece]:
            run.setdefault("made_for_target_error", run.get("target_error"))
            run["target_error"] = targets[workpiece]
            path.write_text(json.dumps(json_ready(run), indent=1))
        return True

    def execute(self, study: Study, todo: list[tuple[str, str, int, int | None]],
                targets: dict[str, float] | None = None) -> None:
        pending = [(m, w, s, t) for m, w, s, t in todo if not self.is_done(study.name, m, w, s, targets, t)]
        if not pending:
            return
        if self.tables_only:
            self.say(f"[{study.name}] {len(pending)} runs missing (--tables-only: not run): "
                     + ", ".join(run_stem(m, w, s, t).replace("__", "/") for m, w, s, t in pending))
            return
        # one process set per policy the methods need (non-policy methods share the first)
        groups: dict[tuple[str, int | None], list] = {}
        for m, w, s, t in pending:
            method = methods.get(m)
            groups.setdefault((method.model or "", t), []).append((m, w, s, t))
        if ("", None) in groups:
            shared = next((k for k in groups if k[0]), ("wp-t", self.train_seeds[0]))
            groups.setdefault(shared, []).extend(groups.pop(("", None)))
        total, done, started = len(pending), 0, time.monotonic()
        timing = self.timing.setdefault(study.name, {"engine": self.engine, "jobs": self.jobs, "episodes": 0,
                                                     "wall_s": 0.0, "episode_wall_s": 0.0})
        for (model_set, train_seed), items in groups.items():
            # a group of methods that need no policy trains none (lcfa then serves nothing)
            needs_policy = any(methods.get(m).needs_policy for m, _w, _s, _t in items)
            model = self.assets_for(train_seed).model(model_set) if needs_policy else None
            if needs_policy:
                refused = refuse_failed(model, self.force)
                if refused:
                    raise AssetError(refused)
            options_cache: dict[tuple[str, str], dict] = {}
            for m, w, _s, _t in items:
                options_cache[(m, w)] = self.options(methods.get(m), w, targets)
            where = (f"{self.jobs} in-process engines" if self.engine == "inprocess" and self.jobs > 1
                     else "an in-process engine" if self.engine == "inprocess" else "a process set")
            self.say(f"[{study.name}] starting {where} with LCFA {model.name if model else '(none)'} "
                     f"for {len(items)} runs")
            calls = [(w, m, s, study.protocol, options_cache[(m, w)], str(model) if model else None,
                      study.forces and s == 0) for m, w, s, _t in items]
            runs = run_episodes(self.engine, self.jobs, calls, clock=self.clock,
                                overrides=self.overrides + lcfa_model_override(model), log_dir=self.log_dir)
            for i, res, wall_s in runs:
                m, w, s, t = items[i]
                label = (f"[{study.name} {done + 1:3d}/{total}] {m:13s} {w} seed {s}"
                         + ("" if t is None else f" policy seed {t}"))
                if isinstance(res, RunFailed):
                    res = {**EpisodeResult.failed(w, m, s, study.protocol, str(res)), "engine": self.engine}
                res["model"] = model.name if model and methods.get(m).needs_policy else ""
                res["model_id"] = self.model_id(m, t) or ""
                res["train_seed"] = t
                if targets is not None:
                    res["target_error"] = targets[w]
                res["wall_s"] = wall_s
                self.save_run(study.name, res)
                done += 1
                timing["episodes"] += 1
                timing["episode_wall_s"] += wall_s
                timing["wall_s"] = time.monotonic() - started      # the episodes (and their saving), no training
                eta = (time.monotonic() - started) / done * (total - done)
                err = res.get("final_error")
                self.say(f"{label}: {res['end']}, {res['execution_time_s']:.1f} s, error "
                         f"{'-' if err is None else f'{err:.3f}'}, in-limit "
                         f"{100 * res['in_limit_segment_ratio']:.0f} % (wall {res['wall_s']:.0f} s, "
                         f"ETA {eta / 60:.0f} min)")

    def note_tables_wall(self, rq: str, runs: list[dict]) -> None:
        """The wall time of the runs behind a study's tables, by the engine that
        made each, and, where results go elsewhere than the repository's
        results/, that of the same episodes stored there (the bus engine's
        reference runs): the two engines' wall time side by side."""
        timing = self.timing.setdefault(rq, {"engine": self.engine, "jobs": self.jobs, "episodes": 0,
                                             "wall_s": 0.0, "episode_wall_s": 0.0})
        timing["tables"] = wall_by_engine(runs)
        stored = REPO_ROOT / "results" / "runs" / rq
        if stored.is_dir() and stored.resolve() != self.runs_dir(rq).resolve():
            files = [stored / f"{run_stem(r['method'], r['workpiece'], r['seed'], r.get('train_seed'))}.json"
                     for r in runs]
            timing["stored_results"] = {"dir": str(stored),
                                        **wall_by_engine([json.loads(f.read_text()) for f in files if f.exists()])}

    def options(self, method: methods.Method, workpiece: str, targets: dict[str, float] | None) -> dict:
        out: dict = {}
        if method.control == "speed":
            out["speed_mm_s"] = self.assets.demo_speed(method.speed_from)
        if method.control == "hybrid":
            out["hybrid_duration_s"] = self.assets.hybrid_duration()
        if method.planes == "replay":
            out["replay"] = self.assets.replay(workpiece)
        if targets is not None:
            out["target_error"] = targets[workpiece]
        return out

    def save_run(self, rq: str, res: dict) -> None:
        d = self.runs_dir(rq)
        d.mkdir(parents=True, exist_ok=True)
        stem = run_stem(res["method"], res["workpiece"], res["seed"], res.get("train_seed"))
        cloud = res.pop("final_cloud", None)
        if cloud is not None and len(cloud):
            keep = np.random.default_rng(0).permutation(len(cloud))[:4000]
            np.save(d / f"{stem}.cloud.npy", np.asarray(cloud, dtype=np.float32)[np.sort(keep)])
        forces = res.pop("forces", None)
        if forces is not None and len(forces):
            np.save(d / f"{stem}.forces.npy", np.asarray(forces, dtype=np.float32))
        (d / f"{stem}.json").write_text(json.dumps(json_ready(res), indent=1))

    # -- one study
    def study(self, name: str) -> dict:
        study = STUDIES[name]
        targets = self.targets() if study.needs_target else None
        if name == "rq4" and targets is not None:
            # RQ4's "Training WP-T" row is RQ3's Proposed on WP-E2: reuse those runs
            self.execute(STUDIES["rq3"], [key for key in self.plan(study) if key[0] == "proposed"], targets)
            self.execute(study, [key for key in self.plan(study) if key[0] != "proposed"], targets)
        else:
            self.execute(study, self.plan(study), targets)
        runs = self.load_runs(name)
        if name == "rq4":
            runs += [r for r in self.load_runs("rq3") if r["method"] == "proposed" and r["workpiece"] == "WP-E2"]
        # a stale run (only left when --tables-only did not rerun it) is not in the tables
        why = [self.stale(r, targets) for r in runs]
        if any(why):
            self.say(f"[{name}] left out of the tables, stale: "
                     + ", ".join(f"{run_stem(r['method'], r['workpiece'], r['seed'], r.get('train_seed'))}"
                                 .replace("__", "/") + f" ({w})" for r, w in zip(runs, why) if w))
            runs = [r for r, w in zip(runs, why) if not w]
        self.note_tables_wall(name, runs)
        summary = tables_for(study, runs, self.out, targets)
        from . import figures
        figures.for_study(study, runs, self.out, self.runs_dir(name))
        return summary


def tables_for(study: Study, runs: list[dict], out: Path, targets: dict[str, float] | None) -> dict:
    """The study's table as markdown and CSV (ours beside the paper's); returns its figures."""
    cells: dict[str, dict[str, dict]] = {}
    for m in study.methods:
        for w in study.workpieces:
            rs = [r for r in runs if r["method"] == m and r["workpiece"] == w]
            if rs:
                cells.setdefault(m, {})[w] = cell_figures(rs, study.protocol, study.needs_target)
    paper = PAPER.get(study.name, {})
    name = {"rq1": "rq1_final_error", "rq2": "table_simple_grinding", "rq3": "table_all_execution_time",
            "rq4": "table_com_demo"}[study.name]
    lines = [f"# {study.title}", ""]
    csv = ["method,workpiece,reps,execution_time_mean_s,execution_time_std_s,in_limit_pct,in_limit_samples_pct,"
           "final_error_mean_mm2,final_error_std_mm2,initial_error_mm2,ft_max_n,paper_time_s,paper_in_limit_pct,"
           "contact_pct"]
    header = "| method | " + " | ".join(study.workpieces) + " |"
    rule = "|---|" + "---|" * len(study.workpieces)
    if study.name == "rq1":
        lines += ["Final shape error (mm^2, mean +- std), execution time (s) and contact (% of the grinding "
                  "time); the paper gives these only as figures (Fig. shape_error, Fig. result_shape). "
                  + POLICY_NOTE, "",
                  header, rule]
        for m, row in cells.items():
            lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(
                f"{fmt_ms(row[w]['error_mean'], row[w]['error_std'], 3)}{policy_spread(row[w], 'error', 3)} "
                f"({fmt_ms(row[w]['time_mean'], row[w]['time_std'])} s{policy_spread(row[w], 'time', 1)}"
                + (f"; contact {row[w]['contact_pct']:.0f} %" if math.isfinite(row[w]["contact_pct"]) else "") + ")"
                if w in row else "" for w in study.workpieces) + " |")
        lines += ["", "Initial shape error (mm^2): " + ", ".join(
            f"{w} {cells['proposed'][w]['initial_error']:.3f}" for w in study.workpieces
            if 'proposed' in cells and w in cells['proposed'])]
    else:
        dash = ("the target error not reached (ends below)" if study.needs_target
                else "stopped by the force limit")
        lines += [f"Execution time (s, mean +- std; '-': {dash}) ; in-limit force ratio "
                  "(% of the segments in contact); contact (% of the grinding time). Paper values in brackets. "
                  + POLICY_NOTE,
                  "", header, rule]
        for m, row in cells.items():
            entries = []
            for w in study.workpieces:
                if w not in row:
                    entries.append("")
                    continue
                c = row[w]
                p = paper.get(m, {}).get(w)
                ptxt = "" if p is None else f" [{fmt_ms(p[0], p[1]) if p[0] is not None else '-'}; {p[2]}]"
                contact = "" if not math.isfinite(c["contact_pct"]) else f"; contact {c['contact_pct']:.0f}"
                entries.append(f"{fmt_ms(c['time_mean'], c['time_std'])}{policy_spread(c, 'time', 1)}; "
                               f"{c['in_limit_pct']:.0f}{contact}{ptxt}")
            lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(entries) + " |")
        if targets:
            lines += ["", "Target shape error (mm^2, e_f + 0.2 (e_0 - e_f) from RQ1's Proposed): " + ", ".join(
                f"{w} {targets[w]:.3f}" for w in study.workpieces if w in targets)]
    if study.protocol == "loop":
        lines += ["", "Where the time goes (s, mean over the seeds): observation / planning / grinding "
                  "(the segments' durations); the rest is the moves to and from the belt.", "", header, rule]
        for m in cells:
            rs = [r for r in runs if r["method"] == m]
            lines.append(f"| {LABELS.get(m, m)} | " + " | ".join(
                " / ".join(f"{mean_std([r.get(k) for r in rs if r['workpiece'] == w])[0]:.1f}"
                           for k in ("observation_time_s", "planning_time_s", "grinding_time_s"))
                if w in cells[m] else "" for w in study.workpieces) + " |")
    lines += ["", "Ends per cell (seeds 0..): " + "; ".join(
        f"{LABELS.get(m, m)}/{w}: {', '.join(c['ends'])}" for m, row in cells.items() for w, c in row.items())]
    for m, row in cells.items():
        for w, c in row.items():
            p = paper.get(m, {}).get(w)
            csv.append(",".join(str(v) for v in (
                m, w, c["n"], _num(c["time_mean"]), _num(c["time_std"]), _num(c["in_limit_pct"]),
                _num(c["in_limit_samples_pct"]), _num(c["error_mean"]), _num(c["error_std"]),
                _num(c["initial_error"]), _num(c["ft_max"]),
                "" if p is None or p[0] is None else p[0], "" if p is None else p[2], _num(c["contact_pct"]))))
    out.mkdir(parents=True, exist_ok=True)
    (out / f"{name}.md").write_text("\n".join(lines) + "\n")
    (out / f"{name}.csv").write_text("\n".join(csv) + "\n")
    return {"table": name, "cells": cells, "targets": targets}


POLICY_NOTE = ("A learned method's cell pools its policies (one per training seed) over the episode seeds; "
               "'pol sd' is the std of the policies' own means, the training seed's share of the spread.")


def policy_spread(cell: dict, figure: str, digits: int) -> str:
    """' [pol sd X over N]' for a cell of several policies, ' [per policy: -,
    X, Y]' where the pooled figure is '-' but some policy's is not; else ''."""
    if "policies" not in cell:
        return ""
    means = [v if v is not None else math.nan for v in cell[f"policy_{figure}_means"]]
    if not math.isfinite(cell[f"{figure}_mean"]) and any(math.isfinite(v) for v in means):
        # the pooled figure is '-' (one policy's runs did not all get one): each policy's own says which
        return " [per policy: " + ", ".join("-" if not math.isfinite(v) else f"{v:.{digits}f}" for v in means) + "]"
    sd = cell[f"{figure}_policy_std"]
    return f" [pol sd {'-' if not math.isfinite(sd) else f'{sd:.{digits}f}'} over {len(cell['policies'])}]"


def _num(v: float) -> str:
    return "" if v is None or not math.isfinite(v) else f"{v:.4f}"


def training_args(args: argparse.Namespace) -> list[str]:
    """`decompgrind train` arguments of every policy: the experiment's recipe
    and what the command line changes of it."""
    out = list(EXPERIMENT_TRAINING)
    for flag, train_flag in (("hidden", "--hidden"), ("layers", "--layers"), ("epochs", "--epochs"),
                             ("patience", "--patience")):
        if getattr(args, flag) is not None:
            out += [train_flag, str(getattr(args, flag))]
    return out


def wall_by_engine(runs: list[dict]) -> dict:
    """{engine: {"runs": n, "wall_s": total}} of stored runs (runs from before
    the in-process engine say no engine: they are the bus's)."""
    out: dict[str, dict] = {}
    for r in runs:
        e = out.setdefault(r.get("engine", "bus"), {"runs": 0, "wall_s": 0.0})
        e["runs"] += 1
        e["wall_s"] += float(r.get("wall_s") or 0.0)
    return out


def main(argv: list[str]) -> int:
    if argv[:1] == ["lcfa"]:      # the LCFA reliability study over training seeds
        from decompgrind.services.lcfa import reliability
        return reliability.main(argv[1:])
    if argv[:1] == ["robustness"]:      # the imperfections study, a module of its own
        from .robustness import main as robustness_main
        return robustness_main(argv[1:])
    from decompgrind.services.cli import add_settings_args, settings_overrides
    parser = argparse.ArgumentParser(prog="decompgrind experiment", description=__doc__.split("\n\n")[0])
    parser.add_argument("which", choices=("rq1", "rq2", "rq3", "rq4", "all"))
    parser.add_argument("--reps", type=int, default=3, help="repetitions per method and workpiece (seeds 0..N-1)")
    parser.add_argument("--out", default=str(REPO_ROOT / "results"), help="tables, figures and runs go here")
    parser.add_argument("--models", default=str(REPO_ROOT / "models"), help="trained policies and demonstrations")
    parser.add_argument("--fresh", action="store_true", help="discard the stored runs of the chosen studies first")
    parser.add_argument("--methods", help="comma-separated subset of the studies' methods")
    parser.add_argument("--workpieces", help="comma-separated subset of the studies' workpieces")
    parser.add_argument("--seeds", help="comma-separated subset of the seeds 0..reps-1 to run (to split the "
                        "repetitions over processes or hosts writing into one results folder)")
    parser.add_argument("--hidden", type=int, help="LSTM units per layer for training (default: lcfa's setting)")
    parser.add_argument("--layers", type=int, help="LSTM layers for training")
    parser.add_argument("--epochs", type=int, help="maximum training epochs")
    parser.add_argument("--patience", type=int, help="early stopping: epochs without a better validation loss")
    parser.add_argument("--train-seeds", default="0-2",
                        help="training seeds: one policy per seed and training set, each run on every episode "
                             "seed, so learned rows show the training seed's spread (default 0-2)")
    parser.add_argument("--log-dir", help="service logs")
    parser.add_argument("--tables-only", action="store_true",
                        help="rebuild the tables and figures from the stored runs; run and train nothing")
    parser.add_argument("--force", action="store_true",
                        help="run policies whose stored closed-loop evaluation failed")
    add_settings_args(parser)
    from decompgrind.services.engine.engine import add_engine_arg, check_engine_args
    add_engine_arg(parser)
    parser.add_argument("--jobs", type=int, default=1,
                        help="--engine inprocess: episodes side by side, one engine per worker process "
                             "(default 1; this machine has %d cores)" % available_cores())
    args = parser.parse_args(argv)
    check_engine_args(parser, args)
    if args.jobs < 1 or (args.jobs > 1 and args.engine != "inprocess"):
        parser.error("--jobs N > 1 needs --engine inprocess (a process set runs one episode at a time)")
    try:
        only_seeds = tuple(int(v) for v in args.seeds.split(",")) if args.seeds else ()
    except ValueError:
        parser.error(f"--seeds {args.seeds!r}: comma-separated integers expected")
    if any(not 0 <= s < args.reps for s in only_seeds):
        parser.error(f"--seeds {args.seeds!r}: each seed must be in 0..{args.reps - 1} (--reps {args.reps})")
    from decompgrind.services.lcfa.reliability import parse_seeds
    try:
        train_seeds = tuple(parse_seeds(args.train_seeds))
    except ValueError:
        train_seeds = ()
    if not train_seeds or any(t < 0 for t in train_seeds):
        parser.error(f"--train-seeds {args.train_seeds!r}: e.g. 0-2 or 0,3,5")
    say = lambda text: print(text, file=sys.stderr, flush=True)
    train_args = training_args(args)
    clock = args.clock or "lockstep"
    overrides = [o for o in settings_overrides(args) if not o.startswith("clock=")]
    assets = Assets(Path(args.models), clock=clock, train_args=train_args, overrides=overrides, log=say,
                    log_dir=Path(args.log_dir) if args.log_dir else None, engine=args.engine)
    exp = Experiment(out=Path(args.out), assets=assets, reps=args.reps, clock=clock, overrides=overrides,
                     log_dir=Path(args.log_dir) if args.log_dir else None,
                     only_methods=tuple(args.methods.split(",")) if args.methods else (),
                     only_workpieces=tuple(args.workpieces.split(",")) if args.workpieces else (),
                     only_seeds=only_seeds, say=say,
                     tables_only=args.tables_only, engine=args.engine, jobs=args.jobs, force=args.force,
                     train_seeds=train_seeds)
    # RQ2 first: it needs one policy and the shortest episodes; RQ3 and RQ4 need RQ1's Proposed runs
    which = ["rq2", "rq1", "rq3", "rq4"] if args.which == "all" else [args.which]
    if args.fresh:
        for rq in which:
            for p in exp.runs_dir(rq).glob("*"):
                p.unlink()
    started = time.monotonic()
    summary = {}
    try:
        for rq in which:
            say(f"== {STUDIES[rq].title}")
            summary[rq] = exp.study(rq)
    except AssetError as exc:
        print(f"decompgrind experiment: {exc}", file=sys.stderr)
        return 2
    summary_file = exp.out / "summary.json"
    old = json.loads(summary_file.read_text()) if summary_file.exists() else {}
    old.update(json_ready(summary))
    from decompgrind.shared.provenance import git_commit
    # per study: the latest invocation's engine and wall time (studies not run now keep theirs)
    studies = {**old.get("_meta", {}).get("studies", {}), **exp.timing}
    old["_meta"] = {"reps": args.reps, "clock": clock, "engine": args.engine, "jobs": args.jobs,
                    "overrides": overrides, "train_args": train_args, "train_seeds": list(train_seeds),
                    "git_commit": git_commit(), "code": str(REPO_ROOT), "wall_s": time.monotonic() - started,
                    "studies": json_ready(studies)}
    summary_file.write_text(json.dumps(old, indent=1))
    for rq, t in exp.timing.items():
        line = f"[{rq}] {t['episodes']} episodes on the {t['engine']} engine: {t['wall_s']:.1f} s wall"
        ref = t.get("stored_results", {})
        line += "".join(f"; stored in {ref['dir']}: {v['runs']} of the same on the {e} engine, {v['wall_s']:.1f} s"
                        for e, v in ref.items() if e != "dir")
        say(line)
    say(f"done in {(time.monotonic() - started) / 60:.1f} min; tables and figures in {exp.out}")
    return 0
