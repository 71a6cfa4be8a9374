"""`decompgrind bench controller --json` prints one object with the fields
issue 4 names, from a real controller and a real empty loop run at the same
time (the figures themselves belong in docs/benchmarks.md, not in asserts)."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

BIN = Path(sys.executable).with_name("decompgrind")


def test_bench_controller_json_has_the_documented_fields():
    proc = subprocess.run([str(BIN), "bench", "controller", "--json", "--seconds", "3"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    for key in ("compute_us", "cpu_us", "lateness_us", "write_us"):
        c = out[key]
        assert 0 < c["p50"] <= c["p99"] <= c["max"], (key, c)
    # the write is a part of each cycle's compute time
    assert out["write_us"]["p50"] <= out["compute_us"]["p50"] and out["write_us"]["max"] <= out["compute_us"]["max"]
    for key in ("miss_rate", "empty_miss_rate", "miss_ratio"):
        assert math.isfinite(out[key]) and out[key] >= 0, key
    # both loops ran for the segment's length at about 1 kHz: a loop that did
    # not run (or ran after the other) would have no or few cycles
    assert out["cycles"] > 1500 and out["empty_cycles"] > 1500, out
    assert out["empty_loop"] == "concurrent"
    # on the wall clock the commands leave on the writer thread: each pair was sent or superseded
    w = out["writer"]
    assert w["commands_written"] > 1500 and 0 <= w["commands_superseded"] < w["commands_written"], w
    assert 0 < w["write_latency_us"]["p50"] <= w["write_latency_us"]["max"]
    assert out["segment_reason"] is not None
    floor_c, floor_e = 1 / out["cycles"], 1 / out["empty_cycles"]
    assert out["miss_ratio"] == max(out["miss_rate"], floor_c) / max(out["empty_miss_rate"], floor_e)


def test_bench_controller_says_which_controller_setting_it_refused():
    proc = subprocess.run([str(BIN), "bench", "controller", "--json", "--seconds", "1",
                           "--set", "controller.realtime.gil_switch_interval_s=-1"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "gil_switch_interval_s" in proc.stderr, proc.stderr[-2000:]


def test_bench_controller_refuses_an_unknown_backend_naming_it():
    proc = subprocess.run([str(BIN), "bench", "controller", "--set", 'controller.backend="kuka"'],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "controller.backend='kuka'" in proc.stderr, proc.stderr[-2000:]


@pytest.mark.slow
def test_rtde_bench_controller_backend_ur_runs_both_backends_at_500_hz_side_by_side():
    proc = subprocess.run([str(BIN), "bench", "controller", "--json", "--seconds", "2",
                           "--set", 'controller.backend="ur"'], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert sorted(out) == ["simhw", "ur"]
    for arms, r in out.items():
        assert r["arms"] == arms and r["period_s"] == 0.002, r
        assert r["cycles"] > 0 and 0 < r["compute_us"]["p50"] <= r["compute_us"]["p99"], r
    assert 'controller.backend="ur"' in out["ur"]["controller_overrides"]      # from ursim's settings
