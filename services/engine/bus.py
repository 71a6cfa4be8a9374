"""The in-process transport: the runtime's ``Node`` API by direct calls.

``LocalBus`` holds one cell's subscriptions and queryables; ``LocalNode``
is a ``shared.runtime.Node`` whose declarations go to it instead of a Zenoh
session, so that a service's own classes (SimHW, LcfaServer, Vision,
PlanServer, Sequencer) run unchanged in one process. The graph is checked
as on the bus (a service may only use the keys shared/graph.toml declares
for it).

- ``put``: every subscriber of the key is called at once, in the order the
  subscriptions were made, on the caller's stack; the message object is
  passed as it is (the 1 kHz path pays no encoding). A ``BadMessage`` raised
  by a subscriber is counted in that service's ``rejected`` as on the bus.
- ``query``: the request and the reply go through the codec and the
  graph's schemas exactly as over Zenoh (msgpack: tuples become lists,
  arrays keep their dtype, numpy scalars become floats), so that a handler
  sees what it would see on the bus; an error reply raises ``QueryFailed``
  with the text the bus gives.
- ``tap``: a sink that sees every put with its full key (the recorder).
"""
from __future__ import annotations

import logging
from collections import defaultdict
from typing import Any, Callable

from decompgrind.shared import codec, graph, keys, messages
from decompgrind.shared.codec import BadMessage
from decompgrind.shared.runtime import Node, NoReply, QueryFailed, ReplyError

log = logging.getLogger("decompgrind.engine")


class LocalBus:
    def __init__(self, cell: str):
        self.cell = cell
        self.graph = graph.load()
        self.subscribers: dict[str, list[Callable[[dict], None]]] = defaultdict(list)
        self.queryables: dict[str, tuple[Callable[[dict], dict], str, "LocalNode"]] = {}
        self.taps: list[Callable[[str, dict], None]] = []
        self.alive: set[str] = set()

    def put(self, rel: str, msg: dict) -> None:
        for deliver in self.subscribers.get(rel, ()):
            deliver(msg)
        for tap in self.taps:
            tap(rel, msg)

    def query(self, rel: str, request: dict) -> dict:
        full = keys.key(self.cell, rel)
        entry = self.queryables.get(rel)
        if entry is None:
            raise NoReply(f"{full}: no reply: no queryable answered (none is declared, or it went away during the query)")
        handler, req_schema, node = entry
        try:
            req = messages.validate(req_schema, codec.decode(codec.encode(request)))
        except BadMessage as exc:
            node.reject(rel, str(exc))
            raise QueryFailed(f"{full}: bad request: {exc}") from None
        node.received[rel] += 1
        try:
            reply = handler(req)
        except (BadMessage, ReplyError) as exc:
            node.reject(rel, str(exc))
            raise QueryFailed(f"{full}: {exc}") from None
        except QueryFailed:
            raise
        except Exception as exc:
            log.exception("query handler for %s failed", rel)
            raise QueryFailed(f"{full}: internal error: {exc!r}") from None
        spec = self.graph.spec_for(rel)
        msg = codec.decode(codec.encode(reply))
        try:
            return messages.validate(spec.reply, msg) if spec is not None and spec.reply else msg
        except BadMessage as exc:
            raise QueryFailed(f"{full}: bad reply: {exc}") from None


class LocalPublisher:
    """``LocalBus.put`` for one key, without the lookup: it holds the key's
    live subscriber list (later subscriptions land in it) and the taps."""
    __slots__ = ("rel", "bus", "subscribers", "taps")

    def __init__(self, bus: LocalBus, rel: str):
        self.bus, self.rel = bus, rel
        self.subscribers = bus.subscribers[rel]
        self.taps = bus.taps

    def put(self, msg: dict) -> None:
        for deliver in self.subscribers:
            deliver(msg)
        for tap in self.taps:
            tap(self.rel, msg)


class LocalNode(Node):
    """A service's node on a LocalBus (see the module's text)."""

    def __init__(self, service: str, cfg: dict[str, Any], bus: LocalBus):
        super().__init__(service, cfg)
        self.bus = bus

    def open(self) -> "LocalNode":
        self.serve(f"{self.service}/config", lambda _req: self.settings, schema="Any")
        self.serve(f"{self.service}/status", lambda _req: self.status(), schema="Any")
        return self

    def announce(self) -> None:
        self.bus.alive.add(self.service)

    def close(self) -> None:
        self.stopping.set()
        self.bus.alive.discard(self.service)

    def publisher(self, rel: str, qos: str | None = None) -> LocalPublisher:
        self._check("publishes", rel)
        return LocalPublisher(self.bus, rel)

    def subscribe(self, rel: str, callback: Callable[[dict], None], schema: str | None = None,
                  raw: bool = False) -> None:
        self._check("subscribes", rel)
        if raw:
            raise ValueError(f"subscribe({rel!r}, raw=True): the in-process bus has no raw subscriptions; use LocalBus.taps")

        received, reject = self.received, self.reject

        def deliver(msg: dict) -> None:
            received[rel] += 1
            try:
                callback(msg)
            except BadMessage as exc:
                reject(rel, str(exc))
        self.bus.subscribers[rel].append(deliver)

    def serve(self, rel: str, handler: Callable[[dict], dict], schema: str | None = None) -> None:
        self._check("serves", rel)
        spec = self.graph.spec_for(rel)
        self.bus.queryables[rel] = (handler, schema or (spec.schema if spec else "Any"), self)

    def query(self, rel: str, request: dict, timeout: float = 10.0) -> dict:
        self._check("queries", rel)
        return self.bus.query(rel, request)

    def watch(self, service: str, on_change: Callable[[bool], None]) -> None:
        # the engine builds its services before any episode: who is there is known now
        on_change(service in self.bus.alive)

    def wait(self) -> None:
        raise RuntimeError("an in-process service has no loop of its own: the engine drives it")
