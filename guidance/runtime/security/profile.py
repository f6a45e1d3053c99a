"""The secure profile on disk: certificates, passwords and readable Zenoh configs (JSON5).

A profile directory holds (docs/security.md)::

    ca.pem, ca-key.pem              the certificate authority (keep ca-key.pem off flying hosts)
    router.pem, router-key.pem      the router's certificate, SAN = every host it is dialled as
    PART.pem, PART-key.pem          one per part, common name PART (the access-control identity)
    passwords.txt                   the router's user:password dictionary (one user per part)
    PART.json5                      the part's client config: mutual TLS, its user and password
    router.json5                    the router's config: mutual TLS, the dictionary, default-deny access control
    files.txt                       the names of the files above (a rewrite removes those it no longer makes)

File paths inside the configs are relative to the config file's directory:
:func:`guidance.runtime.security.files.load_config` resolves them, so the directory can be copied
to any place on any host.
"""

from __future__ import annotations

import json
import secrets
from pathlib import Path

from guidance.runtime.security import pki
from guidance.runtime.security.acl import ROUTER, access_control, role_of
from guidance.runtime.security.files import write_file

__all__ = ["PASSWORDS", "DEFAULT_PREFIXES", "DEFAULT_ENDPOINT", "UP_PARTS", "config_path", "profile_for_up", "write_profile"]

PASSWORDS = "passwords.txt"
MANIFEST = "files.txt"
DEFAULT_PREFIXES = ("swarm/*",)  # every scenario under the default prefix swarm/{name}
DEFAULT_ENDPOINT = "tls/127.0.0.1:7447"
CONNECT_TIMEOUT_MS = 10_000
_HEADER = ("// Written by `swarm-guidance certs` (docs/security.md). File paths are relative to this file's\n"
           "// directory when read by swarm-guidance (--zenoh-config, router --certs); zenohd reads them\n"
           "// relative to its working directory.\n")


def config_path(directory: Path, part: str) -> Path:
    return Path(directory) / f"{part}.json5"


def _tls(name: str, listen: bool) -> dict:
    tls = {"root_ca_certificate": pki.CA_CERT, "enable_mtls": True,
           "connect_certificate": f"{name}.pem", "connect_private_key": f"{name}-key.pem"}
    if listen:
        tls.update({"listen_certificate": f"{name}.pem", "listen_private_key": f"{name}-key.pem"})
    return tls


def _write_text(path: Path, text: str, secret: bool) -> None:
    write_file(path, text.encode(), secret)


def _replace_manifest(d: Path, written: list[Path]) -> None:
    """Remove the files an earlier run wrote that this one did not (parts no longer listed, passwords.txt
    after --no-passwords), then list this run's. Only names from the old list, inside ``d``, are removed."""
    names = [f.name for f in written]
    try:
        old = [ln.strip() for ln in (d / MANIFEST).read_text().splitlines() if ln.strip() and ln[0] != "#"]
    except FileNotFoundError:
        old = []
    for name in old:
        if name not in names and Path(name).name == name and name not in (".", ".."):
            (d / name).unlink(missing_ok=True)
    _write_text(d / MANIFEST, "# the files `swarm-guidance certs` wrote here; certs --force removes those it no "
                              "longer writes\n" + "".join(f"{n}\n" for n in names), secret=False)


def _dumps(obj: object, indent: str = "") -> str:
    """JSON (valid JSON5) for reading: anything that fits on one line of ~110 characters stays on one."""
    flat = json.dumps(obj)
    if not isinstance(obj, (dict, list)) or len(indent) + len(flat) <= 110:
        return flat
    inner = indent + "  "
    if isinstance(obj, dict):
        items = [f"{inner}{json.dumps(k)}: {_dumps(v, inner)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + f"\n{indent}}}"
    return "[\n" + ",\n".join(inner + _dumps(v, inner) for v in obj) + f"\n{indent}]"


def _write(path: Path, cfg: dict, secret: bool) -> None:
    _write_text(path, _HEADER + _dumps(cfg) + "\n", secret)


def write_profile(directory: str | Path, parts: list[str], hosts: list[str] | None = None,
                  prefixes: list[str] | None = None, connect: list[str] | None = None,
                  listen: list[str] | None = None, passwords: bool = True) -> list[Path]:
    """Generate a whole profile into ``directory``; returns the files written.

    ``hosts``: extra router SAN entries beyond 127.0.0.1 and localhost; ``connect``: where the
    parts dial (their local router); ``listen``: the router's endpoints; ``passwords``: also
    user/password authentication on top of the certificates.
    """
    d = Path(directory)
    parts = list(dict.fromkeys(parts))
    for p in parts:
        role_of(p)
    if ROUTER in parts:
        raise ValueError(f"part {ROUTER!r}: the router's certificate is always made; name the parts that connect")
    d.mkdir(parents=True, exist_ok=True)
    pki.issue_ca(d)
    pki.issue_leaf(d, ROUTER, list(dict.fromkeys([*pki.DEFAULT_HOSTS, *(hosts or [])])))
    users = {}
    for p in parts:
        pki.issue_leaf(d, p)
    for name in [*parts, ROUTER]:
        users[name] = secrets.token_urlsafe(24)
    written = [d / pki.CA_CERT, d / pki.CA_KEY]
    base = {"scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    for p in parts:
        cfg = {"mode": "client", "connect": {"endpoints": list(connect or [DEFAULT_ENDPOINT]),
                                             "timeout_ms": CONNECT_TIMEOUT_MS},
               **base, "transport": {"link": {"tls": _tls(p, listen=False)}}}
        if passwords:
            cfg["transport"]["auth"] = {"usrpwd": {"user": p, "password": users[p]}}
        _write(config_path(d, p), cfg, secret=passwords)
        written += [pki.cert_path(d, p), pki.key_path(d, p), config_path(d, p)]
    router = {"mode": "router", "listen": {"endpoints": list(listen or [DEFAULT_ENDPOINT])},
              "connect": {"endpoints": []}, **base, "transport": {"link": {"tls": _tls(ROUTER, listen=True)}},
              "access_control": access_control(parts, list(prefixes or DEFAULT_PREFIXES), usernames=passwords)}
    if passwords:
        router["transport"]["auth"] = {"usrpwd": {"user": ROUTER, "password": users[ROUTER],
                                                  "dictionary_file": PASSWORDS}}
        _write_text(d / PASSWORDS, "".join(f"{u}:{pw}\n" for u, pw in users.items()), secret=True)
        written.append(d / PASSWORDS)
    _write(config_path(d, ROUTER), router, secret=passwords)
    written += [pki.cert_path(d, ROUTER), pki.key_path(d, ROUTER), config_path(d, ROUTER)]
    _replace_manifest(d, written)
    return [*written, d / MANIFEST]


UP_PARTS = ("daemon", "bridge", "world", "record", "view")  # up's identities: view is up's own subscriber


def profile_for_up(certs: str | Path | None, run_dir: Path, prefix: str, passwords: bool = True,
                   base: Path | None = None) -> Path:
    """The profile directory ``up --secure`` runs with: ``certs`` checked, or a new one in ``run_dir/certs``.

    A new one is for this run only (up makes another each run), so its CA key is deleted once the
    certificates are issued: nothing can be signed with it afterwards. ``certs`` relative to ``base``
    (the scenario file's directory). Raises ValueError naming a missing file of a given directory.
    """
    if certs is None:
        d = run_dir / "certs"
        write_profile(d, list(UP_PARTS), prefixes=[prefix], passwords=passwords)
        (d / pki.CA_KEY).unlink()
        return d
    d = Path(base or ".") / certs
    missing = [f"{n}.json5" for n in (ROUTER, *UP_PARTS[:4]) if not config_path(d, n).is_file()]
    if missing:
        raise ValueError(f"{d}: no {', '.join(missing)} (write the profile with swarm-guidance certs {d} "
                         f"--parts {','.join(UP_PARTS)})")
    _check_covers(config_path(d, ROUTER), prefix)
    return d


def _check_covers(router_file: Path, prefix: str) -> None:
    """Raise ValueError unless the router's access control lets the daemon put under ``prefix``: a profile
    made for other prefixes would drop every put silently, and the run would only fail to fly."""
    import zenoh

    try:
        acl = json.loads(zenoh.Config.from_file(str(router_file)).get_json("access_control"))
    except (zenoh.ZError, ValueError) as exc:
        raise ValueError(f"{router_file}: not a Zenoh config: {exc}") from None
    if not acl.get("enabled"):
        return
    probe = zenoh.KeyExpr(f"{prefix}/setpoint/1")
    if not any(zenoh.KeyExpr(k).includes(probe) for r in acl.get("rules", []) for k in r.get("key_exprs", [])
               if r.get("permission") == "allow" and "put" in r.get("messages", [])
               and "ingress" in r.get("flows", ["ingress"])):
        raise ValueError(f"{router_file}: its access control allows no put under the scenario's prefix {prefix} "
                         f"(make the profile with certs --prefix {prefix})")
