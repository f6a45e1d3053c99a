"""``python -m guidance``: the ``swarm-guidance`` command."""

import sys

from guidance.app.cli import main

sys.exit(main())
