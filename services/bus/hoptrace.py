"""Per-hop wall-clock marks of a frame through the live system, for ``freecap bench live --hops``.

Off unless the environment variable :data:`HOP_TRACE_ENV` names a directory (the benchmark sets it for
the processes it starts); then each service keeps, in memory, one mark per hop of every frame it handles —
``(event, source, seq, t, wall)``: the hop's name (``recv``, ``start``, ``publish``, ...), the frame's source
(``lidar0``, ``cam2``), its ``seq``, its LiDAR time ``t`` (s; a camera frame's: its capture time on the
LiDAR clock as its publisher or matcher knows it) and the wall time of the hop (s, ``time.time()``; the matcher's
``cpu`` mark is its ``start`` plus the match's thread CPU, so that ``cpu - start`` is CPU s where ``publish - start``
is wall s) —
and writes them as one JSON file ``<service>-<instance>.json`` when it stops. At most
:data:`MAX_MARKS` marks are kept (later ones are counted, not stored). Marks never change what a
service computes or publishes: they only read the clock.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

#: Environment variable naming the directory that receives the marks (unset or empty: no marks).
HOP_TRACE_ENV = "FREECAP_HOP_TRACE"
#: Marks kept per process (about 20 minutes of a 10-person, 8-camera system).
MAX_MARKS = 400_000


class HopTrace:
    """The marks of one process (see the module docstring)."""

    def __init__(self, directory: str | os.PathLike, service: str, instance: str, *, max_marks: int = MAX_MARKS):
        self.path = Path(directory) / f"{service}-{instance}.json"
        self.service, self.instance = service, instance
        self.max_marks = int(max_marks)
        self.marks: list[tuple[str, str, int, float, float]] = []
        self.overflow = 0

    def mark(self, event: str, source: str, seq: int, t: float, wall: float | None = None) -> None:
        """One hop of frame (``source``, ``seq``, LiDAR time ``t``) at wall time ``wall`` (default: now)."""
        if len(self.marks) >= self.max_marks:
            self.overflow += 1
            return
        self.marks.append((event, source, int(seq), float(t), time.time() if wall is None else float(wall)))

    def dump(self) -> Path:
        """Write the marks (atomically: a temporary file renamed); returns the path."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        with open(tmp, "w") as f:
            json.dump({"service": self.service, "instance": self.instance, "pid": os.getpid(),
                       "overflow": self.overflow, "marks": self.marks}, f)
        os.replace(tmp, self.path)
        return self.path


def hop_trace_from_env(service: str, instance: str) -> HopTrace | None:
    """A :class:`HopTrace` when :data:`HOP_TRACE_ENV` names a directory, else None (the default)."""
    directory = os.environ.get(HOP_TRACE_ENV)
    return HopTrace(directory, service, instance) if directory else None


def load_marks(directory: str | os.PathLike) -> dict[str, list[tuple[str, str, int, float, float]]]:
    """Every process's marks in ``directory``, by service name (shards of a stage concatenated)."""
    out: dict[str, list] = {}
    for p in sorted(Path(directory).glob("*.json")):
        d = json.loads(p.read_text())
        out.setdefault(d["service"], []).extend(tuple(m) for m in d["marks"])
    return out
