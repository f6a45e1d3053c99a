"""What a bench result was measured on: the commit, the machine, the load, for its JSON file."""

from __future__ import annotations

import os
import platform
import socket
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _git(*args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def load_average() -> list[float]:
    """The 1, 5 and 15 min load averages (runnable processes; 2.0 saturates a 2-core machine)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


def provenance() -> dict:
    """The commit (with ``dirty`` when the tree has uncommitted changes) and the machine."""
    versions = {}
    for dist in ("eclipse-zenoh", "msgspec", "numpy", "pymavlink"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    return {
        "tree": str(ROOT),  # commit is None when this tree is not a git checkout (e.g. a git archive)
        "commit": _git("rev-parse", "HEAD") or None,
        "branch": _git("rev-parse", "--abbrev-ref", "HEAD") or None,
        "dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "machine": {"hostname": socket.gethostname(), "platform": platform.platform(), "cpu": _cpu_model(),
                    "cpus": os.cpu_count(), "python": sys.version.split()[0]},
        "versions": versions,
        "command": [Path(sys.argv[0]).name, *sys.argv[1:]],
    }
