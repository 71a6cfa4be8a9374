"""Live view: the recorder's Foxglove channels over Foxglove's WebSocket
protocol (foxglove-sdk's server), so a user watches the cell in Foxglove
(Open connection -> ws://HOST:PORT) while it records.

Channels appear as their first message is written (the same topics,
schemas and bytes as in the file; raw msgpack channels are not served, no
viewer decodes them). Scene messages (belt, tool, workpiece, planes) are
sent once per file, so they are repeated every ``relatch_s`` for viewers
that connect later.
"""
from __future__ import annotations

import logging
import time

import foxglove

from decompgrind.shared.settings import SettingsError

from .transcode import Out

log = logging.getLogger("decompgrind.recorder")

LATCHED_PREFIXES = ("/scene/", "/gcsp/planned/planes", "/ctl/state/plane")


class LiveView:
    def __init__(self, host: str, port: int, name: str, relatch_s: float = 1.0):
        self.context = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.context)
        except RuntimeError as exc:   # the port is taken, the host is not ours
            raise SettingsError(f"recorder.live_port: cannot serve on {host}:{port}: {exc}") from None
        self.port = self.server.port
        self.relatch_s = relatch_s
        self._channels: dict[str, foxglove.Channel] = {}
        self._latched: dict[str, Out] = {}
        self._last_relatch = time.monotonic()
        self.sent = 0
        log.info("live view on ws://%s:%d", host, self.port)

    def _channel(self, out: Out) -> foxglove.Channel:
        ch = self._channels.get(out.topic)
        if ch is None:
            schema = foxglove.Schema(name=out.schema.name, encoding=out.schema.encoding, data=out.schema.data)
            ch = foxglove.Channel(out.topic, schema=schema, message_encoding=out.encoding, context=self.context)
            self._channels[out.topic] = ch
        return ch

    def log(self, out: Out, log_time: int) -> None:
        self._channel(out).base.log(out.data, log_time, None)
        self.sent += 1
        if out.topic.startswith(LATCHED_PREFIXES):
            self._latched[out.topic] = out

    def tick(self) -> None:
        now = time.monotonic()
        if now - self._last_relatch >= self.relatch_s:
            self._last_relatch = now
            for out in list(self._latched.values()):
                self._channel(out).base.log(out.data, time.time_ns(), None)

    def close(self) -> None:
        try:
            self.server.stop()
        except Exception:  # already stopped
            pass
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()
