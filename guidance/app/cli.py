"""``swarm-guidance``: the one console script, a lazy registry of subcommands.

Each subcommand lives in the module that owns the job, which exposes
``register(subparsers)``: it adds its parsers and sets ``func`` to a callable taking the
parsed arguments and returning the exit code. Only the chosen command's module is
imported, so ``swarm-guidance sitl`` does not load the daemon, and a broken module
elsewhere cannot stop it. ``python -m guidance`` is the same command.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

__all__ = ["COMMANDS", "build_parser", "main", "setup_logging"]

# command -> (module that registers it, one-line help), in the order ``--help`` lists them.
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("guidance.app.offline", "run a scenario offline (in-process, deterministic, no network)"),
    "plot": ("guidance.app.offline", "plot a run log (trajectories, distances, clearances) to a PNG"),
    "summary": ("guidance.app.offline", "print the summary of a run log"),
    "scenarios": ("guidance.app.offline", "list the shipped scenarios"),
    "router": ("guidance.app.router", "run a Zenoh router in this process (the parts connect to it)"),
    "certs": ("guidance.app.certs", "generate the secure profile: a CA, one certificate per part, Zenoh configs"),
    "up": ("guidance.app.up", "run the whole stack locally: stand-in, bridge, world, daemon, recorder"),
    "sitl": ("sitl.cli", "simulate the scenario's vehicles as MAVLink systems on UDP (PX4 / ArduPilot stand-in)"),
    "bridge": ("adapters.cli", "bridge the scenario's vehicles (MAVLink) to the swarm (Zenoh)"),
    "conform": ("adapters.conform", "run the conformance sequence against one vehicle; compare with real PX4 / ArduPilot"),
    "daemon": ("guidance.daemon.command", "run the guidance daemon over Zenoh"),
    "record": ("guidance.logs.record", "record every Zenoh sample of a run into an MCAP run log"),
    "replay": ("guidance.logs.replay", "republish a run log's samples on their Zenoh keys with their timing"),
    "check": ("guidance.logs.check", "re-run the law offline on a run's recorded inputs; report differences"),
    "view": ("guidance.app.foxglove_live", "serve the swarm live to Foxglove (WebSocket): 3D scene, map, plots"),
}

# Accepted anywhere on the line (the process helpers pass them after the command).
_LOGGING_FLAGS = ("-v", "-vv", "--verbose", "-q", "--quiet")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser, with the full parsers of ``command``'s module and one-line stubs for the rest."""
    parser = argparse.ArgumentParser(
        prog="swarm-guidance",
        description="MAVLink drone-swarm guidance: the Yan-Guan-Tan (2010) law over Eclipse Zenoh.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    parser.add_argument("--version", action="version", version=f"swarm-guidance {_version()}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = COMMANDS[command][0] if command in COMMANDS else None
    for name, (module, help_text) in COMMANDS.items():
        if module == chosen:
            if name == command:
                importlib.import_module(module).register(sub)
        else:
            sub.add_parser(name, help=help_text)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("swarm-guidance")
    except PackageNotFoundError:
        return "unknown (not installed)"


def setup_logging(verbose: int, quiet: bool) -> None:
    """Root logging to stderr: INFO by default, DEBUG with -vv, WARNING with -q."""
    level = logging.WARNING if quiet else logging.DEBUG if verbose > 1 else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)-7s %(name)s: %(message)s", stream=sys.stderr)


def run() -> None:
    """The ``swarm-guidance`` and ``python -m guidance`` entry point: :func:`main`, then exit.

    A process that opened a Zenoh session exits without the interpreter's finalization, once
    its command has closed what it opened and the output is flushed. On Python < 3.14 a thread
    that takes the GIL during finalization is ended by ``pthread_exit``; Zenoh's own (Rust)
    threads still dropping a Python callback then abort the process with glibc's "FATAL:
    exception not rethrown" (exit 134) after a clean stop (seen at the stand-in's exit; CPython
    gh-87135, PyO3 #4874).
    """
    code = main()
    if "zenoh" not in sys.modules:
        sys.exit(code)
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed or broken pipe: nothing more can be said
            pass
    os._exit(code)


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; its exit code: 0 success, 1 criteria failed, 2 a usage, scenario or
    input-file error, 3 a part failed (``up``), 4 the Zenoh session did not open, 130 interrupted.
    Errors are one line on stderr, never a traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    flags = [a for a in argv if a in _LOGGING_FLAGS]
    rest = [a for a in argv if a not in _LOGGING_FLAGS]
    command = next((a for a in rest if not a.startswith("-")), None)
    args = build_parser(command).parse_args([*flags, *rest])
    setup_logging(args.verbose, args.quiet)
    from guidance.contracts.scenario import ScenarioError
    from guidance.runtime.zenoh_session import EXIT_ZENOH, SessionError

    try:
        return int(args.func(args) or 0)
    except ScenarioError as exc:
        print(f"swarm-guidance {args.command}: {exc}", file=sys.stderr)
        return 2
    except SessionError as exc:
        print(f"swarm-guidance {args.command}: {exc}", file=sys.stderr)
        return EXIT_ZENOH
    except KeyboardInterrupt:
        print(f"swarm-guidance {args.command}: interrupted", file=sys.stderr)
        return 130
    except SystemExit as exc:
        if isinstance(exc.code, str):  # a command's one-line error: a bad input, exit 2
            print(exc.code.replace("swarm-guidance:", f"swarm-guidance {args.command}:", 1), file=sys.stderr)
            return 2
        raise
    except BrokenPipeError:
        # The reader went away (``swarm-guidance ... | head``): not an error of ours.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as exc:
        zenoh = sys.modules.get("zenoh")
        if zenoh is not None and isinstance(exc, zenoh.ZError):  # e.g. no router at --connect: one line, exit 4
            print(f"swarm-guidance {args.command}: Zenoh: {exc}", file=sys.stderr)
            return EXIT_ZENOH
        raise
