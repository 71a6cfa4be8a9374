"""Shared fixtures: a real Zenoh router on a free loopback port per test,
services started as separate OS processes exactly as a user (or systemd)
starts them, and a client session for the test itself."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from decompgrind.services.launcher.procset import client_config, free_port

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).with_name("decompgrind")


def wait_alive(session: zenoh.Session, cell: str, service: str, timeout: float = 30.0,
               proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout
    key = f"grind/{cell}/alive/{service}"
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)):
            return
        if proc is not None and proc.poll() is not None:
            out = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
            raise RuntimeError(f"{service} exited with {proc.returncode} before it was ready:\n{out[-4000:]}")
        time.sleep(0.1)
    raise TimeoutError(f"{service} did not announce {key} within {timeout} s")


class ServiceProcess:
    def __init__(self, name: str, proc: subprocess.Popen, log_path: Path):
        self.name, self.proc, self.log_path = name, proc, log_path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)


def spawn(name: str, endpoint: str, args: list[str], log_path: Path, env: dict | None = None) -> subprocess.Popen:
    cmd = [str(BIN), "run", name, "--set", f'zenoh.connect=["{endpoint}"]', *args]
    if name == "router":
        cmd = [str(BIN), "run", "router", "--set", f'zenoh.listen=["{endpoint}"]', *args]
    fh = open(log_path, "wb")
    return subprocess.Popen(cmd, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO,
                            env={**os.environ, **(env or {})}, start_new_session=True)


@pytest.fixture
def router(tmp_path):
    """A router on a free port; yields its endpoint 'tcp/127.0.0.1:PORT'."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = spawn("router", endpoint, [], tmp_path / "router.log")
    svc = ServiceProcess("router", proc, tmp_path / "router.log")
    try:
        with zenoh.open(client_config(endpoint)) as s:
            wait_alive(s, "cell0", "router", 30, proc)
    except Exception:
        svc.kill()
        raise RuntimeError("router did not start:\n" + svc.log())
    yield endpoint
    svc.stop()


@pytest.fixture
def zsession(router):
    with zenoh.open(client_config(router)) as session:
        yield session


@pytest.fixture
def start_service(router, tmp_path):
    """start_service(name, *args, cell='cell0', env=None) -> ServiceProcess, ready."""
    started: list[ServiceProcess] = []

    def start(name: str, *args: str, cell: str = "cell0", env: dict | None = None, wait: bool = True,
              timeout: float = 60.0) -> ServiceProcess:
        log_path = tmp_path / f"{name}-{len(started)}.log"
        extra = list(args) + (["--cell", cell] if cell != "cell0" else [])
        proc = spawn(name, router, extra, log_path, env)
        svc = ServiceProcess(name, proc, log_path)
        started.append(svc)
        if wait:
            with zenoh.open(client_config(router)) as s:
                try:
                    wait_alive(s, cell, name, timeout, proc)
                except Exception as exc:
                    raise RuntimeError(f"{exc}\n--- {name} log ---\n{svc.log()[-4000:]}") from None
        return svc

    yield start
    for svc in reversed(started):
        svc.stop()


def wait_for(predicate, timeout: float, what: str, poll: float = 0.05):
    """``predicate()`` once it is truthy; TimeoutError naming ``what`` after ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll)
    raise TimeoutError(f"{what} within {timeout} s")


def zquery(session: zenoh.Session, key: str, request: dict | None = None, timeout: float = 10.0) -> dict:
    """Query and decode the first reply (raises on an error reply)."""
    from decompgrind.shared import runtime
    return runtime.query(session, key, request or {}, timeout)
