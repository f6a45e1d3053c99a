"""The secure profile over real Zenoh routers on loopback: who is refused and why, and who may put what.

Behaviour relied on (eclipse-zenoh 1.10, measured and noted in docs/security.md): with
``enable_mtls`` on, the router refuses a client without a certificate or with one from
another CA; a wrong password is refused the same way; every refusal reaches Python as one
generic ``ZError: Unable to connect``, so the reason in each ``SessionError`` is this
project's own diagnosis (guidance/runtime/security/diagnose.py). Access control drops a
forbidden put silently (``put()`` raises nothing), so every access test checks delivery:
the subscriber is a session of its own (puts inside one session are not filtered), and a
put the same sender may make, sent after the forbidden one on the same link, is the
sentinel: Zenoh delivers one session's puts through the router in order, so once the
sentinel has arrived a forwarded forbidden put would have arrived before it.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from guidance.runtime.security import pki
from guidance.runtime.security.acl import access_control, role_of
from guidance.runtime.security.profile import write_profile
from guidance.runtime.zenoh_session import SessionError, build_config, free_tcp_port, open_session, router_config
from tests.support.wait import wait_until

PREFIX = "swarm/sec"
PARTS = ["daemon", "bridge", "world", "record", "view"]
FAIL_FAST = ["connect/timeout_ms:1500"]  # a refused client gives up after 1.5 s instead of 10 s


@pytest.fixture(scope="module")
def profiles(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """Two profiles from two CAs: the router's, and a stranger's."""
    ours, theirs = tmp_path_factory.mktemp("ours"), tmp_path_factory.mktemp("theirs")
    write_profile(ours, PARTS, prefixes=["swarm/*"])
    write_profile(theirs, ["daemon"], prefixes=["swarm/*"])
    return ours, theirs


@pytest.fixture(scope="module")
def secure_router(profiles: tuple[Path, Path]) -> Iterator[str]:
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(router_config([ep], profiles[0] / "router.json5")):
        yield ep


def _open(directory: Path, part: str, ep: str, *inserts: str) -> zenoh.Session:
    return open_session(build_config("client", [ep], None, directory / f"{part}.json5", [*FAIL_FAST, *inserts]))


def test_valid_identity_connects(profiles, secure_router) -> None:
    with _open(profiles[0], "record", secure_router) as s:
        assert s.zid()


@pytest.mark.parametrize("case, inserts, reason", [
    ("no certificate", ["transport/link/tls/enable_mtls:false", "transport/link/tls/connect_certificate:null",
                        "transport/link/tls/connect_private_key:null"], "certificate required"),
    ("wrong password", ['transport/auth/usrpwd/password:"not-the-password"'], "wrong password"),
    ("unknown user", ['transport/auth/usrpwd/user:"mallory"'], "wrong password"),
])
def test_refused_with_one_line_reason(profiles, secure_router, case, inserts, reason) -> None:
    with pytest.raises(SessionError) as err:
        _open(profiles[0], "daemon", secure_router, *inserts).close()
    msg = str(err.value)
    assert reason in msg and "\n" not in msg, (case, msg)
    assert secure_router in msg


def test_certificate_from_another_ca_is_refused(profiles, secure_router) -> None:
    ours, theirs = profiles
    # The stranger's whole profile: its CA does not sign our router's certificate.
    with pytest.raises(SessionError, match="unknown CA: the router's certificate is not signed by"):
        _open(theirs, "daemon", secure_router).close()
    # Our CA, but the stranger's certificate and key: refused before anything is sent.
    with pytest.raises(SessionError, match=r"unknown CA: .*daemon.pem .* is not signed by the CA in"):
        _open(ours, "daemon", secure_router, f'transport/link/tls/connect_certificate:"{theirs / "daemon.pem"}"',
              f'transport/link/tls/connect_private_key:"{theirs / "daemon-key.pem"}"').close()


def test_key_of_another_part_is_a_bad_certificate(profiles, secure_router) -> None:
    ours = profiles[0]
    with pytest.raises(SessionError, match="bad certificate: .*bridge-key.pem is not the private key of"):
        _open(ours, "daemon", secure_router, f'transport/link/tls/connect_private_key:"{ours / "bridge-key.pem"}"')


def test_name_mismatch(profiles, tmp_path: Path) -> None:
    """A router certificate that names only another host, dialled as 127.0.0.1 (Zenoh checks the name by default).

    The name is one no resolver knows (``.invalid``, RFC 6761), so nothing here depends on where
    ``localhost`` resolves (it may be ::1); a listed name is dialled by every other test (127.0.0.1).
    """
    d = tmp_path / "p"
    shutil.copytree(profiles[0], d)
    pki.issue_leaf(d, "router", ["gw.lab.invalid"])
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(router_config([ep], d / "router.json5")):
        with pytest.raises(SessionError, match="name mismatch: the router's certificate is not valid for 127.0.0.1 "
                                               r"\(it names gw.lab.invalid\)"):
            _open(d, "daemon", ep).close()


def test_router_up_after_the_connect_timeout_is_not_a_wrong_password(profiles, secure_router) -> None:
    """The diagnosis of a refusal whose TLS handshake now passes: the same session is tried once more, and a
    router that accepts it now came up late (the part's connect timeout ran out first), whatever its user."""
    from guidance.runtime.security.diagnose import refusal_reason

    cfg = build_config("client", [secure_router], None, profiles[0] / "daemon.json5", FAIL_FAST)
    reason = refusal_reason(cfg, f"Unable to connect to any of [{secure_router}]")
    assert reason is not None and reason.startswith("the router came up after the connect timeout"), reason


def test_config_errors_name_the_file(profiles, tmp_path: Path) -> None:
    """Zenoh's own error names no file; every command's (here ``record``) starts with the config file's path."""
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "client", conect: { endpoints: [] } }')
    with pytest.raises(zenoh.ZError, match=f"^{re.escape(str(bad))}:1:[0-9]+: unknown field `conect`, expected one of .*`connect`"):
        build_config("client", None, None, bad)
    proc = subprocess.run([sys.executable, "-m", "guidance", "-q", "record", "paper-4.2a", "--out",
                           str(tmp_path / "x.mcap"), "--zenoh-config", str(bad), "--duration", "1"],
                          capture_output=True, text=True, timeout=120)
    err = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 4 and len(err) == 1 and f"{bad}:1:" in err[0] and "conect" in err[0], proc.stderr
    assert ".rs:" not in err[0], err  # not Zenoh's Rust source location


def test_plain_tcp_to_a_tls_router_says_so(profiles, secure_router) -> None:
    port = secure_router.rsplit(":", 1)[1]
    with pytest.raises(SessionError, match=f"speaks TLS: dial tls/127.0.0.1:{port}"):
        open_session(build_config("client", [f"tcp/127.0.0.1:{port}"], None, None, FAIL_FAST)).close()


class Watcher:
    """A subscriber session of its own on ``{PREFIX}/**``: what the router delivered, by key and payload."""

    def __init__(self, session: zenoh.Session) -> None:
        self.got: list[tuple[str, bytes]] = []
        self._lock = threading.Lock()
        self._sub = session.declare_subscriber(f"{PREFIX}/**", self._on)

    def _on(self, s: zenoh.Sample) -> None:
        with self._lock:
            self.got.append((str(s.key_expr), s.payload.to_bytes()))

    def saw(self, payload: bytes) -> bool:
        with self._lock:
            return any(p == payload for _, p in self.got)


def _put(s: zenoh.Session, key: str, payload: bytes) -> None:
    s.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


def _rogue_setpoint_is_dropped(watcher: zenoh.Session, rogue_bridge: zenoh.Session, daemon: zenoh.Session) -> None:
    """A bridge identity's setpoint never arrives; its state put, sent after it on the same link, does."""
    w = Watcher(watcher)
    assert wait_until(lambda: (_put(daemon, f"{PREFIX}/setpoint/0", b"warm-up") or w.saw(b"warm-up")), 20, 0.1)
    _put(rogue_bridge, f"{PREFIX}/setpoint/1", b"rogue")
    _put(rogue_bridge, f"{PREFIX}/state/1", b"sentinel")
    assert wait_until(lambda: w.saw(b"sentinel"), 20, 0.02), w.got
    assert not w.saw(b"rogue"), w.got


def test_only_the_daemon_puts_setpoints_checked_by_delivery(profiles, secure_router) -> None:
    """A valid client that is not the daemon puts on setpoint/{id}: the bridge never sees it; the daemon's arrives."""
    ours = profiles[0]
    with _open(ours, "bridge", secure_router) as bridge_sub, _open(ours, "bridge", secure_router) as bridge_rogue, \
            _open(ours, "record", secure_router) as record, _open(ours, "daemon", secure_router) as daemon:
        w = Watcher(bridge_sub)
        assert wait_until(lambda: (_put(daemon, f"{PREFIX}/setpoint/0", b"warm-up") or w.saw(b"warm-up")), 20, 0.1)
        _put(bridge_rogue, f"{PREFIX}/setpoint/1", b"rogue-bridge")
        _put(bridge_rogue, f"{PREFIX}/setpoints/all", b"rogue-bridge-batch")
        _put(bridge_rogue, "swarm/**", b"rogue-wildcard")
        _put(bridge_rogue, f"{PREFIX}/setpoint/*", b"rogue-chunk-wildcard")
        _put(bridge_rogue, f"{PREFIX}/state/1", b"bridge-sentinel")  # allowed, after the forbidden ones
        _put(record, f"{PREFIX}/setpoint/1", b"rogue-record")
        _put(daemon, f"{PREFIX}/setpoint/1", b"control")  # the control: a setpoint that may pass
        assert wait_until(lambda: w.saw(b"bridge-sentinel") and w.saw(b"control"), 10, 0.02), w.got
        # record has no allowed put to send after its own: its rogue put went before the daemon's
        # control, on another link; give it the same time again to arrive.
        wait_until(lambda: w.saw(b"rogue-record"), 1.0, 0.05)
        rogue = [p for _, p in w.got if p.startswith(b"rogue")]
        assert rogue == [], rogue


@pytest.mark.parametrize("sender, key, allowed", [
    ("bridge", "state/1", True), ("bridge", "status/1", True), ("bridge", "metrics/bridge/1", True),
    ("daemon", "state/1", False), ("world", "state/1", False),
    ("world", "target", True), ("world", "obstacle/o1", True), ("world", "world", True),
    ("bridge", "target", False), ("daemon", "obstacle/o1", False), ("record", "world", False),
    ("daemon", "metrics/guidance/main", True), ("bridge", "metrics/guidance/main", False),
    ("view", "setpoint/1", False), ("view", "target", False),
])
def test_each_part_puts_only_its_own_keys(profiles, secure_router, sender, key, allowed) -> None:
    ours = profiles[0]
    sentinel = {"bridge": "state/9", "daemon": "setpoint/9", "world": "target"}.get(sender)
    with _open(ours, "record", secure_router) as watcher_session, _open(ours, sender, secure_router) as s, \
            _open(ours, "daemon", secure_router) as control:
        w = Watcher(watcher_session)
        assert wait_until(lambda: (_put(control, f"{PREFIX}/setpoint/0", b"warm-up") or w.saw(b"warm-up")), 20, 0.1)
        _put(s, f"{PREFIX}/{key}", b"probe")
        if sentinel:
            _put(s, f"{PREFIX}/{sentinel}", b"sentinel")
            assert wait_until(lambda: w.saw(b"sentinel"), 10, 0.02), w.got
        else:
            _put(control, f"{PREFIX}/setpoint/0", b"control")
            assert wait_until(lambda: w.saw(b"control"), 20, 0.02), w.got
        wait_until(lambda: w.saw(b"probe"), 1.0 if not allowed else 10.0, 0.02)
        assert w.saw(b"probe") is allowed, (sender, key, w.got)


def test_certificate_and_user_must_name_the_same_part(profiles, secure_router) -> None:
    """The daemon's certificate with the bridge's user and password: neither subject matches, nothing passes."""
    ours = profiles[0]
    users = dict(ln.split(":", 1) for ln in (ours / "passwords.txt").read_text().splitlines())
    with _open(ours, "record", secure_router) as watcher_session, \
            _open(ours, "daemon", secure_router, 'transport/auth/usrpwd/user:"bridge"',
                  f'transport/auth/usrpwd/password:"{users["bridge"]}"') as mixed, \
            _open(ours, "daemon", secure_router) as control:
        w = Watcher(watcher_session)
        assert wait_until(lambda: (_put(control, f"{PREFIX}/setpoint/0", b"warm-up") or w.saw(b"warm-up")), 20, 0.1)
        _put(mixed, f"{PREFIX}/setpoint/1", b"mixed-setpoint")
        _put(mixed, f"{PREFIX}/state/1", b"mixed-state")
        _put(control, f"{PREFIX}/setpoint/0", b"control")
        assert wait_until(lambda: w.saw(b"control"), 20, 0.02), w.got
        wait_until(lambda: w.saw(b"mixed-setpoint") or w.saw(b"mixed-state"), 1.0, 0.05)
        assert not w.saw(b"mixed-setpoint") and not w.saw(b"mixed-state"), w.got


def test_liveliness_tokens_only_in_the_own_branch(profiles, secure_router) -> None:
    ours = profiles[0]
    with _open(ours, "bridge", secure_router) as bridge, _open(ours, "daemon", secure_router) as daemon, \
            _open(ours, "record", secure_router) as record:
        tokens = [bridge.liveliness().declare_token(f"{PREFIX}/alive/uav/1"),
                  daemon.liveliness().declare_token(f"{PREFIX}/alive/guidance/main"),
                  daemon.liveliness().declare_token(f"{PREFIX}/alive/uav/2"),  # the daemon posing as a link
                  record.liveliness().declare_token(f"{PREFIX}/alive/guidance/rogue")]

        def alive() -> set[str]:
            return {str(r.ok.key_expr) for r in record.liveliness().get(f"{PREFIX}/alive/**", timeout=2.0) if r.ok}

        assert wait_until(lambda: {f"{PREFIX}/alive/uav/1", f"{PREFIX}/alive/guidance/main"} <= alive(), 10, 0.1)
        # record's own token is local to its session: ask from another one
        seen = {str(r.ok.key_expr) for r in bridge.liveliness().get(f"{PREFIX}/alive/**", timeout=2.0) if r.ok}
        assert f"{PREFIX}/alive/uav/2" not in seen and f"{PREFIX}/alive/guidance/rogue" not in seen, seen
        for t in tokens:
            t.undeclare()


def test_two_routers_as_on_two_hosts(profiles) -> None:
    """Router B dials router A over mutual TLS with the router identity, and traffic flows both ways.

    B -> A: the daemon on B reaches a subscriber on A, and a bridge identity on B is refused at B, its own
    router. A -> B: a bridge's state put and liveliness token on A reach a subscriber and a liveliness
    query on B. User/password is one-way (only the dialling router, B, sends credentials), so B never
    learns a user name on its link to A: a ``router`` subject that also required the user name made B
    drop every put and token from A silently (measured: B got the setpoints but none of the states).
    """
    ours = profiles[0]
    a, b = f"tls/127.0.0.1:{free_tcp_port()}", f"tls/127.0.0.1:{free_tcp_port()}"
    cfg_b = router_config([b], ours / "router.json5")
    cfg_b.insert_json5("connect/endpoints", json.dumps([a]))
    with open_session(router_config([a], ours / "router.json5")), open_session(cfg_b), \
            _open(ours, "record", a) as rec_a, _open(ours, "daemon", b) as daemon, _open(ours, "bridge", b) as rogue, \
            _open(ours, "bridge", a) as bridge_a, _open(ours, "record", b) as rec_b:
        _rogue_setpoint_is_dropped(rec_a, rogue, daemon)
        w = Watcher(rec_b)
        assert wait_until(lambda: (_put(bridge_a, f"{PREFIX}/state/1", b"state-from-a") or w.saw(b"state-from-a")),
                          20, 0.1), w.got
        seen: list[str] = []
        # history=True: the token may reach router B before this subscriber's interest does (both race over
        # loopback); without history such a token counts as already present and is never reported (seen in CI).
        rec_b.liveliness().declare_subscriber(f"{PREFIX}/alive/**", lambda s: seen.append(str(s.key_expr)), history=True)
        token = bridge_a.liveliness().declare_token(f"{PREFIX}/alive/uav/1")

        def alive_at_b() -> set[str]:
            return {str(r.ok.key_expr) for r in rec_b.liveliness().get(f"{PREFIX}/alive/**", timeout=2.0) if r.ok}

        assert wait_until(lambda: f"{PREFIX}/alive/uav/1" in seen, 10, 0.05), seen
        assert wait_until(lambda: f"{PREFIX}/alive/uav/1" in alive_at_b(), 10, 0.1)
        token.undeclare()


def test_certificates_only_profile(tmp_path: Path) -> None:
    """``certs --no-passwords``: identities by certificate alone; the same rules hold."""
    write_profile(tmp_path, ["daemon", "bridge", "record"], passwords=False)
    assert not (tmp_path / "passwords.txt").exists()
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    with open_session(router_config([ep], tmp_path / "router.json5")), _open(tmp_path, "record", ep) as rec, \
            _open(tmp_path, "bridge", ep) as rogue, _open(tmp_path, "daemon", ep) as daemon:
        _rogue_setpoint_is_dropped(rec, rogue, daemon)


def test_router_command_runs_the_profile(tmp_path: Path) -> None:
    """``certs`` then ``router --certs``: a standalone secure router, as on each host of a multi-host set-up."""
    d = tmp_path / "certs"
    run = [sys.executable, "-m", "guidance"]
    out = subprocess.run([*run, "certs", str(d), "--parts", "daemon,bridge,world,record"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    ep = f"tls/127.0.0.1:{free_tcp_port()}"
    from guidance.runtime.processes import ChildProcess, cli_argv

    router = ChildProcess(cli_argv("router", "--certs", str(d), "--listen", ep), tmp_path / "router.log",
                          name="router").start()
    try:
        router.wait_ready("router listening on", 60)
        with _open(d, "record", ep) as rec, _open(d, "bridge", ep) as rogue, _open(d, "daemon", ep) as daemon:
            _rogue_setpoint_is_dropped(rec, rogue, daemon)
        # Any command's refused session: exit 4 and one line that says why.
        bad = tmp_path / "bad.json5"
        cfg = json.loads("\n".join(ln for ln in (d / "record.json5").read_text().splitlines()
                                   if not ln.startswith("//")))
        cfg["transport"]["auth"]["usrpwd"]["password"] = "wrong"
        cfg["connect"]["timeout_ms"] = 1500
        for name in ("ca.pem", "record.pem", "record-key.pem"):
            shutil.copy(d / name, tmp_path / name)
        bad.write_text(json.dumps(cfg))
        proc = subprocess.run([*run, "-q", "record", "paper-4.2a", "--out", str(tmp_path / "x.mcap"),
                               "--zenoh-config", str(bad), "--connect", ep, "--duration", "1"],
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 4, proc.stderr
        err = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert len(err) == 1 and "wrong password: the router refused user 'record'" in err[0], proc.stderr
    finally:
        router.stop(10)


def test_access_control_is_default_deny_with_one_allow_list_per_part() -> None:
    acl = access_control(["daemon", "bridge-a", "bridge-b", "world", "record"], ["swarm/*"])
    assert acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(r["permission"] == "allow" for r in acl["rules"])  # no deny-list: it leaks to wildcard puts
    by_subject = {p["subjects"][0]: [k for rid in p["rules"] for k in rules[rid]["key_exprs"]
                                     if "put" in rules[rid]["messages"]] for p in acl["policies"]}
    assert by_subject["daemon"] == ["swarm/*/setpoint/**", "swarm/*/setpoints/**", "swarm/*/inputs/**",
                                    "swarm/*/metrics/guidance/**"]
    assert by_subject["bridge-a"] == by_subject["bridge-b"] == ["swarm/*/state/**", "swarm/*/states/**",
                                                                "swarm/*/status/**", "swarm/*/metrics/bridge/**"]
    assert by_subject["world"] == ["swarm/*/target", "swarm/*/obstacle/**", "swarm/*/world"]
    assert "record" not in by_subject and by_subject["everyone"] == ["**"]  # egress only: delivery to subscribers
    assert rules["deliver"]["flows"] == ["egress"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["bridge-a"] == {"id": "bridge-a", "cert_common_names": ["bridge-a"], "usernames": ["bridge-a"]}
    # user/password is one-way: the router that dialled never learns the other router's user name
    assert subjects["router"] == {"id": "router", "cert_common_names": ["router"]}
    with pytest.raises(ValueError, match="part 'pilot'"):
        role_of("pilot")
