"""Every part reads a scenario and the wire contracts; none should pay for scipy unless it uses it.

scipy takes about 0.8 s of CPU to import here, in each of the four or five processes ``up``
starts at once on two cores: without it the bridge is ready in about 1 s instead of 3 s.
The parts that run the law on a clock (daemon, simulate) load it at start instead, so no tick
pays for the first import.
"""

from __future__ import annotations

import subprocess
import sys

import pytest


def _loaded(module: str, *names: str) -> list[bool]:
    """Whether each of ``names`` is in sys.modules after a fresh interpreter imports ``module``."""
    code = f"import sys\nimport {module}\nprint(*[n in sys.modules for n in {names!r}])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    return [w == "True" for w in out.stdout.split()]


@pytest.mark.parametrize("module", ["guidance.contracts.scenario", "guidance.contracts.wire", "sitl.cli", "adapters.cli"])
def test_contracts_and_the_edge_parts_do_not_import_scipy(module: str) -> None:
    assert _loaded(module, "scipy") == [False]


def test_the_daemon_loads_the_kd_tree_at_start() -> None:
    assert _loaded("guidance.daemon.service", "scipy.spatial", "scipy.optimize") == [True, True]
