"""``freecap bench matcher-cost``: the matcher's CPU per camera frame, and where it goes, on one synthetic scene.

The live matcher is the largest CPU user of the system (docs/latency.md); this measures its own work, without the
bus: the scene's LiDAR persons frames and camera keypoints frames are streamed in capture order through one
:class:`~freecap_core.matching.CameraMatcher` per camera, as ``freecap bench matching`` and the matcher service do
(``add_lidar`` for every LiDAR frame, ``estimate`` then ``finish`` per camera frame), with OpenCV on one thread.
Each call is timed with ``time.thread_time`` (CPU of this thread), so other load on the machine counts only by what
it does to caches and clock rates: say the load with the figures.

Reported (``--json``: ``{"rows": [...]}``, one row per run):

- ``frames``: camera frames; ``ms_per_frame``: CPU ms per camera frame over every frame (acquisition and refits
  included: ``1000 / ms_per_frame`` is about ``bench matching``'s ``fps_all_frames`` for this scene, which counts
  process CPU of every thread where this counts the calling thread's);
  ``ms_per_frame_steady``: over the frames after the first :data:`WARMUP_S` s of the scene;
  ``estimate_ms_per_frame`` / ``finish_ms_per_frame``: the estimate (what the live matcher publishes) and the
  deferred refit slice after it; ``max_call_ms``: the longest call (estimate + finish);
- ``digest``: a hash of every estimate's non-timing fields (status, matches, pose, K, offset, confidences): two
  builds whose digests agree gave the same output on the scene, bit for bit (the check that a speed change changed
  nothing);
- with ``--sections``: ``sections``, the inclusive CPU ms per camera frame of the matcher's main parts
  (:data:`SECTIONS`, each call timed; the timing adds a few percent, so compare sections with sections, not with
  ``ms_per_frame``).

``--repeat N`` runs the scene N times (fresh matchers each time) and reports every run: run it beside another build
in turn (A, B, A, B) to compare them under the same load. Default: ``ten_people_4cams`` (10 people, 4 moving
cameras, one without K), 8 s, seed 0 (train split: the preset's development seed); about 10 s of CPU per run.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time
from collections import defaultdict

import numpy as np

WARMUP_S = 1.0

#: (module, qualified name) of the parts timed by ``--sections``: the tracked frame and its pieces, the refits; a
#: function is wrapped under the name the module given imported it by (its calls from that module only)
SECTIONS = (
    ("freecap_core.matching.matcher", "CameraMatcher.estimate"),
    ("freecap_core.matching.matcher", "CameraMatcher.finish"),
    ("freecap_core.matching.matcher", "CameraMatcher._track"),
    ("freecap_core.matching.matcher", "CameraMatcher._estimate"),
    ("freecap_core.matching.tracking", "PoseTracker.refine"),
    ("freecap_core.matching.tracking", "PoseTracker.assign"),
    ("freecap_core.matching.tracking", "PoseTracker.mirror_swapped"),
    ("freecap_core.matching.image_scale", "ScaleCheck.veto"),
    ("freecap_core.matching.image_scale", "ScaleCheck.observe"),
    ("freecap_core.matching.ambiguity", "AmbiguityCheck.update"),
    ("freecap_core.matching.clock_offset_focal", "Calibration.advance"),
    ("freecap_core.matching.acquisition", "Acquisition.search"),
    ("freecap_core.tracking2d", "Tracker2D.update"),
    # OpenCV's LM (``pnp.refine_lm``) as each caller's module imported it: the refits' per-record fits, the flip
    # check's and searches' pair fits (optmatch.fit_pairs), the tracked frame's loose pass
    ("freecap_core.matching.clock_offset_focal", "refine_lm"),
    ("freecap_core.matching.optmatch", "refine_lm"),
    ("freecap_core.matching.tracking", "refine_lm"),
    # the refits' per-record fits batched (numpy LM over every record of a candidate, batch_lm)
    ("freecap_core.matching.clock_offset_focal", "refine_packed_lm"),
)


def _log(msg: str) -> None:
    print(f"[bench matcher-cost] {msg}", file=sys.stderr, flush=True)


def _digest_update(h, est) -> None:
    """Feed an estimate's non-timing fields to the hash ``h`` (exact bytes of its arrays)."""
    h.update(f"{est.camera_id}|{est.seq}|{est.status}|{est.inliers}|".encode())
    for a in (est.matches, est.match_confidence, est.cam_track_ids, est.R_cam_from_world, est.t_cam_from_world,
              est.K, est.pose_cov):
        h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    h.update(np.array([est.clock_offset_s, est.reproj_err_px, est.focal_sigma_px], float).tobytes())


class _Sections:
    """Wraps the :data:`SECTIONS` callables with thread-CPU timers while active (restored on exit)."""

    def __init__(self):
        self.ms = defaultdict(float)
        self.calls = defaultdict(int)
        self._saved = []

    def __enter__(self):
        import importlib

        for mod_name, qual in SECTIONS:
            label = qual if "." in qual else f"{mod_name.rsplit('.', 1)[-1]}.{qual}"
            owner = importlib.import_module(mod_name)
            parts = qual.split(".")
            for p in parts[:-1]:
                owner = getattr(owner, p)
            fn = getattr(owner, parts[-1])
            self._saved.append((owner, parts[-1], fn))
            setattr(owner, parts[-1], self._timed(label, fn))
        return self

    def _timed(self, name, fn):
        ms, calls = self.ms, self.calls

        def timed(*a, **k):
            t0 = time.thread_time()
            try:
                return fn(*a, **k)
            finally:
                ms[name] += 1e3 * (time.thread_time() - t0)
                calls[name] += 1

        return timed

    def __exit__(self, *exc):
        for owner, name, fn in reversed(self._saved):
            setattr(owner, name, fn)
        self._saved.clear()


def scene_frames(preset: str, seconds: float, seed: int) -> list:
    """The LiDAR persons and camera keypoints frames of a synthetic preset scene, in capture order."""
    from freecap_core.frames import CameraKeypoints, LidarPersons
    from freecap_core.synthetic import build_scene, preset_config

    scene = build_scene(preset_config(preset, seconds), seed=seed, seconds=seconds)
    return [f for f in scene.iter_frames() if isinstance(f, (LidarPersons, CameraKeypoints))]


def measure(frames: list, *, sections: bool = False, config=None) -> dict:
    """One run of ``frames`` through fresh matchers (module docstring) -> the row."""
    from freecap_core.frames import LidarPersons
    from freecap_core.matching import CameraMatcher, MatchingConfig

    cfg = config or MatchingConfig()
    matchers: dict = {}
    h = hashlib.sha1()
    t_first = next((f.t for f in frames if isinstance(f, LidarPersons)), 0.0)
    n = n_steady = 0
    tot = steady = est_tot = fin_tot = mx = 0.0
    sec = _Sections() if sections else contextlib.nullcontext()
    with sec:
        for f in frames:
            if isinstance(f, LidarPersons):
                for m in matchers.values():
                    m.add_lidar(f)
                continue
            m = matchers.get(f.camera_id)
            if m is None:
                m = matchers[f.camera_id] = CameraMatcher(f.camera_id, cfg)
            t0 = time.thread_time()
            est = m.estimate(f)
            t1 = time.thread_time()
            m.finish()
            t2 = time.thread_time()
            _digest_update(h, est)
            n += 1
            tot += t2 - t0
            est_tot += t1 - t0
            fin_tot += t2 - t1
            mx = max(mx, t2 - t0)
            if f.t >= t_first + WARMUP_S:
                n_steady += 1
                steady += t2 - t0
    row = {
        "frames": n,
        "ms_per_frame": round(1e3 * tot / max(n, 1), 3),
        "ms_per_frame_steady": round(1e3 * steady / max(n_steady, 1), 3),
        "estimate_ms_per_frame": round(1e3 * est_tot / max(n, 1), 3),
        "finish_ms_per_frame": round(1e3 * fin_tot / max(n, 1), 3),
        "max_call_ms": round(1e3 * mx, 2),
        "digest": h.hexdigest()[:16],
        "load_1min": round(os.getloadavg()[0], 2),
    }
    if sections:
        row["sections"] = {k: {"ms_per_frame": round(v / max(n, 1), 3), "calls_per_frame": round(sec.calls[k] / max(n, 1), 2)}
                           for k, v in sorted(sec.ms.items(), key=lambda kv: -kv[1])}
    return row


def register(sub) -> None:
    p = sub.add_parser("matcher-cost", help="the matcher's CPU per camera frame and its parts, on one synthetic scene",
                       description=(__doc__ or "").strip().splitlines()[0])
    p.add_argument("--preset", default="ten_people_4cams", help="synthetic preset scene (default %(default)s)")
    p.add_argument("--seconds", type=float, default=8.0, help="scene length, s (default %(default)g)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default %(default)d)")
    p.add_argument("--repeat", type=int, default=1, help="runs of the scene, each reported (default %(default)d)")
    p.add_argument("--sections", action="store_true", help="also time the matcher's main parts (adds a few percent)")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]}')
    p.set_defaults(func=main)


def main(args) -> int:
    import cv2

    cv2.setNumThreads(1)  # one core, as bench matching
    frames = scene_frames(args.preset, args.seconds, args.seed)
    rows = []
    for i in range(max(1, args.repeat)):
        row = {"preset": args.preset, "seconds": args.seconds, "seed": args.seed, "run": i,
               **measure(frames, sections=args.sections)}
        rows.append(row)
        _log(json.dumps({k: v for k, v in row.items() if k != "sections"}))
    if args.json:
        print(json.dumps({"rows": rows}))
        return 0
    for r in rows:
        print(f"run {r['run']}: {r['frames']} frames, {r['ms_per_frame']} ms/frame ({1e3 / r['ms_per_frame']:.0f} "
              f"frames per CPU-s), steady {r['ms_per_frame_steady']}, estimate {r['estimate_ms_per_frame']} + finish "
              f"{r['finish_ms_per_frame']}, max call {r['max_call_ms']} ms, digest {r['digest']}, load {r['load_1min']}")
        for name, s in r.get("sections", {}).items():
            print(f"    {name:36s} {s['ms_per_frame']:7.3f} ms/frame  {s['calls_per_frame']:5.2f} calls/frame")
    return 0
