"""Mutual TLS and access control on a real bus (docs/security.md).

Every party is its own OS process: the router is `decompgrind run router`
with deploy/zenoh/tls/router.json5; the arm side and the attackers are Zenoh
sessions built by the runtime's own `zenoh_config` from the TLS settings
(this file run as a script, see `main`). Certificates come from
deploy/make-certs.sh in a temporary folder.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
CELL = "cell0"
TLS = REPO / "deploy/zenoh/tls"
ZFILE = {"router": TLS / "router.json5", "peer": TLS / "peer.json5", "client": TLS / "client.json5"}


# --- the party processes (python tests/test_security_bus.py ...) -------------

def party_config(args):
    from decompgrind.shared import runtime, settings
    over = [f'zenoh.config="{ZFILE[args.mode]}"', f'zenoh.connect=["{args.endpoint}"]']
    if args.identity != "-":
        over += [f'zenoh.certificates="{args.certs}"', f'zenoh.identity="{args.identity}"']
    if args.acl:
        over.append(f'zenoh.access_control="{ZFILE["router"]}"')
    conf = runtime.zenoh_config(settings.load("recorder", overrides=over, env={}))
    if args.identity == "-":
        # No certificate of its own; it still trusts the lab CA.
        conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(f"{args.certs}/ca.pem"))
    if args.plain:
        conf.insert_json5("transport/link/protocols", '["tcp", "tls"]')
    if args.fail_fast:
        conf.insert_json5("connect/timeout_ms", "3000")
        conf.insert_json5("connect/exit_on_failure", "true")
    return conf


def emit(**event) -> None:
    print(json.dumps(event), flush=True)


def main(argv: list[str]) -> int:
    import zenoh
    p = argparse.ArgumentParser()
    p.add_argument("--identity", required=True, help="certificate name, or - for none")
    p.add_argument("--certs", required=True)
    p.add_argument("--endpoint", required=True)
    p.add_argument("--mode", choices=("peer", "client"), default="client")
    p.add_argument("--acl", action="store_true", help="enforce the router's access control (arms-host peer)")
    p.add_argument("--plain", action="store_true", help="also allow plain tcp (to try one)")
    p.add_argument("--fail-fast", action="store_true")
    p.add_argument("--sub", action="append", default=[], help="subscribe and report every sample")
    p.add_argument("--serve", action="append", default=[], help="serve and report every query")
    p.add_argument("--put", action="append", default=[], metavar="KEY=PAYLOAD")
    p.add_argument("--query", action="append", default=[], metavar="KEY=PAYLOAD")
    p.add_argument("--token", action="append", default=[], help="declare a liveliness token")
    p.add_argument("--want-peer", action="store_true", help="wait for a direct peer link before sending")
    args = p.parse_args(argv)
    try:
        session = zenoh.open(party_config(args))
    except Exception as exc:
        emit(open="failed", error=str(exc))
        return 3
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with session:
        keep = []
        for key in args.sub:
            keep.append(session.declare_subscriber(
                key, lambda s: emit(sample=str(s.key_expr), payload=s.payload.to_bytes().decode())))
        for key in args.serve:
            def on_query(q, key=key):
                payload = q.payload.to_bytes().decode() if q.payload is not None else ""
                emit(query=str(q.key_expr), payload=payload)
                q.reply(key, f"served {payload}")
            keep.append(session.declare_queryable(key, on_query))
        for key in args.token:
            keep.append(session.liveliness().declare_token(key))
        emit(open="ok", routers=len(list(session.info.routers_zid())))
        if args.want_peer:
            deadline = time.monotonic() + 5
            while not list(session.info.peers_zid()) and time.monotonic() < deadline:
                time.sleep(0.05)
        if args.put or args.query:
            for item in args.put:
                key, payload = item.split("=", 1)
                pub = session.declare_publisher(key)
                deadline = time.monotonic() + 8
                while not pub.matching_status.matching and time.monotonic() < deadline:
                    time.sleep(0.05)
                emit(publish=key, matched=pub.matching_status.matching, peers=len(list(session.info.peers_zid())))
                for _ in range(20):
                    pub.put(payload)
                    time.sleep(0.01)
            for item in args.query:
                key, payload = item.split("=", 1)
                replies = []
                # the route to a queryable can take seconds to form on a loaded host
                # (a clean-clone CI run: none within 6 s); a denied query waits it out
                deadline = time.monotonic() + 20
                while not replies and time.monotonic() < deadline:
                    for r in session.get(key, payload=payload, timeout=1.5):
                        replies.append(r.ok.payload.to_bytes().decode() if r.ok is not None else "error")
                emit(queried=key, replies=replies)
            time.sleep(0.5)  # let the last samples leave before closing
            emit(done=True)
            return 0
        emit(ready=True)
        while not stop.wait(0.1):
            pass
    return 0


# --- fixtures ------------------------------------------------------------------

def run_make_certs(out: Path, *names: str, extra: list[str] = ()) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(REPO / "deploy/make-certs.sh"), str(out), *extra, *names],
                          capture_output=True, text=True, timeout=60, check=True)


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    run_make_certs(out)                      # the lab set: one identity per service
    run_make_certs(out, "rogue")             # a valid lab certificate the ACL does not know
    foreign = out / "foreign"                # a certificate from some other CA
    run_make_certs(foreign, "controller")
    return out


class Party:
    def __init__(self, proc: subprocess.Popen, name: str):
        self.proc, self.name, self.events = proc, name, []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            try:
                self.events.append(json.loads(line))
            except ValueError:
                self.events.append({"log": line.rstrip()})

    def wait_for(self, field: str, timeout: float = 30.0) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for ev in self.events:
                if field in ev:
                    return ev
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.05)
        raise AssertionError(f"{self.name}: no {field!r} event; got {self.events}")

    def finish(self, timeout: float = 30.0) -> list[dict]:
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.stop()
            raise AssertionError(f"{self.name} did not finish; got {self.events}")
        self._reader.join(5)
        if self.proc.returncode != 0:
            raise AssertionError(f"{self.name} exited with {self.proc.returncode}: {self.events}")
        return self.events

    def stop(self) -> list[dict]:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._reader.join(5)
        return self.events


def spawn_party(name: str, identity: str, certs: Path, endpoint: str, *args: str) -> Party:
    cmd = [PY, __file__, "--identity", identity, "--certs", str(certs), "--endpoint", endpoint, *args]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
                            env={**os.environ, "RUST_LOG": "error"}, start_new_session=True)
    return Party(proc, name)


@pytest.fixture
def party(certs, tls_router):
    """party(name, identity, *args, endpoint=None, certs_dir=None) -> Party, stopped at the end."""
    started: list[Party] = []

    def start(name: str, identity: str, *args: str, endpoint: str | None = None,
              certs_dir: Path | None = None) -> Party:
        started.append(spawn_party(name, identity, certs_dir or certs, endpoint or tls_router, *args))
        return started[-1]

    yield start
    for p in started:
        p.stop()


class TlsRouter:
    """`decompgrind run router` with the lab's TLS router config on a free port."""

    def __init__(self, certs: Path, log: Path):
        from conftest import free_port, BIN
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        with open(log, "wb") as fh:
            self.proc = subprocess.Popen(
                [str(BIN), "run", "router", "--set", f'zenoh.config="{ZFILE["router"]}"',
                 "--set", f'zenoh.listen=["{self.endpoint}"]', "--set", f'zenoh.certificates="{certs}"'],
                stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
        try:
            wait_router_alive(certs, self.endpoint, self.proc, log)
        except Exception:
            self.stop()
            raise

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture(scope="module")
def tls_router(certs, tmp_path_factory):
    router = TlsRouter(certs, tmp_path_factory.mktemp("router") / "router.log")
    yield router.endpoint
    router.stop()


def wait_router_alive(certs: Path, endpoint: str, proc: subprocess.Popen, log: Path) -> None:
    import zenoh
    from decompgrind.shared import runtime, settings
    cfg = settings.load("recorder", env={}, overrides=[
        f'zenoh.config="{ZFILE["client"]}"', f'zenoh.connect=["{endpoint}"]', f'zenoh.certificates="{certs}"'])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"router exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with zenoh.open(runtime.zenoh_config(cfg, "recorder")) as s:
                if any(r.ok is not None for r in s.liveliness().get(f"grind/{CELL}/alive/router", timeout=2)):
                    return
        except zenoh.ZError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"TLS router not alive within 30 s:\n{log.read_text()[-3000:]}")


def payloads(events: list[dict], field: str) -> list[str]:
    return [ev["payload"] for ev in events if field in ev]


K = {rel: f"grind/{CELL}/{rel}" for rel in
     ("hw/leader/command", "hw/follower/command", "lcfa/setpoint", "ctl/segment", "alive/controller")}
COMMANDS = f"grind/{CELL}/hw/*/command"


# --- tests ---------------------------------------------------------------------------

def test_no_valid_certificate_cannot_connect(party, tls_router, certs):
    port = tls_router.rsplit(":", 1)[1]
    attempts = {
        "no certificate, client": party("nocert-client", "-", "--mode", "client", "--fail-fast"),
        "no certificate, peer": party("nocert-peer", "-", "--mode", "peer", "--fail-fast"),
        "another CA's certificate": party("foreign", "controller", "--fail-fast", certs_dir=certs / "foreign"),
        "plain tcp to the TLS port": party("plain", "controller", "--fail-fast", "--plain",
                                           endpoint=f"tcp/127.0.0.1:{port}"),
        "valid certificate (control)": party("valid", "recorder", "--fail-fast"),
    }
    outcome = {what: p.wait_for("open")["open"] for what, p in attempts.items()}
    assert outcome == {"no certificate, client": "failed", "no certificate, peer": "failed",
                       "another CA's certificate": "failed", "plain tcp to the TLS port": "failed",
                       "valid certificate (control)": "ok"}, outcome
    for p in attempts.values():
        p.stop()


def test_only_authorised_identities_reach_the_arms(party):
    # The arm side, as on the arms host: peers that enforce the same ACL.
    arm = party("simhw", "simhw", "--mode", "peer", "--acl", "--sub", COMMANDS)
    ctl = party("controller", "controller", "--mode", "peer", "--acl",
                "--sub", K["lcfa/setpoint"], "--serve", K["ctl/segment"])
    arm.wait_for("ready")
    ctl.wait_for("ready")

    attack = [f"--put={K['hw/follower/command']}=attack", f"--put={K['hw/leader/command']}=attack",
              f"--put={K['lcfa/setpoint']}=attack", f"--query={K['ctl/segment']}=attack",
              f"--token={K['alive/controller']}"]
    attackers = {
        # a valid lab certificate outside the ACL, as a peer (it learns the
        # arm side's loopback locators through gossip and links directly) ...
        "rogue peer": party("rogue-peer", "rogue", "--mode", "peer", "--want-peer", *attack),
        # ... and as a client of the router
        "rogue client": party("rogue-client", "rogue", "--mode", "client", *attack),
        # a real service identity asking for what only another service may do
        "vision": party("vision", "vision", "--mode", "client", *attack),
    }
    authorised = {
        "controller": party("controller-pub", "controller", "--mode", "peer", "--acl",
                            f"--put={K['hw/follower/command']}=from-controller",
                            f"--put={K['hw/leader/command']}=from-controller"),
        "lcfa": party("lcfa", "lcfa", "--mode", "client", f"--put={K['lcfa/setpoint']}=from-lcfa"),
        "sequencer": party("sequencer", "sequencer", "--mode", "client",
                           f"--query={K['ctl/segment']}=from-sequencer"),
    }
    for p in [*attackers.values(), *authorised.values()]:
        p.finish()
    arm_events, ctl_events = arm.stop(), ctl.stop()

    # the authorised set gets through (so the paths exist) ...
    assert set(payloads(arm_events, "sample")) == {"from-controller"}, arm_events
    assert {ev["sample"] for ev in arm_events if "sample" in ev} == {K["hw/follower/command"], K["hw/leader/command"]}
    assert set(payloads(ctl_events, "sample")) == {"from-lcfa"}, ctl_events
    assert payloads(ctl_events, "query") == ["from-sequencer"], ctl_events
    assert authorised["sequencer"].wait_for("queried")["replies"] == ["served from-sequencer"]
    # ... and nothing from anyone else: no command, no setpoint, no segment query
    for who, p in attackers.items():
        assert p.wait_for("queried")["replies"] == [], (who, p.events)
    # the rogue peer really had a direct link to the arm side's peers
    assert attackers["rogue peer"].wait_for("publish")["peers"] >= 1, attackers["rogue peer"].events


def test_everyone_with_a_certificate_may_read(party):
    ctl = party("controller-pub", "controller", "--mode", "peer", "--acl",
                f"--put={K['hw/follower/command']}=from-controller")
    reader = party("rogue-reader", "rogue", "--mode", "client", "--sub", COMMANDS)
    reader.wait_for("ready")
    ctl.finish()
    assert "from-controller" in payloads(reader.stop(), "sample")


def tokens_seen(certs: Path, tls_router: str, pattern: str) -> set[str]:
    """The liveliness tokens on pattern, as a lab reader sees them."""
    import zenoh
    from decompgrind.shared import runtime, settings
    cfg = settings.load("recorder", env={}, overrides=[
        f'zenoh.config="{ZFILE["client"]}"', f'zenoh.connect=["{tls_router}"]', f'zenoh.certificates="{certs}"'])
    with zenoh.open(runtime.zenoh_config(cfg, "sequencer")) as s:
        return {str(r.ok.key_expr) for r in s.liveliness().get(pattern, timeout=2) if r.ok is not None}


def test_rogue_cannot_fake_liveliness(party, certs, tls_router):
    real = party("controller", "controller", "--mode", "client", "--token", K["alive/controller"])
    rogue = party("rogue", "rogue", "--mode", "client", "--token", f"grind/{CELL}/alive/vision")
    real.wait_for("ready")
    rogue.wait_for("ready")
    seen = tokens_seen(certs, tls_router, f"grind/{CELL}/alive/*")
    assert seen == {f"grind/{CELL}/alive/router", K["alive/controller"]}, seen


def test_only_a_pooled_service_may_claim_queries(party, certs, tls_router):
    """gcsp serves the pooled gcsp/plan and claims the queries it takes
    (shared/runtime.py, ClaimedQueryable); a claim by anyone else could hold a
    planning query that nobody is working on."""
    from decompgrind.shared import keys
    claims = {who: keys.claim(CELL, digit * 32) for who, digit in (("gcsp", "a"), ("vision", "b"), ("rogue", "c"))}
    parties = [party(who, who, "--mode", "client", "--token", claim) for who, claim in claims.items()]
    for p in parties:
        p.wait_for("ready")
    assert tokens_seen(certs, tls_router, f"grind/{CELL}/claim/*") == {claims["gcsp"]}


def arms_service(name: str, certs: Path, endpoint: str, log: Path) -> subprocess.Popen:
    """`decompgrind run NAME` as the arms host runs it: a TLS peer enforcing the router's ACL."""
    from conftest import BIN
    with open(log, "wb") as fh:
        return subprocess.Popen(
            [str(BIN), "run", name, "--set", f'zenoh.config="{ZFILE["peer"]}"', "--set", f'zenoh.connect=["{endpoint}"]',
             "--set", f'zenoh.certificates="{certs}"', "--set", f'zenoh.access_control="{ZFILE["router"]}"'],
            stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)


def test_real_arms_services_take_commands_from_the_controller_only(party, certs, tls_router, tmp_path):
    """simhw and the controller themselves, under mutual TLS: the controller's
    commands reach simhw; what the others send on the command keys never gets
    to simhw's decoder (it would be counted as a rejection there, as the
    controller identity's own garbage shows)."""
    import zenoh
    from decompgrind.shared import runtime, settings
    procs = [arms_service(n, certs, tls_router, tmp_path / f"{n}.log") for n in ("simhw", "controller")]
    cfg = settings.load("recorder", env={}, overrides=[
        f'zenoh.config="{ZFILE["client"]}"', f'zenoh.connect=["{tls_router}"]', f'zenoh.certificates="{certs}"'])

    def simhw_status(s) -> dict:
        return runtime.query(s, f"grind/{CELL}/simhw/status", {}, 10.0)

    garbage = [f"--put={K['hw/follower/command']}=garbage", f"--put={K['hw/leader/command']}=garbage"]
    try:
        with zenoh.open(runtime.zenoh_config(cfg, "recorder")) as s:
            for name, proc in zip(("simhw", "controller"), procs):
                wait_alive_tls(s, name, proc, tmp_path / f"{name}.log")
            for p in [party("rogue-peer", "rogue", "--mode", "peer", "--want-peer", *garbage),
                      party("rogue-client", "rogue", "--mode", "client", *garbage),
                      party("lcfa", "lcfa", "--mode", "client", *garbage)]:
                p.finish()
            status = simhw_status(s)
            assert status["received"].get("hw/follower/command", 0) > 0, status   # the controller's commands
            assert status["rejected"] == {}, status
            party("controller-garbage", "controller", "--mode", "peer", "--acl", *garbage).finish()
            assert simhw_status(s)["rejected"].get("hw/follower/command", 0) > 0
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait(5)


def wait_alive_tls(session, service: str, proc: subprocess.Popen, log: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if any(r.ok is not None for r in session.liveliness().get(f"grind/{CELL}/alive/{service}", timeout=1)):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    raise AssertionError(f"{service} not alive (exit {proc.poll()}):\n{log.read_text()[-3000:]}")


def test_ca_rotation_overlaps(tmp_path):
    """docs/security.md's rotation: after --new-ca the bundle holds both CAs,
    so a host still on an old identity keeps its link once it has the new
    bundle; a host that still has only the old bundle cannot check the
    router's new certificate (which is why the bundle goes out first)."""
    import shutil
    lab = tmp_path / "lab"
    run_make_certs(lab, "router", "recorder")
    old = tmp_path / "old"                     # a host before the rotation
    old.mkdir()
    for name in ("ca.pem", "recorder.pem", "recorder.key"):
        shutil.copy(lab / name, old / name)
    run_make_certs(lab, "router", "recorder", extra=["--new-ca"])
    assert (lab / "ca.pem").read_text().count("BEGIN CERTIFICATE") == 2
    mixed = tmp_path / "mixed"                 # new bundle, identity not re-issued yet
    mixed.mkdir()
    shutil.copy(lab / "ca.pem", mixed / "ca.pem")
    for name in ("recorder.pem", "recorder.key"):
        shutil.copy(old / name, mixed / name)

    router = TlsRouter(lab, tmp_path / "router.log")   # already on the new CA
    try:
        parties = {folder.name: spawn_party(folder.name, "recorder", folder, router.endpoint, "--fail-fast")
                   for folder in (mixed, old, lab)}
        outcome = {name: p.wait_for("open")["open"] for name, p in parties.items()}
        for p in parties.values():
            p.stop()
    finally:
        router.stop()
    assert outcome == {"mixed": "ok", "old": "failed", "lab": "ok"}, outcome


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
