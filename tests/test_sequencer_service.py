"""The sequencer process over Zenoh: bad requests get clear error replies,
are counted, and the service keeps serving; a run whose services are
missing is refused before anything moves."""
from __future__ import annotations

import pytest
import zenoh

from decompgrind.shared import codec, runtime

from conftest import zquery

RUN = "grind/cell0/seq/run"


def error_of(session: zenoh.Session, payload: bytes) -> str:
    replies = list(session.get(RUN, payload=payload, timeout=10.0))
    assert replies, "no reply"
    assert all(r.ok is None for r in replies), "expected an error reply"
    return codec.decode(replies[0].err.payload.to_bytes())["error"]


@pytest.fixture
def sequencer(start_service):
    return start_service("sequencer", "--clock", "lockstep")


def test_bad_run_requests_are_refused_and_counted(sequencer, zsession):
    cases = [
        (codec.encode({"workpiece": "WP-S1", "method": "proposed"}), "seed: missing"),
        (codec.encode({"workpiece": "WP-S1", "method": "proposed", "seed": -1}), "seed"),
        (codec.encode({"workpiece": "WP-S1", "method": "sorcery", "seed": 0}), "unknown method"),
        (codec.encode({"workpiece": "WP-NOPE", "method": "proposed", "seed": 0}), "no such workpiece"),
        (codec.encode({"workpiece": "WP-S1", "method": "proposed", "seed": 0, "options": {"max_updates": 1.5}}),
         "integer"),
        (codec.encode({"workpiece": "WP-S1", "method": "proposed", "seed": 0, "protocol": "dance"}), "protocol"),
        (b"\xc1 not msgpack", "bad request"),
    ]
    for payload, expected in cases:
        assert expected in error_of(zsession, payload)
    # nothing else is running: the method's services are named
    msg = error_of(zsession, codec.encode({"workpiece": "WP-S1", "method": "proposed", "seed": 0}))
    assert "needs controller" in msg and "lcfa" in msg
    status = zquery(zsession, "grind/cell0/sequencer/status")
    assert status["rejected"]["seq/run"] == len(cases) + 1
    assert status["episodes"] == 0 and status["phase"] == "idle"
    assert sequencer.alive()


def test_status_reports_the_services_it_watches(sequencer, start_service, zsession):
    start_service("simhw", "--clock", "lockstep")
    start_service("controller", "--clock", "lockstep")
    status = zquery(zsession, "grind/cell0/sequencer/status")
    assert status["alive"].get("controller") is True
    with pytest.raises(runtime.QueryFailed, match="needs lcfa"):
        runtime.query(zsession, RUN, {"workpiece": "WP-S1", "method": "proposed", "seed": 0, "protocol": "single"},
                      timeout=10.0)
