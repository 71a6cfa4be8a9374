"""Settings: defaults < file < environment < command line; bad input names the source and field."""
from __future__ import annotations

import pytest

from decompgrind.shared import settings
from decompgrind.shared.settings import SettingsError


def test_precedence_file_env_cli(tmp_path):
    f = tmp_path / "cell.toml"
    f.write_text('cell = "from-file"\nclock = "lockstep"\n[zenoh]\nmode = "peer"\n')
    env = {"DECOMPGRIND_CELL": '"from-env"'}
    cfg = settings.load("router", f, env=env)
    assert cfg["cell"] == "from-env" and cfg["clock"] == "lockstep" and cfg["zenoh"]["mode"] == "peer"
    cfg = settings.load("router", f, ['cell="from-cli"'], env=env)
    assert cfg["cell"] == "from-cli"


def test_router_has_its_own_zenoh_file():
    assert settings.load("router", env={})["zenoh"]["config"].endswith("router.json5")


def test_unknown_key_in_file_is_named(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[zenoh]\nconect = []\n")
    with pytest.raises(SettingsError, match=r"bad.toml: zenoh.conect: unknown setting"):
        settings.load("router", f, env={})


def test_wrong_type_is_named(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[log]\njson = 3\n")
    with pytest.raises(SettingsError, match=r"log.json: expected bool"):
        settings.load("router", f, env={})


def test_unknown_top_level_section_is_rejected(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text("[controlr]\nkp = 1\n")
    with pytest.raises(SettingsError, match="controlr: unknown"):
        settings.load("router", f, env={})


def test_bad_cell_and_clock_rejected():
    with pytest.raises(SettingsError, match="cell"):
        settings.load("router", overrides=['cell="a/b"'], env={})
    with pytest.raises(SettingsError, match="clock"):
        settings.load("router", overrides=['clock="fast"'], env={})


def test_invalid_toml_names_the_file(tmp_path):
    f = tmp_path / "broken.toml"
    f.write_text("cell = \n")
    with pytest.raises(SettingsError, match="broken.toml: not valid TOML"):
        settings.load("router", f, env={})


def test_every_service_defaults_load():
    from decompgrind.shared import graph
    for name in graph.load().services:
        cfg = settings.load(name, env={})
        assert cfg["cell"] == "cell0"


def test_env_typo_in_a_section_is_rejected_naming_it():
    with pytest.raises(SettingsError, match=r"DECOMPGRIND_CONTROLER__PERIOD_S: controler: unknown setting"):
        settings.load("controller", env={"DECOMPGRIND_CONTROLER__PERIOD_S": "0.002"})
    with pytest.raises(SettingsError, match=r"DECOMPGRIND_CONTROLLER__PERIOD: controller.period: unknown setting"):
        settings.load("controller", env={"DECOMPGRIND_CONTROLLER__PERIOD": "0.002"})
    with pytest.raises(SettingsError, match=r"DECOMPGRIND_CELLL: celll: unknown setting"):
        settings.load("router", env={"DECOMPGRIND_CELLL": "cell1"})
    # spelt right it is taken
    assert settings.load("controller", env={"DECOMPGRIND_CONTROLLER__PERIOD_S": "0.002"})["controller"]["period_s"] == 0.002


def test_another_services_section_is_checked_too():
    # --set lcfa.bogus=1 on `run controller`: lcfa's section is not the
    # controller's, but the name is still a typo
    with pytest.raises(SettingsError, match=r"--set lcfa.bogus: lcfa.bogus: unknown setting"):
        settings.load("controller", overrides=["lcfa.bogus=1"], env={})
    with pytest.raises(SettingsError, match=r"DECOMPGRIND_LCFA__BOGUS: lcfa.bogus: unknown setting"):
        settings.load("controller", env={"DECOMPGRIND_LCFA__BOGUS": "1"})
    with pytest.raises(SettingsError, match=r"--set recorder.dir: recorder.dir: expected str"):
        settings.load("controller", overrides=["recorder.dir=3"], env={})
    with pytest.raises(SettingsError, match=r"--set router.x: router.x: unknown setting"):
        settings.load("controller", overrides=["router.x=1"], env={})
    # a valid setting of another service is accepted and left to it
    cfg = settings.load("controller", overrides=['lcfa.model="x.pt"'], env={"DECOMPGRIND_RECORDER__DIR": '"r"'})
    assert "lcfa" not in cfg and "recorder" not in cfg


def test_another_services_section_in_a_file_is_checked(tmp_path):
    f = tmp_path / "host.toml"
    f.write_text("[lcfa]\nmodle = 'x.pt'\n")
    with pytest.raises(SettingsError, match=r"host.toml: lcfa.modle: unknown setting"):
        settings.load("controller", f, env={})


def test_variables_that_are_not_settings_pass():
    env = {"DECOMPGRIND_LAUNCHER_PID": "1234", "DECOMPGRIND_SANS_ARMS": "DNS:arms", "DECOMPGRIND_RQ2_MODEL": "m.pt",
           "DECOMPGRIND_GRIND_MODEL": "m.pt", "DECOMPGRIND_WALL_GRIND_MODEL": "m.pt",
           "DECOMPGRIND__PRIVATE": "x"}
    assert settings.load("router", env=env)["cell"] == "cell0"
