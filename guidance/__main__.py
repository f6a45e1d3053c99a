"""``python -m guidance``: the ``swarm-guidance`` command."""

from guidance.app.cli import run

run()
