"""`decompgrind bench controller`: the 1 kHz loop's compute time and deadline
misses, beside an empty paced loop measured in the same run.

Both run at the same time, on the wall clock, against the simulated cell
(router and simhw as their own processes, as deployed), so a stall of the
machine (a shared VM's neighbours, the cell's own processes) falls on both:

1. empty: a child process runs ``shared.realtime.Pacer`` at the control
   period with no work for ``--seconds``, started with the segment: the
   misses the machine causes by itself while the cell runs.
2. controller: ``decompgrind run controller`` (wall clock) drives a
   demonstration segment on WP-T1 (the bilateral law with the simulated
   demonstrator, ctl/state at 1 kHz) for ``--seconds``; its once-a-second
   ``ctl/stats`` windows give compute time per cycle (read the latest
   states, supervisor and law, safety checks, two commands and ctl/state
   published), the loop thread's CPU time for the same work (what the
   work costs without preemption by other threads and processes), and
   deadline misses.

Compute percentiles over the run: p50 = median of the windows' p50, p99 =
the worst window's p99, max = the worst window's max. ``write_us`` is the
part of each cycle spent in the backend's write (for simhw the two
commands' Zenoh puts, which let the GIL go and wait to get it back). Miss rates are misses
per cycle; ``miss_ratio`` = controller / empty, each rate floored at one
miss per run so that the ratio is defined when a loop had none.
Goal: compute p99 <= 150 us, miss_ratio <= 1.5. ``--conditions
quiet,hogs,flood`` runs the measurement once per condition in the same run
and reports each (``conditions``) with the load average before it: ``hogs``
with two CPU-bound processes (``while True: pass``) beside the cell,
``flood`` with another process sending issue 19's query bomb (a 4.2 MB
msgpack array of 4.19 M empty arrays) to ``controller/status`` 4 times a
second from a session without the payload limits. ``--variant "SETTINGS"``
(repeatable, with ``--conditions``) measures each condition once per
variant, in turn, before the next condition: an A/B side by side in one
run. ``--fifo P`` runs both
loops under SCHED_FIFO priority P (root or CAP_SYS_NICE; both processes
get the same; the controller's loop thread, and so the empty loop, run at
P + 1, above the controller's Zenoh threads).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time

from decompgrind.services.launcher.procset import BIN, ProcessSet
from decompgrind.shared import codec, realtime
from decompgrind.shared.runtime import query

CELL = "bench"


def empty_loop(seconds: float, period: float, fifo: int = 0) -> dict:
    got = realtime.prepare(fifo_priority=fifo)
    if fifo and not got["fifo"]:
        raise RuntimeError(f"SCHED_FIFO {fifo} refused (needs root or CAP_SYS_NICE)")
    pacer = realtime.Pacer(period)
    late = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        late.append(pacer.wait())
    return {"cycles": pacer.cycles, "misses": pacer.misses, "miss_rate": pacer.misses / max(1, pacer.cycles),
            "lateness_us": realtime.percentiles([v * 1e6 for v in late])}


def wait_alive(session, service: str, timeout: float = 60.0, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:     # it refused its settings: say why
            raise RuntimeError(f"{service} exited ({proc.returncode}): {proc.stderr.read()[-2000:]}")
        if any(r.ok is not None for r in session.liveliness().get(f"grind/{CELL}/alive/{service}", timeout=1.0)):
            return
        time.sleep(0.1)
    raise RuntimeError(f"{service} did not come up within {timeout} s")


def empty_loop_process(seconds: float, period: float, fifo: int) -> dict:
    out = subprocess.run([sys.executable, "-m", "decompgrind.bench.controller", "--empty-loop",
                          "--seconds", str(seconds), "--period", str(period), "--fifo", str(fifo)],
                         capture_output=True, text=True, timeout=seconds + 60)
    if out.returncode != 0:
        raise RuntimeError(f"empty loop failed: {out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def controller_run(cell: ProcessSet, session, seconds: float, period: float, fifo: int,
                   beside=None, overrides: tuple[str, ...] = ()) -> dict:
    """The controller's segment; ``beside()`` runs in a thread for the
    segment's duration (the empty loop) and its result is returned too.
    ``overrides`` are the controller's own ``--set SECTION.KEY=VALUE``."""
    cmd = [str(BIN), "run", "controller", "--cell", CELL, "--clock", "wall",
           "--set", f'zenoh.connect=["{cell.endpoint}"]', "--set", f"controller.period_s={period}",
           "--set", f"controller.realtime.fifo_priority={fifo}"]
    for o in overrides:
        cmd += ["--set", o]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    windows: list[dict] = []
    lock = threading.Lock()

    def on_stats(sample) -> None:
        with lock:
            windows.append(codec.decode(sample.payload.to_bytes()))
    sub = session.declare_subscriber(f"grind/{CELL}/ctl/stats", on_stats)
    reply: dict = {}
    try:
        wait_alive(session, "controller", proc=proc)
        query(session, f"grind/{CELL}/hw/reset", {"workpiece": "WP-T1", "seed": 0}, 30)
        time.sleep(1.5)          # the controller holds the arms; the first stats window is start-up
        with lock:
            windows.clear()
        request = {"id": "bench", "method": "demonstrate", "plane": [0.0, 0.0, 0.5], "timeout_s": seconds,
                   "lead_mm": 20.0}
        worker = threading.Thread(target=lambda: reply.update(
            query(session, f"grind/{CELL}/ctl/segment", request, seconds + 60)), daemon=True)
        side: dict = {}
        side_thread = threading.Thread(target=lambda: side.update(beside()), daemon=True) if beside else None
        worker.start()
        if side_thread is not None:
            side_thread.start()
        time.sleep(seconds)
        worker.join(30)
        # the commands' own latency when they leave on the writer thread
        # (controller.realtime.write_thread): hand-off to put done, last 4096
        status = query(session, f"grind/{CELL}/controller/status", {}, 10)
        if side_thread is not None:
            side_thread.join(seconds + 90)
        with lock:
            got = [w for w in windows if w["cycles"] > 0]
    finally:
        sub.undeclare()
        proc.terminate()
        try:
            proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
    if not got:
        raise RuntimeError("no ctl/stats from the controller")
    cycles = sum(w["cycles"] for w in got)
    misses = sum(w["deadline_misses"] for w in got)
    return {
        "cycles": cycles, "misses": misses, "miss_rate": misses / cycles, "windows": len(got),
        "compute_us": {"p50": statistics.median(w["compute_us"]["p50"] for w in got),
                       "p99": max(w["compute_us"]["p99"] for w in got),
                       "max": max(w["compute_us"]["max"] for w in got)},
        "cpu_us": {"p50": statistics.median(w["cpu_us"]["p50"] for w in got),
                   "p99": max(w["cpu_us"]["p99"] for w in got),
                   "max": max(w["cpu_us"]["max"] for w in got)},
        **{key: {"p50": statistics.median(w[key]["p50"] for w in got),
                 "p99": max(w[key]["p99"] for w in got),
                 "max": max(w[key]["max"] for w in got)} for key in ("lateness_us", "write_us")},
        "segment_reason": reply.get("reason"),
        "writer": {k: status[k] for k in ("commands_written", "commands_superseded", "write_latency_us")
                   if k in status},
        **({"beside": side} if beside else {}),
    }


def realtime_loop_priority(fifo: int) -> int:
    from decompgrind.services.controller.settings import DEFAULTS
    return fifo + 1 if fifo and DEFAULTS["realtime"]["loop_above_zenoh"] else fifo


def ur_arms(overrides: tuple[str, ...]) -> tuple[list[str], tuple[str, ...]]:
    """The simulated URs (services/ursim) on addresses of their own, and the
    controller's settings for the ur backend against them (real ur_rtde)."""
    from decompgrind.services.ursim.settings import DEFAULTS as URSIM, controller_overrides
    hosts = {"leader_host": "127.0.99.2", "follower_host": "127.0.99.3"}
    ursim = [f'ursim.{k}="{v}"' for k, v in hosts.items()] + ['ursim.cell.workpiece="WP-T1"']
    # a 2 Hz watchdog: on a loaded machine a 100 Hz one stops the arms mid-run
    # (tests/test_rtde_cell.py), and the run would measure a held cell
    return ursim, tuple(controller_overrides({**URSIM, **hosts})) + ("controller.ur.watchdog_hz=2.0",) + overrides


def measure(seconds: float, period: float, fifo: int = 0, sequential: bool = False,
            overrides: tuple[str, ...] = (), arms: str = "simhw", disturbance: "Disturbance | None" = None) -> dict:
    cell_overrides: list[str] = []
    if arms == "ur":
        cell_overrides, overrides = ur_arms(overrides)
        period = 0.002                          # e-series RTDE
    with ProcessSet([arms if arms == "simhw" else "ursim"], cell=CELL, clock="wall",
                    overrides=cell_overrides) as cell:
        if disturbance is not None:
            disturbance.start(cell.endpoint)
        try:
            return _measure(cell, seconds, period, fifo, sequential, overrides, arms)
        finally:
            if disturbance is not None:
                disturbance.stop()


def _measure(cell: ProcessSet, seconds: float, period: float, fifo: int, sequential: bool,
             overrides: tuple[str, ...], arms: str) -> dict:
    with cell.session() as session:
        # the controller's loop thread runs one step above its Zenoh threads
        # (controller.realtime.loop_above_zenoh): the empty loop gets the same
        loop_fifo = realtime_loop_priority(fifo)
        if sequential:      # the empty loop first, the controller after it
            empty = empty_loop_process(seconds, period, loop_fifo)
            ctl = controller_run(cell, session, seconds, period, fifo, overrides=overrides)
        else:
            ctl = controller_run(cell, session, seconds, period, fifo,
                                 beside=lambda: empty_loop_process(seconds, period, loop_fifo),
                                 overrides=overrides)
            empty = ctl.pop("beside")
    if not empty:
        raise RuntimeError("the empty loop beside the controller gave no result")
    floor_c, floor_e = 1.0 / ctl["cycles"], 1.0 / empty["cycles"]
    return {
        "period_s": period, "seconds": seconds, "fifo_priority": fifo,
        "compute_us": ctl["compute_us"], "cpu_us": ctl["cpu_us"], "lateness_us": ctl["lateness_us"],
        "write_us": ctl["write_us"], "writer": ctl["writer"], "controller_overrides": list(overrides),
        "miss_rate": ctl["miss_rate"], "empty_miss_rate": empty["miss_rate"],
        "miss_ratio": max(ctl["miss_rate"], floor_c) / max(empty["miss_rate"], floor_e),
        "cycles": ctl["cycles"], "empty_cycles": empty["cycles"],
        "empty_lateness_us": empty["lateness_us"], "windows": ctl["windows"],
        "segment_reason": ctl["segment_reason"], "empty_loop": "sequential" if sequential else "concurrent",
        "arms": arms,
        "goal": {"compute_p99_us": 150.0, "miss_ratio": 1.5},
    }


HOG = "while True: pass"


def flood_process(seconds: float, endpoint: str, rate_hz: float = 4.0) -> None:
    """Issue 19's query bomb from a session of its own, without the graph's
    payload limits (an attacker's Zenoh has none)."""
    import msgpack
    import zenoh
    from decompgrind.services.launcher.procset import client_config
    import signal
    payload = msgpack.packb({"v": 1, "x": [[]] * 4_190_000})
    conf = client_config(endpoint)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with zenoh.open(conf) as s:
        end = time.monotonic() + seconds
        sent = answered = 0
        while time.monotonic() < end and not stop.is_set():
            t0 = time.monotonic()
            answered += sum(1 for r in s.get(f"grind/{CELL}/controller/status", payload=payload, timeout=0.2)
                            if r.ok is not None)
            sent += 1
            time.sleep(max(0.0, 1.0 / rate_hz - (time.monotonic() - t0)))
    print(json.dumps({"sent": sent, "answered": answered, "bytes": len(payload)}))


class Disturbance:
    """The processes of one condition, started before and stopped after."""

    def __init__(self, condition: str, seconds: float):
        self.condition, self.seconds = condition, seconds
        self.procs: list[subprocess.Popen] = []
        self.result: dict = {}

    def start(self, endpoint: str) -> None:
        if self.condition == "hogs":
            self.procs = [subprocess.Popen([sys.executable, "-c", HOG]) for _ in range(2)]
        elif self.condition == "flood":
            self.procs = [subprocess.Popen([sys.executable, "-m", "decompgrind.bench.controller", "--flood",
                                            "--seconds", str(self.seconds + 600), "--endpoint", endpoint],
                                           stdout=subprocess.PIPE, text=True)]

    def stop(self) -> dict:
        for p in self.procs:
            if self.condition == "flood":
                p.terminate()            # it runs until the measurement is done
                try:
                    out, _ = p.communicate(timeout=30)
                    self.result = json.loads(out.strip().splitlines()[-1])
                except (subprocess.TimeoutExpired, ValueError, IndexError):
                    p.kill()
            else:
                p.kill()
                p.wait(5)
        return self.result


def measure_condition(condition: str, seconds: float, period: float, fifo: int, overrides: tuple[str, ...]) -> dict:
    load_before = os.getloadavg()
    disturbance = Disturbance(condition, seconds)
    r = measure(seconds, period, fifo, overrides=overrides, disturbance=disturbance)
    r["load_average_before"] = [round(v, 2) for v in load_before]
    r["load_average_after"] = [round(v, 2) for v in os.getloadavg()]
    if disturbance.result:
        r["flood"] = disturbance.result
    return r


def measure_conditions(conditions: list[str], seconds: float, period: float, fifo: int,
                       overrides: tuple[str, ...]) -> dict:
    out = {c: measure_condition(c, seconds, period, fifo, overrides) for c in conditions}
    return {"conditions": out, "seconds": seconds, "fifo_priority": fifo, "controller_overrides": list(overrides)}


def measure_variants(variants: list[tuple[str, ...]], conditions: list[str], seconds: float, period: float,
                     fifo: int, overrides: tuple[str, ...]) -> dict:
    """Each condition measured for every variant in turn, before the next
    condition: the variants of one condition meet the same machine within
    a minute of each other (side by side in one run)."""
    out: list[dict] = [{"controller_overrides": list(overrides + v), "conditions": {}} for v in variants]
    for condition in conditions:
        for v, slot in zip(variants, out):
            slot["conditions"][condition] = measure_condition(condition, seconds, period, fifo, overrides + v)
    return {"variants": out, "seconds": seconds, "fifo_priority": fifo}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="decompgrind bench controller", description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each of the two runs")
    parser.add_argument("--period", type=float, default=0.001, help="control period (s)")
    parser.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority for both loops (0: off)")
    parser.add_argument("--sequential", action="store_true",
                        help="run the empty loop before the controller instead of beside it")
    parser.add_argument("--set", action="append", default=[], metavar="controller.KEY=VALUE",
                        help="a controller setting for this run (A/B comparisons), e.g. "
                             "controller.realtime.gil_switch_interval_s=0")
    parser.add_argument("--conditions", default="",
                        help="comma-separated, each measured in turn in this run: quiet, hogs, flood (simhw arms)")
    parser.add_argument("--variant", action="append", default=[], metavar='"controller.KEY=VALUE ..."',
                        help="with --conditions: a set of controller settings (space-separated) to compare; "
                             "each condition is measured for every variant in turn")
    parser.add_argument("--arms", choices=("simhw", "ur", "both"), default="simhw",
                        help="ur: the ur backend (real ur_rtde) against two simulated URs (services/ursim), "
                             "at 500 Hz; both: simhw then ur, both at 500 Hz, side by side")
    parser.add_argument("--empty-loop", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--flood", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", default="", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.empty_loop:
        print(json.dumps(empty_loop(args.seconds, args.period, args.fifo)))
        return 0
    if args.flood:
        flood_process(args.seconds, args.endpoint)
        return 0
    variants = [tuple(v.split()) for v in args.variant]
    bad = [o for o in args.set + [o for v in variants for o in v] if not o.startswith("controller.") or "=" not in o]
    if bad:
        parser.error(f"--set {bad[0]}: expected controller.KEY=VALUE")
    # the backend is which arms run, not a setting to pass on: "ur" is the
    # ur backend beside the simhw one in this run (the command)
    backends = [o.split("=", 1)[1].strip().strip('"') for o in args.set if o.split("=", 1)[0].strip() == "controller.backend"]
    if backends:
        if backends[-1] not in ("simhw", "ur"):
            parser.error(f"--set controller.backend={backends[-1]!r}: expected \"simhw\" or \"ur\"")
        args.arms = "both" if backends[-1] == "ur" else "simhw"
        args.set = [o for o in args.set if o.split("=", 1)[0].strip() != "controller.backend"]
    conditions = [c for c in args.conditions.split(",") if c]
    unknown = [c for c in conditions if c not in ("quiet", "hogs", "flood")]
    if unknown:
        parser.error(f"--conditions: unknown {unknown[0]!r} (quiet, hogs, flood)")
    if conditions and args.arms != "simhw":
        parser.error("--conditions: with --arms simhw only")
    if variants and not conditions:
        parser.error("--variant: with --conditions only")
    if conditions:
        try:
            r = (measure_variants(variants, conditions, args.seconds, args.period, args.fifo, tuple(args.set))
                 if variants else measure_conditions(conditions, args.seconds, args.period, args.fifo, tuple(args.set)))
        except RuntimeError as exc:
            print(f"decompgrind bench controller: {exc}", file=sys.stderr)
            return 1
        if args.json:
            print(json.dumps(r))
            return 0
        if not variants:
            print(f"controller loop, {r['seconds']:.0f} s per condition (demonstration on WP-T1, wall clock)")
            report_conditions(r["conditions"])
        for v in r.get("variants", []):
            print(" ".join(v["controller_overrides"]) or "(defaults)")
            report_conditions(v["conditions"])
        return 0
    runs = ("simhw", "ur") if args.arms == "both" else (args.arms,)
    period = 0.002 if args.arms == "both" else args.period
    results = []
    for arms in runs:
        try:
            results.append(measure(args.seconds, period, args.fifo, args.sequential, tuple(args.set), arms))
        except RuntimeError as exc:
            print(f"decompgrind bench controller ({arms}): {exc}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else {r["arms"]: r for r in results}))
        return 0
    if len(results) == 2:
        side_by_side(results)
        return 0
    for r in results:
        report(r)
    return 0


def report_conditions(conditions: dict) -> None:
    for name, c in conditions.items():
        print(f"  {name:6s} load {c['load_average_before'][0]:.1f}: compute p50 {c['compute_us']['p50']:.0f} "
              f"p99 {c['compute_us']['p99']:.0f} us (CPU p99 {c['cpu_us']['p99']:.0f}, write p99 "
              f"{c['write_us']['p99']:.0f}), misses {c['miss_rate'] * 100:.2f} % "
              f"(empty loop {c['empty_miss_rate'] * 100:.2f} %), miss ratio {c['miss_ratio']:.2f}, "
              f"segment {c['segment_reason']}")


def side_by_side(results: list[dict]) -> None:
    """simhw and ur backends at the same period, one row per figure."""
    a, b = results
    print(f"controller loop at {1 / a['period_s']:.0f} Hz, {a['seconds']:.0f} s each (demonstration on WP-T1, "
          f"wall clock{', SCHED_FIFO %d' % a['fifo_priority'] if a['fifo_priority'] else ''})")
    print(f"  {'':26s} {a['arms'] + ' backend':>16s} {b['arms'] + ' backend':>16s} {'ratio':>7s}")

    def row(name: str, get, unit: str = "us") -> None:
        va, vb = get(a), get(b)
        ratio = f"{vb / va:7.2f}" if va else "      -"
        print(f"  {name:26s} {va:13.0f} {unit} {vb:13.0f} {unit} {ratio}")
    for part in ("p50", "p99", "max"):
        row(f"compute {part}", lambda r, p=part: r["compute_us"][p])
    for key, name in (("cpu_us", "CPU of it"), ("write_us", "write")):
        for part in ("p50", "p99"):
            row(f"{name} {part}", lambda r, k=key, p=part: r[k][p])
    print(f"  {'misses':26s} {a['miss_rate'] * 100:14.2f} % {b['miss_rate'] * 100:14.2f} %")
    print(f"  {'empty loop misses':26s} {a['empty_miss_rate'] * 100:14.2f} % {b['empty_miss_rate'] * 100:14.2f} %")
    print(f"  {'miss ratio (goal <= 1.5)':26s} {a['miss_ratio']:16.2f} {b['miss_ratio']:16.2f}")
    print(f"  {'cycles':26s} {a['cycles']:16d} {b['cycles']:16d}")


def report(r: dict) -> None:
    c, u, l, e = r["compute_us"], r["cpu_us"], r["lateness_us"], r["empty_lateness_us"]
    rt = f", SCHED_FIFO {r['fifo_priority']}" if r["fifo_priority"] else ""
    print(f"controller loop at {1 / r['period_s']:.0f} Hz on the {r['arms']} backend's arms, {r['seconds']:.0f} s each "
          f"(demonstration on WP-T1, wall clock{rt})")
    print(f"  compute:      p50 {c['p50']:.0f} us  p99 {c['p99']:.0f} us  max {c['max']:.0f} us   (goal p99 <= 150 us)")
    print(f"  CPU of it:    p50 {u['p50']:.0f} us  p99 {u['p99']:.0f} us  max {u['max']:.0f} us   (the same, minus preemption)")
    w = r["write_us"]
    print(f"  of it, write: p50 {w['p50']:.0f} us  p99 {w['p99']:.0f} us  max {w['max']:.0f} us   "
          f"(the two commands' puts, or their hand-off to the writer thread)")
    if "write_latency_us" in r["writer"]:
        wl = r["writer"]["write_latency_us"]
        print(f"  writer thread: hand-off to sent p50 {wl['p50']:.0f} us  p99 {wl['p99']:.0f} us  max {wl['max']:.0f} us, "
              f"{r['writer']['commands_superseded']} of {r['writer']['commands_written'] + r['writer']['commands_superseded']} pairs superseded")
    print(f"  wake-up late: p50 {l['p50']:.0f} us  p99 {l['p99']:.0f} us  max {l['max']:.0f} us")
    print(f"  misses:       {r['miss_rate'] * 100:.2f} % of {r['cycles']} cycles")
    print(f"  empty loop ({r['empty_loop']}): {r['empty_miss_rate'] * 100:.2f} % of {r['empty_cycles']} cycles, "
          f"wake-up late p99 {e['p99']:.0f} us")
    print(f"  miss ratio:   {r['miss_ratio']:.2f}   (goal <= 1.5)")


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
