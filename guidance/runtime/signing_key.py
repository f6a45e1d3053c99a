"""Where a process gets its MAVLink 2 signing key: a flag, a key file, or the environment.

A key on the command line (``--signing-key HEX``) is visible to every user of the machine in
``ps`` and ``/proc/PID/cmdline``. ``--signing-key-file PATH`` (a file of 64 hex characters,
readable by its owner only, as ssh asks of a private key) and the ``SWARM_GUIDANCE_SIGNING_KEY``
variable (``/proc/PID/environ`` is readable by the owner only) are not; ``up`` hands the key
to its parts through the variable.
"""

from __future__ import annotations

import argparse
import os
import stat
from collections.abc import Mapping
from pathlib import Path

from guidance.contracts.mavcodec import parse_signing_key

__all__ = ["ENV_VAR", "add_signing_key_arguments", "signing_key_hex", "read_key_file"]

ENV_VAR = "SWARM_GUIDANCE_SIGNING_KEY"


def add_signing_key_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """``--signing-key HEX`` and ``--signing-key-file PATH`` (one or the other); ``what`` ends the help."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--signing-key", metavar="HEX",
                   help=f"MAVLink 2 signing key, 64 hex characters: {what}. Visible to other users in ps: "
                        f"prefer --signing-key-file or ${ENV_VAR}")
    g.add_argument("--signing-key-file", metavar="PATH",
                   help=f"read the signing key (64 hex characters) from PATH, which only its owner may read "
                        f"(chmod 600); the default is ${ENV_VAR}, if set")


def read_key_file(path: str | Path) -> str:
    """The key in ``path`` as 64 hex characters; ValueError naming the file if it is unreadable, readable
    by other users, or not a key."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        text = p.read_text(encoding="ascii", errors="replace")
    except OSError as exc:
        raise ValueError(f"{p}: cannot read the signing key: {exc.strerror or exc}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise ValueError(f"{p}: mode {stat.S_IMODE(mode):04o}: a signing key file must be readable by its "
                         f"owner only (chmod 600 {p})")
    key = text.strip()
    try:
        parse_signing_key(key)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None
    return key


def signing_key_hex(args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> str | None:
    """The key the command line or the environment gives, as 64 hex characters, or None.

    ``--signing-key`` first, then ``--signing-key-file``, then ``$SWARM_GUIDANCE_SIGNING_KEY``.
    Raises ValueError saying which source is wrong and what was expected.
    """
    env = os.environ if environ is None else environ
    if getattr(args, "signing_key", None) is not None:
        source, key = "--signing-key", args.signing_key.strip()
    elif getattr(args, "signing_key_file", None) is not None:
        return read_key_file(args.signing_key_file)
    elif env.get(ENV_VAR):
        source, key = f"${ENV_VAR}", env[ENV_VAR].strip()
    else:
        return None
    try:
        parse_signing_key(key)
    except ValueError as exc:
        raise ValueError(f"{source}: {exc}") from None
    return key
