"""The ``headsync`` command line. Exit codes: 0 ok, 2 bad input or config, 1 runtime failure."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from controller.errors import InputError, RuntimeFailure

# Modules that add subcommands; each exposes ``register(subparsers)``.
COMMAND_MODULES = [
    "sim.commands",
    "controller.commands.config_cmd",
    "controller.commands.corpus_cmd",
    "controller.commands.motion_tools",
    "firmware_bridge.commands_servo",
    "firmware_bridge.commands_emulate",
    "controller.commands.run",
    "controller.commands.telemetry_cmd",
    "controller.commands.predict",
    "controller.commands.train_cmd",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="headsync",
        description="Speech-driven head motion for Dynamixel robot heads and a MuJoCo head.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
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
