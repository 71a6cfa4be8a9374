"""`decompgrind bench lcfa --json` prints one object with the documented
fields (the figures themselves belong in docs/benchmarks.md, not in asserts)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).with_name("decompgrind")


def test_bench_lcfa_json_has_the_documented_fields():
    proc = subprocess.run([str(BIN), "bench", "lcfa", "--json", "--steps", "60", "--torch-steps", "5",
                           "--ticks", "12"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["architecture"] == "lstm 4x512 residual"
    assert out["threads"]["torch_threads"] == 1
    for key in ("step_ms", "step_cpu_ms", "torch_module_step_ms", "torch_module_no_onednn_step_ms",
                "service_tick_ms"):
        assert out[key]["median"] > 0 and out[key]["p99"] >= out[key]["median"], key
    assert out["step_ms"]["n"] == 60 and out["torch_module_step_ms"]["n"] == 5
    assert out["max_rate_hz"] == 1000.0 / out["step_ms"]["p99"]
    assert isinstance(out["meets_goal"], bool)
