"""``freecap bench accuracy``: the paper's Table 1 on the synthetic presets.

Runs the offline pipeline (matching + fusion + SMPL solver, ``freecap_core.pipeline``) for
each method and scene, and scores it against the scene's ground truth with
``freecap_core.metrics`` (LiveHPS's metrics). Methods:

- ``lidar_raw``: the LiDAR person stand-in's joints as they come (input reference, no θ).
- ``lidar_only``: fusion + solver with no camera (LiveHPS's setting: LiDAR alone).
- ``calibration_based``: fusion with the TRUE camera poses, clock offsets and identities.
- ``freecap_1cam`` / ``freecap_2cam`` / ``freecap_4cam``: calibration-free (PCM matcher), the
  first 1, 2 or all 4 cameras of the scene; ``freecap_4cam`` is "FreeCap" in the paper's table.
- ``freecap_bad_cam``: the 4 cameras plus a fifth with 4x their detector noise (8% of the
  person's height per axis) and many false positives; the matcher acquires it (at 25% it never
  does), so the fuser must keep it from making the result worse than ``freecap_4cam``.
- ``freecap_novel_view``: the same people with the 4 cameras placed differently from every
  preset used while developing (other azimuths, distances, heights, trajectories).

The calibration-free rows are the OFFLINE pipeline's: its matchers also run backwards in time over each
camera's warm-up (``PipelineConfig.two_way_matching``, "Two-way matching" in ``docs/fusion.md``), which a live
system cannot do; the live system's J Err on the same kind of scene is ``freecap bench live``'s.

- ``--split validation``: instead of the presets, the held-out scenes of the wide distribution's
  validation split (``wide_validation_K``: ``freecap_core.synthetic.wide``, seed K, never tuned on),
  each with its full, ``+coco17`` and ``+drop20`` LiDAR skeletons: ``lidar_raw``, ``lidar_only`` and
  ``freecap_all_cams`` (calibration-free with all the scene's cameras).

- ``+coco17`` scenes: the same scene whose LiDAR pose model gives only COCO-17 joints (the 12
  body joints that are SMPL joints; no pelvis, spine, neck, collars, head, feet or hands).
- ``+drop20`` scenes: the same scene with each LiDAR joint dropped (NaN) at random, 20 % per
  joint and frame (seeded per frame).

Columns: j_err_ps_mm / j_err_pst_mm (MPJPE pelvis-aligned / world), pa_mpjpe_mm,
max_joint_err_mm (the largest |joint - truth| over every scored joint, person and frame, world),
max_joint_err_seen_mm (the same over the joints the results report as seen by a sensor, confidence > 0; printed
beside the plain maximum, never instead of it) and unseen_share (the share of scored joints reported unseen,
confidence 0; raw LiDAR: not given),
ang_err_deg (LiveHPS form), accel_err (m/s^2), ik_fit_mm (median |FK(θ) - fused joints|),
person_frames_per_s (fusion + solver, process time of this one thread); max_joint_err_at (JSON; also
printed under the table): the frame, person, joint of the largest error and what the LiDAR gave there
(its error and confidence, and the person's share of low-confidence joints: an occluded person), the
confidence the results report it at, the track's age in frames (0: its first frame) and the sensors the
fuser used for that person there (the LiDAR and the cameras it kept).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace

import numpy as np

QUICK_SECONDS = 3.0
DEFAULT_SECONDS = 10.0


def register(sub) -> None:
    p = sub.add_parser("accuracy", help="fusion + solver accuracy (paper Table 1) on synthetic presets")
    p.add_argument("--quick", action="store_true", help=f"{QUICK_SECONDS:.0f} s scenes, main scene only (~1 min)")
    p.add_argument("--seconds", type=float, default=None, help="scene length (default 10 s, 3 s with --quick)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenes", default=None, help="comma-separated presets (default ten_people_4cams,mixed5)")
    p.add_argument("--split", choices=("development", "validation"), default="development",
                   help="development: the presets (default); validation: the held-out scenes of the wide "
                        "distribution's validation split (never tuned on), LiDAR only and calibration-free with "
                        "all their cameras, full / COCO-17 / 20 %%-dropped LiDAR skeletons")
    p.add_argument("--validation-scenes", type=int, default=2, metavar="N",
                   help="with --split validation: its first N scenes (seeds 0..N-1; default 2)")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} on stdout')
    p.add_argument("--refit-budget-ms", type=float, default=None,
                   help="the calibration-free rows' refit budget, ms per frame mapped to refit steps at 0.3 ms "
                        "each (0 = blocking refits; every setting is deterministic; default: the config's)")
    p.add_argument("--fit-lidar-noise", type=int, default=None, metavar="N",
                   help="instead: fit the LiDAR stand-in's confidence -> error table, person-level occlusion factor (and its error correlation time) on N scenes of the wide "
                        "distribution's train split (--seconds each, default 10 s) and print it as JSON")
    p.add_argument("--fit-hinge-limits", type=int, default=None, metavar="N",
                   help="instead: fit the synthetic motions' hinge bend ranges (knee, elbow, ankle, wrist) on N "
                        "scenes of the wide distribution's train split and print them as JSON")
    p.add_argument("--fit-joint-accel", type=int, default=None, metavar="N",
                   help="instead: fit the synthetic motions' per-joint acceleration scale (the smoother's robust "
                        "motion prior, m/s^2 per axis at the LiDAR rate), pooled and by the person's speed, and the same "
                        "of each joint's offset from its parent, on N scenes of the wide distribution's train split and "
                        "print them as JSON")
    p.set_defaults(func=run)


def fit_stand_in_hinges(n_scenes: int, seconds: float, seed0: int = 0):
    """The synthetic motions' hinge ranges (:func:`freecap_core.fusion_hinges.fit_hinge_limits`) on
    ``n_scenes`` train-split scenes of the wide distribution (seeds seed0..), every true skeleton."""
    from freecap_core.fusion_hinges import fit_hinge_limits
    from freecap_core.synthetic import build_scene
    from freecap_core.synthetic.wide import wide_scene_config

    joints = [build_scene(wide_scene_config(seed, "train"), seed=seed, seconds=seconds).ground_truth.joints
              for seed in range(seed0, seed0 + n_scenes)]
    return fit_hinge_limits(np.concatenate([j.reshape(-1, 24, 3) for j in joints]))


def fit_stand_in_joint_accel(n_scenes: int, seconds: float, seed0: int = 0):
    """The synthetic motions' per-joint acceleration scale (:func:`freecap_core.fusion_smoother.fit_joint_accel_scale`)
    and the same by the person's speed (:func:`~freecap_core.fusion_smoother.fit_joint_accel_scale_by_speed`: speeds,
    scales) on ``n_scenes`` train-split scenes of the wide distribution (seeds seed0..), every true skeleton at the
    LiDAR rate; then the same two of every joint's offset from its parent (:func:`~freecap_core.fusion_smoother.
    parent_relative`: the smoother's offset prior)."""
    from freecap_core.fusion_smoother import fit_joint_accel_scale, fit_joint_accel_scale_by_speed, parent_relative
    from freecap_core.synthetic import build_scene
    from freecap_core.synthetic.wide import wide_scene_config

    gts = [build_scene(wide_scene_config(seed, "train"), seed=seed, seconds=seconds).ground_truth
           for seed in range(seed0, seed0 + n_scenes)]
    if len({g.lidar_hz for g in gts}) != 1:
        raise ValueError("fit_stand_in_joint_accel: the scenes' LiDAR rates differ")
    P = max(g.joints.shape[1] for g in gts)
    pad = [np.concatenate([g.joints, np.full(g.joints.shape[:1] + (P - g.joints.shape[1], 24, 3), np.nan)], axis=1)
           for g in gts]
    # one (F, P, 24, 3) stack with a NaN frame between scenes, so that no acceleration spans two scenes
    sep = np.full((1, P, 24, 3), np.nan)
    joints = np.concatenate([x for j in pad for x in (j, sep)])
    dt = 1.0 / gts[0].lidar_hz
    offsets = parent_relative(joints)
    return (fit_joint_accel_scale(joints, dt), fit_joint_accel_scale_by_speed(joints, dt),
            fit_joint_accel_scale(offsets, dt), fit_joint_accel_scale_by_speed(offsets, dt))


def fit_stand_in_noise(n_scenes: int, seconds: float, seed0: int = 0):
    """The LiDAR stand-in's noise model on ``n_scenes`` train-split scenes of the wide distribution (seeds
    seed0..), every emitted person-frame: the confidence table and person-level occlusion factor
    (:func:`freecap_core.fusion_lidar_noise.fit_lidar_noise`, fitted together) and the error correlation
    time (s, :func:`~freecap_core.fusion_lidar_noise.fit_noise_correlation_time` on the errors in units of
    the table's std, every scene's people pooled; the scenes must be equally long)."""
    from freecap_core.fusion_lidar_noise import fit_lidar_noise, fit_noise_correlation_time, lidar_sigma
    from freecap_core.synthetic import build_scene
    from freecap_core.synthetic.wide import wide_scene_config

    conf, err, series = [], [], []
    for seed in range(seed0, seed0 + n_scenes):
        scene = build_scene(wide_scene_config(seed, "train"), seed=seed, seconds=seconds)
        est = scene.lidar_estimates
        conf.append(est.confidence[est.emitted])  # (N, 24): emitted person-frames
        e = est.joints - scene.ground_truth.joints
        err.append(e[est.emitted])
        series.append((np.where(est.emitted[..., None], est.confidence, 0.0), np.where(est.emitted[..., None, None], e, np.nan)))
    table, factor = fit_lidar_noise(np.concatenate(conf), np.concatenate(err))
    # the correlation of the errors in units of their table std (scale-free), all scenes' people pooled
    norm = np.concatenate([e / lidar_sigma(c, 1.0, table)[..., None] for c, e in series], axis=1)
    return table, factor, round(fit_noise_correlation_time(norm, 1.0 / scene.ground_truth.lidar_hz), 3)


def _novel_view(cfg):
    """The scene's people with cameras placed unlike any development preset."""
    from freecap_core.synthetic import CameraSpec, make_intrinsics

    cams = [
        CameraSpec("nv0", make_intrinsics(1920, 1080, 0.85), fps=30.0, azimuth_deg=160.0, distance_m=7.0, height_m=2.8),
        CameraSpec("nv1", make_intrinsics(1280, 720, 0.6), fps=25.0, trajectory="orbit", azimuth_deg=60.0,
                   distance_m=11.0, height_m=1.2, orbit_deg_per_s=-6.0, clock_offset_s=-0.1),
        CameraSpec("nv2", make_intrinsics(1080, 1920, 0.7), fps=30.0, trajectory="handheld", azimuth_deg=-100.0,
                   distance_m=6.5, height_m=1.6, shake_deg=1.0),
        CameraSpec("nv3", make_intrinsics(1920, 1080, 1.0), fps=24.0, azimuth_deg=-20.0, distance_m=12.0,
                   height_m=3.5, clock_offset_s=0.12),
    ]
    return replace(cfg, cameras=cams)  # same name: same people and LiDAR noise, only the cameras differ


def _bad_cam(cfg):
    from freecap_core.synthetic import CameraSpec, make_intrinsics

    bad = CameraSpec("badcam", make_intrinsics(1280, 720, 0.7), fps=30.0, azimuth_deg=-20.0, distance_m=8.0,
                     kp_noise_frac=0.08, fp_rate=0.5)
    return replace(cfg, cameras=tuple(cfg.cameras) + (bad,))  # same name: same people and noise


def _partial_lidar(frames, variant, seed):
    """The frames with each LidarPersons reduced to COCO-17 joints ("coco17") or with 20 % of its
    joints dropped at random ("drop20"); other frames unchanged."""
    from dataclasses import replace as dc_replace

    from freecap_core.frames import LidarPersons
    from freecap_core.skeleton import COCO_TO_SMPL_DIRECT, smpl_to_coco

    out = []
    for fr in frames:
        if isinstance(fr, LidarPersons) and fr.num_persons:
            if variant == "coco17":
                conf17 = np.ones((fr.num_persons, 17))
                conf17[:, COCO_TO_SMPL_DIRECT[:, 0]] = fr.confidence[:, COCO_TO_SMPL_DIRECT[:, 1]]
                fr = LidarPersons.from_joint_set(fr.sensor_id, fr.t, fr.seq, fr.track_ids, smpl_to_coco(fr.joints),
                                                 conf17, "coco17", fr.centroids, fr.body_pose)
            else:
                rng = np.random.default_rng([seed, 19, fr.seq])
                J = np.array(fr.joints)
                J[rng.random(J.shape[:2]) < 0.2] = np.nan
                fr = dc_replace(fr, joints=J)
        out.append(fr)
    return out


def _max_err_mm(J, G):
    d = np.linalg.norm(np.asarray(J, float) - np.asarray(G, float), axis=-1)
    return 1000.0 * float(np.nanmax(d)) if np.isfinite(d).any() else float("nan")


def max_joint_err_seen_mm(J, G, C):
    """The largest |joint - truth| (mm) over the joints the results report as seen by a sensor (confidence
    > 0); the joints reported unseen (confidence 0: placed by the posed template and the links alone) left out."""
    d = np.linalg.norm(np.asarray(J, float) - np.asarray(G, float), axis=-1)
    d = np.where(np.asarray(C) > 0, d, np.nan)
    return 1000.0 * float(np.nanmax(d)) if np.isfinite(d).any() else float("nan")


def _lidar_input(frames, gt):
    """The LiDAR joints (F, P, 24, 3) metres and confidences (F, P, 24) as the fuser got them, in the
    ground truth's person order (NaN / 0 where a joint or person was not given)."""
    from freecap_core.frames import LidarPersons

    J = np.full(gt.joints.shape, np.nan)
    C = np.zeros(gt.joints.shape[:3])
    col = {int(p): k for k, p in enumerate(gt.person_ids)}
    for fr in frames:
        if isinstance(fr, LidarPersons):
            for k, i in enumerate(fr.track_ids):
                if int(i) in col:
                    J[fr.seq, col[int(i)]] = fr.joints[k]
                    C[fr.seq, col[int(i)]] = np.where(np.all(np.isfinite(fr.joints[k]), -1), fr.confidence[k], 0.0)
    return J, C


def track_age_frames(L, frame: int, person: int, max_gap_frames: int = 5) -> int | None:
    """How many LiDAR frames the person's track had been going at ``frame``: frames since the first one of
    its run of frames in which the LiDAR gave the person (any finite joint in L (F, P, 24, 3)), a run ending where
    two such frames are more than ``max_gap_frames`` apart (the fuser's ``max_gap_s`` at the LiDAR rate); 0 = the
    track's first frame, None where the LiDAR did not give the person in that frame."""
    present = np.isfinite(np.asarray(L, float)[:, person]).all(-1).any(-1)  # (F,)
    if not present[frame]:
        return None
    start = frame
    for f in range(frame - 1, -1, -1):
        if start - f > max_gap_frames:
            break
        if present[f]:
            start = f
    return int(frame - start)


def worst_joint(J, G, L, C, max_gap_frames: int = 5) -> dict:
    """Where the largest joint error of a run is, and what the LiDAR gave there: the frame, person
    (ground-truth column), joint name, the fused error (mm), the LiDAR joint's error (mm, None when
    it was not given) and confidence, the person's share of given joints with confidence below
    0.3 in that frame (an occluded person) and the track's age in frames (:func:`track_age_frames`).
    J, G, L (F, P, 24, 3) metres; C (F, P, 24)."""
    from freecap_core.skeleton import SMPL_JOINT_NAMES

    d = np.linalg.norm(np.asarray(J, float) - G, axis=-1)
    if not np.isfinite(d).any():
        return {}
    f, p, j = np.unravel_index(int(np.nanargmax(d)), d.shape)
    lid = float(np.linalg.norm(L[f, p, j] - G[f, p, j]))
    given = C[f, p] > 0
    return dict(frame=int(f), person=int(p), joint=SMPL_JOINT_NAMES[j], err_mm=round(1000.0 * float(d[f, p, j]), 1),
                lidar_err_mm=round(1000.0 * lid, 1) if np.isfinite(lid) else None,
                lidar_conf=round(float(C[f, p, j]), 3),
                person_low_conf_share=round(float(np.mean(C[f, p, given] < 0.3)), 3) if given.any() else None,
                track_age_frames=track_age_frames(L, int(f), int(p), max_gap_frames))


def _score(method, scene_name, n_cams, gt, res, frames_lidar=None, lidar_input=None):
    from freecap_core import metrics as M
    from freecap_core.fusion import FusionConfig
    from freecap_core.pipeline import results_confidence_to_array, results_to_arrays
    from freecap_core.skeleton import SMPL_JOINT_NAMES

    G = gt.joints
    dt = 1.0 / gt.lidar_hz
    if frames_lidar is not None:  # raw LiDAR joints
        J = frames_lidar
        return dict(method=method, scene=scene_name, cameras=0, j_err_ps_mm=M.j_err_ps_mm(J, G),
                    j_err_pst_mm=M.j_err_pst_mm(J, G), pa_mpjpe_mm=M.pa_mpjpe_mm(J, G), ang_err_deg=float("nan"),
                    accel_err=M.accel_err_mps2(J, G, dt), ik_fit_mm=float("nan"), person_frames_per_s=float("nan"),
                    max_joint_err_mm=_max_err_mm(J, G), max_joint_err_seen_mm=_max_err_mm(J, G),
                    unseen_share=float(np.mean(~np.isfinite(J[..., 0])[np.isfinite(G[..., 0])])))
    J, TH, _ = results_to_arrays(res.results, gt.lidar_t, gt.person_ids)
    C = results_confidence_to_array(res.results, gt.lidar_t, gt.person_ids)
    fit = [p.fit_err_m for r in res.results for p in r.persons]
    gap_frames = int(round(FusionConfig().max_gap_s * gt.lidar_hz))
    worst = worst_joint(J, G, *lidar_input, max_gap_frames=gap_frames) if lidar_input is not None else {}
    if worst:
        worst["fused_conf"] = round(float(C[worst["frame"], worst["person"], SMPL_JOINT_NAMES.index(worst["joint"])]), 3)
        # the sensors the fuser used for that person in that frame (the LiDAR and the cameras it kept)
        t_w, pid = float(gt.lidar_t[worst["frame"]]), int(gt.person_ids[worst["person"]])
        worst["sensors"] = next((list(fr.sensors[k]) for fr in res.fused if abs(fr.t - t_w) <= 1e-3
                                 for k in np.flatnonzero(np.asarray(fr.person_ids) == pid)), [])
    return dict(max_joint_err_at=worst, **dict(
        method=method, scene=scene_name, cameras=n_cams,
        j_err_ps_mm=M.j_err_ps_mm(J, G), j_err_pst_mm=M.j_err_pst_mm(J, G), pa_mpjpe_mm=M.pa_mpjpe_mm(J, G),
        ang_err_deg=M.ang_err_livehps_deg(TH, gt.theta), accel_err=M.accel_err_mps2(J, G, dt),
        ik_fit_mm=1000.0 * float(np.median(fit)) if fit else float("nan"),
        person_frames_per_s=res.person_frames_per_s, max_joint_err_mm=_max_err_mm(J, G),
        max_joint_err_seen_mm=max_joint_err_seen_mm(J, G, C), unseen_share=float(np.mean(C[np.isfinite(J[..., 0])] == 0)),
    ))


WIDE_VALIDATION_PREFIX = "wide_validation_"


def _scene_config(name: str, seconds: float):
    """The scene config of a preset, or of ``wide_validation_K``: the wide distribution's validation scene
    of seed K (:func:`freecap_core.synthetic.wide.wide_scene_config`)."""
    from freecap_core.synthetic import preset_config
    from freecap_core.synthetic.wide import wide_scene_config

    if name.startswith(WIDE_VALIDATION_PREFIX):
        return wide_scene_config(int(name[len(WIDE_VALIDATION_PREFIX):]), "validation")
    return preset_config(name, seconds)


def _scene_seed(name: str, seed: int) -> int:
    """The build seed: a wide scene's own seed (as the noise fit's train scenes), else ``--seed``."""
    return int(name[len(WIDE_VALIDATION_PREFIX):]) if name.startswith(WIDE_VALIDATION_PREFIX) else seed


def _validation_plan(n_scenes: int):
    """The held-out rows: per wide validation scene and LiDAR skeleton (full, COCO-17, 20 % dropped), the
    raw LiDAR, LiDAR only and calibration-free with all the scene's cameras."""
    plan = []
    for k in range(n_scenes):
        s = f"{WIDE_VALIDATION_PREFIX}{k}"
        for part in ("base", "coco17", "drop20"):
            plan.append(("lidar_raw", s, "raw" if part == "base" else part + ":raw", (), False))
            plan.append(("lidar_only", s, part, (), False))
            plan.append(("freecap_all_cams", s, part, None, False))
    return plan


def _plan(quick: bool, scenes):
    """(method, scene variant, camera subset or None, use oracle) runs."""
    plan = []
    for s in scenes:
        plan.append(("lidar_raw", s, "raw", (), False))
        plan.append(("lidar_only", s, "base", (), False))
        plan.append(("calibration_based", s, "base", None, True))
        if s == scenes[0]:
            plan.append(("freecap_1cam", s, "base", 1, False))
            plan.append(("freecap_2cam", s, "base", 2, False))
        plan.append(("freecap_4cam", s, "base", None, False))
        if s == scenes[0]:
            plan.append(("freecap_bad_cam", s, "bad", None, False))
            plan.append(("freecap_novel_view", s, "nv", None, False))
    for part in ("coco17", "drop20"):  # partial LiDAR skeletons, on the main scene
        plan.append(("lidar_raw", scenes[0], part + ":raw", (), False))
        plan.append(("lidar_only", scenes[0], part, (), False))
        plan.append(("calibration_based", scenes[0], part, None, True))
        plan.append(("freecap_4cam", scenes[0], part, None, False))
    return plan


def run(args) -> int:
    from freecap_core.pipeline import PipelineConfig, oracle_factory, run_offline
    from freecap_core.synthetic import build_scene

    seconds = args.seconds or (QUICK_SECONDS if args.quick else DEFAULT_SECONDS)
    if args.fit_hinge_limits is not None:
        limits = fit_stand_in_hinges(args.fit_hinge_limits, args.seconds or DEFAULT_SECONDS)
        print(json.dumps({"split": "wide train", "scenes": args.fit_hinge_limits, "hinge_limits_deg": limits}))
        return 0
    if args.fit_joint_accel is not None:
        scale, (speeds, by_speed), rel, (rspeeds, rel_by_speed) = fit_stand_in_joint_accel(
            args.fit_joint_accel, args.seconds or DEFAULT_SECONDS)
        print(json.dumps({"split": "wide train", "scenes": args.fit_joint_accel, "joint_accel_scale_mps2": scale,
                          "joint_accel_scale_by_speed": {"speeds_mps": speeds, "scales_mps2": by_speed},
                          "relative_accel_scale_mps2": rel,
                          "relative_accel_scale_by_speed": {"speeds_mps": rspeeds, "scales_mps2": rel_by_speed}}))
        return 0
    if args.fit_lidar_noise is not None:
        table, factor, tau = fit_stand_in_noise(args.fit_lidar_noise, args.seconds or DEFAULT_SECONDS)
        print(json.dumps({"split": "wide train", "scenes": args.fit_lidar_noise, "table": table,
                          "occlusion_factor": factor, "noise_correlation_time_s": tau}))
        return 0
    scenes = args.scenes.split(",") if args.scenes else (["ten_people_4cams"] if args.quick else ["ten_people_4cams", "mixed5"])
    plan = _validation_plan(args.validation_scenes) if args.split == "validation" else _plan(args.quick, scenes)
    built: dict = {}
    rows = []
    matching = None
    if args.refit_budget_ms is not None:
        from freecap_core.matching import MatchingConfig, refit_steps_for_ms

        matching = MatchingConfig(refit_steps_per_frame=refit_steps_for_ms(args.refit_budget_ms))
    t_start = time.time()
    for i, (method, sname, variant, cams, oracle) in enumerate(plan):
        raw = variant.endswith("raw")
        variant = variant.split(":")[0] if variant != "raw" else "base"
        key = (sname, variant)
        if key not in built:
            if variant in ("coco17", "drop20"):
                scene, frames = built[(sname, "base")] if (sname, "base") in built else (None, None)
                if scene is None:
                    scene = build_scene(_scene_config(sname, seconds), seed=_scene_seed(sname, args.seed),
                                        seconds=seconds)
                    frames = list(scene.iter_frames())
                built[key] = (scene, _partial_lidar(frames, variant, args.seed))
            else:
                cfg = _scene_config(sname, seconds)
                if variant == "nv":
                    cfg = _novel_view(cfg)
                elif variant == "bad":
                    cfg = _bad_cam(cfg)
                scene = build_scene(cfg, seed=_scene_seed(sname, args.seed), seconds=seconds)
                built[key] = (scene, list(scene.iter_frames()))
        scene, frames = built[key]
        gt = scene.ground_truth
        ids = list(gt.cameras)
        if isinstance(cams, int):
            cams = tuple(ids[:cams])
        n_cams = len(ids) if cams is None else len(cams)
        label = f"[{i + 1}/{len(plan)}] {method:<20s} {sname:<22s}"
        print(f"{label} ...", file=sys.stderr, flush=True)
        t0 = time.time()
        suffix = {"nv": "+novel_view", "bad": "+bad_cam", "coco17": "+coco17", "drop20": "+drop20"}.get(variant, "")
        if raw:
            row = _score(method, sname + suffix, 0, gt, None, frames_lidar=_lidar_input(frames, gt)[0])
        else:
            last = [0.0]

            def progress(t, label=label, last=last):
                if time.time() - last[0] > 2.0:
                    last[0] = time.time()
                    frac = min(1.0, t / max(seconds, 1e-9))
                    bar = "#" * int(30 * frac)
                    print(f"\r{label} [{bar:<30s}] {100 * frac:3.0f}%", end="", file=sys.stderr, flush=True)

            res = run_offline(frames, config=PipelineConfig(cameras=cams, matching=matching),
                              matcher_factory=oracle_factory(gt) if oracle else None, progress=progress)
            row = _score(method, sname + suffix, n_cams, gt, res, lidar_input=_lidar_input(frames, gt))
            print("", file=sys.stderr)
        row["seconds"] = seconds
        rows.append(row)
        print(f"{label} done in {time.time() - t0:5.1f} s  J Err (PS) {row['j_err_ps_mm']:.1f} mm", file=sys.stderr, flush=True)
    print(f"total {time.time() - t_start:.0f} s", file=sys.stderr)
    if args.json:
        print(json.dumps({"rows": [{k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in r.items()}
                                   for r in rows]}))
    else:
        print(format_table(rows))
        print("\nlargest joint error of each row: where, and what the LiDAR gave there")
        for r in rows:
            w = r.get("max_joint_err_at") or {}
            if w:
                print(f"  {r['method']:<20s} {r['scene']:<28s} frame {w['frame']:3d} person {w['person']:2d} "
                      f"{w['joint']:<14s} {w['err_mm']:6.0f} mm; LiDAR {w['lidar_err_mm'] or float('nan'):5.0f} mm "
                      f"at confidence {w['lidar_conf']:.2f}, person's low-confidence share "
                      f"{w['person_low_conf_share'] if w['person_low_conf_share'] is not None else float('nan'):.2f}; "
                      f"reported at confidence {w.get('fused_conf', float('nan')):.2f}; track age "
                      f"{w.get('track_age_frames')} frames; sensors {'+'.join(w.get('sensors') or []) or '-'}")
    return 0


def format_table(rows) -> str:
    head = ("method", "scene", "cams", "J Err PS", "J Err PST", "PA-MPJPE", "Ang Err", "Accel Err", "IK fit", "max err",
            "max seen", "unseen", "pf/s")
    row_fmt = "{:<20s} {:<28s} {:>4s} {:>9s} {:>9s} {:>9s} {:>8s} {:>9s} {:>7s} {:>8s} {:>8s} {:>6s} {:>6s}"
    lines = [row_fmt.format(*head), row_fmt.format("", "", "", "mm", "mm", "mm", "deg", "m/s^2", "mm", "mm", "mm", "%",
                                                   "")]

    def f(v, d=1):
        return "-" if v is None or not np.isfinite(v) else f"{v:.{d}f}"

    for r in rows:
        lines.append(row_fmt.format(
            r["method"], r["scene"], str(r["cameras"]), f(r["j_err_ps_mm"]), f(r["j_err_pst_mm"]), f(r["pa_mpjpe_mm"]),
            f(r["ang_err_deg"], 2), f(r["accel_err"], 2), f(r["ik_fit_mm"]), f(r.get("max_joint_err_mm"), 0),
            f(r.get("max_joint_err_seen_mm"), 0), f(100.0 * r["unseen_share"] if r.get("unseen_share") is not None
                                                     else None, 1), f(r["person_frames_per_s"], 0)))
    return "\n".join(lines)
