"""``freecap run solver``: SMPL fitting of every fused frame.

Subscribes ``keys.fused_joints`` (FIFO of ``--queue`` frames, default 8; when the solver falls behind the
oldest waiting frame is dropped and counted), publishes ``SmplSolver.process(fused)`` — a
:class:`freecap_core.frames.PoseResults` — on ``keys.smpl_results``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

from freecap_core.frames import FusedPersons

from . import keys, schema
from .bus import BusConfig, Item, Service, add_bus_arguments, bus_config_from_args


def default_solver_factory():
    from freecap_core.smpl_solver import SmplSolver, SolverConfig

    return SmplSolver(SolverConfig())


class SolverService(Service):
    name = "solver"

    def __init__(self, bus: BusConfig, *, queue: int = 8, factory: Callable[[], object] = default_solver_factory):
        super().__init__(bus)
        self.queue = queue
        self.solver = factory()
        self.solved = 0

    def setup(self) -> None:
        self.lane("fused", policy="fifo", maxlen=self.queue, priority=0)
        self.subscribe(keys.fused_joints(self.site), "fused")

    def handle(self, item: Item) -> None:
        fr = self.decode(item, FusedPersons)
        if fr is None:
            return
        t0 = time.perf_counter()
        res = self.solver.process(fr)
        self.latency.add(time.perf_counter() - t0)
        self.publish(keys.smpl_results(self.site), schema.encode(res))
        self.solved += 1

    def status_extra(self) -> dict:
        return {"solved": self.solved}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--queue", type=int, default=8, help="fused frames allowed to wait (oldest dropped beyond)")


def main(args) -> int:
    return SolverService(bus_config_from_args(args), queue=args.queue).run()
