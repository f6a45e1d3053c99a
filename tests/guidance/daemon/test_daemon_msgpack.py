"""Binary batches (msgpack, issue 11) in the daemon: its state-batch ingest reads both forms on the same
keys, drops a malformed one with the JSON form's reason, and ``batch_encoding="msgpack"`` puts the
SetpointBatch in the binary form; JSON stays the default. Real Zenoh sessions through a router."""

from __future__ import annotations

import argparse
import time

import msgspec
import numpy as np
import pytest
import zenoh

from guidance import law
from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.daemon import freshness
from guidance.daemon.command import add_daemon_arguments, run_daemon
from guidance.daemon.ingest import KIND_BATCH, Inputs
from guidance.daemon.service import GuidanceDaemon
from tests.guidance.daemon import test_daemon as td  # the daemon tests' real-Zenoh helpers
from tests.guidance.daemon.test_daemon import endpoint, sessions  # noqa: F401 - their fixtures
from tests.support.wait import expect_within


def state_batch(t: float, ids, pos, vel) -> wire.StateBatch:
    n = len(ids)
    return wire.StateBatch(t=t, ids=list(ids), x=pos[:, 0].tolist(), y=pos[:, 1].tolist(), z=[0.0] * n,
                           vx=vel[:, 0].tolist(), vy=vel[:, 1].tolist(), vz=[0.0] * n)


class RawBatches:
    """Every SetpointBatch as received: its encoding string and bytes."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self.got: list[tuple[str, bytes]] = []
        self._sub = session.declare_subscriber(keys.setpoint_batch("*"), self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        self.got.append((str(sample.encoding), sample.payload.to_bytes()))

    def of_tick(self, t: float) -> tuple[str, bytes]:
        expect_within(lambda: any(wire.decode_setpoint_batch(raw).t == t for _, raw in self.got), what="the batch")
        return next((enc, raw) for enc, raw in self.got if wire.decode_setpoint_batch(raw).t == t)


# ----------------------------------------------------------------------------- Inputs: both forms, same key
def test_inputs_store_a_binary_batch_as_the_json_one_on_the_same_key():
    keys = Keys("swarm/test-mp")
    ids, (pos, vel) = list(range(5, 12)), td.swarm(7, seed=2)
    tables = []
    for form in ("json", "msgpack"):
        inp = Inputs(keys, clock=lambda: 100.0)
        inp.offer(KIND_BATCH, keys.state_batch("src"), wire.encode_batch(state_batch(99.5, ids, pos, vel), form), rx=100.0)
        assert inp.drain() == 1 and not inp.dropped
        tables.append((inp.states.ids.tolist(), inp.states.pos.tolist(), inp.states.vel.tolist(), inp.states.t.tolist()))
    assert tables[0] == tables[1] and tables[0][0] == ids
    # One source switching form on one key, whichever arrives: the newer sample wins, either way.
    inp = Inputs(keys, clock=lambda: 100.0)
    key = keys.state_batch("src")
    inp.offer(KIND_BATCH, key, wire.encode_batch(state_batch(99.0, ids, pos, vel), "json"), rx=100.0)
    inp.drain()
    inp.offer(KIND_BATCH, key, wire.encode_batch(state_batch(99.1, ids, pos + 1.0, vel), "msgpack"), rx=100.1)
    inp.drain()
    assert np.array_equal(inp.states.pos, pos + 1.0)
    inp.offer(KIND_BATCH, key, wire.encode_batch(state_batch(99.2, ids, pos + 2.0, vel), "json"), rx=100.2)
    inp.drain()
    assert np.array_equal(inp.states.pos, pos + 2.0) and not inp.dropped


def _bad_cases(ids, pos, vel) -> dict[str, tuple[dict, str]]:
    good = msgspec.structs.asdict(state_batch(99.0, ids, pos, vel))
    return {
        "duplicate ids": ({**good, "ids": [ids[0], *ids[:-1]]}, "schema"),
        "NaN": ({**good, "y": [float("nan")] + good["y"][1:]}, "non_finite"),
        "magnitude": ({**good, "x": [2e7] + good["x"][1:]}, "magnitude"),
        "version": ({**good, "v": 7}, "version"),
        "length": ({**good, "vz": good["vz"][:-1]}, "schema"),
    }


def _as_json(obj: dict) -> bytes:
    return msgspec.json.encode(obj)  # (NaN becomes null: JSON's closest, its checks say schema)


def _as_msgpack(obj: dict) -> bytes:
    return msgspec.msgpack.encode({k: np.asarray(v, dtype="<i8" if k == "ids" else "<f8").tobytes()
                                   if isinstance(v, list) else v for k, v in obj.items()})


def test_a_malformed_binary_batch_is_counted_and_dropped_as_json_would_be():
    keys = Keys("swarm/test-mp")
    ids, (pos, vel) = list(range(1, 6)), td.swarm(5, seed=4)
    for name, (obj, why) in _bad_cases(ids, pos, vel).items():
        inp = Inputs(keys, clock=lambda: 100.0)
        inp.offer(KIND_BATCH, keys.state_batch("src"), _as_msgpack(obj), rx=100.0)
        assert inp.drain() == 0, name
        assert dict(inp.dropped) == {why: 1} and inp.states.n == 0, name
        if name != "NaN":  # JSON cannot carry a NaN (msgspec writes null, a schema error)
            ref = Inputs(keys, clock=lambda: 100.0)
            ref.offer(KIND_BATCH, keys.state_batch("src"), _as_json(obj), rx=100.0)
            ref.drain()
            assert ref.dropped == inp.dropped, name
    for raw in (b"\x00\x01", b"\x92\x01\x02", _as_msgpack(_bad_cases(ids, pos, vel)["version"][0])[:-3]):
        inp = Inputs(keys, clock=lambda: 100.0)
        inp.offer(KIND_BATCH, keys.state_batch("src"), raw, rx=100.0)
        inp.drain()
        assert dict(inp.dropped) == {"encoding": 1}


# ----------------------------------------------------------------------------- the daemon over Zenoh
@pytest.mark.parametrize("form", ["json", "msgpack"])
def test_the_daemon_reads_a_binary_state_batch_and_puts_its_setpoints_in_the_chosen_form(sessions, form):  # noqa: F811
    sc = td.scenario_for_test()
    keys = Keys(sc.prefix)
    net = sessions()
    out = RawBatches(net, keys)
    clock = td.SettableClock()
    ids, (pos, vel) = list(range(1, 31)), td.swarm(30, seed=5)
    with GuidanceDaemon(sc, sessions(), clock=clock, publish="batch", batch_encoding=form, claim_timeout_s=0.2) as d:
        td.wait_subscribed(net, d)
        net.put(keys.state_batch("bridge-a"), wire.encode_batch(state_batch(time.time(), ids, pos, vel), "msgpack"),
                encoding=wire.encoding_of(wire.StateBatch, "msgpack"))
        td.World(net, keys).target(-1.0, 0.5, 0.2, 0.0)
        expect_within(lambda: td.received(d) == 2, what="batch and target")
        clock.t += 0.05
        r = d.tick_once()
        assert not d.inputs.dropped and r.law_ids.tolist() == ids
        q = freshness.dead_reckon(pos, vel, r.law_age_s, np.ones(len(ids), dtype=bool))
        expected = law.evaluate(q, np.array([-1.0, 0.5]), np.array([0.2, 0.0]), np.zeros((0, 5)), sc.law_params)
        assert set(expected.branch.tolist()) == {0, 1}  # non-vacuous: both branches
        enc, raw = out.of_tick(r.t)
        assert enc == wire.encoding_of(wire.SetpointBatch, form)
        assert wire.batch_form(raw) == form
        b = wire.decode_setpoint_batch(raw)
        assert b.ids.tolist() == ids and b.slot.tolist() == []
        np.testing.assert_array_equal(np.c_[b.vx, b.vy], expected.setpoints)
        np.testing.assert_array_equal(b.branch, expected.branch)
        if form == "msgpack":
            assert wire.batch_to_json(raw, wire.SetpointBatch) == wire.encode_setpoint_batch(
                r.t, r.ids, r.setpoints[:, 0], r.setpoints[:, 1], r.branch, r.input_age_s, r.slot)


def test_json_stays_the_default_and_a_bad_form_is_refused(sessions):  # noqa: F811
    sc = td.scenario_for_test()
    d = GuidanceDaemon(sc, sessions(), publish="batch", claim_timeout_s=0.2)
    assert d.batch_encoding == "json"
    with pytest.raises(ValueError, match="batch_encoding"):
        GuidanceDaemon(sc, sessions(), publish="batch", batch_encoding="cbor")


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_daemon_arguments(p)
    return p.parse_args(["paper-4.2a", *argv])


def test_the_command_takes_batch_encoding_only_with_batches(capsys):
    assert _args().batch_encoding is None and _args("--batch", "--batch-encoding", "msgpack").batch_encoding == "msgpack"
    with pytest.raises(SystemExit):
        _args("--batch", "--batch-encoding", "cbor")
    assert run_daemon(_args("--batch-encoding", "msgpack")) == 2  # per-UAV keys: JSON only
    assert "--batch-encoding" in capsys.readouterr().err
