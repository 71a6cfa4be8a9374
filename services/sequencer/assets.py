"""What the methods need besides the cell, made from simulated demonstrations
and cached under models/:

- a trained LCFA policy per training set (methods.TRAINING_SETS):
  ``models/lcfa-<set>-<hash of its provenance>.pt``, trained by
  ``decompgrind train`` with the one recipe (train's defaults) on the MCAP
  recordings in ``models/demos/<set>/``, found again by its provenance
  (set, recipe, training settings, the recordings' sha256);
- the hybrid baselines' duration per plane: the mean demonstrated time per
  plane of the WP-T demonstrations;
- the demonstration speeds of Demo-Speed-1/2: the follower's mean normal
  speed in contact during the WP-T1 / WP-T2 demonstrations
  (``models/demo-speeds.json``);
- the demonstration BCIL replays on each WP-E: the plane sequence and the
  per-plane durations of a continuous demonstration
  (``models/demos/wp-e-continuous/<WP>.json``).

Demonstrations are episodes of the sequencer with the (simulated)
demonstrator on the leader, recorded by the recorder, one file per episode:

- WP-T (the paper's LCFA data): the single protocol with the
  ``demonstrate`` method: the target plane once, 5 times on each of WP-T1
  and WP-T2 (about 5-6 s each), the requests of ``decompgrind collect``;
- continuous whole-workpiece demonstrations (BCIL): ``demonstrate-faces``
  with the faces in the order a person grinds them, the requests of
  ``decompgrind collect --continuous``;
- GCSP-segmented WP-E1 demonstrations (RQ4): ``demonstrate`` in the loop,
  two planes per episode, until the demonstrated grinding time matches the
  WP-T set's ("total number of training steps comparable").

Every demonstration runs on the perturbed belt of ``collect --perturb 0.3``
(DEMO_PERTURB). Each artefact records what made it (seeds, settings, files)
next to it.
"""
from __future__ import annotations

import copy
import hashlib
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from decompgrind.services.lcfa.collect import perturbation
from decompgrind.shared.settings import REPO_ROOT

from .runner import CellSession, RunFailed

BIN = Path(sys.executable).with_name("decompgrind")
WP_T = ("WP-T1", "WP-T2")
WP_E = ("WP-E1", "WP-E2", "WP-E3")
CONTACT_N = 0.3          # normal force that counts as contact (the controller's contact_n)
# Every demonstration is made on a belt whose grit wanders by 30 % at 1 Hz
# (`decompgrind collect --perturb 0.3`): on a steady belt the demonstrator
# hardly corrects the force and a policy learns too little of the feedback
# from F_T (docs/lcfa.md, "Closed loop").
DEMO_PERTURB = 0.3


class AssetError(RuntimeError):
    pass


def demo_record(res: dict) -> dict:
    """What a demonstration set keeps of each episode's result (episodes.json)."""
    return {k: res[k] for k in ("id", "workpiece", "method", "seed", "protocol", "end", "grinding_time_s",
                                "execution_time_s", "final_error", "initial_error", "segments")}


# The demonstrations behind each training set: (workpiece, kind) pairs.
SOURCES: dict[str, list[tuple[str, str]]] = {
    "wp-t": [(w, "single") for w in WP_T],
    "wp-e1": [("WP-E1", "continuous")],
    "wp-e-all": [(w, "continuous") for w in WP_E],
    "wp-e1-gcsp": [("WP-E1", "gcsp")],
}
# Training arguments of one set on top of the experiment's. A continuous
# demonstration is ~300 s, three quarters of it the controller's moves
# between faces: they are inputs but not targets (--demonstrated-only;
# trained on them, the BCIL policy imitated the moves and never made
# contact), and one decimation phase keeps a BCIL training on 2 CPU cores
# within about half an hour. The single-plane sets keep every tick: with
# --demonstrated-only the WP-T policy stopped 0.05 mm short of WP-S1's
# plane (docs/lcfa.md). The GCSP-segmented set (RQ4) fits its data worse
# than WP-T's (validation loss 0.56 against the mean predictor's 1.12;
# WP-T's 0.15) and that is not the 40-epoch cap: it stops early (best
# epoch 27 of 37; docs/results.md, RQ4).
SET_TRAINING: dict[str, list[str]] = {
    # the policies Proposed runs: judged in closed loop, restarted from another
    # initialisation when no checkpoint reproduces the demonstrations (train --inits)
    # (RQ4's Training WP-E the same way, on its own training part, so that
    # neither side of RQ4 gets a selection the other has not)
    "wp-t": ["--inits", "3"],
    "wp-e1": ["--phases", "1", "--demonstrated-only"],
    "wp-e-all": ["--phases", "1", "--demonstrated-only"],
    "wp-e1-gcsp": ["--demonstrated-only", "--inits", "3", "--eval-workpieces", "WP-E1"],
}


def demo_speed_from_states(follower_z: np.ndarray, contact_n: float = CONTACT_N) -> tuple[float, float]:
    """Mean normal speed (mm/s) of the follower while in contact, and the
    contact time (s), from 1 kHz follower states z = [x0, x1, dx0, dx1, f0, f1]
    (f0 = -F_N in contact)."""
    z = np.asarray(follower_z, dtype=float).reshape(-1, 6)
    contact = -z[:, 4] > contact_n
    if not contact.any():
        return 0.0, 0.0
    return float(z[contact, 2].mean() * 1000.0), float(contact.sum()) / 1000.0


class Assets:
    def __init__(self, root: Path, *, clock: str = "lockstep", demos_per_workpiece: int = 5,
                 continuous_demos: int = 2, perturb: float = DEMO_PERTURB, train_args: list[str] | None = None,
                 overrides: list[str] | None = None, log: Callable[[str], None] = print,
                 log_dir: Path | None = None, tag: str = "", engine: str = "bus"):
        self.root = Path(root)
        self.engine = engine        # bus | inprocess: where demonstrations are collected (services/engine)
        self.clock = clock
        self.demos_per_workpiece = demos_per_workpiece
        self.continuous_demos = continuous_demos
        self.perturb = perturb
        self.train_args = list(train_args or [])
        self.overrides = list(overrides or [])
        self.log = log
        self.log_dir = log_dir
        self.tag = tag              # models trained with other arguments get their own files

    def with_train_args(self, extra: list[str]) -> "Assets":
        """The same assets, their policies trained with ``extra`` after the
        recipe (e.g. another --seed): other provenance, other files."""
        other = copy.copy(self)
        other.train_args = [*self.train_args, *extra]
        return other

    # -- paths
    def recipe(self, training_set: str) -> list[str]:
        """The `decompgrind train` arguments of a training set's policy: the
        one recipe (train's defaults, lcfa.train settings) plus what this
        Assets changes of it and what the set needs."""
        return [*self.train_args, *SET_TRAINING.get(training_set, [])]

    def provenance(self, training_set: str) -> dict:
        """What decides a cached policy: the set, the recipe, the training
        settings in force and the demonstrations (by content)."""
        from decompgrind.shared.provenance import sha256_file
        from decompgrind.shared import settings as settings_mod
        files = []
        for workpiece, kind in SOURCES[training_set]:
            files += self.recordings(workpiece, kind)
        lc = settings_mod.load("lcfa", None, [])["lcfa"]
        return {"set": training_set, "recipe": self.recipe(training_set),
                "settings": {k: lc[k] for k in ("hidden", "layers", "window", "decimation", "train")},
                "recordings": sorted(sha256_file(f) for f in files)}

    def model_path(self, training_set: str) -> Path:
        """The cached policy's file: named after the hash of its provenance,
        so a policy is found by what made it, not by a name."""
        key = hashlib.sha256(json.dumps(self.provenance(training_set), sort_keys=True).encode()).hexdigest()[:12]
        return self.root / f"lcfa-{training_set}-{key}{self.tag}.pt"

    def collected(self, training_set: str) -> bool:
        """Whether the set's demonstrations are at hand (no collection needed)."""
        return all((self.demo_dir(f"{w}-{k}") / "episodes.json").exists() for w, k in SOURCES[training_set])

    def hybrid_duration(self) -> float:
        """CSP-Hyb / Rand-Hyb grind each plane for the mean demonstrated time
        per plane of the training set (the WP-T demonstrations; docs/calibration.md)."""
        times = [float(r["grinding_time_s"]) for w in WP_T for r in self.demonstrations(w, "single")]
        times = [t for t in times if t > 0]
        if not times:
            raise AssetError("no demonstrated grinding time in the WP-T demonstrations: cannot set the hybrid duration")
        return float(np.mean(times))

    def demo_dir(self, name: str) -> Path:
        return self.root / "demos" / name

    # -- collection
    def _cell(self, out_dir: Path, services: list[str] | None = None) -> CellSession:
        from decompgrind.services.engine.engine import cell_class
        out_dir.mkdir(parents=True, exist_ok=True)
        overrides = self.overrides + perturbation(self.perturb) + [f'recorder.dir="{out_dir.resolve()}"',
                                                                   f'recorder.prefix="{out_dir.name}"']
        return cell_class(self.engine)(clock=self.clock, record=True, log_dir=self.log_dir, services=services,
                                       overrides=overrides)

    def _collect(self, name: str, runs: list[tuple[str, str, int, str, dict]], services: list[str] | None = None) -> list[dict]:
        """Run demonstration episodes (workpiece, method, seed, protocol, options)
        with the recorder writing into demos/<name>/; returns their results."""
        out_dir = self.demo_dir(name)
        done_file = out_dir / "episodes.json"
        if done_file.exists():
            return json.loads(done_file.read_text())
        for stale in out_dir.glob("*.mcap"):
            stale.unlink()
        results = []
        started = time.monotonic()
        with self._cell(out_dir, services) as cell:
            for i, (wp, method, seed, protocol, options) in enumerate(runs):
                self.log(f"[collect {name} {i + 1}/{len(runs)}] {method} on {wp}, seed {seed} ...")
                try:
                    res = cell.run(wp, method, seed, protocol, options)
                except RunFailed as exc:
                    raise AssetError(f"demonstration {method} on {wp} (seed {seed}) failed: {exc}") from None
                if not res["ok"]:
                    raise AssetError(f"demonstration {method} on {wp} (seed {seed}) ended: {res['end']}")
                results.append(demo_record(res))
        self.log(f"[collect {name}] {len(runs)} demonstrations in {time.monotonic() - started:.0f} s wall")
        done_file.write_text(json.dumps(results, indent=1))
        return results

    def demonstrations(self, workpiece: str, kind: str) -> list[dict]:
        if kind in ("single", "continuous"):
            # the same requests `decompgrind collect` makes (lcfa/collect.py)
            from decompgrind.services.lcfa import collect
            continuous = kind == "continuous"
            reqs = collect.plan([workpiece], self.continuous_demos if continuous else self.demos_per_workpiece,
                                continuous, 0)
            runs = [(r["workpiece"], r["method"], r["seed"], r["protocol"], r.get("options") or {}) for r in reqs]
            return self._collect(f"{workpiece}-{kind}", runs, collect.services_for(continuous))
        if kind == "gcsp":
            return self._collect_gcsp(workpiece)
        raise AssetError(f"unknown demonstration kind {kind!r}")

    def _collect_gcsp(self, workpiece: str) -> list[dict]:
        """GCSP-segmented demonstrations: two planes per episode, more
        episodes (seeds) until the demonstrated grinding time reaches the
        WP-T set's."""
        budget = sum(r["grinding_time_s"] for w in WP_T for r in self.demonstrations(w, "single"))
        name = f"{workpiece}-gcsp"
        out_dir = self.demo_dir(name)
        done_file = out_dir / "episodes.json"
        if done_file.exists():
            return json.loads(done_file.read_text())
        results, total, seed = [], 0.0, 0
        # each episode's grinding time is known only after it ran: collect one
        # at a time into the same folder, stop when the budget is met
        with self._cell(out_dir) as cell:
            while total < budget and seed < 20:
                self.log(f"[collect {name}] demonstrate on {workpiece} (GCSP planes), seed {seed}: "
                         f"{total:.1f} of {budget:.1f} s demonstrated ...")
                try:
                    res = cell.run(workpiece, "demonstrate", seed, "loop", {"max_updates": 1})
                except RunFailed as exc:
                    raise AssetError(f"demonstration on {workpiece} (seed {seed}) failed: {exc}") from None
                if not res["ok"]:
                    raise AssetError(f"demonstration on {workpiece} (seed {seed}) ended: {res['end']}")
                results.append(demo_record(res))
                total += res["grinding_time_s"]
                seed += 1
        done_file.write_text(json.dumps(results, indent=1))
        return results

    def recordings(self, workpiece: str, kind: str) -> list[Path]:
        """The episode files of a demonstration set (the recorder names each
        after its episode; the files between episodes hold no demonstration)."""
        d = self.demo_dir(f"{workpiece}-{kind}")
        files = []
        for res in self.demonstrations(workpiece, kind):
            found = sorted(d.glob(f"*{res['id']}*.mcap"))
            if not found:
                raise AssetError(f"{d}: no recording of episode {res['id']}")
            files += found
        return files

    # -- training
    def model(self, training_set: str, retrain: bool = False) -> Path:
        if training_set not in SOURCES:
            raise AssetError(f"unknown training set {training_set!r}; known: {', '.join(SOURCES)}")
        path = self.model_path(training_set)
        provenance = self.provenance(training_set)
        info_file = path.with_suffix(".json")
        if path.exists() and info_file.exists() and not retrain:
            if json.loads(info_file.read_text()).get("provenance") == provenance:
                return path
        files = []
        for workpiece, kind in SOURCES[training_set]:
            files += self.recordings(workpiece, kind)
        cmd = [str(BIN), "train", "--out", str(path), "--json", "--quiet", *self.recipe(training_set)]
        from decompgrind.services.lcfa.train import resume_file
        if resume_file(path).exists() and not retrain:
            cmd.append("--resume")   # an interrupted training of this very policy goes on where it stopped
        if training_set != "wp-t" and "--eval-workpieces" not in cmd:
            # the closed-loop check is the single-plane protocol of the policies
            # Proposed runs; BCIL's whole-workpiece policies are not judged by it
            cmd += ["--no-eval"]
        else:
            cmd += ["--eval-engine", self.engine]   # where it is judged; not part of the provenance (same figures)
        for f in files:
            cmd += ["--recordings", str(f)]
        self.log(f"[train {training_set}] {' '.join(cmd[1:])}")
        started = time.monotonic()
        proc = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True)
        # 3: trained, but no checkpoint passed the closed-loop evaluation; the
        # policy is kept with its failed figures (grind refuses it unless forced)
        if proc.returncode not in (0, 3) or not proc.stdout.strip():
            raise AssetError(f"training {training_set} failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
        info = json.loads(proc.stdout.strip().splitlines()[-1])
        info["wall_s"] = time.monotonic() - started
        info["provenance"] = provenance
        info_file.write_text(json.dumps(info, indent=1))
        self.log(f"[train {training_set}] {path.name}: val loss {info.get('val_loss', float('nan')):.4g} "
                 f"({info.get('val_vs_mean', float('nan')):.0f}x below the mean predictor) in {info['wall_s']:.0f} s")
        return path

    # -- Demo-Speed
    def demo_speed(self, workpiece: str) -> float:
        speeds_file = self.root / "demo-speeds.json"
        table = json.loads(speeds_file.read_text()) if speeds_file.exists() else {}
        if workpiece not in table:
            from decompgrind.services.lcfa.dataset import read_recording
            self.demonstrations(workpiece, "single")
            per_demo = []
            for path in self.recordings(workpiece, "single"):
                for ep in read_recording(path).episodes:
                    speed, contact_s = demo_speed_from_states(ep.follower_z)
                    if contact_s > 0:
                        per_demo.append((speed, contact_s))
            if not per_demo:
                raise AssetError(f"no contact in the {workpiece} demonstrations: cannot measure their speed")
            speeds = np.array([s for s, _ in per_demo])
            table[workpiece] = {"speed_mm_s": float(speeds.mean()), "std_mm_s": float(speeds.std()),
                                "demos": len(per_demo), "contact_s": [c for _, c in per_demo]}
            self.root.mkdir(parents=True, exist_ok=True)
            speeds_file.write_text(json.dumps(table, indent=1))
            self.log(f"[demo speed] {workpiece}: {table[workpiece]['speed_mm_s']:.3f} mm/s over {len(per_demo)} demos")
        return float(table[workpiece]["speed_mm_s"])

    # -- BCIL replay
    def replay(self, workpiece: str) -> list[list[float]]:
        """[theta, psi, x, duration_s] per plane of the first continuous
        demonstration of this workpiece."""
        demos = self.demonstrations(workpiece, "continuous")
        first = demos[0]
        return [[*s["plane"], float(s["figures"]["duration_s"])] for s in first["segments"]
                if float(s["figures"].get("duration_s", 0.0)) > 0]
