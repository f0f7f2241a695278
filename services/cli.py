"""The ``freecap`` command. Each subcommand lives in ``services/commands/<name>.py`` and
defines ``register(subparsers)``; the benchmarks live in ``services/bench/<name>.py``."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

COMMAND_MODULES = ("scenes", "simulate", "process", "eval", "bench", "run", "up", "record", "export", "models")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="freecap",
        description="FreeCap: calibration-free live motion capture from one LiDAR and any number of cameras.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(f"services.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"services.commands.{name}":
                continue  # command not part of this build
            raise
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
