"""The declared process graph (shared/graph.toml), loaded once.

Relative keys use ``{arm}`` for leader/follower; ``expand`` lists the concrete
keys. ``allowed(service, role, key)`` is what the runtime asks before it
declares anything, so a service cannot use a key the graph does not declare.
"""
from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

GRAPH_FILE = Path(__file__).with_name("graph.toml")
ARMS = ("leader", "follower")
ROLES = ("publishes", "subscribes", "serves", "queries")
IMPLICIT_SERVES = ("{service}/config", "{service}/status")


@dataclass(frozen=True)
class KeySpec:
    pattern: str
    schema: str
    rate_hz: float
    kind: str
    qos: str = "event"
    reply: str | None = None
    pool: bool = False          # served by interchangeable replicas (Node.query asks again while none is free)


@dataclass(frozen=True)
class ServiceSpec:
    name: str
    host: str
    summary: str
    publishes: tuple[str, ...] = ()
    subscribes: tuple[str, ...] = ()
    serves: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    watches: tuple[str, ...] = ()


@dataclass(frozen=True)
class Graph:
    order: tuple[str, ...]
    keys: dict[str, KeySpec]
    services: dict[str, ServiceSpec] = field(default_factory=dict)

    def spec_for(self, rel_key: str) -> KeySpec | None:
        """The KeySpec whose pattern matches a concrete relative key."""
        for pattern, spec in self.keys.items():
            if rel_key in expand(pattern):
                return spec
        return None

    def allowed(self, service: str, role: str, rel_key: str) -> bool:
        if role == "serves" and rel_key in [p.format(service=service) for p in IMPLICIT_SERVES]:
            return True
        declared = getattr(self.services[service], role)
        if "**" in declared:
            return True
        return any(rel_key in expand(p) for p in declared)


def expand(pattern: str) -> list[str]:
    if "{arm}" in pattern:
        return [pattern.replace("{arm}", arm) for arm in ARMS]
    return [pattern]


@functools.lru_cache(maxsize=1)
def load(path: Path = GRAPH_FILE) -> Graph:
    with open(path, "rb") as fh:
        raw = tomllib.load(fh)
    keys = {pattern: KeySpec(pattern=pattern, **spec) for pattern, spec in raw["keys"].items()}
    services = {}
    for name, spec in raw["services"].items():
        for role in ROLES:
            for pattern in spec.get(role, []):
                if pattern != "**" and not any(set(expand(pattern)) <= set(expand(k)) for k in keys):
                    raise ValueError(f"{path}: services.{name}.{role}: key {pattern!r} is not declared in [keys]")
        services[name] = ServiceSpec(name=name, **{k: tuple(v) if isinstance(v, list) else v for k, v in spec.items()})
    missing = [n for n in raw["order"] if n not in services]
    if missing:
        raise ValueError(f"{path}: order: unknown services {missing}")
    return Graph(order=tuple(raw["order"]), keys=keys, services=services)
