"""``bench accuracy`` (same plan, scenes, seeds, scoring) with FusionConfig overrides, camera rows only (a change to
the camera weights cannot move lidar_raw / lidar_only). Usage:
FREECAP_FUSION='{"camera_noise_memory": 0}' python docs/experiments/camera_noise_rows.py [bench args]
(FREECAP_ALL_ROWS=1: every row; FREECAP_VAL_SEEDS=2,3: those validation seeds' rows only)"""

import json
import os
import sys

sys.path.insert(0, ".")
from freecap_core import pipeline  # noqa: E402
from freecap_core.fusion import FusionConfig  # noqa: E402
from services.offline.bench import accuracy as A  # noqa: E402

OVERRIDES = json.loads(os.environ.get("FREECAP_FUSION", "{}"))
_PC = pipeline.PipelineConfig


def _config(*args, **kw):
    kw.setdefault("fusion", FusionConfig(**OVERRIDES))
    return _PC(*args, **kw)


pipeline.PipelineConfig = _config
_plan, _vplan = A._plan, A._validation_plan
keep = (lambda p: not p[0].startswith("lidar")) if not os.environ.get("FREECAP_ALL_ROWS") else (lambda p: True)
#: FREECAP_VAL_SEEDS=2,3: the validation rows of those wide validation seeds only (as /work/figs/s11/fresh_val.py)
VAL_SEEDS = [int(k) for k in os.environ.get("FREECAP_VAL_SEEDS", "").split(",") if k]
#: FREECAP_VAL_PARTS=base: those LiDAR skeletons (base, coco17, drop20) of the validation rows only
VAL_PARTS = [k for k in os.environ.get("FREECAP_VAL_PARTS", "base,coco17,drop20").split(",") if k]
A._plan = lambda *a, **k: [p for p in _plan(*a, **k) if keep(p)]
if VAL_SEEDS:
    A._validation_plan = lambda n: [p for p in _vplan(max(VAL_SEEDS) + 1)
                                    if keep(p) and int(p[1][len(A.WIDE_VALIDATION_PREFIX):]) in VAL_SEEDS
                                    and p[2].split(":")[0].replace("raw", "base") in VAL_PARTS]
else:
    A._validation_plan = lambda *a, **k: [p for p in _vplan(*a, **k) if keep(p)]

if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers()
    A.register(sub)
    args = ap.parse_args(["accuracy"] + sys.argv[1:])
    sys.exit(args.func(args))
