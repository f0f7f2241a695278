"""``freecap bench real``: the whole camera method on real synchronised videos with a reference calibration.

Data: the pose2sim wheel's demo trials (BSD-3), fetched once by name from PyPI::

    pip download --no-deps pose2sim==0.10.49 -d ~/.cache/freecap/pose2sim
    freecap bench real --data ~/.cache/freecap/pose2sim [--json]

(:mod:`services.offline.real_data`: two distinct trials, ``Demo_SinglePerson`` and
``Demo_MultiPerson``, four 60 fps 1088 x 1920 videos of 100 frames each, and the Qualisys
calibration of the four cameras.)

For every video the shipped 2D model (MoveNet multipose + lightning, one onnxruntime thread) finds the
people of every frame; the keypoints are cached under ``DATA/cache`` keyed by the model files' and
the video's SHA-256 (``pose_ms``, the model's median ms per frame, is cached with them). Then, per
trial and per camera C:

- **LiDAR stand-in**: the 3D people of each frame triangulated from the OTHER three cameras with the
  reference calibration (:func:`services.offline.real_data.triangulate_people`), tracked over frames
  (nearest mid-hip, 0.5 m gate) and published as ``LidarPersons`` at 20 Hz (every third video frame).
  Its own error is stated per row: ``lidar_err_px``, the median re-projection error in the views it
  was built from, and ``ref_err_px``, the median distance in camera C between the stand-in projected
  with C's reference calibration (its lens distortion included) and C's own 2D keypoints.
- **Reference association**: in each frame of C, the stand-in people projected into C and assigned to
  C's detections (Hungarian; cost = median keypoint distance / person size, accepted below 0.25). A pair
  whose detection a stand-in person without a detection of its own explains within ``REF_TIE`` (1.5) x its
  cost is *unsure* (C sees two people one behind the other as one detection): it is not scored.
- **Matcher** (``freecap_core.matching.CameraMatcher``, default ``MatchingConfig``) fed C's keypoints
  at 60 fps without its pose, once with its reference K (``k_given``) and once without. The clip is
  played ``--loops`` times forwards, backwards, forwards... (default 3: 5 s; the matcher needs
  about a second to commit) with time increasing; the first ``WARMUP_S`` are not scored.

Rows (one per video, camera, K given / not): ``persons`` (most stand-in people in a frame),
``accuracy`` (% of reference pairs the matcher reported, after the warm-up, the unsure ones left out;
``false_matches`` % of its matches that are not reference pairs; ``accuracy_all`` the same over every reference
pair, the unsure ones too; ``ref_unsure_pct`` % of reference pairs that are unsure), ``rot_err_deg`` / ``center_err_cm`` (median over scored frames
of the matcher's camera pose against the reference), ``floor_rot_deg`` / ``floor_center_cm`` (one
least-squares fit, Huber loss 5 px, with the true association over every frame: what the 2D keypoints
and the stand-in allow at best; without K the focal length is fitted too), ``focal_err_pct``
(without K: the matcher's last focal length against the reference), ``status_ok_wrong_pct`` / ``ambiguous_pct``
(% of scored frames with a pose that were reported ``ok`` while more than ``OK_WRONG_DEG`` off in rotation, or
reported ``ambiguous``), ``cov_cover_pct`` (% of scored frames with a pose covariance whose rotation error is within
2 sigma of its least certain axis, the bound ``ok`` holds against 5 deg: ~95 or more when the reported uncertainty
is honest) and ``cov_ellipsoid_pct`` (% whose true rotation lies inside the covariance's 95 % ellipsoid, a stricter
test of its shape), ``pose_ms``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

DEFAULT_DATA = Path.home() / ".cache" / "freecap" / "pose2sim"
WARMUP_S = 1.0
FPS = 60.0
LIDAR_EVERY = 3
OK_WRONG_DEG = 5.0  # a frame reported ok this far off in rotation is "confidently wrong" (as in bench matching)
ASSOC_GATE = 0.25
REF_TIE = 1.5  # a free stand-in person this close to a detection's assigned cost makes the pair unsure


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------- 2D keypoints (cached)
def model_key(pose) -> str:
    """SHA-256 (16 hex) of the pipeline's model files and settings."""
    h = hashlib.sha256(repr(pose.config).encode())
    for p in (pose.multipose_path, pose.refine_path):
        if p:
            h.update(Path(p).read_bytes())
    return h.hexdigest()[:16]


def video_keypoints(video: Path, pose, cache_dir: Path) -> dict:
    """{keypoints: list of (D, 17, 2) px, scores: list of (D, 17), image_size, pose_ms, people} of every
    frame, from ``cache_dir`` when the model and video are unchanged."""
    import cv2

    from ..real_data import file_sha256

    key = f"{model_key(pose)}_{file_sha256(video)[:16]}"
    path = cache_dir / f"kp_{key}.npz"
    if path.is_file():
        z = np.load(path)
        counts = z["counts"]
        kp = np.split(z["keypoints"], np.cumsum(counts)[:-1])
        sc = np.split(z["scores"], np.cumsum(counts)[:-1])
        return {"keypoints": kp, "scores": sc, "image_size": tuple(z["image_size"]), "pose_ms": z["pose_ms"],
                "cached": True}
    cap = cv2.VideoCapture(str(video))
    kps, scs, ms = [], [], []
    size = None
    while True:
        ok, img = cap.read()
        if not ok:
            break
        size = (img.shape[1], img.shape[0])
        t0 = time.perf_counter()
        res = pose.process(img)
        ms.append(1e3 * (time.perf_counter() - t0))
        kps.append(res.keypoints)
        scs.append(res.scores)
    cap.release()
    counts = np.array([len(k) for k in kps])
    cache_dir.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, keypoints=np.concatenate(kps), scores=np.concatenate(scs), counts=counts,
                        image_size=np.array(size), pose_ms=np.array(ms))
    tmp.replace(path)
    return {"keypoints": kps, "scores": scs, "image_size": size, "pose_ms": np.array(ms), "cached": False}


# --------------------------------------------------------------------------- the LiDAR stand-in
def _smpl_from_coco(X17: np.ndarray, s17: np.ndarray):
    """(17, 3) m + scores -> SMPL-24 joints (24, 3) and confidence (24,), the joints COCO lacks filled in
    between their neighbours (confidence 0.3 x theirs) so that every joint is finite."""
    from freecap_core.skeleton import SMPL_JOINT_INDEX as J
    from freecap_core.skeleton import coco_to_smpl

    X = np.where(np.isfinite(X17), X17, np.nan)
    s = np.where(np.isfinite(X17).all(axis=1), s17, 0.0)
    joints, conf = coco_to_smpl(X, s)
    pelvis, neck = joints[J["pelvis"]], joints[J["neck"]]
    fill = {"spine1": (pelvis, neck, 0.25), "spine2": (pelvis, neck, 0.5), "spine3": (pelvis, neck, 0.75)}
    for side in ("left", "right"):
        fill[f"{side}_collar"] = (neck, joints[J[f"{side}_shoulder"]], 0.5)
        fill[f"{side}_foot"] = (joints[J[f"{side}_ankle"]], joints[J[f"{side}_ankle"]], 0.0)
        fill[f"{side}_hand"] = (joints[J[f"{side}_wrist"]], joints[J[f"{side}_wrist"]], 0.0)
    for name, (a, b, f) in fill.items():
        if name in J:
            joints[J[name]] = a + f * (b - a)
            conf[J[name]] = 0.0
    ok = np.isfinite(joints).all(axis=1)
    centre = np.nanmean(joints[ok], axis=0) if ok.any() else np.zeros(3)
    joints[~ok] = centre
    conf[~ok] = 0.0
    return joints, np.clip(conf, 0.0, 1.0)


def stand_in(cams, kps, scs, frames):
    """Per frame: (track ids (P,), joints17 (P, 17, 3), scores (P, 17), own-view error px (P,))."""
    from ..real_data import triangulate_people

    out, tracks, next_id = [], {}, 0
    for f in frames:
        X, S, _, err = triangulate_people(cams, [k[f] for k in kps], [s[f] for s in scs])
        ids = np.full(len(X), -1, np.int64)
        hips = X[:, [11, 12]].mean(axis=1) if len(X) else np.zeros((0, 3))  # NaN where a hip is missing
        free = dict(tracks)
        for i in np.argsort(-np.nan_to_num(S.mean(axis=1))) if len(X) else []:
            if not np.isfinite(hips[i]).all():
                continue
            best = min(free.items(), key=lambda kv: np.linalg.norm(kv[1] - hips[i]), default=None)
            if best is not None and np.linalg.norm(best[1] - hips[i]) < 0.5:
                ids[i] = best[0]
                free.pop(best[0])
            else:
                ids[i], next_id = next_id, next_id + 1
        keep = ids >= 0
        for i in np.flatnonzero(keep):
            tracks[int(ids[i])] = hips[i]
        out.append((ids[keep], X[keep], S[keep], err[keep]))
    return out


def _project_ref(cam, X17):
    """Joints (17, 3) m -> pixels (17, 2) of ``cam`` with its reference calibration, lens distortion included
    (NaN where a joint is missing)."""
    import cv2

    ok = np.isfinite(X17).all(axis=1)
    uv = np.full((len(X17), 2), np.nan)
    if ok.any():
        uv[ok] = cv2.projectPoints(X17[ok], cv2.Rodrigues(cam.R)[0], cam.t, cam.K, cam.dist)[0].reshape(-1, 2)
    return uv


def reference_pairs(cam, people, kp2d, sc2d):
    """The reference association of one frame of camera ``cam``: (pairs, their keypoint errors px, unsure).

    ``pairs``: (track id, detection) assigned by the Hungarian algorithm on the cost median keypoint distance /
    person size (below ``ASSOC_GATE``). ``unsure``: the pairs whose detection a stand-in person left without a
    detection of its own explains within ``REF_TIE`` x of the assigned person's cost -- one detection where the
    camera sees two people one behind the other (MoveNet finds one of them, or one body made of both): the
    reference cannot tell whose it is, so the benchmark scores neither answer (``ref_unsure_pct``)."""
    import cv2
    from scipy.optimize import linear_sum_assignment

    ids, X, _, _ = people
    if len(ids) == 0 or len(kp2d) == 0:
        return [], [], []
    cost = np.full((len(ids), len(kp2d)), 9.0)
    dist_px = np.full_like(cost, np.nan)
    rvec = cv2.Rodrigues(cam.R)[0]
    for p in range(len(ids)):
        ok = np.isfinite(X[p]).all(axis=1)
        if ok.sum() < 6:
            continue
        uv = np.full((17, 2), np.nan)
        uv[ok] = cv2.projectPoints(X[p][ok], rvec, cam.t, cam.K, cam.dist)[0].reshape(-1, 2)
        for d in range(len(kp2d)):
            m = ok & (sc2d[d] > 0.3)
            if m.sum() < 6:
                continue
            e = np.linalg.norm(uv[m] - kp2d[d][m], axis=1)
            size = np.linalg.norm(np.nanmax(kp2d[d][m], axis=0) - np.nanmin(kp2d[d][m], axis=0))
            cost[p, d], dist_px[p, d] = np.median(e) / max(size, 1.0), np.median(e)
    r, c = linear_sum_assignment(cost)
    good = cost[r, c] < ASSOC_GATE
    r, c = r[good], c[good]
    pairs = [(int(ids[a]), int(b)) for a, b in zip(r, c)]
    free = np.setdiff1d(np.arange(len(ids)), r)  # stand-in people with no detection of their own
    unsure = [pair for pair, a, b in zip(pairs, r, c) if len(free) and cost[free, b].min() < REF_TIE * cost[a, b]]
    return pairs, list(dist_px[r, c]), unsure


# --------------------------------------------------------------------------- one camera
def _play_order(n: int, loops: int) -> list[int]:
    order = list(range(n))
    for k in range(1, loops):
        order += list(range(n - 2, -1, -1)) if k % 2 else list(range(1, n))
    return order


def _pose_err(R, t, cam):
    from freecap_core.geometry import angle_between_deg

    return angle_between_deg(R, cam.R), float(np.linalg.norm(-R.T @ t - cam.center)) * 100


def run_camera(cam_name, cam, kp, sc, image_size, people, *, k_given: bool, loops: int):
    """The matcher on one camera; returns the row's matching and pose figures."""
    from freecap_core.frames import CameraKeypoints, LidarPersons
    from freecap_core.matching import (
        CHI2_3_95,
        CameraMatcher,
        MatchingConfig,
        rotation_error_mahalanobis,
        rotation_sigma_deg,
    )

    m = CameraMatcher(cam_name, MatchingConfig())
    order = _play_order(len(kp), loops)
    correct = wrong = truth = 0
    correct_all = truth_all = unsure_pairs = 0  # every reference pair scored, the unsure ones too (the rule before)
    rot, cen, est = [], [], None
    posed = ok_wrong = ambiguous = 0  # scored frames with a pose; of them reported ok > 5 deg off; ambiguous
    # posed frames with a pose covariance; of them, the rotation error within 2 sigma (least certain axis), and the
    # true rotation inside the covariance's 95 % ellipsoid
    with_cov = covered = in_ellipsoid = 0
    for i, f in enumerate(order):
        t = i / FPS
        if i % LIDAR_EVERY == 0:
            ids, X, S, _ = people[f]
            sm = [_smpl_from_coco(X[p], S[p]) for p in range(len(ids))]
            m.add_lidar(LidarPersons(
                sensor_id="standin", t=t, seq=i // LIDAR_EVERY, track_ids=ids,
                joints=np.stack([j for j, _ in sm]) if sm else np.zeros((0, 24, 3)),
                confidence=np.stack([c for _, c in sm]) if sm else np.zeros((0, 24)),
                centroids=np.stack([np.nanmean(X[p], axis=0) for p in range(len(ids))]) if sm else np.zeros((0, 3))))
        frame = CameraKeypoints(camera_id=cam_name, t=t, seq=i, image_size=image_size, keypoints=kp[f],
                                scores=sc[f], K=cam.K if k_given else None)
        est = m.process(frame)
        if t < WARMUP_S:
            continue
        pairs, _, unsure = reference_pairs(cam, people[f], kp[f], sc[f])
        got_all = {(int(a), int(b)) for a, b in est.matches}
        correct_all += len(set(pairs) & got_all)
        truth_all += len(pairs)
        unsure_pairs += len(unsure)
        unsure_dets = {d for _, d in unsure}  # neither a match to them nor a miss of them is scored
        ref = {pr for pr in pairs if pr[1] not in unsure_dets}
        got = {pr for pr in got_all if pr[1] not in unsure_dets}
        correct += len(ref & got)
        wrong += len(got - ref)
        truth += len(ref)
        if est.R_cam_from_world is not None:
            r_e, c_e = _pose_err(est.R_cam_from_world, est.t_cam_from_world, cam)
            rot.append(r_e)
            cen.append(c_e)
            posed += 1
            ok_wrong += int(est.status == "ok" and r_e > OK_WRONG_DEG)
            ambiguous += int(est.status == "ambiguous")
            if est.pose_cov is not None:
                with_cov += 1
                covered += int(r_e <= 2 * rotation_sigma_deg(est.pose_cov))
                in_ellipsoid += int(rotation_error_mahalanobis(est.R_cam_from_world, cam.R, est.pose_cov) <= CHI2_3_95)
    focal = None
    if not k_given and est is not None:
        focal = round(abs(float(est.K[0, 0]) / cam.K[0, 0] - 1) * 100, 2)
    med = lambda v: round(float(np.median(v)), 2) if v else None  # noqa: E731
    return {"accuracy": round(100.0 * correct / max(truth, 1), 2),
            "accuracy_all": round(100.0 * correct_all / max(truth_all, 1), 2),
            "ref_unsure_pct": round(100.0 * unsure_pairs / max(truth_all, 1), 2),
            "false_matches": round(100.0 * wrong / max(correct + wrong, 1), 2),
            "rot_err_deg": med(rot), "center_err_cm": med(cen), "focal_err_pct": focal,
            "status_ok_wrong_pct": round(100.0 * ok_wrong / max(posed, 1), 2),
            "ambiguous_pct": round(100.0 * ambiguous / max(posed, 1), 2),
            "cov_cover_pct": round(100.0 * covered / with_cov, 2) if with_cov else None,
            "cov_ellipsoid_pct": round(100.0 * in_ellipsoid / with_cov, 2) if with_cov else None,
            "scored_frames": len(order) - int(WARMUP_S * FPS), "pairs": truth}


def pose_floor(cam, kp, sc, people, *, k_given: bool):
    """One least-squares camera pose (and focal length without K) from every frame's reference pairs,
    starting from the reference; -> (rot_err_deg, center_err_cm, focal_err_pct or None)."""
    from scipy.optimize import least_squares

    from freecap_core.bodypose import camera_pcm_keypoints, lidar_pcm_joints
    from freecap_core.geometry import opencv_matrix_to_rvec, opencv_rvec_to_matrix, project_pinhole

    Xs, xs = [], []
    for f in range(len(kp)):
        pairs, _, unsure = reference_pairs(cam, people[f], kp[f], sc[f])
        ids, X, S, _ = people[f]
        for tid, d in [pr for pr in pairs if pr not in unsure]:
            p = int(np.flatnonzero(ids == tid)[0])
            J, C = _smpl_from_coco(X[p], S[p])
            X3, w3 = lidar_pcm_joints(J, C)
            x2, w2 = camera_pcm_keypoints(kp[f][d][None], sc[f][d][None])
            ok = (w3 >= 0.3) & (w2[0] >= 0.3)
            Xs.append(X3[ok])
            xs.append(x2[0][ok])
    if not Xs:
        return None, None, None
    X, x = np.concatenate(Xs), np.concatenate(xs)
    K = cam.K

    def res(q):
        f = q[6] if not k_given else K[0, 0]
        Kq = np.array([[f, 0, K[0, 2]], [0, f * K[1, 1] / K[0, 0], K[1, 2]], [0, 0, 1]])
        r = (project_pinhole(X, opencv_rvec_to_matrix(q[:3]), q[3:6], Kq) - x).ravel()
        return np.nan_to_num(r, nan=1e3)

    q0 = np.concatenate([opencv_matrix_to_rvec(cam.R), cam.t] + ([] if k_given else [[K[0, 0]]]))
    q = least_squares(res, q0, loss="huber", f_scale=5.0, x_scale="jac").x
    r_e, c_e = _pose_err(opencv_rvec_to_matrix(q[:3]), q[3:6], cam)
    return round(r_e, 2), round(c_e, 2), (None if k_given else round(abs(q[6] / K[0, 0] - 1) * 100, 2))


# --------------------------------------------------------------------------- a recording for the live system
def write_recording(directory, trial_name: str, cam_name: str, cam, kp, sc, image_size, people, *, loops: int,
                    k_given: bool = True) -> dict:
    """One real-video case as a recording (``freecap up --replay DIR``): the LiDAR stand-in of camera
    ``cam_name`` (triangulated from the other cameras) as the ``lidar0`` persons stream at 20 Hz and the
    camera's real 2D keypoints at 60 fps (its reference K when ``k_given``), both on one clock."""
    from freecap_core.frames import CameraKeypoints, LidarPersons

    from ...bus import keys
    from ...bus.recording import RecordingWriter, stream_name

    order = _play_order(len(kp), loops)
    lidar_stream = stream_name(keys.lidar_persons("default", "lidar0"))
    cam_stream = stream_name(keys.camera_keypoints("default", cam_name))
    n_lidar = 0
    meta = {"source": f"freecap bench real: pose2sim {trial_name}, camera {cam_name}; LiDAR persons = the stand-in "
                      "triangulated from the other cameras with the reference calibration",
            "seconds": len(order) / FPS, "camera_clock_offsets_s": {cam_name: 0.0},
            "reference": {"camera": cam_name, "R_cam_from_world": cam.R.tolist(), "t_cam_from_world": cam.t.tolist(),
                          "K": cam.K.tolist()}}
    with RecordingWriter(directory, metadata=meta, overwrite=True) as w:
        for i, f in enumerate(order):
            t = i / FPS
            if i % LIDAR_EVERY == 0:
                ids, X, S, _ = people[f]
                sm = [_smpl_from_coco(X[p], S[p]) for p in range(len(ids))]
                w.append(lidar_stream, LidarPersons(
                    sensor_id="lidar0", t=t, seq=n_lidar, track_ids=ids,
                    joints=np.stack([j for j, _ in sm]) if sm else np.zeros((0, 24, 3)),
                    confidence=np.stack([c for _, c in sm]) if sm else np.zeros((0, 24)),
                    centroids=np.stack([np.nanmean(X[p], axis=0) for p in range(len(ids))]) if sm else np.zeros((0, 3))))
                n_lidar += 1
            w.append(cam_stream, CameraKeypoints(camera_id=cam_name, t=t, seq=i, image_size=image_size, keypoints=kp[f],
                                                 scores=sc[f], K=cam.K if k_given else None))
    return {"lidar_frames": n_lidar, "camera_frames": len(order)}


# --------------------------------------------------------------------------- the benchmark
def run(args) -> int:
    from freecap_core.movenet import MoveNetConfig, MoveNetPose

    from ..real_data import find_trials, read_qca

    data = Path(args.data).expanduser()
    try:
        trials = find_trials(data)
    except FileNotFoundError as exc:
        print(f"freecap bench real: {exc}", file=sys.stderr)
        return 2
    if args.trials:
        trials = [t for t in trials if t.name in args.trials.split(",")]
    cfg = MoveNetConfig(long_side=args.long_side, refine=f"movenet-{args.refine}")
    if args.refine_weight is not None:
        cfg = dataclasses.replace(cfg, refine_weight=args.refine_weight)
    if args.refine_agreement is not None:
        cfg = dataclasses.replace(cfg, refine_agreement=args.refine_agreement)
    pose = MoveNetPose(cfg)
    if args.draw_frame:
        from .real_frame import draw_frame

        trial_name, camera, index = args.draw_at.split(":")
        trial = next((t for t in trials if t.name == trial_name), None)
        if trial is None or camera not in trial.videos:
            print(f"freecap bench real: no trial:camera {trial_name}:{camera} (trials: "
                  f"{', '.join(t.name + ':' + ','.join(t.videos) for t in trials)})", file=sys.stderr)
            return 2
        calib = read_qca(trial.calibration)
        others = [n for n in trial.videos if n != camera]
        kps = [video_keypoints(trial.videos[n], pose, data / "cache") for n in others]
        ids, X, _, _ = stand_in([calib[n] for n in others], [k["keypoints"] for k in kps],
                                [k["scores"] for k in kps], [int(index)])[0]
        uv = [_project_ref(calib[camera], X[p]) for p in range(len(ids))]
        info = draw_frame(trial.videos[camera], camera, int(index), Path(args.draw_frame), pose=pose, stand_in_uv=uv)
        _progress(f"drew {trial.name}/{camera} frame {index} into {info['png']} ({info['bytes'] / 1e3:.0f} kB, "
                  f"{info['people']} people found, {info['stand_in_people']} in the stand-in)")
        return 0
    t_start = time.perf_counter()
    rows = []
    for trial in trials:
        calib = read_qca(trial.calibration)
        names = list(trial.videos)
        cams = [calib[n] for n in names]
        det = {}
        for n in names:
            det[n] = video_keypoints(trial.videos[n], pose, data / "cache")
            _progress(f"{trial.name}/{n}: 2D {'cached' if det[n]['cached'] else 'computed'} "
                      f"(median {np.median(det[n]['pose_ms']):.1f} ms/frame; total {time.perf_counter() - t_start:.0f}s)")
        n_frames = min(len(det[n]["keypoints"]) for n in names)
        frames = list(range(n_frames))
        for ci, n in enumerate(names):
            others = [i for i in range(len(names)) if i != ci]
            people = stand_in([cams[i] for i in others], [det[names[i]]["keypoints"] for i in others],
                              [det[names[i]]["scores"] for i in others], frames)
            kp, sc = det[n]["keypoints"], det[n]["scores"]
            if args.record and trial is trials[0] and n == (args.record_camera or names[-1]):
                info = write_recording(args.record, trial.name, n, cams[ci], kp, sc, det[n]["image_size"], people,
                                       loops=args.loops)
                _progress(f"recorded {trial.name}/{n} into {args.record} ({info}); replay: freecap up --replay "
                          f"{args.record} --no-synthetic-cameras")
            ref_err = [e for f in frames for e in reference_pairs(cams[ci], people[f], kp[f], sc[f])[1]]
            own_err = [e for p in people for e in p[3]]
            for k_given in (True, False):
                r = run_camera(n, cams[ci], kp, sc, det[n]["image_size"], people, k_given=k_given, loops=args.loops)
                fr, fc, ff = pose_floor(cams[ci], kp, sc, people, k_given=k_given)
                rows.append({
                    "video": trial.name, "camera": n, "persons": int(max((len(p[0]) for p in people), default=0)),
                    "k_given": k_given, "accuracy": r["accuracy"], "accuracy_all": r["accuracy_all"],
                    "ref_unsure_pct": r["ref_unsure_pct"], "false_matches": r["false_matches"],
                    "rot_err_deg": r["rot_err_deg"], "center_err_cm": r["center_err_cm"],
                    "status_ok_wrong_pct": r["status_ok_wrong_pct"], "ambiguous_pct": r["ambiguous_pct"],
                    "cov_cover_pct": r["cov_cover_pct"], "cov_ellipsoid_pct": r["cov_ellipsoid_pct"],
                    "floor_rot_deg": fr, "floor_center_cm": fc, "focal_err_pct": r["focal_err_pct"],
                    "floor_focal_err_pct": ff, "pose_ms": round(float(np.median(det[n]["pose_ms"])), 1),
                    "lidar_err_px": round(float(np.median(own_err)), 1) if own_err else None,
                    "ref_err_px": round(float(np.median(ref_err)), 1) if ref_err else None,
                    "pairs": r["pairs"]})
            _progress(f"{trial.name}/{n}: matched (total {time.perf_counter() - t_start:.0f}s)")
    if args.json:
        print(json.dumps({"rows": rows}))
    else:
        _print_table(rows)
    _progress(f"done in {time.perf_counter() - t_start:.0f}s")
    return 0


def _fmt(v, spec):
    return format(v, spec) if v is not None else format("-", spec.lstrip("0123456789.").rstrip("f") or ">")


def _print_table(rows) -> None:
    print(f"{'video':18s} {'cam':6s} {'K':>3s} {'pers':>4s} {'acc%':>6s} {'all%':>6s} {'unsr%':>6s} {'false%':>6s} "
          f"{'rot°':>6s} {'ctr cm':>7s} "
          f"{'flr°':>6s} {'flr cm':>7s} {'f err%':>6s} {'okwr%':>6s} {'amb%':>6s} {'cov95%':>6s} {'pose ms':>7s} {'3D px':>6s} "
          f"{'ref px':>6s}")
    for r in rows:
        print(f"{r['video']:18s} {r['camera']:6s} {'yes' if r['k_given'] else 'no':>3s} {r['persons']:4d} "
              f"{r['accuracy']:6.1f} {r['accuracy_all']:6.1f} {r['ref_unsure_pct']:6.1f} {r['false_matches']:6.1f} "
              f"{_fmt(r['rot_err_deg'], '6.2f')} "
              f"{_fmt(r['center_err_cm'], '7.1f')} {_fmt(r['floor_rot_deg'], '6.2f')} {_fmt(r['floor_center_cm'], '7.1f')} "
              f"{_fmt(r['focal_err_pct'], '6.1f')} {r['status_ok_wrong_pct']:6.1f} {r['ambiguous_pct']:6.1f} "
              f"{_fmt(r['cov_cover_pct'], '6.1f')} {r['pose_ms']:7.1f} {_fmt(r['lidar_err_px'], '6.1f')} "
              f"{_fmt(r['ref_err_px'], '6.1f')}")


def register(sub) -> None:
    p = sub.add_parser("real", help="the matcher on real synchronised videos (pose2sim demos) against their calibration")
    p.add_argument("--data", default=str(DEFAULT_DATA),
                   help="folder with the pose2sim wheel (`pip download --no-deps pose2sim==0.10.49 -d DIR`) "
                        f"or its unpacked Pose2Sim folder (default {DEFAULT_DATA})")
    p.add_argument("--trials", default="", help="comma-separated subset (Demo_SinglePerson, Demo_MultiPerson)")
    p.add_argument("--loops", type=int, default=3, help="plays of each clip, alternately backwards (default 3)")
    p.add_argument("--long-side", type=int, default=256, help="MoveNet multipose input long side, px")
    p.add_argument("--refine", default="lightning", choices=("lightning", "thunder"),
                   help="MoveNet single-person model run on each person (default lightning)")
    p.add_argument("--refine-weight", type=float, default=None,
                   help="weight of the refined keypoints against the multipose ones (MoveNetConfig.refine_weight; "
                        "default: its default)")
    p.add_argument("--refine-agreement", type=float, default=None,
                   help="largest refined-to-multipose keypoint distance, fraction of the person's size, still averaged "
                        "(MoveNetConfig.refine_agreement; default: its default; 0: no check)")
    p.add_argument("--draw-frame", default=None, metavar="PNG",
                   help="only draw one frame (--draw-at) annotated with the model's people and the stand-in into PNG "
                        "(docs/real-video-frame.png)")
    p.add_argument("--draw-at", default="Demo_MultiPerson:cam01:50", metavar="TRIAL:CAMERA:FRAME",
                   help="the frame of --draw-frame (default Demo_MultiPerson:cam01:50)")
    p.add_argument("--record", default=None, metavar="DIR",
                   help="also write the first trial's --record-camera case (stand-in LiDAR persons + real keypoints) "
                        "as a recording for `freecap up --replay DIR`")
    p.add_argument("--record-camera", default=None, help="camera of --record (default: the last one)")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} on stdout')
    p.set_defaults(func=run)
