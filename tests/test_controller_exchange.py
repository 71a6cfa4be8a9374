"""The loop process's shared memory (services/controller/exchange.py): the
seqlock slot gives the latest value once, the ring gives every record in
order across a fork and refuses what it cannot hold, so that the loop
sends it on the socket instead."""
from __future__ import annotations

import multiprocessing
import os

from decompgrind.services.controller.core import ArmCommand, CommandPair
from decompgrind.services.controller.exchange import Exchange, command_from_record, command_record

POSE = (-0.05, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_states_slot_gives_the_latest_pair_once():
    ex = Exchange()
    assert ex.read_states() is None
    leader, follower = {"t": 0.001, "seq": 1, "x": [0.1, 0.2]}, {"t": 0.001, "seq": 1, "x": [0.3, 0.4]}
    ex.put_states(leader, follower, 1, 5.0, notify=False)
    ex.put_states({**leader, "seq": 2}, {**follower, "seq": 2}, 2, 6.0, notify=True)
    got = ex.read_states()
    assert got == ({**leader, "seq": 2}, {**follower, "seq": 2}, 2, 6.0)
    assert ex.read_states() is None            # nothing new since
    assert os.read(ex.state_r, 100) == b"\0"   # one poke, for the notified pair only


def _produce(ex: Exchange, n: int) -> None:
    for k in range(n):
        while not ex.put_out((k, [], {"seq": k})):
            pass                                # the ring is full: wait for the reader
    os._exit(0)


def test_ring_carries_every_record_in_order_across_a_fork():
    ex = Exchange()
    n = 3 * ex.RING_SLOTS
    proc = multiprocessing.get_context("fork").Process(target=_produce, args=(ex, n))
    proc.start()
    got: list = []
    while len(got) < n:
        got += ex.take_out()
    proc.join(10)
    assert [r[0] for r in got] == list(range(n)) and got[-1][2] == {"seq": n - 1}


def test_ring_refuses_what_it_cannot_hold_and_counts_it():
    ex = Exchange()
    assert not ex.put_out(("x" * (ex.RING_BYTES + 1),))  # too large for a slot
    for k in range(ex.RING_SLOTS):
        assert ex.put_out((k,))
    assert not ex.put_out(("one too many",))             # the reader is a whole ring behind
    assert ex.fallbacks == 2
    assert len(ex.take_out()) == ex.RING_SLOTS and ex.put_out(("room again",))


def test_a_command_pair_survives_its_record():
    cmd = CommandPair(1.25, 1250, "demonstrate", ArmCommand((0.1, -0.2), POSE),
                      ArmCommand((0.3, 0.4), POSE, held=True, dx_cmd=(0.0, 0.001)))
    assert command_from_record(command_record(cmd)) == cmd
    assert command_from_record(command_record(None)) is None
