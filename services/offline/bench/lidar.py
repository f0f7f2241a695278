"""``freecap bench lidar``: LiDAR people segmentation, tracking and 3D pose on synthetic scenes.

Per scene preset and beam count, the synthetic simulator (``freecap_core.synthetic``: capsule
bodies, its own motions, people and sensor placement; none of it used to train the pose model,
which learnt from ``freecap_core.lidar_pose``'s sphere-body scans) ray-casts every sweep;
:class:`freecap_core.lidar_pose.LidarPersonsStage` segments, tracks and estimates joints; the
rows compare against the ground truth:

- ``persons``: people in the scene; ``beams``; ``sweeps`` evaluated;
- ``seg_precision`` / ``seg_recall``: point-level, over sweeps after the background is learnt
  (2 s), predicted person points vs the simulator's per-point labels (recall counts the foot
  points within 8 cm of the ground that the segmenter drops by design);
- ``det_recall``: fraction of (sweep, person) pairs with >= 8 returns matched to a track;
- ``id_switches``: changes of the track matched to a person (majority of its points) between
  the sweeps where it is matched;
- ``mpjpe_mm``: root-relative (pelvis-aligned) MPJPE of matched persons; ``mpjpe_15m_mm`` only
  people within 15 m of the sensor; ``abs_mpjpe_mm`` in the world frame; ``gtseg_mpjpe_mm`` the
  same model on the simulator's own person labels (segmentation removed from the error);
- ``facing_wrong``: fraction of matched estimates nearer (root-relative) to the person turned
  round (:func:`freecap_core.lidar_pose.front_back_flip` of the truth) than to the truth: the
  front/back ambiguity of one-sided scans; ``facing_flips``: estimates the stage's per-track
  facing consistency turned round; ``facing_decided``: the fraction of those estimates that come out with a
  decided facing (:attr:`LidarPersonsStage.facing_decided <freecap_core.lidar_pose.LidarPersonsStage>`: evidence
  of at least ``FacingConfig.flip_evidence_s`` and votes or a walk that say more than a coin,
  :class:`~freecap_core.lidar_pose.FacingConfig` step 4), ``facing_wrong_decided`` / ``facing_wrong_undecided``
  ``facing_wrong`` among the decided / the others (None when there are none);
- ``ang_err_deg``: LiveHPS Ang Err (:func:`freecap_core.metrics.ang_err_livehps_deg`) of the SMPL
  solver's joint angles on the stage's output alone (LiDAR only: the solver gets the estimated
  joints, per-track median bone lengths and the model's ``body_pose`` prior when it has one);
  ``model_ang_err_deg`` the same metric of the model's ``body_pose`` itself (None without one);
- ``split``: ``presets`` (the named scenes, their scripted motions) or ``heldout`` (the
  procedural ``freestyle`` / ``wander`` motions, another generator than every preset's and than
  the training simulator's: ``heldout_near`` 6 people at 3-15 m, ``heldout_far`` 6 at 8-22 m);
  ``pattern``: ``spinning`` (the beams of ``beams``) or ``rosette`` (a Livox-like non-repetitive
  solid-state scan, :class:`freecap_core.synthetic.solid_state.RosetteLidar`; ``beams`` is then
  only the scene's nominal value);
- ``mpjpe_by_motion_mm``, ``facing_wrong_by_motion`` (JSON only): per motion of the scene's people;
- with ``--cameras truth``: ``facing_wrong_cameras`` and ``mpjpe_cameras_mm``, the same two figures after the
  cameras' facing test (:class:`freecap_core.camera_facing.CameraFacing`) on the stage's output, with the
  scene's cameras at their true poses and their detections matched to the tracks by the truth (a perfect
  matcher; a scene without cameras, the held-out ones, gets two static cameras, :func:`facing_cameras`:
  its people and sweeps stay the same); ``camera_facing`` its counters (decided, turned,
  turned_by_memory, turned_by_views (turned by the views' most likely angle), undecided person-sweeps, and lidar_prior: those given the stage's facing evidence, the
  output frame's ``facing_llr``, as the live fuser gets it from the bus); None without ``--cameras``;
- throughput, in people per CPU-second of this process (``time.process_time``: not wall clock,
  so other load on the machine slows it less; onnxruntime runs one intra-op thread, numpy's
  BLAS as it is set up), over every sweep of the scene (the background-learning ones included):
  ``seg_persons_per_s`` segmentation and tracking (:meth:`LidarPeople.process
  <freecap_core.lidar_people.LidarPeople.process>`: ground, background, clusters, shape filter,
  tracks, the normalised point sets), ``persons_per_s`` the pose model on each sweep's batch
  (one to three onnxruntime calls per sweep, people grouped by their distinct points where the model
  allows, :func:`freecap_core.lidar_pose.point_count_groups`; with the model's test-time mirror averaging when its
  sidecar asks for it; ``--mirror on|off`` overrides that), ``facing_persons_per_s`` the per-track
  facing, ``stage_persons_per_s`` the whole stage (the three; not the benchmark's solver); ``sweeps_per_s`` sweeps per CPU-second of the
  stage. Each row's figures also go to stderr. ``--timing-rounds K`` (default 1) runs the stage K times over the
  same sweeps, each time from a fresh stage, and keeps each part's fastest round (its total over the scene):
  under other load a single round's rates move by 10-20 %; the accuracy figures come from the first round and
  do not depend on K (the stage is deterministic); ``timing_rounds`` in the row.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace

import numpy as np

DEFAULT_SCENES = "mixed5,far_walkers"
DEFAULT_BEAMS = "16,32,64"
GROUND_THRESHOLD_M = 0.08


def register(sub) -> None:
    p = sub.add_parser("lidar", help="LiDAR segmentation, tracking and 3D pose per scene and beam count")
    p.add_argument("--scenes", default=DEFAULT_SCENES, help=f"comma-separated presets (default {DEFAULT_SCENES})")
    p.add_argument("--beams", default=DEFAULT_BEAMS, help=f"comma-separated beam counts (default {DEFAULT_BEAMS})")
    p.add_argument("--seconds", type=float, default=6.0, help="scene length, s (default 6)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default=None, help="ONNX pose model (default: the committed one)")
    p.add_argument("--split", choices=("presets", "heldout"), default="presets",
                   help="presets: --scenes; heldout: the procedural-motion scenes (heldout_near, heldout_far)")
    p.add_argument("--pattern", choices=("spinning", "rosette", "both"), default="spinning",
                   help="scan pattern: spinning beams, a Livox-like rosette, or both")
    p.add_argument("--mirror", choices=("model", "on", "off"), default="model",
                   help="test-time mirror averaging: as the model's sidecar says (default), always, never")
    p.add_argument("--cameras", choices=("none", "truth"), default="none",
                   help="truth: also the cameras' facing test (freecap_core.camera_facing) with the scene's cameras at "
                        "their true poses, detections matched by the truth (scenes without cameras get two static "
                        "ones); its figures in the *_cameras columns")
    p.add_argument("--timing-rounds", type=int, default=1,
                   help="run the stage K times over the same sweeps and keep each part's fastest round (default 1)")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} on stdout')
    p.set_defaults(func=run)


def _match(labels_pred: np.ndarray, labels_gt: np.ndarray, track_ids: np.ndarray) -> dict[int, int]:
    """GT person id -> track id, each track to the GT person owning most of its points (one-to-one)."""
    best: dict[int, tuple[int, int]] = {}
    for tid in track_ids.tolist():
        g = labels_gt[labels_pred == tid]
        g = g[g >= 0]
        if len(g) == 0:
            continue
        vals, cnt = np.unique(g, return_counts=True)
        k = int(np.argmax(cnt))
        if cnt[k] * 2 < int((labels_pred == tid).sum()):
            continue  # mostly not a person
        gid = int(vals[k])
        if gid not in best or cnt[k] > best[gid][1]:
            best[gid] = (tid, int(cnt[k]))
    return {g: t for g, (t, _) in best.items()}


HELDOUT_SCENES = ("heldout_near", "heldout_far")
HELDOUT_MOTIONS = (("wander", 0.5), ("freestyle", 0.5))


def facing_cameras(distance_m: float):
    """Two static cameras for a scene without any (``--cameras truth``): the geometry of ``mixed5``'s pair
    (a 1080p camera 25 deg round from the LiDAR's side, a 720p one at -70 deg), ``distance_m`` from the area
    centre. They only feed the cameras' facing test: the people and the LiDAR sweeps do not change."""
    from freecap_core.synthetic.config import CameraSpec, make_intrinsics

    return [CameraSpec("cam0", make_intrinsics(1920, 1080, 0.8), fps=30.0, azimuth_deg=25.0, distance_m=distance_m),
            CameraSpec("cam1", make_intrinsics(1280, 720, 0.7), fps=25.0, azimuth_deg=-70.0, distance_m=distance_m)]


def _views_at(scene, t: float, track_of: dict[int, int]):
    """The scene's camera frames nearest to LiDAR time t, each with a perfect matcher's estimate: the true
    pose and K, the detections of the people the stage tracks matched to their tracks (``track_of``:
    person id -> track id)."""
    from freecap_core.frames import CameraEstimate
    from freecap_core.fusion import CameraView

    views = []
    for cid, tr in scene.camera_tracks.items():
        if len(tr.t_lidar) == 0:
            continue
        k = int(np.argmin(np.abs(tr.t_lidar - t)))
        if abs(tr.t_lidar[k] - t) > 0.5 / tr.spec.fps + 1e-9:
            continue
        frame = scene.camera_frame(cid, k)
        m = np.array([[track_of[int(g)], d] for d, g in enumerate(tr.persons[k].tolist()) if int(g) in track_of],
                     np.int64).reshape(-1, 2)
        est = CameraEstimate(cid, frame.t, float(tr.t_lidar[k]), k, m, np.ones(len(m)), np.arange(len(m)),
                             tr.R[k], tr.t[k], tr.spec.intrinsics.K, frame.image_size)
        views.append(CameraView(frame, est))
    return views


def scene_config(scene_name: str, seconds: float):
    """A preset's :class:`SceneConfig`, or one of the held-out scenes (procedural motions only)."""
    from freecap_core.synthetic import SceneConfig, preset_config

    if scene_name == "heldout_near":
        return SceneConfig(name=scene_name, num_people=6, motion_mix=HELDOUT_MOTIONS, area_center_m=(9.0, 0.0),
                           area_size_m=(10.0, 10.0), cameras=[])
    if scene_name == "heldout_far":
        return SceneConfig(name=scene_name, num_people=6, motion_mix=HELDOUT_MOTIONS, area_center_m=(15.0, 0.0),
                           area_size_m=(12.0, 12.0), cameras=[])
    return preset_config(scene_name, seconds)


def _bone_lengths(joints):
    from freecap_core.skeleton import SMPL_PARENTS

    return np.linalg.norm(joints[:, 1:] - joints[:, SMPL_PARENTS[1:]], axis=-1)


def evaluate(scene_name: str, beams: int, *, seconds: float, seed: int, estimator, progress=None,
             pattern: str = "spinning", split: str = "presets", cameras: str = "none", timing_rounds: int = 1) -> dict:
    """One row of the benchmark (see the module docstring); ``timing_rounds`` >= 1."""
    from freecap_core import metrics as M
    from freecap_core.camera_facing import CameraFacing
    from freecap_core.frames import FusedPersons
    from freecap_core.lidar_people import normalise_points
    from freecap_core.lidar_pose import LidarPersonsStage, front_back_flip
    from freecap_core.smpl_solver import SmplSolver
    from freecap_core.synthetic import build_scene

    if int(timing_rounds) < 1:
        raise ValueError(f"timing_rounds: expected >= 1, got {timing_rounds}")
    cfg = replace(scene_config(scene_name, seconds), lidar_beams=beams)
    if cameras == "truth" and not cfg.cameras:
        cfg = replace(cfg, cameras=facing_cameras(float(max(cfg.area_size_m)) * 0.8))
    scene = build_scene(cfg, seed=seed, seconds=seconds)
    if pattern == "rosette":
        from freecap_core.synthetic.solid_state import RosetteLidar

        scene._lidar = RosetteLidar(cfg)  # the scene casts its sweeps with this scanner
    gt = scene.ground_truth
    stage = LidarPersonsStage(estimator)
    camera_facing = CameraFacing() if cameras == "truth" else None
    errs_cam, wrong_cam = [], []
    solver = SmplSolver()
    bones: dict[int, list[np.ndarray]] = {}
    th_pred, th_gt, bp_pred = [], [], []
    bg_s = stage.people.config.background_seconds
    pid_index = {int(p): i for i, p in enumerate(gt.person_ids)}
    tp = fp = fn = 0
    det = det_total = 0
    errs, errs15, errs_abs, errs_gt = [], [], [], []
    wrong_facing, decided_facing = [], []
    by_motion: dict[str, list[float]] = {}
    facing_by_motion: dict[str, list[bool]] = {}
    motions = tuple(gt.motions)
    last_track: dict[int, int] = {}
    switches = 0
    seg_s = model_s = facing_s = 0.0
    model_persons = 0
    n_sweeps = len(gt.lidar_t)
    t0 = float(gt.lidar_t[0])
    kept_sweeps = []  # for the timing rounds after the first
    for seq in range(n_sweeps):
        sweep, lab = scene.lidar_sweep(seq)
        if timing_rounds > 1:
            kept_sweeps.append(sweep)
        ts = time.process_time()
        frame = stage.people.process(sweep)
        tm = time.process_time()
        persons = stage.estimator.persons(frame)
        te = time.process_time()
        persons = stage.resolve_facing(frame, persons)
        tf = time.process_time()
        seg_s += tm - ts
        facing_s += tf - te
        for k, tid in enumerate(persons.track_ids.tolist()):
            bones.setdefault(tid, []).append(_bone_lengths(persons.joints[k:k + 1])[0])
            del bones[tid][:-30]
        med = np.array([np.median(bones[t], axis=0) for t in persons.track_ids.tolist()]).reshape(-1, 23)
        solved = solver.process(FusedPersons(persons.t, persons.seq, persons.track_ids, persons.joints,
                                             persons.confidence, med, (), persons.body_pose,
                                             persons.body_pose_sigma_rad))
        theta_by_track = {p.person_id: p.theta for p in solved.persons}
        model_s += te - tm
        model_persons += frame.num_persons
        joints_gt = gt.joints[seq]
        if sweep.t - t0 <= bg_s + 1e-6:
            continue
        is_p, found = lab >= 0, frame.labels >= 0
        tp += int((is_p & found).sum())
        fp += int((~is_p & found).sum())
        fn += int((is_p & ~found).sum())
        m = _match(frame.labels, lab, frame.track_ids)
        faced = camera_facing.process(persons, _views_at(scene, float(sweep.t), m)) if camera_facing else None
        counts = np.bincount(lab[lab >= 0], minlength=int(gt.person_ids.max()) + 1) if is_p.any() else np.zeros(1)
        for gid in gt.person_ids.tolist():
            visible = gid < len(counts) and counts[gid] >= 8
            det_total += int(visible)
            if gid not in m:
                continue
            det += int(visible)
            tid = m[gid]
            if gid in last_track and last_track[gid] != tid:
                switches += 1
            last_track[gid] = tid
            pj = persons.joints[int(np.flatnonzero(persons.track_ids == tid)[0])]
            gj = joints_gt[pid_index[gid]]
            if not np.all(np.isfinite(gj)):
                continue
            e = 1000 * np.linalg.norm((pj - pj[0]) - (gj - gj[0]), axis=1).mean()
            errs.append(e)
            k_est = int(np.flatnonzero(persons.track_ids == tid)[0])
            th_pred.append(theta_by_track[tid])
            th_gt.append(gt.theta[seq, pid_index[gid]])
            if persons.body_pose is not None:
                bp_pred.append(persons.body_pose[k_est])
            gf = front_back_flip(gj)
            wrong_facing.append(1000 * np.linalg.norm((pj - pj[0]) - (gf - gf[0]), axis=1).mean() < e)
            decided_facing.append(bool(stage.facing_decided[k_est]))
            if faced is not None:
                cj = faced.joints[k_est]
                errs_cam.append(1000 * np.linalg.norm((cj - cj[0]) - (gj - gj[0]), axis=1).mean())
                wrong_cam.append(1000 * np.linalg.norm((cj - cj[0]) - (gf - gf[0]), axis=1).mean() < errs_cam[-1])
            motion = motions[pid_index[gid]] if pid_index[gid] < len(motions) else "?"
            by_motion.setdefault(motion, []).append(e)
            facing_by_motion.setdefault(motion, []).append(wrong_facing[-1])
            if np.hypot(*gj[0, :2]) <= 15.0:
                errs15.append(e)
            errs_abs.append(1000 * np.linalg.norm(pj - gj, axis=1).mean())
        # the same model on the simulator's own segmentation
        ground_z = -cfg.lidar_height_m
        sets, gts = [], []
        for gid in gt.person_ids.tolist():
            sel = (lab == gid) & (sweep.points[:, 2] - ground_z > GROUND_THRESHOLD_M)
            gj = joints_gt[pid_index[gid]]
            if sel.sum() >= 8 and np.all(np.isfinite(gj)):
                sets.append(sweep.points[sel, :3].astype(np.float64))
                gts.append(gj)
        if sets:
            pts, cent, yaw = normalise_points(sets, stage.estimator.num_points)
            local, _ = stage.estimator.predict(pts)
            for lj, gj, yw in zip(local, gts, yaw):
                errs_gt.append(_root_relative_err_mm(lj, gj, yw))
        if progress:
            progress(seq + 1, n_sweeps)

    def mean(v):
        return float(np.mean(v)) if v else float("nan")

    for _ in range(int(timing_rounds) - 1):
        seg_s, model_s, facing_s = (min(a, b) for a, b in zip((seg_s, model_s, facing_s),
                                                              _time_stage_parts(estimator, kept_sweeps)))
    stage_s = seg_s + model_s + facing_s

    def rate(n, s):
        return n / s if s > 0 else float("nan")

    ang = M.ang_err_livehps_deg(np.array(th_pred), np.array(th_gt)) if th_pred else float("nan")
    model_ang = M.ang_err_livehps_deg(np.array(bp_pred), np.array(th_gt)) if bp_pred else None
    return {
        "scene": scene_name, "split": split, "pattern": pattern, "beams": beams, "persons": int(gt.num_people),
        "sweeps": n_sweeps, "ang_err_deg": ang, "model_ang_err_deg": model_ang,
        "seg_precision": tp / (tp + fp) if tp + fp else float("nan"),
        "seg_recall": tp / (tp + fn) if tp + fn else float("nan"),
        "det_recall": det / det_total if det_total else float("nan"),
        "id_switches": switches,
        "mpjpe_mm": mean(errs), "mpjpe_15m_mm": mean(errs15), "abs_mpjpe_mm": mean(errs_abs),
        "gtseg_mpjpe_mm": mean(errs_gt),
        "facing_wrong": mean(wrong_facing), "facing_flips": int(stage.stats["facing_flips"]),
        "facing_decided": mean(decided_facing),
        "facing_wrong_decided": _mean_where(wrong_facing, decided_facing, True),
        "facing_wrong_undecided": _mean_where(wrong_facing, decided_facing, False),
        "cameras": cameras, "facing_wrong_cameras": mean(wrong_cam) if camera_facing else None,
        "mpjpe_cameras_mm": mean(errs_cam) if camera_facing else None,
        "camera_facing": dict(camera_facing.stats) if camera_facing else None,
        "mpjpe_by_motion_mm": {k: round(float(np.mean(v)), 1) for k, v in sorted(by_motion.items())},
        "facing_wrong_by_motion": {k: round(float(np.mean(v)), 3) for k, v in sorted(facing_by_motion.items())},
        "seg_persons_per_s": rate(model_persons, seg_s), "persons_per_s": rate(model_persons, model_s),
        "facing_persons_per_s": rate(model_persons, facing_s), "stage_persons_per_s": rate(model_persons, stage_s),
        "sweeps_per_s": rate(n_sweeps, stage_s), "timing_rounds": int(timing_rounds),
    }


def _mean_where(values, flags, flag: bool) -> float | None:
    """Mean of ``values`` where ``flags == flag``; None when there is none."""
    kept = [v for v, f in zip(values, flags) if f == flag]
    return float(np.mean(kept)) if kept else None


def _time_stage_parts(estimator, sweeps) -> tuple[float, float, float]:
    """CPU seconds of segmentation + tracking, the model and the facing over ``sweeps``, from a fresh stage."""
    from freecap_core.lidar_pose import LidarPersonsStage

    stage = LidarPersonsStage(estimator)
    seg_s = model_s = facing_s = 0.0
    for sweep in sweeps:
        ts = time.process_time()
        frame = stage.people.process(sweep)
        tm = time.process_time()
        persons = stage.estimator.persons(frame)
        te = time.process_time()
        stage.resolve_facing(frame, persons)
        tf = time.process_time()
        seg_s, model_s, facing_s = seg_s + tm - ts, model_s + te - tm, facing_s + tf - te
    return seg_s, model_s, facing_s


def _root_relative_err_mm(local_joints: np.ndarray, gt_world: np.ndarray, yaw: float) -> float:
    """Root-relative MPJPE (mm) of one prediction in the normalised frame against world joints."""
    c, s = np.cos(yaw), np.sin(yaw)
    lj = local_joints
    wj = np.c_[c * lj[:, 0] - s * lj[:, 1], s * lj[:, 0] + c * lj[:, 1], lj[:, 2]]
    return 1000 * float(np.linalg.norm((wj - wj[0]) - (gt_world - gt_world[0]), axis=1).mean())


COLUMNS = ("scene", "pattern", "beams", "persons", "seg_precision", "seg_recall", "det_recall", "id_switches",
           "mpjpe_mm", "mpjpe_15m_mm", "abs_mpjpe_mm", "gtseg_mpjpe_mm", "ang_err_deg", "facing_wrong",
           "facing_flips", "seg_persons_per_s", "persons_per_s", "stage_persons_per_s")


def format_table(rows) -> str:
    out = ["  ".join(f"{c:>14s}" for c in COLUMNS)]
    for r in rows:
        cells = []
        for c in COLUMNS:
            v = r[c]
            cells.append(f"{v:>14.3f}" if isinstance(v, float) and c.startswith(("seg", "det", "facing")) else
                         f"{v:>14.1f}" if isinstance(v, float) else f"{v!s:>14s}")
        out.append("  ".join(cells))
    return "\n".join(out)


def _fmt(v) -> str:
    return "-" if v is None or not np.isfinite(v) else f"{v:.3f}"


def run(args) -> int:
    from freecap_core.lidar_pose import LidarPoseEstimator

    mirror = {"model": None, "on": True, "off": False}[getattr(args, "mirror", "model")]
    est = LidarPoseEstimator(args.model, mirror_average=mirror)
    rows = []
    t_start = time.time()
    names = HELDOUT_SCENES if args.split == "heldout" else [s for s in args.scenes.split(",") if s]
    patterns = ("spinning", "rosette") if args.pattern == "both" else (args.pattern,)
    runs = [(n, b, pat) for n in names for pat in patterns
            for b in ([int(x) for x in args.beams.split(",") if x] if pat == "spinning" else [32])]
    for name, b, pat in runs:
        label = f"{name} {pat} {b} beams"
        t0 = time.time()

        def progress(k, n, label=label):
            print(f"\r{label}: sweep {k}/{n}", end="", file=sys.stderr, flush=True)

        row = evaluate(name, b, seconds=args.seconds, seed=args.seed, estimator=est, progress=progress,
                       pattern=pat, split=args.split, cameras=getattr(args, "cameras", "none"),
                       timing_rounds=getattr(args, "timing_rounds", 1))
        print(f"\r{label}: done in {time.time() - t0:.0f} s, MPJPE {row['mpjpe_mm']:.0f} mm, facing wrong "
              f"{row['facing_wrong']:.3f} (decided {row['facing_decided']:.2f} of the estimates, wrong among them "
              f"{_fmt(row['facing_wrong_decided'])}, among the others {_fmt(row['facing_wrong_undecided'])})",
              file=sys.stderr, flush=True)
        if row["facing_wrong_cameras"] is not None:
            print(f"  with the cameras' facing test: facing wrong {row['facing_wrong_cameras']:.3f}, MPJPE "
                  f"{row['mpjpe_cameras_mm']:.1f} mm, {row['camera_facing']}", file=sys.stderr, flush=True)
        print(f"  people per CPU-second: segmentation+tracking {row['seg_persons_per_s']:.0f}, model "
              f"{row['persons_per_s']:.0f}, facing {row['facing_persons_per_s']:.0f}, whole stage "
              f"{row['stage_persons_per_s']:.0f} ({row['persons']} people in the scene)", file=sys.stderr, flush=True)
        rows.append(row)
    print(f"total {time.time() - t_start:.0f} s", file=sys.stderr)
    if args.json:
        clean = [{k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in r.items()} for r in rows]
        print(json.dumps({"rows": clean}))
    else:
        print(format_table(rows))
    return 0
