"""``bench accuracy`` restricted to its calibration-free rows (``freecap_*``), for a fusion change that cannot move
the others (no camera, or the oracle's, whose estimates carry no pose covariance): the same plan, scenes, seeds and
scoring as ``services/offline/bench/accuracy.py``. Usage: python docs/experiments/fusion_gap_rows.py [bench args]."""

import os
import sys

sys.path.insert(0, ".")
#: FREECAP_ROWS=freecap_4cam,freecap_all_cams: only those methods (default: every freecap_* method)
ROWS = [m for m in os.environ.get("FREECAP_ROWS", "").split(",") if m]


def _keep(p):
    return p[0] in ROWS if ROWS else p[0].startswith("freecap")

from services.offline.bench import accuracy as A  # noqa: E402

_plan, _vplan = A._plan, A._validation_plan
A._plan = lambda *a, **k: [p for p in _plan(*a, **k) if _keep(p)]
A._validation_plan = lambda *a, **k: [p for p in _vplan(*a, **k) if _keep(p)]

if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers()
    A.register(sub)
    args = ap.parse_args(["accuracy"] + sys.argv[1:])
    sys.exit(args.func(args))
