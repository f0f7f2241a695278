"""Replay the ``Fuser.process`` calls pickled by ``phone_unused_instrument.diff`` (env ``FREECAP_DEBUG_GATE=FILE``
writes ``FILE.pkl``) through a fresh ``Fuser``: per call with a phone view (or slower than 50 ms), the LiDAR seq, the
call's wall ms, the phones given and those the fused persons name (docs/experiments/phone-unused-2026-12-21f.md).

    python docs/experiments/phone_unused_replay.py FILE.pkl
"""

from __future__ import annotations

import os
import pickle
import sys
import time

os.environ.pop("FREECAP_DEBUG_GATE", None)  # the replay itself writes nothing

from freecap_core.fusion import Fuser, FusionConfig  # noqa: E402


def main(path: str) -> None:
    items = []
    with open(path, "rb") as f:
        while True:
            try:
                items.append(pickle.load(f))
            except EOFError:
                break
    fuser = Fuser(FusionConfig())
    for lidar, views in items:
        t0 = time.perf_counter()
        out = fuser.process(lidar, views)
        ms = 1e3 * (time.perf_counter() - t0)
        given = sorted({v.estimate.camera_id for v in views if v.estimate.camera_id.startswith("phone")})
        used = sorted({c for s in out.sensors for c in s if c.startswith("phone")})
        if given or ms > 50:
            print(lidar.seq, f"{ms:.0f}ms", "phones given", given, "used", used)


if __name__ == "__main__":
    main(sys.argv[1])
