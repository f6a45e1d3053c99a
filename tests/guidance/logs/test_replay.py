"""replay: selection and timing of republished samples, on a real router, from real MCAP logs."""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.logs.replay import parse_only, plan_replay, replay
from guidance.logs.runlog import RunLogWriter, read_run_log
from guidance.runtime.processes import cli_argv
from tests.support.router import client, router
from tests.support.wait import wait_until

PREFIX = "swarm/rp"
KEYS = Keys(PREFIX)
TIMES = [round(0.1 * k, 6) for k in range(11)]  # 0 .. 1 s


def make_log(path: Path, t0: float = 0.0) -> Path:
    """target, two obstacles, two states and a setpoint every 0.1 s from log time t0."""
    with RunLogWriter(path, PREFIX, {"source": "simulate", "scenario": "synthetic"}, flush_s=0) as w:
        for t in TIMES:
            lt = t0 + t
            w.write_payload(KEYS.target, wire.Target(t=lt, st=t, x=t, y=0, vx=1, vy=0), lt)
            for name in ("a", "b"):
                w.write_payload(KEYS.obstacle(name), wire.ObstacleState(t=lt, name=name, x=1, y=2, vx=0, vy=0, radius=0.1), lt)
            for i in (1, 2):
                w.write_payload(KEYS.state(i), wire.UavState(t=lt, id=i, x=t, y=i, vx=1, vy=0), lt)
            w.write_payload(KEYS.setpoint(1), wire.Setpoint(t=lt, id=1, vx=1, vy=0, branch="tracking"), lt)
    return path


def test_only_patterns_select_by_zenoh_rules(tmp_path: Path) -> None:
    rl = read_run_log(make_log(tmp_path / "a.mcap"))
    keys = lambda items: sorted({i.key for i in items})  # noqa: E731
    assert keys(plan_replay(rl, parse_only("target,obstacle/*"))) == [KEYS.obstacle("a"), KEYS.obstacle("b"), KEYS.target]
    assert keys(plan_replay(rl, parse_only("state/*"))) == [KEYS.state(1), KEYS.state(2)]
    assert keys(plan_replay(rl, parse_only("obstacle/b, setpoint/**"))) == [KEYS.obstacle("b"), KEYS.setpoint(1)]
    assert len(plan_replay(rl)) == 11 * 6
    assert plan_replay(rl, parse_only("nothing/here")) == []
    with pytest.raises(ValueError, match="empty key pattern"):
        parse_only("target,,state/*")


def test_from_to_and_prefix(tmp_path: Path) -> None:
    rl = read_run_log(make_log(tmp_path / "a.mcap", t0=1.7e9))  # a recorded log: Unix log times
    items = plan_replay(rl, ["target"], t_from=0.25, t_to=0.75, prefix="swarm/elsewhere")
    assert [round(i.at_s, 6) for i in items] == [0.05, 0.15, 0.25, 0.35, 0.45]  # from 0.25 s: 0.3 .. 0.7
    assert {i.key for i in items} == {"swarm/elsewhere/target"}
    assert items[0].payload == rl.samples[18].payload  # byte for byte (the 4th step's target)
    assert items[0].encoding == wire.encoding_of(wire.Target)


def _collect(session, expr: str, got: list) -> object:  # noqa: ANN001
    return session.declare_subscriber(expr, lambda s: got.append((time.monotonic(), str(s.key_expr),
                                                                  s.payload.to_bytes(), str(s.encoding))))


def test_replay_timing_in_process(tmp_path: Path) -> None:
    rl = read_run_log(make_log(tmp_path / "a.mcap"))
    items = plan_replay(rl, ["target", "state/1"])
    got: list = []
    with router() as ep, client(ep) as sub, client(ep) as pub:
        _h = _collect(sub, f"{PREFIX}/**", got)
        stats = replay(pub, items, speed=2.0, wait_matching_s=10.0)
        wait_until(lambda: len(got) >= len(items), 5, 0.01)
        _h.undeclare()
    assert stats.put == len(items) == 22 and len(got) == 22
    assert [g[1] for g in got] == [i.key for i in items]
    assert [g[2] for g in got] == [i.payload for i in items]
    target_rx = np.array([g[0] for g in got if g[1] == KEYS.target])
    gaps = np.diff(target_rx)
    # 0.1 s of log at speed 2: 50 ms apart; loopback and a busy 2-core box add jitter, not drift.
    assert np.all(np.abs(gaps - 0.05) < 0.025), gaps
    assert target_rx[-1] - target_rx[0] == pytest.approx(0.5, abs=0.03)
    assert stats.max_late_s < 0.05


def test_replay_stops_when_asked(tmp_path: Path) -> None:
    rl = read_run_log(make_log(tmp_path / "a.mcap"))
    stop = threading.Event()
    with router() as ep, client(ep) as pub:
        threading.Timer(0.25, stop.set).start()
        t0 = time.monotonic()
        stats = replay(pub, plan_replay(rl, ["target"]), speed=1.0, stop=stop)
        took = time.monotonic() - t0
    assert stats.stopped and 2 <= stats.put <= 4 and took < 0.5


def test_replay_cli_only_prefix_speed_and_restamp(tmp_path: Path) -> None:
    log = make_log(tmp_path / "a.mcap")
    got: list = []
    with router() as ep, client(ep) as sub:
        _h = _collect(sub, "swarm/moved/**", got)
        p = subprocess.run(cli_argv("replay", str(log), "--only", "target,obstacle/*", "--prefix", "swarm/moved",
                                    "--speed", "4", "--from", "0.5", "--restamp", "--wait-matching", "10",
                                    "--mode", "client", "--connect", ep), capture_output=True, text=True, timeout=60)
        wait_until(lambda: len(got) >= 18, 5, 0.01)
        _h.undeclare()
    assert p.returncode == 0, p.stderr
    keys = [g[1] for g in got]
    assert len(keys) == 18  # 6 steps (0.5 .. 1.0 s) x (target + 2 obstacles)
    assert set(keys) == {"swarm/moved/target", "swarm/moved/obstacle/a", "swarm/moved/obstacle/b"}
    targets = [wire.decode(g[2], wire.Target) for g in got if g[1].endswith("/target")]
    assert [t.st for t in targets] == pytest.approx([0.5, 0.6, 0.7, 0.8, 0.9, 1.0])
    assert all(abs(t.t - time.time()) < 30 for t in targets)  # restamped with the wall clock
    span = got[-1][0] - got[0][0]
    assert span == pytest.approx(0.5 / 4, abs=0.03)


@pytest.mark.parametrize("content, rc, message", [
    (b"", 2, "not an MCAP run log"),
    (bytes(range(256)) * 40, 2, "not an MCAP run log"),
])
def test_replay_cli_malformed_logs(tmp_path: Path, content: bytes, rc: int, message: str) -> None:
    f = tmp_path / "bad.mcap"
    f.write_bytes(content)
    p = subprocess.run(cli_argv("replay", str(f)), capture_output=True, text=True, timeout=60)
    assert p.returncode == rc and message in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_replay_cli_truncated_and_empty_selection(tmp_path: Path) -> None:
    data = make_log(tmp_path / "a.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 40])  # into the summary section: every message is still there
    rl = read_run_log(cut)
    assert rl.truncated and len(rl.samples) == 66
    garbled = bytearray(data)
    z = data.index(b"\x28\xb5\x2f\xfd")  # the zstd frame of the (only) chunk
    garbled[z + 40: z + 60] = b"\xff" * 20
    (tmp_path / "garbled.mcap").write_bytes(bytes(garbled))
    rl2 = read_run_log(tmp_path / "garbled.mcap")
    assert rl2.truncated and rl2.problems and "damaged" in rl2.problems[-1]
    p = subprocess.run(cli_argv("replay", str(cut), "--only", "nothing"), capture_output=True, text=True, timeout=60)
    assert p.returncode == 1 and "nothing to replay" in p.stderr and "Traceback" not in p.stderr
    p = subprocess.run(cli_argv("replay", str(cut), "--speed", "0"), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--speed" in p.stderr
