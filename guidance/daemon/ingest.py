"""The daemon's inputs: the latest valid sample of every UAV, the target and each obstacle.

Zenoh callbacks only keep the raw payload and its receipt time; the tick decodes each
key's newest sample once (:meth:`Inputs.drain`), drops and counts malformed ones, and
stores the valid ones in column arrays. The choices are in docs/daemon.md ("Inputs").
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.daemon.freshness import QueueLateness

__all__ = ["Inputs", "StateTable", "KIND_STATE", "KIND_BATCH", "KIND_TARGET", "KIND_OBSTACLE"]

log = logging.getLogger("guidance.ingest")

KIND_STATE = "state"
KIND_BATCH = "states"
MAX_PENDING_BATCHES = 256  # state batches kept between two ticks (at 20 Hz, far more than a bridge sends)
KIND_TARGET = "target"
KIND_OBSTACLE = "obstacle"

# Malformed keys are logged once each; past this many distinct keys, once more in all.
_MAX_LOGGED_KEYS = 10_000
# A sample held back longer than this by a queue on the way is counted as "late" (metrics only).
LATE_COUNT_S = 0.1


class StateTable:
    """Latest valid state of every UAV heard of, as growable columns.

    ``ids[k]``, ``pos[k]`` (m), ``vel[k]`` (m/s), ``rx[k]`` (receipt time, s on the
    receiver's clock) and ``t[k]`` (the sample's own stamp, its sender's ``t``, which names
    the sample in a run log) describe slot k; ``slot`` maps a UAV id to its slot. Slots are
    never reused, so a restarted daemon and a running one agree on nothing but ids.
    """

    def __init__(self, capacity: int = 64) -> None:
        self.slot: dict[int, int] = {}
        self.n = 0
        self._ids = np.zeros(capacity, dtype=np.int64)
        self._pos = np.zeros((capacity, 2))
        self._vel = np.zeros((capacity, 2))
        self._rx = np.full(capacity, -np.inf)
        self._t = np.zeros(capacity)

    def _grow(self, need: int) -> None:
        cap = self._ids.shape[0]
        if need <= cap:
            return
        new = max(need, 2 * cap)
        self._ids = np.concatenate([self._ids, np.zeros(new - cap, dtype=np.int64)])
        self._pos = np.concatenate([self._pos, np.zeros((new - cap, 2))])
        self._vel = np.concatenate([self._vel, np.zeros((new - cap, 2))])
        self._rx = np.concatenate([self._rx, np.full(new - cap, -np.inf)])
        self._t = np.concatenate([self._t, np.zeros(new - cap)])

    def slots_for(self, ids: np.ndarray) -> np.ndarray:
        """Slots of ``ids``, creating slots for ids not seen before."""
        out = np.empty(ids.shape[0], dtype=np.int64)
        new = []
        for k, uav in enumerate(ids.tolist()):
            s = self.slot.get(uav)
            if s is None:
                s = self.slot[uav] = self.n + len(new)
                new.append(uav)
            out[k] = s
        if new:
            self._grow(self.n + len(new))
            self._ids[self.n : self.n + len(new)] = new
            self.n += len(new)
        return out

    def update(self, ids: np.ndarray, pos: np.ndarray, vel: np.ndarray, rx: float | np.ndarray,
               t: float | np.ndarray = 0.0) -> None:
        """Store rows (unique ids) received at ``rx``, stamped ``t``; a row older than the stored one is ignored."""
        self.update_slots(self.slots_for(ids), pos, vel, rx, t)

    def update_slots(self, slots: np.ndarray, pos: np.ndarray, vel: np.ndarray, rx: float | np.ndarray,
                     t: float | np.ndarray = 0.0) -> None:
        """Like :meth:`update`, for rows whose slots are known."""
        if np.ndim(rx) == 0:
            # One receipt time for every row (a batch): one comparison decides for all.
            # Rows are newer than what they replace unless a later sample of the same UAV
            # came by another key (rare): then fall back to row-wise selection.
            stored = self._rx[slots]
            if slots.shape[0] and stored.max() <= rx:
                self._pos[slots] = pos
                self._vel[slots] = vel
                self._rx[slots] = rx
                self._t[slots] = t
                return
        rx = np.broadcast_to(np.asarray(rx, dtype=np.float64), slots.shape)
        t = np.broadcast_to(np.asarray(t, dtype=np.float64), slots.shape)
        newer = self._rx[slots] <= rx
        slots = slots[newer]
        self._pos[slots] = pos[newer]
        self._vel[slots] = vel[newer]
        self._rx[slots] = rx[newer]
        self._t[slots] = t[newer]

    @property
    def ids(self) -> np.ndarray:
        return self._ids[: self.n]

    @property
    def pos(self) -> np.ndarray:
        return self._pos[: self.n]

    @property
    def vel(self) -> np.ndarray:
        return self._vel[: self.n]

    @property
    def rx(self) -> np.ndarray:
        return self._rx[: self.n]

    @property
    def t(self) -> np.ndarray:
        return self._t[: self.n]


@dataclass
class Latest:
    """One decoded sample and its receipt time (receiver's clock, s)."""

    payload: object
    rx: float


class Inputs:
    """Latest-sample store fed by Zenoh callbacks and drained by the tick.

    keys:  the wire key space (``Keys``) the samples come from.
    clock: the receiver's clock (s), read once per sample at receipt.
    """

    def __init__(self, keys: Keys, clock: Callable[[], float] = time.monotonic) -> None:
        self.keys = keys
        self.clock = clock
        self.states = StateTable()
        self.target: Latest | None = None
        self.obstacles: dict[str, Latest] = {}
        self.received: Counter[str] = Counter()  # samples per input kind
        self.dropped: Counter[str] = Counter()  # malformed, by reason
        self.superseded = 0  # overwritten before the tick read them
        self.decoded = 0
        # Receipt times are corrected for what a queue held back (freshness.QueueLateness): a
        # sample delivered late after a partition is judged by how old it is, not as fresh.
        self.lateness = QueueLateness()
        self.late = 0  # samples more than LATE_COUNT_S late
        self.late_max_s = 0.0
        self._pending: dict[tuple[str, str], tuple[bytes, float]] = {}
        self._pending_batches: deque[tuple[str, bytes, float]] = deque(maxlen=MAX_PENDING_BATCHES)
        self._lock = threading.Lock()
        self._batch_slots: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._logged_keys: set[str] = set()
        self._log_overflow = False

    # ------------------------------------------------------------------ callbacks
    # Each runs on the Zenoh receive thread: one clock read, one dict store, no decoding.
    # The lock is held for a dict store only; it keeps the tick's swap in drain() from
    # racing a store into the dict being decoded.
    def _store(self, kind: str, sample: object) -> None:
        self._put(kind, str(sample.key_expr), sample.payload.to_bytes(), self.clock())  # type: ignore[attr-defined]

    def _put(self, kind: str, key: str, raw: bytes, rx: float) -> None:
        if kind == KIND_BATCH:
            # Every batch is kept until the tick, in arrival order: a source may send part of its UAVs
            # in each (the bridge's batched states), so a later batch does not replace an earlier one.
            with self._lock:
                if len(self._pending_batches) == MAX_PENDING_BATCHES:
                    self.superseded += 1  # the oldest goes (a stalled tick must not grow this without bound)
                self._pending_batches.append((key, raw, rx))
                self.received[kind] += 1
            return
        k = (kind, key)
        with self._lock:
            if k in self._pending:
                self.superseded += 1
            self._pending[k] = (raw, rx)
            self.received[kind] += 1

    def on_state(self, sample: object) -> None:
        self._store(KIND_STATE, sample)

    def on_batch(self, sample: object) -> None:
        self._store(KIND_BATCH, sample)

    def on_target(self, sample: object) -> None:
        self._store(KIND_TARGET, sample)

    def on_obstacle(self, sample: object) -> None:
        self._store(KIND_OBSTACLE, sample)

    def offer(self, kind: str, key: str, payload: bytes, rx: float | None = None) -> None:
        """Store a raw sample as a callback would (for replay and in-process feeding)."""
        self._put(kind, key, bytes(payload), self.clock() if rx is None else rx)

    # ------------------------------------------------------------------ the tick's side
    def drain(self) -> int:
        """Decode every pending sample and keep the valid ones; return how many were valid."""
        with self._lock:
            pending, self._pending = self._pending, {}
            batches = list(self._pending_batches)
            self._pending_batches.clear()
        valid = 0
        # Single states are gathered and stored in one vectorised update; a row only
        # replaces one received earlier, so the order of keys here does not matter.
        ids: list[int] = []
        rows: list[tuple[float, float, float, float]] = []
        rxs: list[float] = []
        ts: list[float] = []
        last_chunk = self.keys.last_chunk
        WireError = wire.WireError
        state_keys: list[str] = []
        state_raws: list[bytes] = []
        state_rxs: list[float] = []
        items = [((KIND_BATCH, key), (raw, rx)) for key, raw, rx in batches]  # in arrival order
        items += pending.items()
        for (kind, key), (raw, rx) in items:
            try:
                if kind == KIND_STATE:  # decoded below, all at once (wire.decode_states: the checks in numpy)
                    state_keys.append(key)
                    state_raws.append(raw)
                    state_rxs.append(rx)
                    continue
                elif kind == KIND_BATCH:
                    self._take_batch(key, raw, rx)
                elif kind == KIND_TARGET:
                    tg = wire.decode(raw, wire.Target)
                    self.target = Latest(tg, self._received_at(key, rx, tg.t))
                else:
                    self._take_obstacle(key, raw, rx)
            except WireError as exc:
                self._drop(key, exc.reason, exc.detail)
                continue
            valid += 1
        for key, s, rx in zip(state_keys, wire.decode_states(state_raws), state_rxs):
            if isinstance(s, WireError):
                self._drop(key, s.reason, s.detail)
                continue
            if last_chunk(key) != str(s.id):
                self._drop(key, "key_mismatch", f"payload id {s.id} on key {key}")
                continue
            ids.append(s.id)
            rows.append((s.x, s.y, s.vx, s.vy))
            rxs.append(self._received_at(key, rx, s.t))
            ts.append(s.t)
            valid += 1
        if ids:
            cols = np.asarray(rows, dtype=np.float64)
            self.states.update(np.asarray(ids, dtype=np.int64), cols[:, 0:2], cols[:, 2:4], np.asarray(rxs),
                               np.asarray(ts))
        self.decoded += valid
        return valid

    def _received_at(self, key: str, rx: float, t: float) -> float:
        """The receipt time ``rx`` less the time a queue held the sample back (s, receiver's clock)."""
        late = self.lateness.lateness(key, rx, t)
        if late > LATE_COUNT_S:
            self.late += 1
            self.late_max_s = max(self.late_max_s, late)
        return rx - late

    def _take_batch(self, key: str, raw: bytes, rx: float) -> None:
        # = wire.decode(raw, StateBatch), checked in numpy; JSON or the binary form (msgpack), told
        # from the first byte (wire.batch_form): a binary batch's columns are views of raw (no copy)
        b = wire.decode_state_batch(raw)
        rx = self._received_at(key, rx, b.t)
        ids = b.ids
        # A source usually sends the same ids in the same order: reuse its checked slots.
        cached = self._batch_slots.get(key)
        if cached is not None and np.array_equal(cached[0], ids):
            slots = cached[1]
        else:
            if np.unique(ids).shape[0] != ids.shape[0]:
                raise wire.WireError("schema", "a state batch lists the same id twice")
            slots = self.states.slots_for(ids)
            if len(self._batch_slots) < 1024:
                self._batch_slots[key] = (ids.copy(), slots)  # (a binary batch's ids are a view of raw)
        pos = np.stack([b.x, b.y], axis=1)
        vel = np.stack([b.vx, b.vy], axis=1)
        self.states.update_slots(slots, pos.reshape(-1, 2), vel.reshape(-1, 2), rx, b.t)

    def _take_obstacle(self, key: str, raw: bytes, rx: float) -> None:
        o = wire.decode(raw, wire.ObstacleState)
        if self.keys.last_chunk(key) != o.name:
            raise wire.WireError("key_mismatch", f"obstacle name {o.name!r} on key {key}")
        self.obstacles[o.name] = Latest(o, self._received_at(key, rx, o.t))

    def _drop(self, key: str, reason: str, detail: str) -> None:
        with self._lock:
            self.dropped[reason] += 1
        if key in self._logged_keys:
            return
        if len(self._logged_keys) >= _MAX_LOGGED_KEYS:
            if not self._log_overflow:
                self._log_overflow = True
                log.warning("malformed payloads on more than %d keys; no longer logging new keys", _MAX_LOGGED_KEYS)
            return
        self._logged_keys.add(key)
        log.warning("dropped a malformed payload on %s (%s: %s); further ones on this key are only counted",
                    key, reason, detail[:200])

    def counters(self) -> dict[str, object]:
        """A consistent snapshot of the counters (safe from any thread)."""
        with self._lock:
            return {"received": dict(self.received), "dropped": dict(self.dropped),
                    "superseded": self.superseded, "decoded": self.decoded, "late": self.late,
                    "late_max_s": round(self.late_max_s, 3)}

    def forget_obstacle(self, name: str) -> None:
        self.obstacles.pop(name, None)
