"""Sharding the fuser and the solver by person: which shard owns which LiDAR track.

A stage (``fuser`` or ``solver``) runs as ``--shard i/n`` processes. Each declares the liveliness token
``alive/shard/<stage>-<i>/<instance>`` and watches the others' (:meth:`ShardSet.on_alive`). A track id
belongs to the live shard with the highest rendezvous weight ``blake2b("<i>/<track id>")``
(highest random weight hashing): every process computes the same owner from the same live set, and a
shard joining or leaving moves only the tracks it gains or held (about ``1/n`` of them) — the others keep
their owner and their temporal state. Until a process has seen the others it owns more than its share:
a person may then be fused twice for a frame (the merger keeps one, :mod:`services.stages.merger`),
never by no one.
"""

from __future__ import annotations

import argparse
import hashlib
import threading

import numpy as np

from . import keys
from .session import parse_alive

#: Liveliness kind of shard tokens (``alive/shard/<stage>-<i>/<instance>``).
SHARD_KIND = "shard"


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
