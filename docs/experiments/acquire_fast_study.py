"""Camera frames from a joining camera's first keypoint frame to its first ``ok`` and first fusable estimate, and why
(docs/experiments/acquire-fast-2026-12-21f.md).

The Chromium phone test's camera without the browser: scene ``mixed5`` (seed 0, 30 s), static ``cam0`` at 640 x 360
px, at most 5 people a frame, at a LOW rate (every n-th frame of its 30 fps), alongside the scene's 10 Hz LiDAR; each
camera frame reaches one :class:`~freecap_core.matching.CameraMatcher` ``lag`` s after the LiDAR frame of its instant;
the camera's clock is ``offset`` s behind the LiDAR's. K given and without K. Per frame the matcher's state says what
holds it: ``search`` (searched frames with evidence / pending sliced OptMatch / held commit / focal search),
``amb:<why>`` (ok turned ambiguous: ``rival``/``flip`` (ambiguity check), ``cov`` (pose covariance), ``focal``
(focal sigma), ``few``), ``prov`` (ok but its clock offset provisional), ``ok``. Deterministic (counted work).

    python docs/experiments/acquire_fast_study.py [--fps 3 5 6 10] [--seeds 0 1 2] [--k none] [--per-frame] [--json]   (repository root)
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # this checkout's freecap_core

import numpy as np

# the same scene, camera and image size as the phone-settle study (this script's folder is on sys.path)
from phone_settle_study import CAMERA, SEED, H, W, scene_frames

from freecap_core.frames import CameraKeypoints
from freecap_core.fusion import USABLE_STATUSES, clock_provisional, fusable
from freecap_core.matching import CameraMatcher, MatchingConfig
from freecap_core.matching.ambiguity import pose_widely_uncertain

JOINS = (0.0, 7.0, 15.0)
LAG_S = 0.3
OFFSET_S = 0.15
MAX_FRAMES = 60


def why(m: CameraMatcher, est, frame) -> str:
    """What the estimate's state is held by (see the module docstring)."""
    if est.status == "searching":
        a = m.acquisition
        if m._focal_search is not None:
            return "search:focal"
        if m._held is not None:
            return "search:held"
        if a.pending is not None:
            return f"search:pending{a.search_frames}"
        return f"search:{a.search_frames}"
    if est.status == "ambiguous":
        amb = m.ambiguity
        rs = []
        if amb.flips.undecided:
            rs.append("flip")
        if any(age >= 3 or amb.young <= 3 for _, age in amb.rivals):
            rs.append("rival")
        if pose_widely_uncertain(m.tracker.filter.honest_cov()):
            rs.append("cov")
        if m.calibration.estimate_focal(frame) and not m.calibration.focal_rel_sigma() <= 0.05:
            rs.append("focal")
        if m._explains_few:
            rs.append("few")
        return "amb:" + "+".join(rs or ["?"])
    if est.status in USABLE_STATUSES and est.has_pose:
        return "prov" if clock_provisional(est) else "ok"
    return est.status


def run_case(lidar, cams, K, *, join, fps, k_given, lag=LAG_S, offset=OFFSET_S, config=None, max_frames=MAX_FRAMES):
    m = CameraMatcher(CAMERA, config or MatchingConfig())
    li, seq = 0, 0
    first_ok = first_fus = None
    focal_err_ok = None
    trace, wrong, right = [], 0, 0
    for t_l, kp, sc, pid in cams:
        if t_l < join:
            continue
        while li < len(lidar) and lidar[li].t <= t_l + lag:
            m.add_lidar(lidar[li])
            li += 1
        fr = CameraKeypoints(CAMERA, t_l - offset, seq, (W, H), kp, sc, K=K if k_given else None)
        seq += 1
        est = m.process(fr)
        w = why(m, est, fr)
        trace.append(w)
        if est.has_pose and est.status in USABLE_STATUSES and first_ok is None:
            first_ok = seq
            if not k_given and m.calibration.f_est is not None:
                focal_err_ok = round(100.0 * (m.calibration.f_est / K[0, 0] - 1.0), 2)
        if fusable(est):
            first_fus = first_fus or seq
            for lid, d in np.asarray(est.matches):
                right += int(pid[d] == lid)
                wrong += int(pid[d] != lid)
        if (first_fus is not None and seq >= first_fus + 10) or seq >= max_frames:
            break
    before = Counter(w.split(":")[0] if not w.startswith("amb") else w for w in trace[:(first_fus or len(trace)) - 1])
    return {"fps": fps, "k_given": k_given, "join": join, "first_ok_frame": first_ok, "first_fusable_frame": first_fus,
            "first_fusable_s": None if first_fus is None else round((first_fus - 1) / fps, 2),
            "first_ok_s": None if first_ok is None else round((first_ok - 1) / fps, 2), "focal_err_pct_at_ok": focal_err_ok,
            "before_fusable": dict(before), "wrong_matches_10_after": wrong, "right_matches_10_after": right,
            "trace": trace}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fps", type=float, nargs="+", default=[3.0, 5.0, 6.0, 10.0])
    p.add_argument("--per-frame", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--seeds", type=int, nargs="+", default=[SEED], help="scene seeds (default: 0)")
    p.add_argument("--k", choices=("both", "given", "none"), default="both", help="K given, without K, or both")
    args = p.parse_args(argv)
    rows = []
    k_cases = {"both": (True, False), "given": (True,), "none": (False,)}[args.k]
    for seed in args.seeds:
        for fps in args.fps:
            lidar, cams, K = scene_frames(fps, seed)
            for k_given in k_cases:
                for join in JOINS:
                    rows.append({"seed": seed, **run_case(lidar, cams, K, join=join, fps=fps, k_given=k_given)})
    if args.json:
        print(json.dumps(rows if args.per_frame else [{k: v for k, v in r.items() if k != "trace"} for r in rows]))
        return
    print(f"{'seed':>4s} {'fps':>4s} {'K':>2s} {'join':>5s} {'ok':>4s} {'ok_s':>5s} {'f%':>6s} {'fus':>4s} {'fus_s':>6s} "
          f"{'wrong/right':>11s}  before fusable")
    for r in rows:
        print(f"{r['seed']:4d} {r['fps']:4.0f} {'K' if r['k_given'] else '-':>2s} {r['join']:5.1f} "
              f"{str(r['first_ok_frame']):>4s} {str(r['first_ok_s']):>5s} {str(r['focal_err_pct_at_ok']):>6s} "
              f"{str(r['first_fusable_frame']):>4s} {str(r['first_fusable_s']):>6s} "
              f"{r['wrong_matches_10_after']:>5d}/{r['right_matches_10_after']:<5d}  {r['before_fusable']}")
        if args.per_frame:
            print("      " + " ".join(r["trace"][:(r["first_fusable_frame"] or 30)]))
    fus = [r["first_fusable_frame"] for r in rows if r["first_fusable_frame"]]
    print(f"first fusable frame: median {np.median(fus) if fus else None}, max {max(fus) if fus else None}, "
          f"never {sum(r['first_fusable_frame'] is None for r in rows)} of {len(rows)}; wrong matches in the 10 "
          f"frames after: {sum(r['wrong_matches_10_after'] for r in rows)} of "
          f"{sum(r['wrong_matches_10_after'] + r['right_matches_10_after'] for r in rows)}")


if __name__ == "__main__":
    main()
