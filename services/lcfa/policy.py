"""The served policy as pure logic: follower states in, safe setpoints out.

:class:`Policy` is what the lcfa service runs for every follower state; it
does no I/O, so tests drive it directly with recorded or synthetic streams.
For each state it

1. feeds the :class:`Decimator` (policy step at ``seq % decimation == 0``,
   recurrent state reset after a gap: a pure function of the stream);
2. at a policy step, advances the engine by ONE LSTM time step;
3. never lets out a non-finite setpoint (suppressed and counted, and the
   recurrent state reset: it is poisoned) and clips the rest to the training
   data's range widened by ``clip_margin`` (counted).
"""
from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .model import Checkpoint, load_checkpoint
from .step import make_step, resolve_device
from .stream import Decimator


@dataclass(frozen=True)
class Output:
    seq: int                 # the state's seq this setpoint answers
    z_l_hat: np.ndarray      # (6,), finite, within the clip range
    compute_s: float         # wall time of the step (not cell time)
    fresh: bool              # the recurrent state was reset before this step


# a checkpoint that does not say its control period was trained before
# training recorded it: every such policy learnt from simhw's 1 kHz demonstrations
UNRECORDED_PERIOD_S = 0.001


def step_period(decimation: int, period_s: float) -> float:
    """The policy's step period (s): control ticks per step x the tick."""
    return decimation * period_s


def check_rate(ckpt: Checkpoint, decimation: int, period_s: float) -> None:
    """Refuse to serve a policy at another rate than it was trained at. The
    rate is what the policy learnt (one step = 50 ms of the demonstration),
    not the decimation: a 1 kHz policy at decimation 50 is the same 20 Hz
    policy as at decimation 25 on the UR's 500 Hz."""
    if not (isinstance(period_s, (int, float)) and math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"lcfa.period_s must be a positive number of seconds, got {period_s!r}")
    trained_dec = ckpt.settings.get("decimation")
    if trained_dec is None:
        return
    trained_period = float(ckpt.settings.get("period_s", UNRECORDED_PERIOD_S))
    trained, served = step_period(trained_dec, trained_period), step_period(decimation, period_s)
    if abs(trained - served) > 1e-9 * max(trained, served):
        raise ValueError(f"{ckpt.path}: trained at {1 / trained:g} Hz (decimation {trained_dec} x "
                         f"{trained_period * 1e3:g} ms), served at {1 / served:g} Hz (decimation {decimation} x "
                         f"{period_s * 1e3:g} ms): the policy would run at the wrong rate")


class Policy:
    def __init__(self, ckpt: Checkpoint, device: str = "auto", decimation: int = 50, clip_margin: float = 0.1,
                 period_s: float = UNRECORDED_PERIOD_S):
        check_rate(ckpt, decimation, period_s)
        if not (math.isfinite(clip_margin) and clip_margin >= 0):
            raise ValueError(f"clip_margin must be a finite number >= 0, got {clip_margin}")
        self.ckpt = ckpt
        self.model_id = ckpt.model_id
        self.device = resolve_device(device)
        self.engine = make_step(ckpt.net, ckpt.norm, self.device)
        self.decimator = Decimator(decimation)
        self.period_s = float(period_s)
        self.lo, self.hi = ckpt.clip_range(clip_margin)
        self.steps = 0
        self.resets = 0
        self.clipped = 0
        self.suppressed = 0
        self._times: deque[float] = deque(maxlen=2000)

    @classmethod
    def load(cls, path: str, device: str = "auto", decimation: int = 50, clip_margin: float = 0.1,
             period_s: float = UNRECORDED_PERIOD_S) -> "Policy":
        return cls(load_checkpoint(path), device, decimation, clip_margin, period_s)

    def reset(self) -> None:
        self.decimator.reset()
        self.engine.reset()

    def push(self, seq: int, z: Sequence[float]) -> Output | None:
        """One follower state (validated, finite); a setpoint at policy steps."""
        step = self.decimator.push(seq, z)
        if step is None:
            return None
        if step.fresh:
            self.engine.reset()
            self.resets += 1
        started = time.perf_counter()
        z_l = self.engine.step(step.z)
        compute = time.perf_counter() - started
        self._times.append(compute)
        self.steps += 1
        if not np.isfinite(z_l).all():
            self.suppressed += 1
            self.engine.reset()
            self.decimator.reset()
            return None
        clipped = np.clip(z_l, self.lo, self.hi)
        if not np.array_equal(clipped, z_l):
            self.clipped += 1
        return Output(step.seq, clipped, compute, step.fresh)

    def stats(self) -> dict:
        times = np.array(self._times) * 1e3 if self._times else None
        return {
            "model": self.model_id, "device": self.device, "decimation": self.decimator.decimation,
            "period_s": self.period_s,
            "steps": self.steps, "resets": self.resets, "clipped": self.clipped, "suppressed": self.suppressed,
            "step_ms": None if times is None else {"median": float(np.median(times)),
                                                   "p99": float(np.percentile(times, 99)),
                                                   "max": float(times.max())},
        }
