"""The per-UAV fast paths of guidance.contracts.wire give the bytes and errors of the one-by-one path."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from guidance.contracts import wire


def test_encode_setpoints_is_the_bytes_of_each_setpoint():
    ids = np.array([1, 2, 3, 40])
    vx = np.array([0.1, -2.5, 0.0, 1 / 3])
    vy = np.array([1 / 3, 2e-7, 0.0, -999.9])
    branch = np.array([0, 1, 2, 0], dtype=np.int8)
    age = np.array([0.01, 0.2, 1e3, 0.0])
    for slot in (None, np.array([0, 7, -1, 2**31 - 1])):  # mode "slots" puts each UAV's slot on the wire
        fast = wire.encode_setpoints(1.5, ids, vx, vy, branch, age, "target stale", slot)
        slots = [-1] * 4 if slot is None else slot.tolist()
        slow = [wire.encode(wire.Setpoint(t=1.5, id=i, vx=x, vy=y, branch=wire.BRANCH_NAMES[b], input_age_s=a,
                                          reason="target stale" if b == wire.HOLD else "", slot=k))
                for i, x, y, b, a, k in zip(ids.tolist(), vx.tolist(), vy.tolist(), branch.tolist(), age.tolist(),
                                            slots)]
        assert fast == slow
        assert wire.decode(fast[2], wire.Setpoint).reason == "target stale"
        assert [wire.decode(f, wire.Setpoint).slot for f in fast] == slots


@pytest.mark.parametrize("slot", [np.array([0, -2]), np.array([0.5, 1.0]), np.array([1]), np.array([0, 2**31])])
def test_encode_setpoints_refuses_a_bad_slot_column(slot):
    with pytest.raises(ValueError, match="^slot: "):
        wire.encode_setpoints(1.0, np.array([1, 2]), np.zeros(2), np.zeros(2), np.zeros(2, dtype=np.int8),
                              np.zeros(2), "", slot)


_BATCH = dict(v=1, t=2.0, ids=[4, 5, 6], vx=[0.1, 0.2, 0.3], vy=[0.0, 0.0, 0.0], branch=[0, 1, 2],
              input_age_s=[0.0, 0.0, 0.0])


def test_a_setpoint_batch_carries_what_the_per_uav_setpoints_carry_slots_included():
    """encode_setpoint_batch with a slot column: the bytes of SetpointBatch(..., slot=...), whose rows are the
    per-UAV Setpoints encode_setpoints gives for the same columns (slot included)."""
    ids, vx, vy = np.array([4, 5, 6]), np.array([0.1, 0.2, 0.3]), np.zeros(3)
    branch, age, slot = np.array([0, 1, 2], dtype=np.int8), np.zeros(3), np.array([7, 0, -1])
    raw = wire.encode_setpoint_batch(2.0, ids, vx, vy, branch, age, slot)
    assert raw == wire.encode(wire.SetpointBatch(**_BATCH, slot=[7, 0, -1]))
    b = wire.decode(raw, wire.SetpointBatch)
    per_uav = [wire.decode(p, wire.Setpoint) for p in wire.encode_setpoints(2.0, ids, vx, vy, branch, age, "", slot)]
    assert [(s.id, s.vx, s.vy, wire.BRANCH_CODES[s.branch], s.slot) for s in per_uav] == \
        list(zip(b.ids, b.vx, b.vy, b.branch, b.slot))
    # No slots (other modes): an empty column, as a SetpointBatch built without one.
    assert wire.encode_setpoint_batch(2.0, ids, vx, vy, branch, age) == wire.encode(wire.SetpointBatch(**_BATCH))
    assert wire.decode(wire.encode_setpoint_batch(2.0, ids, vx, vy, branch, age), wire.SetpointBatch).slot == []


def test_a_setpoint_batch_from_before_the_slot_column_still_decodes():
    b = wire.decode(msgspec.json.encode(_BATCH), wire.SetpointBatch)
    assert b.slot == [] and b.ids == [4, 5, 6]


@pytest.mark.parametrize(("slot", "detail"), [([1, 2], "column `slot` has 2 values for 3 ids"),
                                              ([1, 2, 3, 4], "column `slot` has 4 values for 3 ids"),
                                              ([0, -2, 1], ">= -1"), ([0, 2**31, 1], "<= 2147483647"),
                                              ([0, 1.5, 1], "Expected `int`, got `float`"),
                                              ([0, None, 1], "Expected `int`, got `null`"), (None, "got `null`"),
                                              (3, "Expected `array`")])
def test_a_malformed_slot_column_is_a_schema_error(slot, detail):
    with pytest.raises(wire.WireError) as got:
        wire.decode(msgspec.json.encode({**_BATCH, "slot": slot}), wire.SetpointBatch)
    assert got.value.reason == "schema" and detail in got.value.detail and "slot" in got.value.detail


@pytest.mark.parametrize("slot", [np.array([0.0, 1.0, 2.0]), np.array([1, 2]), np.array([[1, 2, 3]]),
                                  np.array([0, -2, 1]), np.array([0, 2**31, 1]), np.array([True, False, True])])
def test_encode_setpoint_batch_refuses_a_bad_slot_column(slot):
    with pytest.raises(ValueError, match="^schema: column `slot`"):
        wire.encode_setpoint_batch(2.0, np.array([4, 5, 6]), np.zeros(3), np.zeros(3), np.zeros(3, dtype=np.int8),
                                   np.zeros(3), slot)


@pytest.mark.parametrize("column, value, reason", [("vx", math.nan, "non_finite"), ("vy", 1e4, "magnitude"),
                                                   ("input_age_s", math.inf, "non_finite")])
def test_encode_setpoints_refuses_what_setpoint_refuses(column, value, reason):
    cols = {"vx": np.zeros(2), "vy": np.zeros(2), "input_age_s": np.zeros(2)}
    cols[column][1] = value
    with pytest.raises(ValueError, match=f"^{reason}: column `{column}`"):
        wire.encode_setpoints(1.0, np.array([1, 2]), cols["vx"], cols["vy"], np.zeros(2, dtype=np.int8),
                              cols["input_age_s"])


def test_decode_states_gives_what_decode_gives_row_by_row():
    good = [wire.encode(wire.UavState(t=1.0, id=i, x=1.0 + i, y=2.0, vx=0.5, vy=-0.5, rx_t=None if i % 2 else 3.0))
            for i in range(4)]
    bad = [msgspec.json.encode(dict(v=1, t=1, id=5, x=1e8, y=0, vx=0, vy=0)),  # magnitude
           msgspec.json.encode(dict(v=2, t=1, id=6, x=0, y=0, vx=0, vy=0)),  # version
           b"not json",  # encoding
           msgspec.json.encode(dict(v=1, t=1, id=-1, x=0, y=0, vx=0, vy=0)),  # schema
           msgspec.json.encode(dict(v=1, t=1, id=7, x=0, y=0, vx=0, vy=2e3)),  # magnitude of a speed
           b'{"v":1,"t":1,"id":8,"x":0,"y":0,"vx":0,"vy":0,"rx_t":1e400}']  # out of range
    raws = good[:2] + bad + good[2:]
    out = wire.decode_states(raws)
    assert len(out) == len(raws)
    for raw, got in zip(raws, out):
        try:
            want = wire.decode(raw, wire.UavState)
        except wire.WireError as exc:
            assert isinstance(got, wire.WireError)
            assert (got.reason, got.detail) == (exc.reason, exc.detail)
            continue
        assert not isinstance(got, wire.WireError)
        assert msgspec.structs.asdict(got) == msgspec.structs.asdict(want)
    assert sum(isinstance(x, wire.WireError) for x in out) == len(bad)


@pytest.mark.parametrize("payload", [
    dict(v=1, t=2.0, id=3, vx=1.5, vy=-0.25, branch="repelling", input_age_s=0.05),
    dict(v=1, t=2.0, id=3, vx=1.5, vy=-0.25, branch="hold", reason="target stale", extra="ignored"),
    dict(v=1, t=2.0, id=3, vx=1e4, vy=0.0, branch="tracking"),  # magnitude
    dict(v=1, t=2.0, id=3, vx=0.0, vy=0.0, branch="tracking", input_age_s=2e3),  # magnitude
    dict(v=1, t=2.0, id=3, vx=None, vy=0.0, branch="tracking"),  # a NaN on the wire is null: schema
    dict(v=1, t=2.0, id=3, vx=0.0, vy=0.0, branch="sideways"),  # schema
    dict(v=3, t=2.0, id=3, vx=0.0, vy=0.0, branch="tracking"),  # version
    dict(v=1, t=2.0, id=-3, vx=0.0, vy=0.0, branch="tracking"),  # schema
    dict(v=1, t=2.0, id=3, vx=0.0, vy=0.0, branch="tracking", slot=12),
    dict(v=1, t=2.0, id=3, vx=0.0, vy=0.0, branch="tracking", slot=-2),  # schema
])
def test_decode_setpoint_is_decode(payload):
    raw = msgspec.json.encode(payload)
    try:
        want = wire.decode(raw, wire.Setpoint)
    except wire.WireError as exc:
        with pytest.raises(wire.WireError) as got:
            wire.decode_setpoint(raw)
        assert (got.value.reason, got.value.detail) == (exc.reason, exc.detail)
        return
    assert msgspec.structs.asdict(wire.decode_setpoint(raw)) == msgspec.structs.asdict(want)


def test_decode_setpoint_refuses_garbage():
    with pytest.raises(wire.WireError) as got:
        wire.decode_setpoint(b"\xff")
    assert got.value.reason == "encoding"
