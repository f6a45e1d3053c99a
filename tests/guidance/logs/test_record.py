"""record: real Zenoh on loopback, a real recorder process, real MCAP files read back."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from guidance.app import cli
from guidance.app.foxglove_check import foxglove_problems
from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.logs.record import Recorder, sender_time
from guidance.logs.runlog import RunLogWriter, read_run_log
from guidance.runtime.processes import ChildProcess, cli_argv
from tests.support.router import client, router, wait_matching
from tests.support.wait import wait_until

PREFIX = "swarm/rec-test"
KEYS = Keys(PREFIX)
BLOCK = zenoh.CongestionControl.BLOCK


def _start_recorder(endpoint: str, out: Path, log_path: Path, flush_s: float) -> ChildProcess:
    rec = ChildProcess(cli_argv("record", "--prefix", PREFIX, "--out", str(out), "--flush-s", str(flush_s),
                                "--mode", "client", "--connect", endpoint), log_path, name="record").start()
    rec.wait_ready("recording", 20)  # raises with its log if it exits or times out first
    return rec


def _publish_states(session: zenoh.Session, n: int) -> list[bytes]:
    pub = session.declare_publisher(KEYS.state(7), encoding=wire.encoding_of(wire.UavState), congestion_control=BLOCK)
    assert wait_matching(pub), "the recorder's subscription never reached the publisher"
    sent = []
    for k in range(n):
        payload = wire.encode(wire.UavState(t=1000.0 + k, id=7, x=float(k), y=-float(k), vx=1.0, vy=0.0))
        pub.put(payload)
        sent.append(payload)
    return sent


def test_sigterm_loses_nothing_and_closes_the_log(tmp_path: Path) -> None:
    out, logp = tmp_path / "run.mcap", tmp_path / "record.log"
    with router() as ep, client(ep) as s:
        proc = _start_recorder(ep, out, logp, flush_s=0.2)
        try:
            sent = _publish_states(s, 2000)
            time.sleep(0.3)  # in flight on loopback; SIGTERM drains whatever the recorder has received
            rc = proc.stop(20, signal.SIGTERM)
        finally:
            proc.stop(5, signal.SIGKILL)  # only if it still runs
    assert rc == 0, logp.read_text()
    rl = read_run_log(out)
    assert not rl.truncated and rl.problems == []
    got = [x for x in rl.samples if x.key == KEYS.state(7)]
    assert [x.payload for x in got] == sent  # every sample, in order, byte for byte
    assert [x.publish_time_s for x in got] == pytest.approx([1000.0 + k for k in range(2000)])
    assert all(x.encoding == wire.encoding_of(wire.UavState) for x in got)
    now = time.time()
    assert all(now - 120 < x.log_time_s <= now for x in got)  # receive time, Unix s
    assert rl.metadata["source"] == "record" and rl.metadata["prefix"] == PREFIX


def test_a_crash_loses_at_most_the_last_flush_interval(tmp_path: Path) -> None:
    out, logp = tmp_path / "crash.mcap", tmp_path / "record.log"
    with router() as ep, client(ep) as s:
        proc = _start_recorder(ep, out, logp, flush_s=0.2)
        try:
            sent = _publish_states(s, 500)
            time.sleep(1.0)  # several flush intervals
            rc = proc.stop(20, signal.SIGKILL)  # no handler runs: only what was flushed survives
        finally:
            proc.stop(5, signal.SIGKILL)  # only if it still runs
    assert rc == -signal.SIGKILL
    rl = read_run_log(out)
    assert rl.truncated  # no summary section: the reader says so and keeps every complete chunk
    assert [x.payload for x in rl.samples if x.key == KEYS.state(7)] == sent


def test_recorder_writes_sender_time_liveliness_and_every_key(tmp_path: Path) -> None:
    out = tmp_path / "inproc.mcap"
    with router() as ep, client(ep) as rs, client(ep) as ps:
        rec = Recorder(rs, PREFIX, RunLogWriter(out, PREFIX, {"source": "record"}, flush_s=0.1), flush_s=0.1)
        rec.start()
        try:
            tp = ps.declare_publisher(KEYS.target, encoding=wire.encoding_of(wire.Target), congestion_control=BLOCK)
            op = ps.declare_publisher(KEYS.obstacle("o1"), encoding="text/plain", congestion_control=BLOCK)
            assert wait_matching(tp) and wait_matching(op)
            tp.put(wire.encode(wire.Target(t=12.5, x=1, y=2, vx=0, vy=0)))
            op.put(b"not json at all")
            ps.put("swarm/other/target", b"outside the prefix")
            token = ps.liveliness().declare_token(KEYS.alive_uav(3))
            wait_until(lambda: rec.written + len(rec._queue) >= 3, 10, 0.01)
            token.undeclare()
            time.sleep(0.3)
        finally:
            rec.stop()
    rl = read_run_log(out)
    by_key = {}
    for x in rl.samples:
        by_key.setdefault(x.key, []).append(x)
    assert by_key[KEYS.target][0].publish_time_s == 12.5
    o = by_key[KEYS.obstacle("o1")][0]
    assert o.payload == b"not json at all" and o.encoding == "text/plain"
    assert o.publish_time_s == o.log_time_s  # no sender time known: the receive time
    assert "swarm/other/target" not in by_key
    assert [x.encoding for x in by_key[KEYS.alive_uav(3)]] == ["zenoh/liveliness;put", "zenoh/liveliness;delete"]


@pytest.mark.parametrize("router_time", [True, False])
def test_receive_time_is_the_routers_stamp_not_the_recorders_clock(tmp_path: Path, router_time: bool) -> None:
    """A sample's log time is when the router routed it (its Zenoh timestamp), so a recorder that
    falls behind, or whose clock is off, still logs when each sample passed; ``router_time=False``
    (and samples that met no router) use the recorder's clock."""
    out = tmp_path / "rx.mcap"
    skew = 50.0
    with router() as ep, client(ep) as rs, client(ep) as ps:
        rec = Recorder(rs, PREFIX, RunLogWriter(out, PREFIX, {"source": "record"}, flush_s=0.1), flush_s=0.1,
                       clock=lambda: time.time() + skew, router_time=router_time)
        rec.start()
        try:
            sp = ps.declare_publisher(KEYS.state(1), encoding=wire.encoding_of(wire.UavState), congestion_control=BLOCK)
            assert wait_matching(sp)
            sent = []
            for k in range(5):
                sent.append(time.time())
                sp.put(wire.encode(wire.UavState(t=sent[-1], id=1, x=k, y=0, vx=0, vy=0)))
                time.sleep(0.05)
            assert wait_until(lambda: rec.written >= 5, 10, 0.01)
        finally:
            rec.stop()
    got = [x.log_time_s for x in read_run_log(out).samples if x.key == KEYS.state(1)]
    assert len(got) == 5
    offsets = np.array(got) - np.array(sent)
    if router_time:
        assert np.all(np.abs(offsets) < 0.5), offsets
        assert np.all(np.diff(got) > 0.03)  # each its own stamp, 50 ms apart as sent
    else:
        assert np.all(np.abs(offsets - skew) < 0.5), offsets


def test_sender_time() -> None:
    assert sender_time(b'{"t": 3.5, "x": 1}', "application/json;swarm-guidance/target/1") == 3.5
    assert sender_time(b'{"t": "no"}', "application/json") is None
    assert sender_time(b"\xff\xfe", "application/json") is None
    assert sender_time(b'{"t": 3.5}', "text/plain") is None
    assert sender_time(b"[1, 2]", "application/json") is None


def _publish_synthetic_run(session: zenoh.Session, duration_s: float = 1.0, hz: float = 20.0) -> None:
    """A short run as the live stack would put it: world, two UAV states, setpoints."""
    enc = wire.encoding_of
    pubs = {
        "target": session.declare_publisher(KEYS.target, encoding=enc(wire.Target), congestion_control=BLOCK),
        "obs": session.declare_publisher(KEYS.obstacle("rock"), encoding=enc(wire.ObstacleState), congestion_control=BLOCK),
    }
    for i in (1, 2):
        pubs[f"s{i}"] = session.declare_publisher(KEYS.state(i), encoding=enc(wire.UavState), congestion_control=BLOCK)
        pubs[f"p{i}"] = session.declare_publisher(KEYS.setpoint(i), encoding=enc(wire.Setpoint), congestion_control=BLOCK)
    assert all(wait_matching(p) for p in pubs.values())
    steps = int(duration_s * hz)
    start = time.monotonic()
    for k in range(steps + 1):
        st = k / hz
        now = time.time()
        # States first: one session's puts arrive in order, so each target sample (the
        # analysis aligns on them) finds the states of its own step.
        for i in (1, 2):
            x = 0.9 * st
            pubs[f"s{i}"].put(wire.encode(wire.UavState(t=now, id=i, x=x, y=1.0 + 0.3 * (i - 1.5), vx=0.9, vy=0.0)))
            pubs[f"p{i}"].put(wire.encode(wire.Setpoint(t=now, id=i, vx=0.9, vy=0.0, branch="tracking")))
        pubs["obs"].put(wire.encode(wire.ObstacleState(t=now, st=st, name="rock", x=0.5, y=3.0, vx=0, vy=0, radius=0.2)))
        pubs["target"].put(wire.encode(wire.Target(t=now, st=st, x=st, y=1.0, vx=1.0, vy=0.0)))
        delay = start + (k + 1) / hz - time.monotonic()
        if delay > 0:
            time.sleep(delay)


def test_recorded_run_summarizes_and_plots(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "live.mcap"
    with router() as ep, client(ep) as rs, client(ep) as ps:
        rec = Recorder(rs, PREFIX, RunLogWriter(out, PREFIX, {"source": "record", "scenario": "synthetic"}, flush_s=0.2))
        rec.start()
        try:
            _publish_synthetic_run(ps)
            time.sleep(0.2)
        finally:
            rec.stop()
    assert cli.main(["-q", "summary", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["agents"] == 2 and summary["samples"] == 21
    assert summary["duration_s"] == pytest.approx(1.0)  # the world's scenario clock st
    # At st = 1 the target is at (1, 1), the UAVs at (0.9, 0.85) and (0.9, 1.15).
    assert summary["final_distance_m"] == pytest.approx([math.hypot(0.1, 0.15)] * 2, abs=1e-9)
    assert summary["min_separation_m"] == pytest.approx(0.3)
    # Closest: UAV 2 (y = 1.15) passes x = 0.5, beside the rock at (0.5, 3.0), between two samples (the
    # analysis takes the exact minimum of the piecewise-linear track, not the nearest sample's 0.495).
    assert summary["min_clearance_m"] == pytest.approx(1.85 - 0.2, abs=1e-9)
    png = tmp_path / "live.png"
    assert cli.main(["-q", "plot", str(out), "--out", str(png)]) == 0
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_record_cli_rejects_bad_arguments(tmp_path: Path) -> None:
    p = subprocess.run(cli_argv("record", "--prefix", "swarm/*", "--out", str(tmp_path / "x.mcap")),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "Traceback" not in p.stderr and "--prefix" in p.stderr
    p = subprocess.run(cli_argv("record", "--prefix", "a/b", "--flush-s", "0"), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--flush-s" in p.stderr


def test_binary_batches_are_logged_as_json(tmp_path: Path) -> None:
    """A batch in the binary form (msgpack, issue 11) is written as the JSON bytes wire.encode gives, with the
    JSON encoding, so that the log reads the same whichever form was on the wire (Foxglove's rules, check,
    summary); a malformed binary batch is kept as received (wrapped), as any non-JSON payload."""
    sb = wire.StateBatch(t=20.25, ids=[3, 1, 2], x=[0.5, -1.0, 2.0], y=[1.0, 0.0, -0.0], z=[-2.5] * 3,
                         vx=[0.1, 0.2, 0.3], vy=[0.0] * 3, vz=[0.0] * 3)
    ids, vx = np.array([1, 2, 3]), np.array([0.25, -0.5, 1 / 3])
    sp_args = (21.5, ids, vx, -vx, np.array([0, 1, 2]), np.full(3, 0.05), np.array([4, -1, 0]))
    sp_json = wire.encode_setpoint_batch(*sp_args)
    bad = wire.encode_batch(sb, "msgpack")[:-4]
    out = tmp_path / "binary.mcap"
    with router() as ep, client(ep) as rs, client(ep) as ps:
        rec = Recorder(rs, PREFIX, RunLogWriter(out, PREFIX, {"source": "record"}, flush_s=0.1), flush_s=0.1)
        rec.start()
        try:
            pubs = {name: ps.declare_publisher(key, encoding=enc, congestion_control=BLOCK) for name, key, enc in (
                ("states", KEYS.state_batch("bin"), wire.encoding_of(wire.StateBatch, "msgpack")),
                ("states_json", KEYS.state_batch("json"), wire.encoding_of(wire.StateBatch)),
                ("setpoints", KEYS.setpoint_batch("bin"), wire.encoding_of(wire.SetpointBatch, "msgpack")),
                ("bad", KEYS.state_batch("bad"), wire.encoding_of(wire.StateBatch, "msgpack")))}
            assert all(wait_matching(p) for p in pubs.values())
            pubs["states"].put(wire.encode_batch(sb, "msgpack"))
            pubs["states_json"].put(wire.encode(sb))
            pubs["setpoints"].put(wire.encode_setpoint_batch(*sp_args, form="msgpack"))
            pubs["bad"].put(bad)
            wait_until(lambda: rec.written >= 4, 10, 0.01)
        finally:
            rec.stop()
    by_key = {x.key: x for x in read_run_log(out).samples}
    for key in (KEYS.state_batch("bin"), KEYS.state_batch("json")):
        s = by_key[key]
        assert (s.payload, s.encoding, s.publish_time_s) == (wire.encode(sb), wire.encoding_of(wire.StateBatch), 20.25)
        assert wire.decode(s.payload, wire.StateBatch) == sb  # as check and summary read it
    s = by_key[KEYS.setpoint_batch("bin")]
    assert (s.payload, s.encoding, s.publish_time_s) == (sp_json, wire.encoding_of(wire.SetpointBatch), 21.5)
    assert wire.decode(s.payload, wire.SetpointBatch).slot == [4, -1, 0]
    s = by_key[KEYS.state_batch("bad")]
    assert (s.payload, s.encoding) == (bad, wire.encoding_of(wire.StateBatch, "msgpack"))
    assert foxglove_problems(out) == []
