"""The systemd notify protocol as a unit with Type=notify and WatchdogSec=
sees it, without systemd: the test binds the notify socket itself and runs
a real service (`decompgrind run router`) with NOTIFY_SOCKET and
WATCHDOG_USEC set, as systemd would."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import time

import pytest
import zenoh

from conftest import BIN, REPO, client_config, free_port


class NotifySocket:
    def __init__(self, address: str):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + address[1:] if address.startswith("@") else address)
        self.sock.settimeout(0.5)
        self.address = address
        self.seen: list[tuple[float, str]] = []

    def wait_for(self, line: str, proc: subprocess.Popen, timeout: float = 30.0) -> float:
        """Receive until a datagram carries ``line``; returns when it came."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                data = self.sock.recv(4096).decode()
            except socket.timeout:
                if proc.poll() is not None and line != "STOPPING=1":
                    break
                continue
            now = time.monotonic()
            self.seen.extend((now, item) for item in data.splitlines())
            if line in data.splitlines():
                return now
        raise AssertionError(f"no {line} within {timeout} s; got {[s for _, s in self.seen]}")

    def close(self) -> None:
        self.sock.close()


@pytest.mark.parametrize("kind", ["path", "abstract"])
def test_ready_watchdog_and_stopping(kind, tmp_path):
    address = str(tmp_path / "notify.sock") if kind == "path" else f"@decompgrind-test-{os.getpid()}-{free_port()}"
    notify = NotifySocket(address)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "NOTIFY_SOCKET": address, "WATCHDOG_USEC": "300000"}
    log = tmp_path / "router.log"
    with open(log, "wb") as fh:
        proc = subprocess.Popen([str(BIN), "run", "router", "--set", f'zenoh.listen=["{endpoint}"]'],
                                stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, env=env, start_new_session=True)
    try:
        notify.wait_for("READY=1", proc)
        # READY=1 means ready: the liveliness token is already there
        with zenoh.open(client_config(endpoint)) as s:
            assert any(r.ok is not None for r in s.liveliness().get("grind/cell0/alive/router", timeout=5))
        # WatchdogSec=0.3 s: the runtime pings at a third of it, again and again
        first = notify.wait_for("WATCHDOG=1", proc)
        second = notify.wait_for("WATCHDOG=1", proc)
        assert second > first
        proc.send_signal(signal.SIGTERM)
        notify.wait_for("STOPPING=1", proc)
        assert proc.wait(15) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        notify.close()
    lines = [s for _, s in notify.seen]
    assert lines.index("READY=1") < lines.index("WATCHDOG=1") < lines.index("STOPPING=1"), lines


def test_no_watchdog_pings_when_the_setting_is_off(tmp_path):
    address = str(tmp_path / "notify.sock")
    notify = NotifySocket(address)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "NOTIFY_SOCKET": address, "WATCHDOG_USEC": "300000"}
    with open(tmp_path / "router.log", "wb") as fh:
        proc = subprocess.Popen([str(BIN), "run", "router", "--set", f'zenoh.listen=["{endpoint}"]',
                                 "--set", "systemd.watchdog=false"],
                                stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, env=env, start_new_session=True)
    try:
        notify.wait_for("READY=1", proc)
        # ten watchdog periods, then stop: STOPPING=1 must be the next and only line
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        notify.wait_for("STOPPING=1", proc)
        assert proc.wait(15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
        notify.close()
    assert [s for _, s in notify.seen] == ["READY=1", "STOPPING=1"]
