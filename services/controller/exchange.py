"""Shared memory between the controller's loop process and its bus process
(``controller.realtime.loop_exchange = "shm"``, loopproc.py).

The socket pair costs the loop a pickle and a write per tick (about 11 us
for the tick's command, state and events) and wakes a reader thread in the
loop's process for every arm state pair, a thread that then holds the
loop's GIL while it unpickles. Here:

- arm states (bus -> loop): one ``Seqlock`` slot holding the latest pair;
  the loop's own thread reads it at the start of its tick (nothing runs in
  the loop's process when a state comes). In lockstep the bus side also
  writes one byte to a pipe per pair, which the loop waits on.
- each tick's command, ``ctl/state`` and ``ctl/event`` messages (loop ->
  bus): one record in a ``Ring`` and one byte on a pipe that wakes the bus
  side's receiver, which drains the ring before it reads the socket (the
  socket still carries what is rare: jobs, replies, status, stats).

Records are pickles of plain tuples, dicts, floats and strings: the
command pair flattened (``command_record``), not its dataclasses, which is
what made the socket's pickle cost 11 us (2 us here; marshal is slower,
3 us, and writes a numpy scalar as bytes). One writer and one reader per slot or
ring; the counters are written after the data, which x86's store order
(TSO) keeps in that order for the other core: on a weaker memory model
(ARM) this needs fences that Python cannot give, and the socket exchange
is the one to use there.

The memory is an anonymous shared mapping created before the fork
(``mmap.mmap(-1, n)`` is MAP_SHARED on Linux): the child inherits it, and
nothing is left in /dev/shm when either process is killed.
"""
from __future__ import annotations

import mmap
import os
import pickle
import struct

PROTOCOL = pickle.HIGHEST_PROTOCOL
_U64 = struct.Struct("<Q")
_LEN = struct.Struct("<I")


class Seqlock:
    """The latest value of one writer, read without a lock: the writer makes
    the sequence odd, writes, makes it even; a reader that saw it change (or
    odd) reads again, a bounded number of times: a writer preempted in the
    middle must not hold a realtime reader spinning."""

    TRIES = 200

    def __init__(self, buf: mmap.mmap, offset: int, size: int):
        self.buf, self.off, self.size = buf, offset, size
        self.data_off = offset + 8 + 4
        self.seq = 0                      # writer side: the last sequence written
        self.seen = 0                     # reader side: the last sequence read

    @staticmethod
    def bytes_needed(size: int) -> int:
        return 8 + 4 + size

    def write(self, data: bytes) -> None:
        n = len(data)
        if n > self.size:
            raise ValueError(f"seqlock: a record of {n} bytes is larger than the slot's {self.size}")
        buf, off = self.buf, self.off
        _U64.pack_into(buf, off, self.seq + 1)
        _LEN.pack_into(buf, off + 8, n)
        buf[self.data_off:self.data_off + n] = data
        self.seq += 2
        _U64.pack_into(buf, off, self.seq)

    def read_new(self) -> bytes | None:
        """The value written since the last ``read_new``, or None if none was."""
        buf, off = self.buf, self.off
        for _ in range(self.TRIES):
            s1 = _U64.unpack_from(buf, off)[0]
            if s1 == self.seen:
                return None
            if s1 & 1:
                continue                  # being written: a few microseconds at most
            n = _LEN.unpack_from(buf, off + 8)[0]
            data = buf[self.data_off:self.data_off + n]
            if _U64.unpack_from(buf, off)[0] == s1:
                self.seen = s1
                return data
        return None                       # the writer was preempted mid-write: the next tick reads it


class Ring:
    """Records from one writer to one reader, in order: ``slots`` of ``size``
    bytes; ``put`` refuses (False) when the reader is ``slots`` behind or a
    record is too large, and the writer then sends it another way."""

    def __init__(self, buf: mmap.mmap, offset: int, slots: int, size: int):
        self.buf, self.off, self.slots, self.size = buf, offset, slots, size
        self.head_off, self.tail_off = offset, offset + 8     # head: the writer's; tail: the reader's
        self.base = offset + 16
        self.stride = 4 + size

    @staticmethod
    def bytes_needed(slots: int, size: int) -> int:
        return 16 + slots * (4 + size)

    def put(self, data: bytes) -> bool:
        buf = self.buf
        head = _U64.unpack_from(buf, self.head_off)[0]
        n = len(data)
        if n > self.size or head - _U64.unpack_from(buf, self.tail_off)[0] >= self.slots:
            return False
        at = self.base + (head % self.slots) * self.stride
        _LEN.pack_into(buf, at, n)
        buf[at + 4:at + 4 + n] = data
        _U64.pack_into(buf, self.head_off, head + 1)
        return True

    def get(self) -> bytes | None:
        buf = self.buf
        tail = _U64.unpack_from(buf, self.tail_off)[0]
        if tail == _U64.unpack_from(buf, self.head_off)[0]:
            return None
        at = self.base + (tail % self.slots) * self.stride
        n = _LEN.unpack_from(buf, at)[0]
        data = buf[at + 4:at + 4 + n]
        _U64.pack_into(buf, self.tail_off, tail + 1)
        return data


def _nonblocking_pipe() -> tuple[int, int]:
    r, w = os.pipe()
    os.set_blocking(w, False)            # a full pipe means the reader has enough to wake for
    os.set_blocking(r, False)            # the reader waits in select and drains what is there
    return r, w


def _poke(fd: int) -> None:
    try:
        os.write(fd, b"\0")
    except BlockingIOError:
        pass


class Exchange:
    """Both directions, created before the fork; each process uses its half."""

    STATE_BYTES = 4096                    # two ArmState messages are about 300 bytes
    RING_SLOTS, RING_BYTES = 256, 4096

    def __init__(self) -> None:
        n_state = Seqlock.bytes_needed(self.STATE_BYTES)
        self.mem = mmap.mmap(-1, n_state + Ring.bytes_needed(self.RING_SLOTS, self.RING_BYTES))
        self.states = Seqlock(self.mem, 0, self.STATE_BYTES)
        self.out = Ring(self.mem, n_state, self.RING_SLOTS, self.RING_BYTES)
        self.state_r, self.state_w = _nonblocking_pipe()    # lockstep: a new pair
        self.out_r, self.out_w = _nonblocking_pipe()        # a record in the ring
        self.fallbacks = 0                # loop side: records the ring refused (sent on the socket)

    # -- the bus side
    def put_states(self, leader: dict, follower: dict, arrival: int, received: float, notify: bool) -> None:
        self.states.write(pickle.dumps((leader, follower, arrival, received), PROTOCOL))
        if notify:
            _poke(self.state_w)

    def take_out(self) -> list:
        """Every record the loop has put since the last call, in order."""
        got = []
        while (data := self.out.get()) is not None:
            got.append(pickle.loads(data))
        return got

    def drain_out_pipe(self) -> None:
        try:
            os.read(self.out_r, 65536)
        except BlockingIOError:
            pass

    # -- the loop side
    def read_states(self) -> tuple | None:
        data = self.states.read_new()
        return None if data is None else pickle.loads(data)

    def put_out(self, record: tuple) -> bool:
        """A tick's record; False (counted) if it is too large for a slot or the ring is full."""
        ok = self.out.put(pickle.dumps(record, PROTOCOL))
        if ok:
            _poke(self.out_w)
        else:
            self.fallbacks += 1
        return ok

    def close_fds(self, *fds: int) -> None:
        for fd in fds:
            try:
                os.close(fd)
            except OSError:
                pass


# --- a tick's command as a record ------------------------------------------------------

def command_record(cmd) -> tuple | None:
    """A ``CommandPair`` as plain tuples (a cheap pickle)."""
    if cmd is None:
        return None
    def arm(c) -> tuple:
        return (tuple(c.u), tuple(c.pose_target), c.held, None if c.dx_cmd is None else tuple(c.dx_cmd))
    return (cmd.t, cmd.seq, cmd.mode, arm(cmd.leader), arm(cmd.follower))


def command_from_record(rec: tuple | None):
    from .core import ArmCommand, CommandPair
    if rec is None:
        return None
    t, seq, mode, leader, follower = rec
    return CommandPair(t, seq, mode, ArmCommand(*leader), ArmCommand(*follower))
