"""The bridge's Zenoh side: states and statuses out, setpoints and guidance liveliness in.

Everything goes through ``guidance.contracts.wire`` (keys, payloads, encodings). Subscriber
callbacks only decode, validate and store the latest setpoint per UAV with its receipt
time on this process's monotonic clock (a slow callback would stall the whole session's
receive path); the bridge's loop reads them. Invalid payloads are dropped and counted by
reason; so are setpoints that decode but no guidance daemon would send (``absurd``: faster
than the vehicle can fly, or stamped far in the future), each reason logged once per key.

Fresh setpoints wake the bridge: a callback also notes the UAV id in a "fresh" set and,
if no wake-up is pending yet, writes one byte to a socketpair whose reading end
(``wake_fd()``) sits in the bridge's selector. The bridge thread then calls
``take_fresh()`` and forwards those UAVs' setpoints at once. The callbacks never touch a
MAVLink link.
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections import Counter

import zenoh

from guidance.contracts import wire
from guidance.contracts.keys import Keys

__all__ = ["ZenohIO", "SetpointIn", "absurd", "FUTURE_LIMIT_S", "SPEED_MARGIN"]

log = logging.getLogger("adapters.zenoh")
# A setpoint stamped (``t``, the sender's Unix time) more than this ahead of the bridge's clock is
# dropped: no daemon's clock is a day ahead, and staleness is judged on receipt anyway.
FUTURE_LIMIT_S = 86400.0
# A setpoint is absurd above this many times the vehicle's limit, not at it. The check is for what no
# daemon sends (garbage, a broken or hostile publisher), not the speed limit itself: the autopilot
# clamps to its own (PX4 MPC_XY_VEL_MAX, ArduPilot WPNAV_SPEED) and the stand-in to speed_max_mps.
# The law saturates at law.v_max <= speed_max_mps (checked at scenario load), and a saturated
# setpoint at v_max == speed_max_mps comes out of the float/wire rounding a hair over it: it must
# fly, not be dropped. 1.5 leaves room for that and still drops the setpoints no swarm flies.
SPEED_MARGIN = 1.5


def absurd(vx: float, vy: float, t: float, max_speed_mps: float, now: float) -> str | None:
    """Why a decoded setpoint is one no daemon sends ("speed", "future"), or None.

    vx, vy: m/s (swarm frame); t: its stamp and ``now`` the bridge's clock, Unix s; max_speed_mps:
    the vehicle's limit (the scenario's ``kinematics.speed_max_mps``; the law saturates its
    setpoints at ``law.v_max``, at most that): faster than ``SPEED_MARGIN`` times it is "speed".
    """
    limit = SPEED_MARGIN * max_speed_mps
    if vx * vx + vy * vy > limit * limit:
        return "speed"
    if t - now > FUTURE_LIMIT_S:
        return "future"
    return None


STATE_BATCH_HOLD_S = 0.005  # batched states: the longest the first of a batch waits for the others (s)


class SetpointIn:
    """A received planar setpoint: swarm-frame velocity (m/s) and its receipt time (monotonic s).

    ``rx`` is what staleness is judged on: the bridge lowers it by the time a queue held the
    sample back (``Bridge._judge``); ``received`` stays the receipt itself (for the forward-delay metric).
    """

    __slots__ = ("vx", "vy", "rx", "t", "branch", "received")

    def __init__(self, vx: float, vy: float, rx: float, t: float, branch: str) -> None:
        self.vx, self.vy, self.rx, self.t, self.branch = vx, vy, rx, t, branch
        self.received = rx


class ZenohIO:
    """One session's publishers and subscribers for the UAVs this bridge serves."""

    def __init__(self, session: zenoh.Session, prefix: str, ids: list[int],
                 max_speed_mps: float = wire.MAX_SPEED_MPS, state_batch_source: str | None = None) -> None:
        """max_speed_mps: the vehicle's limit (m/s, horizontal); setpoints over ``SPEED_MARGIN`` times it are absurd.
        state_batch_source: publish states as ``StateBatch``es on ``states/{source}`` (:meth:`flush_states`)
        instead of one ``UavState`` per UAV on ``state/{id}``."""
        self.session = session
        self.max_speed_mps = max_speed_mps
        self._logged: set[tuple[str, str]] = set()  # (reason, key) of each absurd setpoint logged
        self.keys = Keys(prefix)
        self.ids = set(ids)
        self.setpoints: dict[int, SetpointIn] = {}
        self.drops: Counter[str] = Counter()
        self.received = 0
        self.guidance_tokens: set[str] = set()
        self.guidance_seen = False
        self._lock = threading.Lock()
        # Fresh setpoints since the bridge last looked, and the wake-up that tells it.
        self._fresh: set[int] = set()
        self._wake_pending = False
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        state_enc = zenoh.Encoding(wire.encoding_of(wire.UavState))
        status_enc = zenoh.Encoding(wire.encoding_of(wire.VehicleStatus))
        # One publisher per UAV, or (batched states) one for the batches and the states held for them.
        if state_batch_source is None:
            self._state_pub = {i: session.declare_publisher(self.keys.state(i), encoding=state_enc) for i in ids}
            self._batch_pub = None
        else:
            self._state_pub = {}
            self._batch_pub = session.declare_publisher(self.keys.state_batch(state_batch_source),
                                                        encoding=zenoh.Encoding(wire.encoding_of(wire.StateBatch)))
        self._batched: dict[int, wire.UavState] = {}
        self._held_since = 0.0  # monotonic time the first held state was held (its stamp is its telemetry's arrival)
        self._status_pub = {
            i: session.declare_publisher(self.keys.status(i), encoding=status_enc,
                                         congestion_control=zenoh.CongestionControl.BLOCK)
            for i in ids
        }
        self._metrics_enc = zenoh.Encoding(wire.encoding_of(wire.Metrics))
        self._tokens: dict[int, object] = {}
        self._subs = [
            session.declare_subscriber(self.keys.setpoint("*"), self._on_setpoint),
            session.declare_subscriber(self.keys.setpoint_batch("*"), self._on_batch),
            session.liveliness().declare_subscriber(self.keys.alive_guidance("*"), self._on_guidance, history=True),
        ]

    # ------------------------------------------------------------------ in (Zenoh's threads)
    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        rx = time.monotonic()
        try:
            sp = wire.decode_setpoint(sample.payload.to_bytes())  # = wire.decode(..., Setpoint), the valid case inline
        except wire.WireError as exc:
            self.drops[exc.reason] += 1
            return
        if str(sp.id) != self.keys.last_chunk(str(sample.key_expr)):
            self.drops["key_id"] += 1
            return
        if sp.id not in self.ids:
            return
        why = absurd(sp.vx, sp.vy, sp.t, self.max_speed_mps, time.time())
        if why:
            self._absurd(why, str(sample.key_expr), f"vx {sp.vx:g} vy {sp.vy:g} m/s, t {sp.t:.3f}")
            return
        self.received += 1
        self.setpoints[sp.id] = SetpointIn(sp.vx, sp.vy, rx, sp.t, sp.branch)
        self._note_fresh((sp.id,))

    def _on_batch(self, sample: zenoh.Sample) -> None:
        rx = time.monotonic()
        try:
            # = wire.decode(..., SetpointBatch) as columns, JSON or the binary form (msgpack), told from the first byte
            b = wire.decode_setpoint_batch(sample.payload.to_bytes())
        except wire.WireError as exc:
            self.drops[exc.reason] += 1
            return
        mine = []
        now = time.time()
        t, vxs, vys, branches = b.t, b.vx.tolist(), b.vy.tolist(), b.branch.tolist()
        for i, uid in enumerate(b.ids.tolist()):
            if uid in self.ids:
                why = absurd(vxs[i], vys[i], t, self.max_speed_mps, now)
                if why:
                    self._absurd(why, str(sample.key_expr), f"UAV {uid} vx {vxs[i]:g} vy {vys[i]:g} m/s, t {t:.3f}")
                    continue
                self.received += 1
                self.setpoints[uid] = SetpointIn(vxs[i], vys[i], rx, t, wire.BRANCH_NAMES[branches[i]])
                mine.append(uid)
        if mine:
            self._note_fresh(mine)

    def _absurd(self, why: str, key: str, what: str) -> None:
        """Count a dropped absurd setpoint by reason; log the first of each reason per key."""
        self.drops[f"absurd_{why}"] += 1
        if (why, key) not in self._logged:
            self._logged.add((why, key))
            limit = (f"beyond {SPEED_MARGIN:g} x {self.max_speed_mps:g} m/s" if why == "speed"
                     else f"more than {FUTURE_LIMIT_S:g} s ahead of this clock")
            log.warning("%s: setpoint dropped (%s %s; further ones only counted, drops.absurd_%s)", key, what, limit, why)

    def _note_fresh(self, ids) -> None:
        """Mark ``ids`` fresh; wake the bridge thread unless a wake-up is already on its way."""
        with self._lock:
            self._fresh.update(ids)
            wake = not self._wake_pending
            self._wake_pending = True
        if wake:
            try:
                self._wake_w.send(b"\0")
            except (BlockingIOError, OSError):  # buffer full (a wake-up is queued anyway) or closed
                pass

    def _on_guidance(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.guidance_tokens.add(key)
                self.guidance_seen = True
                log.info("guidance up: %s", key)
            else:
                self.guidance_tokens.discard(key)
                log.warning("guidance token gone: %s (%d left)", key, len(self.guidance_tokens))

    def guidance_alive(self) -> bool | None:
        """True while a guidance token is declared, False once all are gone, None if none was ever seen."""
        if not self.guidance_seen:
            return None
        return bool(self.guidance_tokens)

    # ------------------------------------------------------------------ wake-ups (the bridge's thread)
    def wake_fd(self) -> int:
        """A descriptor that turns readable when a fresh setpoint arrived (for the bridge's selector)."""
        return self._wake_r.fileno()

    def fresh_pending(self) -> bool:
        """True when a wake-up is pending (cheap: one attribute read, for polling inside a long loop)."""
        return self._wake_pending

    def take_fresh(self) -> set[int]:
        """The UAV ids with a setpoint received since the last call; clears the wake-up.

        The socket is drained before the set is taken, so an id noted after the take always
        comes with a new wake-up byte (never lost; at worst one spurious wake-up).
        """
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError, OSError):
            pass
        with self._lock:
            fresh, self._fresh = self._fresh, set()
            self._wake_pending = False
        return fresh

    # ------------------------------------------------------------------ out (the bridge's thread)
    def publish_state(self, state: wire.UavState) -> None:
        """Publish one UAV's state now, or, with batched states, hold it for :meth:`flush_states`."""
        if self._batch_pub is None:
            self._state_pub[state.id].put(wire.encode(state))
        else:
            held = self._batched
            now = time.monotonic()
            if not held:
                self._held_since = now
            held[state.id] = state  # a newer one of the same UAV replaces it
            if now - self._held_since >= STATE_BATCH_HOLD_S:  # a long pass (many vehicles) must not age them
                self.flush_states()

    def flush_states(self) -> int:
        """With batched states: publish the held ones as one ``StateBatch`` and return how many it had.

        The batch carries only the UAVs that reported since the last flush (a receiver keeps the
        other rows); its ``t`` is the oldest of their stamps, so no state is judged younger than it is.
        A state held ``STATE_BATCH_HOLD_S`` flushes the batch by itself, however long the pass.
        """
        held = self._batched
        if not held:
            return 0
        self._batched = {}
        states = list(held.values())
        self._batch_pub.put(wire.encode(wire.StateBatch(
            t=min(s.t for s in states), ids=[s.id for s in states],
            x=[s.x for s in states], y=[s.y for s in states], z=[s.z for s in states],
            vx=[s.vx for s in states], vy=[s.vy for s in states], vz=[s.vz for s in states])))
        return len(states)

    def publish_status(self, status: wire.VehicleStatus) -> None:
        self._status_pub[status.id].put(wire.encode(status))

    def publish_metrics(self, name: str, values: dict) -> None:
        m = wire.Metrics(t=time.time(), part="bridge", values=values)
        self.session.put(self.keys.metrics("bridge", name), wire.encode(m), encoding=self._metrics_enc)

    def declare_alive(self, uav_id: int) -> None:
        if uav_id not in self._tokens:
            self._tokens[uav_id] = self.session.liveliness().declare_token(self.keys.alive_uav(uav_id))

    def drop_alive(self, uav_id: int) -> None:
        token = self._tokens.pop(uav_id, None)
        if token is not None:
            token.undeclare()

    def close(self) -> None:
        for uid in list(self._tokens):
            self.drop_alive(uid)
        for s in self._subs:
            s.undeclare()
        pubs = [*self._state_pub.values(), *self._status_pub.values(), *([self._batch_pub] if self._batch_pub else [])]
        for p in pubs:
            p.undeclare()
        self._subs = []
        self._wake_w.close()
        self._wake_r.close()
