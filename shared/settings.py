"""Settings: defaults in code, then a TOML file, then the environment, then
the command line; each later source wins.

- Common keys (``cell``, ``clock``, ``[zenoh]``, ``[log]``) are defined here.
- Each service's section is defined by ``DEFAULTS`` in
  ``services/<name>/settings.py`` (missing module: no section).
- File: ``--config F`` (TOML). Sections named after other services are
  allowed and ignored by this one, so one file can configure a whole host.
- Environment: ``DECOMPGRIND_CELL=cell1``, ``DECOMPGRIND_CONTROLLER__PERIOD_S=0.002``
  (section and key joined by a double underscore; values parsed as TOML).
- Command line: ``--set controller.period_s=0.002`` (repeatable).

The type of each default decides what is accepted (an int where a float is
expected is fine). A bad value or an unknown key raises ``SettingsError``
naming the source and the field, before anything starts. That holds for
another service's section too (a host file, ``host.env`` and a launcher's
``--set`` reach every service): it is checked against that service's
defaults, then left to it. A ``DECOMPGRIND_`` variable that is not a setting
must be one of ``NOT_SETTINGS``.
"""
from __future__ import annotations

import copy
import importlib
import os
import tomllib
from pathlib import Path
from typing import Any, Mapping

from .tomlfile import read_toml

REPO_ROOT = Path(__file__).resolve().parents[1]
ENV_PREFIX = "DECOMPGRIND_"
# DECOMPGRIND_ variables that are not settings (prefixes, after ENV_PREFIX):
# the launcher's pid for its children, make-certs.sh's SANs, a test's model, the CLI's traceback switch.
NOT_SETTINGS = ("LAUNCHER_PID", "SANS_", "RQ2_MODEL", "GRIND_MODEL", "WALL_GRIND_MODEL", "TRACEBACK")

COMMON: dict[str, Any] = {
    "cell": "cell0",
    "clock": "wall",           # wall | lockstep
    "seed": 0,
    "zenoh": {
        "config": "deploy/zenoh/peer.json5",   # relative to the repo root, or absolute
        "connect": [],          # overrides connect/endpoints when non-empty
        "listen": [],           # overrides listen/endpoints when non-empty
        "mode": "",             # overrides mode when non-empty
        # Mutual TLS (docs/security.md): a folder with ca.pem and <identity>.pem/.key.
        "certificates": "",
        "identity": "",         # certificate name; empty = the service's name
        "access_control": "",   # a Zenoh config file whose access_control block this session enforces too
        "payload_limits": True,  # the graph's payload limits inside Zenoh too (docs/security.md, "Payload limits")
    },
    # priority_prefix: "<3>" before an error line, for journald (auto: when stderr is the journal)
    "log": {"level": "info", "json": False, "priority_prefix": "auto"},
    # test_stall_after_s: watchdog drill; the thread that reports progress
    # (Node.progress) blocks for good this many seconds after start (0 = off)
    "systemd": {"watchdog": True, "test_stall_after_s": 0.0},
}


class SettingsError(ValueError):
    pass


def _settings_module(service: str):
    """services/<service>/settings.py, or None when the service has none."""
    name = f"decompgrind.services.{service}.settings"
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name in (name, f"decompgrind.services.{service}"):
            return None
        raise


def defaults(service: str) -> dict[str, Any]:
    base = copy.deepcopy(COMMON)
    mod = _settings_module(service)
    if mod is not None:
        if getattr(mod, "DEFAULTS", None):
            base[service] = copy.deepcopy(mod.DEFAULTS)
        merge(base, getattr(mod, "COMMON_OVERRIDES", {}), f"services/{service}/settings.py")
    return base


def _parse_scalar(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _coerce(source: str, field: str, default: Any, value: Any) -> Any:
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
    elif isinstance(default, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif isinstance(default, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif isinstance(default, str):
        if isinstance(value, str):
            return value
    elif isinstance(default, list):
        if isinstance(value, list):
            return _coerce_items(source, field, default, value)
    elif isinstance(default, dict):
        if isinstance(value, dict):
            return value
    elif default is None:
        return value
    raise SettingsError(f"{source}: {field}: expected {type(default).__name__}, got {type(value).__name__} ({value!r})")


def _coerce_items(source: str, field: str, default: list, value: list) -> list:
    """A list whose default holds numbers only holds numbers (floats stay
    floats); other lists are taken as they are."""
    kinds = {type(v) for v in default}
    if not default or not kinds <= {int, float}:
        return value
    want: type = float if float in kinds else int
    out = []
    for i, v in enumerate(value):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (want is int and isinstance(v, float)):
            raise SettingsError(f"{source}: {field}[{i}]: expected {want.__name__}, got {type(v).__name__} ({v!r})")
        out.append(want(v))
    return out


def merge(base: dict, update: Mapping, source: str, prefix: str = "", strict_sections: tuple[str, ...] = ()) -> dict:
    """Merge ``update`` into ``base`` in place, checking names and types."""
    for name, value in update.items():
        field = f"{prefix}{name}"
        if name not in base:
            if not prefix and name not in strict_sections:
                continue  # another service's section: not ours to check
            raise SettingsError(f"{source}: {field}: unknown setting")
        default = base[name]
        if isinstance(default, dict) and default and isinstance(value, Mapping):
            merge(default, value, source, prefix=f"{field}.")
        else:
            base[name] = _coerce(source, field, default, value)
    return base


def _known_sections() -> tuple[str, ...]:
    from . import graph
    return tuple(graph.load().services)


def load(service: str, config_file: str | os.PathLike | None = None, overrides: list[str] | None = None,
         env: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Effective settings for ``service``."""
    env = os.environ if env is None else env
    settings = defaults(service)
    own_sections = tuple(k for k in settings if isinstance(settings[k], dict)) + tuple(k for k in COMMON)
    known = _known_sections()

    def apply(update: dict, source: str) -> None:
        foreign = {k: v for k, v in update.items() if k not in settings and k in known}
        for section, value in foreign.items():
            check_section(section, value, source)
        merge(settings, {k: v for k, v in update.items() if k not in foreign}, source, strict_sections=own_sections)

    if config_file:
        path = Path(config_file)
        data = read_toml(path, SettingsError, "settings file")
        unknown = [k for k in data if k not in settings and k not in known]
        if unknown:
            raise SettingsError(f"{path}: {unknown[0]}: unknown setting or section")
        apply(data, str(path))
    for name, raw in sorted(env.items()):
        if not name.startswith(ENV_PREFIX) or name.startswith(ENV_PREFIX + "_"):
            continue
        rest = name[len(ENV_PREFIX):]
        path_parts = rest.lower().split("__")
        if len(path_parts) == 1 and (path_parts[0] not in COMMON or isinstance(COMMON[path_parts[0]], dict)):
            if rest.startswith(NOT_SETTINGS):
                continue
            raise SettingsError(f"environment {name}: {path_parts[0]}: unknown setting (a section's setting is "
                                f"{ENV_PREFIX}<SECTION>__<KEY>)")
        if path_parts[0] not in settings and path_parts[0] not in known:
            raise SettingsError(f"environment {name}: {path_parts[0]}: unknown setting or section")
        apply(_nest(path_parts, _parse_scalar(raw)), f"environment {name}")
    for item in overrides or []:
        if "=" not in item:
            raise SettingsError(f"--set {item}: expected section.key=value")
        dotted, raw = item.split("=", 1)
        parts = dotted.strip().split(".")
        if parts[0] not in settings and parts[0] not in known:
            raise SettingsError(f"--set {dotted}: unknown setting")
        apply(_nest(parts, _parse_scalar(raw.strip())), f"--set {dotted}")
    _check_common(settings)
    return settings


def check_section(section: str, value: Any, source: str) -> None:
    """Check another service's section against that service's defaults
    (names and types); raises SettingsError naming the field."""
    own = defaults(section).get(section)
    if not isinstance(own, dict) or not isinstance(value, Mapping):
        raise SettingsError(f"{source}: {section}: {section} has no settings" if not isinstance(own, dict)
                            else f"{source}: {section}: expected a table of settings")
    merge(copy.deepcopy(own), value, source, prefix=f"{section}.")


def _nest(parts: list[str], value: Any) -> dict:
    out: Any = value
    for part in reversed(parts):
        out = {part: out}
    return out


def _check_common(settings: dict) -> None:
    from .keys import check_cell
    try:
        check_cell(settings["cell"])
    except ValueError as exc:
        raise SettingsError(f"cell: {exc}") from None
    if settings["log"]["priority_prefix"] not in ("auto", "on", "off"):
        raise SettingsError(f"log.priority_prefix: {settings['log']['priority_prefix']!r} is not one of auto, on, off")
    if settings["clock"] not in ("wall", "lockstep"):
        raise SettingsError(f"clock: {settings['clock']!r} is not one of wall, lockstep")


def resolve_path(path: str) -> Path:
    """A settings path: absolute, or relative to the repository root."""
    p = Path(path)
    return p if p.is_absolute() else REPO_ROOT / p
