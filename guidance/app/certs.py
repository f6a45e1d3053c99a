"""``swarm-guidance certs DIR --parts daemon,bridge,world,record``: the secure profile's files.

A CA, the router's certificate (SAN: 127.0.0.1, localhost and every ``--host``), one
certificate and key per part (common name = the part's name, its access-control identity),
a password per part, readable Zenoh configs per part (``PART.json5``) and the router's
(``router.json5``, default-deny access control). See docs/security.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from guidance.runtime.security.acl import ROLES

DEFAULT_PARTS = "daemon,bridge,world,record"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("certs", help="generate the secure profile: a CA, one certificate per part, Zenoh configs",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dir", metavar="DIR", help="directory to write (created; an existing CA is kept unless --force)")
    p.add_argument("--parts", default=DEFAULT_PARTS, metavar="LIST",
                   help=f"comma-separated part names, each a role ({', '.join(ROLES)}) or ROLE-SUFFIX "
                        f"(e.g. bridge-a); default {DEFAULT_PARTS}")
    p.add_argument("--host", action="append", default=[], metavar="HOST",
                   help="another IP or DNS name the router is dialled as (repeatable; 127.0.0.1 and localhost "
                        "are always in its certificate)")
    p.add_argument("--prefix", action="append", metavar="PREFIX",
                   help="key prefix the access control covers (repeatable; default swarm/*, every scenario's "
                        "default prefix)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="where the parts dial their router (default tls/127.0.0.1:7447)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="where the router listens (default tls/127.0.0.1:7447; tls/0.0.0.0:7447 for other hosts)")
    p.add_argument("--no-passwords", action="store_true",
                   help="certificates only, no user/password authentication on top")
    p.add_argument("--force", action="store_true", help="replace an existing CA and every file in DIR")
    p.set_defaults(func=cmd_certs)


def cmd_certs(args: argparse.Namespace) -> int:
    from guidance.runtime.security.acl import role_of
    from guidance.runtime.security.profile import write_profile

    parts = [p.strip() for p in args.parts.split(",") if p.strip()]
    if not parts:
        raise SystemExit("swarm-guidance: --parts: expected a comma-separated list, e.g. daemon,bridge,world,record")
    for p in parts:
        try:
            role_of(p)
        except ValueError as exc:
            raise SystemExit(f"swarm-guidance: --parts: {exc}") from None
    for ep in (args.connect or []) + (args.listen or []):
        if not ep.startswith("tls/"):
            raise SystemExit(f"swarm-guidance: {ep}: expected a tls/HOST:PORT endpoint (the profile is mutual TLS)")
    out = Path(args.dir)
    if (out / "ca.pem").exists() and not args.force:
        raise SystemExit(f"swarm-guidance: {out}/ca.pem exists: a new CA would lock out every host that has the old "
                         "one; pass --force to replace it")
    try:
        files = write_profile(out, parts, hosts=args.host, prefixes=args.prefix, connect=args.connect,
                              listen=args.listen, passwords=not args.no_passwords)
    except (OSError, ValueError) as exc:
        raise SystemExit(f"swarm-guidance: {out}: {exc}") from None
    print(f"wrote {len(files)} files to {out}: CA, router ({', '.join(['127.0.0.1', 'localhost', *args.host])}), "
          f"parts {', '.join(parts)}")
    print(f"  router:  swarm-guidance router --certs {out}")
    print(f"  a part:  swarm-guidance daemon SCENARIO --zenoh-config {out}/daemon.json5")
    return 0
