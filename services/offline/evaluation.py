"""``freecap eval``: score a pipeline's RESULTS against a recording's ground truth.

RECORDING is a recording directory (:class:`services.bus.recording.Recording`) holding
``ground_truth.npz`` (``freecap_core.synthetic`` ``GroundTruth``). RESULTS is a recording
directory too (it may be the same one) holding the pipeline's outputs (``docs/formats.md``,
"Results"):

- stream ``results.smpl``: ``freecap.pose_results`` frames; person id = LiDAR track id = the
  ground-truth person id; matched to ground-truth LiDAR frames by time (nearest sweep within
  half a sweep period).
- streams ``camera.<id>.estimate``: ``freecap.camera_estimate`` frames; ``seq`` = the camera
  frame index in the truth; ``matches`` rows (LiDAR track id, detection index in that frame).

The arithmetic lives in :mod:`freecap_core.metrics`; this module aligns the streams with the
truth and builds the report. A ground truth is anything with the attributes of
``GroundTruth`` used here (lidar_t, person_ids, joints, theta, present, cameras with t_lidar,
R_cam_from_world, t_cam_from_world, detection_persons(i)), so tests can build one by hand.
"""

from __future__ import annotations

import math
import os
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from freecap_core import metrics
from freecap_core.frames import CameraEstimate, PoseResults
from freecap_core.skeleton import NUM_JOINTS

from ..bus.recording import Recording

RESULTS_STREAM = "results.smpl"
ESTIMATE_PREFIX, ESTIMATE_SUFFIX = "camera.", ".estimate"


class EvaluationError(ValueError):
    """The recording or the results cannot be evaluated (no truth, nothing to score)."""


# --------------------------------------------------------------------------- loading
def load_ground_truth(path: str | os.PathLike):
    """``GroundTruth.load(path)`` from :mod:`freecap_core.synthetic`."""
    try:
        from freecap_core.synthetic import GroundTruth
    except ImportError:  # package __init__ not exporting it (yet)
        from freecap_core.synthetic.truth import GroundTruth
    return GroundTruth.load(path)


def read_results(results_dir: str | os.PathLike) -> tuple[list[PoseResults], dict[str, list[CameraEstimate]]]:
    """The pose results and the per-camera estimates of a RESULTS directory (streams absent: empty)."""
    rec = Recording(results_dir)
    streams = rec.streams
    poses = [f for f in rec.iter_frames(RESULTS_STREAM) if isinstance(f, PoseResults)] if RESULTS_STREAM in streams else []
    estimates: dict[str, list[CameraEstimate]] = {}
    for s in streams:
        if s.startswith(ESTIMATE_PREFIX) and s.endswith(ESTIMATE_SUFFIX):
            cid = s[len(ESTIMATE_PREFIX): -len(ESTIMATE_SUFFIX)]
            estimates[cid] = [f for f in rec.iter_frames(s) if isinstance(f, CameraEstimate)]
    return poses, estimates


def evaluate(recording_dir: str | os.PathLike, results_dir: str | os.PathLike, *, joints=None,
             warmup_s: float = 0.0) -> dict:
    """Evaluate RESULTS against RECORDING's ground truth; see :func:`evaluate_truth` for the report
    and the options."""
    rec = Recording(recording_dir)
    gt_path = rec.ground_truth_path()
    if gt_path is None:
        raise EvaluationError(f"{Path(recording_dir)}: no ground_truth.npz (only synthetic recordings made by "
                              f"`freecap simulate` carry ground truth)")
    poses, estimates = read_results(results_dir)
    if not poses and not estimates:
        raise EvaluationError(f"{Path(results_dir)}: no '{RESULTS_STREAM}' stream and no 'camera.<id>.estimate' "
                              f"streams to evaluate (has {Recording(results_dir).streams})")
    try:
        gt = load_ground_truth(gt_path)
    except (OSError, EOFError, ValueError, KeyError, zipfile.BadZipFile) as exc:
        raise EvaluationError(f"{gt_path}: not a readable ground-truth file ({type(exc).__name__}: {exc})") from None
    report = evaluate_truth(gt, poses, estimates, lidar_seen=lidar_presence(rec, gt), joints=joints, warmup_s=warmup_s)
    report["recording"] = str(recording_dir)
    report["results"] = str(results_dir)
    return report


def lidar_presence(rec: Recording, gt) -> np.ndarray | None:
    """(F, P) bool: which true persons the recording's LiDAR person streams report at each sweep.

    Read from the ``lidar.<id>.persons`` streams (track id = true person id, frame = nearest
    sweep within half a period); None when the recording has no such stream.
    """
    streams = [s for s in rec.streams if s.startswith("lidar.") and s.endswith(".persons")]
    if not streams:
        return None
    F, P = np.asarray(gt.present).shape
    col = {int(p): i for i, p in enumerate(np.asarray(gt.person_ids, np.int64))}
    seen = np.zeros((F, P), bool)
    period = lidar_period_s(gt)
    for s in streams:
        frames = list(rec.iter_frames(s))
        idx = nearest_frames([f.t for f in frames], gt.lidar_t, 0.5 * period)
        for f, fr in zip(idx, frames):
            if f >= 0:
                cols = [col[int(t)] for t in getattr(fr, "track_ids", ()) if int(t) in col]
                seen[f, cols] = True
    return seen


# --------------------------------------------------------------------------- alignment
def lidar_period_s(gt) -> float:
    """The true LiDAR sweep period, seconds (median spacing of ``gt.lidar_t``; 1/lidar_hz for one sweep)."""
    t = np.asarray(gt.lidar_t, float)
    if len(t) >= 2:
        return float(np.median(np.diff(t)))
    hz = float(getattr(gt, "lidar_hz", 10.0))
    return 1.0 / hz


def nearest_frames(t_query, t_ref, tolerance_s: float) -> np.ndarray:
    """Index (N,) of the nearest ``t_ref`` (sorted) to each ``t_query``; -1 where farther than ``tolerance_s``."""
    tq = np.asarray(t_query, float)
    tr = np.asarray(t_ref, float)
    if len(tr) == 0:
        return np.full(tq.shape, -1, np.int64)
    hi = np.clip(np.searchsorted(tr, tq), 1, max(len(tr) - 1, 1))
    lo = hi - 1
    if len(tr) == 1:
        idx = np.zeros(tq.shape, np.int64)
    else:
        idx = np.where(np.abs(tq - tr[lo]) <= np.abs(tr[hi] - tq), lo, hi)
    return np.where(np.abs(tr[idx] - tq) <= tolerance_s + 1e-9, idx, -1).astype(np.int64)


def align_pose_results(gt, poses: Iterable[PoseResults]) -> dict:
    """Scatter pose results onto the truth's (F, P) grid.

    Returns ``joints`` (F, P, 24, 3), ``theta`` (F, P, 24, 3), ``trans`` (F, P, 3) (NaN where no
    result), and counts: ``frames`` (results frames), ``unmatched_frames`` (no sweep within
    half a period), ``unknown_persons`` (person-frames whose id is not a true person),
    ``duplicates`` (a second result for the same sweep and person; the later one is kept).
    """
    F, P = np.asarray(gt.joints).shape[:2]
    ids = np.asarray(gt.person_ids, np.int64)
    col = {int(p): i for i, p in enumerate(ids)}
    out_j = np.full((F, P, NUM_JOINTS, 3), np.nan)
    out_th = np.full((F, P, NUM_JOINTS, 3), np.nan)
    out_tr = np.full((F, P, 3), np.nan)
    poses = list(poses)
    idx = nearest_frames([p.t for p in poses], gt.lidar_t, 0.5 * lidar_period_s(gt))
    filled = np.zeros((F, P), bool)
    unknown = dup = 0
    for f, frame in zip(idx, poses):
        if f < 0:
            continue
        for person in frame.persons:
            c = col.get(int(person.person_id))
            if c is None:
                unknown += 1
                continue
            dup += int(filled[f, c])
            filled[f, c] = True
            out_j[f, c] = person.joints
            out_th[f, c] = person.theta
            out_tr[f, c] = person.trans
    return {"joints": out_j, "theta": out_th, "trans": out_tr, "frames": len(poses),
            "unmatched_frames": int(np.sum(idx < 0)), "unknown_persons": unknown, "duplicates": dup}


def scored_joints(gt, joints=None) -> np.ndarray:
    """(24,) bool: the SMPL-24 joints scored: those of ``joints`` (a joint set name of
    :mod:`freecap_core.joint_sets`, e.g. ``"coco17"``, or SMPL joint names; None = all) that the
    truth has (finite somewhere)."""
    from freecap_core.joint_sets import smpl_slots

    has = np.any(np.isfinite(np.asarray(gt.joints, float)).all(-1), axis=(0, 1))
    if joints is None:
        return has
    want = np.zeros(NUM_JOINTS, bool)
    want[smpl_slots(joints)[1]] = True
    return has & want


def warmup_mask(gt, warmup_s: float) -> np.ndarray:
    """(F,) bool: the truth's sweeps at or after ``warmup_s`` s past the first sweep."""
    t = np.asarray(gt.lidar_t, float)
    return t >= (t[0] if len(t) else 0.0) + float(warmup_s) - 1e-9


def _truth_arrays(gt, joints=None, warmup_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    present = np.asarray(gt.present, bool) & warmup_mask(gt, warmup_s)[:, None]
    scored = scored_joints(gt, joints)
    gj = np.where(scored[:, None], np.asarray(gt.joints, float), np.nan)
    gj = np.where(present[..., None, None], gj, np.nan)
    theta = None
    if getattr(gt, "theta", None) is not None:
        theta = np.where(present[..., None, None], np.asarray(gt.theta, float), np.nan)
    return present, gj, theta


def _root_aligned_mm(pj: np.ndarray, gj: np.ndarray) -> float:
    """J Err (PS) when the truth may lack the pelvis: each skeleton's pelvis subtracted, or, where the
    truth has no pelvis, the mid-point of the two hips (of the prediction and the truth alike)."""
    pel_p, pel_g = pj[..., 0, :], gj[..., 0, :]
    hip_p, hip_g = 0.5 * (pj[..., 1, :] + pj[..., 2, :]), 0.5 * (gj[..., 1, :] + gj[..., 2, :])
    use_pel = np.all(np.isfinite(pel_g), -1, keepdims=True)
    rp = np.where(use_pel, pel_p, hip_p)
    rg = np.where(use_pel, pel_g, hip_g)
    err = np.linalg.norm((pj - rp[..., None, :]) - (gj - rg[..., None, :]), axis=-1)
    return 1000.0 * metrics.nanmean(err)


# --------------------------------------------------------------------------- scoring
def evaluate_persons(gt, poses: Iterable[PoseResults], *, joints=None, warmup_s: float = 0.0) -> dict:
    """Person metrics of pose results against the truth (means over the person-frames both have).

    joints: the joints to score (:func:`scored_joints`; the truth's own by default, NaN truth
    joints are skipped); warmup_s: sweeps in the first ``warmup_s`` s are not scored. Keys:
    j_err_ps_mm (pelvis-aligned; mid-hip aligned where the truth has no pelvis), j_err_pst_mm,
    pa_mpjpe_mm, max_joint_err_mm (largest world joint error), v_err_ps_mm / v_err_pst_mm
    (NaN: the results carry no mesh vertices), ang_err_livehps_deg, ang_err_global_deg (NaN
    without a truth theta), accel_err_mps2, coverage (share of present true person-frames with
    a result), person_frames (scored), joints_scored, plus the alignment counts of
    :func:`align_pose_results`.
    """
    al = align_pose_results(gt, poses)
    present, gj, gth = _truth_arrays(gt, joints, warmup_s)
    pj, pth = al["joints"], al["theta"]
    both = present & np.all(np.isfinite(pj), axis=(-1, -2))
    pj = np.where(both[..., None, None], pj, np.nan)
    gj_b = np.where(both[..., None, None], gj, np.nan)
    if gth is None:
        th_ok = np.zeros_like(both)
        gth = np.full(pth.shape, np.nan)
    else:
        th_ok = both & np.all(np.isfinite(pth), axis=(-1, -2)) & np.all(np.isfinite(gth), axis=(-1, -2))
    pth = np.where(th_ok[..., None, None], pth, np.nan)
    gth_b = np.where(th_ok[..., None, None], gth, np.nan)
    n_present = int(present.sum())
    d = np.linalg.norm(pj - gj_b, axis=-1)
    scored = scored_joints(gt, joints)
    full = bool(scored[0])
    return {
        "j_err_ps_mm": metrics.j_err_ps_mm(pj, gj_b) if full else _root_aligned_mm(pj, gj_b),
        "j_err_pst_mm": metrics.j_err_pst_mm(pj, gj_b),
        "pa_mpjpe_mm": metrics.pa_mpjpe_mm(pj, gj_b),
        "max_joint_err_mm": 1000.0 * float(np.nanmax(d)) if np.isfinite(d).any() else float("nan"),
        "joints_scored": int(scored.sum()),
        "v_err_ps_mm": float("nan"),
        "v_err_pst_mm": float("nan"),
        "ang_err_livehps_deg": metrics.ang_err_livehps_deg(pth, gth_b),
        "ang_err_global_deg": metrics.ang_err_global_deg(pth, gth_b),
        "accel_err_mps2": metrics.accel_err_mps2(pj, gj_b, lidar_period_s(gt)),
        "coverage": int(both.sum()) / n_present if n_present else float("nan"),
        "person_frames": int(both.sum()),
        "theta_person_frames": int(th_ok.sum()),
        "present_person_frames": n_present,
        "results_frames": al["frames"],
        "unmatched_frames": al["unmatched_frames"],
        "unknown_persons": al["unknown_persons"],
        "duplicates": al["duplicates"],
    }


def true_pairs(gt, camera_id: str, frame_indices: Iterable[int], lidar_seen: np.ndarray | None = None) -> np.ndarray:
    """Ground-truth (frame, person id, detection index) rows (N, 3) of one camera's frames.

    A detection of true person p in camera frame f is a true pair when p is present at the
    LiDAR sweep nearest to the frame's true LiDAR time and, with ``lidar_seen`` (F, P) bool,
    the LiDAR person stream reported p at that sweep (a person the LiDAR side never had cannot
    be matched); false-positive detections (-1) are never true pairs.
    """
    cam = gt.cameras[camera_id]
    present = np.asarray(gt.present, bool)
    if lidar_seen is not None:
        present = present & np.asarray(lidar_seen, bool)
    col = {int(p): i for i, p in enumerate(np.asarray(gt.person_ids, np.int64))}
    frames = np.asarray(sorted(set(int(f) for f in frame_indices)), np.int64)
    sweep = nearest_frames(np.asarray(cam.t_lidar, float)[frames] if len(frames) else np.zeros(0), gt.lidar_t,
                           0.5 * lidar_period_s(gt))
    rows = []
    for f, s in zip(frames, sweep):
        persons = np.asarray(cam.detection_persons(int(f)), np.int64)
        for d, p in enumerate(persons):
            c = col.get(int(p))
            if p >= 0 and c is not None and s >= 0 and present[s, c]:
                rows.append((int(f), int(p), d))
    return np.array(rows, np.int64).reshape(-1, 3)


def evaluate_camera(gt, camera_id: str, estimates: Iterable[CameraEstimate], lidar_seen: np.ndarray | None = None,
                    *, warmup_s: float = 0.0) -> dict:
    """Matching and pose metrics of one camera's estimates.

    Matching is scored on the frames whose true LiDAR time has a sweep within half a period
    (``match_frames``); pose on every frame of the truth. Keys: match_accuracy, matches_correct, matches_false, pairs_true, pairs_predicted,
    rot_err_deg / center_err_cm (mean over frames with a pose) and their medians, pose_frames
    (share of evaluated frames with a pose), clock_err_ms (mean |estimated - true offset| over
    frames with a pose; NaN when the truth has no offset) and clock_err_final_ms (the same for
    the last frame with a pose), frames (evaluated), truth_frames, bad_frames (estimates whose
    seq is not a frame of the truth). warmup_s: frames whose true LiDAR time is in the first
    ``warmup_s`` s of the truth's sweeps are not scored. A truth without per-detection persons
    gives no matching figures, one without poses no pose errors (NaN).
    """
    if camera_id not in gt.cameras:
        raise EvaluationError(f"camera {camera_id!r}: not in the ground truth (has {sorted(gt.cameras)})")
    cam = gt.cameras[camera_id]
    nfc = len(cam.t_lidar)
    t0 = float(np.asarray(gt.lidar_t, float)[0]) if len(gt.lidar_t) else 0.0
    tl = np.asarray(cam.t_lidar, float)
    est = [e for e in estimates if 0 <= e.seq < nfc and tl[e.seq] >= t0 + warmup_s - 1e-9]
    bad = sum(1 for e in estimates if not 0 <= e.seq < nfc)
    seqs = np.array([e.seq for e in est], np.int64)
    # matching is scored on frames with a LiDAR sweep within half a period of their true time
    sweep = nearest_frames(np.asarray(cam.t_lidar, float)[seqs] if len(seqs) else np.zeros(0), gt.lidar_t,
                           0.5 * lidar_period_s(gt))
    scorable = [e for e, sw in zip(est, sweep) if sw >= 0]
    has_det = bool(getattr(cam, "has_detections", True))  # a hand-made truth with detection_persons() has them
    if has_det:
        pred = [np.column_stack([np.full(len(e.matches), e.seq), e.matches]) for e in scorable if len(e.matches)]
        pred_rows = np.concatenate(pred).astype(np.int64) if pred else np.zeros((0, 3), np.int64)
        score = metrics.matching_scores(pred_rows, true_pairs(gt, camera_id, [e.seq for e in scorable], lidar_seen))
    else:
        score = metrics.matching_scores(np.zeros((0, 3), np.int64), np.zeros((0, 3), np.int64))
    with_pose = sorted((e for e in est if e.has_pose), key=lambda e: e.seq)
    if with_pose and getattr(cam, "R_cam_from_world", None) is not None:
        s = np.array([e.seq for e in with_pose])
        R = np.stack([e.R_cam_from_world for e in with_pose])
        t = np.stack([e.t_cam_from_world for e in with_pose])
        Rg = np.asarray(cam.R_cam_from_world, float)[s]
        tg = np.asarray(cam.t_cam_from_world, float)[s]
        rot = metrics.rotation_error_deg(R, Rg)
        cen = metrics.center_error_cm(R, t, Rg, tg)
    else:
        rot = cen = np.array([np.nan])
    true_off = getattr(cam, "clock_offset_s", None)
    clock = (1000.0 * np.abs(np.array([e.clock_offset_s for e in with_pose]) - float(true_off))
             if true_off is not None and with_pose else np.array([np.nan]))
    return {
        "match_accuracy": score.accuracy if has_det else float("nan"),
        "matches_correct": score.num_correct,
        "matches_false": score.num_false,
        "pairs_true": score.num_gt,
        "pairs_predicted": score.num_pred,
        "rot_err_deg": metrics.nanmean(rot),
        "rot_err_deg_median": float(np.nanmedian(rot)) if np.isfinite(rot).any() else float("nan"),
        "center_err_cm": metrics.nanmean(cen),
        "center_err_cm_median": float(np.nanmedian(cen)) if np.isfinite(cen).any() else float("nan"),
        "clock_err_ms": metrics.nanmean(clock),
        "clock_err_final_ms": float(clock[-1]),
        "pose_frames": len(with_pose) / len(est) if est else float("nan"),
        "frames": len(np.unique(seqs)),
        "match_frames": len(scorable),
        "truth_frames": nfc,
        "bad_frames": bad,
    }


def evaluate_truth(gt, poses: Iterable[PoseResults], estimates: Mapping[str, Iterable[CameraEstimate]], *,
                   lidar_seen: np.ndarray | None = None, joints=None, warmup_s: float = 0.0) -> dict:
    """The full report: ``{"persons": {...} or None, "cameras": {id: {...}}, "rows": [...]}``.

    ``lidar_seen`` (F, P) bool: persons the LiDAR stream reported per sweep (:func:`lidar_presence`),
    restricting the true matching pairs. ``joints``: the joints to score (:func:`scored_joints`);
    ``warmup_s``: the first seconds are not scored (persons and cameras). ``rows`` is the table
    :func:`format_table` prints and ``freecap eval --json`` emits. Cameras the truth does not
    have are left out.
    """
    if not warmup_s >= 0:
        raise EvaluationError(f"warmup_s: must be >= 0, got {warmup_s!r}")
    poses = list(poses)
    persons = evaluate_persons(gt, poses, joints=joints, warmup_s=warmup_s) if poses else None
    cameras = {cid: evaluate_camera(gt, cid, est, lidar_seen, warmup_s=warmup_s)
               for cid, est in sorted(estimates.items()) if cid in gt.cameras}
    return {"persons": persons, "cameras": cameras, "rows": report_rows(persons, cameras)}


# --------------------------------------------------------------------------- table
_PERSON_ROWS = (
    ("J Err (PS)", "j_err_ps_mm", "mm", "person_frames"),
    ("J Err (PST)", "j_err_pst_mm", "mm", "person_frames"),
    ("PA-MPJPE", "pa_mpjpe_mm", "mm", "person_frames"),
    ("max joint error", "max_joint_err_mm", "mm", "person_frames"),
    ("joints scored", "joints_scored", "count", None),
    ("V Err (PS)", "v_err_ps_mm", "mm", None),
    ("V Err (PST)", "v_err_pst_mm", "mm", None),
    ("Ang Err (LiveHPS, |angle| diff)", "ang_err_livehps_deg", "deg", "theta_person_frames"),
    ("Ang Err (global geodesic)", "ang_err_global_deg", "deg", "theta_person_frames"),
    ("Accel Err", "accel_err_mps2", "m/s^2", "person_frames"),
    ("coverage", "coverage", "share", "present_person_frames"),
    ("unknown person ids", "unknown_persons", "count", None),
    ("results frames off the sweeps", "unmatched_frames", "count", "results_frames"),
)
_CAMERA_ROWS = (
    ("match accuracy", "match_accuracy", "share", "pairs_true"),
    ("false matches", "matches_false", "count", "pairs_predicted"),
    ("rotation error (mean)", "rot_err_deg", "deg", None),
    ("rotation error (median)", "rot_err_deg_median", "deg", None),
    ("centre error (mean)", "center_err_cm", "cm", None),
    ("centre error (median)", "center_err_cm_median", "cm", None),
    ("clock offset error", "clock_err_ms", "ms", None),
    ("clock offset error (final)", "clock_err_final_ms", "ms", None),
    ("frames with a pose", "pose_frames", "share", "frames"),
    ("frames evaluated", "frames", "count", "truth_frames"),
)


def _num(v):
    """JSON-safe number: NaN/inf -> None, numpy scalars -> Python."""
    if v is None:
        return None
    v = float(v) if not isinstance(v, (int, np.integer)) else int(v)
    return None if isinstance(v, float) and not math.isfinite(v) else v


def report_rows(persons: dict | None, cameras: Mapping[str, dict]) -> list[dict]:
    """Long-format rows ``{"section", "metric", "value", "unit", "n"}`` (value None = not available)."""
    rows = []
    if persons is not None:
        for label, key, unit, n in _PERSON_ROWS:
            rows.append({"section": "persons", "metric": label, "value": _num(persons[key]), "unit": unit,
                         "n": None if n is None else int(persons[n])})
    for cid, c in cameras.items():
        for label, key, unit, n in _CAMERA_ROWS:
            rows.append({"section": f"camera {cid}", "metric": label, "value": _num(c[key]), "unit": unit,
                         "n": None if n is None else int(c[n])})
    if len(cameras) > 1:
        tot_true = sum(c["pairs_true"] for c in cameras.values())
        tot_ok = sum(c["matches_correct"] for c in cameras.values())
        rows.append({"section": "cameras (all)", "metric": "match accuracy",
                     "value": _num(tot_ok / tot_true if tot_true else float("nan")), "unit": "share", "n": tot_true})
        rows.append({"section": "cameras (all)", "metric": "false matches",
                     "value": sum(c["matches_false"] for c in cameras.values()), "unit": "count",
                     "n": sum(c["pairs_predicted"] for c in cameras.values())})
    return rows


def format_table(rows: list[dict]) -> str:
    """Rows as an aligned text table (``n/a`` for unavailable values)."""
    def fmt(v, unit):
        if v is None:
            return "n/a"
        if unit == "count":
            return str(int(v))
        if unit == "share":
            return f"{100.0 * v:.1f} %"
        return f"{v:.2f}"

    table = [("section", "metric", "value", "unit", "n")]
    for r in rows:
        table.append((r["section"], r["metric"], fmt(r["value"], r["unit"]), "" if r["unit"] == "share" else r["unit"],
                      "" if r["n"] is None else str(r["n"])))
    widths = [max(len(row[i]) for row in table) for i in range(5)]
    lines = []
    for k, row in enumerate(table):
        cells = [row[0].ljust(widths[0]), row[1].ljust(widths[1]), row[2].rjust(widths[2]), row[3].ljust(widths[3]),
                 row[4].rjust(widths[4])]
        lines.append("  ".join(cells).rstrip())
        if k == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)
