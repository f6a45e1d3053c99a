"""``swarm-guidance``: the one console script, with a subcommand per job.

Each subcommand lives in the module that owns the job and exposes
``register(subparsers)``, which adds its parser and sets ``func`` to a callable taking the
parsed arguments and returning the process exit code. This file only wires them up.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

# Modules that register subcommands, in the order ``--help`` lists them.
COMMAND_MODULES = [
    "guidance.commands",  # simulate, plot, summary, scenarios
    "guidance.router",  # router
    "guidance.up",  # up
    "sitl.cli",  # sitl
    "adapters.cli",  # bridge
    "guidance.daemon",  # daemon
    "guidance.record",  # record
    "guidance.replay",  # replay
    "guidance.check",  # check
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarm-guidance",
        description="MAVLink drone-swarm guidance: the Yan-Guan-Tan (2010) law over Eclipse Zenoh.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def setup_logging(verbose: int, quiet: bool) -> None:
    level = logging.WARNING if quiet else logging.DEBUG if verbose > 1 else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", stream=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    return _run(build_parser(), argv)


def main_for(module: str, command: str, argv: list[str] | None = None) -> int:
    """``python -m MODULE ...``: one subcommand alone, without importing the others.

    The flags are those of ``swarm-guidance COMMAND``; ``-v``/``-q`` may stand anywhere. The
    stand-in, bridge and daemon helpers run their children this way, so that a broken
    module elsewhere cannot stop them.
    """
    parser = argparse.ArgumentParser(prog=f"swarm-guidance {command}")
    parser.add_argument("-v", "--verbose", action="count", default=0)
    parser.add_argument("-q", "--quiet", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)
    importlib.import_module(module).register(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    flags = ("-v", "-vv", "--verbose", "-q", "--quiet")
    logging_flags = [a for a in argv if a in flags]  # accepted anywhere, as the helpers pass them
    return _run(parser, [*logging_flags, command, *(a for a in argv if a not in flags)])


def _run(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    args = parser.parse_args(argv)
    setup_logging(args.verbose, args.quiet)
    from guidance.scenario import ScenarioError

    try:
        return int(args.func(args) or 0)
    except ScenarioError as exc:
        print(f"swarm-guidance {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # The reader went away (``swarm-guidance ... | head``): not an error of ours.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
