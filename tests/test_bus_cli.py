"""README's bus commands, copied from README.md as written (only the
router's port is this test's), against a real router: keys before values,
a get nobody answers says so and exits 1."""
from __future__ import annotations

import json
import signal
import subprocess
import time

import zenoh

from conftest import BIN, REPO, client_config
from decompgrind.shared import codec


def readme_commands() -> list[str]:
    text = (REPO / "README.md").read_text()
    section = text[text.index("## Watching the bus"):]
    block = section[section.index("```sh") + 5:section.index("```", section.index("```sh") + 5)]
    return [line for line in block.strip().splitlines() if line.startswith("decompgrind zenoh")]


def argv(command: str, endpoint: str) -> list[str]:
    import shlex
    words = shlex.split(command.replace("tcp/127.0.0.1:7447", endpoint))
    assert words[0] == "decompgrind"
    return [str(BIN), *words[1:]]


def sigint_as_from_a_terminal() -> None:
    # a child of a shell's background job inherits SIGINT ignored (and Python
    # then installs no KeyboardInterrupt handler); the Ctrl-C this test sends
    # is a terminal's
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_readme_subscribe_prints_keys(router):
    import threading
    subscribe = next(c for c in readme_commands() if " subscribe " in c)
    proc = subprocess.Popen(argv(subscribe, router), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=REPO, preexec_fn=sigint_as_from_a_terminal)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    keyed: dict = {}
    try:
        with zenoh.open(client_config(router)) as s:
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline and proc.poll() is None and len(keyed) < 2:
                s.put("grind/cell0/ctl/event", codec.encode({"t": 1.5, "kind": "test", "detail": "x"}))
                s.put("grind/cell0/seq/status", codec.encode({"t": 2.0, "phase": "idle"}))
                time.sleep(0.3)
                for line in list(lines):
                    key, value = line.rstrip("\n").split(" ", 1)
                    keyed[key] = json.loads(value)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()         # no subscriber left behind to load the rest of the suite
            raise AssertionError("the README's subscribe did not exit 30 s after Ctrl-C (SIGINT)") from None
    assert keyed["grind/cell0/ctl/event"]["kind"] == "test", (keyed, proc.stderr.read())
    assert keyed["grind/cell0/seq/status"]["phase"] == "idle"


def test_readme_get_answers_with_one_json_line(router):
    get = next(c for c in readme_commands() if " get -s " in c)
    done = subprocess.run(argv(get.replace("controller/status", "router/status"), router), capture_output=True,
                          text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip())["service"] == "router"


def test_get_nobody_answers_says_so_and_fails(router):
    get = next(c for c in readme_commands() if " get -s " in c)
    done = subprocess.run(argv(get.replace("controller/status", "nobody/status"), router), capture_output=True,
                          text=True, cwd=REPO, timeout=120)
    assert done.returncode == 1 and done.stdout == ""
    assert "grind/cell0/nobody/status: no reply (nobody answers this key)" in done.stderr
    # an error reply (a malformed request) fails too, with the service's words
    done = subprocess.run(argv(get.replace("controller/status", "router/status"), router) + ["-v", "{nope"],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 1 and "error reply" in done.stderr, done.stderr


def test_liveliness_get(router):
    live = next(c for c in readme_commands() if " liveliness get " in c)
    done = subprocess.run(argv(live, router), capture_output=True, text=True, cwd=REPO, timeout=120)
    assert done.returncode == 0 and json.loads(done.stdout.splitlines()[0])["key"] == "grind/cell0/alive/router"
    done = subprocess.run(argv(live.replace("cell0", "cell9"), router), capture_output=True, text=True, cwd=REPO,
                          timeout=120)
    assert done.returncode == 1 and "no token alive" in done.stderr
