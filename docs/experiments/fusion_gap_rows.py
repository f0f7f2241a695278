"""``bench accuracy`` restricted to its calibration-free rows (``freecap_*``), for a fusion change that cannot move
the others (no camera, or the oracle's, whose estimates carry no pose covariance): the same plan, scenes, seeds and
scoring as ``services/offline/bench/accuracy.py``. Usage: python docs/experiments/fusion_gap_rows.py [bench args]."""

import sys

sys.path.insert(0, ".")

from services.offline.bench import accuracy as A  # noqa: E402

_plan, _vplan = A._plan, A._validation_plan
A._plan = lambda *a, **k: [p for p in _plan(*a, **k) if p[0].startswith("freecap")]
A._validation_plan = lambda *a, **k: [p for p in _vplan(*a, **k) if p[0].startswith("freecap")]

if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers()
    A.register(sub)
    args = ap.parse_args(["accuracy"] + sys.argv[1:])
    sys.exit(args.func(args))
