"""Process CPU time from /proc, for the benchmarks (Linux)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cpu_seconds"]

TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """User + system CPU time (s) the process ``pid`` has used so far."""
    # The command name in field 2 may contain spaces or ')': split after the last ')'.
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_PER_S  # utime + stime
