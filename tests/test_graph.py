"""The declared process graph is the truth: every key a service uses is in
shared/graph.toml, and the runtime refuses anything else."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

from decompgrind.shared import graph, messages, runtime

REPO = Path(__file__).resolve().parents[1]
ROLE_OF_CALL = {"publisher": "publishes", "subscribe": "subscribes", "serve": "serves", "query": "queries"}


def test_graph_loads_and_every_schema_exists():
    g = graph.load()
    assert g.order[0] == "router"
    for spec in g.keys.values():
        assert spec.schema in messages.SCHEMAS, spec
        if spec.reply:
            assert spec.reply in messages.SCHEMAS, spec
    for name in g.order:
        assert (REPO / "services" / name).is_dir(), f"graph lists {name} but services/{name} is missing"


def _is_node(expr: ast.expr) -> bool:
    """`node` or `<anything>.node`: the service runtime's Node (CLI-side
    clients in the same folder use other objects and are not graph services)."""
    return (isinstance(expr, ast.Name) and expr.id == "node") or (isinstance(expr, ast.Attribute) and expr.attr == "node")


def _key_uses(path: Path):
    """(role, key) for every node.<publisher|subscribe|serve|query>("literal", ...) call."""
    tree = ast.parse(path.read_text(), str(path))
    for call in ast.walk(tree):
        if (isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute) and _is_node(call.func.value)
                and call.func.attr in ROLE_OF_CALL and call.args
                and isinstance(call.args[0], ast.Constant) and isinstance(call.args[0].value, str)):
            yield ROLE_OF_CALL[call.func.attr], call.args[0].value, call.lineno


@pytest.mark.parametrize("service", [s for s in graph.load().order])
def test_service_sources_use_only_declared_keys(service):
    g = graph.load()
    uses = []
    for path in sorted((REPO / "services" / service).rglob("*.py")):
        for role, rel, line in _key_uses(path):
            if "/" not in rel:   # not a key (e.g. dict.get-like helpers)
                continue
            uses.append((role, rel))
            assert g.allowed(service, role, rel), f"{path}:{line}: {service} {role} {rel!r} is not in shared/graph.toml"
    declared = g.services[service]
    # the graph should not promise keys the service never touches (stale graph)
    for role in ("publishes", "serves"):
        for pattern in getattr(declared, role):
            concrete = graph.expand(pattern)
            if not any(rel in concrete or rel == pattern for r, rel in uses if r == role):
                pytest.fail(f"shared/graph.toml says {service} {role} {pattern!r}, but services/{service} never does")


def test_runtime_refuses_an_undeclared_key():
    node = runtime.Node("lcfa", {"cell": "cell0", "clock": "wall"})
    with pytest.raises(runtime.UndeclaredKey, match="hw/leader/command"):
        node._check("publishes", "hw/leader/command")
    node._check("publishes", "lcfa/setpoint")
    node._check("serves", "lcfa/status")
