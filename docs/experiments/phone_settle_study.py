"""The phone's time to its first fused-usable estimate, offline (docs/experiments/phone-settle-2026-12-21c.md).

The Chromium phone test's camera without the browser and the load: the scene ``mixed5`` (seed 0, 30 s), its static
camera ``cam0`` at the page's 640 x 360 px and 10 fps (every 3rd frame of 30), K given, at most 5 people a frame (false
positives dropped first), through one :class:`~freecap_core.matching.CameraMatcher`. Each camera frame reaches the
matcher ``lag`` s after the LiDAR frame of the same instant (the LiDAR's frames up to ``t + lag`` are added before
it); the camera joins at ``join`` s (LiDAR clock); its clock is ``true_offset`` s behind the LiDAR's (``t_cam =
t_lidar - true_offset``). 24 cases: lag 0.1 / 0.3 / 0.6 / 1.0 s x join 0 / 7 / 15 s x true offset 0 / 0.15 s.
``--fps 30``: every frame of cam0 (the same camera at 30 fps) for the camera-seconds comparison.

Per case: the keypoint frame (1 = the camera's first) and the camera seconds after the first frame of the first
usable estimate (``ok`` / ``tracking``) and of the first fusable one (:func:`freecap_core.fusion.fusable`: usable and
its clock offset not provisional), the provisional usable estimates before it, the statuses before the first usable
one, and the clock offset in use then. Deterministic (counted work, never the clock).

    python docs/experiments/phone_settle_study.py [--fps 10] [--json] [--per-frame]   (from the repository root)
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # this checkout's freecap_core, not the installed one

import numpy as np

from freecap_core.frames import CameraKeypoints, LidarPersons
from freecap_core.fusion import USABLE_STATUSES, clock_provisional, fusable
from freecap_core.matching import CameraMatcher, MatchingConfig

SCENE, SEED, SECONDS, CAMERA = "mixed5", 0, 30.0, "cam0"
W, H = 640, 360
MAX_PEOPLE = 5
LAGS = (0.1, 0.3, 0.6, 1.0)
JOINS = (0.0, 7.0, 15.0)
OFFSETS = (0.0, 0.15)
MAX_FRAMES = 60  # frames watched after joining


def scene_frames(fps: float, seed: int = SEED):
    """(LiDAR frames, [(true LiDAR time s, keypoints (D, 17, 2) px, scores (D, 17), true person of each detection
    (D,))], K (3, 3)) of cam0 at ``fps`` (also docs/experiments/acquire_fast_study.py's)."""
    from freecap_core.synthetic import build_scene

    scene = build_scene(SCENE, seed=seed, seconds=SECONDS)
    truth = scene.ground_truth.cameras[CAMERA]
    s = W / truth.width
    lidar, cams = [], []
    for f in scene.iter_frames(points=False):
        if isinstance(f, LidarPersons):
            lidar.append(f)
        elif isinstance(f, CameraKeypoints) and f.camera_id == CAMERA:
            cams.append(f)
    stride = max(1, int(round(30.0 / fps)))
    out = []
    for k, fr in enumerate(cams):
        if k % stride:
            continue
        pid = truth.detection_persons(k)
        keep = np.argsort(pid < 0, kind="stable")[:MAX_PEOPLE]
        keep = keep[np.isfinite(fr.keypoints[keep]).all(axis=2).sum(axis=1) >= 2]
        out.append((float(truth.t_lidar[k]), (fr.keypoints[keep] + 0.5) * s - 0.5, fr.scores[keep], pid[keep]))
    K0 = np.asarray(truth.K, float)  # the same pixel mapping as the keypoints': (x + 0.5) s - 0.5
    K = np.array([[K0[0, 0] * s, 0.0, (K0[0, 2] + 0.5) * s - 0.5],
                  [0.0, K0[1, 1] * s, (K0[1, 2] + 0.5) * s - 0.5], [0.0, 0.0, 1.0]])
    return lidar, out, K


def run_case(lidar, cams, K, lag, join: float, true_offset: float, config: MatchingConfig | None = None,
             fps: float = 10.0, max_frames: int = MAX_FRAMES) -> dict:
    """One case; ``lag`` s, or a function of the frame's LiDAR time -> lag s (a path that speeds up)."""
    m = CameraMatcher(CAMERA, config or MatchingConfig())
    li = 0
    seq = 0
    first_usable = first_fusable = None
    provisional = 0
    before = Counter()
    offset_at_usable = None
    for t_l, kp, sc, _ in cams:
        if t_l < join:
            continue
        lag_now = lag(t_l) if callable(lag) else lag
        while li < len(lidar) and lidar[li].t <= t_l + lag_now:
            m.add_lidar(lidar[li])
            li += 1
        fr = CameraKeypoints(CAMERA, t_l - true_offset, seq, (W, H), kp, sc, K=K)
        seq += 1
        est = m.process(fr)
        usable = est.has_pose and est.status in USABLE_STATUSES
        if usable and first_usable is None:
            first_usable = seq
            offset_at_usable = est.clock_offset_s
        if first_usable is None:
            before[est.status] += 1
        if usable and first_fusable is None:
            if fusable(est):
                first_fusable = seq
            elif clock_provisional(est):
                provisional += 1
        if (first_fusable is not None and seq >= first_fusable) or seq >= max_frames:
            break
    dt = 1.0 / fps
    return {"lag": "f(t)" if callable(lag) else lag, "join": join, "true_offset": true_offset,
            "first_usable_frame": first_usable, "first_fusable_frame": first_fusable,
            "first_usable_s": None if first_usable is None else round((first_usable - 1) * dt, 2),
            "first_fusable_s": None if first_fusable is None else round((first_fusable - 1) * dt, 2),
            "provisional": provisional, "before": dict(before),
            "offset_at_usable": None if offset_at_usable is None else round(offset_at_usable, 3),
            "final_offset": round(m.clock_offset_s, 4), "status": m.state.status}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fps", type=float, default=10.0)
    p.add_argument("--json", action="store_true")
    p.add_argument("--lag-drop", action="store_true",
                   help="one case: the path 1.0 s late until 10 s, 0.3 s after (does clock_out_of_range re-open?)")
    args = p.parse_args(argv)
    lidar, cams, K = scene_frames(args.fps)
    if args.lag_drop:
        r = run_case(lidar, cams, K, lambda t: 1.0 if t < 10.0 else 0.3, 0.0, 0.0, fps=args.fps, max_frames=250)
        print(json.dumps(r))
        return
    rows = [run_case(lidar, cams, K, lag, join, off, fps=args.fps) for lag in LAGS for join in JOINS for off in OFFSETS]
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"{'lag':>4s} {'join':>5s} {'off':>5s} {'usable f/s':>11s} {'fusable f/s':>12s} {'prov':>4s} "
          f"{'off@use':>7s} {'final':>7s}  before")
    for r in rows:
        u = f"{r['first_usable_frame']}/{r['first_usable_s']}"
        fz = f"{r['first_fusable_frame']}/{r['first_fusable_s']}"
        print(f"{r['lag']:4.1f} {r['join']:5.1f} {r['true_offset']:5.2f} {u:>11s} {fz:>12s} {r['provisional']:4d} "
              f"{str(r['offset_at_usable']):>7s} {r['final_offset']:7.4f}  {r['before']} {r['status']}")
    fus = [r["first_fusable_s"] for r in rows if r["lag"] < 1.0 and r["first_fusable_s"] is not None]
    n_never = sum(r["first_fusable_s"] is None for r in rows)
    if fus:
        print(f"lag 0.1-0.6 s: first fusable {min(fus):.1f}-{max(fus):.1f} s (median {np.median(fus):.2f}); "
              f"never fusable within {MAX_FRAMES} frames: {n_never} of {len(rows)}")


if __name__ == "__main__":
    main()
