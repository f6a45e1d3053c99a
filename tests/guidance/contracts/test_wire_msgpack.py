"""The binary form of the batches (msgpack, raw little-endian columns) reads as the JSON form does:
the same values, and for every malformed payload the same WireError reason (docs/wire-format.md)."""

from __future__ import annotations

import json
import math

import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guidance.contracts import wire

STATE_COLS = ("x", "y", "z", "vx", "vy", "vz")
SETPOINT_FLOAT_COLS = ("vx", "vy", "input_age_s")
INT_COLS = ("ids", "branch", "slot")


def as_json(obj: dict) -> bytes:
    """JSON of a payload dict (finite numbers only: JSON has no NaN or infinity)."""
    return json.dumps(obj, allow_nan=False).encode()


def finite(obj: dict) -> bool:
    return all(math.isfinite(x) for v in obj.values() for x in (v if isinstance(v, list) else [v])
               if isinstance(x, float))


def checked_reason(obj: dict, kind: type) -> tuple[str, str] | None:
    """The reason the JSON path's checks (the struct's types and __post_init__) give for these values,
    also for those JSON cannot carry (NaN, infinity): ``msgspec.convert`` runs the very same checks."""
    try:
        msgspec.convert(obj, kind)
    except msgspec.ValidationError as exc:
        text = str(exc)
        for r in ("non_finite", "magnitude", "version", "schema"):
            if text.startswith(r + ": "):
                return r, text[len(r) + 2:]
        return "schema", text
    return None


def as_msgpack(obj: dict) -> bytes:
    """The binary form of a payload dict: list columns as raw '<f8' / '<i8' bytes, anything else as it is."""
    out = {}
    for name, value in obj.items():
        if isinstance(value, list):
            dtype = "<i8" if name in INT_COLS else "<f8"
            value = np.asarray(value, dtype=dtype).tobytes()
        out[name] = value
    return msgspec.msgpack.encode(out)


def reason(fn, raw: bytes) -> tuple[str, str] | None:
    try:
        fn(raw)
    except wire.WireError as exc:
        return exc.reason, exc.detail
    return None


# ----------------------------------------------------------------------------- round trips
_GOOD = st.one_of(st.floats(-1e3, 1e3, allow_nan=False), st.sampled_from([0.0, -0.0, 1e3, -1e3, 5e-324, 1 / 3]))
_POS = st.one_of(st.floats(-1e7, 1e7, allow_nan=False), st.sampled_from([1e7, -1e7, -0.0]))


@settings(max_examples=200, deadline=None)
@given(data=st.data(), n=st.integers(0, 12), t=st.floats(0, 2e9))
def test_a_binary_state_batch_decodes_to_exactly_the_json_decode(data, n, t):
    ids = data.draw(st.lists(st.integers(0, 2**31 - 1), min_size=n, max_size=n, unique=True))
    cols = {c: data.draw(st.lists(_POS if c in ("x", "y", "z") else _GOOD, min_size=n, max_size=n))
            for c in STATE_COLS}
    b = wire.StateBatch(t=t, ids=ids, **cols)
    raw_json, raw_bin = wire.encode(b), wire.encode_batch(b, "msgpack")
    assert wire.batch_form(raw_bin) == "msgpack" and wire.batch_form(raw_json) == "json"
    assert raw_bin == as_msgpack(msgspec.structs.asdict(b))  # the layout docs/wire-format.md describes
    ref, got = wire.decode_state_batch(raw_json), wire.decode_state_batch(raw_bin)
    assert got.t == ref.t == t and got.ids.dtype == ref.ids.dtype == np.int64
    for name in ("ids", *STATE_COLS):
        a, r = getattr(got, name), getattr(ref, name)
        assert a.dtype == r.dtype and a.tobytes() == r.tobytes()  # bit for bit (-0.0 included)
    assert np.shares_memory(got.x, np.frombuffer(raw_bin, dtype=np.uint8)) or n == 0  # zero-copy: a view of the payload
    assert wire.batch_to_json(raw_bin, wire.StateBatch) == raw_json


@settings(max_examples=200, deadline=None)
@given(data=st.data(), n=st.integers(0, 12), t=st.floats(0, 2e9), with_slots=st.booleans())
def test_a_binary_setpoint_batch_decodes_to_exactly_the_json_decode(data, n, t, with_slots):
    ids = np.array(data.draw(st.lists(st.integers(0, 2**31 - 1), min_size=n, max_size=n)), dtype=np.int64)
    vx, vy, age = (np.array(data.draw(st.lists(_GOOD, min_size=n, max_size=n)), dtype=np.float64) for _ in range(3))
    branch = np.array(data.draw(st.lists(st.integers(0, 2), min_size=n, max_size=n)), dtype=np.int8)
    slot = (np.array(data.draw(st.lists(st.integers(-1, 2**31 - 1), min_size=n, max_size=n)), dtype=np.int64)
            if with_slots else None)
    raw_json = wire.encode_setpoint_batch(t, ids, vx, vy, branch, age, slot)
    raw_bin = wire.encode_setpoint_batch(t, ids, vx, vy, branch, age, slot, form="msgpack")
    ref = wire.decode(raw_json, wire.SetpointBatch)
    assert wire.encode_batch(ref, "msgpack") == raw_bin
    got = wire.decode_setpoint_batch(raw_bin)
    from_json = wire.decode_setpoint_batch(raw_json)
    assert got.t == ref.t == from_json.t
    for name in ("ids", "vx", "vy", "branch", "input_age_s", "slot"):
        assert getattr(got, name).tolist() == getattr(ref, name), name
        assert getattr(got, name).dtype == getattr(from_json, name).dtype
        assert getattr(got, name).tobytes() == getattr(from_json, name).tobytes(), name  # bit for bit
    assert got.slot.tolist() == ([] if slot is None or n == 0 else slot.tolist())
    assert wire.batch_to_json(raw_bin, wire.SetpointBatch) == raw_json == wire.encode(ref)


def test_the_encoding_strings_mirror_the_json_ones():
    assert wire.encoding_of(wire.StateBatch) == "application/json;swarm-guidance/state-batch/1"
    assert wire.encoding_of(wire.StateBatch, "msgpack") == "application/msgpack;swarm-guidance/state-batch/1"
    assert wire.encoding_of(wire.SetpointBatch, "msgpack") == "application/msgpack;swarm-guidance/setpoint-batch/1"
    with pytest.raises(ValueError):
        wire.encoding_of(wire.UavState, "msgpack")  # per-UAV keys stay JSON
    with pytest.raises(ValueError):
        wire.encode_setpoint_batch(1.0, np.array([1]), np.zeros(1), np.zeros(1), np.zeros(1, dtype=np.int8),
                                   np.zeros(1), form="cbor")


def test_the_form_is_told_from_the_first_byte():
    b = wire.StateBatch(t=1.0, ids=[1], x=[0.0], y=[0.0], z=[0.0], vx=[0.0], vy=[0.0], vz=[0.0])
    assert wire.decode_state_batch(b" \n\t" + wire.encode(b)).ids.tolist() == [1]  # JSON after whitespace
    for first in (0x80, 0x8F, 0xDE, 0xDF):
        assert wire.batch_form(bytes([first])) == "msgpack"
    for raw in (b"", b"\x00abc", b"\x91\x01", b"\xc0", b"\xff" * 8, b"garbage", b"\xef\xbb\xbf{}"):
        assert wire.batch_form(raw) == "json"
        for fn in (wire.decode_state_batch, wire.decode_setpoint_batch):
            assert reason(fn, raw)[0] == "encoding"
            assert reason(lambda r: wire.decode(r, wire.StateBatch), raw)[0] == "encoding"  # what JSON says of it


# ----------------------------------------------------------------------------- malformed: the same reasons
_ANY = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**8, 10**8),
                 st.sampled_from([1e7, -1e7, 1.0000001e7, 1e3, -1000.0001, 0.0, -0.0, math.inf, math.nan]))
_COLUMN = st.lists(_ANY, min_size=0, max_size=4)


def _compare(obj: dict, kind: type, binary_decode) -> None:
    ref = checked_reason(obj, kind)
    if finite(obj):  # JSON can carry it: the checks are those wire.decode applies to JSON
        assert reason(lambda r: wire.decode(r, kind), as_json(obj)) == ref
    got = reason(binary_decode, as_msgpack(obj))
    assert (ref is None) == (got is None), (obj, ref, got)
    if ref is not None:
        assert got[0] == ref[0], (obj, ref, got)
        if ref[0] != "schema" or ref[1].startswith("column"):  # past msgspec's type checks: the detail too
            assert got[1] == ref[1], (obj, ref, got)


@settings(max_examples=400, deadline=None)
@given(ids=st.lists(st.integers(-3, 2**31 + 3), max_size=4),
       cols=st.fixed_dictionaries({c: _COLUMN for c in STATE_COLS}),
       v=st.sampled_from([1, 1, 1, 2]), drop=st.sampled_from([None, None, "t", "x", "vz", "ids", "v"]),
       t=st.one_of(st.floats(0, 2e9), st.just(math.inf), st.just(math.nan), st.just("now")))
def test_a_malformed_binary_state_batch_fails_with_the_json_reason(ids, cols, v, drop, t):
    obj = {"v": v, "t": t, "ids": ids, **cols}
    if drop:
        obj.pop(drop)
    _compare(obj, wire.StateBatch, wire.decode_state_batch)


@settings(max_examples=400, deadline=None)
@given(ids=st.lists(st.integers(-3, 2**31 + 3), max_size=3),
       cols=st.fixed_dictionaries({c: _COLUMN for c in SETPOINT_FLOAT_COLS}),
       branch=st.lists(st.integers(-1, 3), max_size=3),
       slot=st.one_of(st.none(), st.lists(st.integers(-2, 2**31), max_size=3)),
       v=st.sampled_from([1, 1, 1, 2]), drop=st.sampled_from([None, None, "t", "vx", "branch", "ids"]),
       t=st.one_of(st.floats(0, 2e9), st.just(-math.inf)))
def test_a_malformed_binary_setpoint_batch_fails_with_the_json_reason(ids, cols, branch, slot, v, drop, t):
    obj = {"v": v, "t": t, "ids": ids, **cols, "branch": branch}
    if slot is not None:
        obj["slot"] = slot
    if drop:
        obj.pop(drop)
    _compare(obj, wire.SetpointBatch, wire.decode_setpoint_batch)


def _valid(kind: type) -> dict:
    if kind is wire.StateBatch:
        return {"v": 1, "t": 5.0, "ids": [1, 2], **{c: [0.5, -1.5] for c in STATE_COLS}}
    return {"v": 1, "t": 5.0, "ids": [1, 2], "vx": [0.5, 1.0], "vy": [0.0, 2.0], "branch": [0, 2],
            "input_age_s": [0.0, 0.1], "slot": [3, -1]}


_DECODERS = {wire.StateBatch: wire.decode_state_batch, wire.SetpointBatch: wire.decode_setpoint_batch}


@pytest.mark.parametrize("kind", [wire.StateBatch, wire.SetpointBatch])
def test_each_malformed_case_has_its_reason(kind):
    dec = _DECODERS[kind]
    good = as_msgpack(_valid(kind))
    assert reason(dec, good) is None
    col = "x" if kind is wire.StateBatch else "vx"
    # truncated anywhere (inside a bin, a key, the header): not msgpack any more, as truncated JSON is not JSON
    for cut in range(len(good)):
        assert reason(dec, good[:cut])[0] == "encoding", cut
    raw_json = as_json(_valid(kind))
    assert all(reason(lambda r: wire.decode(r, kind), raw_json[:cut])[0] == "encoding" for cut in range(len(raw_json)))

    def bad(**change) -> bytes:
        obj = as_msgpack({**_valid(kind)})
        m = msgspec.msgpack.decode(obj)
        m.update(change)
        return msgspec.msgpack.encode(m)

    assert reason(dec, bad(**{col: b"\0" * 12}))[0] == "schema"  # 1.5 float64s: a wrong dtype length
    assert reason(dec, bad(ids=b"\0" * 7))[0] == "schema"
    assert reason(dec, bad(**{col: np.array([0.0, 1.0, 2.0]).tobytes()})) == \
        reason(lambda r: wire.decode(r, kind), as_json({**_valid(kind), col: [0.0, 1.0, 2.0]}))  # length
    assert reason(dec, bad(**{col: [0.5, 1.0]}))[0] == "schema"  # a msgpack array where a bin belongs
    for x in (math.nan, math.inf, -math.inf):  # JSON cannot carry them; its checks say non_finite
        assert reason(dec, bad(**{col: np.array([0.0, x]).tobytes()})) == \
            checked_reason({**_valid(kind), col: [0.0, x]}, kind) == ("non_finite", f"column `{col}`")
    assert reason(dec, bad(t=math.nan)) == checked_reason({**_valid(kind), "t": math.nan}, kind) == \
        ("non_finite", "`t` is nan")
    big = 2e7 if kind is wire.StateBatch else 2e3
    assert reason(dec, bad(**{col: np.array([0.0, big]).tobytes()}))[0] == "magnitude"
    assert reason(dec, bad(ids=np.array([1, -1], dtype="<i8").tobytes()))[0] == "schema"
    assert reason(dec, bad(ids=np.array([1, 2**31], dtype="<i8").tobytes()))[0] == "schema"
    assert reason(dec, bad(v=2))[0] == "version" == reason(lambda r: wire.decode(r, kind),
                                                             as_json({**_valid(kind), "v": 2}))[0]
    assert reason(dec, bad(v=1, extra=b"ignored")) is None  # unknown fields are ignored, as in JSON
    if kind is wire.SetpointBatch:
        assert reason(dec, bad(branch=np.array([0, 3], dtype="<i8").tobytes()))[0] == "schema"
        assert reason(dec, bad(slot=np.array([1, -2], dtype="<i8").tobytes()))[0] == "schema"
        assert reason(dec, bad(slot=np.array([1], dtype="<i8").tobytes()))[0] == "schema"
        assert dec(bad(slot=b"")).slot.tolist() == []  # empty: no slots
        m = msgspec.msgpack.decode(good)
        del m["slot"]
        assert dec(msgspec.msgpack.encode(m)).slot.tolist() == []  # absent: no slots
