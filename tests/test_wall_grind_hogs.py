"""Issue 19, "Shown by": a wall-clock ``decompgrind grind --workpiece WP-S1
--method proposed`` completes with two CPU hogs running beside it. Under
load every wall-clock episode used to abort at its first ``ctl/move`` with
``peer_lost`` (commands stale after 50 ms: the loop shared its GIL with
every Zenoh callback); the loop now runs in a process of its own
(``controller.realtime.loop_process``), and the arms host's services run
on SCHED_FIFO as deployed (controller and simhw 80; lcfa 70, which here
shares the machine: on a loaded VM without it, the policy's setpoints went
stale and without FIFO for the loops, simhw's commands did; realtime
degrades to normal scheduling with a warning where it is not allowed).

Slow (a whole DecompGrind loop on the wall clock, minutes), and it needs a
trained WP-T policy: ``DECOMPGRIND_WALL_GRIND_MODEL=path.pt``, or the newest
``models/lcfa-wp-t-*.pt`` of this checkout (the lead's study writes them).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).with_name("decompgrind")
HOG = "while True: pass"
REALTIME = ("--set", "controller.realtime.fifo_priority=80", "--set", "simhw.realtime.fifo_priority=80",
            "--set", "lcfa.fifo_priority=70")


def wp_t_policy() -> Path:
    given = os.environ.get("DECOMPGRIND_WALL_GRIND_MODEL")
    if given:
        return Path(given)
    found = sorted((p for p in (REPO / "models").glob("lcfa-wp-t-*.pt")
                    if not p.name.endswith((".last.pt", ".train.pt"))), key=lambda p: p.stat().st_mtime)
    if not found:
        pytest.skip("no WP-T policy: set DECOMPGRIND_WALL_GRIND_MODEL or put one in models/")
    return found[-1]


@pytest.mark.slow
def test_wall_clock_grind_completes_beside_two_cpu_hogs():
    model = wp_t_policy()
    hogs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(2)]
    try:
        proc = subprocess.run([str(BIN), "grind", "--workpiece", "WP-S1", "--method", "proposed", "--clock", "wall",
                               "--model", str(model), "--json", *REALTIME],
                              cwd=REPO, capture_output=True, text=True, timeout=1800)
    finally:
        for h in hogs:
            h.kill()
            h.wait(10)
    assert proc.stdout.strip(), proc.stderr[-4000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    reasons = [s["reason"] for s in result["segments"]]
    assert reasons and "peer_lost" not in reasons, (reasons, proc.stderr[-4000:])
    assert reasons[-1] == "surface_reached", reasons
    assert proc.returncode == 0 and result["ok"], (result.get("end"), reasons)
