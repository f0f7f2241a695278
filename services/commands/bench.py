"""``freecap bench NAME``: the benchmarks (matching, matcher-cost, accuracy, live, scale, stage-cost, lidar, real, vmc)."""

from __future__ import annotations

from ..offline.bench import accuracy, lidar, live, matchercost, matching, real, scale, stagecost, vmc

#: The benchmarks, in the order ``freecap bench --help`` lists them.
BENCHMARKS = (matching, matchercost, accuracy, live, scale, stagecost, lidar, real, vmc)


def register(sub) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its table (--json for machines)")
    bsub = p.add_subparsers(dest="bench", metavar="NAME")
    for mod in BENCHMARKS:
        mod.register(bsub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
