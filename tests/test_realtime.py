"""shared/realtime.py: the control loop's thread is raised above the process's
other SCHED_FIFO threads (Zenoh's), and only it. Run in a child process so
that pytest itself never becomes a realtime task."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

SCRIPT = r"""
import json, os, threading
from decompgrind.shared import realtime
got = realtime.prepare(fifo_priority=10)
if not got["fifo"]:
    print(json.dumps({"skip": "SCHED_FIFO refused (needs root or CAP_SYS_NICE)"}))
    raise SystemExit(0)
other = {}
def zenoh_like():                      # a thread started before the raise, like Zenoh's
    other["before"] = os.sched_getparam(0).sched_priority
    ready.wait()
    other["after"] = os.sched_getparam(0).sched_priority
ready = threading.Event()
t = threading.Thread(target=zenoh_like)
t.start()
loop = {}
def control_loop():
    loop["set"] = realtime.raise_this_thread(10)
    loop["prio"] = os.sched_getparam(0).sched_priority
    loop["policy"] = os.sched_getscheduler(0)
c = threading.Thread(target=control_loop)
c.start(); c.join()
ready.set(); t.join()
print(json.dumps({"loop": loop, "other": other, "main": os.sched_getparam(0).sched_priority,
                  "fifo": os.SCHED_FIFO, "off": realtime.raise_this_thread(0)}))
"""


def test_raise_this_thread_lifts_only_the_calling_thread():
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    r = json.loads(out.stdout.strip().splitlines()[-1])
    if "skip" in r:
        pytest.skip(r["skip"])
    assert r["loop"] == {"set": 11, "prio": 11, "policy": r["fifo"]}
    assert r["other"] == {"before": 10, "after": 10}      # Zenoh's threads keep the inherited priority
    assert r["main"] == 10
    assert r["off"] == 0                                   # realtime off: nothing changes
