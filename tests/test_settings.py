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
