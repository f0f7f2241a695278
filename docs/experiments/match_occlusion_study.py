"""The occlusion model against what the camera sees, and two runs of match_false_study.py compared
(docs/experiments/match-occlusion-2026-12-22.md). Train data only: the wide distribution's train seeds.

    python docs/experiments/match_occlusion_study.py visibility 0,3,12,17,18
        per joint: of the joints visibility.hidden_joints calls hidden (true camera pose, LiDAR people interpolated to the
        camera time), how many the camera detects at score >= 0.5; per LiDAR person: the share detected by its hidden
        fraction (visibility.hidden_fraction)
    python docs/experiments/match_occlusion_study.py compare before.pkl after.pkl
        two match_false_study.py outputs: matches, right, false by class, false matches fixed / new, right ones lost

Run from the repository root with PYTHONPATH=.
"""
import collections
import pickle
import sys

import numpy as np

from freecap_core.bodypose import camera_pcm_keypoints, lidar_pcm_joints
from freecap_core.matching.visibility import hidden_fraction, hidden_joints
from freecap_core.synthetic import build_scene
from freecap_core.synthetic.wide import wide_scene_config
from freecap_core.timesync import LidarBuffer
from services.offline.bench.matching import WIDE_SECONDS

BINS = np.array([0, 0.2, 0.4, 0.5, 0.6, 0.7, 1.01])


def visibility(seeds):
    joint = collections.Counter()
    det, und = np.zeros(len(BINS) - 1), np.zeros(len(BINS) - 1)
    for seed in seeds:
        sc = build_scene(wide_scene_config(seed, "train"), seed=seed, seconds=WIDE_SECONDS)
        buf = LidarBuffer(horizon_s=1e6, reduce=lidar_pcm_joints)
        for k in range(len(sc.lidar_t)):
            lp = sc.lidar_persons(k)
            buf.push(lp.t, lp.track_ids, lp.joints, lp.confidence)
        for spec in sc.cameras:
            ct = sc.ground_truth.cameras[spec.camera_id]
            K = spec.intrinsics.K
            for seq in range(0, ct.num_frames, 2):
                ids, X3, w3 = buf.at(float(ct.t_lidar[seq]))
                if len(ids) == 0:
                    continue
                R, t = ct.R_cam_from_world[seq], ct.t_cam_from_world[seq]
                fr = sc.camera_frame(spec.camera_id, seq)
                _, w2 = camera_pcm_keypoints(fr.keypoints, fr.scores)
                pid = ct.detection_persons(seq).tolist()
                z = X3 @ R[2] + t[2]
                with np.errstate(divide="ignore", invalid="ignore"):
                    u = (X3 @ R[0] + t[0]) / z * K[0, 0] + K[0, 2]
                    v = (X3 @ R[1] + t[1]) / z * K[1, 1] + K[1, 2]
                u, v = np.where(z > 0.1, u, np.nan), np.where(z > 0.1, v, np.nan)
                hid = hidden_joints(X3, w3, R, t, K)
                frac = hidden_fraction(hid, w3, (u, v), (spec.intrinsics.width, spec.intrinsics.height))
                for i, q in enumerate(ids.tolist()):
                    inimg = (w3[i] > 0) & (u[i] >= 0) & (u[i] < spec.intrinsics.width) & (v[i] >= 0) & \
                        (v[i] < spec.intrinsics.height)
                    if q in pid:
                        seen = w2[pid.index(q)] >= 0.5
                        joint["hidden, detected"] += int((hid[i] & seen).sum())
                        joint["hidden, not detected"] += int((hid[i] & ~seen).sum())
                    if inimg.sum() < 6:
                        continue
                    b = np.searchsorted(BINS, frac[i], "right") - 1
                    (det if q in pid else und)[b] += 1
        print(f"seed {seed} done", file=sys.stderr, flush=True)
    n = joint["hidden, detected"] + joint["hidden, not detected"]
    print(f"joints called hidden: {n}, detected at score >= 0.5: {joint['hidden, detected']} "
          f"({100 * joint['hidden, detected'] / max(n, 1):.1f} %)")
    for i in range(len(BINS) - 1):
        print(f"hidden fraction {BINS[i]:.1f}-{min(BINS[i + 1], 1):.1f}: LiDAR people {int(det[i] + und[i]):6d}, "
              f"detected {100 * det[i] / max(det[i] + und[i], 1):5.1f} %")


def kind(x):
    if x["true"] >= 0 and not x["true_in_lidar"]:
        return "unreported"
    return "split" if "split_lower" in x["tags"] else "false positive" if x["true"] < 0 else "reported"


def compare(a_path, b_path):
    a, b = (pickle.load(open(p, "rb")) for p in (a_path, b_path))

    def key(x):
        return x["scene"], x["cam"], x["seq"], x["lid"], x["det"]
    for name, d in (("before", a), ("after", b)):
        A = d["all"]
        wrong = sum(not r[3] for r in A)
        print(f"{name:7s} matches {len(A)} right {len(A) - wrong} false {wrong} ({100 * wrong / len(A):.3f} %)",
              dict(collections.Counter(kind(x) for x in d["bad"])))
    ka, kb = {key(x) for x in a["bad"]}, {key(x) for x in b["bad"]}
    print("fixed", len(ka - kb), dict(collections.Counter(kind(x) for x in a["bad"] if key(x) not in kb)),
          "new", len(kb - ka), dict(collections.Counter(kind(x) for x in b["bad"] if key(x) not in ka)))
    ra = collections.Counter(r[:3] for r in a["all"] if r[3])
    rb = collections.Counter(r[:3] for r in b["all"] if r[3])
    print("right matches lost", sum((ra - rb).values()), "gained", sum((rb - ra).values()))


if __name__ == "__main__":
    if sys.argv[1] == "visibility":
        visibility([int(s) for s in sys.argv[2].split(",")])
    else:
        compare(sys.argv[2], sys.argv[3])
