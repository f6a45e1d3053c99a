"""Shards: UAV id specs (``1-50,60``) and the claim every running shard answers on.

Two daemons must not guide the same UAV; the later start refuses (docs/daemon.md).
"""

from __future__ import annotations

from collections.abc import Iterable

import msgspec

from guidance.contracts.keys import Keys

__all__ = ["parse_uav_spec", "format_uav_spec", "claim_key", "ShardClaim", "ClaimConflict", "overlap"]


def parse_uav_spec(spec: str) -> list[int]:
    """UAV ids from ``"1-50,60"``: comma-separated ids and inclusive ranges, sorted, unique."""
    ids: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        if not part:
            raise ValueError(f"--uavs {spec!r}: empty item")
        lo_text, dash, hi_text = part.partition("-")
        try:
            lo = int(lo_text)
            hi = int(hi_text) if dash else lo
        except ValueError:
            raise ValueError(f"--uavs {spec!r}: {part!r} is not an id or a range like 1-50") from None
        if lo < 0 or hi < lo or hi > 2**31 - 1:
            raise ValueError(f"--uavs {spec!r}: {part!r} is not a range of ids >= 0, low to high")
        if hi - lo > 1_000_000:
            raise ValueError(f"--uavs {spec!r}: {part!r} spans more than a million ids")
        ids.update(range(lo, hi + 1))
    return sorted(ids)


def format_uav_spec(ids: Iterable[int]) -> str:
    """The compact spec of a set of ids: ``[1, 2, 3, 7]`` gives ``"1-3,7"``."""
    out: list[str] = []
    run: list[int] = []
    for i in sorted(set(ids)):
        if run and i == run[-1] + 1:
            run.append(i)
            continue
        if run:
            out.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
        run = [i]
    if run:
        out.append(str(run[0]) if len(run) == 1 else f"{run[0]}-{run[-1]}")
    return ",".join(out)


def claim_key(keys: Keys, shard: str) -> str:
    """Where a shard answers queries for its claim (see docs/daemon.md)."""
    return f"{keys.prefix}/claim/guidance/{shard}"


class ShardClaim(msgspec.Struct, kw_only=True):
    """What a running shard answers on ``{prefix}/claim/guidance/{shard}``.

    uavs: the claimed UAV ids as a spec (``"1-50,60"``), or ``"all"``.
    started: its start time (Unix s); nonce: breaks ties between simultaneous starts.
    """

    shard: str
    uavs: str
    started: float
    nonce: int
    pid: int = 0


class ClaimConflict(RuntimeError):
    """Another running shard already guides some of this shard's UAVs."""


def overlap(mine: set[int] | None, theirs: str) -> str:
    """A description of the UAVs two claims share ('' when they share none)."""
    if mine is None or theirs == "all":
        return "all UAVs" if mine is None and theirs == "all" else (
            "every UAV (it claims all)" if theirs == "all" else "every UAV it guides (this daemon claims all)")
    try:
        common = mine.intersection(parse_uav_spec(theirs))
    except ValueError:
        return ""
    return f"UAVs {format_uav_spec(common)}" if common else ""
