"""The simhw backend's command writer (wall clock): the loop hands each
command pair off and a thread puts it on the bus. Over a real router: every
pair is either sent or superseded by a newer one, the newest always goes
out (the last brake command before a stop), and commands leave in order."""
from __future__ import annotations

import threading
import time

import zenoh
from conftest import client_config

from decompgrind.services.controller.backends.simhw import CommandWriter
from decompgrind.shared import codec
from decompgrind.shared.runtime import Publisher

KEYS = ("grind/cell0/hw/leader/command", "grind/cell0/hw/follower/command")


def command(seq: int) -> dict:
    return {"t": seq * 1e-3, "seq": seq, "u": [0.0, 0.0], "pose_target": [0.0] * 6, "mode": "hold"}


def test_writer_sends_the_newest_pair_and_counts_the_rest(router, zsession):
    got: dict[str, list[int]] = {k: [] for k in KEYS}
    lock = threading.Lock()
    with zenoh.open(client_config(router)) as listener:
        subs = [listener.declare_subscriber(k, lambda s, k=k: (lock.acquire(), got[k].append(
            codec.decode(s.payload.to_bytes())["seq"]), lock.release())) for k in KEYS]
        time.sleep(0.5)      # the subscriptions reach the router
        writer = CommandWriter(tuple(Publisher(k, zsession.declare_publisher(k)) for k in KEYS))
        n = 2000
        for seq in range(n):             # faster than 1 kHz: some pairs must be superseded
            writer.hand_off(command(seq), command(seq))
            if seq % 200 == 0:
                time.sleep(0.002)
        writer.close()
        status = writer.status()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            with lock:
                if all(v and v[-1] == n - 1 for v in got.values()):
                    break
            time.sleep(0.05)
        for s in subs:
            s.undeclare()
    assert not writer.thread.is_alive()
    assert status["commands_written"] + status["commands_superseded"] == n, status
    assert status["commands_written"] > 0 and status["write_latency_us"]["p50"] > 0
    for key, seqs in got.items():
        assert seqs[-1] == n - 1, (key, seqs[-5:])              # the last command went out
        assert seqs == sorted(set(seqs)), key                   # in order, each once
        assert len(seqs) == status["commands_written"], (key, len(seqs), status)
