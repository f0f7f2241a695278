"""``freecap bench matching``: cross-sensor matching and camera pose on synthetic scenes (paper Table 3).

For every (method, scene) it streams the scene's LiDAR persons frames and camera keypoints
frames through one :class:`~freecap_core.matching.CameraMatcher` per camera, in capture order,
and scores every camera frame after a 1 s warm-up against the scene's ground truth:

- ``accuracy`` (%): correct matches / detections of people the LiDAR reported in the sweeps within
  0.15 s of the frame (a detection left unmatched counts as a miss; a correct match of a person the
  LiDAR last reported a little earlier counts on both sides);
- ``false_matches`` (%): wrong matches / all matches emitted (a match to a false-positive
  detection or to the wrong track);
- ``fps``: camera frames processed per second of ``process()`` CPU time (``time.process_time``,
  OpenCV limited to one thread: one core; CPU time rather than wall time so that other load on a
  shared machine does not count), frames after the warm-up (steady state for the full method,
  including its periodic clock/focal refits);
- ``rot_err_deg`` / ``center_err_cm``: medians over frames with a pose; ``center_err_static_cm`` and
  ``center_err_moving_cm`` split by camera trajectory; ``focal_err_pct``: |f - f_true| / f_true
  at the end, for cameras that report no K; ``offset_err_ms``: |offset - true| at the end, max over
  cameras; ``reacquire_s`` (blackout scene): time from people reappearing to the first "ok" frame;
  ``fps_all_frames``: camera frames per CPU-second of ``process()`` over EVERY frame (acquisition and
  refits included; CPU time is measured here only, the matcher never reads a clock);
  ``max_call_ms``: the longest ``process()`` call (CPU ms) over every frame; ``max_estimate_ms``: the longest
  ``estimate()`` part of a call (the live matcher publishes the estimate, then does the deferred refit slice,
  ``finish()``; the bench finishes every call at once, so when a live matcher is behind and its ``estimate()`` must
  first finish the previous frame's slice, a live estimate can wait up to ``max_call_ms``); ``max_call_ms_steady`` /
  ``refit_call_ms_max``: the same after the warm-up, of all calls and of calls that did clock/focal refit work (the refits are sliced, ``refit_steps_per_frame``);
  ``refit_steps_call_max``: the most refit steps (one window frame's LM pose each) done in one call;
  ``search_units_call_max``: the most counted search work in one call over every frame
  (``MatcherState.search_units_last``, in units of one SQPnP solve): deterministic, unlike ``max_call_ms``,
  to compare with the per-call budget ``SearchConfig.steps_per_frame`` (refit slices, the flip check and the
  static pool's fit are not counted in it);
- ``status_ok_wrong_pct``: frames reported ``ok`` whose rotation error exceeds 5 deg, % of ``ok`` frames (a
  confident wrong pose); ``ambiguous_pct``: frames reported ``ambiguous``, % of scored frames;
  ``conf_bins``: [matches, right] per match-confidence bin (:data:`CONF_BINS`), the reliability table;
  ``cov_cover_pct``: frames with a pose covariance whose rotation error is within 2 sigma of its least certain
  axis (the bound ``ok`` holds against 5 deg), % (~95 or more when the reported uncertainty is honest);
  ``cov_ellipsoid_pct``: those whose true rotation lies inside the covariance's 95 % ellipsoid, % (its shape);
- ``acquire_frames_median`` / ``_max`` (per camera, from its first frame with people, that one counted 1, to its
  first ``ok`` estimate, every frame, no warm-up left out; ``acquire_frames_by_camera``), ``acquire_s_median`` (the
  same in camera seconds), ``fusable_frames_median`` (to the first estimate :func:`~freecap_core.fusion.fusable`
  takes), ``cameras_never_ok``: the acquisition's length, counted (deterministic).

The "blackout" scene blanks every camera frame (no detections) for 2 s from t = 3 s: the
camera pointed away. Ablations (P, P&T, KP, KPs, P&K) are per-frame methods without clock or focal
estimation; to bound the run time they process every ``stride``-th camera frame. ``--json``
prints exactly ``{"rows": [...]}`` on stdout; progress goes to stderr.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, replace

import numpy as np

from freecap_core.frames import CameraKeypoints, LidarPersons
from freecap_core.fusion import fusable
from freecap_core.geometry import angle_between_deg
from freecap_core.matching import (
    CHI2_3_95,
    METHODS,
    CameraMatcher,
    MatchingConfig,
    refit_steps_for_ms,
    rotation_error_mahalanobis,
    rotation_sigma_deg,
)

WARMUP_S = 1.0
BLACKOUT = (3.0, 5.0)
CONF_BINS = (0.0, 0.5, 0.9, 0.99, 1.0001)  # the reliability table's confidence bins [lo, hi)
WRONG_DEG = 5.0  # a pose reported ok with a larger rotation error is a confident wrong pose
FOCAL_FLOOR_PCT = 1.5  # issue 18: the focal length without K within FOCAL_TARGET_PCT wherever the floor is within this
FOCAL_TARGET_PCT = 3.0


def scene_specs(quick: bool):
    """(name, SceneConfig, seconds, options) of the benchmark scenes."""
    from freecap_core.synthetic import CameraSpec, SceneConfig, make_intrinsics, preset_config

    secs = 5.0 if quick else 8.0

    def cam(cid, **kw):
        w, h = kw.pop("size", (1280, 720))
        return CameraSpec(camera_id=cid, intrinsics=make_intrinsics(w, h, kw.pop("f", 0.75)), **kw)

    scenes = [
        ("people2", SceneConfig(name="people2", num_people=2, area_center_m=(8.0, 0.0), area_size_m=(6.0, 6.0),
                                cameras=[cam("static0", distance_m=7.0, azimuth_deg=20.0),
                                         cam("orbit0", trajectory="orbit", distance_m=7.0, azimuth_deg=-60.0)]),
         secs, {}),
        ("people5", preset_config("mixed5", secs), secs, {}),
        ("people10", preset_config("ten_people_4cams", secs), secs, {}),
        ("people20", preset_config("crowd20", secs), secs, {}),
        ("sync_crowd", preset_config("sync_crowd", secs), secs, {}),
        ("no_K", SceneConfig(name="no_K", num_people=6, area_center_m=(9.0, 0.0), area_size_m=(8.0, 8.0),
                             cameras=[cam("static_noK", reports_K=False, f=0.6, azimuth_deg=10.0),
                                      cam("orbit_noK", reports_K=False, f=1.1, size=(1920, 1080),
                                          trajectory="orbit", azimuth_deg=-70.0)]),
         secs, {}),
        ("offset", SceneConfig(name="offset", num_people=6, area_center_m=(9.0, 0.0), area_size_m=(8.0, 8.0),
                               cameras=[cam("static_p250", clock_offset_s=0.25, azimuth_deg=15.0),
                                        cam("handheld_m200", clock_offset_s=-0.2, trajectory="handheld",
                                            azimuth_deg=-45.0, distance_m=7.0)]),
         secs, {}),
        ("blackout", SceneConfig(name="blackout", num_people=5, area_center_m=(9.0, 0.0), area_size_m=(8.0, 8.0),
                                 cameras=[cam("static0", azimuth_deg=15.0),
                                          cam("orbit0", trajectory="orbit", azimuth_deg=-50.0)]),
         max(secs, 7.0), {"blackout": BLACKOUT}),
    ]
    if quick:
        keep = {"people5", "people10", "sync_crowd", "no_K", "blackout"}
        scenes = [s for s in scenes if s[0] in keep]
        scenes = [(n, replace(c, cameras=c.cameras[:2]), s, o) for n, c, s, o in scenes]
    return scenes


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def benchmark_scene(name: str, seed: int, quick: bool = False):
    """Build benchmark scene ``name`` (see :func:`scene_specs`) for ``seed`` -> (scene, options); options holds
    ``"blackout": (t0, t1)`` (LiDAR clock, s) for the blackout scene. For tests that pin a benchmark case."""
    from freecap_core.synthetic import build_scene

    for n, cfg, secs, opts in scene_specs(quick):
        if n == name:
            return build_scene(cfg, seed=seed, seconds=secs), dict(opts)
    raise KeyError(f"no benchmark scene {name!r}")


def _pose_errors(R, t, R_true, t_true) -> tuple[float, float]:
    """Rotation error (deg) and camera-centre error (cm) of the pose (R world->camera, t metres) against the truth."""
    return angle_between_deg(R, R_true), float(np.linalg.norm(-R.T @ t + R_true.T @ t_true)) * 100



@dataclass
class _Acquisition:
    """One camera's acquisition, counted: its frames since its first with people (that one = 1) and that frame's
    camera time (s), the frames and camera seconds to its first ``ok`` estimate, the frames to its first fusable one
    (:func:`~freecap_core.fusion.fusable`); None: not yet."""

    frames: int = 0
    t_first: float | None = None
    ok_frames: int | None = None
    ok_s: float | None = None
    fusable_frames: int | None = None


def evaluate(scene, method: str, *, stride: int = 1, blackout=None, config: MatchingConfig | None = None,
             faults=None, fault_seed: int = 0) -> dict:
    """Run one method over every camera of a built scene; returns the row (without method/scene names).
    ``faults``: :class:`~freecap_core.synthetic.wide.DetectorFaults` applied to every camera frame."""
    gt = scene.ground_truth
    cfg = config or MatchingConfig(method=method)
    matchers = {c.camera_id: CameraMatcher(c.camera_id, cfg) for c in scene.cameras}
    lidar_present: list[tuple[float, set]] = []
    correct = wrong = total = 0
    rot, cen_static, cen_moving = [], [], []
    cen_by_camera: dict[str, list] = {cid: [] for cid in matchers}  # centre errors (cm) per camera
    proc_t, proc_n = 0.0, 0
    reacq = []
    seen_after_blackout: dict[str, float | None] = {cid: None for cid in matchers}
    counters = {cid: 0 for cid in matchers}
    max_call = refit_call = 0.0
    refit_steps = 0
    all_t, all_n, all_max = 0.0, 0, 0.0  # every frame, warm-up (acquisition) included
    est_max = 0.0  # the longest estimate() of a call: what the estimate waits for (finish() runs after it)
    units_max = 0  # the most counted search work in one call (MatcherState.search_units_last), every frame
    n_scored = n_ok = n_ok_wrong = n_amb = 0
    # frames with a pose covariance; of them, the rotation error within 2 sigma (least certain axis), and the true
    # rotation inside the covariance's 95 % ellipsoid
    n_cov = n_covered = n_ellipsoid = 0
    conf_n = np.zeros(len(CONF_BINS) - 1, np.int64)
    conf_right = np.zeros(len(CONF_BINS) - 1, np.int64)
    acq = {cid: _Acquisition() for cid in matchers}
    for f in scene.iter_frames():
        if isinstance(f, LidarPersons):
            lidar_present.append((f.t, set(f.track_ids.tolist())))
            for m in matchers.values():
                m.add_lidar(f)
            continue
        if not isinstance(f, CameraKeypoints):
            continue
        cid = f.camera_id
        counters[cid] += 1
        if stride > 1 and counters[cid] % stride:
            continue
        ct = gt.cameras[cid]
        t_l = float(ct.t_lidar[f.seq])
        blank = blackout is not None and blackout[0] <= t_l < blackout[1]
        if blank:
            f = CameraKeypoints(f.camera_id, f.t, f.seq, f.image_size, np.zeros((0, 17, 2)), np.zeros((0, 17)), K=f.K)
        pid = ct.detection_persons(f.seq)
        if faults is not None:
            from freecap_core.synthetic.wide import apply_faults

            f, pid = apply_faults(f, pid, faults, fault_seed)
            if f is None:  # a missed frame: it never arrives
                continue
        t0 = time.process_time()
        est = matchers[cid].estimate(f)
        t_est = time.process_time() - t0
        matchers[cid].finish()  # process() = estimate() + finish(): the call as a whole is timed as before
        dt = time.process_time() - t0
        all_t += dt
        all_n += 1
        all_max = max(all_max, dt)
        est_max = max(est_max, t_est)
        units_max = max(units_max, int(matchers[cid].state.search_units_last))
        a = acq[cid]
        if a.t_first is None and f.num_detections > 0:
            a.t_first = f.t
        if a.t_first is not None:
            a.frames += 1
            if a.ok_frames is None and est.status == "ok" and est.has_pose:
                a.ok_frames, a.ok_s = a.frames, float(f.t - a.t_first)
            if a.fusable_frames is None and fusable(est):
                a.fusable_frames = a.frames
        if t_l < ct.t_lidar[0] + WARMUP_S:
            continue
        proc_t += dt
        proc_n += 1
        max_call = max(max_call, dt)
        steps = matchers[cid].state.refit_steps_last
        if steps:
            refit_call = max(refit_call, dt)
            refit_steps = max(refit_steps, steps)
        if blank:
            continue
        # people the LiDAR reported around this instant (the sweeps bracketing t_l)
        near = set()
        for tl, ids in lidar_present[-3:]:
            if abs(tl - t_l) <= 0.15:
                near |= ids
        ok = np.zeros(len(pid), bool)
        for (lid, d), c in zip(est.matches, est.match_confidence):
            b = int(np.searchsorted(CONF_BINS, c, side="right")) - 1
            conf_n[b] += 1
            if pid[d] == lid:
                ok[d] = True
                conf_right[b] += 1
            else:
                wrong += 1
        n_scored += 1
        n_amb += est.status == "ambiguous"
        correct += int(ok.sum())
        # truth: detections of people the LiDAR reported in the sweeps within 0.15 s, plus correct
        # matches of people it reported a little earlier (a one-sweep LiDAR dropout held over)
        total += int((ok | np.isin(pid, list(near))).sum()) if near else int(ok.sum())
        if blackout is not None and t_l >= blackout[1] and seen_after_blackout[cid] is None and est.status == "ok":
            seen_after_blackout[cid] = t_l - blackout[1]
        if est.R_cam_from_world is not None:
            R, t = ct.R_cam_from_world[f.seq], ct.t_cam_from_world[f.seq]
            r_err, c_err = _pose_errors(est.R_cam_from_world, est.t_cam_from_world, R, t)
            rot.append(r_err)
            if est.pose_cov is not None:
                n_cov += 1
                n_covered += r_err <= 2 * rotation_sigma_deg(est.pose_cov)
                n_ellipsoid += rotation_error_mahalanobis(est.R_cam_from_world, R, est.pose_cov) <= CHI2_3_95
            if est.status == "ok":
                n_ok += 1
                n_ok_wrong += r_err > WRONG_DEG
            (cen_static if ct.trajectory == "static" else cen_moving).append(c_err)
            cen_by_camera[cid].append(c_err)
    if blackout is not None:
        reacq = [v if v is not None else float("inf") for v in seen_after_blackout.values()]
    focal, offset = [], []
    focal_by_camera: dict[str, float] = {}
    for cid, m in matchers.items():
        ct = gt.cameras[cid]
        if not ct.reports_K and method == "P&T&K":
            focal.append(abs(m.state.focal_px / ct.K[0, 0] - 1) * 100)
            focal_by_camera[cid] = round(float(focal[-1]), 2)
        if method == "P&T&K":
            offset.append(abs(m.clock_offset_s - ct.clock_offset_s) * 1000)

    def med(v):
        return round(float(np.median(v)), 3) if v else None

    acq_frames = [a.ok_frames for a in acq.values() if a.ok_frames is not None]
    acq_s = [a.ok_s for a in acq.values() if a.ok_s is not None]
    fus_frames = [a.fusable_frames for a in acq.values() if a.fusable_frames is not None]

    return {
        "persons": int(len(gt.person_ids)), "cameras": len(matchers),
        "accuracy": round(100.0 * correct / max(total, 1), 2),
        "false_matches": round(100.0 * wrong / max(correct + wrong, 1), 3),
        "fps": round(proc_n / proc_t, 1) if proc_t > 0 else None,
        "rot_err_deg": med(rot), "center_err_cm": med(cen_static + cen_moving),
        "center_err_static_cm": med(cen_static), "center_err_moving_cm": med(cen_moving),
        "center_err_by_camera": {cid: med(v) for cid, v in cen_by_camera.items()},
        "focal_err_pct": round(max(focal), 2) if focal else None, "focal_err_by_camera": focal_by_camera,
        "offset_err_ms": round(max(offset), 1) if offset else None,
        "reacquire_s": round(max(reacq), 3) if reacq else None,
        "acquire_frames_by_camera": {cid: a.ok_frames for cid, a in acq.items()},
        "acquire_frames_median": med(acq_frames), "acquire_frames_max": max(acq_frames) if acq_frames else None,
        "acquire_s_median": med(acq_s), "fusable_frames_median": med(fus_frames),
        "cameras_never_ok": sum(a.t_first is not None and a.ok_frames is None for a in acq.values()),  # saw people
        "fps_all_frames": round(all_n / all_t, 1) if all_t > 0 else None, "frames_all": all_n,
        "max_call_ms": round(1e3 * all_max, 2), "max_estimate_ms": round(1e3 * est_max, 2),
        "max_call_ms_steady": round(1e3 * max_call, 2),
        "refit_call_ms_max": round(1e3 * refit_call, 2),
        "refit_steps_call_max": refit_steps, "search_units_call_max": units_max,
        "status_ok_wrong_pct": round(100.0 * n_ok_wrong / max(n_ok, 1), 3),
        "ambiguous_pct": round(100.0 * n_amb / max(n_scored, 1), 2),
        "cov_cover_pct": round(100.0 * n_covered / n_cov, 2) if n_cov else None,
        "cov_ellipsoid_pct": round(100.0 * n_ellipsoid / n_cov, 2) if n_cov else None,
        "cov_frames": n_cov, "cov_covered_frames": n_covered, "cov_ellipsoid_frames": n_ellipsoid,
        "conf_bins": [[int(a), int(b)] for a, b in zip(conf_n, conf_right)],
        "frames": proc_n, "correct": correct, "wrong": wrong, "truth": total,
        "ok_frames": n_ok, "ok_wrong_frames": n_ok_wrong, "scored_frames": n_scored, "ambiguous_frames": n_amb,
    }


def timing_sweep(counts, *, seconds: float, seed: int = 0, repeats: int = 2,
                 config: MatchingConfig | None = None) -> list[dict]:
    """CPU ms per tracked camera frame of the full method (median over frames without a proposal search or
    clock/focal refit work), of one full proposal search (all pairs, no body-pose term), of one refit run to
    completion (``refit_ms``: the work, time-sliced over frames in the live matcher) and the median of the
    calls that carried refit slices (``refit_call_ms``), vs people.

    Each scene is streamed ``repeats`` times and the smallest median is reported (CPU time still grows
    with other load on a shared machine: caches, memory bandwidth, hyper-threads); ``ms_per_frame_runs``
    holds every run's median. Over EVERY frame of the stream (acquisition and refits included): ``max_call_ms``,
    the longest call, and ``fps_all_frames``, frames per CPU-second (the run with the lower total CPU time; every
    run does the same work: the matcher counts work, never time), each run's in ``max_call_ms_runs`` /
    ``fps_all_frames_runs``."""
    from freecap_core.synthetic import CameraSpec, SceneConfig, build_scene, make_intrinsics

    rows = []
    for n in counts:
        cfg = SceneConfig(name=f"sweep{n}", num_people=n, motion_mix=(("walk", 0.5), ("wave", 0.25), ("dance", 0.25)),
                          area_center_m=(10.0, 0.0), area_size_m=(9.0, 9.0),
                          cameras=[CameraSpec("cam0", make_intrinsics(1920, 1080, 0.7), distance_m=11.0,
                                              miss_rate=0.0, fp_rate=0.0)])
        scene = build_scene(cfg, seed=seed, seconds=seconds)
        runs = [_time_stream(scene, config) for _ in range(max(1, repeats))]
        med = [float(np.median(r[0])) if r[0] else None for r in runs]
        ok = [v for v in med if v is not None]
        search = [float(np.median(r[1])) for r in runs if r[1]]
        refit = [float(np.median(r[2])) for r in runs if r[2]]
        refit_call = [float(np.median(r[3])) for r in runs if r[3]]
        best = min(ok) if ok else None
        fps_all = [len(r[4]) / sum(r[4]) if sum(r[4]) > 0 else None for r in runs]
        max_call = [1e3 * max(r[4]) if r[4] else None for r in runs]
        k_best = int(np.argmax([v or 0.0 for v in fps_all]))
        rows.append({"persons": n, "ms_per_frame": round(1e3 * best, 3) if best else None,
                     "fps": round(1.0 / best, 1) if best else None,
                     "ms_per_frame_runs": [round(1e3 * v, 3) if v else None for v in med],
                     "fps_all_frames": round(fps_all[k_best], 1) if fps_all[k_best] else None,
                     "max_call_ms": round(max_call[k_best], 2) if max_call[k_best] else None,
                     "fps_all_frames_runs": [round(v, 1) if v else None for v in fps_all],
                     "max_call_ms_runs": [round(v, 2) if v else None for v in max_call],
                     "full_search_ms": round(1e3 * min(search), 2) if search else None,
                     "refit_ms": round(1e3 * min(refit), 1) if refit else None,
                     "refit_call_ms": round(1e3 * min(refit_call), 2) if refit_call else None,
                     "detections": int(np.median([len(scene.camera_frame("cam0", i).keypoints) for i in range(5)]))})
        _progress(f"  timing {n:2d} people: {rows[-1]}")
    return rows


def _time_stream(scene, config=None):
    """Stream one timing scene through a fresh matcher -> CPU seconds of (tracked frames, full searches, refits
    run to completion, calls carrying refit slices, every call). A tracked frame is one with a fitted pose (status
    ok or ambiguous)."""
    from freecap_core.bodypose import camera_pcm_keypoints
    from freecap_core.matching import person_sizes
    from freecap_core.timesync import run_steps

    m = CameraMatcher("cam0", config)
    times, search, refit, refit_call, calls = [], [], [], [], []
    last = None
    for f in scene.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
        elif isinstance(f, CameraKeypoints):
            n_search, n_refit = m.state.searches, m.state.refits
            t0 = time.process_time()
            est = m.process(f)
            dt = time.process_time() - t0
            calls.append(dt)
            st = m.state
            if f.t > WARMUP_S and est.status in ("ok", "ambiguous"):
                last = (f, est.K)
                if st.searches == n_search and st.refits == n_refit and not st.refit_steps_last:
                    times.append(dt)
                elif st.refit_steps_last and st.searches == n_search:
                    refit_call.append(dt)
            if f.t > WARMUP_S and len(search) < 5 and len(m.lidar_buffer):
                lids, X3, w3 = m.lidar_people_at(f.t)
                x2, w2 = camera_pcm_keypoints(f.keypoints, f.scores)
                K = est.K
                t0 = time.process_time()
                m.opt_match(X3, w3, x2, w2, person_sizes(x2, w2), K)
                search.append(time.process_time() - t0)
    for _ in range(3 if last is not None else 0):  # a tracked-frame refit run to completion (not applied)
        t0 = time.process_time()
        r = m.start_refit(last[0], last[1], coarse=False)
        if r is not None:
            run_steps(r.steps)
            refit.append(time.process_time() - t0)
    return times, search, refit, refit_call, calls


def _selected_scenes(args) -> list:
    """The benchmark scenes (quick or full), narrowed to ``--scenes`` when given."""
    scenes = scene_specs(bool(args.quick))
    if args.scenes:
        want = set(args.scenes.split(","))
        scenes = [s for s in scenes if s[0] in want]
    return scenes


def _budget(args) -> dict:
    """MatchingConfig keyword for ``--refit-steps`` / ``--refit-budget-ms`` (empty: the config's default). A ms
    budget maps to steps at the nominal step cost (``refit_steps_for_ms``): every run is deterministic."""
    if getattr(args, "refit_steps", None) is not None:
        return {"refit_steps_per_frame": args.refit_steps}
    if args.refit_budget_ms is None:
        return {}
    return {"refit_steps_per_frame": refit_steps_for_ms(args.refit_budget_ms)}


CAUSAL_CHECKPOINT_S = 0.5  # the causal floor refits its all-frames-so-far fits every this many seconds of LiDAR time


def pose_floor(scene, *, blackout=None, min_score: float = 0.3, loss: str = "huber",
               causal: bool = False) -> list[dict]:
    """What camera pose the scene's keypoints allow at best: each camera's pose fitted with the true person
    pairs and the true clock (the matcher knows neither), on the matcher's 15 PCM points (LiDAR joints
    interpolated to each camera frame's true LiDAR time; points of score >= ``min_score`` on both sides).

    Two floors per camera. The main one has the matcher's unknowns: a camera that reports no K has its focal
    length (fx = fy, principal point held) estimated in the same fit -- the matcher must estimate it too, and a
    focal error moves the centre along the optical axis, which a fit with the true K never pays for. The
    ``*_known_K`` floor is fitted with the true K (the same as the main one for a camera that reports K).

    A static camera: one pose -- and, without K, one focal length -- fitted offline to every frame of the
    scene (a causal estimator has less); a moving camera: one pose per frame (without K: one focal length
    shared by all its frames, in one joint fit), median over the frames after the warm-up. ``loss``: the
    scipy ``least_squares`` loss (scale 5 px); every fit starts from the truth.
    -> one row per camera: camera, trajectory, reports_K, frames, points, rot_err_deg, center_err_cm,
    focal_err_pct (the floor's own focal error %, None with K), rot_err_known_K_deg, center_err_known_K_cm.

    ``causal``: the floor of a live estimator, which at a camera frame has only what has arrived by then (the
    offline floor above uses every frame of the scene and LiDAR sweeps after each frame). Each frame's LiDAR
    joints are the live buffer's answer when the frame arrives -- extrapolated from the last two sweeps, as the
    matcher's are -- and the fits that pool frames (a static camera's pose, a focal length without K) use the
    frames up to the time they are scored: refitted every :data:`CAUSAL_CHECKPOINT_S` of LiDAR time from the
    camera's first frame on, each fit scored at its checkpoint (static) or on the frames up to the next
    checkpoint (a moving camera's per-frame poses under that focal length); medians over the frames (checkpoints)
    after the warm-up. It is a floor for a causal estimator that does not revisit a frame's joints; the matcher's
    static pool does (``StaticPool.reinterpolate``), so its static cameras can beat it. Same row keys."""
    from scipy.optimize import least_squares

    from freecap_core.bodypose import camera_pcm_keypoints, lidar_pcm_joints
    from freecap_core.geometry import opencv_matrix_to_rvec, opencv_rvec_to_matrix, project_pinhole
    from freecap_core.timesync import LidarBuffer

    gt = scene.ground_truth
    buf = LidarBuffer(horizon_s=1e6, reduce=lidar_pcm_joints)
    frames: dict[str, list] = {}
    live: dict[tuple[str, int], tuple] = {}  # causal: (camera, seq) -> the buffer's answer when the frame arrived
    for f in scene.iter_frames():
        if isinstance(f, LidarPersons):
            buf.push(f.t, f.track_ids, f.joints, f.confidence)
        elif isinstance(f, CameraKeypoints):
            frames.setdefault(f.camera_id, []).append(f)
            if causal:
                live[(f.camera_id, f.seq)] = buf.at(float(gt.cameras[f.camera_id].t_lidar[f.seq]))

    def pairs(cid, f):
        ct = gt.cameras[cid]
        t_l = float(ct.t_lidar[f.seq])
        if blackout is not None and blackout[0] <= t_l < blackout[1]:
            return None
        ids, X3, w3 = live[(cid, f.seq)] if causal else buf.at(t_l)
        x2, w2 = camera_pcm_keypoints(f.keypoints, f.scores)
        pid = ct.detection_persons(f.seq)
        Xs, xs = [], []
        for d, p in enumerate(pid):
            k = np.flatnonzero(ids == p)
            if len(k):
                ok = (w3[k[0]] >= min_score) & (w2[d] >= min_score) & np.isfinite(X3[k[0]]).all(-1)
                Xs.append(X3[k[0]][ok])
                xs.append(x2[d][ok])
        return (np.concatenate(Xs), np.concatenate(xs)) if Xs else None

    def with_focal(K, fk):
        return np.array([[fk, 0, K[0, 2]], [0, fk, K[1, 2]], [0, 0, 1]])

    def fit_pose(X, x, K, R, t, free_f):
        """One pose (and, with ``free_f``, the focal length) fitted to the pairs X (n, 3) world, x (n, 2) px
        -> (R, t, f or None)."""

        def res(q):
            r = (project_pinhole(X, opencv_rvec_to_matrix(q[:3]), q[3:6], with_focal(K, q[6] if free_f else K[0, 0]))
                 - x).ravel()
            return np.nan_to_num(r, nan=1e3)  # a point behind the camera (NaN projection): a large residual

        q0 = np.concatenate([opencv_matrix_to_rvec(R), t] + ([[K[0, 0]]] if free_f else []))
        q = least_squares(res, q0, loss=loss, f_scale=5.0, x_scale="jac").x
        return opencv_rvec_to_matrix(q[:3]), q[3:6], (q[6] if free_f else None)

    if causal:
        return _causal_floor_rows(gt, frames, pairs, fit_pose)
    rows = []
    for cid, fr in frames.items():
        ct = gt.cameras[cid]
        data = [(f.seq, pairs(cid, f)) for f in fr if ct.t_lidar[f.seq] >= ct.t_lidar[0] + WARMUP_S
                or ct.trajectory == "static"]
        data = [(seq, d) for seq, d in data if d is not None and len(d[0]) >= 6]
        if not data:
            continue
        row = {"camera": cid, "trajectory": ct.trajectory, "reports_K": bool(ct.reports_K), "frames": len(data),
               "points": int(sum(len(d[0]) for _, d in data)), "focal_err_pct": None}
        if ct.trajectory == "static":  # one pose for every frame
            fit_data = [(np.concatenate([d[0] for _, d in data]), np.concatenate([d[1] for _, d in data]))]
            R_true, t_true = [ct.R_cam_from_world[0]], [ct.t_cam_from_world[0]]
        else:  # one pose per frame
            fit_data = [d for _, d in data]
            R_true = [ct.R_cam_from_world[seq] for seq, _ in data]
            t_true = [ct.t_cam_from_world[seq] for seq, _ in data]
        # with the true K the frames are independent problems: one fit each
        fits = [fit_pose(X, x, ct.K, R0, t0, False) for (X, x), R0, t0 in zip(fit_data, R_true, t_true)]
        known = _median_pose_errors([p[0] for p in fits], [p[1] for p in fits], R_true, t_true)
        row["rot_err_known_K_deg"], row["center_err_known_K_cm"] = known
        if ct.reports_K:
            row["rot_err_deg"], row["center_err_cm"] = known
        else:
            if len(fit_data) == 1:
                R, t, f = fit_pose(*fit_data[0], ct.K, R_true[0], t_true[0], True)
                Rs, ts = [R], [t]
            else:
                Rs, ts, f = fit_poses_shared_focal(fit_data, ct.K, R_true, t_true)
            row["rot_err_deg"], row["center_err_cm"] = _median_pose_errors(Rs, ts, R_true, t_true)
            row["focal_err_pct"] = round(float(abs(f / ct.K[0, 0] - 1)) * 100, 2)
        rows.append(row)
    return rows


def _causal_floor_rows(gt, frames, pairs, fit_pose) -> list[dict]:
    """:func:`pose_floor`'s ``causal`` rows: ``frames`` {camera: [CameraKeypoints]}, ``pairs(cid, f)`` -> (X, x) or
    None (the live LiDAR joints), ``fit_pose(X, x, K, R0, t0, free_f)`` -> (R, t, f or None)."""
    rows = []
    for cid, fr in frames.items():
        ct = gt.cameras[cid]
        t0 = float(ct.t_lidar[0])
        data = [(f.seq, float(ct.t_lidar[f.seq]), pairs(cid, f)) for f in fr]
        data = [(seq, t, d) for seq, t, d in data if d is not None and len(d[0]) >= 6]
        scored = [(seq, t, d) for seq, t, d in data if t >= t0 + WARMUP_S]
        if not scored:
            continue
        row = {"camera": cid, "trajectory": ct.trajectory, "reports_K": bool(ct.reports_K), "frames": len(scored),
               "points": int(sum(len(d[0]) for _, _, d in scored)), "focal_err_pct": None}
        checkpoints = np.arange(t0 + WARMUP_S, scored[-1][1] + CAUSAL_CHECKPOINT_S, CAUSAL_CHECKPOINT_S)
        for free_f, key in ((False, "_known_K"), (not ct.reports_K, "")):
            if key == "" and not free_f:
                row["rot_err_deg"], row["center_err_cm"] = row["rot_err_known_K_deg"], row["center_err_known_K_cm"]
                continue
            errs, focal = [], None
            if ct.trajectory == "static":  # one pose (and f) fitted to every frame so far, scored at each checkpoint
                R0, tv0 = ct.R_cam_from_world[0], ct.t_cam_from_world[0]
                for tc in checkpoints:
                    sel = [d for _, t, d in data if t <= tc]
                    if not sel:  # no usable frame yet at this checkpoint (people came into view later)
                        continue
                    R, t, f = fit_pose(np.concatenate([d[0] for d in sel]), np.concatenate([d[1] for d in sel]), ct.K,
                                       R0, tv0, free_f)
                    errs.append(_pose_errors(R, t, R0, tv0))
                    focal = f
            elif not free_f:  # with K: every frame on its own
                for seq, _, (X, x) in scored:
                    R, t, _ = fit_pose(X, x, ct.K, ct.R_cam_from_world[seq], ct.t_cam_from_world[seq], False)
                    errs.append(_pose_errors(R, t, ct.R_cam_from_world[seq], ct.t_cam_from_world[seq]))
            else:  # one f shared by every frame so far, refitted at each checkpoint; the next frames posed under it
                for a, tc in enumerate(checkpoints):
                    sel = [(seq, d) for seq, t, d in data if t <= tc]
                    if not sel:  # no usable frame yet: the frames up to the next checkpoint have no focal to be posed at
                        continue
                    _, _, focal = fit_poses_shared_focal([d for _, d in sel], ct.K,
                                                         [ct.R_cam_from_world[q] for q, _ in sel],
                                                         [ct.t_cam_from_world[q] for q, _ in sel])
                    Kc = ct.K.copy()
                    Kc[0, 0] = Kc[1, 1] = focal
                    t_next = checkpoints[a + 1] if a + 1 < len(checkpoints) else np.inf
                    for seq, t, (X, x) in scored:
                        if tc <= t < t_next:
                            R, tv, _ = fit_pose(X, x, Kc, ct.R_cam_from_world[seq], ct.t_cam_from_world[seq], False)
                            errs.append(_pose_errors(R, tv, ct.R_cam_from_world[seq], ct.t_cam_from_world[seq]))
            if not errs:  # no frame could be posed (none after the first checkpoint with data): no figure
                row["rot_err" + key + "_deg"] = row["center_err" + key + "_cm"] = None
                continue
            med = [round(float(v), 3) for v in np.median(errs, axis=0)]
            row["rot_err" + key + "_deg"], row["center_err" + key + "_cm"] = med
            if free_f and focal is not None:
                row["focal_err_pct"] = round(float(abs(focal / ct.K[0, 0] - 1)) * 100, 2)
        rows.append(row)
    return rows


def _median_pose_errors(Rs, ts, R_true, t_true) -> list[float]:
    """[median rotation error deg, median centre error cm] of the poses (R, t world->camera) against the truth."""
    e = np.median([_pose_errors(R, t, Rt, tt) for R, t, Rt, tt in zip(Rs, ts, R_true, t_true)], axis=0)
    return [round(float(v), 3) for v in e]


HUBER_PX = 5.0  # the floor fits' Huber scale (px per coordinate)


def fit_poses_shared_focal(data, K, R0s, t0s, *, iterations: int = 50):
    """One pose per frame and ONE focal length shared by all frames (fx = fy px, the principal point of ``K`` held),
    fitted jointly to the frames' pairs ``data`` [(X (n, 3) world m, x (n, 2) px)] from the start poses ``R0s``,
    ``t0s`` (world->camera) and ``K[0, 0]``: Levenberg-Marquardt on the Huber-weighted (scale :data:`HUBER_PX`)
    re-projection residuals, the per-frame pose blocks eliminated by their Schur complement (each frame's residuals
    depend on its own pose and f only) -> ([R], [t], f px)."""
    from freecap_core.geometry import opencv_matrix_to_rvec, opencv_rvec_to_matrix
    from freecap_core.pnp import pose_focal_jacobian

    n = len(data)
    P = np.array([np.concatenate([opencv_matrix_to_rvec(R), t]) for R, t in zip(R0s, t0s)])  # (n, 6)
    f = float(K[0, 0])

    def K_of(fk):
        return np.array([[fk, 0, K[0, 2]], [0, fk, K[1, 2]], [0, 0, 1]])

    def frame_terms(i, Pi, fk):
        X, x = data[i]
        uv, J = pose_focal_jacobian(X, opencv_rvec_to_matrix(Pi[:3]), Pi[3:], K_of(fk))
        r = (uv - x).ravel()
        z = (X @ opencv_rvec_to_matrix(Pi[:3]).T + Pi[3:])[:, 2]
        front = np.repeat(z > 1e-3, 2)
        r = np.where(front, r, 0.0)
        a = np.abs(r)
        w = np.where(a <= HUBER_PX, 1.0, HUBER_PX / np.maximum(a, 1e-12)) * front
        cost = float(np.sum(np.where(a <= HUBER_PX, a * a, 2 * HUBER_PX * a - HUBER_PX ** 2)) + 1e6 * np.sum(~front))
        return r, J, w, cost

    def total_cost(Pn, fk):
        return sum(frame_terms(i, Pn[i], fk)[3] for i in range(n))

    lam = 1e-3
    cost = total_cost(P, f)
    for _ in range(iterations):
        A, b, c = [], [], []
        V = E = 0.0
        for i in range(n):
            r, J, w, _ = frame_terms(i, P[i], f)
            Jp, g = J[:, :6], J[:, 6]
            A.append(Jp.T @ (w[:, None] * Jp))
            b.append(Jp.T @ (w * r))
            c.append(Jp.T @ (w * g))
            V += float(g @ (w * g))
            E += float(g @ (w * r))
        improved = False
        for _ in range(10):
            Ad = [Ai + lam * np.diag(np.diag(Ai)) + 1e-12 * np.eye(6) for Ai in A]
            Ainv_b = [np.linalg.solve(Ai, bi) for Ai, bi in zip(Ad, b)]
            Ainv_c = [np.linalg.solve(Ai, ci) for Ai, ci in zip(Ad, c)]
            S = V * (1 + lam) - sum(float(ci @ ac) for ci, ac in zip(c, Ainv_c))
            rhs = E - sum(float(ci @ ab) for ci, ab in zip(c, Ainv_b))
            df = -rhs / S if S > 0 else 0.0
            dP = np.array([-(ab + ac * df) for ab, ac in zip(Ainv_b, Ainv_c)])
            new_cost = total_cost(P + dP, f + df)
            if new_cost < cost:
                P, f, step = P + dP, f + df, np.abs(dP).max()
                converged = cost - new_cost < 1e-10 * cost or (abs(df) < 1e-6 * f and step < 1e-9)
                cost, lam, improved = new_cost, lam / 3, True
                break
            lam *= 4
        if not improved or converged:
            break
    return [opencv_rvec_to_matrix(p[:3]) for p in P], [p[3:].copy() for p in P], f


def run_floor(args) -> int:
    """``--floor``: :func:`pose_floor` for every camera of the selected scenes."""
    from freecap_core.synthetic import build_scene

    rows = []
    t_start = time.perf_counter()
    scenes = _selected_scenes(args)
    for k, (name, cfg, secs, opts) in enumerate(scenes, 1):
        for r in pose_floor(build_scene(cfg, seed=args.seed, seconds=secs), blackout=opts.get("blackout"),
                            causal=getattr(args, "causal_floor", False)):
            rows.append({"scene": name, "seed": args.seed, **r})
        _progress(f"[{'#' * int(30 * k / len(scenes)):<30}] {k}/{len(scenes)} {name} "
                  f"(total {time.perf_counter() - t_start:.0f}s)")
    if args.json:
        print(json.dumps({"rows": rows}))
    else:
        print("camera pose with the true pairs and clock (static: one fit to all frames; moving: per frame)")
        print(f"{'scene':11s} {'camera':14s} {'trajectory':10s} {'K':>3s} {'frames':>6s} {'rot°':>6s} {'ctr cm':>7s} "
              f"{'f err%':>6s}")
        for r in rows:
            print(f"{r['scene']:11s} {r['camera']:14s} {r['trajectory']:10s} {'yes' if r['reports_K'] else 'no':>3s} "
                  f"{r['frames']:6d} {r['rot_err_deg']:6.2f} {r['center_err_cm']:7.1f} {_fmt(r['focal_err_pct'], '6.2f')}")
    _progress(f"done in {time.perf_counter() - t_start:.0f}s")
    return 0


def _overall(rows: list[dict]) -> tuple[float, float, int, int, int]:
    """(accuracy %, false %, correct, wrong, truth) summed over rows of ``evaluate``."""
    c = sum(r["correct"] for r in rows)
    w = sum(r["wrong"] for r in rows)
    tot = sum(r["truth"] for r in rows)
    return round(100.0 * c / max(tot, 1), 2), round(100.0 * w / max(c + w, 1), 3), c, w, tot


WIDE_SECONDS = 6.0


def wide_rows(n: int, *, seconds: float = WIDE_SECONDS, config: MatchingConfig | None = None,
              floor: bool = True, causal_floor: bool = False) -> list[dict]:
    """The full method on ``n`` scenes of each split of the wide distribution
    (:func:`~freecap_core.synthetic.wide.wide_scene_config`, seeds 0..n-1 of each split's own stream) with detector
    faults; with ``floor`` each row also holds the scene's pose floor (:func:`pose_floor`, median over its
    cameras, fault-free keypoints) and the matcher's errors as ratios to it; with ``causal_floor`` also the floor
    of a live estimator (:func:`pose_floor` ``causal``: ``floor_*_causal``, ``*_ratio_causal``; slow: its pooled
    fits are redone every 0.5 s of the scene)."""
    from freecap_core.synthetic import build_scene
    from freecap_core.synthetic.wide import SPLITS, DetectorFaults, wide_scene_config

    rows = []
    t_start = time.perf_counter()
    for split in SPLITS:
        for i in range(n):
            cfg = wide_scene_config(i, split)
            scene = build_scene(cfg, seed=i, seconds=seconds)
            row = evaluate(scene, "P&T&K", config=config or MatchingConfig(), faults=DetectorFaults(), fault_seed=i)
            row = {"method": "P&T&K", "scene": f"wide{i}", "split": split, **row}
            if floor:
                fl = pose_floor(scene)
                fr = [r["rot_err_deg"] for r in fl]
                fc = [r["center_err_cm"] for r in fl]
                row["floor_rot_deg"] = round(float(np.median(fr)), 3) if fr else None
                row["floor_center_cm"] = round(float(np.median(fc)), 2) if fc else None
                # the floor fitted with the true K (a camera without K then pays nothing for its focal length)
                fck = [r["center_err_known_K_cm"] for r in fl]
                row["floor_rot_known_K_deg"] = round(float(np.median([r["rot_err_known_K_deg"] for r in fl])), 3) \
                    if fl else None
                row["floor_center_known_K_cm"] = round(float(np.median(fck)), 2) if fck else None
                # per camera without K: [camera, the floor's focal error %, the matcher's (at the end) %]
                row["focal_vs_floor"] = [[r["camera"], r["focal_err_pct"], row["focal_err_by_camera"].get(r["camera"])]
                                         for r in fl if r["focal_err_pct"] is not None]
                row["floor_focal_err_pct"] = max((r["focal_err_pct"] for r in fl if r["focal_err_pct"] is not None),
                                                 default=None)
                row["center_ratio_known_K"] = (round(row["center_err_cm"] / max(row["floor_center_known_K_cm"], 1e-2), 2)
                                               if row["center_err_cm"] is not None and fck else None)
                row["rot_ratio"] = (round(row["rot_err_deg"] / max(row["floor_rot_deg"], 1e-3), 2)
                                    if row["rot_err_deg"] is not None and fr else None)
                row["center_ratio"] = (round(row["center_err_cm"] / max(row["floor_center_cm"], 1e-2), 2)
                                       if row["center_err_cm"] is not None and fc else None)
                # per camera: [camera, trajectory, reports K, matcher's median centre error / the camera's floor] --
                # the scene ratio pools both cameras' frames, which a static camera's few cm hardly move
                row["center_ratio_by_camera"] = [
                    [r["camera"], r["trajectory"], r["reports_K"],
                     round(row["center_err_by_camera"][r["camera"]] / max(r["center_err_cm"], 1e-2), 2)]
                    for r in fl if row["center_err_by_camera"].get(r["camera"]) is not None]
            if floor and causal_floor:
                cl = [r for r in pose_floor(scene, causal=True) if r.get("rot_err_deg") is not None]
                if cl:
                    row["floor_rot_causal_deg"] = round(float(np.median([r["rot_err_deg"] for r in cl])), 3)
                    row["floor_center_causal_cm"] = round(float(np.median([r["center_err_cm"] for r in cl])), 2)
                    row["rot_ratio_causal"] = (round(row["rot_err_deg"] / max(row["floor_rot_causal_deg"], 1e-3), 2)
                                               if row["rot_err_deg"] is not None else None)
                    row["center_ratio_causal"] = (
                        round(row["center_err_cm"] / max(row["floor_center_causal_cm"], 1e-2), 2)
                        if row["center_err_cm"] is not None else None)
            rows.append(row)
            _progress(f"  {split:10s} wide{i} ({row['persons']:2d} people) acc {row['accuracy']:6.2f}% false "
                      f"{row['false_matches']:.3f}% (total {time.perf_counter() - t_start:.0f}s)")
    return rows


def split_summary(rows: list[dict]) -> list[dict]:
    """Per split, the full method's rows only: pooled accuracy / false matches, frames reported ok with a > 5 deg rotation error, ambiguous
    frames, fps over every frame, the longest call, the reliability table, the median floor ratios."""
    out = []
    for split in ("train", "validation"):
        rs = [r for r in rows if r.get("split") == split and r["scene"] != "all" and "conf_bins" in r
              and r.get("method") == "P&T&K"]
        if not rs:
            continue
        acc, false, c, w, tot = _overall(rs)
        bins = np.sum([r["conf_bins"] for r in rs], axis=0)
        cpu = sum(r["frames_all"] / r["fps_all_frames"] for r in rs if r.get("fps_all_frames"))
        ratios_r = [r["rot_ratio"] for r in rs if r.get("rot_ratio") is not None]
        ratios_c = [r["center_ratio"] for r in rs if r.get("center_ratio") is not None]
        ratios_ck = [r["center_ratio_known_K"] for r in rs if r.get("center_ratio_known_K") is not None]
        ratios_cc = [r["center_ratio_causal"] for r in rs if r.get("center_ratio_causal") is not None]
        ratios_cam = [c[3] for r in rs for c in r.get("center_ratio_by_camera", [])]
        ratios_rc = [r["rot_ratio_causal"] for r in rs if r.get("rot_ratio_causal") is not None]
        # issue 18's focal target: a camera without K within FOCAL_TARGET_PCT wherever its floor is within
        # FOCAL_FLOOR_PCT
        held = [fv for r in rs for fv in r.get("focal_vs_floor", []) if fv[1] <= FOCAL_FLOOR_PCT and fv[2] is not None]
        acq_cam = [v for r in rs for v in r.get("acquire_frames_by_camera", {}).values() if v is not None]
        out.append({"split": split, "scenes": len(rs), "accuracy": acc, "false_matches": false,
                    "status_ok_wrong_pct": round(100.0 * sum(r["ok_wrong_frames"] for r in rs)
                                                 / max(sum(r["ok_frames"] for r in rs), 1), 3),
                    "scenes_ok_wrong": sum(r["ok_wrong_frames"] > 0 for r in rs),
                    "ambiguous_pct": round(100.0 * sum(r["ambiguous_frames"] for r in rs)
                                           / max(sum(r["scored_frames"] for r in rs), 1), 2),
                    "cov_cover_pct": round(100.0 * sum(r.get("cov_covered_frames", 0) for r in rs)
                                           / max(sum(r.get("cov_frames", 0) for r in rs), 1), 2),
                    "cov_ellipsoid_pct": round(100.0 * sum(r.get("cov_ellipsoid_frames", 0) for r in rs)
                                               / max(sum(r.get("cov_frames", 0) for r in rs), 1), 2),
                    "fps_all_frames": round(sum(r["frames_all"] for r in rs) / cpu, 1) if cpu else None,
                    "max_call_ms": max(r["max_call_ms"] for r in rs),
                    "max_estimate_ms": max((r["max_estimate_ms"] for r in rs if "max_estimate_ms" in r), default=None),
                    "conf_bins": bins.tolist(),
                    "rot_ratio_median": round(float(np.median(ratios_r)), 2) if ratios_r else None,
                    "center_ratio_median": round(float(np.median(ratios_c)), 2) if ratios_c else None,
                    "rot_ratio_max": max(ratios_r) if ratios_r else None,
                    "center_ratio_max": max(ratios_c) if ratios_c else None,
                    "center_ratio_known_K_median": round(float(np.median(ratios_ck)), 2) if ratios_ck else None,
                    "center_ratio_camera_median": round(float(np.median(ratios_cam)), 2) if ratios_cam else None,
                    "center_ratio_camera_max": max(ratios_cam) if ratios_cam else None,
                    "rot_ratio_causal_median": round(float(np.median(ratios_rc)), 2) if ratios_rc else None,
                    "center_ratio_causal_median": round(float(np.median(ratios_cc)), 2) if ratios_cc else None,
                    "center_ratio_causal_max": max(ratios_cc) if ratios_cc else None,
                    "acquire_frames_median": round(float(np.median(acq_cam)), 1) if acq_cam else None,
                    "acquire_frames_p90": round(float(np.percentile(acq_cam, 90)), 1) if acq_cam else None,
                    "cameras_never_ok": sum(r.get("cameras_never_ok", 0) for r in rs),
                    "focal_floor_cameras": len(held),
                    "focal_within_target": int(sum(fv[2] <= FOCAL_TARGET_PCT for fv in held))})
    return out


def _print_split_summary(summary: list[dict]) -> None:
    if not summary:
        return
    print()
    print("train vs validation (full method; validation scenes: the wide distribution's validation seeds and "
          "motions, never tuned on)")
    keys = [("scenes", "scenes", "d"), ("accuracy", "acc %", ".2f"), ("false_matches", "false %", ".3f"),
            ("status_ok_wrong_pct", "ok but >5° wrong %", ".3f"), ("scenes_ok_wrong", "scenes with ok-wrong", "d"),
            ("ambiguous_pct", "ambiguous %", ".2f"), ("cov_cover_pct", "rot err <= 2 sigma %", ".2f"),
            ("cov_ellipsoid_pct", "rot in 95 % ellipsoid %", ".2f"),
            ("fps_all_frames", "fps_all_frames", ".1f"),
            ("max_call_ms", "max_call_ms", ".1f"), ("max_estimate_ms", "max_estimate_ms", ".1f"),
            ("rot_ratio_median", "rot / floor (median)", ".2f"),
            ("rot_ratio_max", "rot / floor (max)", ".2f"), ("center_ratio_median", "ctr / floor (median)", ".2f"),
            ("center_ratio_max", "ctr / floor (max)", ".2f"),
            ("center_ratio_known_K_median", "ctr / known-K floor (med)", ".2f"),
            ("center_ratio_camera_median", "ctr / floor per cam (med)", ".2f"),
            ("center_ratio_camera_max", "ctr / floor per cam (max)", ".2f"),
            ("rot_ratio_causal_median", "rot / causal floor (med)", ".2f"),
            ("center_ratio_causal_median", "ctr / causal floor (med)", ".2f"),
            ("center_ratio_causal_max", "ctr / causal floor (max)", ".2f"),
            ("focal_floor_cameras", "no-K cams, floor f <= 1.5%", "d"),
            ("focal_within_target", "  of them f within 3 %", "d")]
    print(f"{'':27s}" + "".join(f"{s['split']:>14s}" for s in summary))
    for k, label, spec in keys:
        print(f"{label:27s}" + "".join(f"{_fmt(s.get(k), spec):>14s}" for s in summary))
    print()
    print("reliability: matches per reported confidence bin, and the share that is right")
    print(f"{'confidence':14s}" + "".join(f"{s['split'] + ' n':>14s}{'right %':>9s}" for s in summary))
    for b in range(len(CONF_BINS) - 1):
        lo, hi = CONF_BINS[b], min(CONF_BINS[b + 1], 1.0)
        cells = ""
        for s in summary:
            n, right = s["conf_bins"][b]
            cells += f"{n:14d}{_fmt(100.0 * right / n if n else None, '.2f'):>9s}"
        print(f"[{lo:.2f}, {hi:.2f}{']' if hi >= 1 else ')'}  " + cells)


def run_seeds(args, seeds: list[int]) -> int:
    """The full method over every scene for each seed: per-seed overall accuracy / false matches and their
    mean (the figure the issue's >= 99 % target is judged on; one seed flatters or punishes)."""
    from freecap_core.synthetic import build_scene

    scenes, budget = _selected_scenes(args), _budget(args)
    rows, per_seed = [], []
    t_start = time.perf_counter()
    jobs = [(seed, sc) for seed in seeds for sc in scenes]
    for k, (seed, (name, cfg, secs, opts)) in enumerate(jobs, 1):
        row = evaluate(build_scene(cfg, seed=seed, seconds=secs), "P&T&K", blackout=opts.get("blackout"),
                       config=MatchingConfig(**budget))
        rows.append({"method": "P&T&K", "seed": seed, "scene": name, **row})
        bar = "#" * int(30 * k / len(jobs))
        _progress(f"[{bar:<30}] {k}/{len(jobs)} seed {seed} {name:11s} acc {row['accuracy']:6.2f}% "
                  f"false {row['false_matches']:.3f}% (total {time.perf_counter() - t_start:.0f}s)")
        if k == len(jobs) or jobs[k][0] != seed:
            acc, false, c, w, tot = _overall([r for r in rows if r.get("seed") == seed and r["scene"] != "all"])
            per_seed.append((acc, false))
            rows.append({"method": "P&T&K", "seed": seed, "scene": "all", "accuracy": acc, "false_matches": false,
                         "correct": c, "wrong": w, "truth": tot})
    mean = {"method": "P&T&K", "seed": None, "scene": "mean over seeds",
            "accuracy": round(float(np.mean([a for a, _ in per_seed])), 2),
            "false_matches": round(float(np.mean([f for _, f in per_seed])), 3)}
    rows.append(mean)
    if args.json:
        print(json.dumps({"rows": rows}))
    else:
        print(f"{'seed':>4s} {'scene':16s} {'acc%':>7s} {'false%':>7s} {'rot°':>6s} {'static cm':>9s} {'moving cm':>9s}")
        for r in rows:
            print(f"{_fmt(r['seed'], '4d')} {r['scene']:16s} {r['accuracy']:7.2f} {r['false_matches']:7.3f} "
                  f"{_fmt(r.get('rot_err_deg'), '6.2f')} {_fmt(r.get('center_err_static_cm'), '9.1f')} "
                  f"{_fmt(r.get('center_err_moving_cm'), '9.1f')}")
    _progress(f"done in {time.perf_counter() - t_start:.0f}s")
    return 0


def run(args) -> int:
    import cv2

    from freecap_core.synthetic import build_scene

    cv2.setNumThreads(1)  # one core
    if args.floor:
        return run_floor(args)
    if args.seeds:
        try:
            seeds = [int(v) for v in args.seeds.split(",")]
        except ValueError:
            print(f"--seeds wants comma-separated integers, got {args.seeds!r}", file=sys.stderr)
            return 2
        return run_seeds(args, seeds)

    quick = bool(args.quick)
    methods = [m for m in (args.methods.split(",") if args.methods else METHODS)]
    for m in methods:
        if m not in METHODS:
            print(f"unknown method {m!r}; methods: {', '.join(METHODS)}", file=sys.stderr)
            return 2
    scenes = _selected_scenes(args)
    stride = args.stride or (6 if quick else 3)
    budget = _budget(args)
    rows = []
    jobs = [(m, s) for s in scenes for m in methods if not (m == "KPs" and s[1].total_people > 5)]
    t_start = time.perf_counter()
    built = {}
    for k, (method, (name, cfg, secs, opts)) in enumerate(jobs, 1):
        if name not in built:
            built.clear()
            built[name] = build_scene(cfg, seed=args.seed, seconds=secs)
        scene = built[name]
        t0 = time.perf_counter()
        row = evaluate(scene, method, stride=1 if method == "P&T&K" else stride, blackout=opts.get("blackout"),
                       config=MatchingConfig(method=method, **budget))
        row = {"method": method, "scene": name, "split": "train", **row}
        rows.append(row)
        bar = "#" * int(30 * k / len(jobs))
        _progress(f"[{bar:<30}] {k}/{len(jobs)} {method:6s} {name:11s} acc {row['accuracy']:6.2f}% "
                  f"false {row['false_matches']:.3f}% ({time.perf_counter() - t0:.1f}s, total "
                  f"{time.perf_counter() - t_start:.0f}s)")
    full = [r for r in rows if r["method"] == "P&T&K"]
    if full:
        acc, false, c, w, tot = _overall(full)
        rows.append({"method": "P&T&K", "scene": "all", "split": "train", "persons": None,
                     "cameras": sum(r["cameras"] for r in full),
                     "accuracy": acc, "false_matches": false,
                     "fps": None, "rot_err_deg": None, "center_err_cm": None, "center_err_static_cm": None,
                     "center_err_moving_cm": None, "focal_err_pct": None, "offset_err_ms": None, "reacquire_s": None,
                     "frames": sum(r["frames"] for r in full), "correct": c, "wrong": w, "truth": tot})
    n_wide = (2 if quick else 4) if args.wide is None else args.wide
    if n_wide and "P&T&K" in methods:
        rows.extend(wide_rows(n_wide, seconds=4.0 if quick else WIDE_SECONDS, config=MatchingConfig(**budget),
                              floor=not quick, causal_floor=getattr(args, "causal_floor", False)))
    summary = split_summary(rows)
    sweep = [] if args.no_timing else timing_sweep((1, 5, 10, 20) if quick else (1, 2, 5, 10, 15, 20),
                                                   seconds=3.0 if quick else 4.0, seed=args.seed,
                                                   config=MatchingConfig(**budget))
    for r in sweep:
        rows.append({"method": "P&T&K", "scene": f"timing{r['persons']}", **r})
    if args.json:
        print(json.dumps({"rows": rows, "splits": summary}))
    else:
        _print_table(rows)
        _print_split_summary(summary)
    _progress(f"done in {time.perf_counter() - t_start:.0f}s")
    return 0


def _fmt(v, spec):
    return "-" if v is None else format(v, spec)


def _print_table(rows) -> None:
    head = (f"{'split':5s} {'method':7s} {'scene':11s} {'pers':>4s} {'cams':>4s} {'acc%':>7s} {'false%':>7s} {'fps':>7s} "
            f"{'rot°':>6s} {'ctr cm':>7s} {'static':>7s} {'moving':>7s} {'f err%':>6s} {'off ms':>6s} {'reacq s':>7s} "
            f"{'max ms':>7s} {'fps_all':>7s} {'okwrong%':>8s} {'ambig%':>6s} {'cov95%':>6s} {'rot/fl':>6s} {'ctr/fl':>6s} {'fl f%':>6s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        if "ms_per_frame" in r:
            continue
        print(f"{r.get('split', 'train')[:5]:5s} {r['method']:7s} {r['scene']:11s} {_fmt(r['persons'], '4d')} {_fmt(r['cameras'], '4d')} "
              f"{_fmt(r['accuracy'], '7.2f')} {_fmt(r['false_matches'], '7.3f')} {_fmt(r['fps'], '7.1f')} "
              f"{_fmt(r['rot_err_deg'], '6.2f')} {_fmt(r['center_err_cm'], '7.1f')} "
              f"{_fmt(r['center_err_static_cm'], '7.1f')} {_fmt(r['center_err_moving_cm'], '7.1f')} "
              f"{_fmt(r['focal_err_pct'], '6.2f')} {_fmt(r['offset_err_ms'], '6.1f')} {_fmt(r['reacquire_s'], '7.2f')} "
              f"{_fmt(r.get('max_call_ms'), '7.1f')} {_fmt(r.get('fps_all_frames'), '7.1f')} "
              f"{_fmt(r.get('status_ok_wrong_pct'), '8.3f')} {_fmt(r.get('ambiguous_pct'), '6.2f')} "
              f"{_fmt(r.get('cov_cover_pct'), '6.2f')} {_fmt(r.get('rot_ratio'), '6.2f')} {_fmt(r.get('center_ratio'), '6.2f')} "
              f"{_fmt(r.get('floor_focal_err_pct'), '6.2f')}")
    sweep = [r for r in rows if "ms_per_frame" in r]
    if sweep:
        print()
        print("full method, static 1080p camera, CPU ms: per tracked frame (median, frames without a search or a "
              "clock/focal refit work), one full proposal search, one refit's work (after 10-320 tracked frames, then every 900; "
              "time-sliced: median call carrying refit slices in the last column)")
        print("; over every frame (acquisition and refits included): the longest call and frames per CPU-second")
        print(f"{'people':>6s} {'dets':>5s} {'ms/frame':>9s} {'fps':>8s} {'search ms':>10s} {'refit ms':>9s} "
              f"{'refit call':>10s} {'max ms':>7s} {'fps_all':>7s}")
        for r in sweep:
            print(f"{r['persons']:6d} {r['detections']:5d} {_fmt(r['ms_per_frame'], '9.3f')} {_fmt(r['fps'], '8.1f')} "
                  f"{_fmt(r['full_search_ms'], '10.2f')} {_fmt(r['refit_ms'], '9.1f')} "
                  f"{_fmt(r.get('refit_call_ms'), '10.2f')} {_fmt(r.get('max_call_ms'), '7.1f')} "
                  f"{_fmt(r.get('fps_all_frames'), '7.1f')}")


def register(bench_subparsers) -> None:
    p = bench_subparsers.add_parser("matching", help="cross-sensor matching + camera pose on synthetic scenes (Table 3)")
    p.add_argument("--quick", action="store_true", help="a ~1 minute version (fewer, shorter scenes)")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} on stdout')
    p.add_argument("--methods", default="", help=f"comma-separated subset of {','.join(METHODS)}")
    p.add_argument("--scenes", default="", help="comma-separated subset of the scene names")
    p.add_argument("--stride", type=int, default=0, help="ablations process every n-th camera frame (default 3, quick 6)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", default="",
                   help="comma-separated seeds (e.g. 0,1,2,3,4): the full method only, every scene per seed, "
                        "per-seed overall accuracy and the mean over seeds (no ablations, no timing)")
    p.add_argument("--no-timing", action="store_true", help="skip the ms-per-frame vs people sweep")
    p.add_argument("--wide", type=int, default=None,
                   help="scenes per split (train, validation) of the wide distribution with detector faults, full "
                        "method only (default 4, quick 2; 0 = none)")
    p.add_argument("--floor", action="store_true",
                   help="instead: each camera's pose fitted with the true pairs and clock (what the keypoints "
                        "allow at best; static cameras: one fit to every frame)")
    p.add_argument("--causal-floor", action="store_true",
                   help="the wide rows also get the floor of a live estimator (LiDAR joints as they are when each "
                        "frame arrives, pooled fits over the frames so far; slow) and the ratios to it")
    p.add_argument("--refit-steps", type=int, default=None,
                   help="MatchingConfig.refit_steps_per_frame (refit steps per camera frame; 0 = blocking refits; "
                        "default: the config's)")
    p.add_argument("--refit-budget-ms", type=float, default=None,
                   help="the same as a ms budget, mapped to steps at 0.3 ms per step (never timed: deterministic)")
    p.set_defaults(func=run)
