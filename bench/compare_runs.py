"""`python -m decompgrind.bench.compare_runs BUS_OUT INPROCESS_OUT [--study rq2]`:
the runs two experiment folders both hold (by file name), compared figure
by figure, and their episode wall time: what `--engine bus` and
`--engine inprocess` gave for the same episodes at one commit."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

FIGURES = ("end", "execution_time_s", "grinding_time_s", "observation_time_s", "final_error", "ft_max",
           "in_limit_segment_ratio", "contact_ratio")


def compare(a_dir: Path, b_dir: Path, study: str) -> dict:
    same, different, wall_a, wall_b, cell_s = [], [], 0.0, 0.0, 0.0
    for a_file in sorted((a_dir / "runs" / study).glob("*.json")):
        b_file = b_dir / "runs" / study / a_file.name
        if not b_file.exists():
            continue
        a, b = json.loads(a_file.read_text()), json.loads(b_file.read_text())
        fields = [k for k in FIGURES if a.get(k) != b.get(k)]
        if [s["figures"] for s in a["segments"]] != [s["figures"] for s in b["segments"]]:
            fields.append("segments")
        (different if fields else same).append({"run": a_file.stem, "differ": fields})
        wall_a += float(a.get("wall_s") or 0.0)
        wall_b += float(b.get("wall_s") or 0.0)
        cell_s += float(a.get("execution_time_s") or 0.0)
    return {"study": study, "compared": len(same) + len(different), "identical": len(same),
            "different": different, "episode_wall_s": [wall_a, wall_b], "cell_s": cell_s,
            "wall_ratio": wall_a / wall_b if wall_b else None}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m decompgrind.bench.compare_runs", description=__doc__)
    parser.add_argument("first", type=Path, help="an experiment --out folder (e.g. the bus engine's)")
    parser.add_argument("second", type=Path, help="another (e.g. the in-process engine's)")
    parser.add_argument("--study", default="rq2")
    args = parser.parse_args(argv)
    out = compare(args.first, args.second, args.study)
    print(json.dumps(out, indent=1))
    return 0 if out["compared"] and not out["different"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
