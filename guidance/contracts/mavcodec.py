"""The one fast MAVLink 2 framer and parser: the stand-in's packets and the bridge's fast path.

Why not pymavlink's ``MAVLink`` object for every packet: a packet here is one
``struct.pack`` of a precompiled layout plus a C CRC (``fastcrc``, the same one pymavlink
uses), about 1 us against pymavlink's 3.5 us to pack and 7 us to parse. Layouts and CRC
extras come from pymavlink's generated dialect, so they cannot drift from it
(tests/guidance/contracts/test_mavcodec.py checks both ways). Framing, MAVLink 2::

    STX 0xFD | len | incompat | compat | seq | sysid | compid | msgid (3, LE) | payload | crc (2)
    [signature: link_id (1) | timestamp (6, LE, 10 us since 2015-01-01) | sha256[:6]]

MAVLink 1 (STX 0xFE) is parsed, never sent. ``frame`` sends a payload as given (the
stand-in: untruncated); ``trim`` is the zero-trimming pymavlink does (the bridge). See
docs/sitl.md and docs/bridge.md.
"""

from __future__ import annotations

import hashlib
import re
import struct
import time
from dataclasses import dataclass
from typing import Iterator

import fastcrc
from pymavlink.dialects.v20 import ardupilotmega as dialect

__all__ = ["MsgType", "msg_type", "Signer", "frame", "trim", "checksum", "crc16", "CRC_BYTES", "Packet", "parse",
           "verify_signature", "verify_raw", "dialect", "signing_timestamp", "sign", "parse_signing_key", "SignatureCheck",
           "param_int", "NEW_STREAM_WINDOW", "MAX_SIGNING_STREAMS", "ParseStats"]

crc16 = fastcrc.crc16.mcrf4xx  # crc16(data[, start]): MAVLink's X.25 CRC; chain with the crc_extra byte
_HDR2_TAIL = struct.Struct("<BBBBBBHB")  # the header after the start byte
_CRC = struct.Struct("<H")
CRC_BYTES = tuple(_CRC.pack(c) for c in range(65536))  # a CRC as its two wire bytes, by value
_SIGNING_EPOCH = 1420070400.0  # 2015-01-01T00:00:00Z
MAVLINK_IFLAG_SIGNED = 0x01
# A packet with any other incompat flag set must be dropped (mavlink.io, Serialization >
# incompat_flags: "a MAVLink library must discard a packet if it does not understand any flag").
_IFLAG_UNKNOWN = 0xFF & ~MAVLINK_IFLAG_SIGNED
# Streams one SignatureCheck keeps; a new one past this is refused, as the C library's
# mavlink_signature_check does past MAVLINK_MAX_SIGNING_STREAMS (16 there). Only a key holder
# can add a stream (the signature is checked first): 64 leaves room for a few ground stations,
# their components and restarted links (pymavlink numbers link ids per process).
MAX_SIGNING_STREAMS = 64
# A new signing stream is accepted only if its timestamp is at most one minute behind ours
# (mavlink.io, Message Signing > Timestamp handling; pymavlink's check_signature: 6000 * 1000).
NEW_STREAM_WINDOW = 60 * 100_000  # in signing units of 10 us
_INT32 = (1 << 31) - 1


def param_int(value: float, default: int = -1) -> int:
    """A MAVLink float that carries an integer (a MAV_CMD param, ...) as an int: truncated, as C casts.

    NaN, infinity and anything beyond int32 give ``default``: ``int()`` of them raises
    (OverflowError, ValueError), and one hostile packet must not stop a vehicle.
    """
    if value != value or not -_INT32 <= value <= _INT32:  # NaN compares False both ways
        return default
    return int(value)


def parse_signing_key(text: str) -> bytes:
    """A MAVLink 2 signing key from 64 hex characters (32 bytes); ValueError saying what is expected."""
    text = text.strip()
    if not re.fullmatch(r"[0-9a-fA-F]{64}", text):
        raise ValueError("expected 64 hex characters (32 bytes)")
    return bytes.fromhex(text)


@dataclass(frozen=True)
class MsgType:
    """One message's layout, from pymavlink's generated dialect."""

    id: int
    name: str
    crc_extra: int
    layout: struct.Struct  # payload layout in wire order (fields sorted by size, extensions last)
    fields: tuple[str, ...]  # wire-order field names
    extra_byte: bytes  # crc_extra as one byte, appended to the CRC input
    counts: tuple[int, ...]  # struct items per field: 1, or the array length (char arrays are 1)

    def pack(self, *values) -> bytes:
        """Payload bytes from values in wire order (arrays flattened)."""
        return self.layout.pack(*values)

    def pack_kw(self, **values) -> bytes:
        """Payload bytes from field values by name; missing fields are zero, arrays are sequences."""
        flat: list = []
        for name, count in zip(self.fields, self.counts):
            v = values.get(name)
            if count == 1:
                flat.append(0 if v is None else v)
            else:
                seq = list(v) if v is not None else []
                flat.extend(seq + [0] * (count - len(seq)))
        return self.layout.pack(*flat)

    def unpack(self, payload: bytes) -> tuple:
        """Values in wire order; a truncated payload is zero-padded first, as the spec says."""
        size = self.layout.size
        if len(payload) < size:
            payload = payload + bytes(size - len(payload))
        return self.layout.unpack_from(payload)

    def as_dict(self, payload: bytes) -> dict:
        """Field name -> value (arrays of numbers are left flattened; use only for simple messages)."""
        return dict(zip(self.fields, self.unpack(payload)))


_types: dict[int, MsgType] = {}


def msg_type(msgid: int) -> MsgType | None:
    """The layout of a message id in the ardupilotmega dialect (which includes common), or None."""
    mt = _types.get(msgid)
    if mt is None:
        cls = dialect.mavlink_map.get(msgid)
        if cls is None:
            return None
        mt = MsgType(
            id=msgid,
            name=cls.msgname,
            crc_extra=cls.crc_extra,
            layout=struct.Struct(cls.unpacker.format),
            fields=tuple(cls.ordered_fieldnames),
            extra_byte=bytes([cls.crc_extra]),
            counts=tuple(1 if kind == "s" or not num else int(num)
                         for num, kind in re.findall(r"(\d*)([a-zA-Z?])", cls.unpacker.format)),
        )
        if len(mt.counts) != len(mt.fields):
            raise RuntimeError(f"cannot read the layout of {mt.name}: {cls.unpacker.format}")
        _types[msgid] = mt
    return mt


def checksum(mt: MsgType, body: bytes) -> int:
    """The CRC of a packet: ``body`` is the header after the start byte plus the payload."""
    return crc16(mt.extra_byte, crc16(body))


def trim(payload: bytes) -> bytes:
    """MAVLink 2's zero-trimming of a payload (what pymavlink sends): trailing zeros dropped, one byte kept."""
    return payload.rstrip(b"\0") or payload[:1]


def signing_timestamp(now: float | None = None) -> int:
    """MAVLink signing time: units of 10 us since 2015-01-01 (wall clock)."""
    return int(((time.time() if now is None else now) - _SIGNING_EPOCH) * 1e5)


class Signer:
    """Signs outgoing packets of one link: a 32-byte key, a link id and a rising timestamp.

    The timestamp is the newest of: the last one sent + 1, the wall clock, and (given a
    ``check``, the receiving side of the same end) the newest accepted + 1, as the spec, the C
    library (``mavlink_signature_check`` raises ``signing->timestamp``) and pymavlink
    (``check_signature``) do: a peer whose clock runs ahead must not see our packets as a
    stream over a minute old.
    """

    def __init__(self, key: bytes, link_id: int = 0, check: "SignatureCheck | None" = None) -> None:
        if len(key) != 32:
            raise ValueError("MAVLink signing key must be 32 bytes")
        self.key = key
        self.link_id = link_id
        self.timestamp = 0
        self.check = check

    def signature(self, packet: bytes) -> bytes:
        """The 13 signature bytes for a packet (header..crc, incompat flag already set)."""
        ts = max(self.timestamp + 1, signing_timestamp())
        check = self.check
        if check is not None and check.timestamp >= ts:
            ts = check.timestamp + 1
        self.timestamp = ts
        return sign(packet, self.key, self.link_id, ts)


def sign(packet: bytes, key: bytes, link_id: int, timestamp: int) -> bytes:
    """The 13 signature bytes of a packet (header..crc, signed flag set): link id, timestamp (6, LE), sha256[:6]."""
    tail = bytes([link_id]) + timestamp.to_bytes(6, "little")
    return tail + hashlib.sha256(key + packet + tail).digest()[:6]


def frame(mt: MsgType, payload: bytes, seq: int, sysid: int, compid: int, signer: Signer | None = None) -> bytes:
    """A whole MAVLink 2 packet."""
    msgid = mt.id
    body = _HDR2_TAIL.pack(len(payload), MAVLINK_IFLAG_SIGNED if signer else 0, 0, seq & 0xFF, sysid, compid,
                           msgid & 0xFFFF, msgid >> 16) + payload
    packet = b"\xfd" + body + CRC_BYTES[crc16(mt.extra_byte, crc16(body))]  # checksum(), inlined: the hot path
    if signer is not None:
        packet += signer.signature(packet)
    return packet


@dataclass(slots=True)
class Packet:
    """One parsed packet; ``signed`` is True when it carried a signature (checked by the caller)."""

    msgid: int
    seq: int
    sysid: int
    compid: int
    payload: bytes
    signed: bool
    raw: bytes  # the whole packet, for signature checks and logs
    version: int


class ParseStats:
    """What ``parse`` dropped: ``garbage``, each run of bytes that framed no packet (not a start
    byte, a bad CRC, an unknown id, cut short); ``unknown_flags``, packets that framed but carry
    an incompat flag other than "signed". Counted only off the good path: no cost per packet."""

    __slots__ = ("garbage", "unknown_flags")

    def __init__(self) -> None:
        self.garbage = 0
        self.unknown_flags = 0


def parse(data: bytes, stats: ParseStats | None = None) -> Iterator[Packet]:
    """Packets in one datagram, CRC-checked; bytes that do not frame a known message are skipped.

    Garbage before a packet is skipped to the next start byte. A packet of an id unknown to the
    dialect cannot be CRC-checked and is skipped, as a MAVLink router would. A MAVLink 2 packet
    with an incompat flag other than "signed" is dropped whole, as the spec says (counted in
    ``stats.unknown_flags``).
    """
    n = len(data)
    i = 0
    while i < n:
        stx = data[i]
        if stx == 0xFD:  # MAVLink 2: 10 header bytes, seq at 4, a 3-byte msgid at 7
            if i + 12 > n:
                if stats is not None:
                    stats.garbage += 1
                return
            iflags = data[i + 2]
            plen, signed, head, at, version = data[i + 1], bool(iflags & MAVLINK_IFLAG_SIGNED), 10, i + 4, 2
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
        elif stx == 0xFE:  # MAVLink 1: 6 header bytes, seq at 2, a 1-byte msgid at 5
            if i + 8 > n:
                if stats is not None:
                    stats.garbage += 1
                return
            plen, signed, head, at, version = data[i + 1], False, 6, i + 2, 1
            msgid = data[i + 5]
        else:
            if stats is not None:
                stats.garbage += 1
            nxt = [p for p in (data.find(b"\xfd", i + 1), data.find(b"\xfe", i + 1)) if p >= 0]
            if not nxt:
                return
            i = min(nxt)
            continue
        crc_end = i + head + plen
        end = crc_end + 2 + (13 if signed else 0)
        if end > n:
            if stats is not None:
                stats.garbage += 1
            return
        mt = msg_type(msgid)
        if mt is None or checksum(mt, data[i + 1:crc_end]) != (data[crc_end] | (data[crc_end + 1] << 8)):
            if stats is not None:
                stats.garbage += 1
            i += 1
            continue
        if version == 2 and iflags & _IFLAG_UNKNOWN:  # framed and CRC-checked, but a flag we do not understand
            if stats is not None:
                stats.unknown_flags += 1
            i = end
            continue
        yield Packet(msgid, data[at], data[at + 1], data[at + 2], data[i + head:crc_end], signed, data[i:end], version)
        i = end


def verify_signature(packet: Packet, key: bytes) -> tuple[bool, int, int]:
    """(valid, link_id, timestamp) of a signed MAVLink 2 packet under ``key``."""
    if not packet.signed:
        return False, -1, -1
    return verify_raw(packet.raw, key)


def verify_raw(raw: bytes, key: bytes) -> tuple[bool, int, int]:
    """(valid, link_id, timestamp) of the bytes of one signed MAVLink 2 packet under ``key``."""
    if len(raw) < 13:
        return False, -1, -1
    tail = raw[-13:-6]
    ok = hashlib.sha256(key + raw[:-6]).digest()[:6] == raw[-6:]
    return ok, tail[0], int.from_bytes(tail[1:7], "little")


class SignatureCheck:
    """The receiving side of MAVLink 2 signing on one end: signature, then timestamp, per stream.

    A stream is (channel, sysid, compid, link id), the channel being whatever the caller
    keys its links by (ArduPilot shares one table across its links: GCS_Signing.cpp). A packet
    is accepted when its signature verifies and its timestamp is newer than the last one
    accepted on its stream; the first packet of a stream, when its timestamp is at most
    ``NEW_STREAM_WINDOW`` (one minute) behind this end's own timestamp (the newest of the wall
    clock and every timestamp accepted) and fewer than ``max_streams`` are known. The signature
    is checked first, so a forged packet cannot move a stream's timestamp nor add a stream
    (pymavlink records the timestamp before it checks the signature).
    """

    def __init__(self, key: bytes, max_streams: int = MAX_SIGNING_STREAMS) -> None:
        self.key = key
        self.max_streams = max_streams
        self.streams: dict[tuple, int] = {}
        self.timestamp = 0  # the newest timestamp accepted

    def check(self, packet: Packet, channel: object = 0) -> str | None:
        """None for an accepted packet, else why not: "bad_signature", "replayed", "too_old" or "too_many_streams"."""
        return self.check_raw(packet.raw, packet.sysid, packet.compid, channel)

    def check_raw(self, raw: bytes, sysid: int, compid: int, channel: object = 0) -> str | None:
        """``check`` of the bytes of one signed packet from (sysid, compid)."""
        ok, link_id, ts = verify_raw(raw, self.key)
        if not ok:
            return "bad_signature"
        stream = (channel, sysid, compid, link_id)
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replayed"
        elif ts + NEW_STREAM_WINDOW < max(self.timestamp, signing_timestamp()):
            return "too_old"
        elif len(self.streams) >= self.max_streams:
            return "too_many_streams"
        self.streams[stream] = ts
        if ts > self.timestamp:
            self.timestamp = ts
        return None
