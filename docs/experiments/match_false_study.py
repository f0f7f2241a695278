"""Every match of the full method on train-side scenes, with its confidence factors, and every false match with its
context (docs/experiments/match-false-2026-12-21f.md). Train data only: the bench presets (seed 0, blackout left
out) or the wide distribution's *train* seeds with detector faults.

    python docs/experiments/match_false_study.py 0,1,2,...,19 out.pkl     # wide train seeds
    python docs/experiments/match_false_study.py presets out.pkl

out.pkl: {"all": [(scene, camera, seq, right, confidence, cost, hits, margin, scale factor, status, status in,
detections), ...], "bad": [dict per false match: camera, trajectory, K, seq, LiDAR id, true person (-1: false
positive), faults injected on the detection, confidence and its factors, status, detections, whether the true person
is among the frame's LiDAR people, whether the matched LiDAR person is detected in the frame, the 2D track's past
true persons]}. Run from the repository root with PYTHONPATH=. (the matcher's config as given, default
``MatchingConfig()``; withholding is in the report only, so the records of a run with ``tracking.withhold_tied``
off say what it withholds: margin <= 0 and cost < gate).
"""
import collections
import pickle
import sys
import zlib

import cv2
import numpy as np

import freecap_core.matching.matcher as mm
from freecap_core.frames import CameraKeypoints, LidarPersons
from freecap_core.matching import CameraMatcher, MatchingConfig
from freecap_core.synthetic import build_scene
from freecap_core.synthetic.wide import DetectorFaults, apply_faults, wide_scene_config
from services.offline.bench.matching import WARMUP_S, WIDE_SECONDS, scene_specs

cv2.setNumThreads(1)


def fault_tags(frame, persons, faults, seed):
    """Replays apply_faults' draws: which faults hit which detection."""
    rng = np.random.default_rng([int(seed), int(frame.seq), zlib.crc32(frame.camera_id.encode())])
    if rng.uniform() < faults.drop_frame:
        return None
    D = len(frame.keypoints)
    tags = [set() for _ in range(D)]
    if D == 0:
        return tags
    for d in np.flatnonzero(rng.uniform(size=D) < faults.lr_swap):
        tags[d].add("swap")
    if rng.uniform() < faults.wrist_jump:
        d = int(rng.integers(D))
        rng.uniform(0.0, 2.0 * np.pi)
        tags[d].add("wrist")
    tail = rng.uniform(size=(D, 17)) < faults.heavy_tail
    if tail.any():
        rng.uniform(0.03, 0.2, size=(D, 17))
        rng.uniform(0.0, 2.0 * np.pi, size=(D, 17))
        for d in np.flatnonzero(tail.any(1)):
            tags[d].add(f"tail{int(tail[d].sum())}")
    if rng.uniform() < faults.split:
        d = int(rng.integers(D))
        tags[d].add("split_upper")
        tags.append({"split_lower"})
    return tags


CAP = {}  # camera -> the keyword arguments of its last _estimate call (rows, costs, margins, ...)
orig = mm.CameraMatcher._estimate


def patched(self, frame, K, *, status, **kw):
    CAP[self.camera_id] = dict(status_in=status, **kw)
    return orig(self, frame, K, status=status, **kw)
mm.CameraMatcher._estimate = patched

def run(scene, label, faults=None, fseed=0, cfg=None):
    gt = scene.ground_truth
    ms = {c.camera_id: CameraMatcher(c.camera_id, cfg or MatchingConfig()) for c in scene.cameras}
    allm, bad = [], []
    hist = collections.defaultdict(collections.Counter)  # (cam, tid) -> true persons seen
    for f in scene.iter_frames():
        if isinstance(f, LidarPersons):
            for m in ms.values():
                m.add_lidar(f)
            continue
        if not isinstance(f, CameraKeypoints):
            continue
        cid = f.camera_id
        ct = gt.cameras[cid]
        t_l = float(ct.t_lidar[f.seq])
        pid = ct.detection_persons(f.seq)
        tags = [set() for _ in range(len(pid))]
        if faults is not None:
            tags = fault_tags(f, pid, faults, fseed)
            f, pid = apply_faults(f, pid, faults, fseed)
            if f is None:
                continue
        m = ms[cid]
        CAP.pop(cid, None)
        est = m.process(f)
        cap = CAP.get(cid, {})
        warm = t_l < ct.t_lidar[0] + WARMUP_S
        lids, costs, margins = cap.get("lids"), cap.get("costs"), cap.get("margins")
        C = m.tracker.last_gate_cost
        for k, ((lid, d), c) in enumerate(zip(est.matches, est.match_confidence)):
            tid = int(est.cam_track_ids[k])
            right = pid[d] == lid
            h = m.pairs.hits.get((int(lid), tid), 0.0)
            cost = float(costs[k]) if costs is not None and len(costs) == len(est.matches) else float('nan')
            mar = float(margins[k]) if margins is not None and len(margins) == len(est.matches) else float('nan')
            sc = float(m.tracker.scale.confidence([lid], [tid])[0])
            prev = hist[(cid, tid)]
            rec = (label, cid, int(f.seq), bool(right), float(c), cost, h, mar, sc, est.status, cap.get("status_in"),
                   len(pid))
            if not warm:
                allm.append(rec)
            if not right and not warm:
                true = int(pid[d])
                tc = tmatched = None
                if lids is not None and C is not None and C.shape[0] == len(lids) and true in lids.tolist():
                    i = lids.tolist().index(true)
                    tc = round(float(C[i, d]), 3)
                    tmatched = [int(dd) for (ll, dd) in est.matches if ll == true]
                bad.append(dict(scene=label, cam=cid, traj=ct.trajectory, K=ct.reports_K, seq=int(f.seq), lid=int(lid), det=int(d), true=true,
                                tags=sorted(tags[d]) if d < len(tags) else [], conf=round(float(c), 3), cost=round(cost, 3), hits=h,
                                margin=round(mar, 3), scale=round(sc, 3), status=est.status, D=len(pid), M=len(est.matches),
                                true_in_lidar=(true in lids.tolist()) if lids is not None else None, true_cost=tc, true_matched_to=tmatched,
                                lid_in_view=int(lid) in set(pid.tolist()), tid=tid, tid_prev=dict(prev)))
        for k, (_lid, d) in enumerate(est.matches):
            hist[(cid, int(est.cam_track_ids[k]))][int(pid[d])] += 1
    return allm, bad

if __name__ == "__main__":
    which, out = sys.argv[1], sys.argv[2]
    A, B = [], []
    if which == "presets":
        for name, cfg, secs, opts in scene_specs(False):
            if opts.get("blackout"):
                continue
            a, b = run(build_scene(cfg, seed=0, seconds=secs), name)
            A += a
            B += b
            print(name, len(a), len(b), file=sys.stderr, flush=True)
    else:
        for i in [int(v) for v in which.split(",")]:
            sc = build_scene(wide_scene_config(i, "train"), seed=i, seconds=WIDE_SECONDS)
            a, b = run(sc, f"wide_train_{i}", DetectorFaults(), i)
            A += a
            B += b
            print(f"wide_train_{i}", len(a), len(b), file=sys.stderr, flush=True)
            pickle.dump(dict(all=A, bad=B), open(out, "wb"))
    pickle.dump(dict(all=A, bad=B), open(out, "wb"))
