"""`decompgrind grind --method csp-hyb` grinds each plane for the hybrid
duration, as the paper's CSP-Hyb does ("grinds the cutting surface for a
fixed duration"): every segment ends `duration_elapsed` or `force_limit`,
never `surface_reached`, also where the plane was reached first (issue 15,
shown-by). The duration is the one grind derives from the demonstrations
(Assets.hybrid_duration), laid out here as `collect` leaves them; the cell
is the in-process engine.

By default a single plane 3 mm into WP-S1's cylinder (reached after about
3 s, so the surface-reached ending would have stopped it there); the issue's
own command, the whole WP-E1 loop, is slow (1.5-4.5 min wall on the shared machine: six
segments, the last two reach their plane at 3.6 and 3.2 s)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

BIN = Path(sys.executable).with_name("decompgrind")
# grinding time per plane of this session's WP-T demonstrations (docs/calibration.md): mean 6.85 s
DEMONSTRATED_S = {"WP-T1": [7.91, 7.51, 14.82, 5.12, 5.72], "WP-T2": [4.47, 4.94, 6.12, 7.29, 4.62]}


def demonstrations(models: Path) -> float:
    """The WP-T demonstration records grind reads the duration from; returns their mean time per plane."""
    for wp, times in DEMONSTRATED_S.items():
        d = models / "demos" / f"{wp}-single"
        d.mkdir(parents=True)
        (d / "episodes.json").write_text(json.dumps([{"id": f"{wp}.demonstrate.s{i}", "workpiece": wp,
                                                      "grinding_time_s": t} for i, t in enumerate(times)]))
    return sum(sum(v) for v in DEMONSTRATED_S.values()) / sum(len(v) for v in DEMONSTRATED_S.values())


def grind_segments(tmp_path: Path, *args: str) -> tuple[list[dict], float]:
    duration = demonstrations(tmp_path / "models")
    proc = subprocess.run([str(BIN), "grind", "--method", "csp-hyb", "--engine", "inprocess",
                           "--models", str(tmp_path / "models"), "--json", *args],
                          capture_output=True, text=True, timeout=1800)
    assert proc.stdout.strip(), proc.stderr
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    segments = result["segments"]
    assert segments, result
    reasons = [s["reason"] for s in segments]
    assert all(r in ("duration_elapsed", "force_limit") for r in reasons), reasons
    for s in segments:
        if s["reason"] == "duration_elapsed":
            assert s["figures"]["duration_s"] == pytest.approx(duration, abs=0.01)
    return segments, duration


def reached_first(segments: list[dict]) -> list[dict]:
    """The segments whose plane came before their time was up: the
    surface-reached ending would have stopped these, the duration ground on."""
    return [s for s in segments if 0.0 <= s["figures"]["surface_reached_s"] < s["figures"]["duration_s"] - 0.5]


def test_grind_csp_hyb_grinds_on_past_a_plane_it_reached(tmp_path):
    part = tmp_path / "shallow.toml"
    part.write_text((REPO / "workpieces" / "WP-S1.toml").read_text().replace(
        'name = "WP-S1"', 'name = "WP-S1-shallow"').replace("[1.0, 0.0, 0.0, 0.5]", "[1.0, 0.0, 0.0, 17.0]"))
    segments, _ = grind_segments(tmp_path, "--workpiece", str(part), "--protocol", "single")
    assert len(segments) == 1 and segments[0]["reason"] == "duration_elapsed"
    assert reached_first(segments), segments[0]["figures"]


@pytest.mark.slow
def test_grind_wp_e1_csp_hyb_segments_end_on_their_duration_never_on_the_plane(tmp_path):
    segments, _ = grind_segments(tmp_path, "--workpiece", "WP-E1")
    assert reached_first(segments), [(s["reason"], s["figures"]["surface_reached_s"]) for s in segments]
