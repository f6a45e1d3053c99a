"""The daemon's input store (guidance/daemon/ingest.py) fed in process, as its Zenoh callbacks feed it."""

from __future__ import annotations

import numpy as np

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.daemon.ingest import KIND_BATCH, KIND_STATE, MAX_PENDING_BATCHES, Inputs


def _batch(t: float, ids: list[int], x: float) -> bytes:
    n = len(ids)
    return wire.encode(wire.StateBatch(t=t, ids=ids, x=[x] * n, y=[0.0] * n, z=[0.0] * n,
                                       vx=[0.0] * n, vy=[0.0] * n, vz=[0.0] * n))


def test_partial_batches_from_one_source_all_land_in_arrival_order():
    """A bridge's batched states carry the UAVs of one pass of its loop each: two batches on the same key
    before a tick must both be taken (a single state on one key is superseded by the next; a batch is not)."""
    keys = Keys("swarm/test-ingest")
    key = keys.state_batch("bridge-a")
    inp = Inputs(keys, clock=lambda: 100.0)
    inp.offer(KIND_BATCH, key, _batch(99.90, [1, 2], 1.0), rx=100.0)
    inp.offer(KIND_BATCH, key, _batch(99.95, [3], 3.0), rx=100.0)
    inp.offer(KIND_BATCH, key, _batch(99.97, [2], 2.5), rx=100.0)  # UAV 2 again: the newer row wins
    assert inp.drain() == 3 and inp.superseded == 0 and not inp.dropped
    by_id = dict(zip(inp.states.ids.tolist(), inp.states.pos[:, 0].tolist()))
    assert by_id == {1: 1.0, 2: 2.5, 3: 3.0}
    # Single states keep their rule: the latest sample of a key supersedes the one before the tick.
    st = keys.state(7)
    inp.offer(KIND_STATE, st, wire.encode(wire.UavState(t=99.9, id=7, x=1.0, y=0.0, vx=0.0, vy=0.0)), rx=100.0)
    inp.offer(KIND_STATE, st, wire.encode(wire.UavState(t=99.95, id=7, x=2.0, y=0.0, vx=0.0, vy=0.0)), rx=100.0)
    assert inp.drain() == 1 and inp.superseded == 1
    assert inp.states.pos[inp.states.ids.tolist().index(7), 0] == 2.0


def test_pending_batches_are_bounded_and_the_oldest_are_counted_as_superseded():
    keys = Keys("swarm/test-ingest")
    inp = Inputs(keys, clock=lambda: 100.0)
    extra = 10
    for i in range(MAX_PENDING_BATCHES + extra):
        inp.offer(KIND_BATCH, keys.state_batch("bridge-a"), _batch(99.0 + i * 1e-3, [i + 1], float(i)), rx=100.0)
    assert inp.superseded == extra
    assert inp.drain() == MAX_PENDING_BATCHES
    assert sorted(inp.states.ids.tolist()) == list(range(extra + 1, MAX_PENDING_BATCHES + extra + 1))
    assert np.all(inp.states.pos[:, 0] == inp.states.ids - 1)
