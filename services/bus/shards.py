"""Sharding the fuser and the solver by person: which shard owns which LiDAR track.

A stage (``fuser`` or ``solver``) runs as ``--shard i/n`` processes. Each declares the liveliness token
``alive/shard/<stage>-<i>/<instance>`` and watches the others' (:meth:`ShardSet.on_alive`). A track id
belongs to the live shard with the highest rendezvous weight ``blake2b("<i>/<track id>")``
(highest random weight hashing): every process computes the same owner from the same live set, and a
shard joining or leaving moves only the tracks it gains or held (about ``1/n`` of them) — the others keep
their owner and their temporal state. Until a process has seen the others it owns more than its share:
a person may then be fused twice for a frame (the merger keeps one, :mod:`services.stages.merger`),
never by no one.

**Answers.** Every shard answers every LiDAR frame it takes: a fuser shard publishes its persons of the
frame (none when it owns none, or when it shed the frame: :class:`freecap_core.shedding.FrameThinner`), a
solver shard answers each fused part it takes the same way. The answer travels in the frame's own wire map,
as the extra field ``shard_answer`` = ``{"fuser": ident, "solver": ident | None, "shed": bool}`` (a
minor-version field: decoders that do not know it ignore it). The merger counts answers per (fuser, solver)
pair: a frame is finished once every live pair has answered it (or a later frame: answers of one pair come
in LiDAR order), complete or not, so it never waits on a clock.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import threading

import msgpack
import numpy as np

from freecap_core.frames import LidarPersons

from . import keys, schema
from .session import parse_alive

#: Liveliness kind of shard tokens (``alive/shard/<stage>-<i>/<instance>``).
SHARD_KIND = "shard"
#: The wire map's field carrying a shard's answer (see the module docstring).
ANSWER_FIELD = "shard_answer"


@dataclasses.dataclass(frozen=True)
class ShardAnswer:
    """Who answered a LiDAR frame: the fuser ident (``fuser`` unsharded, ``fuser-<i>``), the solver ident
    (None for a fused part, not solved yet) and whether the frame was shed (its persons are then absent)."""

    fuser: str
    solver: str | None = None
    shed: bool = False

    @property
    def pair(self) -> tuple[str, str | None]:
        return self.fuser, self.solver


def encode_answer(frame, answer: ShardAnswer) -> bytes:
    """A core frame's wire bytes with ``answer`` in its :data:`ANSWER_FIELD`."""
    d = schema.frame_to_dict(frame)
    d[ANSWER_FIELD] = {"fuser": answer.fuser, "solver": answer.solver, "shed": bool(answer.shed)}
    return msgpack.packb(d, use_bin_type=True)


def decode_answer(payload: bytes):
    """Wire bytes -> ``(frame, ShardAnswer | None)``: None when the frame carries no answer (an unsharded
    stage's frame). Raises :class:`services.bus.schema.WireError` for a bad frame or a malformed answer."""
    d = schema.unpack(payload)
    frame = schema.dict_to_frame(d)
    a = d.get(ANSWER_FIELD)
    if a is None:
        return frame, None
    if (not isinstance(a, dict) or not isinstance(a.get("fuser"), str)
            or not isinstance(a.get("solver"), (str, type(None))) or not isinstance(a.get("shed", False), bool)):
        raise schema.WireError(f"{ANSWER_FIELD}: expected {{fuser: str, solver: str | None, shed: bool}}, got {a!r}")
    return frame, ShardAnswer(a["fuser"], a.get("solver"), bool(a.get("shed", False)))


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)`` with ``0 <= i < n``."""
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: write it as i/n, e.g. 0/2") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"--shard {text!r}: need 0 <= i < n")
    return i, n


def rendezvous_weight(shard: int, track_id: int) -> int:
    """Stable 64-bit weight of ``(shard index, track id)``, the same in every process and run."""
    return int.from_bytes(hashlib.blake2b(f"{shard}/{int(track_id)}".encode(), digest_size=8).digest(), "big")


def owner_of(track_id: int, shards) -> int:
    """The shard index (of the non-empty iterable ``shards``) owning ``track_id``."""
    return max(shards, key=lambda s: (rendezvous_weight(s, track_id), s))


def lidar_subset(fr: LidarPersons, mask) -> LidarPersons:
    """The persons ``mask`` (P,) bool of a LiDAR frame (same sensor, time and seq): a shard's part of it."""
    def pick(a):
        return None if a is None else a[mask]

    return LidarPersons(fr.sensor_id, fr.t, fr.seq, fr.track_ids[mask], fr.joints[mask], fr.confidence[mask],
                        pick(fr.centroids), pick(fr.body_pose), pick(fr.body_pose_sigma_rad), pick(fr.facing_llr))


class ShardSet:
    """The live shards of one stage, seen by liveliness, and the tracks this shard owns."""

    def __init__(self, stage: str, index: int, count: int):
        self.stage, self.index, self.count = stage, index, count
        self._alive: dict[int, set[str]] = {}
        self._lock = threading.Lock()

    @property
    def ident(self) -> str:
        return f"{self.stage}-{self.index}"

    def token_key(self, site: str, instance: str) -> str:
        return keys.alive(site, SHARD_KIND, self.ident, instance)

    @staticmethod
    def watch_key(site: str) -> str:
        return keys.alive(site, SHARD_KIND, "*", "*")

    def on_alive(self, key: str, alive: bool) -> None:  # zenoh thread
        p = parse_alive(key)
        if p is None or p[0] != SHARD_KIND:
            return
        stage, _, idx = p[1].rpartition("-")
        if stage != self.stage or not idx.isdigit():
            return
        with self._lock:
            insts = self._alive.setdefault(int(idx), set())
            (insts.add if alive else insts.discard)(p[2])

    def members(self) -> tuple[int, ...]:
        """Indices of the live shards, this one always included (sorted)."""
        with self._lock:
            live = {i for i, insts in self._alive.items() if insts}
        return tuple(sorted(live | {self.index}))

    def mine(self, track_ids) -> np.ndarray:
        """(P,) bool: which of ``track_ids`` this shard owns among the live shards."""
        members = self.members()
        if members == (self.index,):
            return np.ones(len(track_ids), bool)
        return np.array([owner_of(int(t), members) == self.index for t in track_ids], bool)

    def status(self) -> dict:
        return {"shard": [self.index, self.count], "live_shards": list(self.members())}


class StageLiveness:
    """Which fuser and solver idents are alive, for the merger: ``fuser-<i>``/``solver-<i>`` from shard tokens,
    ``fuser``/``solver`` (an unsharded stage) from the service tokens (a sharded process has both: its shard
    token names it)."""

    def __init__(self, stages=("fuser", "solver")):
        self.stages = tuple(stages)
        self._alive: dict[str, set[str]] = {}
        self._lock = threading.Lock()

    def on_alive(self, key: str, alive: bool) -> None:  # zenoh thread
        p = parse_alive(key)
        if p is None:
            return
        kind, ident, inst = p
        if kind == SHARD_KIND:
            if ident.rpartition("-")[0] not in self.stages:
                return
        elif kind != "service" or ident not in self.stages:
            return
        with self._lock:
            insts = self._alive.setdefault(ident, set())
            (insts.add if alive else insts.discard)(inst)

    def idents(self, stage: str) -> list[str]:
        """The live idents of ``stage``: its shards (``fuser-0``, ...) when it has any, else its unsharded
        process (``fuser``) when one is alive, else none."""
        with self._lock:
            live = sorted(i for i, insts in self._alive.items() if insts)
        shards = [i for i in live if i.rpartition("-")[0] == stage]
        return shards or [i for i in live if i == stage]

    def pairs(self) -> list[tuple[str, str]]:
        """Every live (fuser, solver) pair: each answers every LiDAR frame."""
        return [(f, s) for f in self.idents(self.stages[0]) for s in self.idents(self.stages[1])]
