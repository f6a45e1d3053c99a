"""The pymavlink back end: MAVLink 2 over UDP, TCP or serial, read without blocking.

Commands are COMMAND_LONG resent every ``resend_s`` until COMMAND_ACK (bounded by
``tries``); the takeoff altitude is the PARAM_SET of PX4's MIS_TAKEOFF_ALT, confirmed by
its PARAM_VALUE echo. Setpoints are SET_POSITION_TARGET_LOCAL_NED, frame LOCAL_NED,
type_mask 3527 (velocity only), sent by the bridge at its setpoint rate.
"""

from __future__ import annotations

import logging
import math
import os
import socket
import struct
import sys
import time

os.environ.setdefault("MAVLINK20", "1")  # signing and PX4 need MAVLink 2; set before pymavlink loads a dialect

from pymavlink import mavutil  # noqa: E402

from adapters.links.base import Link, Pending  # noqa: E402
from adapters.links.rate import RateKeeper  # noqa: E402
from adapters.links.tcp import TcpConnection  # noqa: E402
from adapters.urls import LinkUrl  # noqa: E402
from guidance.contracts.mavcodec import (  # noqa: E402
    SignatureCheck,
    checksum,
    frame,
    msg_type,
    sign,
    signing_timestamp,
    trim,
)

__all__ = ["PymavlinkLink", "TYPE_MASK_VELOCITY", "QUIET_STREAMS", "px4_custom_mode", "result_name"]

log = logging.getLogger("adapters.pymavlink")
mavlink = mavutil.mavlink

TYPE_MASK_VELOCITY = 3527  # 0b0000110111000111: velocity only
FRAME_LOCAL_NED = mavlink.MAV_FRAME_LOCAL_NED

PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
PX4_SUB_LOITER = 3
AP_GUIDED, AP_LOITER = 4, 5
CUSTOM = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
ARMED_FLAG = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
NAN = math.nan

# ---- fast paths for unsigned MAVLink 2 (the per-packet hot spots; pymavlink elsewhere)
# Out: SET_POSITION_TARGET_LOCAL_NED framed by guidance.contracts.mavcodec, zero-trimmed: the
# bytes pymavlink's encode + pack give (tests/adapters/links/test_pymavlink_link.py compares
# them), in ~3 us instead of ~20.
_SPT = msg_type(mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED)
_spt_pack = _SPT.layout.pack  # MsgType.pack without its call: 0.3 us of the ~3
# In: datagrams are walked packet by packet; only the messages _handle acts on are decoded
# (GLOBAL_POSITION_INT by mavcodec, the rare rest by pymavlink); the stand-in or PX4 sends
# about 3 times as many it ignores (LOCAL_POSITION_NED, ATTITUDE, SYS_STATUS, ...).
_GPI = msg_type(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)
_GPI_ID = _GPI.id
# What the bridge never reads and a vehicle streams at the telemetry rate (PX4's default
# streams, the stand-in's): LOCAL_POSITION_NED and ATTITUDE. Switched off with
# ``--quiet-streams`` only: another ground station on the same link may want them.
QUIET_STREAMS = (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE)
QUIET_TRIES = 5
_WANTED = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_COMMAND_ACK,
                     mavlink.MAVLINK_MSG_ID_PARAM_VALUE, mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                     mavlink.MAVLINK_MSG_ID_STATUSTEXT, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
                     mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT})
HOME_REQUEST_S = 2.0  # REQUEST_MESSAGE(HOME_POSITION) spacing while no home is known
# Linux's SO_TIMESTAMPNS (= SCM_TIMESTAMPNS; socket(7)), which Python's socket module does not name:
# the kernel stamps each datagram with the CLOCK_REALTIME of its arrival, read back by recvmsg.
_SO_TIMESTAMPNS = 35
_STAMP_SPACE = socket.CMSG_SPACE(16)  # one struct timespec (two 64-bit fields)


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: main << 16 | sub << 24."""
    return (main << 16) | (sub << 24)


def result_name(result: int) -> str:
    e = mavlink.enums["MAV_RESULT"].get(result)
    return e.name if e else f"MAV_RESULT_{result}"


class _Cmd:
    def __init__(self, pending: Pending, command: int, params: tuple, tries: int) -> None:
        self.pending, self.command, self.params, self.tries_left = pending, command, params, tries
        self.sent = 0
        self.next_t = 0.0


class PymavlinkLink(Link):
    name = "pymavlink"

    def __init__(self, url: LinkUrl, *, source_system: int = 245, source_component: int = 190,
                 resend_s: float = 0.5, tries: int = 5, quiet_streams: tuple[int, ...] = (), **kw) -> None:
        super().__init__(url, **kw)
        # Message ids to switch off once positions flow (SET_MESSAGE_INTERVAL -1; opt-in, see QUIET_STREAMS)
        self.quiet_streams = tuple(quiet_streams)
        self._quiet_seen: set[int] = set()  # of those, the ones that still arrived since the last request
        self._quiet_tries = 0
        self._next_quiet = 0.0
        self.source_system, self.source_component = source_system, source_component
        self.resend_s, self.tries = resend_s, tries
        self.conn = None
        self._cmds: dict[int, _Cmd] = {}
        self._params: dict[str, tuple[Pending, float, int, float]] = {}
        self._next_hb = 0.0
        self.rates = RateKeeper(self.telemetry_hz)
        self._next_home_req = 0.0
        self._boot = time.monotonic()
        self._compid = 1
        self._base_mode = 0
        self._fast_out = self._fast_in = self._kernel_stamps = False
        self._arrived: float | None = None  # the kernel's arrival time (Unix s) of the datagram being read
        self.skipped = 0  # packets not decoded (messages the bridge does not act on)
        self.received = 0  # packets decoded: every valid one that is not skipped (of any sysid)
        self.signature_refused: dict[str, int] = {}  # signed packets refused, by reason (SignatureCheck's)
        self._sigcheck: SignatureCheck | None = None
        self._signer = None  # frame()'s signer for the fast setpoint path: this link when signed
        self._passed = False  # a packet of the datagram being read passed every check (its sender may be learned)
        self._text_chunks: dict[int, list[str]] = {}  # STATUSTEXT id -> chunks so far

    # ------------------------------------------------------------------ lifetime
    def open(self) -> None:
        kw = dict(source_system=self.source_system, source_component=self.source_component, dialect="ardupilotmega")
        if self.url.kind == "serial":
            kw["baud"] = self.url.baud
        if self.url.kind == "tcp":  # pymavlink's parser, without its blocking connect and reconnect
            self.conn = TcpConnection(self.url.host, self.url.port, source_system=self.source_system,
                                      source_component=self.source_component)
        else:
            self.conn = mavutil.mavlink_connection(self.url.pymavlink(), **kw)
        if self.signing_key:
            # Outgoing messages are signed; incoming ones must carry a valid signature. The link id
            # is pymavlink's: a per-process counter, 0 for the first signed link, 1 for the next, ...
            self.conn.setup_signing(self.signing_key, sign_outgoing=True, allow_unsigned_callback=None)
            # pymavlink's check_signature records a stream's timestamp before it checks the signature:
            # one forged packet stamped 2^48 - 1 with the vehicle's ids would lock the vehicle out,
            # and each forged one adds a stream. Checked signature first, on a bounded table, instead.
            self._sigcheck = SignatureCheck(self.signing_key)
            self.conn.mav.check_signature = self._check_signature
            self._signer = self
        # The fast paths: MAVLink 2; out, signed too (on pymavlink's signing state, see velocity_packet);
        # in, UDP, where a datagram is read whole; signed, every packet the bridge acts on goes to
        # pymavlink's parser, which verifies it (no direct GLOBAL_POSITION_INT decoding).
        self._fast_out = float(mavutil.mavlink.WIRE_PROTOCOL_VERSION) == 2.0
        self._fast_in = self._fast_out and isinstance(self.conn, mavutil.mavudp)
        self._kernel_stamps = self._fast_in and _stamp_arrivals(self.conn.port)
        self._gpi_direct = not self.signing_key
        self.is_open = True

    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """pymavlink's ``MAVLink.check_signature`` (same call), by ``SignatureCheck``: signature first.

        An accepted timestamp raises the link's own (what it signs with next), as pymavlink does.
        """
        why = self._sigcheck.check_raw(bytes(msgbuf), src_system, src_component)
        if why is None:
            signing = self.conn.mav.signing
            if self._sigcheck.timestamp > signing.timestamp:
                signing.timestamp = self._sigcheck.timestamp
            return True
        n = self.signature_refused.get(why, 0)
        self.signature_refused[why] = n + 1
        if not n:
            hint = " (key mismatch?)" if why == "bad_signature" else ""
            log.warning("%s: signed packets refused: %s%s (counted, logged once)", self.url, why, hint)
        return False

    def in_counts(self) -> dict[str, int]:
        """What came in on this link, by fate (for the bridge's metrics): packets decoded
        (``received``), not decoded (``skipped``), refused (``rejected``: bad CRC, cut short, another
        system's, bad signature, ...) and, signed, refused by the signature check per reason
        (``signature_<reason>``; pymavlink's ``badsig_count`` counts them all)."""
        counts = {"received": self.received, "skipped": self.skipped, "rejected": self.telem.rejected}
        for why, n in self.signature_refused.items():
            counts[f"signature_{why}"] = n
        return counts

    def close(self) -> None:
        if self.conn is not None:
            try:
                self.conn.close()
            except OSError:
                pass
        self.conn = None
        self.is_open = False

    def fileno(self) -> int | None:
        if self.conn is None:
            return None
        if isinstance(self.conn, TcpConnection):
            return self.conn.socket_fd()
        port = getattr(self.conn, "port", None)
        if port is not None and hasattr(port, "fileno"):
            return port.fileno()
        fd = getattr(self.conn, "fd", None)
        return fd if isinstance(fd, int) and fd >= 0 else None

    # ------------------------------------------------------------------ receive
    def pump(self) -> None:
        if self.conn is None:
            return
        if self._sigcheck is not None:
            # At least the wall clock: a restarted peer whose clock is ours must not find a link
            # that has been quiet for over a minute "too old" as a new stream.
            signing = self.conn.mav.signing
            now = signing_timestamp()
            if now > signing.timestamp:
                signing.timestamp = now
        if self._fast_in:
            self._pump_udp()
            return
        for _ in range(1000):  # bounded: one call drains at most this many messages
            try:
                msg = self.conn.recv_msg()
            except (OSError, ConnectionError) as exc:
                log.debug("%s: read failed: %s", self.url, exc)
                return
            if msg is None:
                return
            self._handle(msg)

    def _pump_udp(self) -> None:
        """Read datagrams off the UDP socket and decode only what ``_handle`` acts on (bounded)."""
        conn = self.conn
        sock = conn.port
        wanted, skipped, quiet = _WANTED, 0, self.quiet_streams
        learn = conn.udp_server
        stamps = self._kernel_stamps
        for _ in range(1000):
            try:
                if stamps:
                    data, anc, _flags, addr = sock.recvmsg(65535, _STAMP_SPACE)
                    self._arrived = _arrival(anc)
                else:
                    data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # e.g. ECONNREFUSED on udpout before the peer listens
                log.debug("%s: read failed: %s", self.url, exc)
                break
            i, n = 0, len(data)
            if not n:  # an empty datagram: no MAVLink peer sends one
                self.telem.rejected += 1
                continue
            self._passed = False
            gpi_direct = self._gpi_direct
            while i < n:
                if data[i] != 0xFD or n - i < 12:  # MAVLink 1, or not a packet start: pymavlink's parser
                    self._parse_rest(data[i:])
                    self._end_datagram()
                    break
                plen = data[i + 1]
                end = i + 12 + plen + (13 if data[i + 2] & 1 else 0)
                if end > n:  # a packet cut short: a datagram is whole or nothing, the rest never comes
                    self.telem.rejected += 1
                    break
                msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
                if msgid == _GPI_ID and gpi_direct:
                    self._gpi_packet(data, i, plen)
                elif msgid in wanted or msgid == _GPI_ID:
                    self._parse_rest(data[i:end])
                else:
                    skipped += 1
                    if quiet and msgid in quiet:
                        self._quiet_seen.add(msgid)
                i = end
            if learn and self._passed:
                # What mavudp.recv does (the address our writes go to), but only for a sender one of
                # whose packets passed (CRC, the vehicle's system id, the signature): any datagram
                # would otherwise add a destination for every setpoint, for good with udp_timeout 0.
                if addr not in conn.clients:
                    conn.clients.add(addr)
                conn.clients_last_alive[addr] = time.time()
        self._arrived = None
        self.skipped += skipped

    def _end_datagram(self) -> None:
        """Drop what pymavlink's parser still holds at the end of a datagram (a packet cut short), counted.

        Over UDP the rest of a packet never comes in the next datagram; kept, those bytes would
        swallow the start of the next, good, datagram.
        """
        mav = self.conn.mav
        if mav.buf_len() > 0:
            self.telem.rejected += 1
            mav.buf = bytearray()
            mav.buf_index = 0
            mav.expected_length = mavlink.HEADER_LEN_V1 + 2

    def _parse_rest(self, chunk: bytes) -> None:
        mav = self.conn.mav
        msg = mav.parse_char(chunk)
        for _ in range(64):  # bounded: the messages left in pymavlink's buffer
            if msg is None:
                return
            self.conn.post_message(msg)
            self._handle(msg)
            msg = mav.parse_char(b"")

    def _gpi_packet(self, data: bytes, i: int, plen: int) -> None:
        """GLOBAL_POSITION_INT at data[i:], checked (CRC) and unpacked without a pymavlink object."""
        body_end = i + 10 + plen
        if int.from_bytes(data[body_end:body_end + 2], "little") != checksum(_GPI, data[i + 1:body_end]):
            self.telem.rejected += 1  # what pymavlink reports as BAD_DATA
            return
        if data[i + 2] & 0xFE:  # an incompat flag other than "signed": dropped, as pymavlink's parser does
            self.telem.rejected += 1
            return
        src = data[i + 5]
        t = self.telem
        self.received += 1
        if t.sysid == 0 or src != t.sysid:
            t.rejected += t.sysid != 0
            return
        self._passed = True
        t.msg_rx = time.monotonic()  # any valid message shows the link is up
        self._position(*_GPI.unpack(data[i + 10:body_end]))  # zero-pads what MAVLink 2 trimmed

    def _position(self, time_boot_ms: int, lat: int, lon: int, alt: int, relative_alt: int, vx: int, vy: int, vz: int,
                  hdg: int = 0) -> None:
        t = self.telem
        if 0 <= time_boot_ms + 2000 < t.time_boot_ms:
            t.reboots += 1
            log.warning("%s: time_boot_ms went back from %d to %d: vehicle rebooted", self.url, t.time_boot_ms, time_boot_ms)
        t.time_boot_ms = time_boot_ms
        t.pos_rx, t.pos_rx_wall = time.monotonic(), time.time()
        if self._arrived is not None and self._arrived < t.pos_rx_wall:
            # Read late (the bridge's loop was busy): the position is as old as its arrival, not its reading.
            t.pos_rx -= t.pos_rx_wall - self._arrived
            t.pos_rx_wall = self._arrived
        t.pos_count += 1
        t.lat_deg, t.lon_deg = lat * 1e-7, lon * 1e-7
        t.alt_amsl_m, t.rel_alt_m = alt * 1e-3, relative_alt * 1e-3
        t.vn, t.ve, t.vd = vx * 1e-2, vy * 1e-2, vz * 1e-2
        if self.on_position:
            self.on_position(t)

    def _handle(self, msg) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.telem.rejected += 1
            return
        src = msg.get_srcSystem()
        t = self.telem
        self.received += 1
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS or msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                return
            if t.sysid == 0:
                if self.want_sysid is not None and src != self.want_sysid:
                    t.rejected += 1
                    return
                t.sysid, self._compid = src, msg.get_srcComponent()
            if src != t.sysid:
                t.rejected += 1
                return
            self._passed = True
            now = time.monotonic()
            t.msg_rx = t.hb_rx = now
            t.hb_count += 1
            t.autopilot = "ardupilot" if msg.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA else "px4"
            t.armed = bool(msg.base_mode & ARMED_FLAG)
            self._base_mode = msg.base_mode
            t.mode = mavutil.mode_string_v10(msg)
            if t.autopilot == "px4":
                t.external = (msg.custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
            else:
                t.external = msg.custom_mode == AP_GUIDED
            return
        if t.sysid == 0 or src != t.sysid:
            t.rejected += t.sysid != 0  # another system's message on this link
            return
        self._passed = True
        t.msg_rx = time.monotonic()
        if kind == "GLOBAL_POSITION_INT":
            self._position(msg.time_boot_ms, msg.lat, msg.lon, msg.alt, msg.relative_alt, msg.vx, msg.vy, msg.vz)
        elif kind == "COMMAND_ACK":
            cmd = self._cmds.get(msg.command)
            if cmd is None:
                return
            if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
                cmd.next_t = time.monotonic() + 2 * self.resend_s
                return
            del self._cmds[msg.command]
            cmd.pending.resolve(msg.result == mavlink.MAV_RESULT_ACCEPTED, result_name(msg.result))
        elif kind == "PARAM_VALUE":
            name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
            entry = self._params.get(name.rstrip("\x00"))
            if entry and abs(msg.param_value - entry[1]) < 1e-3:
                del self._params[name]
                entry[0].resolve(True, "PARAM_VALUE")
        elif kind == "HOME_POSITION":
            if msg.latitude == 0 and msg.longitude == 0:  # "null island": no home yet, never a home
                return
            t.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif kind == "GPS_RAW_INT":
            t.fix_type = int(msg.fix_type)
        elif kind == "EKF_STATUS_REPORT":
            t.ekf_flags = int(msg.flags)
        elif kind == "STATUSTEXT":
            self._statustext(msg)

    def _statustext(self, msg) -> None:
        """Record a STATUSTEXT; a MAVLink 2 text longer than 50 bytes comes in chunks of one ``id`` (``chunk_seq``
        0, 1, ...; the last one shorter than 50 bytes), which pymavlink does not join: join them here."""
        text = msg.text if isinstance(msg.text, str) else msg.text.decode("utf-8", "replace")
        text = text.split("\x00", 1)[0]
        text_id = getattr(msg, "id", 0)
        if not text_id:
            self.telem.add_statustext(text.strip(), msg.severity)
            return
        parts = self._text_chunks.setdefault(text_id, [])
        parts.append(text)
        if len(text.encode()) < 50 or len(parts) >= 8:  # the last chunk (or a bound on a lost one)
            del self._text_chunks[text_id]
            self.telem.add_statustext("".join(parts).strip(), msg.severity)

    # ------------------------------------------------------------------ send
    def service(self, now: float) -> None:
        if self.conn is None:
            return
        if now >= self._next_hb:
            self._next_hb = now + 1.0
            self._send(self.conn.mav.heartbeat_send, mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                       mavlink.MAV_STATE_ACTIVE)
        if isinstance(self.conn, TcpConnection):
            self.conn.poll(now)
        t = self.telem
        if t.sysid:
            why = self.rates.due(now, t.pos_count)
            if why:
                self._request_streams(why)
            t.pos_rate_hz = self.rates.rate_hz
            if t.home is None and now >= self._next_home_req:
                # ArduPilot sends HOME_POSITION once its home is set (and on request); PX4 streams it.
                self._next_home_req = now + HOME_REQUEST_S
                self._send(self.conn.mav.command_long_send, t.sysid, self._compid, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                           mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
        if self.quiet_streams and self.telem.pos_count and now >= self._next_quiet and self._quiet_tries < QUIET_TRIES:
            # Fire and forget, checked by what still arrives: resent (bounded) while a quiet stream is seen.
            ids = self.quiet_streams if self._quiet_tries == 0 else tuple(sorted(self._quiet_seen))
            if ids:
                self._quiet_tries += 1
                for mid in ids:
                    self._send(self.conn.mav.command_long_send, self.telem.sysid, self._compid,
                               mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid, -1, 0, 0, 0, 0, 0)
            self._quiet_seen.clear()
            self._next_quiet = now + 2.0
        for cid, cmd in list(self._cmds.items()):
            if now < cmd.next_t:
                continue
            if cmd.tries_left <= 0:
                del self._cmds[cid]
                cmd.pending.resolve(False, f"TIMEOUT (no COMMAND_ACK after {cmd.sent} sends)")
                continue
            cmd.tries_left -= 1
            self._send(self.conn.mav.command_long_send, self.telem.sysid, self._compid, cmd.command,
                       min(cmd.sent, 255), *cmd.params)
            cmd.sent += 1
            cmd.next_t = now + self.resend_s
        for name, (pending, value, tries_left, next_t) in list(self._params.items()):
            if now < next_t:
                continue
            if tries_left <= 0:
                del self._params[name]
                pending.resolve(False, f"TIMEOUT (no PARAM_VALUE for {name})")
                continue
            self._send(self.conn.mav.param_set_send, self.telem.sysid, self._compid, name.encode(), value,
                       mavlink.MAV_PARAM_TYPE_REAL32)
            self._params[name] = (pending, value, tries_left - 1, now + self.resend_s)

    def _request_streams(self, why: str) -> None:
        """Ask for GLOBAL_POSITION_INT at the telemetry rate (SET_MESSAGE_INTERVAL; ArduPilot: REQUEST_DATA_STREAM too)."""
        t = self.telem
        (log.info if self.rates.requests <= 1 or "Hz where" in why else log.debug)("%s: %s", self.url, why)
        if t.autopilot == "ardupilot":  # streams only on request; PX4 ignores REQUEST_DATA_STREAM
            rate = max(1, int(round(self.telemetry_hz)))
            self._send(self.conn.mav.request_data_stream_send, t.sysid, self._compid,
                       mavlink.MAV_DATA_STREAM_POSITION, rate, 1)
            self._send(self.conn.mav.request_data_stream_send, t.sysid, self._compid,
                       mavlink.MAV_DATA_STREAM_EXTENDED_STATUS, 2, 1)  # SYS_STATUS, GPS_RAW_INT
        self._send(self.conn.mav.command_long_send, t.sysid, self._compid,
                   mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                   1e6 / self.telemetry_hz, 0, 0, 0, 0, 0)

    def _send(self, fn, *args) -> None:
        try:
            fn(*args)
        except OSError as exc:  # e.g. udpin before the peer's address is known, or a dropped TCP link
            log.debug("%s: send failed: %s", self.url, exc)

    def command(self, what: str, command: int, *params: float) -> Pending:
        """Send COMMAND_LONG until acknowledged (bounded); a new one replaces a pending one of the same id."""
        p = Pending(what)
        params = tuple(params) + (0.0,) * (7 - len(params))
        old = self._cmds.get(command)
        if old:
            old.pending.resolve(False, "SUPERSEDED")
        self._cmds[command] = _Cmd(p, command, params, self.tries)
        self.service(time.monotonic())
        return p

    def set_param(self, name: str, value: float) -> Pending:
        p = Pending(f"set {name}")
        self._params[name] = (p, float(value), self.tries, 0.0)
        self.service(time.monotonic())
        return p

    def cancel_pending(self) -> None:
        for cmd in self._cmds.values():
            cmd.pending.resolve(False, "CANCELLED")
        for pending, *_ in self._params.values():
            pending.resolve(False, "CANCELLED")
        self._cmds.clear()
        self._params.clear()

    def _nan(self) -> float:
        return NAN if self.telem.autopilot == "px4" else 0.0

    def prepare_takeoff(self, rel_alt_m: float) -> Pending:
        if self.telem.autopilot == "ardupilot":
            # ArduPilot takes off in GUIDED with the altitude in NAV_TAKEOFF's p7.
            return self.command("set GUIDED", mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, AP_GUIDED, 0)
        return self.set_param("MIS_TAKEOFF_ALT", rel_alt_m)

    def arm(self) -> Pending:
        return self.command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def takeoff(self, rel_alt_m: float) -> Pending:
        if self.telem.autopilot == "ardupilot":
            return self.command("takeoff", mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, rel_alt_m)
        # PX4: p7 NaN means "use MIS_TAKEOFF_ALT", set in prepare_takeoff (MAVSDK does the same).
        return self.command("takeoff", mavlink.MAV_CMD_NAV_TAKEOFF, NAN, 0, 0, NAN, NAN, NAN, NAN)

    def _armed_flag(self) -> int:
        return CUSTOM | (ARMED_FLAG if self.telem.armed else 0)

    def start_external(self) -> Pending:
        if self.telem.autopilot == "ardupilot":
            return self.command("set GUIDED", mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, AP_GUIDED, 0)
        return self.command("set OFFBOARD", mavlink.MAV_CMD_DO_SET_MODE, self._armed_flag(), PX4_MAIN_OFFBOARD, 0)

    def set_setpoint_timeout(self, seconds: float) -> Pending:
        """PARAM_SET of PX4's COM_OF_LOSS_T or ArduPilot's GUID_TIMEOUT (float, s), confirmed by its echo."""
        return self.set_param("GUID_TIMEOUT" if self.telem.autopilot == "ardupilot" else "COM_OF_LOSS_T", seconds)

    def end_action(self, kind: str) -> Pending:
        ap = self.telem.autopilot == "ardupilot"
        if kind == "hold":
            if ap:
                return self.command("hold (LOITER)", mavlink.MAV_CMD_DO_SET_MODE, CUSTOM, AP_LOITER, 0)
            return self.command("hold (AUTO.LOITER)", mavlink.MAV_CMD_DO_SET_MODE, self._armed_flag(), PX4_MAIN_AUTO,
                                PX4_SUB_LOITER)
        if kind == "land":
            n = self._nan()
            return self.command("land", mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, n, n, n, n)
        if kind == "return":
            return self.command("return", mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        raise ValueError(f"unknown action {kind!r}")

    def send_velocity(self, vn: float, ve: float, vd: float) -> None:
        if self.conn is None or self.telem.sysid == 0:
            return
        boot_ms = int((time.monotonic() - self._boot) * 1000) & 0xFFFFFFFF
        if self._fast_out:
            self._send(self._write, self.velocity_packet(boot_ms, vn, ve, vd))
        else:
            self._send(self.conn.mav.set_position_target_local_ned_send, boot_ms, self.telem.sysid, self._compid,
                       FRAME_LOCAL_NED, TYPE_MASK_VELOCITY, 0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0)
        self.setpoints_sent += 1

    def velocity_packet(self, boot_ms: int, vn: float, ve: float, vd: float) -> bytes:
        """The MAVLink 2 SET_POSITION_TARGET_LOCAL_NED pymavlink would pack now (same seq, ids, bytes).

        boot_ms: ms since the link opened; vn, ve, vd: the vehicle's local NED velocity, m/s.
        On a signed link it is signed as pymavlink signs: its link id, and its timestamp, which
        then counts on by one (``MAVLink_message.sign_packet``), so the two paths share one stream.
        """
        mav = self.conn.mav
        payload = _spt_pack(boot_ms, 0.0, 0.0, 0.0, vn, ve, vd, 0.0, 0.0, 0.0, 0.0, 0.0, TYPE_MASK_VELOCITY,
                            self.telem.sysid, self._compid, FRAME_LOCAL_NED)
        return frame(_SPT, trim(payload), mav.seq, mav.srcSystem, mav.srcComponent, self._signer)

    def signature(self, packet: bytes) -> bytes:
        """The signature of a packet on pymavlink's signing state (``frame``'s signer interface)."""
        signing = self.conn.mav.signing
        ts = signing.timestamp
        signing.timestamp = ts + 1
        return sign(packet, signing.secret_key, signing.link_id, ts)

    def _write(self, buf: bytes) -> None:
        """What ``MAVLink.send`` does after packing: write, then the sequence and the counters."""
        conn = self.conn
        mav = conn.mav
        clients = conn.clients if self._fast_in and conn.udp_server else None
        if clients is not None and len(clients) == 1:  # mavudp.write's case of one peer, without its per-call set walk
            for addr in clients:
                conn.port.sendto(buf, addr)
        else:
            conn.write(buf)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)


def _stamp_arrivals(sock: socket.socket) -> bool:
    """Ask the kernel to stamp each datagram's arrival on ``sock`` (Linux); False where it cannot."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def _arrival(ancdata: list[tuple[int, int, bytes]]) -> float | None:
    """The arrival time (Unix s) in recvmsg's ancillary data, or None if the kernel gave none."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack_from("@qq", data)
            return sec + nsec * 1e-9
    return None
