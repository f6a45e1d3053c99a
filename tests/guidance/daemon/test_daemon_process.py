"""``swarm-guidance daemon`` as a real process: setpoints, clean stop on signals, refusal.

A router runs in this process on a free port; each daemon is a child process connecting to
it as a client, started and stopped by PID through guidance.runtime.processes.
"""

from __future__ import annotations

import signal
import threading
import time

import pytest
import zenoh

from guidance.contracts import wire
from guidance.contracts.keys import Keys
from guidance.contracts.scenario import load_scenario
from guidance.daemon.command import EXIT_CLAIM_CONFLICT
from guidance.runtime.processes import ChildProcess, start_daemon
from guidance.runtime.zenoh_session import build_config, free_tcp_port, router_config
from tests.support.wait import expect_within

SCENARIO = "paper-4.2a"
KEYS = Keys(load_scenario(SCENARIO).prefix)


@pytest.fixture
def net():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    router = zenoh.open(router_config([ep]))
    client = zenoh.open(build_config("client", [ep], []))
    children: list[ChildProcess] = []
    try:
        yield ep, client, children
    finally:
        for c in children:
            c.stop(timeout_s=5)
            c.cleanup()
        client.close()
        router.close()


class Feeder:
    """Publishes three UAV states and the target at 20 Hz from a thread, like the stack would."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        pos = load_scenario(SCENARIO).initial_positions()
        while not self.stop.wait(0.05):
            for i, (x, y) in enumerate(pos.tolist(), start=1):
                self.session.put(KEYS.state(i), wire.encode(wire.UavState(t=time.time(), id=i, x=x, y=y, vx=0.0, vy=0.0)))
            self.session.put(KEYS.target, wire.encode(wire.Target(t=time.time(), x=-1.0, y=0.0, vx=0.0, vy=1.0)))

    def __enter__(self) -> "Feeder":
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=2)



@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_daemon_process_guides_then_stops_cleanly_on_a_signal(net, sig):
    ep, client, children = net
    setpoints: dict[int, wire.Setpoint] = {}
    tokens: list[tuple[str, zenoh.SampleKind]] = []
    sub = client.declare_subscriber(KEYS.setpoint("*"), lambda s: setpoints.__setitem__(
        int(KEYS.last_chunk(str(s.key_expr))), wire.decode(s.payload.to_bytes(), wire.Setpoint)))
    lsub = client.liveliness().declare_subscriber(KEYS.alive_guidance("*"), lambda s: tokens.append(
        (str(s.key_expr), s.kind)), history=True)
    with Feeder(client):
        d = start_daemon(SCENARIO, connect=ep, extra=["--metrics-period", "0.5"])
        children.append(d)
        expect_within(lambda: {1, 2, 3} <= set(setpoints) and all(sp.branch == "tracking" for sp in setpoints.values()),
                   20, "tracking setpoints from the daemon process")
        assert (KEYS.alive_guidance("all"), zenoh.SampleKind.PUT) in tokens
        assert d.wait_for_log("tick p50", 5)  # periodic metrics in its log
        t0 = time.monotonic()
        code = d.stop(timeout_s=10, sig=sig)
        took = time.monotonic() - t0
    assert code == 0, d.log_text()
    assert took < 5
    assert "stopped cleanly" in d.log_text()
    expect_within(lambda: (KEYS.alive_guidance("all"), zenoh.SampleKind.DELETE) in tokens, 5, "the token to go")
    sub.undeclare()
    lsub.undeclare()


def test_a_second_daemon_claiming_the_same_uavs_refuses(net):
    ep, client, children = net
    first = start_daemon(SCENARIO, connect=ep, extra=["--uavs", "1-2"])
    children.append(first)
    assert first.wait_for_log("started", 20), first.log_text()
    late = start_daemon(SCENARIO, connect=ep, extra=["--uavs", "2-3"])
    children.append(late)
    assert late.wait(timeout_s=20) == EXIT_CLAIM_CONFLICT, late.log_text()
    assert "refused" in late.log_text() and "shard '1-2'" in late.log_text() and "on UAVs 2" in late.log_text()
    other = start_daemon(SCENARIO, connect=ep, extra=["--uavs", "3", "--shard", "three"])
    children.append(other)
    assert other.wait_for_log("started", 20), other.log_text()
    time.sleep(0.5)
    assert first.alive() and other.alive()
    assert first.stop(10) == 0 and other.stop(10) == 0


def test_bad_arguments_exit_non_zero_with_a_message(net):
    ep, _, children = net
    d = start_daemon(SCENARIO, connect=ep, extra=["--uavs", "5-1"])
    children.append(d)
    assert d.wait(timeout_s=20) == 2
    assert "--uavs" in d.log_text()
