"""`decompgrind up --sim --arms ur`: which services start and with which
settings (the process set itself is what tests/test_rtde_cell.py runs)."""
from __future__ import annotations

import argparse

import pytest

from decompgrind.services.launcher.up import plan
from decompgrind.services.ursim.settings import DEFAULTS as URSIM
from decompgrind.shared import graph, settings


def args(**kw) -> argparse.Namespace:
    base = {"sim": True, "arms": "simhw", "services": None, "set": [], "config": None, "clock": None}
    return argparse.Namespace(**{**base, **kw})


def fail(text):
    raise SystemExit(text)


def test_rtde_up_sim_arms_ur_runs_ursim_and_the_controller_on_the_ur_backend():
    a = args(arms="ur", set=["controller.ur.watchdog_hz=50.0"])
    services = plan(a, graph.load(), fail)
    assert "ursim" in services and "simhw" not in services and "controller" in services
    cfg = settings.load("controller", None, a.set)["controller"]
    assert cfg["backend"] == "ur" and cfg["period_s"] == 0.002 and cfg["decimation"] == 25
    assert (cfg["ur"]["leader_host"], cfg["ur"]["follower_host"]) == (URSIM["leader_host"], URSIM["follower_host"])
    assert cfg["ur"]["watchdog_hz"] == 50.0                        # the user's own --set still wins
    lcfa = settings.load("lcfa", None, a.set)["lcfa"]
    assert lcfa["decimation"] == 25 and lcfa["period_s"] == 0.002     # the same 20 Hz policy step


def test_rtde_up_ursim_hosts_follow_the_ursim_settings():
    a = args(arms="ur", set=['ursim.follower_host="127.0.5.3"'])
    plan(a, graph.load(), fail)
    assert settings.load("controller", None, a.set)["controller"]["ur"]["follower_host"] == "127.0.5.3"


def test_rtde_up_sim_alone_keeps_simhw_and_never_starts_ursim():
    services = plan(args(), graph.load(), fail)
    assert "simhw" in services and "ursim" not in services
    services = plan(args(sim=False), graph.load(), fail)
    assert "simhw" not in services and "ursim" not in services


@pytest.mark.parametrize("kw", [{"sim": False}, {"clock": "lockstep"}])
def test_rtde_up_arms_ur_needs_the_simulation_and_the_wall_clock(kw):
    with pytest.raises(SystemExit, match="--arms ur"):
        plan(args(arms="ur", **kw), graph.load(), fail)
