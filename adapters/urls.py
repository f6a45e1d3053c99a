"""MAVLink link URLs: one parser, rendered for either back end.

Accepted forms (pymavlink's and MAVSDK's spellings are both understood)::

    udpin:HOST:PORT      udpin://HOST:PORT     listen on UDP (the vehicle sends to us; PX4 SITL)
    udp:HOST:PORT        udp://HOST:PORT       same as udpin (pymavlink's meaning)
    udpout:HOST:PORT     udpout://HOST:PORT    send to the vehicle first (it answers our address)
    tcp:HOST:PORT        tcp://HOST:PORT       connect to a TCP server (ArduPilot SITL: 5760 + 10 i)
    serial:DEVICE[:BAUD] serial://DEVICE[:BAUD]  a serial port (default 57600 baud)
    /dev/ttyUSB0[:BAUD]  COM3[:BAUD]           a bare device name is a serial port

``LinkUrl.pymavlink()`` and ``LinkUrl.mavsdk()`` give the string each library expects.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["LinkUrl", "parse_url", "default_url"]

_NET = re.compile(r"^(udpin|udp|udpout|tcp):(?://)?(\[[^\]]*\]|[^:/]*):(\d{1,5})$")
_SERIAL = re.compile(r"^serial:(?://)?(.+?)(?::(\d+))?$")
_DEVICE = re.compile(r"^((?:/dev/|COM)[^:]+)(?::(\d+))?$")


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link: kind is "udpin", "udpout", "tcp" or "serial"."""

    kind: str
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600

    def pymavlink(self) -> str:
        """The connection string for ``pymavlink.mavutil.mavlink_connection``."""
        if self.kind == "serial":
            return self.device  # baud goes as a keyword
        return f"{self.kind}:{self.host}:{self.port}"

    def mavsdk(self) -> str:
        """The connection URL for MAVSDK's ``add_any_connection``."""
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        if self.kind == "tcp":
            return f"tcpout://{self.host}:{self.port}"
        return f"{self.kind}://{self.host}:{self.port}"

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"serial:{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def parse_url(text: str) -> LinkUrl:
    """Parse a link URL; raise ValueError naming the accepted forms."""
    s = text.strip()
    m = _NET.match(s)
    if m:
        kind, host, port = m.group(1), m.group(2).strip("[]"), int(m.group(3))
        if not 0 < port < 65536:
            raise ValueError(f"{text!r}: port {port} out of range 1..65535")
        if kind == "udp":
            kind = "udpin"
        if kind in ("udpout", "tcp") and not host:
            raise ValueError(f"{text!r}: {kind} needs a host to reach")
        return LinkUrl(kind, host or "0.0.0.0", port)
    m = _SERIAL.match(s) or _DEVICE.match(s)
    if m:
        return LinkUrl("serial", device=m.group(1), baud=int(m.group(2) or 57600))
    raise ValueError(
        f"{text!r}: not a MAVLink URL; expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
        "serial:DEVICE[:BAUD] or a device path (MAVSDK's udpin://HOST:PORT spelling is accepted too)"
    )


def default_url(host: str, port_base: int, index: int) -> LinkUrl:
    """The default link of vehicle ``index``: the PX4 SITL scheme, UDP in on port_base + index."""
    return LinkUrl("udpin", host, port_base + index)
