"""`decompgrind train`'s arguments, parsed before torch is imported: `--help`
and a bad argument answer at once (services/lcfa/train.py does the work)."""
from __future__ import annotations

import argparse

DESCRIPTION = '`decompgrind train`: fit the LCFA policy to demonstrations (window_imitation).'


def build_parser() -> argparse.ArgumentParser:
    from decompgrind.services.cli import add_settings_args
    parser = argparse.ArgumentParser(prog="decompgrind train", description=DESCRIPTION)
    parser.add_argument("--recordings", action="append", required=True, metavar="GLOB",
                        help="MCAP files (glob, or a directory); repeatable")
    parser.add_argument("--out", required=True, metavar="MODEL", help="checkpoint to write (.pt)")
    parser.add_argument("--epochs", type=int, help="maximum epochs")
    parser.add_argument("--hidden", type=int, help="LSTM units per layer (paper: 512)")
    parser.add_argument("--layers", type=int, help="LSTM layers (paper: 4)")
    parser.add_argument("--window", type=int, help="n: policy steps per truncated back-propagation window")
    parser.add_argument("--phases", type=int, help="decimation phases used as training sequences")
    parser.add_argument("--lr", type=float)
    parser.add_argument("--patience", type=int, help="early stopping: epochs without improvement")
    parser.add_argument("--device", help="auto | cpu | cuda")
    parser.add_argument("--seed", type=int)
    parser.add_argument("--inits", type=int, default=3,
                        help="at most this many initialisations of the seed (same split): a further one is trained "
                             "only when no checkpoint of the earlier ones passes the closed-loop check and grinds the "
                             "training parts with the demonstrated F_T (default 3; 1 with --no-eval; docs/lcfa.md, "
                             "'Reliability')")
    parser.add_argument("--threads", type=int, help="torch threads (0: torch's default)")
    parser.add_argument("--shift-mm", type=float, help="random normal-position offset per training sequence")
    parser.add_argument("--input-noise", type=float, help="input noise in units of each input's spread")
    parser.add_argument("--demonstrated-only", action="store_true",
                        help="targets only where the controller was in demonstrate mode (moves stay inputs)")
    parser.add_argument("--keep-retract", action="store_true",
                        help="learn each demonstration to its end, the controller's retract after the segment "
                             "included (before the recipe's lcfa.train.end_at_demonstration; for comparison)")
    parser.add_argument("--no-residual", action="store_true",
                        help="predict x_l and dx_l directly, not as the follower's plus a gap (see docs/lcfa.md)")
    parser.add_argument("--resume", action="store_true",
                        help="go on from the state the last run left beside --out (MODEL.train.pt), same data and "
                             "settings; the best checkpoint so far is at --out all along")
    parser.add_argument("--no-eval", action="store_true",
                        help="skip the closed-loop evaluation (decompgrind eval) that selects the checkpoint")
    parser.add_argument("--eval-workpieces", help="parts of the closed-loop evaluation (default: the training "
                        "set's parts and WP-S1..S5)")
    parser.add_argument("--eval-engine", choices=("bus", "inprocess"), default="bus",
                        help="where the closed-loop evaluation runs: the lockstep process set over Zenoh (default) "
                             "or the in-process engine (identical figures, docs/engine.md; faster)")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON object")
    parser.add_argument("--quiet", action="store_true", help="no per-epoch progress")
    add_settings_args(parser)
    return parser


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    from .train import run
    return run(args)
