"""Why a Zenoh session was refused, in one line.

eclipse-zenoh 1.10 raises a generic ``ZError: Unable to connect to any of [...]`` for every
refusal and logs the cause only at WARN (on stdout). This finds the cause itself: first the
local files (readable, key matches certificate, certificate signed by the configured CA, in
its validity period), then a TLS handshake of its own with the same CA, certificate and host
name against each ``tls/`` endpoint (Python's ``ssl``), whose alerts name the cause
(certificate required, unknown CA, name mismatch). A handshake that succeeds while Zenoh was
refused leaves user/password authentication, or a router that came up only after the
connect timeout: one more short session tells them apart. Reasons start with the words of
docs/security.md.
"""

from __future__ import annotations

import datetime as dt
import json
import socket
import ssl
from pathlib import Path

import zenoh
from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization

__all__ = ["refusal_reason"]

PROBE_TIMEOUT_S = 2.0
RETRY_TIMEOUT_MS = 1500  # the second session's connect timeout: a router that is up answers in ms


def _get(cfg: zenoh.Config, key: str):
    try:
        return json.loads(cfg.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def _local_problem(tls: dict) -> str | None:
    """A problem with the files this node would present or trust, or None."""
    ca_file, cert_file, key_file = (tls.get(k) for k in ("root_ca_certificate", "connect_certificate",
                                                           "connect_private_key"))
    if tls.get("enable_mtls") and not (cert_file and key_file):
        return ("certificate required: enable_mtls is on but transport/link/tls/connect_certificate or "
                "connect_private_key is not set")
    loaded = {}
    for name, path in (("CA", ca_file), ("certificate", cert_file), ("key", key_file)):
        if not path:
            continue
        try:
            data = Path(path).read_bytes()
            loaded[name] = (serialization.load_pem_private_key(data, password=None) if name == "key"
                            else x509.load_pem_x509_certificate(data))
        except OSError as exc:
            return f"bad certificate: cannot read {name} file {path}: {exc.strerror}"
        except (ValueError, TypeError) as exc:
            return f"bad certificate: {path} is not a PEM {name}: {exc}"
    cert, key, ca = loaded.get("certificate"), loaded.get("key"), loaded.get("CA")
    if cert is not None and key is not None and cert.public_key() != key.public_key():
        return f"bad certificate: {key_file} is not the private key of {cert_file}"
    if cert is not None:
        now = dt.datetime.now(dt.timezone.utc)
        if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
            return (f"bad certificate: {cert_file} is valid from {cert.not_valid_before_utc:%Y-%m-%d} to "
                    f"{cert.not_valid_after_utc:%Y-%m-%d}")
        if ca is not None:
            try:
                cert.verify_directly_issued_by(ca)
            except (InvalidSignature, ValueError, TypeError):
                return (f"unknown CA: {cert_file} ({cert.issuer.rfc4514_string()}) is not signed by the CA in "
                        f"{ca_file} ({ca.subject.rfc4514_string()})")
    return None


def _san(der: bytes) -> str:
    try:
        cert = x509.load_der_x509_certificate(der)
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        return ", ".join(str(getattr(n, "value", n)) for n in names)
    except (ValueError, x509.ExtensionNotFound):
        return "none"


def _peer_der(host: str, port: int) -> bytes:
    """The router's certificate, unverified (to say what it names). Raises OSError or ssl.SSLError."""
    ctx = ssl.create_default_context()
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE
    with socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S) as s, ctx.wrap_socket(s) as t:
        return t.getpeercert(binary_form=True) or b""


def _probe(endpoint: str, tls: dict) -> str | None:
    """Handshake with ``endpoint`` as this node would; the refusal, or None if TLS is accepted."""
    addr = endpoint.split("/", 1)[1].split("#", 1)[0].split("?", 1)[0]
    host, _, port_text = addr.rpartition(":")
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        return None
    mine = [tls[k] for k in ("connect_certificate", "connect_private_key") if tls.get("enable_mtls") and tls.get(k)]
    try:
        ctx = ssl.create_default_context(cafile=tls.get("root_ca_certificate") or None)
        ctx.check_hostname = tls.get("verify_name_on_connect") is not False
        if len(mine) == 2:
            ctx.load_cert_chain(*mine)
    except (OSError, ssl.SSLError) as exc:  # what the checks of _local_problem did not catch
        files = ", ".join([tls.get("root_ca_certificate") or "the system's CAs", *mine])
        return f"bad certificate: cannot load {files}: {getattr(exc, 'strerror', None) or exc}"
    try:
        with socket.create_connection((host, port), timeout=PROBE_TIMEOUT_S) as s:
            with ctx.wrap_socket(s, server_hostname=host) as t:
                t.settimeout(0.3)  # TLS 1.3: the server's verdict on our certificate arrives after the handshake
                try:
                    t.recv(1)
                except (socket.timeout, TimeoutError):
                    pass
        return None
    except ssl.SSLCertVerificationError as exc:
        if "mismatch" in str(exc.verify_message).lower() or "hostname" in str(exc).lower():
            try:
                names = _san(_peer_der(host, port))
            except (OSError, ssl.SSLError) as again:
                names = f"unknown: {again}"
            return (f"name mismatch: the router's certificate is not valid for {host} (it names "
                    f"{names}); dial a name it lists or re-issue it with certs --host {host}")
        if "expired" in str(exc.verify_message).lower():
            return "bad certificate: the router's certificate has expired"
        ca = tls.get("root_ca_certificate") or "the system's CAs (no root_ca_certificate set)"
        return f"unknown CA: the router's certificate is not signed by {ca} ({exc.verify_message})"
    except ssl.SSLError as exc:
        alert = (exc.reason or str(exc)).upper()
        if "CERTIFICATE_REQUIRED" in alert:
            hint = "" if tls.get("enable_mtls") else " (enable_mtls is off here, so none was sent)"
            return f"certificate required: the router asks for a client certificate{hint}"
        if any(a in alert for a in ("UNKNOWN_CA", "DECRYPT_ERROR", "BAD_CERTIFICATE", "CERTIFICATE_UNKNOWN")):
            return (f"unknown CA: the router does not accept {tls.get('connect_certificate')} "
                    "(signed by another authority than the router's root_ca_certificate)")
        if "EXPIRED" in alert:
            return f"bad certificate: the router says {tls.get('connect_certificate')} has expired"
        return f"TLS refused by {endpoint}: {exc.reason or exc}"
    except (ConnectionRefusedError, socket.timeout, TimeoutError, OSError) as exc:
        return f"no router reachable at {endpoint} ({getattr(exc, 'strerror', None) or exc})"


def _tcp_reachable(endpoint: str) -> str | None:
    """None if a plain TCP router may be there; else why not (nothing listens, or it speaks TLS)."""
    host, _, port = endpoint.split("/", 1)[1].split("#", 1)[0].rpartition(":")
    host = host.strip("[]")
    try:
        socket.create_connection((host, int(port)), timeout=PROBE_TIMEOUT_S).close()
    except (OSError, ValueError) as exc:
        return f"no router reachable at {endpoint} ({getattr(exc, 'strerror', None) or exc})"
    try:
        _peer_der(host, int(port))
    except (OSError, ssl.SSLError):
        return None
    return f"the router at {endpoint} speaks TLS: dial tls/{endpoint.split('/', 1)[1]}"


def _accepted_now(cfg: zenoh.Config) -> bool:
    """Whether the same session opens now, within RETRY_TIMEOUT_MS (closed at once if it does)."""
    try:
        again = zenoh.Config.from_json5(str(cfg))
        again.insert_json5("connect/timeout_ms", str(RETRY_TIMEOUT_MS))
        zenoh.open(again).close()
        return True
    except zenoh.ZError:
        return False


def refusal_reason(cfg: zenoh.Config, error: str) -> str | None:
    """The one-line cause of ``error`` (the ZError text) for a session opened with ``cfg``, or None."""
    tls = _get(cfg, "transport/link/tls") or {}
    endpoints = _get(cfg, "connect/endpoints") or []
    if isinstance(endpoints, dict):  # per-mode endpoints {router: [...], peer: [...], client: [...]}
        endpoints = [e for eps in endpoints.values() for e in (eps or [])]
    uses_tls = any(str(e).startswith("tls/") for e in endpoints) or bool(tls.get("enable_mtls"))
    if uses_tls:
        local = _local_problem(tls)
        if local:
            return local
    if "Unable to connect" not in error:
        return None
    for ep in endpoints:
        ep = str(ep)
        reason = _probe(ep, tls) if ep.startswith("tls/") else _tcp_reachable(ep) if ep.startswith("tcp/") else None
        if reason:
            return reason
    usrpwd = _get(cfg, "transport/auth/usrpwd") or {}
    if _accepted_now(cfg):  # TLS and the credentials are fine: the router was not up in time
        return ("the router came up after the connect timeout: it accepts this session now (start the router "
                "first, or raise connect/timeout_ms)")
    if usrpwd.get("user"):
        return (f"wrong password: the router refused user {usrpwd['user']!r} (wrong password, or a user its "
                "dictionary does not list)")
    if endpoints:
        return ("the router accepted the connection but refused the session (it may want tls/ instead of tcp/, "
                "or a user and password: transport/auth/usrpwd)")
    return None
