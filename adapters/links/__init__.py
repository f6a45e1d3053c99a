"""One vehicle's MAVLink link, whichever library drives it: the interface and its back ends."""

from __future__ import annotations

from adapters.links.base import END_ACTIONS, Link, Pending, Telemetry
from adapters.urls import LinkUrl

__all__ = ["make_link", "Link", "Pending", "Telemetry", "END_ACTIONS"]

def make_link(backend: str, url: LinkUrl, **kw) -> Link:
    """A link for back end ``backend`` ("pymavlink" or "mavsdk")."""
    if backend == "pymavlink":
        from adapters.links.pymavlink_link import PymavlinkLink

        return PymavlinkLink(url, **kw)
    if backend == "mavsdk":
        from adapters.links.mavsdk_link import MavsdkLink

        return MavsdkLink(url, **kw)
    raise ValueError(f"unknown back end {backend!r}: expected pymavlink or mavsdk")
