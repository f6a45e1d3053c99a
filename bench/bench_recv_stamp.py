"""What the bridge's arrival stamp costs: ``recvmsg`` with SO_TIMESTAMPNS against ``recvfrom``.

Usage: python -m bench.bench_recv_stamp [--datagrams 20000] [--rounds 6]

Both read the same loopback datagrams (60 bytes, queued first, then drained) in one process,
in interleaved rounds; it prints each one's median microseconds per datagram and the ratio to
``recvfrom`` (the baseline, measured in the same process).
"""

from __future__ import annotations

import argparse
import socket
import statistics
import time

from adapters.links.pymavlink_link import _SO_TIMESTAMPNS, _STAMP_SPACE, _arrival


def _drain_us(stamped: bool, n: int) -> float:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.bind(("127.0.0.1", 0))
        rx.setblocking(False)
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        if stamped:
            rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        addr, payload = rx.getsockname(), bytes(60)
        for _ in range(n):
            tx.sendto(payload, addr)
        time.sleep(0.05)
        got, t0 = 0, time.perf_counter()
        while True:
            try:
                if stamped:
                    _data, anc, _flags, _addr = rx.recvmsg(65535, _STAMP_SPACE)
                    _arrival(anc)
                else:
                    rx.recvfrom(65535)
            except BlockingIOError:
                break
            got += 1
        return (time.perf_counter() - t0) / max(got, 1) * 1e6
    finally:
        rx.close()
        tx.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datagrams", type=int, default=20000)
    ap.add_argument("--rounds", type=int, default=6)
    args = ap.parse_args()
    res: dict[str, list[float]] = {"recvfrom": [], "recvmsg + stamp": []}
    for r in range(args.rounds):
        order = (False, True) if r % 2 == 0 else (True, False)
        for stamped in order:
            res["recvmsg + stamp" if stamped else "recvfrom"].append(_drain_us(stamped, args.datagrams))
    base = statistics.median(res["recvfrom"])
    for name, v in res.items():
        med = statistics.median(v)
        print(f"{name:16s} {med:6.2f} us/datagram  x{med / base:.2f}  ({len(v)} rounds of {args.datagrams})")


if __name__ == "__main__":
    main()
