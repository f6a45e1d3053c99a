"""Process CPU time from /proc, for the benchmarks (Linux): the one ``up`` uses too."""

from __future__ import annotations

from guidance.runtime.processes import cpu_seconds

__all__ = ["cpu_seconds"]
