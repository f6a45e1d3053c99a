"""The Zenoh payloads: versioned msgspec schemas, encode, and validated decode.

Payloads are JSON objects put with the encoding ``application/json;swarm-guidance/<kind>/<v>``;
the batches may also travel in a binary form, msgpack with raw little-endian columns
(``application/msgpack;swarm-guidance/<kind>/<v>``, "binary batches" below); units are metres,
m/s and seconds in the swarm frame. The keys they travel on are in
:mod:`guidance.contracts.keys`; the key space and payload table is in docs/architecture.md.
Every payload's JSON Schema is published in schemas/ (:func:`schema_files`, checked by a test)
and described, field by field, in docs/wire-format.md.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from typing import Annotated, Literal, NamedTuple, TypeVar, get_args

import msgspec
import numpy as np

from guidance import law

__all__ = [
    "WireError",
    "UavState",
    "Setpoint",
    "StateBatch",
    "SetpointBatch",
    "TickInputs",
    "Target",
    "ObstacleState",
    "VehicleStatus",
    "WorldStatus",
    "Metrics",
    "encode",
    "decode",
    "encoding_of",
    "StateColumns",
    "decode_state_batch",
    "SetpointColumns",
    "decode_setpoint_batch",
    "encode_setpoint_batch",
    "encode_batch",
    "batch_form",
    "batch_to_json",
    "BATCH_FORMS",
    "encode_setpoints",
    "decode_states",
    "decode_setpoint",
    "MAX_POSITION_M",
    "MAX_SPEED_MPS",
    "HOLD",
    "BRANCH_NAMES",
    "BRANCH_CODES",
]

# Beyond these a payload is "absurd" and dropped: a sign of a unit or frame bug upstream.
# A setpoint's branch: the law's two (codes law.TRACKING, law.REPELLING) and the daemon's
# zero-velocity hold. SetpointBatch carries the code, Setpoint the name.
HOLD = 2
BRANCH_NAMES: tuple[str, ...] = (*law.BRANCH_NAMES, "hold")
BRANCH_CODES: dict[str, int] = {name: code for code, name in enumerate(BRANCH_NAMES)}
Branch = Literal["tracking", "repelling", "hold"]
assert BRANCH_NAMES == Branch.__args__  # the schema's Literal and the codes name the same branches

MAX_POSITION_M = 1.0e7  # m, about the Earth's diameter
MAX_SPEED_MPS = 1.0e3  # m/s, Mach 3
MAX_RADIUS_M = 1.0e6

Id = Annotated[int, msgspec.Meta(ge=0, le=2**31 - 1)]
Name = Annotated[str, msgspec.Meta(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]
_SLOT_MAX = 2**31 - 1
Slot = Annotated[int, msgspec.Meta(ge=-1, le=_SLOT_MAX)]  # a lattice slot (mode "slots"), -1 none


class WireError(ValueError):
    """A payload that fails decoding; ``reason`` is a short category for counters."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def _getter(names: tuple[str, ...]) -> Callable[[object], tuple]:
    """A C-level getter of ``names`` that always returns a tuple (attrgetter returns a bare value for one name)."""
    if len(names) == 1:
        one = operator.attrgetter(names[0])
        return lambda obj: (one(obj),)
    return operator.attrgetter(*names)


_fast_bounds: dict[tuple[type, tuple[str, ...], tuple[str, ...]], tuple] = {}


def _float_fields(cls: type) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Names of the fields declared ``float``, and of those declared ``float | None``."""
    fields = msgspec.structs.fields(cls)
    return (tuple(f.name for f in fields if f.type is float),
            tuple(f.name for f in fields if f.type is not float and float in get_args(f.type)))


def _bounded(obj: msgspec.Struct, positions: tuple[str, ...], speeds: tuple[str, ...]) -> None:
    # Fast path, the usual valid payload: C-level map/max over attrgetter tuples. It runs on every
    # decode and construction (at N = 100, 100 states and 100 setpoints a tick in the daemon, 100
    # setpoints in the bridge). A bad value falls through to the walk below, which names the field.
    key = (type(obj), positions, speeds)
    fast = _fast_bounds.get(key)
    if fast is None:
        required, optional = _float_fields(type(obj))
        fast = _fast_bounds[key] = (_getter(required), optional, _getter(positions) if positions else None,
                                    _getter(speeds) if speeds else None)
    floats, optional, pos, spd = fast
    isfinite = math.isfinite
    ok = all(map(isfinite, floats(obj)))
    for name in optional:
        v = getattr(obj, name)
        ok = ok and (v is None or isfinite(v))
    if (ok and (pos is None or max(map(abs, pos(obj))) <= MAX_POSITION_M)
            and (spd is None or max(map(abs, spd(obj))) <= MAX_SPEED_MPS)):
        return
    for name in obj.__struct_fields__:
        value = getattr(obj, name)
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError(f"non_finite: `{name}` is {value}")
    for name in positions:
        if abs(getattr(obj, name)) > MAX_POSITION_M:
            raise ValueError(f"magnitude: `{name}` beyond {MAX_POSITION_M:g} m")
    for name in speeds:
        if abs(getattr(obj, name)) > MAX_SPEED_MPS:
            raise ValueError(f"magnitude: `{name}` beyond {MAX_SPEED_MPS:g} m/s")


class _Payload(msgspec.Struct, kw_only=True, forbid_unknown_fields=False):
    """Base of every payload: version and sender time (Unix s)."""

    v: int = 1
    t: float

    KIND = ""
    VERSION = 1

    def __post_init__(self) -> None:
        if self.v != self.VERSION:
            raise ValueError(f"version: {self.KIND} v{self.v} is not understood (this build reads v{self.VERSION})")
        if not math.isfinite(self.t):
            raise ValueError(f"non_finite: `t` is {self.t}")


class UavState(_Payload, kw_only=True):
    """One UAV's state in the swarm frame (m, m/s; z down), from its adapter."""

    KIND = "state"
    id: Id
    x: float
    y: float
    z: float = 0.0
    vx: float
    vy: float
    vz: float = 0.0
    mode: str = ""
    armed: bool = False
    rx_t: float | None = None  # when the adapter received the telemetry (Unix s)

    def __post_init__(self) -> None:
        super().__post_init__()
        _bounded(self, ("x", "y", "z"), ("vx", "vy", "vz"))


class Setpoint(_Payload, kw_only=True):
    """One UAV's planar velocity setpoint (m/s, swarm frame) from the daemon's tick ``t``.

    branch: the law's branch ("tracking", "repelling"), or "hold" when the daemon commands
    zero velocity for a reason (``reason``, e.g. "target stale").
    input_age_s: age at the tick of the oldest input used (state, target, obstacles), s.
    slot: mode "slots" (docs/swarm-modes.md), the lattice slot the UAV tracks; -1 (absent) otherwise.
    """

    KIND = "setpoint"
    id: Id
    vx: float
    vy: float
    branch: Branch
    input_age_s: float = 0.0
    reason: str = ""
    slot: Slot = -1

    def __post_init__(self) -> None:
        super().__post_init__()
        _bounded(self, (), ("vx", "vy", "input_age_s"))


class Target(_Payload, kw_only=True):
    """The target's position and velocity; ``st`` is the scenario clock, if there is one."""

    KIND = "target"
    x: float
    y: float
    vx: float
    vy: float
    st: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _bounded(self, ("x", "y"), ("vx", "vy"))


class ObstacleState(_Payload, kw_only=True):
    """A circular obstacle: centre, velocity and radius (m, m/s)."""

    KIND = "obstacle"
    name: Name
    x: float
    y: float
    vx: float
    vy: float
    radius: Annotated[float, msgspec.Meta(ge=0)]
    st: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        _bounded(self, ("x", "y"), ("vx", "vy"))
        if self.radius > MAX_RADIUS_M:
            raise ValueError(f"magnitude: `radius` beyond {MAX_RADIUS_M:g} m")


class _Columns(_Payload, kw_only=True):
    ids: list[Id]

    def _check_columns(self, names: tuple[str, ...], positions: tuple[str, ...], speeds: tuple[str, ...]) -> None:
        n = len(self.ids)
        for name in names:
            col = getattr(self, name)
            if len(col) != n:
                raise ValueError(f"schema: column `{name}` has {len(col)} values for {n} ids")
            if not all(map(math.isfinite, col)):  # map/max run in C: a 10,000-row batch is checked in ~1 ms
                raise ValueError(f"non_finite: column `{name}`")
            limit = MAX_POSITION_M if name in positions else MAX_SPEED_MPS if name in speeds else math.inf
            if col and max(map(abs, col)) > limit:
                raise ValueError(f"magnitude: column `{name}` beyond {limit:g}")


class StateBatch(_Columns, kw_only=True):
    """Many UAV states in one message, as columns (same units as UavState)."""

    KIND = "state-batch"
    x: list[float]
    y: list[float]
    z: list[float]
    vx: list[float]
    vy: list[float]
    vz: list[float]

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_columns(("x", "y", "z", "vx", "vy", "vz"), ("x", "y", "z"), ("vx", "vy", "vz"))


class SetpointBatch(_Columns, kw_only=True):
    """A shard's setpoints in one message; branch per UAV is 0 tracking, 1 repelling, 2 hold.

    slot: mode "slots" (docs/swarm-modes.md), the lattice slot each UAV tracks, one per id
    (-1 none), as ``Setpoint.slot``; empty (absent) otherwise: no UAV has a slot.
    """

    KIND = "setpoint-batch"
    vx: list[float]
    vy: list[float]
    branch: list[Annotated[int, msgspec.Meta(ge=0, le=2)]]
    input_age_s: list[float]
    slot: list[Slot] = msgspec.field(default_factory=list)

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_columns(("vx", "vy", "input_age_s"), (), ("vx", "vy"))
        if len(self.branch) != len(self.ids):
            raise ValueError("schema: column `branch` length differs from `ids`")
        if self.slot:
            _check_slots(len(self.slot), len(self.ids), min(self.slot), max(self.slot))


def _check_slots(count: int, n: int, low: int, high: int) -> None:
    """SetpointBatch's check of a non-empty ``slot`` column (decode has checked each value's range already)."""
    if count != n:
        raise ValueError(f"schema: column `slot` has {count} values for {n} ids (one per id, or none)")
    if low < -1 or high > _SLOT_MAX:
        raise ValueError(f"schema: column `slot` holds a slot outside -1 to {_SLOT_MAX}")


class TickInputs(_Payload, kw_only=True):
    """Which input samples one daemon tick used, so that ``check`` can select exactly those.

    Put by a daemon shard once per tick on ``{prefix}/inputs/{shard}``, right after the
    tick's setpoints. ``t`` is the tick time, the ``t`` of that tick's setpoints. Every
    other time here is a sample's own ``t`` (its sender's stamp), which names the sample in
    a log; JSON floats round-trip exactly, so stamps compare with ``==``. Ages are the
    receiver's (the daemon's clock), used for dead reckoning.

    id_runs:   the UAVs in the law's computation, in the law's row order, as runs of
               consecutive ids: ``[first, count, first, count, ...]`` lists ``first``,
               ``first + 1``, ... ``first + count - 1`` (a batch of ids 1..10,000 is
               ``[1, 10000]``).
    state_t, state_n: the stamps of the states used, run-length coded in that same order:
               the next ``state_n[k]`` UAVs used samples stamped ``state_t[k]``.
    state_age_s: the dead-reckoning age (s) of each run of ``state_t``/``state_n``: every state
               is carried to the tick, position = x + vx * age (a run is split where the age
               changes; a batch is one run). Empty in logs of daemons from before: then only
               the ``extrapolated`` rows were dead-reckoned.
    extrapolated, extrapolated_age_s: the UAVs whose state was stale (stale_s < age <= 2
               stale_s) or dropped and kept as a neighbour (age 2 stale_s), and the age used.
    target_t:  the stamp of the target sample used; None when the tick held (``reason``).
    obstacles, obstacle_t, obstacle_age_s: the obstacles in the law's row order, the stamp
               of each sample used, and the dead-reckoning age used: every obstacle is carried
               to the tick, position = x + vx * age (daemons from before carried only stale
               ones, and recorded 0 for the others).
    slot_previous, slot_resolve: mode "slots", the assigner's state the tick started from: each
               UAV's slot at the last tick in the law's row order (-1 none), and whether the
               assignment was due to be solved again (``guidance.modes.SlotAssigner``). Empty
               in other modes.
    """

    KIND = "tick-inputs"
    shard: str
    id_runs: list[Annotated[int, msgspec.Meta(ge=0, le=2**31 - 1)]]
    state_t: list[float]
    state_n: list[Annotated[int, msgspec.Meta(ge=1)]]
    state_age_s: list[float] = msgspec.field(default_factory=list)
    extrapolated: list[Id] = msgspec.field(default_factory=list)
    extrapolated_age_s: list[float] = msgspec.field(default_factory=list)
    target_t: float | None = None
    reason: str = ""
    obstacles: list[Name] = msgspec.field(default_factory=list)
    obstacle_t: list[float] = msgspec.field(default_factory=list)
    obstacle_age_s: list[float] = msgspec.field(default_factory=list)
    slot_previous: list[Annotated[int, msgspec.Meta(ge=-1, le=2**31 - 1)]] = msgspec.field(default_factory=list)
    slot_resolve: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        runs = self.id_runs
        if len(runs) % 2:
            raise ValueError("schema: `id_runs` must hold (first, count) pairs")
        firsts, counts = runs[0::2], runs[1::2]  # min/max run in C: 10,000 runs are checked in ~0.2 ms
        if counts and (min(counts) < 1 or (max(firsts) + max(counts) > 2**31
                                           and max(map(operator.add, firsts, counts)) > 2**31)):
            raise ValueError("schema: `id_runs` has an empty run or an id out of range")
        if len(self.state_t) != len(self.state_n) or sum(self.state_n) != sum(counts):
            raise ValueError("schema: `state_t`/`state_n` do not cover the ids")
        if self.state_age_s and len(self.state_age_s) != len(self.state_t):
            raise ValueError("schema: `state_age_s` differs in length from `state_t`")
        if self.slot_previous and len(self.slot_previous) != sum(counts):
            raise ValueError("schema: `slot_previous` does not cover the ids")
        if len(self.extrapolated) != len(self.extrapolated_age_s):
            raise ValueError("schema: `extrapolated_age_s` length differs from `extrapolated`")
        if not (len(self.obstacles) == len(self.obstacle_t) == len(self.obstacle_age_s)):
            raise ValueError("schema: obstacle columns differ in length")
        for name in ("state_t", "state_age_s", "extrapolated_age_s", "obstacle_t", "obstacle_age_s"):
            if not all(map(math.isfinite, getattr(self, name))):
                raise ValueError(f"non_finite: column `{name}`")
        if self.target_t is not None and not math.isfinite(self.target_t):
            raise ValueError("non_finite: `target_t`")

    def ids(self) -> list[int]:
        """The UAV ids in the law's row order (``id_runs`` expanded)."""
        out: list[int] = []
        runs = self.id_runs
        for first, count in zip(runs[0::2], runs[1::2]):
            out.extend(range(first, first + count))
        return out

    def stamps(self) -> list[float]:
        """The state stamp of each UAV of :meth:`ids` (``state_t`` expanded)."""
        out: list[float] = []
        for t, n in zip(self.state_t, self.state_n):
            out.extend([t] * n)
        return out

    def ages(self) -> list[float] | None:
        """The dead-reckoning age of each UAV of :meth:`ids` (``state_age_s`` expanded); None if not recorded."""
        if not self.state_age_s:
            return None
        out: list[float] = []
        for a, n in zip(self.state_age_s, self.state_n):
            out.extend([a] * n)
        return out


class VehicleStatus(_Payload, kw_only=True):
    """An adapter's lifecycle phase for one vehicle (see docs/bridge.md)."""

    KIND = "status"
    id: Id
    phase: str
    detail: str = ""
    mode: str = ""
    armed: bool = False


class WorldStatus(_Payload, kw_only=True):
    """The world's clock: scenario time ``st`` (s), and whether it is running or held at 0."""

    KIND = "world"
    st: float
    running: bool
    duration_s: float


class Metrics(_Payload, kw_only=True):
    """Free-form numeric metrics of a part (counters, tick times in s)."""

    KIND = "metrics"
    part: str
    values: dict[str, float | int | str | dict[str, int]]


P = TypeVar("P", bound=_Payload)

_encoder = msgspec.json.Encoder()
_decoders: dict[type, msgspec.json.Decoder] = {}


def encode(payload: _Payload) -> bytes:
    """JSON bytes of a payload (a batch's binary form: :func:`encode_batch`)."""
    return _encoder.encode(payload)


# A batch (StateBatch, SetpointBatch) travels as JSON (the default) or in a binary form: a msgpack
# map whose columns are raw little-endian numpy bytes (docs/wire-format.md, "Binary batches").
BATCH_FORMS = ("json", "msgpack")


def encoding_of(kind: type[_Payload], form: str = "json") -> str:
    """The Zenoh encoding string a payload type is put with; ``form`` "msgpack": a batch's binary form."""
    if form == "msgpack" and kind in (StateBatch, SetpointBatch):
        return f"application/msgpack;swarm-guidance/{kind.KIND}/{kind.VERSION}"
    if form != "json":
        raise ValueError(f"form: {kind.__name__} travels as 'json' only, not {form!r}")
    return f"application/json;swarm-guidance/{kind.KIND}/{kind.VERSION}"


def decode(data: bytes | bytearray | memoryview, kind: type[P]) -> P:
    """Decode and validate one payload; raise WireError with a reason for counters.

    Reasons: ``encoding`` (not JSON), ``schema`` (missing or mistyped field), ``non_finite``,
    ``magnitude``, ``version``.
    """
    dec = _decoders.get(kind)
    if dec is None:
        dec = _decoders[kind] = msgspec.json.Decoder(kind)
    return _decode_with(dec, data)


def _decode_with(dec: msgspec.json.Decoder | msgspec.msgpack.Decoder, data: bytes | bytearray | memoryview):  # noqa: ANN202
    """``dec.decode(data)``, msgspec's errors raised as WireError with the reason they name."""
    try:
        return dec.decode(data)
    except msgspec.ValidationError as exc:
        text = str(exc)
        for reason in ("non_finite", "magnitude", "version", "schema"):
            if text.startswith(reason + ": "):
                return _raise(reason, text[len(reason) + 2 :])
        return _raise("schema", text)
    except msgspec.DecodeError as exc:
        return _raise("encoding", str(exc))
    except RecursionError:  # msgspec skips unknown fields recursively: deep nesting raises this
        return _raise("encoding", "nesting too deep")



# ----------------------------------------------------------------------------- batch fast paths
# A 10,000-row batch validated in Python (StateBatch.__post_init__: map/max over lists) costs
# ~10 ms a message; these decode and encode the same bytes with the same checks in numpy.
class _StateBatchLists(msgspec.Struct, kw_only=True, forbid_unknown_fields=False):
    """StateBatch's fields and types without its Python checks (done in numpy by decode_state_batch)."""

    v: int = 1
    t: float
    ids: list[Id]
    x: list[float]
    y: list[float]
    z: list[float]
    vx: list[float]
    vy: list[float]
    vz: list[float]


class StateColumns(NamedTuple):
    """A validated StateBatch as numpy columns: ids (N,) int64, the rest (N,) float64."""

    t: float
    ids: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    vz: np.ndarray


def _check_array(name: str, col: list | np.ndarray, n: int, limit: float) -> np.ndarray:
    if len(col) != n:
        _raise("schema", f"column `{name}` has {len(col)} values for {n} ids")
    a = np.asarray(col, dtype=np.float64)
    if not np.isfinite(a).all():
        _raise("non_finite", f"column `{name}`")
    if n and np.abs(a).max() > limit:
        _raise("magnitude", f"column `{name}` beyond {limit:g}")
    return a


def decode_state_batch(data: bytes | bytearray | memoryview) -> StateColumns:
    """``decode(data, StateBatch)`` as numpy columns: the same checks, in the same order, and
    the same WireError reasons and details, at a fraction of the cost for large batches.

    Either form (:func:`batch_form`): a binary batch is read by :func:`_decode_state_batch_msgpack`,
    its columns views of ``data`` (zero-copy, read-only), with the same checks and reasons."""
    if batch_form(data) == "msgpack":
        return _decode_state_batch_msgpack(data)
    b = decode(data, _StateBatchLists)
    if b.v != StateBatch.VERSION:
        _raise("version", f"{StateBatch.KIND} v{b.v} is not understood (this build reads v{StateBatch.VERSION})")
    if not math.isfinite(b.t):
        _raise("non_finite", f"`t` is {b.t}")
    n = len(b.ids)
    cols = [_check_array(name, getattr(b, name), n, MAX_POSITION_M if name in ("x", "y", "z") else MAX_SPEED_MPS)
            for name in ("x", "y", "z", "vx", "vy", "vz")]
    return StateColumns(b.t, np.array(b.ids, dtype=np.int64), *cols)


class _SetpointBatchLists(msgspec.Struct, kw_only=True):
    """SetpointBatch's fields in its order, without its Python checks: encodes to the same bytes."""

    v: int = 1
    t: float
    ids: list[int]
    vx: list[float]
    vy: list[float]
    branch: list[int]
    input_age_s: list[float]
    slot: list[int]


def encode_setpoint_batch(t: float, ids: np.ndarray, vx: np.ndarray, vy: np.ndarray, branch: np.ndarray,
                          input_age_s: np.ndarray, slot: np.ndarray | None = None, form: str = "json") -> bytes:
    """The bytes of ``encode(SetpointBatch(t=t, ids=..., ..., slot=...))`` from numpy columns
    (``form`` "msgpack": of ``encode_batch(SetpointBatch(...), "msgpack")``, the binary form).

    ``slot``: mode "slots", each row's slot (integers, -1 none); None or empty: no slots (``slot`` []).
    Checked as SetpointBatch checks them (same ValueError): lengths, finite values, speeds, slots.
    """
    vx, vy, input_age_s = _setpoint_columns(t, ids, vx, vy, branch, input_age_s)
    sl = np.zeros(0, dtype=np.int64)
    if slot is not None:
        sl = np.asarray(slot)
        if sl.ndim != 1 or (sl.size and not np.issubdtype(sl.dtype, np.integer)):
            raise ValueError("schema: column `slot` must be one integer per id")
        if sl.size:
            _check_slots(sl.shape[0], len(ids), int(sl.min()), int(sl.max()))
    if form == "msgpack":
        return _encode_setpoint_batch_msgpack(t, ids, vx, vy, branch, input_age_s, sl)
    if form != "json":
        raise ValueError(f"form: expected one of {BATCH_FORMS}, got {form!r}")
    slots: list[int] = sl.tolist()
    return _encoder.encode(_SetpointBatchLists(
        v=SetpointBatch.VERSION, t=float(t), ids=np.asarray(ids).tolist(), vx=vx.tolist(), vy=vy.tolist(),
        branch=np.asarray(branch).tolist(), input_age_s=input_age_s.tolist(), slot=slots))


def _setpoint_columns(t: float, ids: np.ndarray, vx: np.ndarray, vy: np.ndarray, branch: np.ndarray,
                      input_age_s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """vx, vy, input_age_s as float64 columns, checked as SetpointBatch checks them (same ValueError)."""
    if not math.isfinite(t):
        raise ValueError(f"non_finite: `t` is {t}")
    n = len(ids)
    vx, vy, input_age_s = (np.asarray(c, dtype=np.float64) for c in (vx, vy, input_age_s))
    ok = vx.shape == vy.shape == input_age_s.shape == (n,) and (
        n == 0 or (np.isfinite(input_age_s).all() and np.abs(vx).max() <= MAX_SPEED_MPS
                   and np.abs(vy).max() <= MAX_SPEED_MPS))  # numpy max propagates NaN
    columns = (("vx", vx, MAX_SPEED_MPS), ("vy", vy, MAX_SPEED_MPS), ("input_age_s", input_age_s, math.inf))
    for name, a, limit in columns:
        if ok:
            break  # (NaN fails the <= above, so a non-finite speed is caught here, with its reason)
        if len(a) != n:
            raise ValueError(f"schema: column `{name}` has {len(a)} values for {n} ids")
        if not np.isfinite(a).all():
            raise ValueError(f"non_finite: column `{name}`")
        if n and np.abs(a).max() > limit:
            raise ValueError(f"magnitude: column `{name}` beyond {limit:g}")
    if len(branch) != n:
        raise ValueError("schema: column `branch` length differs from `ids`")
    return vx, vy, input_age_s


# ----------------------------------------------------------------------------- binary batches
# The binary form of StateBatch and SetpointBatch (docs/wire-format.md, "Binary batches"): a msgpack
# map with the same keys, ``v`` and ``t`` as msgpack numbers, every column one msgpack ``bin`` of
# raw little-endian 8-byte values (float64 '<f8'; ids, branch, slot int64 '<i8'). Decoding is one
# np.frombuffer per column, a read-only view of the payload (no copy); the checks are the JSON
# path's, in numpy, with the same WireError reasons (and, past the msgspec decode, the same details).
_F8, _I8 = np.dtype("<f8"), np.dtype("<i8")
_MSGPACK_MAP_FIRST = frozenset([*range(0x80, 0x90), 0xDE, 0xDF])  # fixmap, map 16, map 32
_ID_MAX = 2**31 - 1
_STATE_COLUMNS = ("x", "y", "z", "vx", "vy", "vz")


def batch_form(data: bytes | bytearray | memoryview) -> str:
    """The form of a batch payload, told from its first byte: "msgpack" when it opens a msgpack map
    (0x80-0x8f, 0xde, 0xdf), else "json" (a JSON object opens with ``{`` after optional whitespace;
    anything else then fails to decode as JSON, reason ``encoding``, as it did before binary batches)."""
    return "msgpack" if len(data) and data[0] in _MSGPACK_MAP_FIRST else "json"


def _binary_struct(kind: type[_Payload]) -> type[msgspec.Struct]:
    """``kind``'s fields in its order, each list column a msgpack bin (decoded as a memoryview, a view of
    the payload; an optional column's default is empty); ``v``, ``t`` as they are. No checks of its own."""
    fields: list[tuple] = []
    for f in msgspec.structs.fields(kind):
        column = getattr(f.type, "__origin__", None) is list
        typ = memoryview if column else f.type
        if f.required:
            fields.append((f.name, typ))
        else:
            fields.append((f.name, typ, b"" if column else f.default))
    return msgspec.defstruct(f"_{kind.__name__}Bin", fields, kw_only=True, forbid_unknown_fields=False)


_StateBatchBin = _binary_struct(StateBatch)  # v, t, ids, x, y, z, vx, vy, vz
_SetpointBatchBin = _binary_struct(SetpointBatch)  # v, t, ids, vx, vy, branch, input_age_s, slot (b"": no slots)


class SetpointColumns(NamedTuple):
    """A validated SetpointBatch as numpy columns: ids, branch, slot (N,) int64 (slot (0,): no
    slots), vx, vy, input_age_s (N,) float64."""

    t: float
    ids: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    branch: np.ndarray
    input_age_s: np.ndarray
    slot: np.ndarray


_msgpack_encoder = msgspec.msgpack.Encoder()
_state_bin_decoder = msgspec.msgpack.Decoder(_StateBatchBin)
_setpoint_bin_decoder = msgspec.msgpack.Decoder(_SetpointBatchBin)


def _bin_column(name: str, buf: memoryview | bytes, dtype: np.dtype) -> np.ndarray:
    """A bin as its 8-byte values (a view); ``schema`` if its length is not a whole number of them."""
    if len(buf) % 8:
        _raise("schema", f"column `{name}` is {len(buf)} bytes, not a whole number of 8-byte values")
    return np.frombuffer(buf, dtype=dtype)


def _bin_ints(name: str, buf: memoryview | bytes, low: int, high: int) -> np.ndarray:
    """An integer column (a view), each value in low..high as the JSON types require, else ``schema``."""
    a = _bin_column(name, buf, _I8)
    if a.size and (a.min() < low or a.max() > high):
        k = int(np.flatnonzero((a < low) | (a > high))[0])
        _raise("schema", f"`{name}[{k}]` is {int(a[k])}, outside {low} to {high}")
    return a


def _check_header(b: _StateBatchBin | _SetpointBatchBin, kind: type[_Payload]) -> None:
    """_Payload.__post_init__'s checks, in its order: the version, then a finite ``t``."""
    if b.v != kind.VERSION:
        _raise("version", f"{kind.KIND} v{b.v} is not understood (this build reads v{kind.VERSION})")
    if not math.isfinite(b.t):
        _raise("non_finite", f"`t` is {b.t}")


def _decode_state_batch_msgpack(data: bytes | bytearray | memoryview) -> StateColumns:
    b = _decode_with(_state_bin_decoder, data)
    ids = _bin_ints("ids", b.ids, 0, _ID_MAX)  # (JSON: msgspec's type checks, before __post_init__)
    cols = [_bin_column(name, getattr(b, name), _F8) for name in _STATE_COLUMNS]
    _check_header(b, StateBatch)
    n = ids.shape[0]
    for name, a in zip(_STATE_COLUMNS, cols):
        _check_array(name, a, n, MAX_POSITION_M if name in ("x", "y", "z") else MAX_SPEED_MPS)
    return StateColumns(float(b.t), ids, *cols)


def _decode_setpoint_batch_msgpack(data: bytes | bytearray | memoryview) -> SetpointColumns:
    b = _decode_with(_setpoint_bin_decoder, data)
    ids = _bin_ints("ids", b.ids, 0, _ID_MAX)
    vx, vy = _bin_column("vx", b.vx, _F8), _bin_column("vy", b.vy, _F8)
    branch = _bin_ints("branch", b.branch, 0, HOLD)
    age = _bin_column("input_age_s", b.input_age_s, _F8)
    slot = _bin_ints("slot", b.slot, -1, _SLOT_MAX)
    _check_header(b, SetpointBatch)
    n = ids.shape[0]
    for name, a, limit in (("vx", vx, MAX_SPEED_MPS), ("vy", vy, MAX_SPEED_MPS), ("input_age_s", age, math.inf)):
        _check_array(name, a, n, limit)
    if branch.shape[0] != n:
        _raise("schema", "column `branch` length differs from `ids`")
    if slot.size and slot.shape[0] != n:
        _raise("schema", f"column `slot` has {slot.shape[0]} values for {n} ids (one per id, or none)")
    return SetpointColumns(float(b.t), ids, vx, vy, branch, age, slot)


def decode_setpoint_batch(data: bytes | bytearray | memoryview) -> SetpointColumns:
    """``decode(data, SetpointBatch)`` as numpy columns, from either form (:func:`batch_form`): the
    same checks and WireError reasons; a binary batch's columns are views of ``data`` (read-only)."""
    if batch_form(data) == "msgpack":
        return _decode_setpoint_batch_msgpack(data)
    b = decode(data, SetpointBatch)
    return SetpointColumns(b.t, np.asarray(b.ids, dtype=np.int64), np.asarray(b.vx, dtype=np.float64),
                           np.asarray(b.vy, dtype=np.float64), np.asarray(b.branch, dtype=np.int64),
                           np.asarray(b.input_age_s, dtype=np.float64), np.asarray(b.slot, dtype=np.int64))


def _encode_setpoint_batch_msgpack(t: float, ids: np.ndarray, vx: np.ndarray, vy: np.ndarray, branch: np.ndarray,
                                   input_age_s: np.ndarray, slot: np.ndarray) -> bytes:
    """The binary form of columns already checked by encode_setpoint_batch."""
    return _msgpack_encoder.encode(_SetpointBatchBin(
        v=SetpointBatch.VERSION, t=float(t), ids=np.asarray(ids).astype(_I8).tobytes(), vx=vx.astype(_F8).tobytes(),
        vy=vy.astype(_F8).tobytes(), branch=np.asarray(branch).astype(_I8).tobytes(),
        input_age_s=input_age_s.astype(_F8).tobytes(), slot=slot.astype(_I8).tobytes()))


def encode_batch(payload: StateBatch | SetpointBatch, form: str = "json") -> bytes:
    """A batch's bytes in ``form``: "json" (``encode(payload)``) or "msgpack", the binary form."""
    if form == "json":
        return encode(payload)
    if form != "msgpack":
        raise ValueError(f"form: expected one of {BATCH_FORMS}, got {form!r}")
    if isinstance(payload, StateBatch):
        cols = {name: np.asarray(getattr(payload, name), dtype=_F8).tobytes() for name in _STATE_COLUMNS}
        return _msgpack_encoder.encode(_StateBatchBin(
            v=payload.v, t=payload.t, ids=np.asarray(payload.ids, dtype=_I8).tobytes(), **cols))
    if isinstance(payload, SetpointBatch):
        return _encode_setpoint_batch_msgpack(
            payload.t, np.asarray(payload.ids, dtype=_I8), np.asarray(payload.vx, dtype=_F8),
            np.asarray(payload.vy, dtype=_F8), np.asarray(payload.branch, dtype=_I8),
            np.asarray(payload.input_age_s, dtype=_F8), np.asarray(payload.slot, dtype=_I8))
    raise ValueError(f"form: {type(payload).__name__} travels as 'json' only")


def batch_to_json(data: bytes | bytearray | memoryview, kind: type[StateBatch] | type[SetpointBatch]) -> bytes:
    """A batch payload's JSON bytes: a JSON one as it is, a binary one checked (WireError) and given
    as ``encode(kind(...))`` of the same values, as the run log stores every batch (docs/run-log.md)."""
    if batch_form(data) == "json":
        return bytes(data)
    if kind is StateBatch:
        c = _decode_state_batch_msgpack(data)
        return _encoder.encode(_StateBatchLists(
            v=StateBatch.VERSION, t=c.t, ids=c.ids.tolist(), **{name: getattr(c, name).tolist() for name in _STATE_COLUMNS}))
    if kind is SetpointBatch:
        p = _decode_setpoint_batch_msgpack(data)
        return _encoder.encode(_SetpointBatchLists(
            v=SetpointBatch.VERSION, t=p.t, ids=p.ids.tolist(), vx=p.vx.tolist(), vy=p.vy.tolist(),
            branch=p.branch.tolist(), input_age_s=p.input_age_s.tolist(), slot=p.slot.tolist()))
    raise ValueError(f"kind: {kind.__name__} is not a batch")


# ----------------------------------------------------------------------------- per-UAV fast paths
# At N = 100 the daemon builds 100 Setpoints and decodes 100 UavStates a tick: checked one by one
# in __post_init__ that was half its tick. These do the same checks once, in numpy, for the tick.
class _SetpointFields(msgspec.Struct, kw_only=True):
    """Setpoint's fields in its order, without its Python checks: encodes to the same bytes."""

    v: int = 1
    t: float
    id: int
    vx: float
    vy: float
    branch: str
    input_age_s: float = 0.0
    reason: str = ""
    slot: int = -1


def encode_setpoints(t: float, ids: np.ndarray, vx: np.ndarray, vy: np.ndarray, branch: np.ndarray,
                     input_age_s: np.ndarray, reason: str = "", slot: np.ndarray | None = None) -> list[bytes]:
    """The bytes of ``encode(Setpoint(t=t, id=ids[k], vx=vx[k], vy=vy[k], branch=BRANCH_NAMES[branch[k]],
    input_age_s=input_age_s[k], reason=reason if branch[k] == HOLD else "", slot=slot[k]))`` for every k
    (``slot`` None: -1, no slot).

    Checked once for all rows, as :func:`encode_setpoint_batch` checks them (ValueError naming the column).
    """
    vx, vy, input_age_s = _setpoint_columns(t, ids, vx, vy, branch, input_age_s)
    n = np.asarray(ids).shape[0]
    if slot is None:
        slots = [-1] * n
    else:
        sl = np.asarray(slot)
        if sl.shape != (n,) or not np.issubdtype(sl.dtype, np.integer) or (n and (sl.min() < -1 or sl.max() > 2**31 - 1)):
            raise ValueError("slot: expected one integer per row, -1 to 2**31 - 1")
        slots = sl.tolist()
    enc, row, names, v, t = _encoder.encode, _SetpointFields, BRANCH_NAMES, Setpoint.VERSION, float(t)
    return [enc(row(v=v, t=t, id=i, vx=a, vy=b, branch=names[c], input_age_s=g, reason=reason if c == HOLD else "",
                    slot=k))
            for i, a, b, c, g, k in zip(np.asarray(ids).tolist(), vx.tolist(), vy.tolist(), np.asarray(branch).tolist(),
                                        input_age_s.tolist(), slots)]


class _SetpointIn(msgspec.Struct, kw_only=True, forbid_unknown_fields=False):
    """Setpoint's fields and decode-time types (id range, branch names) without its Python checks."""

    v: int = 1
    t: float
    id: Id
    vx: float
    vy: float
    branch: Branch
    input_age_s: float = 0.0
    reason: str = ""
    slot: Annotated[int, msgspec.Meta(ge=-1, le=2**31 - 1)] = -1


_setpoint_in = msgspec.json.Decoder(_SetpointIn)


def decode_setpoint(data: bytes | bytearray | memoryview) -> Setpoint | _SetpointIn:
    """``decode(data, Setpoint)`` for the bridge's receive path, at about a third of its cost.

    The valid case checks its five numbers inline; anything else (including a NaN, which fails
    every comparison) is decoded again by ``decode``, which raises the WireError with its reason.
    """
    try:
        s = _setpoint_in.decode(data)
    except (msgspec.MsgspecError, RecursionError):
        return decode(data, Setpoint)
    m = MAX_SPEED_MPS
    if s.v == Setpoint.VERSION and math.isfinite(s.t) and abs(s.vx) <= m and abs(s.vy) <= m and abs(s.input_age_s) <= m:
        return s
    return decode(data, Setpoint)


class _UavStateFields(msgspec.Struct, kw_only=True, forbid_unknown_fields=False):
    """UavState's fields and types without its Python checks (done in numpy by decode_states)."""

    v: int = 1
    t: float
    id: Id
    x: float
    y: float
    z: float = 0.0
    vx: float
    vy: float
    vz: float = 0.0
    mode: str = ""
    armed: bool = False
    rx_t: float | None = None


def decode_states(raws: list[bytes]) -> list[UavState | _UavStateFields | WireError]:
    """``decode(raw, UavState)`` of each payload, or the WireError it raises; the checks in numpy.

    A valid payload comes back as a struct with UavState's fields (not a UavState: no
    ``__post_init__`` ran on it); a payload that fails a check is decoded again by ``decode``, so its
    WireError has exactly the reason and detail the one-by-one path gives.
    """
    dec = _decoders.get(_UavStateFields)
    if dec is None:
        dec = _decoders[_UavStateFields] = msgspec.json.Decoder(_UavStateFields)
    out: list = []
    rows: list[tuple[float, ...]] = []
    at: list[int] = []
    for raw in raws:
        try:
            s = dec.decode(raw)
        except (msgspec.MsgspecError, RecursionError):
            out.append(None)  # decided below, by decode
            continue
        at.append(len(out))
        out.append(s)
        rows.append((s.t, s.x, s.y, s.z, s.vx, s.vy, s.vz, 0.0 if s.rx_t is None else s.rx_t, s.v))
    good = np.zeros(len(out), dtype=bool)
    if rows:
        a = np.array(rows, dtype=np.float64)
        ok = (np.isfinite(a[:, 0:8]).all(axis=1) & (np.abs(a[:, 1:4]).max(axis=1) <= MAX_POSITION_M)
              & (np.abs(a[:, 4:7]).max(axis=1) <= MAX_SPEED_MPS) & (a[:, 8] == UavState.VERSION))
        good[np.asarray(at, dtype=np.int64)] = ok
    for k in np.flatnonzero(~good).tolist():
        try:
            out[k] = decode(raws[k], UavState)
        except WireError as exc:
            out[k] = exc
    return out

def _raise(reason: str, detail: str):  # noqa: ANN202 - never returns
    raise WireError(reason, detail)


# ----------------------------------------------------------------------------- schema export
PAYLOAD_TYPES: tuple[type[_Payload], ...] = (UavState, Setpoint, StateBatch, SetpointBatch, TickInputs, Target,
                                             ObstacleState, VehicleStatus, WorldStatus, Metrics)

_PRIMITIVE = {str: "string", bool: "boolean", int: "integer", float: "number"}


def _plain(node: object, defs: dict, null_type: bool = False) -> object:
    """``node`` with every ``$ref`` inlined, ``anyOf [T, null]`` as T (``null_type``: as
    ``"type": [T, "null"]``), and a ``type`` on every enum."""
    if isinstance(node, list):
        return [_plain(x, defs, null_type) for x in node]
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        inner = dict(_plain(defs[node["$ref"].rsplit("/", 1)[1]], defs, null_type))  # type: ignore[arg-type]
        inner.update({k: _plain(v, defs, null_type) for k, v in node.items() if k != "$ref"})
        return inner
    out = {k: _plain(v, defs, null_type) for k, v in node.items() if k not in ("$defs", "anyOf")}
    if "anyOf" in node:
        alts = [_plain(a, defs, null_type) for a in node["anyOf"] if a != {"type": "null"}]
        if len(alts) == 1:  # optional T: the field may also be null (JSON null: "not known")
            out = {**alts[0], **out}
            out["description"] = (out.get("description", "") + " May be null.").strip()
            if null_type and len(alts) < len(node["anyOf"]):
                out["type"] = [out["type"], "null"]
        else:  # a free-form value: its alternatives are named in the description, not typed
            out["description"] = (out.get("description", "") + " One of: "
                                  + ", ".join(str(a.get("type", "?")) for a in alts) + ".").strip()
    if "enum" in out and "type" not in out:
        kinds = {_PRIMITIVE.get(type(v)) for v in out["enum"]}
        if len(kinds) == 1 and None not in kinds:
            out["type"] = kinds.pop()
    return out


def json_schema(kind: type[_Payload], foxglove: bool = True) -> dict:
    """A payload's JSON Schema, msgspec's made plain (docs/wire-format.md): root ``"type":
    "object"``, no ``$ref``, one ``type`` on every property, as Foxglove reads it; with
    ``foxglove=False`` (the published schemas/ files) an optional field's type is exactly
    ``[T, "null"]``."""
    raw = msgspec.json.schema(kind)
    schema = _plain(raw, raw.get("$defs", {}), null_type=not foxglove)
    assert isinstance(schema, dict)
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    schema["$id"] = f"swarm-guidance/{kind.KIND}/{kind.VERSION}"
    if isinstance(schema.get("properties", {}).get("values"), dict) and kind is Metrics:
        # values: {name: number | integer | string | {name: integer}}: left open (additionalProperties any).
        schema["properties"]["values"].pop("additionalProperties", None)
    return schema


def schema_files() -> dict[str, str]:
    """The published JSON Schema files (schemas/<kind>.v<version>.json) and their text."""
    import json

    return {f"{k.KIND}.v{k.VERSION}.json": json.dumps(json_schema(k, foxglove=False), indent=2, sort_keys=True) + "\n"
            for k in PAYLOAD_TYPES}


if __name__ == "__main__":  # python -m guidance.contracts.wire schemas/  (writes the files; a test checks them)
    import pathlib
    import sys

    out = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "schemas")
    out.mkdir(exist_ok=True)
    for _name, _text in schema_files().items():
        (out / _name).write_text(_text)
