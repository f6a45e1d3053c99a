"""Scenario files (``configs/*.toml``): the one schema, its loading and its validation.

A scenario sizes the swarm and sets everything else: law gains, initial placement, target
route, obstacles, kinematics, rates, timeouts, vehicle endpoints and Zenoh settings. The
schema is documented in ``docs/scenario-format.md``; every section is a typed struct here,
and decoding validates it (msgspec), so an error names the file, the key and what was
expected::

    configs/bad.toml: law.xi1: Expected `float` > 0.0

Scenario names resolve to files: an existing path is taken as it is, otherwise
``NAME`` is looked up as ``configs/NAME.toml`` in the working directory and then in the
project's own ``configs/``.
"""

from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path
from typing import Annotated, Literal, Union

import msgspec
import numpy as np

from guidance.law import LawParams

__all__ = [
    "Scenario",
    "ScenarioError",
    "load_scenario",
    "resolve_scenario_path",
    "list_scenarios",
    "DEFAULT_SCENARIO",
    "CONFIG_DIR",
]

DEFAULT_SCENARIO = "paper-4.2a"
CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"

Positive = Annotated[float, msgspec.Meta(gt=0)]
NonNegative = Annotated[float, msgspec.Meta(ge=0)]
PositiveInt = Annotated[int, msgspec.Meta(ge=1)]
Vec2 = tuple[float, float]


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the file and the key."""


def _check_finite(obj: msgspec.Struct) -> None:
    for name in obj.__struct_fields__:
        value = getattr(obj, name)
        values = value if isinstance(value, (tuple, list)) else (value,)
        for v in values:
            items = v if isinstance(v, tuple) else (v,)
            for x in items:
                if isinstance(x, float) and not math.isfinite(x):
                    raise ValueError(f"`{name}` must be finite, got {x}")


class _Section(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    def __post_init__(self) -> None:
        _check_finite(self)


class _Tagged(msgspec.Struct, forbid_unknown_fields=True, kw_only=True, tag_field="kind"):
    def __post_init__(self) -> None:
        _check_finite(self)

    @property
    def kind(self) -> str:
        """The section's ``kind`` tag, as written in the file."""
        return str(self.__struct_config__.tag)


# ----------------------------------------------------------------------------- placement
class ListPlacement(_Tagged, tag="list"):
    """Explicit start positions in the swarm frame (m, north-east)."""

    positions: list[Vec2]


class GridPlacement(_Tagged, tag="grid"):
    """Row-major grid starting at ``origin``; ``columns`` defaults to ceil(sqrt(count))."""

    spacing_m: Positive
    origin: Vec2 = (0.0, 0.0)
    columns: PositiveInt | None = None


class CirclePlacement(_Tagged, tag="circle"):
    """Evenly spaced on a circle, the first at ``start_angle_deg`` from north."""

    radius_m: Positive
    center: Vec2 = (0.0, 0.0)
    start_angle_deg: float = 0.0
    slots: PositiveInt | None = None  # evenly spaced slots on the circle; defaults to count


class RandomPlacement(_Tagged, tag="random"):
    """Seeded uniform draws in a box, rejecting any closer than ``min_spacing_m``."""

    region_min: Vec2
    region_max: Vec2
    min_spacing_m: NonNegative = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        if not all(lo < hi for lo, hi in zip(self.region_min, self.region_max)):
            raise ValueError("`region_min` must be below `region_max` on both axes")


Placement = Union[ListPlacement, GridPlacement, CirclePlacement, RandomPlacement]


class Swarm(_Section):
    """The UAVs: how many, where they start, at which altitude, and their ids."""

    placement: Placement
    count: PositiveInt | None = None  # defaults to the length of an explicit list
    altitude_m: float = 10.0  # flight altitude above the swarm origin (m, up)
    altitude_step_m: float = 0.0  # vehicle i flies at altitude_m + i * altitude_step_m
    id_base: Annotated[int, msgspec.Meta(ge=0)] = 1  # UAV i has id id_base + i


# ----------------------------------------------------------------------------- motion
class PaperRoute(_Tagged, tag="paper"):
    """The paper's target route: a quarter circle (-cos t, sin t), then a straight line."""

    final_velocity: Vec2 = (1.2, 0.0)


class LinearMotion(_Tagged, tag="linear"):
    """Constant velocity from ``start``."""

    start: Vec2
    velocity: Vec2 = (0.0, 0.0)


class WaypointMotion(_Tagged, tag="waypoints"):
    """A polyline flown at constant speed; it then holds the last point, or loops."""

    points: Annotated[list[Vec2], msgspec.Meta(min_length=2)]
    speed_mps: Positive
    loop: bool = False


class CircleMotion(_Tagged, tag="circle"):
    """A circle at constant speed, counter-clockwise seen from above in the x-y plot."""

    center: Vec2
    radius_m: Positive
    speed_mps: Positive
    start_angle_deg: float = 0.0
    clockwise: bool = False


class TrackMotion(_Tagged, tag="track"):
    """A logged track replayed from a file (see docs/scenario-format.md for formats)."""

    file: str
    format: Literal["auto", "csv", "tlog", "bin", "ulg"] = "auto"
    sysid: int | None = None  # for tlog: whose GLOBAL_POSITION_INT
    time_offset_s: float = 0.0  # scenario t = track t - first stamp - time_offset_s
    smoothing_s: NonNegative = 0.0  # window for differentiating a missing velocity


Motion = Union[PaperRoute, LinearMotion, WaypointMotion, CircleMotion, TrackMotion]


class Obstacle(_Section):
    """A circular moving obstacle."""

    name: str
    radius_m: NonNegative
    motion: Motion

    def __post_init__(self) -> None:
        super().__post_init__()
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", self.name):
            raise ValueError(f"`name` {self.name!r} must be letters, digits, '_', '.' or '-' (it is a Zenoh key part)")


# ----------------------------------------------------------------------------- the rest
_PAPER = LawParams()  # the one home of the law's defaults


class Law(_Section):
    """The law's gains (units as in guidance.law.LawParams); the defaults are LawParams's."""

    xi1: Positive = _PAPER.xi1
    xi2: Positive = _PAPER.xi2
    rho0: Positive = _PAPER.rho0
    q_d: Positive = _PAPER.q_d
    r: Positive = _PAPER.r
    v_max: Positive = _PAPER.v_max
    rho_min: Positive = _PAPER.rho_min
    # Swarm mode (guidance.modes, docs/swarm-modes.md): "paper" is the paper's law, untouched.
    mode: Literal["paper", "comoving", "slots"] = "paper"
    # Mode "slots": the lattice spacing of the slots, in units of r (a little above 1).
    slot_spacing: Annotated[float, msgspec.Meta(ge=1.0, le=3.0)] = 1.1
    # Mode "slots": the slot assignment is solved again at most this often (s; guidance.modes.REASSIGN_S).
    slot_reassign_s: Positive = 1.0
    # Lag-aware option (guidance.lag): the vehicles' setpoint-to-velocity lag plus the loop's
    # latency (s) and their braking acceleration (m/s^2). Both set: every command is capped so
    # the vehicle can stop short of its nearest neighbours and the obstacles. Unset: off.
    lag_s: Positive | None = None
    accel_mps2: Positive | None = None
    # The frame the lag-aware option judges neighbours' closing speeds in: "ground", or "target"
    # (modes comoving and slots, which fly the formation with the target; docs/swarm-modes.md).
    lag_frame: Literal["ground", "target"] = "ground"

    def __post_init__(self) -> None:
        super().__post_init__()
        if (self.lag_s is None) != (self.accel_mps2 is None):
            raise ValueError("lag_s: give it together with accel_mps2 (the lag-aware option needs both)")
        if self.lag_frame == "target" and (self.mode == "paper" or self.lag_s is None):
            raise ValueError('lag_frame: "target" needs mode "comoving" or "slots" and the lag-aware option '
                             "(lag_s, accel_mps2)")

    def params(self) -> LawParams:
        return LawParams(**{f.name: getattr(self, f.name) for f in dataclasses.fields(LawParams)})


# Velocity response measured on the real autopilots (setpoint -> velocity), per flavour:
# (tau_s, accel_max_mps2). PX4 SIH lags about 0.55 s; its MPC_ACC_HOR_MAX default is 5 m/s^2
# (PX4-Autopilot src/modules/mc_pos_control/multicopter_position_mode_params.yaml). ArduCopter
# lags 0.85 to 1.2 s with up to 2.9 m/s^2; WPNAV_ACCEL defaults to 250 cm/s^2
# (ardupilot libraries/AC_WPNav/AC_WPNav.h, WPNAV_ACCELERATION). See docs/sitl.md, Kinematics.
FLAVOUR_KINEMATICS: dict[str, tuple[float, float]] = {"px4": (0.55, 5.0), "ardupilot": (1.0, 2.5)}


class Kinematics(_Section):
    """How a simulated vehicle follows its velocity setpoint.

    single_integrator: the paper's q' = u. first_order: v' = (u - v) / tau_s, with
    |v'| <= accel_max_mps2 and |v| <= speed_max_mps, like a real multicopter. The stand-in
    always uses the first-order response with these limits; ``model`` is for simulate.

    ``tau_s`` and ``accel_max_mps2`` absent mean the autopilot flavour's measured values
    (``FLAVOUR_KINEMATICS``: PX4 0.55 s and 5 m/s^2, ArduCopter 1.0 s and 2.5 m/s^2), per
    vehicle in the stand-in; ``tau()`` and ``accel_max()`` resolve them for one flavour.
    """

    model: Literal["single_integrator", "first_order"] = "single_integrator"
    tau_s: Positive | None = None
    accel_max_mps2: Positive | None = None
    speed_max_mps: Positive = 12.0
    # Offline only, to mimic the live loop: the law runs at control_hz (held in between,
    # None = every step) on a view of the world latency_s old.
    control_hz: Positive | None = None
    latency_s: NonNegative = 0.0

    def tau(self, autopilot: str = "px4") -> float:
        """The velocity time constant (s): ``tau_s``, else the flavour's measured value."""
        return self.tau_s if self.tau_s is not None else FLAVOUR_KINEMATICS[autopilot][0]

    def accel_max(self, autopilot: str = "px4") -> float:
        """The horizontal acceleration limit (m/s^2): ``accel_max_mps2``, else the flavour's measured value."""
        return self.accel_max_mps2 if self.accel_max_mps2 is not None else FLAVOUR_KINEMATICS[autopilot][1]


class Run(_Section):
    """Time base of a run."""

    duration_s: Positive
    dt_s: Positive = 0.01  # offline simulation step
    log_hz: Positive = 20.0  # run-log sample rate
    capture_radius_m: Positive = 0.05  # an agent this close to the target has caught it


class Rates(_Section):
    """Live-stack rates (Hz)."""

    guidance_hz: Positive = 20.0  # daemon tick
    world_hz: Positive = 20.0  # target and obstacle publication
    telemetry_hz: Positive = 10.0  # position telemetry from each vehicle
    setpoint_hz: Positive = 20.0  # bridge's SET_POSITION_TARGET_LOCAL_NED stream


class Criteria(_Section):
    """Optional pass criteria; a run passes when every one that is set holds."""

    min_separation_m: NonNegative | None = None  # every pair always farther apart than this
    min_clearance_m: float | None = None  # every agent always farther than this from every obstacle surface
    max_final_distance_m: Positive | None = None  # every agent ends within this of the target
    closest_final_distance_m: Positive | None = None  # the closest agent ends within this
    capture_within_s: Positive | None = None  # some agent is captured by then

    def any_set(self) -> bool:
        return any(getattr(self, f) is not None for f in self.__struct_fields__)


class Origin(_Section):
    """Geodetic origin of the swarm frame (WGS-84); the default is PX4 SITL's home."""

    lat_deg: Annotated[float, msgspec.Meta(ge=-90, le=90)] = 47.397742
    lon_deg: Annotated[float, msgspec.Meta(ge=-180, le=180)] = 8.545594
    alt_m: float = 488.0


class VehicleEntry(_Section):
    """A vehicle listed by hand: its UAV id, MAVLink URL and autopilot flavour.

    The optional keys override, for this vehicle only, the bridge's back end, the
    vehicle's MAVLink system id (default: the first autopilot heard on the link) and the
    signing key (hex, 64 characters; default ``vehicles.signing_key``).
    """

    id: int
    url: str | None = None
    autopilot: Literal["px4", "ardupilot"] | None = None
    backend: Literal["pymavlink", "mavsdk"] | None = None
    sysid: Annotated[int, msgspec.Meta(ge=1, le=255)] | None = None
    signing_key: str | None = None


class Vehicles(_Section):
    """MAVLink endpoints. The defaults follow PX4 SITL: vehicle i on 14540 + i, sysid 1 + i.

    ``url`` is the bridge's link of vehicle index i (0-based) as a template: integer arithmetic
    of ``i`` in braces, e.g. ``"udpin:127.0.0.1:{14540+i}"`` or ``"tcp:127.0.0.1:{5760+10*i}"``
    (checked where the vehicles are listed, adapters/roster.py); an entry's own ``url`` wins.
    Absent: ``udpin:{host}:{port_base + i}``.
    """

    autopilot: Literal["px4", "ardupilot"] = "px4"
    host: str = "127.0.0.1"
    port_base: Annotated[int, msgspec.Meta(ge=1, le=65535)] = 14540
    url: str | None = None  # template of vehicle i's link URL (the bridge's side)
    sysid_base: Annotated[int, msgspec.Meta(ge=1, le=255)] = 1
    gcs_port: Annotated[int, msgspec.Meta(ge=0, le=65535)] = 0  # 0: no GCS link
    signing_key: str | None = None  # hex, 64 characters: MAVLink 2 signing on every link
    entries: list[VehicleEntry] = []  # [[vehicles.entries]]: listed by hand


class Guidance(_Section):
    """Daemon timeouts (s)."""

    stale_s: Positive = 0.5  # a UAV state older than this is extrapolated, then dropped
    target_stale_s: Positive = 1.0  # a target older than this means zero-velocity setpoints
    obstacle_expiry_s: Positive = 2.0  # a silent obstacle is extrapolated until this, then removed
    obstacle_stale_s: Positive = 0.5  # an obstacle sample older than this is dead-reckoned (docs/daemon.md)


class Bridge(_Section):
    """Adapter lifecycle and failsafe settings."""

    stale_s: Positive = 0.5  # setpoint older than this: hover
    lost_s: Positive = 2.0  # guidance gone this long: end_action
    lost_action: Literal["hold", "land", "return"] = "hold"
    end_action: Literal["hold", "land", "return"] = "land"
    backend: Literal["pymavlink", "mavsdk"] = "pymavlink"
    takeoff_timeout_s: Positive = 30.0
    connect_timeout_s: Positive = 60.0  # no heartbeat this long after start: error
    position_timeout_s: Positive = 120.0  # heartbeat but no fixed position (3-D fix / EKF / home) this long: error
    link_timeout_s: Positive = 3.0  # no valid message from the vehicle this long: link_lost (token dropped, state stops)
    # The vehicle's own setpoint-loss timeout, set by the bridge while configuring (PX4 COM_OF_LOSS_T, default 1 s;
    # ArduPilot GUID_TIMEOUT, default 3 s): how long a vehicle flies its last setpoint open loop if the bridge dies.
    # 0: leave the vehicle's value. Else 0.1 to 5 s (GUID_TIMEOUT's range) and at least 3 setpoint periods.
    setpoint_timeout_s: Annotated[float, msgspec.Meta(ge=0, le=5)] = 0.5
    command_timeout_s: Positive = 3.0  # a mode or arm change not seen in the heartbeat this long: retry
    command_attempts: PositiveInt = 3  # bounded retries of takeoff and mode changes (and GUIDED re-sets)
    arm_timeout_s: Positive = 120.0  # a vehicle that refuses to arm as not ready yet: error after this long
    arm_retry_s: Positive = 5.0  # spacing of arm retries after a "not ready" refusal
    max_takeoff_alt_m: Positive = 50.0  # a computed take-off altitude above home beyond this: error, not a climb
    pre_offboard_s: Positive = 1.0  # setpoints streamed before the switch to OFFBOARD/GUIDED
    offboard_retries: Annotated[int, msgspec.Meta(ge=0)] = 3  # refused switches retried after streaming again
    stop_hover_s: NonNegative = 1.0  # on SIGINT/SIGTERM: hover this long before end_action
    stop_timeout_s: Positive = 30.0  # on stop: wait this long for acknowledgements (and touchdown for land)
    altitude_kp: Positive = 1.0  # altitude hold: vz = -kp (target - altitude), 1/s
    vz_max_mps: Positive = 1.0  # altitude hold's vertical speed limit
    takeoff_tolerance_m: Positive = 0.5  # take-off done within this of the take-off altitude
    max_restarts: Annotated[int, msgspec.Meta(ge=0)] = 3  # lifecycle restarts after a reboot or unexpected disarm


class SitlFault(_Section):
    """One scheduled fault of the stand-in (see docs/sitl.md).

    kind: "silence" (no packets either way for ``for_s``), "reboot" (silent for ``for_s``,
    then back on the ground, disarmed, with a new boot time) or "gps_loss" (no position
    messages, GPS health bit cleared, no fix, for ``for_s``). ``ids`` are UAV ids; empty
    means every vehicle. ``at_s`` is on the sim clock from the stand-in's start.
    """

    kind: Literal["silence", "reboot", "gps_loss"]
    at_s: NonNegative
    for_s: NonNegative = 1.0
    ids: list[int] = []


class Sitl(_Section):
    """The stand-in's clock, stream rates, link faults and scheduled faults (see docs/sitl.md).

    Stream rates are sim-clock Hz; 0 turns a stream off. ``position_hz`` and
    ``attitude_hz`` default to ``[rates].telemetry_hz``. Per-vehicle autopilot flavour
    comes from ``[[vehicles.entries]]`` (``id`` and ``autopilot``), else ``[vehicles]``.
    """

    speed_up: Positive = 1.0
    tick_hz: Positive = 100.0  # kinematics step and telemetry scheduling rate (wall Hz)
    heartbeat_hz: NonNegative = 1.0
    position_hz: NonNegative | None = None  # GLOBAL_POSITION_INT and LOCAL_POSITION_NED
    attitude_hz: NonNegative | None = None  # ATTITUDE
    status_hz: NonNegative = 1.0  # SYS_STATUS and EXTENDED_SYS_STATE
    gps_hz: NonNegative = 1.0  # GPS_RAW_INT
    home_hz: NonNegative = 0.5  # HOME_POSITION
    loss_up: Annotated[float, msgspec.Meta(ge=0, le=1)] = 0.0  # drop probability, vehicle -> client
    loss_down: Annotated[float, msgspec.Meta(ge=0, le=1)] = 0.0  # drop probability, client -> vehicle
    latency_ms: NonNegative = 0.0  # added one-way delay, both directions
    jitter_ms: NonNegative = 0.0  # uniform extra delay 0..jitter_ms (keeps packet order per link)
    seed: int = 0  # for loss and jitter draws
    faults: list[SitlFault] = []
    # Start-up, sim s after each (re)boot; absent: the flavour's measured value (docs/sitl.md, Warm-up).
    warmup_s: NonNegative | None = None  # arm-ready (PX4 2, ArduPilot 30); also caps fix_s
    fix_s: NonNegative | None = None  # GPS 3-D fix, EKF origin and home set (PX4 1, ArduPilot 12)
    rc_mode_s: NonNegative | None = None  # ArduPilot: RC input up, the mode channel selects STABILIZE (2.5)


class ZenohSection(_Section):
    """Zenoh settings; ``prefix`` defaults to ``swarm/{scenario name}``."""

    prefix: str | None = None
    mode: Literal["peer", "client", "router"] = "client"
    connect: list[str] = []
    listen: list[str] = []


class Security(_Section):
    """The secure profile of ``up`` (docs/security.md): mutual TLS, user/password, default-deny access control."""

    enabled: bool = False  # up runs secure (as with --secure)
    certs: str | None = None  # a `swarm-guidance certs` directory (relative to the scenario file); None: up makes one
    passwords: bool = True  # user/password authentication on top of the certificates (when up makes the profile)


class Meta(_Section):
    name: str
    description: str = ""


class Scenario(_Section):
    """A whole scenario file. ``path`` is where it was loaded from (not a TOML key)."""

    scenario: Meta
    run: Run
    swarm: Swarm
    target: Motion
    law: Law = msgspec.field(default_factory=Law)
    obstacles: list[Obstacle] = []
    kinematics: Kinematics = msgspec.field(default_factory=Kinematics)
    rates: Rates = msgspec.field(default_factory=Rates)
    criteria: Criteria = msgspec.field(default_factory=Criteria)
    origin: Origin = msgspec.field(default_factory=Origin)
    vehicles: Vehicles = msgspec.field(default_factory=Vehicles)
    guidance: Guidance = msgspec.field(default_factory=Guidance)
    bridge: Bridge = msgspec.field(default_factory=Bridge)
    sitl: Sitl = msgspec.field(default_factory=Sitl)
    zenoh: ZenohSection = msgspec.field(default_factory=ZenohSection)
    security: Security = msgspec.field(default_factory=Security)
    path: str = ""

    @property
    def name(self) -> str:
        return self.scenario.name

    @property
    def prefix(self) -> str:
        return self.zenoh.prefix or f"swarm/{self.scenario.name}"

    @property
    def count(self) -> int:
        return self.swarm.count  # type: ignore[return-value]  # filled in by load_scenario

    @property
    def law_params(self) -> LawParams:
        return self.law.params()

    def uav_ids(self) -> list[int]:
        """UAV ids in swarm order."""
        return [self.swarm.id_base + i for i in range(self.count)]

    def initial_positions(self) -> np.ndarray:
        """(count, 2) start positions in the swarm frame (m)."""
        return placement_positions(self.swarm.placement, self.count, where=self.path)

    def altitudes(self) -> np.ndarray:
        """(count,) flight altitude of each UAV above the origin (m, up)."""
        return self.swarm.altitude_m + self.swarm.altitude_step_m * np.arange(self.count)

    def with_count(self, count: int) -> "Scenario":
        """The same scenario with the first ``count`` UAVs of its placement."""
        placement = self.swarm.placement
        if isinstance(placement, ListPlacement) and count > len(placement.positions):
            raise ScenarioError(
                f"{self.path or self.name}: swarm.placement: lists {len(placement.positions)} positions, "
                f"{count} were asked for"
            )
        if count < 1:
            raise ScenarioError(f"{self.path or self.name}: count must be at least 1, got {count}")
        # Freeze what the generator derives from the count, so the first N stay where they were.
        if isinstance(placement, GridPlacement) and placement.columns is None:
            placement = msgspec.structs.replace(placement, columns=int(math.ceil(math.sqrt(self.count))))
        if isinstance(placement, CirclePlacement) and placement.slots is None:
            placement = msgspec.structs.replace(placement, slots=self.count)
        swarm = msgspec.structs.replace(self.swarm, count=count, placement=placement)
        return msgspec.structs.replace(self, swarm=swarm)


# ----------------------------------------------------------------------------- placement
def placement_positions(placement: Placement, count: int, where: str = "scenario") -> np.ndarray:
    """Start positions (count, 2) in metres for a placement; the first ``count`` of it."""
    if isinstance(placement, ListPlacement):
        return np.array(placement.positions[:count], dtype=np.float64).reshape(-1, 2)
    if isinstance(placement, GridPlacement):
        cols = placement.columns or int(math.ceil(math.sqrt(count)))
        i = np.arange(count)
        return np.asarray(placement.origin) + placement.spacing_m * np.stack([i // cols, i % cols], axis=1)
    if isinstance(placement, CirclePlacement):
        slots = placement.slots or count
        a = math.radians(placement.start_angle_deg) + 2 * math.pi * np.arange(count) / slots
        return np.asarray(placement.center) + placement.radius_m * np.stack([np.cos(a), np.sin(a)], axis=1)
    return _random_placement(placement, count, where)


def _random_placement(p: RandomPlacement, count: int, where: str) -> np.ndarray:
    """Seeded dart throwing: uniform candidates, rejected if closer than min_spacing_m.

    A hash grid of cell min_spacing_m makes each check look at 9 cells only, so placing
    thousands of UAVs stays fast. The same seed always gives the same placement.
    """
    rng = np.random.default_rng(p.seed)
    lo, hi = np.asarray(p.region_min), np.asarray(p.region_max)
    s = p.min_spacing_m
    chosen: list[np.ndarray] = []
    grid: dict[tuple[int, int], list[int]] = {}
    attempts = 0
    max_attempts = 200 * count + 1000
    while len(chosen) < count and attempts < max_attempts:
        batch = rng.uniform(lo, hi, size=(256, 2))
        for cand in batch:
            attempts += 1
            if s > 0:
                cx, cy = int(cand[0] // s), int(cand[1] // s)
                near = (
                    k
                    for dx in (-1, 0, 1)
                    for dy in (-1, 0, 1)
                    for k in grid.get((cx + dx, cy + dy), ())
                )
                if any(np.hypot(*(chosen[k] - cand)) < s for k in near):
                    continue
                grid.setdefault((cx, cy), []).append(len(chosen))
            chosen.append(cand)
            if len(chosen) == count:
                break
    if len(chosen) < count:
        raise ScenarioError(
            f"{where}: swarm.placement: could not place {count} UAVs {s} m apart in the region "
            f"{p.region_min}..{p.region_max} (placed {len(chosen)}); enlarge the region or lower min_spacing_m"
        )
    return np.array(chosen, dtype=np.float64).reshape(-1, 2)


# ----------------------------------------------------------------------------- loading
def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A scenario file from a path, or from a name in ./configs or the project's configs."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    stem = p.name[:-5] if p.name.endswith(".toml") else p.name
    for base in (Path.cwd() / "configs", CONFIG_DIR):
        candidate = base / f"{stem}.toml"
        if candidate.is_file():
            return candidate
    known = ", ".join(list_scenarios()) or "none"
    raise ScenarioError(f"{name_or_path}: no such scenario file or name (known names: {known})")


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in the project's configs/."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def _key_path(msg: str) -> tuple[str, str]:
    m = re.search(r" - at `\$(.*)`$", msg)
    if not m:
        return "", msg
    return m.group(1).lstrip("."), msg[: m.start()]


def load_scenario(name_or_path: str | Path, count: int | None = None) -> Scenario:
    """Load and validate a scenario; ``count`` overrides the swarm size."""
    path = resolve_scenario_path(name_or_path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        sc = msgspec.toml.decode(raw, type=Scenario)
    except msgspec.ValidationError as exc:
        key, what = _key_path(str(exc))
        m = re.match(r"Object contains unknown field `(.+)`", what)
        if m:
            key, what = ".".join(filter(None, [key, m.group(1)])), "unknown key"
        m = re.match(r"Object missing required field `(.+)`", what)
        if m:
            key, what = ".".join(filter(None, [key, m.group(1)])), "required key is missing"
        m = re.match(r"`(\w+)` (.+)", what)  # raised by a section's own checks
        if m:
            key, what = ".".join(filter(None, [key, m.group(1)])), m.group(2)
        raise ScenarioError(f"{path}: {key or '(top level)'}: {what}") from None
    except msgspec.DecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    sc = msgspec.structs.replace(sc, path=str(path))
    placement = sc.swarm.placement
    if sc.swarm.count is None:
        if not isinstance(placement, ListPlacement):
            raise ScenarioError(f"{path}: swarm.count: required key is missing (needed by a {placement.kind} placement)")
        sc = msgspec.structs.replace(sc, swarm=msgspec.structs.replace(sc.swarm, count=len(placement.positions)))
    elif isinstance(placement, ListPlacement) and sc.swarm.count > len(placement.positions):
        raise ScenarioError(
            f"{path}: swarm.count: {sc.swarm.count} exceeds the {len(placement.positions)} positions listed "
            "in swarm.placement.positions"
        )
    if count is not None:
        sc = sc.with_count(count)
    _check_cross_fields(sc)
    return sc


def _check_cross_fields(sc: Scenario) -> None:
    where = sc.path
    names = [o.name for o in sc.obstacles]
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise ScenarioError(f"{where}: obstacles.name: duplicate names {sorted(dup)}")
    if sc.run.dt_s > sc.run.duration_s:
        raise ScenarioError(f"{where}: run.dt_s: must not exceed run.duration_s ({sc.run.duration_s})")
    if sc.law.q_d <= sc.law.r:
        # The paper insists on q_d > r so a repelled agent leaves its neighbours' influence.
        raise ScenarioError(f"{where}: law.q_d: must exceed law.r ({sc.law.r}), as the paper requires")
    if sc.law.rho_min >= sc.law.rho0:
        # rho is floored at rho_min: it would never enter the band rho <= rho0, and obstacle avoidance would be off.
        raise ScenarioError(f"{where}: law.rho_min: must be less than law.rho0 ({sc.law.rho0}), "
                            "or obstacle avoidance is off")
    if sc.law.v_max > sc.kinematics.speed_max_mps:
        # The law would command speeds the vehicle cannot fly, and the bridge takes a setpoint up to 1.5 x
        # the vehicle's limit only to absorb rounding (adapters.zenoh_io.SPEED_MARGIN).
        raise ScenarioError(f"{where}: law.v_max: must not exceed kinematics.speed_max_mps "
                            f"({sc.kinematics.speed_max_mps}), the vehicle's speed limit")
    timeout = sc.bridge.setpoint_timeout_s
    if timeout and timeout < max(0.1, 3 / sc.rates.setpoint_hz):
        # Below the bridge's worst gap between setpoints (about 2.2 periods) the vehicle would drop out of
        # OFFBOARD/GUIDED while the bridge streams; ArduPilot takes 0.1 s at the least.
        raise ScenarioError(f"{where}: bridge.setpoint_timeout_s: expected 0 (leave the vehicle's own) or at least "
                            f"{max(0.1, 3 / sc.rates.setpoint_hz):g} s (0.1 s and 3 periods of rates.setpoint_hz)")
    ids = [v.id for v in sc.vehicles.entries]
    if len(set(ids)) != len(ids):
        raise ScenarioError(f"{where}: vehicles.entries.id: duplicate ids")
    if sc.vehicles.signing_key is not None and not re.fullmatch(r"[0-9a-fA-F]{64}", sc.vehicles.signing_key):
        raise ScenarioError(f"{where}: vehicles.signing_key: expected 64 hex characters (32 bytes)")
    for v in sc.vehicles.entries:
        if v.signing_key is not None and not re.fullmatch(r"[0-9a-fA-F]{64}", v.signing_key):
            raise ScenarioError(f"{where}: vehicles.entries.signing_key: expected 64 hex characters (32 bytes)")
