"""``freecap run solver``: SMPL fitting of every fused frame.

Subscribes ``keys.fused_joints`` (FIFO of ``--queue`` frames, default 8; when the solver falls behind the
oldest waiting frame is dropped and counted), publishes ``SmplSolver.process(fused)`` — a
:class:`freecap_core.frames.PoseResults` — on ``keys.smpl_results``.

``--smpl-model PATH`` (default: the ``FREECAP_SMPL_MODEL`` environment variable, which ``freecap up``
passes on to its children unchanged) points the solver at the user's licensed SMPL file: results then
carry β and ``shape_model == "smpl"``. A missing or corrupt file is fatal at start-up (logged, exit
code 2, so a supervisor shows the crash); it never silently falls back to the template.

``--shard i/n`` (default: none): solve only the persons this shard owns among the live solver shards
(:class:`services.bus.shards.ShardSet`). With ``--shard`` (n > 1) or ``--to-merger`` — whenever more than
one fuser or solver runs — the partial results go to ``keys.smpl_shard_results`` and
:mod:`services.stages.merger` publishes one complete ``PoseResults`` per LiDAR frame on ``keys.smpl_results``.
Then every fused part taken is answered (``services.bus.shards``: with this shard's persons, or none, or
"shed"), and when 2 x ``--queue`` parts wait the solver thins LiDAR frames by seq
(:class:`freecap_core.shedding.FrameThinner`, answering the ones it sheds); its queue holds 4 x ``--queue``
parts before the oldest is dropped; when the last LiDAR token ends (a replay finished) and its parts are
taken, thinning stops (``FrameThinner.stream_ended``). ``/status`` counts the LiDAR seq numbers missing from the fused frames
received, per fuser (``lidar_seq_gaps``).
"""

from __future__ import annotations

import argparse
import functools
import logging
import os
import time
from collections.abc import Callable

from freecap_core.frames import FusedPersons, PoseResults
from freecap_core.shedding import FrameThinner, SeqGaps

from ..bus import keys, schema
from ..bus.inbox import Item
from ..bus.service import Service
from ..bus.session import BusConfig, LidarStreamEnd, add_bus_arguments, bus_config_from_args, declare_alive
from ..bus.shards import ShardAnswer, ShardSet, encode_answer, parse_shard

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


def fused_subset(fr: FusedPersons, mask) -> FusedPersons:
    """The persons ``mask`` (P,) bool of a fused frame (same time and seq)."""
    sensors = tuple(s for s, m in zip(fr.sensors, mask) if m) if fr.sensors else ()
    return FusedPersons(fr.t, fr.seq, fr.person_ids[mask], fr.joints[mask], fr.confidence[mask],
                        fr.bone_lengths[mask], sensors, None if fr.body_pose is None else fr.body_pose[mask])


class SolverService(Service):
    name = "solver"

    def __init__(self, bus: BusConfig, *, queue: int = 8, shard: tuple[int, int] | None = None,
                 to_merger: bool = False, factory: Callable[[], object] = default_solver_factory):
        super().__init__(bus)
        self.queue = queue
        self.solver = factory()
        self.solved = 0
        #: the solver shards (None: this process solves every person)
        self.shards = ShardSet("solver", *shard) if shard is not None else None
        self.to_merger = to_merger or (shard is not None and shard[1] > 1)
        #: for the merger: every fused part taken is answered; LiDAR frames thinned by seq from 2 x ``queue`` waiting
        self.thinner = FrameThinner(high=2 * queue) if self.to_merger else None
        #: LiDAR seq numbers missing from the fused frames received, per fuser (``fused`` when unsharded)
        self.seq_gaps = SeqGaps()
        #: the live LiDAR tokens; when the last goes the thinner returns to level 0
        self.lidar_end = LidarStreamEnd()

    @property
    def ident(self) -> str:
        """This solver's name in the merger's answers (``solver`` or ``solver-<i>``)."""
        return self.shards.ident if self.shards is not None else "solver"

    def setup(self) -> None:
        # for the merger the queue holds 4x: the thinner answers the frames it sheds, overflow is the last resort
        self.lane("fused", policy="fifo", maxlen=self.queue * (4 if self.to_merger else 1), priority=0)
        self.subscribe(keys.fused_joints(self.site), "fused")
        if self.thinner is not None:
            self.subscribe_liveliness(keys.alive(self.site, "lidar", "*", "*"), self.lidar_end.on_alive)
        if self.shards is not None:
            self._tokens.append(declare_alive(self.session, self.site, "shard", self.shards.ident, self.instance))
            self.subscribe_liveliness(ShardSet.watch_key(self.site), self.shards.on_alive)

    def tick(self) -> None:
        """The LiDAR stream ended and its parts are all taken: nothing more to thin for (level 0)."""
        ended = self.lidar_end.take_ended(lambda: not self.inbox.sizes().get("fused", 0))
        if ended and self.thinner is not None:
            self.thinner.stream_ended()

    def handle(self, item: Item) -> None:
        wall0 = time.time()
        if not self.to_merger:
            fr = self.decode(item, FusedPersons)
            if fr is None:
                return
            self.seq_gaps.see("fused", fr.seq)
            t0 = time.perf_counter()
            res = self.solver.process(fr)
            self.latency.add(time.perf_counter() - t0)
            self.solved += 1
            self._publish(keys.smpl_results(self.site), schema.encode(res), item, wall0, fr)
            return
        fr, answer = self.decode_answered(item, FusedPersons)
        if fr is None:
            return
        fuser = answer.fuser if answer is not None else "fuser"
        self.seq_gaps.see(fuser, fr.seq)
        keep = self.thinner.observe(fr.seq, self.inbox.sizes().get("fused", 0))
        shed = (answer is not None and answer.shed) or not keep
        if self.shards is not None:
            fr = fused_subset(fr, self.shards.mine(fr.person_ids))
        t0 = time.perf_counter()
        if shed or not len(fr.person_ids):  # answered with no person: nothing waits for it
            res = PoseResults(fr.t, fr.seq, (), getattr(self.solver, "shape_model", "template"))
        else:
            res = self.solver.process(fr)
            self.latency.add(time.perf_counter() - t0)
            self.solved += 1
        payload = encode_answer(res, ShardAnswer(fuser, self.ident, shed))
        self._publish(keys.smpl_shard_results(self.site), payload, item, wall0, fr)

    def _publish(self, key: str, payload: bytes, item: Item, wall0: float, fr: FusedPersons) -> None:
        wall1 = time.time()
        self.publish(key, payload)
        if self.hops is not None:
            for event, wall in (("recv", item.t_recv), ("start", wall0), ("publish", wall1)):
                self.hops.mark(event, "fused", fr.seq, fr.t, wall)

    def status_extra(self) -> dict:
        return {"solved": self.solved, "shape_model": getattr(self.solver, "shape_model", None),
                **(self.shards.status() if self.shards is not None else {}),
                **(self.thinner.status() if self.thinner is not None else {}),
                "degraded": self.thinner.describe() if self.thinner is not None else [],
                "lidar_seq_gaps": dict(self.seq_gaps.missing)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--queue", type=int, default=8, help="fused frames allowed to wait (oldest dropped beyond)")
    p.add_argument("--smpl-model", default=smpl_model_from_env(), metavar="PATH",
                   help=f"your licensed SMPL model file (.npz/.pkl): results carry betas (default ${SMPL_MODEL_ENV})")
    p.add_argument("--shard", type=parse_shard, default=None, metavar="i/n",
                   help="solve only the persons this shard owns among the live solver shards (default: all)")
    p.add_argument("--to-merger", action="store_true",
                   help="publish partial results for the merger (implied by --shard i/n with n > 1)")


def main(args) -> int:
    from freecap_core.errors import ModelError

    path = getattr(args, "smpl_model", None) or None
    factory = functools.partial(default_solver_factory, path)
    try:
        svc = SolverService(bus_config_from_args(args), queue=args.queue, shard=args.shard,
                            to_merger=args.to_merger, factory=factory)
    except ModelError as exc:
        log.error("solver: cannot start with --smpl-model %r: %s", path, exc)
        return EXIT_BAD_MODEL
    log.info("solver: shape model %s%s", svc.solver.shape_model, f" ({path})" if path else "")
    return svc.run()
