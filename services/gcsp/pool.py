"""A pool of GCSP replicas shared by several cells (``gcsp.pool = true``).

Every replica declares ``gcsp/plan`` for the cells it serves
(``grind/<gcsp.cells>/gcsp/plan``; ``cells = "*"``: every cell) as a
*complete* queryable, and only while it is idle. Zenoh's default query
target (BEST_MATCHING) sends a query to one complete queryable, so each
query goes to one free replica; a busy one has withdrawn its declaration.
When no replica is free nothing matches: the query ends at once without a
reply, and the caller's ``Node.query`` asks again every
``runtime.POOL_RETRY_S`` (the graph marks ``gcsp/plan`` with
``pool = true``). The same retry covers a replica that dies under a query:
Zenoh ends that query without a reply and the next free replica takes it.
A query that races a replica's withdrawal (both were sent before the
withdrawal reached the router) waits for that replica's current plan.

Each replica also holds the liveliness token ``alive/gcsp`` of the cells it
serves: the router merges equal tokens, so a cell's watchers see the pool
alive while any replica is (docs/reliability.md, "Planner pool").
"""
from __future__ import annotations

import os
import queue
import socket
import threading
from typing import Callable

import zenoh

from decompgrind.shared import codec, keys
from decompgrind.shared.runtime import QOS, Node, UndeclaredKey


def cell_of(key: str) -> str:
    """The cell of a full key grind/<cell>/..."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != keys.PREFIX:
        raise ValueError(f"{key!r} is not a cell key")
    return parts[1]


class IdleQueryable:
    """A complete queryable on ``key`` that is declared only while none of its
    queries is waiting or being handled. ``callback(query)`` runs on a worker
    thread, one query at a time, so that Zenoh's own thread stays free (the
    replica still answers its status while it plans)."""

    def __init__(self, session: zenoh.Session, key: str, callback: Callable[[zenoh.Query], None]):
        self.session, self.key, self.callback = session, key, callback
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue[zenoh.Query | None] = queue.SimpleQueue()
        self._active = 0
        self._closed = False
        self._queryable = None
        self.taken = 0
        self._worker = threading.Thread(target=self._work, daemon=True, name="pool-worker")
        self._worker.start()
        with self._lock:
            self._offer()

    def _offer(self) -> None:
        if self._queryable is None and not self._closed:
            self._queryable = self.session.declare_queryable(self.key, self._on_query, complete=True)

    def _withdraw(self) -> None:
        if self._queryable is not None:
            self._queryable.undeclare()
            self._queryable = None

    def _on_query(self, query: zenoh.Query) -> None:
        with self._lock:
            self._active += 1
            self.taken += 1
            self._withdraw()
        self._queue.put(query)

    def _work(self) -> None:
        while (query := self._queue.get()) is not None:
            try:
                self.callback(query)
            finally:
                query.drop()                # the final reply: the caller stops waiting
                with self._lock:
                    self._active -= 1
                    if self._active == 0:
                        self._offer()

    @property
    def busy(self) -> bool:
        return self._active > 0

    def undeclare(self) -> None:
        with self._lock:
            self._closed = True
            self._withdraw()
        self._queue.put(None)


class Replica:
    """One replica of the pool: the idle-only queryable for ``rel`` on the
    served cells, their liveliness token, and publishing on the cell of the
    query being answered."""

    def __init__(self, node: Node, rel: str, handler: Callable[[dict], dict], cells: str = "*"):
        if cells != "*":
            keys.check_cell(cells)
        self.node, self.rel, self.cells = node, rel, cells
        self.name = f"{socket.gethostname()}:{os.getpid()}"
        self._current = threading.local()
        answer = node.answer(rel, handler, key=keys.key(cells, rel))

        def on_query(query: zenoh.Query) -> None:
            self._current.cell = cell_of(query.key_expr)
            try:
                answer(query)
            finally:
                self._current.cell = None
        self.queryable = IdleQueryable(node.session, keys.key(cells, rel), on_query)
        self._token = None

    def announce(self) -> None:
        self._token = self.node.session.liveliness().declare_token(keys.alive(self.cells, self.node.service))

    @property
    def cell(self) -> str | None:
        """The cell of the query this thread is answering."""
        return getattr(self._current, "cell", None)

    def publish(self, rel: str, msg: dict) -> None:
        """Put ``msg`` on ``rel`` of the cell being answered (the replica's own
        cell outside a query), with the replica's name."""
        if not self.node.graph.allowed(self.node.service, "publishes", rel):
            raise UndeclaredKey(f"{self.node.service} publishes {rel!r}, which shared/graph.toml does not declare for it")
        spec = self.node.graph.spec_for(rel)
        self.node.session.put(keys.key(self.cell or self.node.cell, rel), codec.encode({**msg, "replica": self.name}),
                              **QOS[spec.qos if spec else "event"])

    def status(self) -> dict:
        return {"pool": self.cells, "replica": self.name, "taken": self.queryable.taken, "busy": self.queryable.busy}

    def close(self) -> None:
        self.queryable.undeclare()
        if self._token is not None:
            self._token.undeclare()
            self._token = None
