"""``freecap run merger``: one complete ``PoseResults`` per LiDAR frame out of the shards' partial results.

When the fuser or the solver runs as several shards (``--shard i/n``, ``freecap up --fusers N --solvers M``),
each solver shard publishes the persons it solved on ``keys.smpl_shard_results``. The merger also
subscribes ``keys.lidar_persons``: a LiDAR frame names the persons its result must hold (its track ids).
Frames are released in LiDAR-time order on ``keys.smpl_results``, each once every one of its persons has
arrived (a person sent twice while the shards re-balance is kept once). The decisions count work, not
wall time: a frame whose missing persons were all solved in a later frame, or are absent from a later
complete frame, is dead (its shard died or dropped it) and is dropped and counted (``incomplete``). A frame
also ends after ``--timeout-ms`` (1000; wall time since its LiDAR frame arrived, whatever came later: a known
limit, since shards slower than that on a loaded machine lose almost every frame). At most ``--max-frames`` (64)
frames wait; beyond that the oldest is dropped and counted. A part of a frame already released or dropped is
counted (``late``) and ignored (before, it opened the frame again and was dropped a second time).
"""

from __future__ import annotations

import argparse
import collections
import time

from freecap_core.frames import LidarPersons, PoseResults

from ..bus import keys, schema
from ..bus.inbox import Item
from ..bus.service import Service
from ..bus.session import BusConfig, add_bus_arguments, bus_config_from_args

#: Released or dropped frames remembered, to recognise their late parts (about 100 s at 10 Hz).
CLOSED_KEPT = 1024


class _Frame:
    __slots__ = ("t", "seq", "expected", "persons", "shape_model", "since")

    def __init__(self, t: float, seq: int, now: float):
        self.t, self.seq, self.since = t, seq, now
        self.expected: list[int] | None = None  # the LiDAR frame's track ids, in its order
        self.persons: dict = {}  # person id -> PersonResult
        self.shape_model = "template"

    def missing(self) -> set[int] | None:
        return None if self.expected is None else set(self.expected) - set(self.persons)

    def complete(self) -> bool:
        return self.expected is not None and not self.missing()


class MergerService(Service):
    """See the module docstring."""

    name = "merger"

    def __init__(self, bus: BusConfig, *, timeout_s: float = 1.0, max_frames: int = 64):
        super().__init__(bus)
        self.timeout_s, self.max_frames = timeout_s, max_frames
        self.frames: dict[tuple[float, int], _Frame] = {}
        self.merged = 0
        self.incomplete = 0
        self.duplicates = 0
        self.late = 0
        #: (t, seq) of the frames released or dropped lately (a part of one arriving after is late)
        self.closed: collections.OrderedDict = collections.OrderedDict()

    def setup(self) -> None:
        self.lane("lidar", policy="fifo", maxlen=256, priority=1)
        self.lane("parts", policy="fifo", maxlen=1024, priority=0)
        self.subscribe(keys.lidar_persons(self.site), "lidar")
        self.subscribe(keys.smpl_shard_results(self.site), "parts")

    def _frame(self, t: float, seq: int) -> _Frame:
        fr = self.frames.get((t, seq))
        if fr is None:
            fr = self.frames[(t, seq)] = _Frame(t, seq, time.time())
        return fr

    def handle(self, item: Item) -> None:
        if item.lane == "lidar":
            lp = self.decode(item, LidarPersons)
            if lp is not None and (lp.t, lp.seq) not in self.closed:
                self._frame(lp.t, lp.seq).expected = [int(i) for i in lp.track_ids]
        else:
            res = self.decode(item, PoseResults)
            if res is not None and (res.t, res.seq) in self.closed:
                self.late += 1
                self.counters.add("dropped", "late parts")
            elif res is not None:
                fr = self._frame(res.t, res.seq)
                fr.shape_model = res.shape_model
                for p in res.persons:
                    if p.person_id in fr.persons:
                        self.duplicates += 1
                    else:
                        fr.persons[p.person_id] = p
        self.release()

    def tick(self) -> None:
        self.release()

    def _dead(self, head: _Frame, later: list[_Frame]) -> bool:
        """Has later work shown that ``head`` will never complete?"""
        missing = head.missing()
        done = [f for f in later if f.complete() and f.expected]
        if missing is None:
            return bool(done)
        return all(any(pid in f.persons for f in later) or any(pid not in f.expected for f in done)
                   for pid in missing) and bool(done or any(f.persons for f in later))

    def release(self) -> None:
        """Publish the complete frames at the head (LiDAR-time order), dropping the dead ones."""
        now = time.time()
        while self.frames:
            order = sorted(self.frames.values(), key=lambda f: (f.t, f.seq))
            head = order[0]
            if head.complete():
                persons = tuple(head.persons[i] for i in head.expected)
                payload = schema.encode(PoseResults(head.t, head.seq, persons, head.shape_model))
                wall = time.time()
                self.publish(keys.smpl_results(self.site), payload)
                self.latency.add(now - head.since)
                if self.hops is not None:
                    self.hops.mark("publish", "merged", head.seq, head.t, wall)
                self.merged += 1
            elif (len(order) > self.max_frames or now - head.since > self.timeout_s
                  or self._dead(head, order[1:])):
                self.incomplete += 1
                self.counters.add("dropped", "shards")
            else:
                return
            del self.frames[(head.t, head.seq)]
            self.closed[(head.t, head.seq)] = None
            while len(self.closed) > CLOSED_KEPT:
                self.closed.popitem(last=False)

    def status_extra(self) -> dict:
        return {"merged": self.merged, "incomplete": self.incomplete, "duplicates": self.duplicates,
                "late": self.late, "waiting": len(self.frames)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--timeout-ms", type=float, default=1000.0,
                   help="longest wait for a frame's persons when nothing later arrives (ms)")
    p.add_argument("--max-frames", type=int, default=64, help="frames allowed to wait (oldest dropped beyond)")


def main(args) -> int:
    return MergerService(bus_config_from_args(args), timeout_s=args.timeout_ms / 1e3,
                         max_frames=args.max_frames).run()
