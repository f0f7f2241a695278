"""The ``freecap`` command. Each subcommand lives in ``services/commands/<name>.py`` and defines
``register(subparsers)``; the benchmarks live in ``services/offline/bench/<name>.py``."""

from __future__ import annotations

import argparse
import logging
import sys

from .commands import bench, export, models, process, record, router, run, scenes, secrets, simulate, up
from .commands import eval as eval_command

#: The subcommands, in the order ``freecap --help`` lists them.
COMMANDS = (scenes, simulate, process, eval_command, bench, run, up, router, record, export, models, secrets)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="freecap",
        description="FreeCap: calibration-free live motion capture from one LiDAR and any number of cameras.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in COMMANDS:
        mod.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from .lifeline import die_with_parent

    die_with_parent()  # a child of `freecap up` stops when its supervisor dies, even by kill -9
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
