"""Does a LiDAR track lost a moment ago still carry the detection its 2D track was matched to?
(docs/experiments/match-ghost-2026-12-22.md). Train data only: the wide distribution's *train* seeds with detector
faults, run as the bench does (after its 1 s warm-up).

    PYTHONPATH=. python docs/experiments/match_ghost_study.py 0,3,12,17,18 out.pkl ['{"ghost_s": 1.0}']

For every reported match (LiDAR track p, detection d of 2D track tid): the 2D track's committed LiDAR partner X before
the frame (PairBook.pairs), its evidence hits(X, tid), whether X is among the frame's LiDAR people, the time since
the LiDAR last reported X, whether the match is right, whether d is X's person, and the cost of d against X's joints
carried from its last two reports at their velocity ("ghost cost") under the reported pose, in the assignment's units.
out.pkl: {"rows": [dict per match, and one per detection a ghost took (``ghosted``: True)]}.
"""
import dataclasses
import json
import os
import pickle
import sys

import cv2
import numpy as np

from freecap_core.bodypose import lidar_pcm_joints
from freecap_core.frames import CameraKeypoints, LidarPersons
from freecap_core.geometry import project_pinhole_uv
from freecap_core.matching import CameraMatcher, MatchingConfig, continuity
from freecap_core.matching.costs import joint_distances, pair_weights
from freecap_core.synthetic import build_scene
from freecap_core.synthetic.wide import DetectorFaults, apply_faults, wide_scene_config
from services.offline.bench.matching import WARMUP_S, WIDE_SECONDS

cv2.setNumThreads(1)


def run(scene, label, faults, fseed, cfg=None):
    gt = scene.ground_truth
    ms = {c.camera_id: CameraMatcher(c.camera_id, cfg or MatchingConfig()) for c in scene.cameras}
    hist = {}  # LiDAR id -> [(t, PCM joints (J, 3), w (J,))] last two reports
    rows = []
    last_true = {}  # (camera, 2D track id) -> the true person of its last detection
    for f in scene.iter_frames():
        if isinstance(f, LidarPersons):
            for m in ms.values():
                m.add_lidar(f)
            X, W = lidar_pcm_joints(np.asarray(f.joints, float), np.asarray(f.confidence, float))
            for i, lid in enumerate(np.asarray(f.track_ids).tolist()):
                h = hist.setdefault(int(lid), [])
                h.append((float(f.t), X[i], W[i]))
                del h[:-2]
            continue
        if not isinstance(f, CameraKeypoints):
            continue
        cid = f.camera_id
        ct = gt.cameras[cid]
        t_l = float(ct.t_lidar[f.seq])
        pid = ct.detection_persons(f.seq)
        f, pid = apply_faults(f, pid, faults, fseed)
        if f is None:
            continue
        m = ms[cid]
        before = dict(m.pairs.pairs)
        hits = dict(m.pairs.hits)
        est = m.process(f)
        rec = m._window[-1]
        prev_true = dict(last_true)
        for j, tq in enumerate(rec.tids.tolist()):
            if tq >= 0:
                last_true[(cid, tq)] = int(pid[j])
        if t_l < ct.t_lidar[0] + WARMUP_S or est.R_cam_from_world is None or not len(est.matches):
            continue
        lids_now = set(m.lidar_people_at(f.t)[0].tolist())
        for d in m.tracker.ghost_cols.tolist() if m.tracker.tracked_frames else []:
            # a detection a ghost took (matched to nobody): is it the ghost's person, or a person the LiDAR reports?
            tid = int(rec.tids[d])
            rows.append(dict(scene=label, cam=cid, seq=int(f.seq), ghosted=True, tid=tid, true=int(pid[d]),
                             X=before.get(tid), true_in_lidar=int(pid[d]) in lids_now))
        rec = m._window[-1]
        # the 2D track's continuity: each detection against its own track's last two records (constant velocity)
        prevs = {}
        for r0 in list(m._window)[-8:-1]:
            for j, tq in enumerate(r0.tids.tolist()):
                if tq >= 0:
                    prevs.setdefault(tq, []).append((r0.t, r0.x2[j], r0.w2[j], r0.size[j]))
        R, t, K = est.R_cam_from_world, est.t_cam_from_world, est.K
        t_here = f.t + est.clock_offset_s
        for k, (lid, d) in enumerate(est.matches.tolist()):
            tid = int(est.cam_track_ids[k])
            X = before.get(tid)
            jump = scale = held = float("nan")
            pv = prevs.get(tid, [])
            if pv:
                t1, x1, w1, s1 = pv[-1]
                pred = x1
                if len(pv) >= 2 and t1 > pv[-2][0]:
                    pred = x1 + (x1 - pv[-2][1]) * (f.t - t1) / (t1 - pv[-2][0])
                both = (w1 > 0) & (rec.w2[d] > 0)
                if both.sum() >= 4:
                    e = np.linalg.norm(rec.x2[d][both] - pred[both], axis=-1) / rec.size[d]
                    jump = float(np.median(e))
                    e0 = np.linalg.norm(rec.x2[d][both] - x1[both], axis=-1) / rec.size[d]
                    held = float(np.median(e0))
                scale = float(np.log(rec.size[d] / s1))
            row = dict(scene=label, cam=cid, seq=int(f.seq), right=bool(pid[d] == lid), lid=int(lid), tid=tid,
                       true=int(pid[d]), X=X, conf=float(est.match_confidence[k]), status=est.status,
                       true_in_lidar=int(pid[d]) in lids_now, jump=jump, jump_held=held, scale=scale,
                       prev_true=prev_true.get((cid, tid)))
            if X is not None and X != lid:
                h = hist.get(X, [])
                row.update(X_in_lidar=X in lids_now, hits=hits.get((X, tid), 0.0), d_is_X=bool(pid[d] == X),
                           lost_s=(t_here - h[-1][0]) if h else float("nan"))
                if h and X not in lids_now:
                    tl, J1, w1 = h[-1]
                    if len(h) == 2 and tl - h[0][0] > 0:
                        v = (J1 - h[0][1]) / (tl - h[0][0])
                        wv = np.minimum(w1, h[0][2])
                    else:
                        v, wv = np.zeros_like(J1), w1
                    for name, JX, wX in (("held", J1, w1), ("moved", J1 + v * (t_here - tl), wv)):
                        u, vv = project_pinhole_uv(JX[None], np.asarray(R, float)[None], np.asarray(t, float)[None], K)
                        dist = joint_distances(u[0], vv[0], rec.x2[d:d + 1], rec.size[d:d + 1])[0, 0]
                        Wp, sw, ok = pair_weights(wX[None], rec.w2[d:d + 1], 4)
                        row[f"ghost_{name}"] = float((dist * Wp[0, 0]).sum() / sw[0, 0]) if ok[0, 0] else 1.0
                # the match's own cost under the reported pose
            rows.append(row)
    return rows


if __name__ == "__main__":
    which, out = sys.argv[1], sys.argv[2]
    # optional third argument: tracking overrides as JSON, e.g. '{"ghost_s": 1.0, "split_jumps": false}'
    tr = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
    cfg = MatchingConfig(tracking=dataclasses.replace(MatchingConfig().tracking, **tr))
    if os.environ.get("JUMP_NOISE"):  # sensitivity of the continuity test (train seeds only)
        continuity.JUMP_NOISE = float(os.environ["JUMP_NOISE"])
    A = []
    for i in [int(v) for v in which.split(",")]:
        sc = build_scene(wide_scene_config(i, "train"), seed=i, seconds=WIDE_SECONDS)
        a = run(sc, f"wide_train_{i}", DetectorFaults(), i, cfg)
        A += a
        print(f"wide_train_{i}", len(a), sum(not r.get("right", True) for r in a), file=sys.stderr, flush=True)
        pickle.dump(dict(rows=A), open(out, "wb"))
