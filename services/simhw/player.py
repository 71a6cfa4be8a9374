"""A scripted stand-in for the controller on simhw's lockstep protocol.

It is what tests and `decompgrind bench sim` put on the other side of the
lockstep clock when they need a controller they can script exactly: after
``hw/reset {workpiece, seed}`` it answers every tick k (both arm states with
``seq == k``) with both arms' commands for k. The follower is driven into
the belt at a constant normal speed (position-velocity tracking with the
measured external force compensated, like a DOB-based controller), quickly
(``approach_mm_s``) to 1 mm before the leading face touches and from there at
the grinding speed; the leader mirrors the follower. It records the follower's measured state per
tick.

    python -m decompgrind.services.simhw.player --connect tcp/127.0.0.1:7447 \
        --workpiece WP-S1 --seed 3 --ticks 3000 --speed-mm-s 3.8 --out trace.npy

prints one JSON line: ticks, wall_s, realtime_factor. ``--out`` saves the
trace (ticks x [t, x0, x1, dx0, dx1, f0, f1]) as .npy.
"""
from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import numpy as np
import zenoh

from decompgrind.shared import codec, keys, messages
from decompgrind.shared import workpiece as workpieces
from decompgrind.shared.runtime import QOS, query

KP, KD = 360.0, 120.0        # the paper's position and velocity gains (1/s^2, 1/s)


def approach_commands(leader: dict, follower: dict, x_ref: float, speed_m_s: float, mass_f: float,
                      mass_l: float, damping: float) -> tuple[dict, dict]:
    """Commands (ArmCommand maps, no t/seq) that drive the follower to x_ref
    moving at speed_m_s and hold Z, and the leader onto the follower."""
    xf, dxf, ff = follower["x"], follower["dx"], follower["f"]
    xl, dxl, fl = leader["x"], leader["dx"], leader["f"]
    uf = [mass_f * (KP * (x_ref - xf[0]) + KD * (speed_m_s - dxf[0])) - ff[0] + damping * dxf[0],
          mass_f * (KP * (0.0 - xf[1]) + KD * (0.0 - dxf[1])) - ff[1] + damping * dxf[1]]
    ul = [mass_l * (KP * (xf[0] - xl[0]) + KD * (dxf[0] - dxl[0])) - fl[0] + damping * dxl[0],
          mass_l * (KP * (xf[1] - xl[1]) + KD * (dxf[1] - dxl[1])) - fl[1] + damping * dxl[1]]
    return ({"u": ul, "pose_target": list(leader["pose"]), "mode": "speed"},
            {"u": uf, "pose_target": list(follower["pose"]), "mode": "speed"})


class Player:
    def __init__(self, session: zenoh.Session, cell: str, ticks: int, speed_mm_s: float,
                 approach_mm_s: float = 30.0, mass_f: float = 2.5, mass_l: float = 1.5, damping: float = 5.0):
        self.session, self.cell, self.ticks = session, cell, ticks
        self.speed = speed_mm_s * 1e-3
        self.approach = approach_mm_s * 1e-3
        self.x_slow = -np.inf      # where the slow part begins (set from the leading face)
        self.mass_f, self.mass_l, self.damping = mass_f, mass_l, damping
        self.states: dict[int, list] = {}
        self.trace = np.zeros((ticks, 7))
        self.done = threading.Event()
        self.accepting = threading.Event()
        self.answered = 0
        self.last_sent: tuple[bytes, bytes] | None = None
        self.bad = 0
        self.x_ref: float | None = None
        self.lock = threading.Lock()
        self.pubs = [session.declare_publisher(keys.key(cell, f"hw/{arm}/command"), **QOS["control"])
                     for arm in ("leader", "follower")]
        self.subs = [session.declare_subscriber(keys.key(cell, f"hw/{arm}/state"), self._on_state(i))
                     for i, arm in enumerate(("leader", "follower"))]

    def _on_state(self, arm: int):
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = messages.validate("ArmState", codec.decode(sample.payload.to_bytes()))
            except codec.BadMessage:
                self.bad += 1
                return
            with self.lock:
                k = msg["seq"]
                if self.done.is_set() or not self.accepting.is_set():
                    return   # ticks from before our reset are not ours to answer
                if k < self.answered:
                    # simhw re-sent a tick we answered: our command was lost, send it again
                    if k == self.answered - 1 and self.last_sent is not None and arm == 1:
                        for pub, payload in zip(self.pubs, self.last_sent):
                            pub.put(payload)
                    return
                pair = self.states.setdefault(k, [None, None])
                pair[arm] = msg
                if pair[0] is None or pair[1] is None:
                    return
                del self.states[k]
                self._answer(k, pair[0], pair[1])
        return on_sample

    def _answer(self, k: int, leader: dict, follower: dict) -> None:
        if self.x_ref is None:
            self.x_ref = follower["x"][0]
        speed = self.approach if self.x_ref < self.x_slow else self.speed
        self.x_ref += speed * 1e-3
        cl, cf = approach_commands(leader, follower, self.x_ref, speed, self.mass_f, self.mass_l, self.damping)
        z = follower
        self.trace[k] = (z["t"], z["x"][0], z["x"][1], z["dx"][0], z["dx"][1], z["f"][0], z["f"][1])
        self.answered = k + 1
        if self.answered >= self.ticks:
            self.done.set()
            return
        t = z["t"]
        self.last_sent = (codec.encode({"t": t, "seq": k, **cl}), codec.encode({"t": t, "seq": k, **cf}))
        for pub, payload in zip(self.pubs, self.last_sent):
            pub.put(payload)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        for p in self.pubs:
            p.undeclare()


def play(session: zenoh.Session, cell: str, workpiece: str, seed: int, ticks: int, speed_mm_s: float,
         timeout_s: float = 45.0) -> tuple[np.ndarray, float]:
    """Reset simhw, answer ``ticks`` ticks; returns (trace, wall seconds)."""
    player = Player(session, cell, ticks, speed_mm_s)
    try:
        time.sleep(0.2)   # let the subscriptions reach the router before tick 0 goes out
        # after a reset the part faces the belt with its free end, x = height in P
        player.x_slow = -(workpieces.load(workpiece).bounds()[1][0] + 1.0) * 1e-3
        t0 = time.perf_counter()
        query(session, keys.key(cell, "hw/reset"), {"workpiece": workpiece, "seed": seed}, 30.0, "ResetReply")
        # tick 0 may have gone out before the reply: simhw re-sends a waiting tick
        player.accepting.set()
        if not player.done.wait(timeout_s):
            raise TimeoutError(f"player: only {player.answered} of {ticks} ticks within {timeout_s} s "
                               f"(holding half ticks {sorted(player.states)[:4]})")
        return player.trace, time.perf_counter() - t0
    finally:
        player.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="simhw-player", description=__doc__.split("\n\n")[0])
    parser.add_argument("--connect", required=True, help="router endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--cell", default="cell0")
    parser.add_argument("--workpiece", default="WP-S1")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ticks", type=int, default=2000)
    parser.add_argument("--speed-mm-s", type=float, default=3.8)
    parser.add_argument("--out", help="save the trace here (.npy)")
    args = parser.parse_args(argv)
    from decompgrind.shared.settings import REPO_ROOT
    # a peer, like the services: direct loopback links to simhw, not through the router
    conf = zenoh.Config.from_file(str(REPO_ROOT / "deploy/zenoh/peer.json5"))
    conf.insert_json5("connect/endpoints", json.dumps([args.connect]))
    with zenoh.open(conf) as session:
        trace, wall = play(session, args.cell, args.workpiece, args.seed, args.ticks, args.speed_mm_s)
    if args.out:
        np.save(args.out, trace)
    print(json.dumps({"ticks": args.ticks, "wall_s": wall, "realtime_factor": args.ticks * 1e-3 / wall}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
