"""``freecap bench NAME``: the benchmarks (matching, accuracy, live, lidar, vmc)."""

from __future__ import annotations

import importlib

BENCH_MODULES = ("matching", "accuracy", "live", "lidar", "vmc")


def register(sub) -> None:
    p = sub.add_parser("bench", help="run a benchmark and print its table (--json for machines)")
    bsub = p.add_subparsers(dest="bench", metavar="NAME")
    for name in BENCH_MODULES:
        try:
            mod = importlib.import_module(f"services.bench.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"services.bench.{name}":
                continue
            raise
        mod.register(bsub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
