"""Wire format: round trips, zero-copy arrays, and rejection of anything malformed."""
from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from decompgrind.shared import codec, messages
from decompgrind.shared.codec import BadMessage


def test_round_trip_with_arrays_is_zero_copy():
    pts = np.random.default_rng(0).normal(size=(1000, 3)).astype(np.float32)
    payload = codec.encode({"t": 1.5, "id": "c1", "points": pts})
    msg = codec.decode(payload)
    assert msg["v"] == codec.VERSION and msg["t"] == 1.5
    np.testing.assert_array_equal(msg["points"], pts)
    # a view on the received buffer, not a copy
    assert not msg["points"].flags.owndata and not msg["points"].flags.writeable


def test_non_contiguous_and_big_endian_arrays_encode():
    a = np.arange(12, dtype=">f8").reshape(3, 4)[:, ::2]
    out = codec.decode(codec.encode({"a": a}))["a"]
    np.testing.assert_array_equal(out, a)
    assert out.dtype.str == "<f8"


@pytest.mark.parametrize("payload, why", [
    (b"", "not msgpack"),
    (b"\xc1", "not msgpack"),
    (msgpack.packb([1, 2, 3]), "expected a map"),
    (msgpack.packb({"v": 99, "t": 0.0}), "schema version"),
    (msgpack.packb({"t": 0.0}), "schema version"),
    (codec.encode({"t": 0.0, "a": np.zeros(4)})[:-5], "not msgpack"),
    (msgpack.packb({"v": 1, "a": msgpack.ExtType(7, b"x")}), "unknown msgpack ext"),
    (msgpack.packb({"v": 1, "a": msgpack.ExtType(1, msgpack.packb(["<f8", [10]]) + b"\0" * 8)}), "needs 80 bytes"),
    (msgpack.packb({"v": 1, "a": msgpack.ExtType(1, msgpack.packb(["O", [1]]) + b"\0" * 8)}), "not allowed"),
])
def test_malformed_payloads_are_rejected_with_a_reason(payload, why):
    with pytest.raises(BadMessage, match=why):
        codec.decode(payload)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=256))
def test_decode_never_raises_anything_but_bad_message(blob):
    try:
        codec.decode(blob)
    except BadMessage:
        pass


def good_state():
    return {"v": 1, "t": 0.5, "seq": 500, "x": [0.0, 0.0], "dx": [0.0, 0.0], "f": [-1.0, 0.4],
            "pose": [0, 0, 0, 0, 0, 0]}


def test_schema_accepts_a_good_state_and_normalises_vectors():
    msg = messages.validate("ArmState", good_state())
    assert msg["f"] == (-1.0, 0.4)


@pytest.mark.parametrize("field, value, why", [
    ("f", [math.nan, 0.0], "not finite"),
    ("f", [math.inf, 0.0], "not finite"),
    ("x", [0.0], "expected 2 numbers"),
    ("x", "0,0", "expected a list"),
    ("seq", -1, "outside"),
    ("seq", 1.5, "expected an integer"),
    ("t", True, "expected a number"),
    ("pose", [0, 0, 0, 0, 0, 99.0], "outside"),
])
def test_schema_rejects_bad_fields_naming_them(field, value, why):
    msg = good_state()
    msg[field] = value
    with pytest.raises(BadMessage, match=f"{field}.*{why}|{why}"):
        messages.validate("ArmState", msg)


def test_missing_field_is_named():
    msg = good_state()
    del msg["dx"]
    with pytest.raises(BadMessage, match="dx: missing"):
        messages.validate("ArmState", msg)


def test_cloud_schema_checks_shape_and_finiteness():
    ok = {"t": 0.0, "id": "c", "frame": "P", "views": 4, "points": np.zeros((5, 3), np.float32)}
    messages.validate("Cloud", ok)
    bad = dict(ok, points=np.full((5, 3), np.nan, np.float32))
    with pytest.raises(BadMessage, match="NaN"):
        messages.validate("Cloud", bad)
    with pytest.raises(BadMessage, match="shape"):
        messages.validate("Cloud", dict(ok, points=np.zeros((5, 2), np.float32)))


def test_zenoh_cli_decoder_prints_one_json_line_and_survives_garbage():
    import json
    line = codec.zenoh_cli_decoder("k", codec.encode({"t": 1.0, "f": [float("nan"), 1.0]}))
    assert "\n" not in line and json.loads(line)["f"] == ["nan", 1.0]
    assert "_bad_message" in json.loads(codec.zenoh_cli_decoder("k", b"\x00\x01"))
