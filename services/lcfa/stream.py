"""From the 1 kHz state stream to policy steps: one function for training and serving.

The dataset (recorded streams) and the service (live stream) both run arm
states through a :class:`Decimator`, so the model sees at serving time exactly
the preprocessing it was trained on:

- a policy step happens at every state with ``seq % decimation == phase``
  (phase 0 in service: the tick the controller waits for in lockstep), or,
  where the stream skips that seq, at the first state past it: on the ur
  backend ``seq`` is the robot's cycle (its RTDE clock), and a controller
  that is late reads every second or third one, so the policy keeps its
  20 Hz of robot time instead of slowing with the loop. A stream of
  consecutive seqs (lockstep, simhw, every recording) steps exactly where
  the modulo rule does;
- its input is the mean of the states received since the previous step
  (a box filter over one policy period: the 20 Hz samples are not aliased
  by sensor noise at 1 kHz), the step's own state included;
- a gap in ``seq`` larger than one policy period (the lockstep clock jumps
  during observations, a restart, a lost link) or a ``seq`` that goes
  backwards starts a new sequence: the next step is marked ``fresh`` and the
  recurrent state is reset there. This is a pure function of the stream,
  so lockstep runs stay reproducible.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from operator import add

import numpy as np

# Bilateral control (paper, eq. bi): x_l = x_f and F_l + F_f = 0, so the
# leader state the follower state implies is z_f with the forces negated.
MIRROR = np.array([1.0, 1.0, 1.0, 1.0, -1.0, -1.0])


def arm_z(msg: dict) -> tuple[float, ...]:
    """z = (x0, x1, dx0, dx1, f0, f1) of a validated ArmState message (plain
    floats: the 1 kHz path builds no array per state)."""
    x, dx, f = msg["x"], msg["dx"], msg["f"]
    return (x[0], x[1], dx[0], dx[1], f[0], f[1])


@dataclass(frozen=True)
class PolicyInput:
    seq: int              # the state's seq: the tick this step answers
    z: np.ndarray         # mean state over the policy period (6,)
    fresh: bool           # reset the recurrent state before this step


class Decimator:
    """Streaming resampler from the control rate to the policy rate."""

    def __init__(self, decimation: int, phase: int = 0):
        if decimation < 1:
            raise ValueError(f"decimation must be >= 1, got {decimation}")
        if not 0 <= phase < decimation:
            raise ValueError(f"phase must be in [0, {decimation}), got {phase}")
        self.decimation, self.phase = decimation, phase
        self.last_seq: int | None = None
        # the running sum in plain floats: the same IEEE additions numpy makes,
        # without an array operation per 1 kHz state
        self._sum = [0.0] * 6
        self._count = 0
        self._fresh = True
        self.breaks = 0       # sequence starts after the first (gaps, restarts)

    def reset(self) -> None:
        """Forget the stream: the next step starts a new sequence."""
        self.last_seq = None
        self._sum = [0.0] * 6
        self._count = 0
        self._fresh = True

    def push(self, seq: int, z: Sequence[float]) -> PolicyInput | None:
        """One state z (6 numbers); the policy step's input at a policy tick."""
        last = self.last_seq
        if last is not None and (seq <= last or seq - last > self.decimation):
            self.reset()
            self.breaks += 1
            last = None
        self.last_seq = seq
        self._sum = list(map(add, self._sum, z))
        self._count += 1
        if last is None:        # a stream's first state steps only on the phase itself
            due = seq % self.decimation == self.phase
        else:                   # later: the phase, or the first state past a skipped one
            due = (seq - self.phase) // self.decimation != (last - self.phase) // self.decimation
        if not due:
            return None
        out = PolicyInput(seq, np.array(self._sum) / self._count, self._fresh)
        self._sum = [0.0] * 6
        self._count = 0
        self._fresh = False
        return out


def decimate(seqs: np.ndarray, zs: np.ndarray, decimation: int, phase: int = 0) -> list[PolicyInput]:
    """Run a whole recorded stream (in arrival order) through a Decimator."""
    dec = Decimator(decimation, phase)
    out = []
    for seq, z in zip(seqs.tolist(), np.asarray(zs, dtype=np.float64).tolist()):
        step = dec.push(seq, z)
        if step is not None:
            out.append(step)
    return out
