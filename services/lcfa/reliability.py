"""`decompgrind experiment lcfa`: how reliably the training recipe gives a
policy that works in closed loop, over training seeds.

    decompgrind experiment lcfa [--train-seeds 0-9] [--epochs N] [--models DIR] [--out FILE] [--json]

For each training seed, the WP-T policy is trained with the one recipe
(`decompgrind train`'s defaults, plus what the command line changes) on the
shared WP-T demonstrations, and `train` judges it in closed loop
(`decompgrind eval` on WP-T1, WP-T2 and WP-S1..S5; services/lcfa/evaluate.py).
The table gives, per seed, whether the policy passed (surface reached, in
contact, never over the limit on every part), its mean F_T (F_N) on
WP-S1..S5 and whether it shows the paper's adaptation (F_T within 1 N of
the demonstrations' everywhere, F_N lower on WP-S2..S5 than on WP-S1).
Trained policies are cached by provenance, so an interrupted study resumes.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from decompgrind.shared.settings import REPO_ROOT

from .evaluate import WP_S
from .model import json_plain


def parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-", 1)
            out += list(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def seed_row(seed: int, model: Path | None, info: dict, evaluation: dict | None) -> dict:
    row = {"seed": seed, "model": str(model) if model else None, "model_id": info.get("model_id"),
           "val_loss": info.get("val_loss"), "best_epoch": info.get("best_epoch"), "wall_s": info.get("wall_s"),
           "passed": bool(evaluation and evaluation.get("passed")), "evaluated": evaluation is not None,
           "summary": (evaluation or {}).get("summary", "not evaluated"), "parts": {}}
    if evaluation:
        for r in evaluation.get("rows", []):
            row["parts"][r["workpiece"]] = {k: r.get(k) for k in ("end", "ft_mean", "fn_mean", "ft_max",
                                                                   "contact_ratio", "passed")}
        row["adaptation"] = evaluation.get("adaptation", {}).get("holds", False)
        row["ft_target"] = evaluation.get("ft_target")
        row["kept"] = evaluation.get("candidate")
        row["reproduces"] = (evaluation.get("reproduces_demonstrations") or {}).get("holds")
    row["initialisations"] = len(info.get("initialisations") or [None])
    return row


def table(rows: list[dict], command: str) -> str:
    def cell(r: dict, wp: str) -> str:
        p = r["parts"].get(wp)
        if not p:
            return ""
        mark = "" if p["passed"] else f" **{p['end'] if p['end'] != 'surface_reached' else 'fail'}**"
        return f"{p['ft_mean']:.2f} ({p['fn_mean']:.2f}){mark}"
    lines = [f"`{command}`", "",
             "| train seed | passes | " + " | ".join(f"{w} F_T (F_N) N" for w in WP_S)
             + " | adapts | val loss | epoch | kept (initialisations trained) |",
             "|---|---|" + "---|" * len(WP_S) + "---|---|---|---|"]
    for r in rows:
        vl = r.get("val_loss")
        lines.append(f"| {r['seed']} | {'yes' if r['passed'] else 'no'} | " + " | ".join(cell(r, w) for w in WP_S)
                     + f" | {'yes' if r.get('adaptation') else 'no'} | "
                     + ("" if vl is None else f"{vl:.3f}") + f" | {r.get('best_epoch') or ''} | "
                     + f"{r.get('kept') or ''} ({r.get('initialisations', 1)}) |")
    passed = [r for r in rows if r["passed"]]
    adapts = [r for r in passed if r.get("adaptation")]
    target = next((r.get("ft_target") for r in rows if r.get("ft_target")), None)
    lines += ["", f"{len(passed)} of {len(rows)} seeds pass the closed-loop check; {len(adapts)} of the passing "
              f"show the adaptation" + (f" (demonstrations' mean F_T {target:.2f} N)" if target else "") + "."]
    return "\n".join(lines)


def rejudge(model: Path, before: dict, engine: str, say) -> dict:
    """The policy's closed-loop evaluation made again on the same parts and
    seeds with the settings in force now; stored in the checkpoint."""
    from .evaluate import evaluate
    from .model import store_evaluation
    evaluation = evaluate(model, before["workpieces"], before["seeds"],
                          engine=engine, say=say)
    evaluation["candidate"] = before.get("candidate")
    evaluation["judged_again"] = {"was": before.get("summary")}
    store_evaluation(model, evaluation)
    return evaluation


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="decompgrind experiment lcfa", description=__doc__.split("\n\n")[0])
    parser.add_argument("--train-seeds", default="0-9", help="training seeds, e.g. 0-9 or 0,3,5 (default 0-9)")
    parser.add_argument("--models", default=str(REPO_ROOT / "models"), help="demonstrations and cached policies")
    parser.add_argument("--epochs", type=int, help="maximum training epochs (default: the recipe's)")
    parser.add_argument("--patience", type=int)
    parser.add_argument("--phases", type=int)
    parser.add_argument("--input-noise", type=float)
    parser.add_argument("--inits", type=int, help="at most this many initialisations per seed (train --inits; "
                        "default: the recipe's, 3)")
    parser.add_argument("--hidden", type=int)
    parser.add_argument("--layers", type=int)
    parser.add_argument("--rejudge", action="store_true",
                        help="judge each cached policy again in closed loop with today's settings (e.g. a controller "
                             "default changed since it was trained) and store the new evaluation in it")
    parser.add_argument("--keep-retract", action="store_true",
                        help="train on the controller's retract after each demonstration too (the recipe before "
                             "its remedy, docs/lcfa.md)")
    parser.add_argument("--out", default=str(REPO_ROOT / "results" / "lcfa_reliability.md"),
                        help="the table (markdown; a .json beside it holds every figure)")
    parser.add_argument("--json", action="store_true", help="print the rows as one JSON object")
    from decompgrind.services.engine.engine import add_engine_arg
    add_engine_arg(parser)   # where demonstrations are collected and policies judged
    args = parser.parse_args(argv)
    from decompgrind.services.sequencer.assets import AssetError, Assets
    from .model import CheckpointError, read_evaluation
    try:
        seeds = parse_seeds(args.train_seeds)
    except ValueError:
        parser.error(f"--train-seeds {args.train_seeds!r}: e.g. 0-9 or 0,3,5")
    extra: list[str] = []
    for flag in ("epochs", "patience", "phases", "input_noise", "inits", "hidden", "layers"):
        if getattr(args, flag) is not None:
            extra += [f"--{flag.replace('_', '-')}", str(getattr(args, flag))]
    if args.keep_retract:
        extra.append("--keep-retract")
    say = lambda text: print(text, file=sys.stderr, flush=True)
    command = "decompgrind experiment lcfa " + " ".join(argv)
    rows = []
    out = Path(args.out)
    for seed in seeds:
        started = time.monotonic()
        assets = Assets(Path(args.models), train_args=[*extra, "--seed", str(seed)], log=say,
                        engine=args.engine)
        try:
            model = assets.model("wp-t")
            info = json.loads(model.with_suffix(".json").read_text())
            evaluation = read_evaluation(model)
            if args.rejudge and evaluation is not None:
                evaluation = rejudge(model, evaluation, args.engine, say)
        except (AssetError, CheckpointError) as exc:
            say(f"[lcfa seed {seed}] {exc}")
            model, info, evaluation = None, {"wall_s": time.monotonic() - started}, None
        row = seed_row(seed, model, info, evaluation)
        rows.append(row)
        say(f"[lcfa seed {seed}] {'pass' if row['passed'] else 'FAIL'}: {row['summary']}")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(f"# LCFA reliability over training seeds\n\n{table(rows, command)}\n")
        out.with_suffix(".json").write_text(json.dumps(json_plain({"command": command, "rows": rows}), indent=1))
    print(json.dumps(json_plain({"command": command, "rows": rows})) if args.json else table(rows, command))
    return 0
