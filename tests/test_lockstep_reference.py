"""The same lockstep episode, figure for figure: short seeded episodes on the
real process set (router + services as OS processes over Zenoh, lockstep)
compared with the results stored in tests/data/lockstep_reference.json.

A refactor that must not change behaviour (the controller's redesign, issue
18) keeps these equal bit for bit. A change that means to change the
figures (simulator realism, a baseline's duration, the law) changes them
too: then regenerate the reference and commit it with that change, saying
so in the commit message:

    python tests/test_lockstep_reference.py --regenerate           # the fast cases
    python tests/test_lockstep_reference.py --regenerate --slow    # and the full loop

The policy is a small LSTM with seeded random weights and a residual skip
(tests/test_lcfa_service.py's ``small_checkpoint``): deterministic on CPU
and cheap, and enough to reach the surface on WP-S1 (a trained policy would
cost minutes of demonstrations and training for the same check). It presses
through the force channel alone (F_l = 8.3 N at x_l = x_f), so the
controller's reference bound holds its force lead in every cycle: 49.6 s of
cell time to WP-S1's plane (12.8 s unbounded; docs/lcfa.md).
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
REFERENCE = HERE / "data" / "lockstep_reference.json"

# (name, workpiece, method, seed, protocol, slow)
CASES = [
    ("csp-hyb-single", "WP-S1", "csp-hyb", 0, "single", False),
    ("proposed-single", "WP-S1", "proposed", 0, "single", False),
    # the issue's `decompgrind grind --workpiece WP-S1 --method proposed --seed 0 --clock lockstep`
    ("proposed-loop", "WP-S1", "proposed", 0, "loop", True),
]


def make_policy(path: Path) -> str:
    sys.path.insert(0, str(HERE))
    from test_lcfa_service import small_checkpoint
    return small_checkpoint(path, seed=0, out_range=50.0)


def run_cases(cases, policy: str, log_dir: Path) -> dict[str, dict]:
    from decompgrind.services.sequencer.report import json_ready
    from decompgrind.services.sequencer.runner import CellSession, lcfa_model_override
    out = {}
    with CellSession(overrides=lcfa_model_override(policy), log_dir=log_dir) as cell:
        for name, workpiece, method, seed, protocol, _ in cases:
            result = cell.run(workpiece, method, seed, protocol)
            result.pop("engine", None)    # how it was run (the process set), not what it measured
            # through JSON as `grind --json` prints it (repr floats: exact)
            out[name] = json.loads(json.dumps(json_ready(result)))
    return out


def differences(got, want, path: str = "") -> list[str]:
    """Every leaf where two results differ, as 'path: got != want'."""
    if isinstance(want, dict) and isinstance(got, dict):
        out = []
        for key in sorted(set(want) | set(got)):
            if key not in got or key not in want:
                out.append(f"{path}.{key}: {'missing' if key not in got else 'extra'}")
            else:
                out += differences(got[key], want[key], f"{path}.{key}")
        return out
    if isinstance(want, list) and isinstance(got, list):
        if len(got) != len(want):
            return [f"{path}: {len(got)} items != {len(want)}"]
        return [d for i, (g, w) in enumerate(zip(got, want)) for d in differences(g, w, f"{path}[{i}]")]
    same = got == want or (isinstance(got, float) and isinstance(want, float) and math.isnan(got) and math.isnan(want))
    return [] if same and type(got) is type(want) else [f"{path}: {got!r} != {want!r}"]


def check(cases, tmp_path: Path) -> None:
    stored = json.loads(REFERENCE.read_text())
    got = run_cases(cases, make_policy(tmp_path / "policy.pt"), tmp_path)
    problems = []
    for name, *_ in cases:
        problems += [f"{name}{d}" for d in differences(got[name], stored[name])]
    assert not problems, ("the lockstep episodes differ from tests/data/lockstep_reference.json "
                          "(regenerate only for a change meant to change them):\n" + "\n".join(problems[:40]))


def test_lockstep_episodes_equal_the_stored_reference(tmp_path):
    check([c for c in CASES if not c[-1]], tmp_path)


@pytest.mark.slow
def test_lockstep_loop_episode_equals_the_stored_reference(tmp_path):
    check([c for c in CASES if c[-1]], tmp_path)


def test_differences_names_each_changed_figure():
    want = {"a": 1.0, "b": [1, {"c": 2.0}], "d": None}
    assert differences(want, want) == []
    got = {"a": 1.0000000000000002, "b": [1, {"c": 2}], "e": 0}
    assert differences(got, want) == [".a: 1.0000000000000002 != 1.0", ".b[1].c: 2 != 2.0",
                                      ".d: missing", ".e: extra"]


def main(argv: list[str]) -> int:
    import argparse
    import tempfile
    parser = argparse.ArgumentParser(description="Regenerate tests/data/lockstep_reference.json.")
    parser.add_argument("--regenerate", action="store_true", required=True)
    parser.add_argument("--slow", action="store_true", help="also the full loop episode (about 5 minutes)")
    args = parser.parse_args(argv)
    stored = json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {}
    cases = [c for c in CASES if args.slow or not c[-1]]
    with tempfile.TemporaryDirectory() as tmp:
        stored.update(run_cases(cases, make_policy(Path(tmp) / "policy.pt"), Path(tmp)))
    REFERENCE.parent.mkdir(exist_ok=True)
    REFERENCE.write_text(json.dumps(stored, indent=1, sort_keys=True) + "\n")
    print(f"wrote {REFERENCE}: {', '.join(c[0] for c in cases)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
