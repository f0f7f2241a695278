"""The camera-facing memory's double-counted prior (docs/experiments/facing-prior-2026-12-22.md, "The memory fix"):
every undecided person-frame that meets a memory with its estimate against the remembered front, under the old
rule (memory from the posterior |LLR + prior|) and the fix's (the views only), each on its own state: the prior,
the frame's views' LLR, the memory after the frame's update (None: forgotten), whether the prior test passes.

    git show 4711395:freecap_core/camera_facing.py > /tmp/camera_facing_old.py
    PYTHONPATH=. python docs/experiments/facing_memory_check.py /tmp/camera_facing_old.py

Reads the rows recorded by ``facing_prior_study.py record`` (/tmp/facing/rec_*.pkl). Run from the repository root.
"""
import importlib.util
import sys

import numpy as np

from freecap_core.camera_facing import CameraFacing as New  # noqa: E402
from freecap_core.lidar_pose import body_facing_xy  # noqa: E402

spec = importlib.util.spec_from_file_location("freecap_core._cf_main", sys.argv[1])
m = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = m
spec.loader.exec_module(m)
sys.path.insert(0, "docs/experiments")
import facing_prior_study as fps  # noqa: E402


def consults(cls, attr, sweeps):
    cf = cls()
    out = {}
    for persons, views, _ in sweeps:
        before = {k: v.heading.copy() for k, v in cf._tracks.items()}
        cf.process(persons, views)
        fwd = body_facing_xy(np.nan_to_num(persons.joints))
        for i, d in enumerate(cf.last_decisions):
            if d.verdict != "undecided" or d.track_id not in before:
                continue
            if float(fwd[i] @ before[d.track_id]) >= cf.config.memory_flip_below:
                continue
            mem = cf._tracks.get(d.track_id)
            mv = None if mem is None else getattr(mem, attr)
            out[(float(persons.t), d.track_id)] = (d.prior_llr, d.llr, mv, mv is not None and d.prior_llr < mv)
    return out

tot = diff = 0
mems, pri = [], []
for row in fps.PRESET_ROWS + fps.HELDOUT_ROWS:
    sw = fps._load(row)
    o, n = consults(m.CameraFacing, "log_odds", sw), consults(New, "views_log_odds", sw)
    tot += len(n)
    for k in sorted(set(o) | set(n)):
        a, b = o.get(k), n.get(k)
        if b:
            pri.append(abs(b[0]))
            if b[2] is not None:
                mems.append(b[2])
        if a is None or b is None or a[3] != b[3]:
            diff += 1
            print(row, k, "main", a, "fix", b)
print("consults", tot, "prior |max|", max(pri), "mem min", min(mems), "mem <= 5:", sum(x <= 5 for x in mems), "of", len(mems),
      "prior test differs", diff)
