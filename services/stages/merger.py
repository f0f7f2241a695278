"""``freecap run merger``: one complete ``PoseResults`` per LiDAR frame out of the shards' partial results.

When the fuser or the solver runs as several shards (``--shard i/n``, ``freecap up --fusers N --solvers M``),
each solver shard answers every fused part it takes on ``keys.smpl_shard_results``: the persons it solved, or
none (it owns none of them, or the frame was shed), with who answered (``services.bus.shards``: the
(fuser, solver) pair and a ``shed`` flag). The merger also subscribes ``keys.lidar_persons``: a LiDAR frame
names the persons its result must hold (its track ids). Frames are released in LiDAR-time order on
``keys.smpl_results``:

- **complete**: every person of the LiDAR frame has arrived (a person sent twice while the shards re-balance
  is kept once) -> published (``merged``);
- **finished incomplete**: every live (fuser, solver) pair (shards and unsharded stages alive by liveliness:
  :class:`services.bus.shards.StageLiveness`) has answered this frame or a later one (one pair's answers come in LiDAR order) and persons are missing ->
  dropped and counted, as ``shed`` when a shard answered it shed, else ``incomplete``;
- with no fuser or solver alive to the merger (no liveliness seen), the older rule: a frame whose missing persons were all
  solved in a later frame, or are absent from a later complete frame, is dead (``incomplete``).

All of these count work: nothing waits on a clock, so a machine twice as slow loses nothing more. At most
``--max-frames`` (64) frames wait (a stage that hangs alive); beyond that the oldest is dropped and counted
(``overflow``). A part of a frame already released or dropped is ignored, counted ``late`` when it carries
persons. ``/status`` also counts the LiDAR seq numbers missing from the LiDAR frames received
(``lidar_seq_gaps``, per sensor) and from the results published (``results_seq_gaps``: shed, incomplete or
never seen).
"""

from __future__ import annotations

import argparse
import collections
import time

from freecap_core.frames import LidarPersons, PoseResults
from freecap_core.shedding import SeqGaps

from ..bus import keys, schema
from ..bus.inbox import Item
from ..bus.service import Service
from ..bus.session import BusConfig, add_bus_arguments, bus_config_from_args
from ..bus.shards import ShardSet, StageLiveness

#: Released or dropped frames remembered, to recognise their late parts (about 100 s at 10 Hz).
CLOSED_KEPT = 1024


class _Frame:
    __slots__ = ("t", "seq", "expected", "persons", "shape_model", "answered", "shed")

    def __init__(self, t: float, seq: int):
        self.t, self.seq = t, seq
        self.expected: list[int] | None = None  # the LiDAR frame's track ids, in its order
        self.persons: dict = {}  # person id -> PersonResult
        self.shape_model = "template"
        self.answered: set = set()  # (fuser, solver) pairs that answered this frame
        self.shed = False  # some shard shed it

    @property
    def key(self) -> tuple[float, int]:
        return self.t, self.seq

    def missing(self) -> set[int] | None:
        return None if self.expected is None else set(self.expected) - set(self.persons)

    def complete(self) -> bool:
        return self.expected is not None and not self.missing()


class MergerService(Service):
    """See the module docstring."""

    name = "merger"

    def __init__(self, bus: BusConfig, *, max_frames: int = 64):
        super().__init__(bus)
        self.max_frames = max_frames
        self.frames: dict[tuple[float, int], _Frame] = {}
        self.merged = 0
        self.incomplete = 0
        self.shed = 0
        self.overflow = 0
        self.duplicates = 0
        self.late = 0
        #: (t, seq) of the frames released or dropped lately (a part of one arriving after is late)
        self.closed: collections.OrderedDict = collections.OrderedDict()
        #: (fuser, solver) pair -> (t, seq) of the latest frame it answered
        self.last_answer: dict[tuple[str, str], tuple[float, int]] = {}
        self.stages = StageLiveness()
        self.lidar_gaps = SeqGaps()
        self.result_gaps = SeqGaps()

    def setup(self) -> None:
        # one priority: taken in arrival order, so a frame's LiDAR persons come before its parts
        self.lane("lidar", policy="fifo", maxlen=256, priority=0)
        self.lane("parts", policy="fifo", maxlen=1024, priority=0)
        self.subscribe(keys.lidar_persons(self.site), "lidar")
        self.subscribe(keys.smpl_shard_results(self.site), "parts")
        self.subscribe_liveliness(ShardSet.watch_key(self.site), self.stages.on_alive)
        for stage in self.stages.stages:
            self.subscribe_liveliness(keys.alive(self.site, "service", stage, "*"), self.stages.on_alive)

    def _frame(self, t: float, seq: int) -> _Frame:
        fr = self.frames.get((t, seq))
        if fr is None:
            fr = self.frames[(t, seq)] = _Frame(t, seq)
        return fr

    def handle(self, item: Item) -> None:
        if item.lane == "lidar":
            lp = self.decode(item, LidarPersons)
            if lp is not None:
                self.lidar_gaps.see(lp.sensor_id, lp.seq)
                if (lp.t, lp.seq) not in self.closed:
                    self._frame(lp.t, lp.seq).expected = [int(i) for i in lp.track_ids]
        else:
            res, answer = self.decode_answered(item, PoseResults)
            if res is None:
                pass
            elif (res.t, res.seq) in self.closed:
                if res.persons:
                    self.late += 1
                    self.counters.add("dropped", "late parts")
            else:
                fr = self._frame(res.t, res.seq)
                if answer is not None:
                    pair = (answer.fuser, answer.solver or "solver")
                    fr.answered.add(pair)
                    fr.shed |= answer.shed
                    last = self.last_answer.get(pair)
                    if last is None or fr.key > last:
                        self.last_answer[pair] = fr.key
                if res.persons:
                    fr.shape_model = res.shape_model
                for p in res.persons:
                    if p.person_id in fr.persons:
                        self.duplicates += 1
                    else:
                        fr.persons[p.person_id] = p
        self.release()

    def tick(self) -> None:
        self.release()

    def _answered_by_all(self, head: _Frame, later: list[_Frame], pairs: list) -> bool:
        """Has every live (fuser, solver) pair answered ``head`` or a later frame (so no more parts will come),
        and is its LiDAR frame known or a later one's (LiDAR frames of a sensor come in order)?"""
        if head.expected is None and not any(f.expected is not None for f in later):
            return False
        return all(p in head.answered or self.last_answer.get(p, head.key) > head.key for p in pairs)

    def _dead(self, head: _Frame, later: list[_Frame]) -> bool:
        """Has later work shown that ``head`` will never complete (the rule for parts without answers)?"""
        missing = head.missing()
        done = [f for f in later if f.complete() and f.expected]
        if missing is None:
            return bool(done)
        return all(any(pid in f.persons for f in later) or any(pid not in f.expected for f in done)
                   for pid in missing) and bool(done or any(f.persons for f in later))

    def release(self) -> None:
        """Publish the complete frames at the head (LiDAR-time order), dropping the finished incomplete ones."""
        pairs = self.stages.pairs()
        while self.frames:
            order = sorted(self.frames.values(), key=lambda f: f.key)
            head = order[0]
            if head.complete():
                persons = tuple(head.persons[i] for i in head.expected)
                payload = schema.encode(PoseResults(head.t, head.seq, persons, head.shape_model))
                wall = time.time()
                self.publish(keys.smpl_results(self.site), payload)
                if self.hops is not None:
                    self.hops.mark("publish", "merged", head.seq, head.t, wall)
                self.result_gaps.see("results", head.seq)
                self.merged += 1
            elif len(order) > self.max_frames:
                self.overflow += 1
                self.counters.add("dropped", "overflow")
            elif (self._answered_by_all(head, order[1:], pairs) if pairs else self._dead(head, order[1:])):
                if head.shed:
                    self.shed += 1
                    self.counters.add("dropped", "shed")
                else:
                    self.incomplete += 1
                    self.counters.add("dropped", "shards")
            else:
                return
            del self.frames[head.key]
            self.closed[head.key] = None
            while len(self.closed) > CLOSED_KEPT:
                self.closed.popitem(last=False)

    def status_extra(self) -> dict:
        return {"merged": self.merged, "incomplete": self.incomplete, "shed": self.shed, "overflow": self.overflow,
                "duplicates": self.duplicates, "late": self.late, "waiting": len(self.frames),
                "answering": ["/".join(p) for p in self.stages.pairs()],
                "lidar_seq_gaps": dict(self.lidar_gaps.missing),
                "results_seq_gaps": self.result_gaps.missing.get("results", 0)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--max-frames", type=int, default=64,
                   help="frames allowed to wait for their shards' answers (oldest dropped beyond)")


def main(args) -> int:
    return MergerService(bus_config_from_args(args), max_frames=args.max_frames).run()
