"""The stand-in's links: UDP sockets, TCP listeners, one epoll, per-link buffers, link faults, signing, the tlog.

What goes in is handed to a ``Receiver`` (the protocol); what comes out is framed here.
With a TCP port base P, vehicle i also listens on TCP P + 10 i (ArduPilot SITL's scheme),
one client at a time, and its API link goes to that client too, as a byte stream.
See docs/sitl.md (datagrams, receiving, ports, faults, TCP).
"""

from __future__ import annotations

import heapq
import logging
import random
import select
import socket
import struct
import time
from pathlib import Path
from typing import Iterable, Protocol

from guidance.contracts.mavcodec import (
    CRC_BYTES,
    MsgType,
    Packet,
    ParseStats,
    SignatureCheck,
    Signer,
    checksum,
    crc16,
    frame,
    msg_type,
    parse,
)
from sitl.config import SitlConfig

__all__ = ["MAX_DATAGRAM", "Receiver", "Tlog", "Transport", "split_stream", "UNSIGNED_ACCEPTED"]

log = logging.getLogger("sitl")

MAX_DATAGRAM = 1400  # bytes of packets bundled into one UDP datagram (below an Ethernet MTU)
_HDR = struct.Struct("<BBBBBBHB")  # a MAVLink 2 header after the start byte: len incompat compat seq sysid compid msgid
_SPT_EXTRA = msg_type(84).extra_byte
# With a key, the only messages taken unsigned: RADIO_STATUS and RADIO, ArduPilot's accept list
# (libraries/GCS_MAVLink/GCS_Signing.cpp, accept_unsigned_callback: radios do not sign).
UNSIGNED_ACCEPTED = frozenset({109, 166})
TCP_OUT_MAX = 1 << 18  # bytes queued for a slow TCP client before whole chunks are dropped (a full serial buffer)


def split_stream(buf: bytes | bytearray) -> tuple[list[bytes], int]:
    """The whole MAVLink frames at the start of a byte stream, and how many bytes they (and skipped garbage) used.

    TCP has no datagram boundaries: a frame may arrive in pieces, or several in one read.
    A start byte whose frame fails its CRC is skipped by one byte (resynchronising as
    pymavlink does); a frame of an id unknown to the dialect cannot be checked and is taken
    by its length (the receiver then ignores it); an incomplete frame at the end is left for
    the next read.
    """
    frames: list[bytes] = []
    n = len(buf)
    i = 0
    while i < n:
        stx = buf[i]
        if stx == 0xFD:
            if i + 10 > n:
                break
            plen, head = buf[i + 1], 10
            msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
            end = i + head + plen + 2 + (13 if buf[i + 2] & 1 else 0)
        elif stx == 0xFE:
            if i + 6 > n:
                break
            plen, head, msgid = buf[i + 1], 6, buf[i + 5]
            end = i + head + plen + 2
        else:
            nxt = [q for q in (buf.find(b"\xfd", i + 1), buf.find(b"\xfe", i + 1)) if q >= 0]
            i = min(nxt) if nxt else n
            continue
        if end > n:
            break
        crc_end = i + head + plen
        mt = msg_type(msgid)
        if mt is not None and checksum(mt, bytes(buf[i + 1:crc_end])) != buf[crc_end] | (buf[crc_end + 1] << 8):
            i += 1  # not a frame start after all
            continue
        frames.append(bytes(buf[i:end]))
        i = end
    return frames, i


class Receiver(Protocol):
    """What the transport hands received packets to."""

    def on_setpoint(self, i: int, payload: bytes) -> None:
        """A SET_POSITION_TARGET_LOCAL_NED payload for vehicle i (the fast path: no Packet built)."""

    def on_packet(self, i: int, link: int, pkt: Packet) -> None:
        """Any other verified packet for vehicle i on link 0 (API) or 1 (GCS)."""


class Tlog:
    """A .tlog: each record is an 8-byte big-endian microsecond Unix time and one packet."""

    _stamp = struct.Struct(">Q")

    def __init__(self, path: str) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._f = open(path, "wb", buffering=1 << 20)

    def write(self, packet: bytes) -> None:
        self._f.write(self._stamp.pack(int(time.time() * 1e6)) + packet)

    def close(self) -> None:
        self._f.close()


class Transport:
    """Every vehicle's sockets and the link emulation between them and the protocol.

    ``open()`` binds, ``receive(events)`` reads what ``poll()`` reported, ``emit``/``emit_many``
    queue packets, ``flush()`` sends the datagrams filled so far, ``close()`` on every path.
    ``silent[i]`` (written by the faults) drops vehicle i's traffic both ways.
    """

    def __init__(self, cfg: SitlConfig, sysids: list[int], stats: dict[str, int]) -> None:
        self.cfg = cfg
        n = self.n = cfg.count
        self.sysids = sysids
        self.stats = stats
        self.receiver: Receiver | None = None
        self.silent = [False] * n
        self.rng = random.Random(cfg.seed)
        self._delayed: list = []  # heap of (due wall, n, item)
        self._delay_seq = 0
        self._last_due: dict = {}
        # One signing stream table per vehicle, shared by its links, as ArduPilot's (GCS_Signing.cpp:
        # one table for every channel), so a packet accepted on one link cannot be replayed on the other.
        self.signature_checks = [SignatureCheck(cfg.signing_key) for _ in range(n)] if cfg.signing_key else None
        self.parse_stats = ParseStats()
        self.tlog = Tlog(cfg.tlog) if cfg.tlog else None
        self.sel: select.epoll | None = None
        self.socks: list[socket.socket] = []
        self.api_sock: list[socket.socket] = []
        self.gcs_sock: list[socket.socket | None] = []
        self.api_dest: list[tuple[str, int]] = []
        self.gcs_dest: tuple[str, int] | None = None
        self.seq = [[0] * n, [0] * n]  # per link (0 API, 1 GCS)
        self.signers: list[list[Signer | None]] = [[None] * n, [None] * n]
        self._plain = False
        self._fast_rx = False
        # Outgoing datagrams being filled this loop iteration: per link, per vehicle; sent by
        # flush() at the end of the tick and after each batch of received packets.
        self._obuf: list[list[bytearray]] = [[bytearray() for _ in range(n)], [bytearray() for _ in range(n)]]
        self._odirty: list[int] = []  # link * n + i of each non-empty buffer, in order
        self._ocount = [[0] * n, [0] * n]  # packets in each buffer
        # TCP serving (ArduPilot SITL's scheme): vehicle i listens on tcp_port_base + 10 i; 0: none.
        self.tcp_port_base = cfg.tcp_port_base
        self.tcp_listen: list[socket.socket | None] = [None] * n
        self.tcp_conn: list[socket.socket | None] = [None] * n
        self._tcp_fds: dict[int, tuple[bool, int]] = {}  # fd -> (is the listener, vehicle index)
        self._tcp_in = [bytearray() for _ in range(n)]
        self._tcp_out = [bytearray() for _ in range(n)]

    # ------------------------------------------------------------------ sockets
    def open(self) -> None:
        """Bind every vehicle's sockets (API, and GCS where its system id is unique) and register them."""
        cfg = self.cfg
        bind_host = "127.0.0.1" if cfg.host.startswith("127.") or cfg.host == "localhost" else "0.0.0.0"
        # epoll straight, not selectors: one wake-up can report hundreds of sockets and the
        # selectors wrapper costs a few microseconds per ready socket.
        self.sel = select.epoll()
        self._fds: dict[int, tuple[socket.socket, tuple[int, int]]] = {}
        gcs_ok = set()
        if cfg.gcs_port:
            seen = set()
            for i, s in enumerate(self.sysids):
                if s not in seen:
                    seen.add(s)
                    gcs_ok.add(i)
            if len(gcs_ok) < self.n:
                log.warning("%d vehicles but only %d distinct system ids: vehicles past index %d get no GCS link",
                            self.n, len(gcs_ok), max(gcs_ok))
            self.gcs_dest = (cfg.host, cfg.gcs_port)
        try:
            for i in range(self.n):
                s = self._udp(bind_host)
                self.api_sock.append(s)
                self.api_dest.append((cfg.host, cfg.port_base + i) if cfg.port_base else None)
                self._fds[s.fileno()] = (s, (i, 0))
                g = None
                if i in gcs_ok:
                    g = self._udp(bind_host)
                    self._fds[g.fileno()] = (g, (i, 1))
                self.gcs_sock.append(g)
                if cfg.signing_key:
                    check = self.signature_checks[i]  # its signers take on the newest timestamp it accepts
                    self.signers[0][i] = Signer(cfg.signing_key, 0, check)
                    self.signers[1][i] = Signer(cfg.signing_key, 1, check)
            if self.tcp_port_base:
                for i in range(self.n):
                    self.tcp_listen[i] = self._tcp_listener(bind_host, self.tcp_port_base + 10 * i, i)
        except OSError:
            self.close()
            raise
        for fd in self._fds:
            self.sel.register(fd, select.EPOLLIN)
        for fd in self._tcp_fds:
            self.sel.register(fd, select.EPOLLIN)
        self._plain = not (cfg.gcs_port or cfg.signing_key or cfg.tlog or cfg.loss_up or cfg.latency_s or cfg.jitter_s
                           or self.tcp_port_base or not cfg.port_base)
        self._fast_rx = not (cfg.signing_key or cfg.tlog or cfg.loss_down or cfg.latency_s or cfg.jitter_s)

    def _udp(self, host: str) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.socks.append(s)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 18)
        s.bind((host, 0))
        s.setblocking(False)
        return s

    def _tcp_listener(self, host: str, port: int, i: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.socks.append(s)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as ArduPilot's SITL does: quick re-use
        try:
            s.bind((host, port))
        except OSError as exc:
            raise OSError(exc.errno, f"vehicle {i}: TCP {host}:{port}: {exc.strerror}") from None
        s.listen(5)  # later clients wait in the backlog until the one connected leaves
        s.setblocking(False)
        self._tcp_fds[s.fileno()] = (True, i)
        return s

    def local_ports(self) -> list[int]:
        """The local UDP port of each vehicle's API socket."""
        return [s.getsockname()[1] for s in self.api_sock]

    def tcp_ports(self) -> list[int]:
        """The TCP port each vehicle listens on (empty without TCP serving)."""
        return [s.getsockname()[1] for s in self.tcp_listen if s is not None]

    def tcp_connected(self) -> list[bool]:
        """Whether each vehicle has a TCP client now."""
        return [c is not None for c in self.tcp_conn]

    def close(self) -> None:
        """Close epoll, every socket and the tlog (flushing it); safe to call twice."""
        if self.sel is not None:
            self.sel.close()
            self.sel = None
        for i, c in enumerate(self.tcp_conn):
            if c is not None:
                c.close()
                self.tcp_conn[i] = None
        for s in self.socks:
            s.close()
        self.socks.clear()
        if self.tlog:
            self.tlog.close()
            self.tlog = None

    def reset_links(self, idx: Iterable[int]) -> None:
        """Restart the sequence numbers of vehicles idx on both links (a reboot)."""
        for i in idx:
            self.seq[0][i] = 0
            self.seq[1][i] = 0

    # ------------------------------------------------------------------ waiting
    def poll(self, now: float, until: float) -> list[tuple[int, int]]:
        """The ready sockets, waiting from ``now`` until ``until`` or the next delayed packet (monotonic s)."""
        timeout = until - now
        if self._delayed:
            timeout = min(timeout, self._delayed[0][0] - now)
        return self.sel.poll(max(timeout, 0.0))

    # ------------------------------------------------------------------ sending
    # Everything a vehicle sends on a link within one loop iteration (a tick's telemetry, the
    # replies to a batch of received packets) goes out as one datagram of whole MAVLink
    # packets, as PX4 does over UDP. _queue() adds a framed packet; flush() sends.
    def emit(self, i: int, mt: MsgType, payload: bytes, link: int = -1) -> None:
        """Send one message from vehicle i on its links (or one link), through the link faults."""
        if self.silent[i]:
            return
        if self._plain and link <= 0:  # the hot path: API link only, no faults, no signing, no log
            seqs = self.seq[0]
            s = seqs[i]
            seqs[i] = (s + 1) & 0xFF
            self._queue(0, i, frame(mt, payload, s, self.sysids[i], 1))
            return
        sysid = self.sysids[i]
        cfg = self.cfg
        for ln in ((0, 1) if link < 0 else (link,)):
            sock = self.api_sock[i] if ln == 0 else self.gcs_sock[i]
            if sock is None:
                continue
            seqs = self.seq[ln]
            pkt = frame(mt, payload, seqs[i], sysid, 1, self.signers[ln][i])
            seqs[i] = (seqs[i] + 1) & 0xFF
            if self.tlog:
                self.tlog.write(pkt)
            if cfg.loss_up and self.rng.random() < cfg.loss_up:
                self.stats["tx_dropped"] += 1
                continue
            self._queue(ln, i, pkt)

    def emit_many(self, mt: MsgType, ii: list[int], payloads: Iterable[bytes]) -> None:
        """One message of type mt from each vehicle ii[k] with payload payloads[k], on every link."""
        if not self._plain:
            emit = self.emit
            for i, pl in zip(ii, payloads):
                emit(i, mt, pl)
            return
        hdr = _HDR.pack
        plen, lo, hi, extra = mt.layout.size, mt.id & 0xFFFF, mt.id >> 16, mt.extra_byte
        limit = MAX_DATAGRAM - 12 - plen
        silent, seqs, sysids = self.silent, self.seq[0], self.sysids
        bufs, counts, dirty = self._obuf[0], self._ocount[0], self._odirty
        crc, crc_bytes = crc16, CRC_BYTES
        for i, pl in zip(ii, payloads):
            if silent[i]:
                continue
            s = seqs[i]
            seqs[i] = (s + 1) & 0xFF
            body = hdr(plen, 0, 0, s, sysids[i], 1, lo, hi) + pl
            buf = bufs[i]
            if not buf:
                dirty.append(i)
            elif len(buf) > limit:
                self._send_buf(0, i)
            buf += b"\xfd"
            buf += body
            buf += crc_bytes[crc(extra, crc(body))]
            counts[i] += 1

    def _queue(self, link: int, i: int, pkt: bytes) -> None:
        buf = self._obuf[link][i]
        if not buf:
            self._odirty.append(link * self.n + i)
        elif len(buf) + len(pkt) > MAX_DATAGRAM:
            self._send_buf(link, i)  # still listed in _odirty, for what comes next
        buf += pkt
        self._ocount[link][i] += 1

    def _send_buf(self, link: int, i: int) -> None:
        buf = self._obuf[link][i]
        count = self._ocount[link][i]
        self._ocount[link][i] = 0
        data = bytes(buf)
        buf.clear()
        sock, dest = (self.api_sock[i], self.api_dest[i]) if link == 0 else (self.gcs_sock[i], self.gcs_dest)
        delayed = self.cfg.latency_s or self.cfg.jitter_s
        if link == 0 and self.tcp_conn[i] is not None:
            if delayed:
                self._delay(("tcp", i, data, count), ("tcp", i))
            else:
                self._tcp_send(i, data, count)
        if dest is None:  # no UDP link (TCP only)
            return
        if delayed:
            self._delay(("tx", sock, data, dest, count), sock)
        else:
            self._sendto(sock, data, dest, count)

    def flush(self) -> None:
        """Send every datagram filled so far."""
        dirty = self._odirty
        if not dirty:
            return
        self._odirty = []
        if not self._plain:
            n = self.n
            for k in dirty:
                link, i = divmod(k, n)
                if self._obuf[link][i]:
                    self._send_buf(link, i)
            return
        bufs, counts, socks, dests = self._obuf[0], self._ocount[0], self.api_sock, self.api_dest
        sent = failed = 0
        for i in dirty:
            buf = bufs[i]
            if not buf:
                continue
            c = counts[i]
            counts[i] = 0
            try:
                socks[i].sendto(buf, dests[i])
                sent += c
            except OSError:
                failed += c
            buf.clear()
        self.stats["tx"] += sent
        if failed:
            self.stats["send_errors"] += failed

    def _sendto(self, sock: socket.socket, pkt: bytes, dest, count: int = 1) -> None:
        try:
            sock.sendto(pkt, dest)
            self.stats["tx"] += count
        except OSError:
            self.stats["send_errors"] += count

    # ------------------------------------------------------------------ added latency (wall clock)
    def _delay(self, item: tuple, key) -> None:
        cfg = self.cfg
        now = time.monotonic()
        due = now + cfg.latency_s + (self.rng.uniform(0, cfg.jitter_s) if cfg.jitter_s else 0.0)
        due = max(due, self._last_due.get(key, 0.0))  # jitter never reorders a link
        self._last_due[key] = due
        self._delay_seq += 1
        heapq.heappush(self._delayed, (due, self._delay_seq, item))

    def flush_delayed(self) -> None:
        """Send and deliver the delayed datagrams that are due by now (wall clock)."""
        q = self._delayed
        if not q:
            return
        now = time.monotonic()
        while q and q[0][0] <= now:
            _, _, item = heapq.heappop(q)
            if item[0] == "tx":
                self._sendto(item[1], item[2], item[3], item[4])
            elif item[0] == "tcp":
                self._tcp_send(item[1], item[2], item[3])
            elif item[0] == "tcprx":
                if not self.silent[item[1]]:
                    self._on_datagram(item[1], 0, item[2])
            else:
                _, i, link, data = item
                if not self.silent[i]:
                    self._on_datagram(i, link, data)

    # ------------------------------------------------------------------ receiving
    def receive(self, events: list[tuple[int, int]]) -> None:
        """Read the sockets epoll reported ready, one datagram each, and hand them to the receiver.

        epoll is level-triggered, so the next poll reports a socket again while more are
        queued: bounded (one busy socket cannot starve the tick), and no failing recv is spent
        on finding a queue empty.
        """
        fds, silent, stats = self._fds, self.silent, self.stats
        fast = self._fast_rx
        setpoint, crc = self.receiver.on_setpoint, crc16
        for fd, ev in events:
            entry = fds.get(fd)
            if entry is None:
                self._tcp_event(fd, ev)
                continue
            sock, (i, link) = entry
            try:
                buf = sock.recv(2048)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:  # ICMP port unreachable reported on the socket, and the like
                stats["send_errors"] += 1
                continue
            if silent[i]:
                stats["rx_dropped"] += 1
                continue
            if fast:
                # The common case, a datagram holding one unsigned SET_POSITION_TARGET_LOCAL_NED,
                # without building a Packet (parse() takes every other case, with the same checks).
                n = len(buf)
                if (n >= 12 and buf[0] == 0xFD and buf[7] == 84 and n == buf[1] + 12 and not buf[2] and not buf[8]
                        and not buf[9] and crc(_SPT_EXTRA, crc(buf[1:n - 2])) == buf[n - 2] | (buf[n - 1] << 8)):
                    stats["rx"] += 1
                    setpoint(i, buf[10:n - 2])
                else:
                    self._on_datagram(i, link, buf)
                continue
            cfg = self.cfg
            if cfg.loss_down and self.rng.random() < cfg.loss_down:
                stats["rx_dropped"] += 1
                continue
            if cfg.latency_s or cfg.jitter_s:
                self._delay(("rx", i, link, buf), (i, link))
                continue
            self._on_datagram(i, link, buf)

    def _on_datagram(self, i: int, link: int, buf: bytes) -> None:
        """Every packet of one datagram (or one TCP frame) to the receiver, through the signature check.

        Bytes that frame no packet (garbage, a bad CRC, a truncated or unknown packet) count
        the datagram once as ``malformed``; with a key, an unsigned packet not in
        UNSIGNED_ACCEPTED counts as ``unsigned_rejected``, a signed one failing the check by
        its reason (``bad_signature``, ``replayed``, ``too_old``, ``too_many_streams``); a
        packet with an unknown incompat flag counts as ``unknown_flags``. Signing streams are
        kept per vehicle, shared by its links (ArduPilot's GCS_Signing.cpp: one table).
        """
        checks = self.signature_checks
        check = checks[i] if checks is not None else None
        receiver, stats, pstats = self.receiver, self.stats, self.parse_stats
        garbage, dropped = pstats.garbage, pstats.unknown_flags
        for pkt in parse(buf, pstats):
            stats["rx"] += 1
            if self.tlog:
                self.tlog.write(pkt.raw)
            if check is not None:
                if pkt.signed:
                    why = check.check(pkt)
                    if why is not None:
                        stats[why] += 1
                        continue
                elif pkt.msgid in UNSIGNED_ACCEPTED:
                    stats["unsigned_accepted"] += 1
                else:
                    stats["unsigned_rejected"] += 1
                    continue
            if pkt.msgid == 84:
                receiver.on_setpoint(i, pkt.payload)
            else:
                receiver.on_packet(i, link, pkt)
        if pstats.unknown_flags != dropped:
            stats["unknown_flags"] += pstats.unknown_flags - dropped
        if pstats.garbage != garbage or not buf:  # bytes that framed no packet, or an empty datagram
            stats["malformed"] += 1

    # ------------------------------------------------------------------ TCP (ArduPilot SITL's serving)
    # ArduPilot's SITL UARTDriver serves a TCP port per serial port and takes one connection
    # at a time ("we only want 1 connection at a time", libraries/AP_HAL_SITL/UARTDriver.cpp,
    # _check_connection): a second client waits in the listen backlog until the first leaves.
    def _tcp_event(self, fd: int, ev: int) -> None:
        kind = self._tcp_fds.get(fd)
        if kind is None:  # closed earlier in this batch of events
            return
        listener, i = kind
        if listener:
            self._tcp_accept(i)
            return
        if ev & select.EPOLLOUT:
            self._tcp_flush_out(i)
        if not ev & (select.EPOLLIN | select.EPOLLHUP | select.EPOLLERR):
            return
        conn = self.tcp_conn[i]
        if conn is None:
            return
        try:
            data = conn.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._tcp_drop(i, "left")
            return
        if self.silent[i]:
            self.stats["rx_dropped"] += 1
            return
        buf = self._tcp_in[i]
        buf += data
        frames, used = split_stream(buf)
        if used != sum(map(len, frames)):
            self.stats["malformed"] += 1  # bytes skipped between frames
        del buf[:used]
        if len(buf) > 4096:  # a frame is at most 280 bytes: this is not MAVLink
            self.stats["malformed"] += 1
            buf.clear()
        cfg = self.cfg
        for frm in frames:
            if cfg.loss_down and self.rng.random() < cfg.loss_down:
                self.stats["rx_dropped"] += 1
            elif cfg.latency_s or cfg.jitter_s:
                self._delay(("tcprx", i, frm), ("tcprx", i))
            else:
                self._on_datagram(i, 0, frm)

    def _tcp_accept(self, i: int) -> None:
        listener = self.tcp_listen[i]
        try:
            conn, peer = listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            log.warning("vehicle %d: TCP accept failed: %s", i, exc)
            return
        conn.setblocking(False)
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.tcp_conn[i] = conn
        self._tcp_fds[conn.fileno()] = (False, i)
        self.sel.unregister(listener.fileno())  # one client at a time: the next waits in the backlog
        self.sel.register(conn.fileno(), select.EPOLLIN)
        log.info("vehicle %d: TCP client %s:%d connected on port %d", i, peer[0], peer[1], listener.getsockname()[1])

    def _tcp_drop(self, i: int, why: str) -> None:
        conn = self.tcp_conn[i]
        if conn is None:
            return
        self._tcp_fds.pop(conn.fileno(), None)
        if self.sel is not None:
            self.sel.unregister(conn.fileno())
            self.sel.register(self.tcp_listen[i].fileno(), select.EPOLLIN)
        conn.close()
        self.tcp_conn[i] = None
        self._tcp_in[i].clear()
        self._tcp_out[i].clear()
        log.info("vehicle %d: TCP client %s", i, why)

    def _tcp_send(self, i: int, data: bytes, count: int) -> None:
        """Write to vehicle i's TCP client without blocking; what does not fit waits for EPOLLOUT (bounded)."""
        conn = self.tcp_conn[i]
        if conn is None:
            return
        out = self._tcp_out[i]
        if out:
            if len(out) + len(data) > TCP_OUT_MAX:
                self.stats["tx_dropped"] += count
                return
            out += data
            self.stats["tx"] += count
            return
        try:
            sent = conn.send(data)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._tcp_drop(i, "lost (send failed)")
            return
        self.stats["tx"] += count
        if sent < len(data):
            out += data[sent:]
            self.sel.modify(conn.fileno(), select.EPOLLIN | select.EPOLLOUT)

    def _tcp_flush_out(self, i: int) -> None:
        conn, out = self.tcp_conn[i], self._tcp_out[i]
        if conn is None:
            return
        try:
            sent = conn.send(out)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._tcp_drop(i, "lost (send failed)")
            return
        del out[:sent]
        if not out:
            self.sel.modify(conn.fileno(), select.EPOLLIN)
