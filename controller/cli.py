"""The ``headsync`` command line. Exit codes: 0 ok, 2 bad input or config, 1 runtime failure."""

from __future__ import annotations

import argparse
import logging
import sys

from headsync.controller.commands import (
    config_cmd,
    corpus_cmd,
    emulate_cmd,
    motion_tools,
    predict,
    run,
    servo_cmd,
    sim_cmd,
    telemetry_cmd,
    train_cmd,
)
from headsync.core.errors import InputError, RuntimeFailure

# Each module adds its subcommands with ``register(subparsers)`` and imports what its handlers
# need only when they run, so ``headsync --help`` loads none of the pipeline.
COMMAND_MODULES = [sim_cmd, config_cmd, corpus_cmd, motion_tools, servo_cmd, emulate_cmd, run,
                   telemetry_cmd, predict, train_cmd]


def build_parser() -> argparse.ArgumentParser:
    """The ``headsync`` argument parser, with every command module's subcommands."""
    parser = argparse.ArgumentParser(
        prog="headsync",
        description="Speech-driven head motion for Dynamixel robot heads and a MuJoCo head.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``headsync`` command line.

    Args:
        argv: arguments without the program name; ``None`` takes ``sys.argv[1:]``.

    Returns:
        Exit status: 0 on success, 2 for bad input, 1 for a runtime failure, 130 on Ctrl-C.
    """
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"headsync {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeFailure as exc:
        print(f"headsync {args.command}: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"headsync {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
