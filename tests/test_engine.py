"""The in-process engine's transport and flags, without a bus (cheap): the
graph's permissions, bad input answered and counted as over Zenoh, the
options an in-process cell cannot honour refused with the flag named."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from decompgrind.services.engine.engine import Engine, InprocessSession
from decompgrind.shared.runtime import NoReply, QueryFailed, UndeclaredKey

BIN = Path(sys.executable).with_name("decompgrind")


@pytest.fixture(scope="module")
def engine():
    e = Engine([], services=["simhw", "controller"])
    yield e
    e.close()


def test_a_service_may_only_use_the_keys_the_graph_gives_it(engine):
    with pytest.raises(UndeclaredKey):
        engine.nodes["simhw"].publisher("ctl/state")
    with pytest.raises(UndeclaredKey):
        engine.nodes["controller"].query("gcsp/plan", {})


def test_bad_requests_are_refused_counted_and_change_nothing(engine):
    before = engine.sim.cell.k
    with pytest.raises(QueryFailed, match="bad request: seed"):
        engine.query("hw/reset", {"workpiece": "WP-S1", "seed": -1})
    with pytest.raises(QueryFailed, match="no-such-part"):
        engine.query("hw/reset", {"workpiece": "no-such-part", "seed": 0})
    assert engine.nodes["simhw"].rejected["hw/reset"] == 2
    with pytest.raises(NoReply):
        engine.query("vision/observe", {})          # no vision in this engine
    assert engine.sim.cell.k == before


def test_a_setpoint_outside_the_workspace_is_rejected_never_used(engine):
    node = engine.nodes["controller"]
    engine.bus.put("lcfa/setpoint", {"t": 0.0, "seq": 0, "t_state": 0.0, "model_id": "x",
                                     "z_l_hat": (5.0, 0.0, 0.0, 0.0, 0.0, 0.0)})
    assert node.rejected["lcfa/setpoint"] == 1 and "outside the workspace" in node.last_rejection["lcfa/setpoint"]
    assert engine.controller.core.inbox.take().setpoint is None


def test_a_move_runs_on_the_cell_clock(engine):
    engine.query("hw/reset", {"workpiece": "WP-S1", "seed": 0})
    pose = list(engine.sim.cell.safe_pose())
    pose[0] += 0.01
    reply = engine.query("ctl/move", {"pose": pose})
    assert reply["ok"] and reply["t"] == pytest.approx(engine.sim.cell.t, abs=2e-3) and reply["t"] > 0


def test_ctl_state_is_built_only_while_someone_hears_it(engine):
    engine.query("hw/reset", {"workpiece": "WP-S1", "seed": 0})
    pose = list(engine.sim.cell.safe_pose())
    pose[0] += 0.005
    engine.query("ctl/move", {"pose": pose})
    assert engine.controller.core.state_wanted is False        # nobody subscribed: no record built
    heard: list[dict] = []
    undo = engine.subscribe("ctl/state", heard.append)
    try:
        cycles = engine.controller.core.cycles
        pose[0] -= 0.005
        engine.query("ctl/move", {"pose": pose})
    finally:
        undo()
    assert len(heard) == engine.controller.core.cycles - cycles > 0     # one per commanded tick
    assert heard[-1]["t"] == pytest.approx(engine.sim.cell.t, abs=2e-3)


def test_inprocess_is_lockstep_only():
    with pytest.raises(ValueError, match="lockstep"):
        InprocessSession(clock="wall")


@pytest.mark.parametrize("args, text", [
    (["grind", "--workpiece", "WP-S1", "--method", "csp-hyb", "--engine", "inprocess", "--endpoint",
      "tcp/127.0.0.1:1"], "--endpoint"),
    (["collect", "--workpiece", "WP-T1", "--episodes", "1", "--engine", "inprocess", "--clock", "wall"], "--clock"),
    (["experiment", "rq2", "--jobs", "2"], "--jobs"),
])
def test_the_command_line_refuses_what_an_inprocess_cell_cannot_do(args, text):
    proc = subprocess.run([str(BIN), *args], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and text in proc.stderr, proc.stderr
