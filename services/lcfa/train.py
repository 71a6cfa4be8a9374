"""`decompgrind train`: fit the LCFA policy to demonstrations (window_imitation).

Least squares on the next leader state, each of its 6 numbers in units of
its spread in the training data. The policy is stateful (one LSTM step per
20 Hz tick), so training runs each sequence from its start with the state
carried across windows of n steps and the gradient truncated at window
boundaries (truncated back-propagation through time): the n-step window of
(window_imitation) is what the gradient sees, the state is what the served
policy carries. Early stopping on the validation loss (held-out episodes);
the best epoch's weights are saved.
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from decompgrind.shared import settings as settings_mod

from .dataset import Dataset, DatasetError, Sequence, build_dataset, expand
from .model import (Architecture, CheckpointError, LCFANet, Normalization, load_checkpoint, predict_zl, read_evaluation,
                    save_checkpoint)
from .step import resolve_device
from .stream import MIRROR


@dataclass
class TrainConfig:
    window: int = 20
    epochs: int = 300
    lr: float = 1e-3
    batch: int = 16
    patience: int = 30
    grad_clip: float = 1.0
    seed: int = 0
    device: str = "auto"
    shift_mm: float = 0.0     # random offset of the normal position per sequence (see shift_positions)
    input_noise: float = 0.0  # Gaussian noise on the inputs, in units of each input's spread


@dataclass
class TrainResult:
    net: LCFANet
    best_epoch: int
    epochs_run: int
    val_loss: float
    train_loss: float
    baselines: dict[str, float]
    stopped_early: bool
    seconds: float
    history: list[dict] = field(default_factory=list)
    val_rmse: list[float] = field(default_factory=list)   # per number of z_l, physical units
    val_loss_per_number: list[float] = field(default_factory=list)   # the loss of each number of z_l
    last_state: dict | None = None     # the last epoch's weights (a second candidate for the closed loop)


class Padded:
    """Sequences padded into (B, T, 6) tensors with a mask of valid targets."""

    def __init__(self, seqs: list[Sequence], norm: Normalization, device: torch.device):
        t_max = max(len(s.inputs) for s in seqs)
        n = len(seqs)
        z_f = np.zeros((n, t_max, 6))
        z_l = np.zeros((n, t_max, 6))
        mask = np.zeros((n, t_max), dtype=bool)
        for k, s in enumerate(seqs):
            t = len(s.inputs)
            z_f[k, :t] = s.inputs
            ok = np.isfinite(s.targets).all(axis=1)
            z_l[k, :t][ok] = s.targets[ok]
            mask[k, :t] = ok
        as_t = lambda a: torch.as_tensor(a, dtype=torch.float32, device=device)
        self.x = as_t((z_f - norm.in_mean) / norm.in_std)
        self.z_f = as_t(z_f)
        self.z_l = as_t(z_l)
        self.mask = torch.as_tensor(mask, device=device)
        self.n, self.t_max = n, t_max


class Loss:
    """Mean over valid steps of sum_i ((z_l_hat_i - z_l_i) / zl_std_i)^2 / 6."""

    def __init__(self, norm: Normalization, device: torch.device):
        self.norm = norm
        self.inv = torch.as_tensor(1.0 / norm.zl_std, dtype=torch.float32, device=device)

    def sums(self, net_out, z_f, z_l, mask) -> tuple[torch.Tensor, int]:
        pred = predict_zl(net_out, z_f, self.norm)
        err = ((pred - z_l) * self.inv) ** 2
        err = err.mean(-1) * mask
        return err.sum(), int(mask.sum())


def shift_positions(x: torch.Tensor, z_f: torch.Tensor, z_l: torch.Tensor, norm: Normalization, shift_m: float,
                    rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Move each sequence along the normal axis by a random offset, follower
    and leader alike. Contact physics does not depend on where along X the
    belt is met, but a workpiece's height does: without this the policy can
    tell the training workpieces apart by the absolute position alone and
    applies the force it learned for one to any part of that height."""
    offset = torch.as_tensor(rng.uniform(-shift_m, shift_m, size=(x.shape[0], 1)), dtype=x.dtype, device=x.device)
    x, z_f, z_l = x.clone(), z_f.clone(), z_l.clone()
    x[:, :, 0] += offset / float(norm.in_std[0])
    z_f[:, :, 0] += offset
    z_l[:, :, 0] += offset
    return x, z_f, z_l


def evaluate(net: LCFANet, data: Padded, loss: Loss) -> float:
    net.eval()
    with torch.no_grad():
        out, _ = net(data.x)
        total, count = loss.sums(out, data.z_f, data.z_l, data.mask)
    return float(total) / max(count, 1)


def baseline_losses(ds: Dataset, seqs: list[Sequence]) -> dict[str, float]:
    """Trivial predictors in the loss's units: the training mean of z_l; the
    bilateral mirror of the current follower state (z_l = MIRROR z_f); and
    the two combined as the network's skip does (mirror on the numbers it
    explains, training mean elsewhere: the policy with a silent network)."""
    z_f = np.concatenate([s.inputs for s in seqs])
    z_l = np.concatenate([s.targets for s in seqs])
    ok = np.isfinite(z_l).all(axis=1)
    z_f, z_l = z_f[ok], z_l[ok]
    train_mean = np.concatenate([s.targets for s in ds.train])
    train_mean = train_mean[np.isfinite(train_mean).all(axis=1)].mean(0)
    score = lambda pred: float((((pred - z_l) / ds.norm.zl_std) ** 2).mean())
    return {"mean": score(np.broadcast_to(train_mean, z_l.shape)), "mirror": score(MIRROR * z_f),
            "skip": score(predict_zl(np.zeros_like(z_f), z_f, ds.norm))}


@dataclass
class Snapshot:
    """Where a training is after an epoch: everything ``--resume`` needs to go
    on exactly as if it had not stopped (weights, optimiser, both random
    generators, the best epoch so far, the history)."""
    epoch: int
    improved: bool                 # this epoch is the best so far
    net: LCFANet
    state: dict                    # the resume state (torch.save-able, weights_only)


def train_policy(ds: Dataset, arch: Architecture, cfg: TrainConfig,
                 progress: Callable[[dict], None] | None = None,
                 on_epoch: Callable[[Snapshot], None] | None = None, resume: dict | None = None) -> TrainResult:
    device = torch.device(resolve_device(cfg.device))
    # oneDNN's per-call set-up costs more than a small LSTM's arithmetic on CPU
    # (5x slower at 32 units, faster at 512): use it only where it pays
    onednn = torch.backends.mkldnn.enabled
    torch.backends.mkldnn.enabled = onednn and (device.type != "cpu" or arch.hidden >= 256)
    try:
        return _train(ds, arch, cfg, device, progress, on_epoch, resume)
    finally:
        torch.backends.mkldnn.enabled = onednn


def _train(ds: Dataset, arch: Architecture, cfg: TrainConfig, device: torch.device,
           progress: Callable[[dict], None] | None, on_epoch: Callable[[Snapshot], None] | None = None,
           resume: dict | None = None) -> TrainResult:
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    net = LCFANet(arch).to(device)
    loss = Loss(ds.norm, device)
    train = Padded(ds.train, ds.norm, device)
    val_seqs = ds.val or ds.train   # one episode only: no held-out data, say so in the result
    val = Padded(val_seqs, ds.norm, device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    best = (math.inf, 0, copy.deepcopy(net.state_dict()))
    history = []
    started = time.monotonic()
    stale = 0
    epoch = first = 0
    if resume is not None:
        net.load_state_dict(resume["net"])
        opt.load_state_dict(resume["optimizer"])
        rng.bit_generator.state = _plain_rng_state(resume["numpy_rng"])
        torch.set_rng_state(resume["torch_rng"])
        best = (float(resume["best_val_loss"]), int(resume["best_epoch"]), resume["best_net"])
        history, stale, first = list(resume["history"]), int(resume["stale"]), int(resume["epoch"])
        started -= float(history[-1]["elapsed_s"]) if history else 0.0
        epoch = first
    for epoch in range(first + 1, cfg.epochs + 1):
        if stale >= cfg.patience:      # a resumed training that had already stopped
            epoch -= 1
            break
        net.train()
        total, count = 0.0, 0
        for batch in np.array_split(rng.permutation(train.n), math.ceil(train.n / cfg.batch)):
            idx = torch.as_tensor(batch, device=device)
            x, z_f, z_l, mask = train.x[idx], train.z_f[idx], train.z_l[idx], train.mask[idx]
            if cfg.shift_mm > 0:
                x, z_f, z_l = shift_positions(x, z_f, z_l, ds.norm, cfg.shift_mm * 1e-3, rng)
            if cfg.input_noise > 0:
                x = x + cfg.input_noise * torch.randn_like(x)
            state = None
            for t0 in range(0, train.t_max, cfg.window):
                sl = slice(t0, t0 + cfg.window)
                if not bool(mask[:, sl].any()):
                    continue
                out, state = net(x[:, sl], state)
                err, n = loss.sums(out, z_f[:, sl], z_l[:, sl], mask[:, sl])
                opt.zero_grad(set_to_none=True)
                (err / max(n, 1)).backward()
                torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
                opt.step()
                state = tuple(s.detach() for s in state)   # truncate the gradient at the window
                total += float(err.detach())
                count += n
        train_loss = total / max(count, 1)
        val_loss = evaluate(net, val, loss)
        if val_loss < best[0]:
            best = (val_loss, epoch, copy.deepcopy(net.state_dict()))
            stale = 0
        else:
            stale += 1
        row = {"epoch": epoch, "epochs": cfg.epochs, "train_loss": train_loss, "val_loss": val_loss,
               "best_val_loss": best[0], "best_epoch": best[1], "elapsed_s": time.monotonic() - started}
        history.append(row)
        if progress:
            progress(row)
        if on_epoch is not None:
            on_epoch(Snapshot(epoch, stale == 0, net, {
                "epoch": epoch, "net": net.state_dict(), "optimizer": opt.state_dict(),
                "numpy_rng": rng.bit_generator.state, "torch_rng": torch.get_rng_state(),
                "best_val_loss": best[0], "best_epoch": best[1], "best_net": best[2],
                "history": history, "stale": stale}))
        if stale >= cfg.patience:
            break
    last_state = copy.deepcopy(net.state_dict())
    net.load_state_dict(best[2])
    net.eval()
    rmse, per_number = _val_errors(net, val, ds.norm)
    return TrainResult(net=net.cpu(), best_epoch=best[1], epochs_run=epoch, val_loss=best[0],
                       train_loss=history[best[1] - 1]["train_loss"] if best[1] else math.nan,
                       baselines=baseline_losses(ds, val_seqs), stopped_early=epoch < cfg.epochs,
                       seconds=time.monotonic() - started, history=history, val_rmse=rmse,
                       val_loss_per_number=per_number,
                       last_state={k: v.cpu() for k, v in last_state.items()})


def resume_file(out: Path) -> Path:
    """Where a training keeps what --resume needs: beside its checkpoint."""
    return out.with_name(out.stem + ".train.pt")


def _save_state(path: Path, state: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def load_resume(path: Path, identity: dict) -> dict:
    """The saved state of an unfinished training on the same data, network
    and settings; ValueError says what differs."""
    if not path.is_file():
        raise ValueError(f"{path}: no training to resume (it finished, or never saved an epoch)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:   # a damaged file: torch raises many types
        raise ValueError(f"{path}: unreadable ({type(exc).__name__})") from None
    saved = state.get("identity") if isinstance(state, dict) else None
    if not isinstance(saved, dict):
        raise ValueError(f"{path}: not a training state")
    for key in ("architecture", "recordings", "settings"):
        if saved.get(key) != identity[key]:
            what = "the recordings" if key == "recordings" else f"the {key}"
            raise ValueError(f"{path}: {what} differ from this run's; resume with the same arguments")
    return state


def init_seed(seed: int, i: int) -> int:
    """The seed of the seed's i-th further initialisation (i >= 1): far from
    every training seed a user would pass (0..9, 0..999)."""
    return seed + 1_000_003 * i


def candidates_of(out_path: Path, result: TrainResult, ds: Dataset, settings_used: dict, training: dict,
                  init: int) -> list[tuple[str, Path]]:
    """One initialisation's checkpoints to judge in closed loop: its best
    validation loss, then its last epoch's weights (when they differ), each
    in a file of its own beside --out."""
    stem = f"{out_path.stem}.init{init}"
    suffix = f", initialisation {init + 1}" if init else ""
    best = out_path.with_name(stem + ".best.pt")
    save_checkpoint(best, result.net, ds.norm, ds.output_lo, ds.output_hi, settings_used, ds.recordings, training)
    out = [("best validation loss" + suffix, best)]
    if result.last_state is not None and result.epochs_run != result.best_epoch:
        net = LCFANet(result.net.arch)
        net.load_state_dict(result.last_state)
        last = out_path.with_name(stem + ".last.pt")
        save_checkpoint(last, net, ds.norm, ds.output_lo, ds.output_hi, settings_used, ds.recordings,
                        {**training, "epoch": result.epochs_run, "val_loss": result.history[-1]["val_loss"]})
        out.append((f"last epoch ({result.epochs_run}){suffix}", last))
    return out


def judge(candidates: list[tuple[str, Path]], parts: list[str], demonstrated: dict[str, float],
          demonstrated_fn: dict[str, float], engine: str, say: Callable[[str], None]) -> list[tuple[str, Path, dict]]:
    """Each candidate's closed-loop evaluation, in order, until one passes
    (reaches the plane, in contact, under the limit on every part) and
    grinds the parts it was shown with the forces it was shown there."""
    from .evaluate import evaluate, reproduces_demonstrations
    from .model import store_evaluation
    tried = []
    for label, path in candidates:
        say(f"closed-loop evaluation of the {label} checkpoint on {', '.join(parts)} ...")
        evaluation = evaluate(path, parts, [0], engine=engine, say=say)
        evaluation["candidate"] = label
        evaluation["reproduces_demonstrations"] = reproduces_demonstrations(evaluation, demonstrated, demonstrated_fn)
        store_evaluation(path, evaluation)
        tried.append((label, path, evaluation))
        if evaluation["passed"] and evaluation["reproduces_demonstrations"]["holds"]:
            break
    return tried


def choose(tried: list[tuple[str, Path, dict]]) -> tuple[str, Path, dict]:
    """The first candidate that passes and reproduces the demonstrations;
    else the first that passes; else the first (marked failed)."""
    for want in (lambda e: e["passed"] and e["reproduces_demonstrations"]["holds"], lambda e: e["passed"]):
        for item in tried:
            if want(item[2]):
                return item
    return tried[0]


def train_and_select(ds: Dataset, arch: Architecture, tcfg: TrainConfig, inits: int, out_path: Path,
                     settings_used: dict, training_of: Callable[[TrainResult], dict],
                     train_fn: Callable[[TrainConfig, int], TrainResult],
                     judge_fn: Callable[[list[tuple[str, Path]]], list[tuple[str, Path, dict]]] | None,
                     say: Callable[[str], None], earlier: list[dict] | None = None,
                     on_init: Callable[[int, list[dict]], None] | None = None,
                     ) -> tuple[TrainResult, dict | None, list[dict], int]:
    """Train initialisation after initialisation of the seed (same split)
    until one gives a checkpoint that passes the closed-loop check and
    reproduces the demonstrations (``judge_fn``; at most ``inits``), keep
    the chosen one at ``out_path``. Without a judge (``--no-eval``) there is
    no failure to restart on: the first initialisation is kept. Returns the
    kept result, its evaluation, what each initialisation gave, and the
    exit code (3: no checkpoint passed).

    ``earlier``: the log of initialisations already trained and judged (a
    resumed training's); their candidates are read back from their files
    and the loop goes on with the next. ``on_init(i, log)`` is told before
    initialisation i trains, so the resume state can name it."""
    tried: list[tuple[str, Path, dict]] = []
    first: TrainResult | None = None
    kept_of: dict[Path, TrainResult | None] = {}
    log = [dict(e) for e in earlier or []]
    for entry in log:           # judged before an interruption: their verdicts are in their files
        for cand in entry["candidates"]:
            path = out_path.with_name(cand["file"])
            evaluation = read_evaluation(path)
            if evaluation is None:
                raise CheckpointError(path, "a judged candidate of the resumed training has no evaluation")
            kept_of[path] = None
            tried.append((cand["candidate"], path, evaluation))
    for i in range(len(log), inits if judge_fn is not None else 1):
        cfg_i = tcfg if i == 0 else replace(tcfg, seed=init_seed(tcfg.seed, i))
        if i:
            say(f"no checkpoint so far passes and reproduces the demonstrations: initialisation {i + 1} of {inits} "
                f"(seed {cfg_i.seed})")
        if on_init is not None:
            on_init(i, log)
        result = train_fn(cfg_i, i)
        first = first or result
        entry = {"seed": cfg_i.seed, "val_loss": result.val_loss, "best_epoch": result.best_epoch,
                 "epochs_run": result.epochs_run}
        log.append(entry)
        if judge_fn is None:
            break
        cands = candidates_of(out_path, result, ds, settings_used, training_of(result), i)
        for _label, path in cands:
            kept_of[path] = result
        now = judge_fn(cands)
        tried += now
        entry["candidates"] = [{"candidate": lb, "file": p.name, "passed": ev["passed"],
                                "reproduces_demonstrations": ev["reproduces_demonstrations"]["holds"]}
                               for lb, p, ev in now]
        if any(ev["passed"] and ev["reproduces_demonstrations"]["holds"] for _l, _p, ev in now):
            break
    if judge_fn is None:
        assert first is not None
        return first, None, log, 0
    label, path, evaluation = choose(tried)
    kept = kept_of[path]
    if kept is None:            # an initialisation trained before the resume: its network is in its file
        kept = result_of_checkpoint(path)
    path.replace(out_path)
    for other in kept_of:       # every candidate written, judged or not
        other.unlink(missing_ok=True)
    result = kept
    if not evaluation["passed"]:
        return result, evaluation, log, 3
    if not evaluation["reproduces_demonstrations"]["holds"]:
        say(f"decompgrind train: no checkpoint of {len(log)} initialisation(s) grinds the training parts with "
            f"the demonstrated forces (within {evaluation['reproduces_demonstrations']['tolerance_n']} N): "
            + "; ".join(f"{w} F_T {p['ft_mean']:.2f} N against {p['demonstrated']:.2f} N"
                        + (f", F_N {p['fn_mean']:.2f} against {p['demonstrated_fn']:.2f} N" if "fn_mean" in p else "")
                        for w, p in evaluation["reproduces_demonstrations"]["parts"].items())
            + f"; kept the {label} checkpoint, which passes the closed-loop check")
    return result, evaluation, log, 0


def training_figures(result: TrainResult) -> dict:
    """A training's figures as its checkpoint's provenance keeps them."""
    return {"val_loss": result.val_loss, "train_loss": result.train_loss, "best_epoch": result.best_epoch,
            "epochs_run": result.epochs_run, "stopped_early": result.stopped_early, "seconds": result.seconds,
            "baseline_mean_loss": result.baselines["mean"], "baseline_mirror_loss": result.baselines["mirror"],
            "baseline_skip_loss": result.baselines["skip"],
            "val_rmse": result.val_rmse, "val_loss_per_number": result.val_loss_per_number}


def result_of_checkpoint(path: Path) -> TrainResult:
    """training_figures read back from a judged candidate (candidates_of
    writes them into its provenance), for one trained before a resume."""
    ck = load_checkpoint(path)
    t = ck.training
    return TrainResult(net=ck.net, best_epoch=int(t["best_epoch"]), epochs_run=int(t["epochs_run"]),
                       val_loss=float(t["val_loss"]), train_loss=float(t["train_loss"]),
                       baselines={"mean": float(t["baseline_mean_loss"]), "mirror": float(t["baseline_mirror_loss"]),
                                  "skip": float(t["baseline_skip_loss"])},
                       stopped_early=bool(t["stopped_early"]), seconds=float(t["seconds"]),
                       val_rmse=list(t.get("val_rmse", [])), val_loss_per_number=list(t.get("val_loss_per_number", [])))


def _plain_rng_state(state: dict) -> dict:
    # torch.load(weights_only=True) returns the generator's state as saved: plain ints and strings
    return {k: (_plain_rng_state(v) if isinstance(v, dict) else v) for k, v in state.items()}


def _val_errors(net: LCFANet, data: Padded, norm: Normalization) -> tuple[list[float], list[float]]:
    """Per number of z_l: RMSE in physical units, and its share of the loss."""
    with torch.no_grad():
        out, _ = net(data.x)
        err = (predict_zl(out, data.z_f, norm) - data.z_l)[data.mask].double().cpu().numpy()
    mse = (err ** 2).mean(0)
    return [float(v) for v in np.sqrt(mse)], [float(v) for v in mse / norm.zl_std ** 2]


# --- command line ------------------------------------------------------------

def _progress_printer(stream=sys.stderr) -> Callable[[dict], None]:
    def show(row: dict) -> None:
        print(f"epoch {row['epoch']:4d}/{row['epochs']}  train {row['train_loss']:.5f}  val {row['val_loss']:.5f}"
              f"  best {row['best_val_loss']:.5f} @ {row['best_epoch']}  {row['elapsed_s']:6.1f} s",
              file=stream, flush=True)
    return show


def main(argv: list[str]) -> int:
    from .traincli import build_parser
    return run(build_parser().parse_args(argv))


def run(args: argparse.Namespace) -> int:
    """`decompgrind train` once its arguments are parsed (traincli parses them
    without importing torch, so `train --help` is instant)."""
    from decompgrind.services.cli import settings_overrides
    try:
        cfg = settings_mod.load("lcfa", args.config, settings_overrides(args))
    except settings_mod.SettingsError as exc:
        print(f"decompgrind train: {exc}", file=sys.stderr)
        return 2
    lc = cfg["lcfa"]
    tc = lc["train"]
    pick = lambda value, default: default if value is None else value
    arch = Architecture(hidden=pick(args.hidden, lc["hidden"]), layers=pick(args.layers, lc["layers"]),
                        residual=not args.no_residual)
    tcfg = TrainConfig(window=pick(args.window, lc["window"]), epochs=pick(args.epochs, tc["epochs"]),
                       lr=pick(args.lr, tc["lr"]), batch=tc["batch"], patience=pick(args.patience, tc["patience"]),
                       grad_clip=tc["grad_clip"], seed=pick(args.seed, tc["seed"]),
                       device=pick(args.device, lc["device"]), shift_mm=pick(args.shift_mm, tc["shift_mm"]),
                       input_noise=pick(args.input_noise, tc["input_noise"]))
    end_at_demo = bool(tc["end_at_demonstration"]) and not args.keep_retract
    inits = int(args.inits)
    if inits < 1 or inits > 16:
        print(f"decompgrind train: --inits {inits}: between 1 and 16", file=sys.stderr)
        return 2
    if args.no_eval:        # no closed-loop verdict to restart on
        inits = 1
    threads = pick(args.threads, tc["threads"])
    if threads > 0:
        torch.set_num_threads(threads)
    try:
        arch.check()
        if tcfg.window < 1 or tcfg.epochs < 1:
            raise ValueError("--window and --epochs must be at least 1")
        resolve_device(tcfg.device)   # a CUDA device that is not there fails here, not after loading
        paths = expand(args.recordings)
        ds = build_dataset(paths, decimation=lc["decimation"], phases=pick(args.phases, tc["phases"]),
                           val_fraction=tc["val_fraction"], seed=tcfg.seed, residual=arch.residual,
                           cell=args.cell, demonstrated_only=args.demonstrated_only,
                           end_at_demonstration=end_at_demo)
    except (DatasetError, ValueError) as exc:
        print(f"decompgrind train: {exc}", file=sys.stderr)
        return 2
    info = ds.summary()
    if not args.quiet:
        print(f"training {arch.describe()} on {info['train_steps']} steps ({info['train_episodes']} episodes, "
              f"{info['train_sequences']} sequences); validating on {info['val_steps']} steps "
              f"({info['val_episodes']} episodes); device {resolve_device(tcfg.device)}", file=sys.stderr)
        if not ds.val:
            print("warning: a single episode: the validation loss is measured on the training data",
                  file=sys.stderr)
    if tcfg.shift_mm > 0:   # the policy was trained to answer positions this much further out
        ds.output_lo[0] -= tcfg.shift_mm * 1e-3
        ds.output_hi[0] += tcfg.shift_mm * 1e-3
    settings_used = {"decimation": lc["decimation"], "period_s": lc["period_s"], "window": tcfg.window, "train": asdict(tcfg),
                     "phases": pick(args.phases, tc["phases"]), "val_fraction": tc["val_fraction"],
                     "demonstrated_only": bool(args.demonstrated_only), "end_at_demonstration": end_at_demo}
    if inits > 1:       # absent at 1, so the one-initialisation recipe keeps its model ids
        settings_used["inits"] = inits
    out_path = Path(args.out)
    state_path = resume_file(out_path)
    identity = {"architecture": asdict(arch), "settings": settings_used,
                "recordings": sorted(r["sha256"] for r in ds.recordings)}
    resume = None
    if args.resume:
        try:
            resume = load_resume(state_path, identity)
        except ValueError as exc:
            print(f"decompgrind train: --resume: {exc}", file=sys.stderr)
            return 2
        if not args.quiet:
            print(f"resuming from epoch {resume['epoch']} of initialisation {int(resume.get('init', 0)) + 1} "
                  f"({state_path})", file=sys.stderr)
    # which initialisation is training, and what the earlier ones gave: in the
    # resume state, so --resume goes on with the same one after their verdicts
    progress: dict = {"init": 0, "earlier": []}
    resumed_init = int(resume.get("init", 0)) if resume is not None else 0
    earlier = list(resume.get("earlier", [])) if resume is not None else []

    best_so_far = [math.inf]       # over the initialisations trained so far

    def on_epoch(snap: Snapshot) -> None:
        # the best epoch is a usable checkpoint at --out as soon as it exists
        if snap.improved and snap.state["best_val_loss"] < best_so_far[0]:
            best_so_far[0] = snap.state["best_val_loss"]
            save_checkpoint(out_path, snap.net, ds.norm, ds.output_lo, ds.output_hi, settings_used, ds.recordings,
                            {"partial": True, "best_epoch": snap.epoch, "val_loss": snap.state["best_val_loss"]})
        _save_state(state_path, {**snap.state, "identity": identity, **progress})

    from .evaluate import WP_S, demonstration_forces, describe_failure, training_parts
    demonstrations = demonstration_forces(ds.recordings)

    def training_of(result: TrainResult) -> dict:
        return {**training_figures(result), "skip": [float(v) for v in ds.norm.skip], "held_out": bool(ds.val),
                **info, "demonstrations": demonstrations}

    # Initialisation i > 0 draws its weights and batches from another seed;
    # the split stays the seed's, so their validation losses compare.
    def train_fn(cfg_i: TrainConfig, i: int) -> TrainResult:
        return train_policy(ds, arch, cfg_i, None if args.quiet else _progress_printer(), on_epoch,
                            resume if i == resumed_init else None)

    def on_init(i: int, log: list[dict]) -> None:
        progress["init"], progress["earlier"] = i, [dict(e) for e in log]

    say = (lambda text: None) if args.quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    warn = lambda text: print(text, file=sys.stderr, flush=True)
    judge_fn = None
    if not args.no_eval:
        parts = (args.eval_workpieces.split(",") if args.eval_workpieces
                 else training_parts(ds.recordings) + list(WP_S))
        shown = (demonstrations or {}).get("ft_mean_per_workpiece", {})
        shown_fn = (demonstrations or {}).get("fn_mean_per_workpiece", {})
        judge_fn = lambda cands: judge(cands, parts, shown, shown_fn, args.eval_engine, say)
    from decompgrind.services.sequencer.runner import RunFailed
    try:
        result, evaluation, log, code = train_and_select(ds, arch, tcfg, inits, out_path, settings_used, training_of,
                                                         train_fn, judge_fn, warn, earlier, on_init)
    except RunFailed as exc:
        print(f"decompgrind train: the closed-loop evaluation could not run: {exc}", file=sys.stderr)
        return 1
    except CheckpointError as exc:   # --resume: an earlier initialisation's candidate is gone or unjudged
        print(f"decompgrind train: --resume: {exc}", file=sys.stderr)
        return 2
    training = training_of(result)
    if inits > 1:
        training["initialisations"] = log
    if evaluation is None:
        model_id = save_checkpoint(out_path, result.net, ds.norm, ds.output_lo, ds.output_hi, settings_used,
                                   ds.recordings, training)
    else:
        model_id = load_checkpoint(out_path).model_id
        if code == 3:
            print("decompgrind train: no checkpoint passed the closed-loop evaluation; "
                  + describe_failure(out_path, evaluation)
                  + f". {out_path} keeps it, marked failed (grind refuses it without --force)", file=sys.stderr)
    state_path.unlink(missing_ok=True)     # finished: nothing to resume
    out = {"model_id": model_id, "out": str(args.out), "architecture": asdict(arch), **training,
           "evaluation": None if evaluation is None else {k: evaluation[k] for k in ("passed", "summary", "runs",
                                                                                       "failed", "ft_target")},
           "val_vs_mean": result.baselines["mean"] / max(result.val_loss, 1e-12),
           "val_vs_mirror": result.baselines["mirror"] / max(result.val_loss, 1e-12),
           "val_vs_skip": result.baselines["skip"] / max(result.val_loss, 1e-12)}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"saved {args.out} ({model_id}): val loss {result.val_loss:.5f} at epoch {result.best_epoch} "
              f"({out['val_vs_mean']:.0f}x below the mean predictor's {result.baselines['mean']:.4f}, "
              f"{out['val_vs_mirror']:.1f}x below the bilateral mirror's {result.baselines['mirror']:.4f}, "
              f"{out['val_vs_skip']:.1f}x below the skip alone's {result.baselines['skip']:.4f})")
    return code     # 3: trained and saved, but no checkpoint passed the closed-loop evaluation
