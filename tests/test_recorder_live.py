"""The recorder as a service: real Zenoh (router, recorder and publishers in
separate OS processes), real MCAP files read back and decoded with their
own schemas, kill -9 and recover, replay byte for byte, and the Foxglove
WebSocket live view seen by a WebSocket client."""
from __future__ import annotations

import base64
import hashlib
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import zenoh

from conftest import BIN, REPO, free_port, wait_for, zquery
from decompgrind.bench.recorder import Traffic, encoded_batches, read_log
from decompgrind.services.recorder import files
from decompgrind.services.recorder.recording import Recorder
from test_recorder_files import decode_all, feed, options

CELL = "grind/cell0"


def publisher(endpoint: str, tmp_path: Path, *args: str) -> subprocess.Popen:
    """The test publisher: valid messages of every schema at 1 kHz (bench/recorder.py)."""
    log = open(tmp_path / "publisher.log", "ab")
    return subprocess.Popen([sys.executable, "-m", "decompgrind.bench.recorder", "publish", "--connect", endpoint,
                             *args], stdout=log, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)


def finish(proc: subprocess.Popen, timeout: float = 120.0) -> None:
    try:
        assert proc.wait(timeout) == 0, f"publisher exited with {proc.returncode}"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)


def stop_gracefully(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def recorder_status(session) -> dict:
    return zquery(session, f"{CELL}/recorder/status", {}, 10)


def by_key(pairs) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for key, payload in pairs:
        out.setdefault(key, []).append(payload)
    return out


def raw_of(paths) -> dict[str, list[bytes]]:
    return by_key((t, d) for p in paths for t, d, _ in files.iter_raw(p))


def test_records_a_live_stream_every_sample_and_every_channel_decodes(router, start_service, zsession, tmp_path):
    out = tmp_path / "rec"
    rec = start_service("recorder", "--set", f'recorder.dir="{out}"')
    pub = publisher(router, tmp_path, "--duration", "2", "--episode", "live-1", "--workpiece", "WP-E1",
                    "--cloud-points", "800", "--log", str(tmp_path / "sent.bin"))
    finish(pub)
    sent = read_log(tmp_path / "sent.bin")
    st = wait_for(lambda: (s := recorder_status(zsession))["received"] >= len(sent) and s["queued"] == 0 and s,
                  60, "the recorder did not take in every sample")
    assert st["dropped"] == 0 and st["undecodable"] == 0 and st["received"] == len(sent)
    assert rec.stop() == 0
    paths = sorted(out.glob("*.mcap"))
    assert all(files.is_indexed(p) for p in paths)
    assert raw_of(paths) == by_key(sent)           # every sample, byte for byte, in each key's order
    [episode_file] = [p for p in paths if "live-1" in p.name]
    decoded = decode_all(episode_file)
    episode_raw = by_key((t, m.data) for t, v in decoded.items() if t.startswith("grind/") for m, _d in v)
    sent_by_key = by_key(sent)
    for key, payloads in episode_raw.items():     # the episode file holds a contiguous run of each key
        whole = sent_by_key[key]
        start = whole.index(payloads[0])
        assert whole[start:start + len(payloads)] == payloads, key
    assert {"/hw/follower/state", "/ctl/state", "/vision/cloud/points", "/gcsp/planned/planes", "/scene/workpiece",
            "/hw/follower/state/tf", "/ctl/event"} <= set(decoded)
    assert decoded["/scene/workpiece"][0][1].entities[0].cubes        # WP-E1 is a box
    assert all(d["figures"]["ft_mean"] is None for _m, d in decoded["/ctl/event"])   # NaN -> null
    info = json.loads(subprocess.run([str(BIN), "info", str(episode_file), "--json"], capture_output=True,
                                     text=True, check=True).stdout)
    meta = {m["name"]: m["data"] for m in info["metadata"]}
    assert info["indexed"] and info["drops"] == 0 and meta["episode"]["id"] == "live-1"
    assert "workpiece/WP-E1.toml" in {a["name"] for a in info["attachments"]}


def test_kill_9_mid_run_then_recover_keeps_everything_flushed(router, start_service, zsession, tmp_path):
    out = tmp_path / "rec"
    rec = start_service("recorder", "--set", f'recorder.dir="{out}"', "--set", "recorder.flush_s=0.5")
    pub = publisher(router, tmp_path, "--forever", "--cloud-points", "300", "--log", str(tmp_path / "sent.bin"))
    try:
        snap = wait_for(lambda: (s := recorder_status(zsession))["durable_received"] >= 3000 and s["flushes"] >= 3
                        and s, 90, "the recorder did not flush")
        rec.proc.kill()                       # SIGKILL: no chance to close the file
        rec.proc.wait(10)
    finally:
        stop_gracefully(pub)
    [cut] = list(out.glob("*.mcap"))
    assert not files.is_indexed(cut)
    fixed = tmp_path / "fixed.mcap"
    res = subprocess.run([str(BIN), "recover", str(cut), "-o", str(fixed), "--json"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert files.is_indexed(fixed) and not report["complete"]
    got = raw_of([fixed])
    n = sum(len(v) for v in got.values())
    # everything the recorder had flushed before the kill is there; what is
    # missing is at most the samples after its last flush
    assert n >= snap["durable_received"]
    sent = by_key(read_log(tmp_path / "sent.bin"))
    for key, payloads in got.items():
        assert sent[key][:len(payloads)] == payloads, key      # a prefix of each key, nothing reordered
    decode_all(fixed)
    info = json.loads(subprocess.run([str(BIN), "info", str(fixed), "--json"], capture_output=True, text=True,
                                     check=True).stdout)
    assert "recovered" in {m["name"] for m in info["metadata"]} and info["drops"] == 0


def test_replay_republishes_the_recording_byte_for_byte(router, zsession, tmp_path):
    rec = Recorder(options(tmp_path), "cell0")
    feed(rec, encoded_batches(Traffic(seed=9, cloud_points=400, episode="r1"), 1100))
    rec.close()
    recorded = raw_of(rec.closed_files)
    total = sum(len(v) for v in recorded.values())
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))
    sub = zsession.declare_subscriber(f"{CELL}/**", on_sample)
    try:
        t0 = time.monotonic()
        res = subprocess.run([str(BIN), "replay", *map(str, rec.closed_files[:1]), "--rate", "4", "--connect", router,
                              "--json"], capture_output=True, text=True, timeout=120)
        took = time.monotonic() - t0
        assert res.returncode == 0, res.stderr
        first = by_key((t, d) for t, d, _ in files.iter_raw(rec.closed_files[0]))
        n_first = sum(len(v) for v in first.values())
        wait_for(lambda: len(got) >= n_first, 30, "not every replayed sample arrived")
        assert took >= 1.1 / 4 * 0.9                    # paced: 1.1 s recorded at 4x (a lower bound only)
        with lock:
            assert by_key(got) == first
            got.clear()
        res = subprocess.run([str(BIN), "replay", *map(str, rec.closed_files), "--rate", "0", "--connect", router],
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        wait_for(lambda: len(got) >= total, 30, "not every replayed sample arrived")
        with lock:
            assert by_key(got) == recorded
    finally:
        sub.undeclare()


# --- a minimal WebSocket client (RFC 6455), enough for the Foxglove protocol ------

class WebSocket:
    GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"

    def __init__(self, host: str, port: int, subprotocol: str, timeout: float = 10.0):
        self.sock = socket.create_connection((host, port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                           f"Sec-WebSocket-Protocol: {subprotocol}\r\n\r\n").encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            assert chunk, "connection closed during the handshake"
            head += chunk
        head, self.buf = head.split(b"\r\n\r\n", 1)
        lines = head.decode().split("\r\n")
        assert lines[0].split()[1] == "101", lines[0]
        fields = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:])}
        accept = base64.b64encode(hashlib.sha1((key + self.GUID).encode()).digest()).decode()
        assert fields["sec-websocket-accept"] == accept
        self.protocol = fields.get("sec-websocket-protocol")

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            chunk = self.sock.recv(65536)
            assert chunk, "connection closed"
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        """(opcode, payload) of the next whole message: 1 text, 2 binary."""
        opcode, parts = None, []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            data = self._read(n)
            if mask:
                data = bytes(c ^ mask[i % 4] for i, c in enumerate(data))
            op = b0 & 0x0F
            if op == 9:                      # ping -> pong
                self._send(10, data)
                continue
            if op == 8:
                raise ConnectionError("server closed the connection")
            if op != 0:
                opcode = op
            parts.append(data)
            if b0 & 0x80:
                return opcode, b"".join(parts)

    def _send(self, opcode: int, data: bytes) -> None:
        mask = os.urandom(4)
        n = len(data)
        head = bytes([0x80 | opcode]) + (bytes([0x80 | n]) if n < 126 else
                                         bytes([0x80 | 126]) + struct.pack(">H", n) if n < 65536 else
                                         bytes([0x80 | 127]) + struct.pack(">Q", n))
        self.sock.sendall(head + mask + bytes(c ^ mask[i % 4] for i, c in enumerate(data)))

    def send_json(self, obj: dict) -> None:
        self._send(1, json.dumps(obj).encode())

    def close(self) -> None:
        try:
            self._send(8, b"")
        except OSError:
            pass
        self.sock.close()


def test_live_view_serves_the_channels_over_foxglove_websocket(router, start_service, tmp_path):
    port = free_port()
    start_service("recorder", "--set", f'recorder.dir="{tmp_path / "rec"}"', "--set", f"recorder.live_port={port}")
    pub = publisher(router, tmp_path, "--forever", "--cloud-points", "300")
    ws = None
    try:
        # Offer both names as the Foxglove app does: foxglove-sdk's server speaks
        # the same protocol under its newer name foxglove.sdk.v1.
        ws = WebSocket("127.0.0.1", port, "foxglove.websocket.v1, foxglove.sdk.v1")
        assert ws.protocol in ("foxglove.websocket.v1", "foxglove.sdk.v1")
        channels: dict[str, dict] = {}
        server_info = None
        deadline = time.monotonic() + 60
        wanted = {"/hw/follower/state", "/hw/follower/state/tf", "/scene/belt"}
        while not wanted <= set(channels):
            assert time.monotonic() < deadline, f"advertised only {sorted(channels)}"
            op, data = ws.recv()
            if op == 1:
                msg = json.loads(data)
                if msg["op"] == "serverInfo":
                    server_info = msg
                elif msg["op"] == "advertise":
                    channels.update({c["topic"]: c for c in msg["channels"]})
        assert server_info is not None
        assert not any(t.startswith("grind/") for t in channels)     # raw msgpack is not served
        state = channels["/hw/follower/state"]
        assert state["encoding"] == "json" and state["schemaEncoding"] == "jsonschema"
        assert "f0" in json.loads(state["schema"])["properties"]
        assert channels["/hw/follower/state/tf"]["schemaName"] == "foxglove.FrameTransform"
        ws.send_json({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": state["id"]},
                                                          {"id": 8, "channelId": channels["/scene/belt"]["id"]}]})
        seen: dict[int, list[bytes]] = {7: [], 8: []}
        while len(seen[7]) < 20 or not seen[8]:
            assert time.monotonic() < deadline + 30, f"got {[(k, len(v)) for k, v in seen.items()]}"
            op, data = ws.recv()
            if op == 2 and data[0] == 0x01:              # messageData
                sub_id, _log_time = struct.unpack_from("<IQ", data, 1)
                seen[sub_id].append(data[13:])
        sample = json.loads(seen[7][-1])
        assert {"t", "seq", "x0", "x1", "f0", "f1", "pose"} <= set(sample)
        assert [json.loads(m)["seq"] for m in seen[7]] == sorted(json.loads(m)["seq"] for m in seen[7])
    finally:
        if ws is not None:
            ws.close()
        stop_gracefully(pub)


def test_records_a_simulated_segment(router, start_service, zsession, tmp_path):
    """simhw and the controller on the lockstep clock grind one segment on
    WP-S1 while the recorder records; the episode file holds the whole
    segment, every channel decodes, and the raw states are the bus's."""
    from decompgrind.shared import codec
    out = tmp_path / "rec"
    rec = start_service("recorder", "--clock", "lockstep", "--set", f'recorder.dir="{out}"')
    start_service("simhw", "--clock", "lockstep", "--set", 'simhw.workpiece="WP-S1"')
    start_service("controller", "--clock", "lockstep")
    zquery(zsession, f"{CELL}/hw/reset", {"workpiece": "WP-S1", "seed": 3}, 30)
    tapped: list[bytes] = []
    tap = zsession.declare_subscriber(f"{CELL}/hw/follower/state", lambda s: tapped.append(s.payload.to_bytes()))
    marks = zsession.declare_publisher(f"{CELL}/seq/episode")
    mark = {"id": "sim-1", "workpiece": "WP-S1", "method": "speed", "seed": 3}
    marks.put(codec.encode({**mark, "state": "start", "t": 0.0}))
    wait_for(lambda: recorder_status(zsession)["episode"] == "sim-1", 30, "the recorder did not open the episode")
    reply = zquery(zsession, f"{CELL}/ctl/segment", {"id": "sim-1/0", "method": "speed", "plane": [0.0, 0.0, 19.8],
                                                    "timeout_s": 60.0, "lead_mm": 20.0, "speed_mm_s": 0.4}, 240)
    assert reply["ok"] and reply["reason"] == "surface_reached", reply
    time.sleep(0.5)                                 # the last states of the retract
    marks.put(codec.encode({**mark, "state": "end", "t": reply["figures"]["t_end"]}))
    episode_file = Path(wait_for(lambda: [p for p in recorder_status(zsession)["closed_files"] if "sim-1" in p],
                                 30, "the episode file was not closed")[0])
    tap.undeclare()
    marks.undeclare()
    st = recorder_status(zsession)
    assert st["dropped"] == 0 and st["undecodable"] == 0
    decoded = decode_all(episode_file)
    states = [m.data for m, _d in decoded[f"{CELL}/hw/follower/state"]]
    assert len(states) > 500 and all(s in set(tapped) for s in states)
    seqs = [d["seq"] for _m, d in decoded["/hw/follower/state"]]
    # no gap in the lockstep ticks (simhw re-sends a tick it waits on: repeats are real traffic)
    ticks = sorted(set(seqs))
    assert seqs == sorted(seqs) and ticks[-1] - ticks[0] + 1 == len(ticks)
    events = [d["kind"] for _m, d in decoded["/ctl/event"]]
    assert "segment_started" in events and "segment_ended" in events
    assert {"/ctl/state", "/hw/leader/state/tf", "/hw/follower/command", "/scene/workpiece"} <= set(decoded)
    rec.stop()
