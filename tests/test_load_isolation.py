"""Load isolation: a flood of unrelated traffic on the bus (bench/isolation.py)
does not push the controller's 1 kHz loop beyond its noise floor.

The figure itself is a benchmark (`decompgrind bench isolation`, numbers in
docs/reliability.md); this test runs it briefly and checks, with bounds
generous enough for a shared 2-core machine, that the flood was really
carried and that the controller and a control-class message through the
flooded router kept their quiet behaviour.
"""
from __future__ import annotations

import json
import subprocess

import pytest

from conftest import BIN, REPO


@pytest.mark.slow
def test_a_flood_does_not_raise_the_controllers_misses():
    proc = subprocess.run([str(BIN), "bench", "isolation", "--seconds", "5", "--rounds", "2", "--json"],
                          cwd=REPO, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    quiet, flood = r["quiet"], r["flood"]
    # the flood happened and reached its subscriber through the router
    assert r["flood_delivered"]["bulk"] >= 0.9 * r["flood_sent"]["bulk"] > 0
    assert r["flood_delivered"]["chatter"] >= 0.9 * r["flood_sent"]["chatter"] > 0
    assert quiet["windows"] >= 4 and flood["windows"] >= 4
    # no control-class ping through the flooded router went unanswered
    assert r["relay_lost"] == 0
    # the flood's phases against the quiet ones of the same run (the machine's
    # other load hits both): no more stopped arms or lost peers than the quiet
    # noise floor allows, misses within it, with room for a noisy neighbour
    assert flood["protective_stops"] + flood["peers_lost"] <= quiet["protective_stops"] + quiet["peers_lost"] + 1
    assert flood["miss_rate"] <= 3.0 * quiet["miss_rate"] + 0.005, (quiet, flood)
    assert flood["relay_rtt_us"]["p50"] <= 5.0 * quiet["relay_rtt_us"]["p50"] + 1000.0, (quiet, flood)
