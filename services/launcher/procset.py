"""Start, watch and stop a set of DecompGrind services as separate OS processes.

This is what `decompgrind up` runs, and what CLI verbs that need a cell
(`grind`, `collect`, `demo`, `experiment`) use when none is running:

    with ProcessSet(["simhw", "controller"], clock="lockstep") as cell:
        with cell.session() as s: ...

Each service is `decompgrind run NAME` (exactly what a systemd unit runs), in
its own process group, connected to the set's router. A service that exits
unexpectedly is restarted with exponential back-off (like systemd's
Restart=on-failure), up to `max_restarts` within `restart_window_s`. Stopping
sends SIGTERM to every group, waits, then SIGKILLs what is left, so no orphan
survives. Each child is also told the launcher's pid (runtime.LAUNCHER_PID_ENV) and
stops by itself when its parent is gone, so a launcher killed without the
chance to stop them (SIGKILL, a crash) leaves no orphan either.
"""
from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from decompgrind.shared import graph, keys
from decompgrind.shared.runtime import LAUNCHER_PID_ENV
from decompgrind.shared.settings import REPO_ROOT

log = logging.getLogger("decompgrind.launcher")
BIN = Path(sys.executable).with_name("decompgrind")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client_config(endpoint: str) -> zenoh.Config:
    conf = zenoh.Config.from_file(str(REPO_ROOT / "deploy/zenoh/client.json5"))
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    return conf


class LaunchError(RuntimeError):
    pass


@dataclass
class Child:
    name: str
    cmd: list[str]
    log_path: Path | None
    proc: subprocess.Popen | None = None
    restarts: int = 0
    restart_times: list[float] = field(default_factory=list)
    next_start: float = 0.0
    given_up: bool = False


class ProcessSet:
    def __init__(self, services: list[str] | None = None, *, cell: str = "cell0", clock: str = "wall",
                 endpoint: str | None = None, config_file: str | None = None, overrides: list[str] | None = None,
                 log_dir: str | Path | None = None, restart: bool = True, max_restarts: int = 5,
                 restart_window_s: float = 60.0, env: dict | None = None, quiet: bool = True):
        g = graph.load()
        services = list(services) if services is not None else [s for s in g.order if s != "router"]
        unknown = [s for s in services if s not in g.services]
        if unknown:
            raise LaunchError(f"unknown services {unknown}; the graph declares {', '.join(g.services)}")
        self.services = ["router"] + [s for s in g.order if s in services and s != "router"]
        self.cell, self.clock = keys.check_cell(cell), clock
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        self.config_file, self.overrides = config_file, list(overrides or [])
        self.log_dir = Path(log_dir) if log_dir else None
        self.restart, self.max_restarts, self.restart_window_s = restart, max_restarts, restart_window_s
        self.env = {**os.environ, **(env or {}), LAUNCHER_PID_ENV: str(os.getpid())}
        self.quiet = quiet
        self.children: dict[str, Child] = {}
        self.events: list[tuple[float, str, str]] = []   # (time, service, what)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._watcher: threading.Thread | None = None

    # -- commands
    def _cmd(self, name: str) -> list[str]:
        cmd = [str(BIN), "run", name, "--cell", self.cell, "--clock", self.clock]
        if self.config_file:
            cmd += ["--config", str(self.config_file)]
        for item in self.overrides:
            cmd += ["--set", item]
        key = "zenoh.listen" if name == "router" else "zenoh.connect"
        cmd += ["--set", f'{key}=["{self.endpoint}"]']
        return cmd

    def _spawn(self, child: Child) -> None:
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            out = open(self.log_dir / f"{child.name}.log", "ab")
        else:
            out = subprocess.DEVNULL if self.quiet else None
        child.proc = subprocess.Popen(child.cmd, stdout=out, stderr=subprocess.STDOUT if out is not None else None,
                                      cwd=REPO_ROOT, env=self.env, start_new_session=True)
        if out not in (None, subprocess.DEVNULL):
            out.close()
        self.events.append((time.time(), child.name, f"started pid {child.proc.pid}"))

    # -- lifecycle
    def check_settings(self) -> None:
        """Every service's settings as its command line will give them,
        checked before anything starts: a typo raises SettingsError naming
        the service and the setting instead of a service that never comes up."""
        from decompgrind.shared import settings
        given = self.overrides + [f'cell="{self.cell}"', f'clock="{self.clock}"']
        for name in self.services:
            try:
                settings.load(name, self.config_file, given, env=self.env)
            except settings.SettingsError as exc:
                raise settings.SettingsError(f"{name}: {exc}") from None

    def start(self, timeout: float = 60.0) -> "ProcessSet":
        self.check_settings()
        # Supervise from the first spawn: a service that crashes while the
        # others are still starting is restarted, not waited for in vain.
        self._watcher = threading.Thread(target=self._watch, daemon=True, name="launcher-watch")
        self._watcher.start()
        try:
            for name in self.services:
                child = Child(name, self._cmd(name), self.log_dir / f"{name}.log" if self.log_dir else None)
                with self._lock:
                    self.children[name] = child
                    self._spawn(child)
                # the others connect to these as they start: the router, and
                # the simulated robots the ur backend's connect() needs (as
                # real arms are powered before the controller starts)
                if name in ("router", "ursim"):
                    self.wait_ready([name], timeout)
            self.wait_ready(self.services, timeout)
        except BaseException:
            self.stop()
            raise
        return self

    def session(self) -> zenoh.Session:
        """A new client session on the set's router (close it, or use `with`)."""
        return zenoh.open(client_config(self.endpoint))

    def alive_tokens(self, session: zenoh.Session) -> set[str]:
        found = set()
        for reply in session.liveliness().get(keys.key(self.cell, "alive/**"), timeout=1.0):
            if reply.ok is not None:
                found.add(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return found

    def wait_ready(self, names: list[str], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        missing = set(names)
        with self.session() as session:
            while True:
                missing = set(names) - self.alive_tokens(session)
                if not missing:
                    return
                for name in missing:
                    child = self.children.get(name)
                    if child and child.proc and child.proc.poll() is not None and (child.given_up or not self.restart):
                        raise LaunchError(f"{name} exited with code {child.proc.returncode} before it was ready"
                                          + self._log_hint(name))
                if time.monotonic() > deadline:
                    raise LaunchError(f"not ready within {timeout:.0f} s: {', '.join(sorted(missing))}"
                                      + "".join(self._log_hint(n) for n in sorted(missing)))
                time.sleep(0.2)

    def _log_hint(self, name: str) -> str:
        if self.log_dir and (self.log_dir / f"{name}.log").exists():
            tail = (self.log_dir / f"{name}.log").read_text(errors="replace")[-2000:]
            return f"\n--- {name} log (tail) ---\n{tail}"
        return ""

    def _watch(self) -> None:
        while not self._stop.wait(0.2):
            with self._lock:
                for child in self.children.values():
                    self._supervise(child)

    def _supervise(self, child: Child) -> None:
        if child.given_up or child.proc is None:
            return
        code = child.proc.poll()
        if code is None:
            return
        now = time.monotonic()
        if child.next_start == 0.0:
            self.events.append((time.time(), child.name, f"exited with code {code}"))
            log.warning("%s exited with code %s", child.name, code)
            if not self.restart:
                child.given_up = True
                return
            child.restart_times = [t for t in child.restart_times if now - t < self.restart_window_s]
            if len(child.restart_times) >= self.max_restarts:
                child.given_up = True
                self.events.append((time.time(), child.name, "gave up restarting"))
                log.error("%s: %d restarts within %.0f s, giving up", child.name, self.max_restarts,
                          self.restart_window_s)
                return
            backoff = min(10.0, 0.5 * 2 ** len(child.restart_times))
            child.next_start = now + backoff
            return
        if now >= child.next_start:
            child.restart_times.append(now)
            child.restarts += 1
            child.next_start = 0.0
            self._spawn(child)
            log.warning("%s restarted (restart %d)", child.name, child.restarts)

    def pid(self, name: str) -> int | None:
        child = self.children.get(name)
        return child.proc.pid if child and child.proc and child.proc.poll() is None else None

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        """Fault injection: signal one service (the supervisor restarts it)."""
        pid = self.pid(name)
        if pid is not None:
            os.killpg(pid, sig)

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._watcher is not None:
            self._watcher.join(2)
        with self._lock:
            # services first, router last, so their sessions close cleanly
            order = [c for n, c in reversed(list(self.children.items())) if n != "router"]
            if "router" in self.children:
                order.append(self.children["router"])
            for group in (order[:-1], order[-1:]):
                for child in group:
                    if child.proc and child.proc.poll() is None:
                        try:
                            os.killpg(child.proc.pid, signal.SIGTERM)
                        except ProcessLookupError:
                            pass
                deadline = time.monotonic() + timeout
                for child in group:
                    if child.proc is None:
                        continue
                    try:
                        child.proc.wait(max(0.1, deadline - time.monotonic()))
                    except subprocess.TimeoutExpired:
                        pass
                    if child.proc.poll() is None:
                        try:
                            os.killpg(child.proc.pid, signal.SIGKILL)
                        except ProcessLookupError:
                            pass
                        child.proc.wait(5)
                    # a service may have left helpers in its group
                    try:
                        os.killpg(child.proc.pid, signal.SIGKILL)
                    except (ProcessLookupError, PermissionError):
                        pass

    def __enter__(self) -> "ProcessSet":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
