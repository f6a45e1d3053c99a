"""The secure profile's files: Zenoh configs whose file paths are relative to the file's own
directory, and files written whole with their mode (no crypto imports)."""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path

import zenoh

__all__ = ["FILE_KEYS", "load_config", "write_file"]

# Config keys that name files: resolved against the config file's directory.
FILE_KEYS = ("transport/link/tls/root_ca_certificate", "transport/link/tls/listen_certificate",
             "transport/link/tls/listen_private_key", "transport/link/tls/connect_certificate",
             "transport/link/tls/connect_private_key", "transport/auth/usrpwd/dictionary_file")


def _where_and_what(path: Path, exc: Exception) -> str:
    """``FILE[:LINE:COLUMN]: message`` from Zenoh's error text (which names no file and ends with a Rust
    source location)."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?$", "", " ".join(str(exc).split()))
    m = re.search(r'msg: "(.*)", location: Some\(Location \{ line: (\d+), column: (\d+) \}\)', text)
    return f"{path}:{m[2]}:{m[3]}: {m[1]}" if m else f"{path}: {text}"


def load_config(path: str | Path) -> zenoh.Config:
    """A Zenoh config from a JSON5 file, its relative file paths taken from the file's directory.

    Raises ``zenoh.ZError`` whose message starts with the file's path (Zenoh's own names no file).
    """
    path = Path(path)
    try:
        cfg = zenoh.Config.from_file(str(path))
        for key in FILE_KEYS:
            value = json.loads(cfg.get_json(key))
            if isinstance(value, str) and value and not os.path.isabs(value):
                cfg.insert_json5(key, json.dumps(str((path.parent / value).resolve())))
    except zenoh.ZError as exc:
        raise zenoh.ZError(_where_and_what(path, exc)) from None
    return cfg


def write_file(path: Path, data: bytes, secret: bool) -> None:
    """Write ``path`` whole with mode 0600 (``secret``) or 0644, also over an existing file of another mode.

    A temporary file in the same directory, renamed over ``path``: a reader never sees half a
    key, and the mode is the one set here, not the old file's (``open(O_TRUNC)`` keeps the old one).
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, 0o600 if secret else 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
