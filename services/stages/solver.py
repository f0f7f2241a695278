"""``freecap run solver``: SMPL fitting of every fused frame.

Subscribes ``keys.fused_joints`` (FIFO of ``--queue`` frames, default 8; when the solver falls behind the
oldest waiting frame is dropped and counted), publishes ``SmplSolver.process(fused)`` — a
:class:`freecap_core.frames.PoseResults` — on ``keys.smpl_results``.

``--smpl-model PATH`` (default: the ``FREECAP_SMPL_MODEL`` environment variable, which ``freecap up``
passes on to its children unchanged) points the solver at the user's licensed SMPL file: results then
carry β and ``shape_model == "smpl"``. A missing or corrupt file is fatal at start-up (logged, exit
code 2, so a supervisor shows the crash); it never silently falls back to the template.
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import time
from collections.abc import Callable

from freecap_core.frames import FusedPersons

from ..bus import keys, schema
from ..bus.inbox import Item
from ..bus.service import Service
from ..bus.session import BusConfig, add_bus_arguments, bus_config_from_args

log = logging.getLogger("freecap.solver")

#: Environment variable holding the default ``--smpl-model`` path.
SMPL_MODEL_ENV = "FREECAP_SMPL_MODEL"
#: Exit code of ``main`` when the SMPL model cannot be loaded.
EXIT_BAD_MODEL = 2


def default_solver_factory(smpl_model_path: str | None = None):
    """The real :class:`~freecap_core.smpl_solver.SmplSolver`; raises ``ModelError`` for a bad model file."""
    from freecap_core.smpl_solver import SmplSolver, SolverConfig

    return SmplSolver(SolverConfig(smpl_model_path=smpl_model_path))


def smpl_model_from_env() -> str | None:
    """``$FREECAP_SMPL_MODEL`` or None when unset or empty."""
    return os.environ.get(SMPL_MODEL_ENV) or None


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
        return {"solved": self.solved, "shape_model": getattr(self.solver, "shape_model", None)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--queue", type=int, default=8, help="fused frames allowed to wait (oldest dropped beyond)")
    p.add_argument("--smpl-model", default=smpl_model_from_env(), metavar="PATH",
                   help=f"your licensed SMPL model file (.npz/.pkl): results carry betas (default ${SMPL_MODEL_ENV})")


def main(args) -> int:
    from freecap_core.errors import ModelError

    path = getattr(args, "smpl_model", None) or None
    factory = functools.partial(default_solver_factory, path)
    try:
        svc = SolverService(bus_config_from_args(args), queue=args.queue, factory=factory)
    except ModelError as exc:
        log.error("solver: cannot start with --smpl-model %r: %s", path, exc)
        return EXIT_BAD_MODEL
    log.info("solver: shape model %s%s", svc.solver.shape_model, f" ({path})" if path else "")
    return svc.run()
