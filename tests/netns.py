"""Hosts as Linux network namespaces: the harness of the multi-host and fault tests.

    lab = Lab(tmp_path, overrides=FAST).start()     # arms, gpu and ops hosts
    try:
        result = lab.grind("WP-S1", "csp-hyb")      # `decompgrind grind` on the ops host
        lab.kill("gcsp"); lab.cut("arms", "gpu")    # faults
    finally:
        lab.close()

One namespace per lab host of deploy/hosts: arms (router, simhw, controller),
gpu (lcfa, gcsp) and ops (vision, sequencer, recorder). Each has its
loopback and one veth link to the arms host, a /30 of 10.250.0.0/24 per
link, with both ends created inside the namespaces: nothing is routed,
bridged or addressed outside them, so no packet can leave what this run
created. Names carry a random tag per run; ``Lab.close`` (the fixtures'
finalizers) stops the services, kills whatever still runs inside the
namespaces and deletes them.

Every host runs its services exactly from its deploy/hosts/<host> files
(host.env, settings.toml, services) in the closed-bench variant those
files document: no certificates, deploy/zenoh/{peer,client,router}.json5,
clients connecting to tcp/<arms address>:7447, the router listening on
tcp/0.0.0.0:7447 of the arms namespace. On top come the test's settings,
the simulator's calibration (services/sequencer/calibration.toml, which
every sequencer verb applies to its own cell too), and two deviations for
this machine (``HOST_OVERRIDES``): the GPU host computes on the CPU, and
the controller does not take SCHED_FIFO on a shared 2-core VM. Each host's services are a ``ProcessSet`` (the launcher,
services/launcher/procset.py) whose commands run under ``ip netns exec``:
the launcher supervises and restarts them as it does on one machine.

The test itself reaches the bus through a Unix socket the router also
listens on: a file, not an address, so it needs no route into the
namespaces, and it stays attached when a link between hosts is cut.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import zenoh

from decompgrind.services.launcher.procset import ProcessSet, client_config
from decompgrind.services.sequencer.runner import calibration_overrides
from decompgrind.shared import codec, graph, keys

from test_deploy_hosts import HOSTS, read_env, services_of

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).with_name("decompgrind")
IP = shutil.which("ip") or "/usr/sbin/ip"
LAB_HOSTS = ("arms", "gpu", "ops")
# Links to the arms host: (arms end, other end), a /30 each.
LINKS = {"gpu": ("10.250.0.1", "10.250.0.2"), "ops": ("10.250.0.5", "10.250.0.6")}
ROUTER_PORT = 7447
HOST_OVERRIDES = {
    "arms": ["controller.realtime.fifo_priority=0", "controller.realtime.mlockall=false"],
    "gpu": ['lcfa.device="cpu"', 'gcsp.device="cpu"'],
    "ops": [],
}

# A short lockstep episode for these tests: one update, half a second of
# grinding per plane, one sensor view, brisk moves and a small planner search.
# It is still the whole loop: observe, plan, approach, grind, observe.
SHORT_EPISODE = [
    "sequencer.max_updates=1", "sequencer.hybrid_duration_s=0.5", "vision.views=1",
    "controller.move.speed_mm_s=60", "controller.move.accel_mm_s2=600", "controller.move.turn_rad_s=1.5",
    "gcsp.directions=24", "gcsp.candidates=4", "gcsp.refine_starts=1", "gcsp.refine_population=16",
    "gcsp.refine_iterations=1", "gcsp.max_cloud_points=800", "gcsp.max_target_points=600",
    "gcsp.grid_cells=8000", "gcsp.volume_samples=1500",
]


def require() -> None:
    """Skip the calling test, saying why, where the lab cannot run."""
    import pytest
    reason = unavailable()
    if reason:
        pytest.skip(reason)


def unavailable() -> str | None:
    """Why this machine cannot run the lab, or None when it can."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if not Path(IP).exists():
        return "iproute2 (ip) is not installed"
    probe = f"dgprobe{uuid.uuid4().hex[:6]}"
    made = subprocess.run([IP, "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` failed: {made.stderr.strip()}"
    subprocess.run([IP, "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    proc = subprocess.run([IP, *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {proc.stderr.strip()}")


class Namespaces:
    """The lab's network: a namespace per host, veth links to the arms host."""

    def __init__(self, hosts: tuple[str, ...] = LAB_HOSTS):
        self.tag = uuid.uuid4().hex[:8]
        self.names = {h: f"dg{self.tag}{h}" for h in hosts}
        self.created: list[str] = []

    def device(self, host: str, peer: str) -> str:
        return f"to-{peer}"

    def create(self) -> "Namespaces":
        for host, ns in self.names.items():
            _ip("netns", "add", ns)
            self.created.append(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        arms = self.names["arms"]
        for host, (arms_addr, addr) in LINKS.items():
            if host not in self.names:
                continue
            ns = self.names[host]
            # both ends are created inside the namespaces: the root namespace never sees them
            _ip("link", "add", self.device("arms", host), "netns", arms, "type", "veth",
                "peer", "name", self.device(host, "arms"), "netns", ns)
            _ip("-n", arms, "addr", "add", f"{arms_addr}/30", "dev", self.device("arms", host))
            _ip("-n", ns, "addr", "add", f"{addr}/30", "dev", self.device(host, "arms"))
        for host in LINKS:
            if host in self.names:
                self.set_link(host, True)
        return self

    def set_link(self, host: str, up: bool) -> None:
        """Bring the link between the arms host and ``host`` up or down (both ends)."""
        state = "up" if up else "down"
        _ip("-n", self.names["arms"], "link", "set", self.device("arms", host), state)
        _ip("-n", self.names[host], "link", "set", self.device(host, "arms"), state)

    def prefix(self, host: str) -> list[str]:
        return [IP, "netns", "exec", self.names[host]]

    def host_of_pid(self, pid: int) -> str | None:
        """The host whose namespace the process is in (None: not ours)."""
        name = subprocess.run([IP, "netns", "identify", str(pid)], capture_output=True, text=True).stdout.strip()
        return next((h for h, ns in self.names.items() if ns == name), None)

    def pids(self, host: str) -> list[int]:
        out = subprocess.run([IP, "netns", "pids", self.names[host]], capture_output=True, text=True).stdout
        return [int(p) for p in out.split()]

    def delete(self) -> None:
        """Kill what still runs inside our namespaces (only our processes live
        there), then delete them."""
        for host, ns in self.names.items():
            if ns not in self.created:
                continue
            for pid in self.pids(host):
                try:
                    os.kill(pid, 9)
                except ProcessLookupError:
                    pass
        for ns in reversed(self.created):
            for _ in range(20):
                if subprocess.run([IP, "netns", "del", ns], capture_output=True).returncode == 0:
                    break
                time.sleep(0.1)
        self.created.clear()


def plain_env(host: str, arms_address: str | None) -> dict[str, str]:
    """A host's host.env in the closed-bench variant its comments describe:
    the certificate and access-control lines gone, the non-TLS Zenoh file,
    and tcp to the arms host's address instead of tls to its name."""
    env = read_env(HOSTS / host / "host.env", Path("/nonexistent"))
    env = {k: v for k, v in env.items()
           if k not in ("DECOMPGRIND_ZENOH__CERTIFICATES", "DECOMPGRIND_ZENOH__ACCESS_CONTROL",
                        "DECOMPGRIND_ZENOH__IDENTITY")}
    config = env.get("DECOMPGRIND_ZENOH__CONFIG", "")
    assert config.startswith("deploy/zenoh/tls/"), f"{host}/host.env: expected the TLS config, got {config!r}"
    env["DECOMPGRIND_ZENOH__CONFIG"] = config.replace("deploy/zenoh/tls/", "deploy/zenoh/")
    if "DECOMPGRIND_ZENOH__CONNECT" in env:
        assert json.loads(env["DECOMPGRIND_ZENOH__CONNECT"]) == [f"tls/arms:{ROUTER_PORT}"], host
        env["DECOMPGRIND_ZENOH__CONNECT"] = json.dumps([f"tcp/{arms_address}:{ROUTER_PORT}"])
    return env


class JoinedSet(ProcessSet):
    """The launcher's ProcessSet without a router of its own: its services
    join the router at ``endpoint`` (started by another set, or on another
    host), supervised and restarted as in any set."""

    def __init__(self, services: list[str], **kw):
        super().__init__([s for s in services if s != "router"], **kw)
        self.services = [s for s in graph.load().order if s in services]


class HostServices(JoinedSet):
    """The services of one host, run inside its namespace with its deploy
    files; ``bus`` is where the test (and the launcher's readiness check)
    reaches the bus."""

    def __init__(self, host: str, prefix: list[str], bus: str, router_listen: list[str] | None,
                 env: dict[str, str], **kw):
        self.host, self.prefix = host, prefix
        # the host runs the router only when its services file says so
        super().__init__(services_of(host), endpoint=bus, env=env, config_file=str(HOSTS / host / "settings.toml"), **kw)
        # the host's own settings only, as systemd passes them
        self.env = {**{k: v for k, v in os.environ.items() if not k.startswith("DECOMPGRIND_")}, **env}
        self.router_listen = router_listen or []

    def _cmd(self, name: str) -> list[str]:
        cmd = [*self.prefix, str(BIN), "run", name, "--cell", self.cell, "--clock", self.clock,
               "--config", str(self.config_file)]
        if name == "router":
            # router.env in the closed-bench variant (its comment): no TLS, all addresses of this host
            cmd += ["--set", 'zenoh.config="deploy/zenoh/router.json5"',
                    "--set", f"zenoh.listen={json.dumps(self.router_listen)}"]
        for item in self.overrides:
            cmd += ["--set", item]
        return cmd


class Lab:
    """Three hosts in namespaces, each running its services."""

    def __init__(self, tmp: Path, *, overrides: list[str] | None = None, cell: str = "cell0",
                 clock: str = "lockstep", restart: bool = True):
        self.tmp = Path(tmp)
        self.logs = self.tmp / "logs"
        self.recordings = self.tmp / "recordings"
        # the calibrated simulator, as every sequencer verb runs its own cell
        self.overrides = [f'recorder.dir="{self.recordings}"', *calibration_overrides(), *(overrides or [])]
        self.cell, self.clock, self.restart = cell, clock, restart
        self.net = Namespaces()
        # a short path: Unix socket names are limited to 108 bytes
        self._sockdir = tempfile.mkdtemp(prefix="dg-bus-")
        self.bus = f"unixsock-stream/{self._sockdir}/router.sock"
        self.hosts: dict[str, HostServices] = {}

    def endpoint(self, host: str) -> str:
        """Where a process on ``host`` reaches the router."""
        return f"tcp/{'127.0.0.1' if host == 'arms' else LINKS[host][0]}:{ROUTER_PORT}"

    def start(self, timeout: float = 180.0) -> "Lab":
        try:
            self.net.create()
            for host in LAB_HOSTS:
                self.hosts[host] = HostServices(
                    host, self.net.prefix(host), self.bus,
                    [f"tcp/0.0.0.0:{ROUTER_PORT}", self.bus] if host == "arms" else None,
                    plain_env(host, LINKS[host][0] if host in LINKS else None),
                    cell=self.cell, clock=self.clock, overrides=HOST_OVERRIDES[host] + self.overrides,
                    log_dir=self.logs / host, restart=self.restart)
            self.hosts["arms"].start(timeout)
            # the other hosts come up side by side (their imports take most of the time)
            errors: list[BaseException] = []

            def start(h: str) -> None:
                try:
                    self.hosts[h].start(timeout)
                except BaseException as exc:      # reported below
                    errors.append(exc)
            threads = [threading.Thread(target=start, args=(h,)) for h in LAB_HOSTS if h != "arms"]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            if errors:
                raise errors[0]
        except BaseException:
            self.close()
            raise
        return self

    def host_of(self, service: str) -> HostServices:
        for hs in self.hosts.values():
            if service in hs.services:
                return hs
        raise KeyError(service)

    def kill(self, service: str, sig: int = 9) -> int:
        """Signal one service (SIGKILL by default); returns the pid it had."""
        hs = self.host_of(service)
        pid = hs.pid(service)
        assert pid is not None, f"{service} is not running"
        hs.kill(service, sig)
        return pid

    def cut(self, host: str) -> None:
        """Cut the link between the arms host and ``host``."""
        self.net.set_link(host, False)

    def mend(self, host: str) -> None:
        self.net.set_link(host, True)

    def restarted(self, service: str) -> bool:
        return self.host_of(service).children[service].restarts > 0

    def events(self) -> list[tuple[float, str, str]]:
        """The launchers' (wall time, service, what) records, in order."""
        return sorted(e for hs in self.hosts.values() for e in hs.events)

    def session(self) -> zenoh.Session:
        """A client session of the test on the bus (close it, or use `with`)."""
        return zenoh.open(client_config(self.bus))

    def grind_cmd(self, workpiece: str, method: str, seed: int = 0, *extra: str) -> list[str]:
        """`decompgrind grind` as an operator runs it on the ops host."""
        return [*self.net.prefix("ops"), *grind_command(workpiece, method, seed, self.cell, self.endpoint("ops"), *extra)]

    def grind(self, workpiece: str, method: str, seed: int = 0, *extra: str, timeout: float = 900) -> dict:
        return self.start_grind(workpiece, method, seed, *extra).result(timeout)

    def start_grind(self, workpiece: str, method: str, seed: int = 0, *extra: str) -> "Grind":
        return Grind(self.grind_cmd(workpiece, method, seed, *extra))

    def log(self, service: str) -> str:
        path = self.logs / self.host_of(service).host / f"{service}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def close(self) -> None:
        for host in reversed(LAB_HOSTS):
            hs = self.hosts.get(host)
            if hs is not None:
                try:
                    hs.stop()
                except Exception:
                    pass
        self.net.delete()
        shutil.rmtree(self._sockdir, ignore_errors=True)

    def __enter__(self) -> "Lab":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def grind_command(workpiece: str, method: str, seed: int, cell: str, endpoint: str, *extra: str) -> list[str]:
    """`decompgrind grind` on the running cell whose router is at ``endpoint``."""
    return [str(BIN), "grind", "--workpiece", workpiece, "--method", method, "--seed", str(seed), "--cell", cell,
            "--endpoint", endpoint, "--json", *extra]


class Grind:
    """`decompgrind grind` running in the background."""

    def __init__(self, cmd: list[str]):
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def result(self, timeout: float = 900) -> dict:
        try:
            out, err = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, err = self.proc.communicate()
            return {"returncode": None, "error": f"still running after {timeout} s: {err[-2000:]}"}
        return grind_output(out, err, self.proc.returncode)

    def kill(self) -> None:
        """Stop it as Ctrl-C does: a one-host run then stops its own process
        set (SIGKILL only when that does not happen)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.communicate()


def one_host_grind(workpiece: str, method: str, seed: int, overrides: list[str], log_dir: Path,
                   *extra: str) -> Grind:
    """The same episode on one host: the command's own process set on loopback."""
    cmd = [str(BIN), "grind", "--workpiece", workpiece, "--method", method, "--seed", str(seed), "--json",
           "--log-dir", str(log_dir), *extra]
    for item in overrides:
        cmd += ["--set", item]
    return Grind(cmd)


def grind_output(stdout: str, stderr: str, returncode: int) -> dict:
    """The JSON result `decompgrind grind --json` printed, with its exit code
    (and the error text when it printed none)."""
    lines = [ln for ln in stdout.strip().splitlines() if ln.startswith("{")]
    if not lines:
        return {"returncode": returncode, "error": stderr.strip()[-3000:]}
    result = json.loads(lines[-1])
    result["returncode"] = returncode
    return result


def comparable(result: dict) -> dict:
    """An episode result without what depends on the machine (wall time, exit code)."""
    return {k: v for k, v in result.items() if k not in ("wall_s", "returncode")}


def differences(a, b, path: str = "") -> list[str]:
    """Where two results differ, field by field (for an assertion message)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b), key=str)
                for d in differences(a.get(k), b.get(k), f"{path}.{k}" if path else str(k))]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{path}[{i}]")]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


class Heard:
    """What a listener heard: decoded samples per relative key and the
    liveliness changes of the cell's services, each with its arrival time
    (time.monotonic, the same clock in every namespace)."""

    def __init__(self, rels: list[str]):
        self.samples: dict[str, list[tuple[float, dict]]] = {rel: [] for rel in rels}
        self.alive: list[tuple[float, str, bool]] = []
        self.cond = threading.Condition()

    def _add(self, rel: str, wall: float, msg: dict) -> None:
        with self.cond:
            self.samples[rel].append((wall, msg))
            self.cond.notify_all()

    def _add_alive(self, wall: float, service: str, alive: bool) -> None:
        with self.cond:
            self.alive.append((wall, service, alive))
            self.cond.notify_all()

    def wait(self, predicate, timeout: float, what: str):
        """Wait until ``predicate(self)`` returns something truthy; return it."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                got = predicate(self)
                if got:
                    return got
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no {what} within {timeout} s")
                self.cond.wait(min(left, 0.2))

    def messages(self, rel: str, since: float = 0.0) -> list[dict]:
        with self.cond:
            return [m for w, m in self.samples[rel] if w >= since]

    def timed(self, rel: str) -> list[tuple[float, dict]]:
        with self.cond:
            return list(self.samples[rel])

    def events(self, kind: str | None = None, since: float = 0.0) -> list[dict]:
        return [m for m in self.messages("ctl/event", since) if kind is None or m.get("kind") == kind]

    def is_alive(self, service: str) -> bool:
        with self.cond:
            states = [a for _, s, a in self.alive if s == service]
        return bool(states) and states[-1]


class Tap(Heard):
    """The test's own ear on the bus (a client session of this process)."""

    def __init__(self, session: zenoh.Session, cell: str, rels: list[str]):
        super().__init__(rels)
        self._subs = [session.declare_subscriber(keys.key(cell, rel), self._on(rel)) for rel in rels]
        self._subs.append(session.liveliness().declare_subscriber(
            keys.key(cell, "alive/*"), self._on_alive, history=True))

    def _on(self, rel: str):
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = codec.decode(sample.payload.to_bytes())
            except codec.BadMessage:
                return
            self._add(rel, time.monotonic(), msg)
        return on_sample

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self._add_alive(time.monotonic(), str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT)

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass


PROBE = r"""
import json, sys, threading, time, zenoh
from decompgrind.shared import codec
config, cell, rels = sys.argv[1], sys.argv[2], sys.argv[3:]
out, lock = sys.stdout, threading.Lock()
def emit(rel, msg):
    line = json.dumps({"w": time.monotonic(), "k": rel, "m": msg}) + "\n"
    with lock:                      # callbacks come on several Zenoh threads
        out.write(line)
def on(rel):
    def cb(sample):
        try:
            msg = codec.decode(sample.payload.to_bytes())
        except codec.BadMessage:
            return
        emit(rel, {k: v for k, v in msg.items() if isinstance(v, (int, float, str, bool, list)) or v is None})
    return cb
zenoh.init_log_from_env_or("error")
with zenoh.open(zenoh.Config.from_file(config)) as s:
    subs = [s.declare_subscriber(f"grind/{cell}/{rel}", on(rel)) for rel in rels]
    subs.append(s.liveliness().declare_subscriber(f"grind/{cell}/alive/*", lambda x: emit(
        "alive", {"service": str(x.key_expr).rsplit("/", 1)[-1], "alive": x.kind == zenoh.SampleKind.PUT}),
        history=True))
    emit("ready", {})
    while True:
        time.sleep(0.05)
        with lock:
            out.flush()
"""


class Probe(Heard):
    """An ear on one host: a Zenoh session in that host's namespace with the
    host's own Zenoh file (on the arms host a peer, linked straight to the
    controller and simhw: it still hears them while the router is down),
    reporting to the test through a pipe."""

    def __init__(self, lab: "Lab", host: str, rels: list[str], config: str = "deploy/zenoh/peer.json5"):
        super().__init__(rels)
        self.log = lab.logs / f"probe-{host}.log"
        with open(self.log, "wb") as err:
            self.proc = subprocess.Popen([*lab.net.prefix(host), sys.executable, "-c", PROBE, str(REPO / config),
                                          lab.cell, *rels], cwd=REPO, stdout=subprocess.PIPE, stderr=err,
                                         text=True, start_new_session=True)
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True, name=f"probe-{host}")
        self._reader.start()
        deadline = time.monotonic() + 60
        while not self._ready.wait(0.2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.close()
                raise RuntimeError(f"the probe on {host} did not start:\n{self.log.read_text()[-2000:]}")

    def _read(self) -> None:
        for line in self.proc.stdout:
            item = json.loads(line)
            if item["k"] == "ready":
                self._ready.set()
            elif item["k"] == "alive":
                self._add_alive(item["w"], item["m"]["service"], item["m"]["alive"])
            else:
                self._add(item["k"], item["w"], item["m"])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)
