"""The controller's loop in a process of its own
(``controller.realtime.loop_process``, services/controller/loopproc.py):
the same lockstep segment, figure for figure, as the single-process loop;
on the wall clock the loop runs in another process than the Zenoh session,
and the controller stops when it goes."""
from __future__ import annotations

import os
import signal
import time

import pytest

from conftest import zquery
from test_controller_cell import CELL, LOCKSTEP, segment, status

SPLIT = ("--set", "controller.realtime.loop_process=true")       # the default, said here
SINGLE = ("--set", "controller.realtime.loop_process=false")


def one_segment(start_service, zsession, *controller_args):
    sim = start_service("simhw", *LOCKSTEP, "--set", 'simhw.workpiece="WP-S1"')
    ctl = start_service("controller", *LOCKSTEP, *controller_args)
    zquery(zsession, f"{CELL}/hw/reset", {"workpiece": "WP-S1", "seed": 3}, 30)
    # the reset's tick 0 has the (seq, t) of the start-up's tick 0 (seed 0): a job
    # that overtook it would start from the other state (a race of the test, with
    # either loop); let it arrive first
    time.sleep(1.0)
    reply = segment(zsession, id="s1", method="speed", plane=[0.0, 0.0, 19.5], timeout_s=60.0,
                    lead_mm=20.0, speed_mm_s=1.0)
    st = status(zsession)
    ctl.stop()
    sim.stop()
    return reply, st


@pytest.mark.parametrize("exchange", ["shm", "socket"])
def test_lockstep_segment_is_the_same_with_the_loop_in_its_own_process(start_service, zsession, exchange):
    split, st = one_segment(start_service, zsession, *SPLIT,
                            "--set", f'controller.realtime.loop_exchange="{exchange}"')
    assert st["loop_process"] != st["pid"] and st["loop_exchange"] == exchange, st
    assert st.get("exchange_fallbacks", 0) == 0, st     # every tick's record went through shared memory
    single, st = one_segment(start_service, zsession, *SINGLE)
    assert "loop_process" not in st, st
    assert split["reason"] == "surface_reached" and split["ok"], split
    diff = {k: (split["figures"].get(k), single["figures"].get(k)) for k in set(split["figures"]) | set(single["figures"])
            if split["figures"].get(k) != single["figures"].get(k)}
    assert split == single, diff


def test_wall_clock_loop_process_runs_and_its_death_stops_the_controller(start_service, zsession):
    start_service("simhw")
    ctl = start_service("controller", *SPLIT)
    deadline = time.monotonic() + 30
    while status(zsession).get("pacer_cycles", 0) < 500 and time.monotonic() < deadline:
        time.sleep(0.2)
    st = status(zsession)
    assert st["pacer_cycles"] >= 500 and st["loop_process"] != st["pid"], st
    assert st["commands_written"] > 0 and st["pairs_forwarded"] > 0, st
    assert st["loop_exchange"] == "shm" and st["exchange_fallbacks"] == 0, st      # the default
    os.kill(st["loop_process"], signal.SIGKILL)
    ctl.proc.wait(20)                       # the bus side sees the loop go and stops, as a failure
    assert not ctl.alive() and ctl.proc.returncode != 0
    assert "loop process is gone" in ctl.log()
