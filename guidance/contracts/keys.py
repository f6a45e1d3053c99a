"""The Zenoh key space: every key expression under one prefix (docs/architecture.md).

Key space (``prefix`` defaults to ``swarm/{scenario name}``)::

    {prefix}/state/{id}              UavState      adapter (bridge), per UAV
    {prefix}/setpoint/{id}           Setpoint      daemon, per UAV
    {prefix}/states/{source}         StateBatch    batched states (large swarms)
    {prefix}/setpoints/{shard}       SetpointBatch batched setpoints of a shard
    {prefix}/inputs/{shard}          TickInputs    daemon: which samples each tick used
    {prefix}/target                  Target        world, replay, or a target vehicle
    {prefix}/obstacle/{name}         ObstacleState world or replay
    {prefix}/status/{id}             VehicleStatus adapter: lifecycle phase
    {prefix}/world                   WorldStatus   world: scenario clock
    {prefix}/metrics/{part}/{name}   Metrics       any part
    {prefix}/alive/uav/{id}          liveliness token of a vehicle link
    {prefix}/alive/guidance/{shard}  liveliness token of a daemon shard
"""

from __future__ import annotations

__all__ = ["Keys"]


class Keys:
    """The key expressions under one prefix."""

    def __init__(self, prefix: str) -> None:
        if not prefix or prefix.startswith("/") or prefix.endswith("/") or any(c in prefix for c in "*$#?"):
            raise ValueError(f"Zenoh prefix {prefix!r}: expected key chunks like 'swarm/demo', no wildcards")
        self.prefix = prefix

    def state(self, uav_id: int | str) -> str:
        return f"{self.prefix}/state/{uav_id}"

    def setpoint(self, uav_id: int | str) -> str:
        return f"{self.prefix}/setpoint/{uav_id}"

    def state_batch(self, source: str) -> str:
        return f"{self.prefix}/states/{source}"

    def setpoint_batch(self, shard: str) -> str:
        return f"{self.prefix}/setpoints/{shard}"

    def tick_inputs(self, shard: str) -> str:
        return f"{self.prefix}/inputs/{shard}"

    @property
    def target(self) -> str:
        return f"{self.prefix}/target"

    def obstacle(self, name: str) -> str:
        return f"{self.prefix}/obstacle/{name}"

    def status(self, uav_id: int | str) -> str:
        return f"{self.prefix}/status/{uav_id}"

    @property
    def world(self) -> str:
        return f"{self.prefix}/world"

    def metrics(self, part: str, name: str) -> str:
        return f"{self.prefix}/metrics/{part}/{name}"

    def alive_uav(self, uav_id: int | str) -> str:
        return f"{self.prefix}/alive/uav/{uav_id}"

    def alive_guidance(self, shard: str) -> str:
        return f"{self.prefix}/alive/guidance/{shard}"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    def last_chunk(self, key: str) -> str:
        """The final chunk of a key (the id or name)."""
        return str(key).rsplit("/", 1)[-1]
