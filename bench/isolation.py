"""`decompgrind bench isolation`: the controller's loop with and without a
flood of unrelated traffic on the bus, side by side in one run.

The arms host as deployed: router, simhw and the controller on the wall
clock (1 kHz, the controller's own pacer), the controller and simhw peers
on loopback. The flood is a separate publisher process and a separate
subscriber process, both clients of the same router, on keys of another
cell (``grind/flood/...``): bulk samples the size of a point cloud and a
stream of small ones, at the lowest data priority, so that the router and
the machine carry it while the control keys (REAL_TIME, express) cross the
same router for anyone who listens.

The controller and simhw talk over their own peer link, so what a flood can
take from their loop is the machine (CPU, the router's work). What does
cross the router is a setpoint from another host (lcfa on the GPU host): a
control-class (REAL_TIME, express) round trip between two clients of that
router, every 2 ms through both phases, measures what the flood does to it.

Quiet and flooded windows alternate (``--rounds``), so that a change in the
rest of the machine's load hits both alike. Each ``ctl/stats`` window (1 s)
counts toward the phase it lies in; the first window of each phase is
dropped (the transition). Reported per phase: the controller's deadline
misses per second and per cycle, its compute time and wake-up lateness
(p99 over the windows' p99), protective stops and lost peers on ctl/event,
and the flood actually delivered to the subscriber.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import threading
import time

import zenoh

from decompgrind.services.launcher.procset import ProcessSet, client_config
from decompgrind.shared import codec
from decompgrind.shared.realtime import percentiles
from decompgrind.shared.runtime import QOS

FLOOD = "grind/flood"
PING, PONG = "grind/bench/isolation/ping", "grind/bench/isolation/pong"
BULK_BYTES = 256 * 1024
CHATTER_BYTES = 200


def flood(endpoint: str, bulk_hz: float, chatter_hz: float, seconds: float) -> None:
    """The publisher: bulk and chatter at the given rates until the time is up;
    prints what it sent as one JSON line."""
    bulk, chatter = b"\x01" * BULK_BYTES, b"\x02" * CHATTER_BYTES
    qos = dict(priority=zenoh.Priority.DATA_LOW, express=False, congestion_control=zenoh.CongestionControl.DROP)
    sent = {"bulk": 0, "chatter": 0}
    with zenoh.open(client_config(endpoint)) as session:
        pubs = {"bulk": session.declare_publisher(f"{FLOOD}/bulk", **qos),
                "chatter": session.declare_publisher(f"{FLOOD}/chatter", **qos)}
        start = time.monotonic()
        while (now := time.monotonic()) - start < seconds:
            elapsed = now - start
            while sent["bulk"] < elapsed * bulk_hz:
                pubs["bulk"].put(bulk)
                sent["bulk"] += 1
            while sent["chatter"] < elapsed * chatter_hz:
                pubs["chatter"].put(chatter)
                sent["chatter"] += 1
            time.sleep(0.001)
    print(json.dumps(sent), flush=True)


def sink(endpoint: str) -> None:
    """The subscriber: counts what arrives until stdin closes; prints the counts."""
    got = {"bulk": 0, "chatter": 0, "bytes": 0}
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got[str(sample.key_expr).rsplit("/", 1)[-1]] += 1
            got["bytes"] += len(sample.payload)
    with zenoh.open(client_config(endpoint)) as session:
        sub = session.declare_subscriber(f"{FLOOD}/*", on_sample)
        print(json.dumps({"ready": True}), flush=True)
        sys.stdin.read()
        sub.undeclare()
    print(json.dumps(got), flush=True)


def echo(endpoint: str) -> None:
    """The far end of the setpoint-like round trip: a client that answers each ping."""
    with zenoh.open(client_config(endpoint)) as session:
        pub = session.declare_publisher(PONG, **QOS["control"])
        sub = session.declare_subscriber(PING, lambda sample: pub.put(sample.payload.to_bytes()))
        print(json.dumps({"ready": True}), flush=True)
        sys.stdin.read()
        sub.undeclare()


class RoundTrips:
    """Control-class pings through the router every ``period`` s, on a thread;
    each round trip (us) stamped with the time it was sent."""

    def __init__(self, session: zenoh.Session, period: float = 0.002):
        self.period = period
        self.samples: list[tuple[float, float]] = []
        self.lost = 0
        self._pub = session.declare_publisher(PING, **QOS["control"])
        self._got = threading.Event()
        self._sub = session.declare_subscriber(PONG, lambda _s: self._got.set())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="round-trips")
        self._thread.start()

    def _run(self) -> None:
        payload = codec.encode({"t": 0.0, "seq": 0, "z_l_hat": [0.0] * 6})      # setpoint-sized
        while not self._stop.is_set():
            self._got.clear()
            sent = time.monotonic()
            t0 = time.perf_counter()
            self._pub.put(payload)
            if self._got.wait(0.5):
                self.samples.append((sent, (time.perf_counter() - t0) * 1e6))
            else:
                self.lost += 1
            self._stop.wait(max(0.0, self.period - (time.monotonic() - sent)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self._sub.undeclare()
        self._pub.undeclare()


class Stats:
    """ctl/stats windows and ctl/event kinds, stamped with their arrival."""

    def __init__(self, session: zenoh.Session, cell: str):
        self.windows: list[tuple[float, dict]] = []
        self.events: list[tuple[float, str]] = []
        self._subs = [session.declare_subscriber(f"grind/{cell}/ctl/stats", self._on_stats),
                      session.declare_subscriber(f"grind/{cell}/ctl/event", self._on_event)]

    def _on_stats(self, sample: zenoh.Sample) -> None:
        self.windows.append((time.monotonic(), codec.decode(sample.payload.to_bytes())))

    def _on_event(self, sample: zenoh.Sample) -> None:
        self.events.append((time.monotonic(), codec.decode(sample.payload.to_bytes())["kind"]))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


def summarize(windows: list[dict], events: list[str], rtts: list[float], seconds: float) -> dict:
    cycles = sum(w["cycles"] for w in windows)
    rtt = percentiles(rtts) if rtts else {"p50": 0.0, "p99": 0.0, "max": 0.0}
    misses = sum(w["deadline_misses"] for w in windows)
    return {
        "windows": len(windows), "cycles": cycles, "deadline_misses": misses,
        "misses_per_s": misses / max(1e-9, sum(w["window_s"] for w in windows)),
        "miss_rate": misses / cycles if cycles else 0.0,
        "cycles_per_s": cycles / max(1e-9, sum(w["window_s"] for w in windows)),
        "compute_p99_us": max((w["compute_us"]["p99"] for w in windows), default=0.0),
        "compute_p50_us": statistics.median([w["compute_us"]["p50"] for w in windows]) if windows else 0.0,
        "lateness_p99_us": max((w["lateness_us"]["p99"] for w in windows), default=0.0),
        "protective_stops": sum(e == "protective_stop" for e in events),
        "peers_lost": sum(e == "peer_lost" for e in events),
        "relay_rtt_us": rtt, "relay_samples": len(rtts),
        "seconds": seconds,
    }


def measure(seconds: float = 6.0, rounds: int = 2, bulk_hz: float = 40.0, chatter_hz: float = 5000.0,
            overrides: list[str] | None = None) -> dict:
    cell = "bench"
    procs: list[subprocess.Popen] = []
    with ProcessSet(["simhw", "controller"], cell=cell, clock="wall", overrides=overrides) as arms:
        spans: dict[str, list[tuple[float, float]]] = {"quiet": [], "flood": []}
        sent = {"bulk": 0, "chatter": 0}
        with zenoh.open(client_config(arms.endpoint)) as session:
            stats = Stats(session, cell)
            sink_proc = subprocess.Popen([sys.executable, "-m", "decompgrind.bench.isolation", "--sink", arms.endpoint],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, start_new_session=True)
            echo_proc = subprocess.Popen([sys.executable, "-m", "decompgrind.bench.isolation", "--echo", arms.endpoint],
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, start_new_session=True)
            procs += [sink_proc, echo_proc]
            sink_proc.stdout.readline()
            echo_proc.stdout.readline()
            time.sleep(2.0)                       # the loop settles, the echo is matched
            relay = RoundTrips(session)
            try:
                for _ in range(rounds):
                    start = time.monotonic()
                    time.sleep(seconds)
                    spans["quiet"].append((start, time.monotonic()))
                    start = time.monotonic()
                    pub = subprocess.run([sys.executable, "-m", "decompgrind.bench.isolation", "--flood", arms.endpoint,
                                          "--bulk-hz", str(bulk_hz), "--chatter-hz", str(chatter_hz),
                                          "--seconds", str(seconds)], capture_output=True, text=True, timeout=seconds + 60)
                    spans["flood"].append((start, time.monotonic()))
                    if pub.returncode != 0:
                        raise RuntimeError(f"flood publisher failed: {pub.stderr[-2000:]}")
                    for k, v in json.loads(pub.stdout.strip().splitlines()[-1]).items():
                        sent[k] += v
                time.sleep(1.2)                   # the last window arrives
            finally:
                relay.close()
                for proc in procs:
                    proc.stdin.close()
                delivered = json.loads(sink_proc.stdout.readline() or "{}")
                for proc in procs:
                    proc.wait(30)
                stats.close()
    phases = {}
    for phase, ranges in spans.items():
        # a window counts when it lies wholly in the phase (its end is its arrival)
        windows = [w for at, w in stats.windows
                   if any(a + w["window_s"] + 1.0 <= at <= b + 0.2 for a, b in ranges)]
        events = [kind for at, kind in stats.events if any(a <= at <= b for a, b in ranges)]
        rtts = [us for at, us in relay.samples if any(a + 1.0 <= at <= b for a, b in ranges)]
        phases[phase] = summarize(windows, events, rtts, sum(b - a for a, b in ranges))
    flood_s = phases["flood"]["seconds"]
    return {
        "quiet": phases["quiet"], "flood": phases["flood"],
        "flood_sent": sent, "flood_delivered": delivered,
        "flood_mb_s": delivered.get("bytes", 0) / 1e6 / max(1e-9, flood_s),
        "flood_msgs_s": (delivered.get("bulk", 0) + delivered.get("chatter", 0)) / max(1e-9, flood_s),
        "miss_ratio": (phases["flood"]["miss_rate"] / phases["quiet"]["miss_rate"]
                       if phases["quiet"]["miss_rate"] > 0 else None),
        "relay_lost": relay.lost, "rounds": rounds, "seconds_per_phase": seconds,
    }


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="decompgrind bench isolation", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--seconds", type=float, default=6.0, help="length of each quiet and each flooded phase")
    parser.add_argument("--rounds", type=int, default=2, help="quiet/flood pairs")
    parser.add_argument("--bulk-hz", type=float, default=40.0, help=f"{BULK_BYTES // 1024} KiB samples per second")
    parser.add_argument("--chatter-hz", type=float, default=5000.0, help=f"{CHATTER_BYTES} B samples per second")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="settings for simhw and the controller (e.g. controller.realtime.fifo_priority=80)")
    parser.add_argument("--flood", help=argparse.SUPPRESS)
    parser.add_argument("--sink", help=argparse.SUPPRESS)
    parser.add_argument("--echo", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.flood:
        flood(args.flood, args.bulk_hz, args.chatter_hz, args.seconds)
        return 0
    if args.sink:
        sink(args.sink)
        return 0
    if args.echo:
        echo(args.echo)
        return 0
    r = measure(args.seconds, args.rounds, args.bulk_hz, args.chatter_hz, args.set)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"controller loop (1 kHz, wall clock) with and without a flood of unrelated traffic, "
          f"{r['rounds']} x {r['seconds_per_phase']:.0f} s each")
    print(f"  flood delivered: {r['flood_mb_s']:.1f} MB/s, {r['flood_msgs_s']:.0f} msg/s "
          f"(sent {r['flood_sent']}, delivered {r['flood_delivered']})")
    for phase in ("quiet", "flood"):
        p = r[phase]
        print(f"  {phase:5s}: {p['cycles_per_s']:.0f} cycles/s, {p['misses_per_s']:.2f} misses/s "
              f"({100 * p['miss_rate']:.3f} % of cycles), compute p50 {p['compute_p50_us']:.0f} us "
              f"p99 {p['compute_p99_us']:.0f} us, lateness p99 {p['lateness_p99_us']:.0f} us, "
              f"{p['protective_stops']} protective stops, {p['peers_lost']} peers lost ({p['windows']} windows)")
        q = p["relay_rtt_us"]
        print(f"         control-class round trip through the router: p50 {q['p50']:.0f} us p99 {q['p99']:.0f} us "
              f"max {q['max']:.0f} us ({p['relay_samples']} samples)")
    if r["miss_ratio"] is not None:
        print(f"  miss rate flood / quiet: {r['miss_ratio']:.2f}")
    print(f"  round trips without an answer within 0.5 s: {r['relay_lost']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
