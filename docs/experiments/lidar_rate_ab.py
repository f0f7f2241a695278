"""Two trees' LiDAR stages in one process: outputs compared, whole-stage CPU time alternated sweep by sweep.

    python docs/experiments/lidar_rate_ab.py --base /path/to/main/checkout --new . --rounds 9 mixed5:32 heldout_near:32

Each tree's ``freecap_core`` is imported side by side (as ``fc_base`` and ``fc_new``, through symlinks in a temporary
folder; the package's imports are relative). The sweeps of each ``scene:beams`` row are the benchmark's (``freecap
bench lidar``'s scene, seed 0, 6 s, cast by the ``freecap_core`` and ``services`` that ``import`` finds: the
installed ones; the casting is not timed).
Per round both stages start fresh and see every sweep, alternating which runs first; each part (segmentation +
tracking, model, facing) is timed by ``time.process_time_ns``. Prints per row whether every field of ``PeopleFrame`` and
``LidarPersons`` is the same array in both trees (first round), the whole stage's people per CPU-second (median and
best round), the per-round ratio new / base, and the fastest round's parts in us a sweep. Under other load the
ratio of one round is far steadier than two separate runs (docs/experiments/lidar-rate-2026-12-22.md).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--base", required=True, help="a checkout whose freecap_core is the reference")
    ap.add_argument("--new", required=True, help="a checkout whose freecap_core is compared")
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("rows", nargs="+", help="scene:beams, e.g. mixed5:32")
    args = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="lidar_rate_ab_")
    for name, root in (("fc_base", args.base), ("fc_new", args.new)):
        os.symlink(os.path.join(os.path.abspath(root), "freecap_core"), os.path.join(tmp, name))
    sys.path.insert(0, tmp)
    import fc_base.lidar_pose as B
    import fc_new.lidar_pose as N

    from freecap_core.synthetic import build_scene
    from services.offline.bench.lidar import scene_config

    eb, en = B.LidarPoseEstimator(), N.LidarPoseEstimator()
    clock = time.process_time_ns

    def step(stage, sweep):
        t0 = clock()
        frame = stage.people.process(sweep)
        t1 = clock()
        persons = stage.estimator.persons(frame)
        t2 = clock()
        persons = stage.resolve_facing(frame, persons)
        return frame, persons, np.array([t1 - t0, t2 - t1, clock() - t2], float)

    def same(a, b) -> bool:
        for k in a.__dataclass_fields__:
            x, y = getattr(a, k), getattr(b, k)
            if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
                if not (x is None and y is None) and not np.array_equal(x, y, equal_nan=True):
                    return False
            elif x != y:
                return False
        return True

    for row in args.rows:
        scene_name, beams = row.split(":")
        cfg = replace(scene_config(scene_name, 6.0), lidar_beams=int(beams))
        scene = build_scene(cfg, seed=0, seconds=6.0)
        raw = [scene.lidar_sweep(k)[0] for k in range(len(scene.ground_truth.lidar_t))]
        sw_b = [B.LidarSweep(s.sensor_id, s.t, s.seq, s.points) for s in raw]
        sw_n = [N.LidarSweep(s.sensor_id, s.t, s.seq, s.points) for s in raw]
        rates = {"base": [], "new": []}
        parts = {"base": [], "new": []}
        identical = True
        for r in range(args.rounds):
            sb, sn = B.LidarPersonsStage(eb), N.LidarPersonsStage(en)
            tb, tn, people = np.zeros(3), np.zeros(3), 0
            for k in range(len(raw)):
                if (k + r) % 2 == 0:
                    fb, pb, xb = step(sb, sw_b[k])
                    fn, pn, xn = step(sn, sw_n[k])
                else:
                    fn, pn, xn = step(sn, sw_n[k])
                    fb, pb, xb = step(sb, sw_b[k])
                tb, tn, people = tb + xb, tn + xn, people + fb.num_persons
                if r == 0:
                    identical &= (same(fb, fn) and same(pb, pn)
                                  and np.array_equal(sb.facing_evidence_s, sn.facing_evidence_s)
                                  and np.array_equal(sb.facing_decided, sn.facing_decided))
            rates["base"].append(people / (tb.sum() / 1e9))
            rates["new"].append(people / (tn.sum() / 1e9))
            parts["base"].append(tb / 1e3 / len(raw))
            parts["new"].append(tn / 1e3 / len(raw))
        ratio = [n_ / b_ for n_, b_ in zip(rates["new"], rates["base"])]
        fb_, fn_ = np.min(parts["base"], axis=0), np.min(parts["new"], axis=0)
        print(f"{row:16s} identical={identical} whole stage people/CPU-s base {statistics.median(rates['base']):.0f} "
              f"(best {max(rates['base']):.0f}) new {statistics.median(rates['new']):.0f} (best {max(rates['new']):.0f}) "
              f"ratio {statistics.median(ratio):.3f} ({min(ratio):.3f}-{max(ratio):.3f}); us/sweep seg/model/facing "
              f"base {fb_[0]:.0f}/{fb_[1]:.0f}/{fb_[2]:.0f} new {fn_[0]:.0f}/{fn_[1]:.0f}/{fn_[2]:.0f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
