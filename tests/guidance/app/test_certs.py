"""``swarm-guidance certs DIR --parts ...``: the files it writes, read back with ``cryptography`` and Zenoh."""

from __future__ import annotations

import ipaddress
import json
import stat
import subprocess
import sys
from pathlib import Path

from cryptography import x509
from cryptography.x509.oid import NameOID

from guidance.runtime.security.files import load_config


def _certs(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "guidance", "certs", *args], capture_output=True, text=True,
                          timeout=120)


def _json5(path: Path) -> dict:
    return json.loads("\n".join(ln for ln in path.read_text().splitlines() if not ln.startswith("//")))


def _cert(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def test_certs_writes_a_ca_a_certificate_per_part_and_readable_configs(tmp_path: Path) -> None:
    d = tmp_path / "certs"
    out = _certs(str(d), "--parts", "daemon,bridge,world,record", "--host", "10.0.0.7", "--host", "gw.lab")
    assert out.returncode == 0, out.stderr
    ca = _cert(d / "ca.pem")
    for part in ("daemon", "bridge", "world", "record", "router"):
        cert = _cert(d / f"{part}.pem")
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == part
        cert.verify_directly_issued_by(ca)
        assert stat.S_IMODE((d / f"{part}-key.pem").stat().st_mode) == 0o600
    san = _cert(d / "router.pem").extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.IPAddress)) == {ipaddress.ip_address("127.0.0.1"),
                                                             ipaddress.ip_address("10.0.0.7")}
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "gw.lab"}
    daemon = _json5(d / "daemon.json5")
    assert daemon["mode"] == "client" and daemon["connect"]["endpoints"] == ["tls/127.0.0.1:7447"]
    assert daemon["transport"]["link"]["tls"] == {"root_ca_certificate": "ca.pem", "enable_mtls": True,
                                                  "connect_certificate": "daemon.pem",
                                                  "connect_private_key": "daemon-key.pem"}
    assert daemon["transport"]["auth"]["usrpwd"]["user"] == "daemon"
    users = dict(ln.split(":", 1) for ln in (d / "passwords.txt").read_text().splitlines())
    assert users["daemon"] == daemon["transport"]["auth"]["usrpwd"]["password"] and "router" in users
    router = _json5(d / "router.json5")
    assert router["access_control"]["default_permission"] == "deny"
    # Zenoh itself accepts every file, and the relative paths resolve against the directory.
    cfg = load_config(d / "router.json5")
    assert json.loads(cfg.get_json("transport/link/tls/listen_certificate")) == str((d / "router.pem").resolve())
    load_config(d / "record.json5")
    # A second run keeps the CA unless --force.
    again = _certs(str(d))
    assert again.returncode == 2 and "ca.pem exists" in again.stderr and "--force" in again.stderr
    assert _cert(d / "ca.pem") == ca
    assert _certs(str(d), "--force").returncode == 0 and _cert(d / "ca.pem") != ca


def test_force_sets_the_modes_and_removes_parts_no_longer_listed(tmp_path: Path) -> None:
    """``--force`` over files of other modes (an open() with O_TRUNC keeps the old mode): keys and the password
    files are 0600 again, certificates 0644; the files of a part no longer listed, and passwords.txt after
    ``--no-passwords``, are gone; a file the profile did not make stays."""
    d = tmp_path / "certs"
    assert _certs(str(d), "--parts", "daemon,bridge,world,record").returncode == 0
    (d / "notes.txt").write_text("mine")
    for f in d.iterdir():
        f.chmod(0o666)
    out = _certs(str(d), "--parts", "daemon,record", "--no-passwords", "--force")
    assert out.returncode == 0, out.stderr
    modes = {f.name: stat.S_IMODE(f.stat().st_mode) for f in d.iterdir()}
    assert not [n for n in modes if n.startswith(("bridge", "world")) or n == "passwords.txt"], sorted(modes)
    assert modes["notes.txt"] == 0o666
    for part in ("daemon", "record", "router", "ca"):
        assert modes[f"{part}-key.pem"] == 0o600 and modes[f"{part}.pem"] == 0o644, modes
    assert modes["daemon.json5"] == 0o644  # no password in it now
    assert _certs(str(d), "--parts", "daemon,record", "--force").returncode == 0
    assert stat.S_IMODE((d / "daemon.json5").stat().st_mode) == stat.S_IMODE((d / "passwords.txt").stat().st_mode) \
        == 0o600
    assert not [f for f in d.iterdir() if f.name.startswith(".")]  # no temporary file left


def test_certs_refuses_unknown_parts_and_plain_endpoints(tmp_path: Path) -> None:
    bad = _certs(str(tmp_path / "a"), "--parts", "daemon,pilot")
    assert bad.returncode == 2 and "part 'pilot'" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    tcp = _certs(str(tmp_path / "b"), "--connect", "tcp/127.0.0.1:7447")
    assert tcp.returncode == 2 and "expected a tls/HOST:PORT endpoint" in tcp.stderr
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_router_with_certs_refuses_plain_endpoints(tmp_path: Path) -> None:
    for flag in ("--listen", "--connect"):
        out = subprocess.run([sys.executable, "-m", "guidance", "router", "--certs", str(tmp_path), flag,
                              "tcp/127.0.0.1:7447"], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert "tcp/127.0.0.1:7447: expected a tls/HOST:PORT endpoint" in out.stderr
