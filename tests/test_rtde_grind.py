"""A whole grind on the ur backend: `proposed` (GCSP's plane + the trained
LCFA policy) on WP-S1 through the real ur_rtde against ursim, and the same
grind on the simhw backend, compared figure by figure (issue 20).

The simhw grind runs on the lockstep clock: the project's reference (every
experiment's figures), a pure function of the seed. The ur grind can only
run on the wall clock (RTDE robots have no lockstep), at 500 Hz instead of
1 kHz, through the admittance and speedL instead of simhw's force-driven
arm. The tolerance, fixed before the first run, is the project's own
criterion for a policy holding its force: F_T and F_N means within 1 N
(the RQ2 "held within 1 N", services/lcfa/evaluate.py); the grinding time
within 20 % (removal is about proportional to F_N, and 1 N of the ~6 N
F_N of WP-S1 is ~16 %); the removed depth within 0.1 mm (the surface test
ends within 0.05 mm of the plane, or one cycle past it); both under the
9 N limit. Measured figures: docs/hardware.md, step 0.

The policy is the WP-T policy of the lead's study (a 4 x 512 LSTM that
passed its closed-loop evaluation); copy it into models/ (the file is not
in git), or name another with DECOMPGRIND_GRIND_MODEL.
"""
from __future__ import annotations

import json
import os
import random
from pathlib import Path

import pytest

from conftest import REPO

MODEL = Path(os.environ.get("DECOMPGRIND_GRIND_MODEL", REPO / "models" / "lcfa-wp-t-66aa441021b1.pt"))
# on this loaded host (see tests/test_rtde_cell.py): the RTDE watchdog at
# 1 Hz, not the lab's 100 Hz (the policy's staleness is the default)
LOADED_HOST = ["controller.ur.watchdog_hz=1.0"]
FIGURES = ("grinding_time_s", "ft_mean", "fn_mean", "ft_max", "removed_depth_mm", "contact_ratio")


def grind(arms: str, log_dir: Path) -> dict:
    from decompgrind.services.sequencer.runner import CellSession, lcfa_model_override
    overrides = lcfa_model_override(MODEL)
    clock = "lockstep"
    if arms == "ur":
        net = f"127.{random.randint(100, 250)}.{random.randint(0, 255)}"   # robots of its own
        overrides += [f'ursim.leader_host="{net}.2"', f'ursim.follower_host="{net}.3"'] + LOADED_HOST
        clock = "wall"
    with CellSession(clock=clock, overrides=overrides, log_dir=log_dir / arms, arms=arms) as cell:
        result = cell.run("WP-S1", "proposed", 0, "single", model=str(MODEL))
    seg = result["segments"][0]["figures"]
    return {"end": result["end"], "ok": result["ok"], "grinding_time_s": result["grinding_time_s"],
            "ft_max": result["ft_max"], "ft_mean": seg["ft_mean"], "fn_mean": seg["fn_mean"],
            "removed_depth_mm": seg["removed_depth_mm"], "contact_ratio": seg["contact_ratio"]}


@pytest.mark.slow
def test_rtde_proposed_grind_of_wp_s1_on_the_ur_backend_matches_simhw(tmp_path):
    if not MODEL.exists():
        pytest.skip(f"{MODEL} is not here: copy the study's WP-T policy into models/ (docs/hardware.md)")
    simhw = grind("simhw", tmp_path)
    ur = grind("ur", tmp_path)
    print(json.dumps({"simhw": simhw, "ur": ur}))
    for got in (simhw, ur):
        assert got["end"] == "surface_reached" and got["ok"], got
        assert got["ft_max"] < 9.0, got
    assert abs(ur["ft_mean"] - simhw["ft_mean"]) <= 1.0, (ur, simhw)
    assert abs(ur["fn_mean"] - simhw["fn_mean"]) <= 1.0, (ur, simhw)
    assert abs(ur["grinding_time_s"] / simhw["grinding_time_s"] - 1.0) <= 0.2, (ur, simhw)
    assert abs(ur["removed_depth_mm"] - simhw["removed_depth_mm"]) <= 0.1, (ur, simhw)
