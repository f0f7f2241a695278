"""``freecap eval`` (services/evaluation.py): results equal to the truth score ~0, known
perturbations score what they should.

Results travel as float32 on the wire (joints, theta): a position of ~5 m is rounded by up to
~0.5 um, so "zero" errors are below 0.01 mm and 0.001 deg, and a 10 mm offset reads 10 mm to
within 0.01 mm.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pytest
from helpers import rot

from freecap_core.frames import CameraEstimate, PersonResult, PoseResults
from freecap_core.kinematics import forward_kinematics, heading_orientation
from freecap_core.skeleton import template_offsets
from services.bus.recording import RecordingWriter
from services.offline import evaluation as ev


@dataclass
class FakeCamera:
    """The attributes of synthetic.CameraTruth that evaluation uses."""

    t_lidar: np.ndarray
    R_cam_from_world: np.ndarray
    t_cam_from_world: np.ndarray
    dets: list  # per frame: (D,) true person id per detection, -1 false positive
    clock_offset_s: float = 0.25

    def detection_persons(self, i):
        return np.asarray(self.dets[i], np.int64)


@dataclass
class FakeTruth:
    lidar_t: np.ndarray
    person_ids: np.ndarray
    joints: np.ndarray
    theta: np.ndarray
    trans: np.ndarray
    present: np.ndarray
    cameras: dict = field(default_factory=dict)
    lidar_hz: float = 10.0


def make_truth(seed=0, F=20, hz=10.0):
    """Two people walking for F sweeps; person 9 enters at sweep 3; one camera at 2x the sweep rate."""
    rng = np.random.default_rng(seed)
    ids = np.array([4, 9])
    P = len(ids)
    t = np.arange(F) / hz
    theta = rng.normal(scale=0.2, size=(F, P, 24, 3))
    theta[:, :, 0] = heading_orientation(rng.uniform(-3, 3, size=(F, P)))
    trans = np.stack([np.column_stack([1.0 * t, 5.0 + 0.2 * t, np.full(F, -0.85)]),
                      np.column_stack([-3.0 + 0.5 * t, 8.0 - 0.3 * t, np.full(F, -0.8)])], axis=1)
    joints = forward_kinematics(theta, trans, template_offsets(np.array([1.7, 1.6])))
    present = np.ones((F, P), bool)
    present[:3, 1] = False
    joints[~present] = np.nan
    Fc = 2 * F
    tl = np.arange(Fc) / (2 * hz)
    R = np.stack([rot("zx", [10 + i, -100]) for i in range(Fc)])
    c = np.column_stack([np.linspace(0, 2, Fc), np.full(Fc, -6.0), np.full(Fc, 0.3)])
    tc = -np.einsum("fij,fj->fi", R, c)
    dets = [[4, 9, -1] if i >= 6 else [-1, 4] for i in range(Fc)]
    cam = FakeCamera(tl, R, tc, dets)
    return FakeTruth(t, ids, joints, theta, trans, present, {"cam0": cam}, hz)


def truth_results(gt, *, offset=(0.0, 0.0, 0.0), drop=()):
    """PoseResults equal to the truth (+ a world offset), skipping (frame, person) pairs in ``drop``."""
    out = []
    for f, t in enumerate(gt.lidar_t):
        persons = tuple(
            PersonResult(int(pid), gt.joints[f, p] + offset, gt.theta[f, p], gt.trans[f, p] + offset, 1.7,
                         np.ones(23))
            for p, pid in enumerate(gt.person_ids) if gt.present[f, p] and (f, p) not in drop
        )
        out.append(PoseResults(float(t) + 0.01, f, persons))  # 10 ms off the sweep: still the nearest
    return out


def truth_estimates(gt, cid="cam0", *, R_err=None, c_err=(0.0, 0.0, 0.0), swap=()):
    R_err = np.eye(3) if R_err is None else R_err
    cam = gt.cameras[cid]
    out = []
    for f in range(len(cam.t_lidar)):
        persons = cam.detection_persons(f)
        s = int(np.argmin(np.abs(gt.lidar_t - cam.t_lidar[f])))
        rows = [(int(p), d) for d, p in enumerate(persons) if p >= 0 and gt.present[s, list(gt.person_ids).index(p)]]
        if f in swap and len(rows) == 2:
            rows = [(rows[0][0], rows[1][1]), (rows[1][0], rows[0][1])]
        R = R_err @ cam.R_cam_from_world[f]
        c = -cam.R_cam_from_world[f].T @ cam.t_cam_from_world[f] + np.asarray(c_err)
        m = np.array(rows, np.int64).reshape(-1, 2)
        out.append(CameraEstimate(cid, float(cam.t_lidar[f]) - 0.25, float(cam.t_lidar[f]), f, m, np.ones(len(m)),
                                  np.arange(len(m)), R, -R @ c, np.eye(3) * 1000 + [[0, 0, 320], [0, 0, 240], [0, 0, 0]],
                                  (640, 480), 0.25 + 0.002, 1.0, 12))
    return out


def test_truth_as_results_scores_zero():
    gt = make_truth()
    rep = ev.evaluate_truth(gt, truth_results(gt), {"cam0": truth_estimates(gt)})
    p = rep["persons"]
    for k in ("j_err_ps_mm", "j_err_pst_mm", "pa_mpjpe_mm", "ang_err_livehps_deg", "ang_err_global_deg",
              "accel_err_mps2"):
        assert p[k] == pytest.approx(0.0, abs=1e-9), k
    assert p["coverage"] == 1.0 and p["person_frames"] == 2 * 20 - 3 and p["unknown_persons"] == 0
    assert np.isnan(p["v_err_ps_mm"])  # no vertices in template results
    c = rep["cameras"]["cam0"]
    assert c["match_accuracy"] == 1.0 and c["matches_false"] == 0
    # true pairs: 40 frames; person 4 in all; person 9 from frame 6 on (present from sweep 3 = frame 6)
    assert c["pairs_true"] == 40 + 34
    assert c["rot_err_deg"] == pytest.approx(0.0, abs=1e-6) and c["center_err_cm"] == pytest.approx(0.0, abs=1e-9)
    assert c["clock_err_ms"] == pytest.approx(2.0)
    assert c["pose_frames"] == 1.0 and c["frames"] == 40


def test_known_perturbations():
    gt = make_truth(1)
    rep = ev.evaluate_truth(gt, truth_results(gt, offset=(0.0, 0.010, 0.0), drop={(5, 0), (6, 0)}),
                            {"cam0": truth_estimates(gt, R_err=rot("y", 2.0), c_err=(0.03, 0.0, -0.04), swap={10, 11})})
    p = rep["persons"]
    assert p["j_err_pst_mm"] == pytest.approx(10.0, rel=1e-9)  # +10 mm everywhere
    assert p["j_err_ps_mm"] == pytest.approx(0.0, abs=1e-9)  # translation only
    assert p["pa_mpjpe_mm"] == pytest.approx(0.0, abs=1e-6)
    assert p["accel_err_mps2"] == pytest.approx(0.0, abs=1e-6)  # a constant offset does not accelerate
    assert p["person_frames"] == 37 - 2 and p["coverage"] == pytest.approx(35 / 37)
    c = rep["cameras"]["cam0"]
    assert c["rot_err_deg"] == pytest.approx(2.0, rel=1e-9)
    assert c["center_err_cm"] == pytest.approx(5.0, rel=1e-9)  # (3, 0, -4) cm
    # frames 10 and 11 have both persons swapped: 4 of 74 true pairs missed, 4 false
    assert (c["matches_correct"], c["matches_false"], c["pairs_true"]) == (70, 4, 74)
    assert c["match_accuracy"] == pytest.approx(70 / 74)


def test_unknown_ids_false_positive_matches_and_off_sweep_frames():
    gt = make_truth(2)
    res = truth_results(gt)
    p0 = res[4].persons[0]
    res[4] = PoseResults(res[4].t, 4, res[4].persons + (PersonResult(77, p0.joints, p0.theta, p0.trans, 1.7, np.ones(23)),))
    res.append(PoseResults(gt.lidar_t[-1] + 0.2, 99, res[0].persons))  # two periods past the end: no sweep
    est = truth_estimates(gt)
    e = est[7]  # frame 7 detections [4, 9, -1]: also match the false positive (index 2) to person 9
    est[7] = CameraEstimate(e.camera_id, e.t, e.t_lidar, e.seq, np.vstack([e.matches, [[9, 2]]]), np.ones(3),
                            np.arange(3), e.R_cam_from_world, e.t_cam_from_world, e.K, e.image_size, 0.25)
    est.append(CameraEstimate("cam0", 0.0, 0.0, 500, np.zeros((0, 2), int), np.zeros(0), np.zeros(0, int), None,
                              None, np.eye(3), (640, 480)))  # no such frame
    rep = ev.evaluate_truth(gt, res, {"cam0": est})
    p = rep["persons"]
    assert p["unknown_persons"] == 1 and p["unmatched_frames"] == 1
    assert p["j_err_pst_mm"] == pytest.approx(0.0, abs=1e-9)
    c = rep["cameras"]["cam0"]
    assert c["matches_false"] == 1 and c["match_accuracy"] == 1.0 and c["bad_frames"] == 1
    with pytest.raises(ev.EvaluationError, match="not in the ground truth"):
        ev.evaluate_camera(gt, "cam9", est)


def test_nearest_frames():
    t = np.array([0.0, 0.1, 0.2, 0.3])
    np.testing.assert_array_equal(ev.nearest_frames([0.01, 0.149, 0.151, -0.04, -0.06, 0.36], t, 0.05),
                                  [0, 1, 2, 0, -1, -1])
    np.testing.assert_array_equal(ev.nearest_frames([0.2], np.array([0.2]), 0.05), [0])
    np.testing.assert_array_equal(ev.nearest_frames([0.2], np.zeros(0), 0.05), [-1])


def test_rows_and_table():
    gt = make_truth(3)
    rep = ev.evaluate_truth(gt, truth_results(gt, offset=(0.01, 0, 0)), {"cam0": truth_estimates(gt)})
    rows = rep["rows"]
    by = {(r["section"], r["metric"]): r for r in rows}
    assert by[("persons", "J Err (PST)")]["value"] == pytest.approx(10.0)
    assert by[("persons", "J Err (PST)")]["unit"] == "mm" and by[("persons", "J Err (PST)")]["n"] == 37
    assert by[("persons", "V Err (PS)")]["value"] is None  # NaN -> None: JSON-safe
    assert by[("camera cam0", "match accuracy")]["value"] == 1.0
    json.dumps({"rows": rows}, allow_nan=False)
    table = ev.format_table(rows)
    assert "J Err (PS)" in table and "camera cam0" in table and "n/a" in table and "100.0 %" in table


def _write_results(path, poses, estimates):
    with RecordingWriter(path) as w:
        for fr in poses:
            w.append("results.smpl", fr)
        for cid, est in estimates.items():
            for e in est:
                w.append(f"camera.{cid}.estimate", e)


def test_read_results_and_missing_truth(tmp_path):
    gt = make_truth(4)
    _write_results(tmp_path / "res", truth_results(gt), {"cam0": truth_estimates(gt)})
    poses, est = ev.read_results(tmp_path / "res")
    assert len(poses) == 20 and list(est) == ["cam0"] and len(est["cam0"]) == 40
    rep = ev.evaluate_truth(gt, poses, est)  # through the wire: float32 rounding only
    assert rep["persons"]["j_err_pst_mm"] < 0.01 and rep["persons"]["ang_err_global_deg"] < 1e-3
    assert rep["cameras"]["cam0"]["rot_err_deg"] < 1e-6  # poses travel as float64
    with pytest.raises(ev.EvaluationError, match="no ground_truth.npz"):
        ev.evaluate(tmp_path / "res", tmp_path / "res")
    from services.cli import main

    assert main(["eval", str(tmp_path / "res"), str(tmp_path / "res")]) == 2
    with RecordingWriter(tmp_path / "empty"):
        pass
    (tmp_path / "empty" / "ground_truth.npz").write_bytes(b"")
    with pytest.raises(ev.EvaluationError, match="nothing|no 'results.smpl'"):
        ev.evaluate(tmp_path / "empty", tmp_path / "empty")
    with pytest.raises(ev.EvaluationError, match="not a readable ground-truth file"):
        ev.evaluate(tmp_path / "empty", tmp_path / "res")  # the empty ground_truth.npz


# ----------------------------------------------------------------------- end to end, synthetic scene
def _record_scene(path, scene):
    """The recording `freecap simulate` writes for this scene (same preset, seed, seconds: same truth)."""
    from services.offline.simulate import simulate_recording

    simulate_recording(scene.config.name, path, seed=scene.seed, seconds=scene.seconds, points=False, progress=False)


def _scene_results(scene, *, offset=0.0, R_err=None):
    """The truth written as pipeline results: pose results per sweep, estimates per camera frame."""
    gt = scene.ground_truth
    poses = []
    for f, t in enumerate(gt.lidar_t):
        persons = tuple(PersonResult(int(pid), gt.joints[f, p] + offset, gt.theta[f, p], gt.trans[f, p] + offset,
                                     float(gt.heights_m[p]), gt.bone_scale[p])
                        for p, pid in enumerate(gt.person_ids) if gt.present[f, p])
        poses.append(PoseResults(float(t), f, persons))
    emitted = {f: set(scene.lidar_persons(f).track_ids.tolist()) for f in range(len(gt.lidar_t))}
    estimates = {}
    for cid, cam in gt.cameras.items():
        out = []
        for i in range(cam.num_frames):
            s = int(np.argmin(np.abs(gt.lidar_t - cam.t_lidar[i])))
            m = np.array([(p, d) for d, p in enumerate(cam.detection_persons(i)) if p >= 0 and p in emitted[s]],
                         np.int64).reshape(-1, 2)
            R = cam.R_cam_from_world[i] if R_err is None else R_err @ cam.R_cam_from_world[i]
            c = cam.center_world()[i]
            out.append(CameraEstimate(cid, float(cam.t_cam[i]), float(cam.t_lidar[i]), i, m, np.ones(len(m)),
                                      np.arange(len(m)), R, -R @ c, cam.K, (cam.width, cam.height),
                                      cam.clock_offset_s))
        estimates[cid] = out
    return poses, estimates


@pytest.mark.parametrize("same_dir", [True, False])
def test_end_to_end_on_a_synthetic_scene(tmp_path, same_dir, capsys):
    synthetic = pytest.importorskip("freecap_core.synthetic")
    from services.cli import main

    scene = synthetic.build_scene("mixed5", seed=0, seconds=2.0)
    rec = tmp_path / "rec"
    _record_scene(rec, scene)
    res = rec if same_dir else tmp_path / "res"
    poses, estimates = _scene_results(scene)
    if same_dir:  # results appended to the recording itself (RecordingWriter refuses an existing one)
        _append_results(rec, poses, estimates)
    else:
        _write_results(res, poses, estimates)
    rep = ev.evaluate(rec, res)
    p = rep["persons"]
    assert p["j_err_pst_mm"] < 0.01 and p["j_err_ps_mm"] < 0.01 and p["pa_mpjpe_mm"] < 0.01
    assert p["ang_err_livehps_deg"] < 1e-3 and p["ang_err_global_deg"] < 1e-3 and p["accel_err_mps2"] < 0.01
    assert p["coverage"] == 1.0 and p["person_frames"] == 20 * 5
    for cid, c in rep["cameras"].items():
        assert c["match_accuracy"] == 1.0 and c["matches_false"] == 0 and c["pairs_true"] > 0, cid
        assert c["rot_err_deg"] < 1e-6 and c["center_err_cm"] < 1e-6 and c["clock_err_ms"] < 1e-6
    # the CLI prints the same numbers
    assert main(["eval", str(rec), str(res), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert {r["section"] for r in rows} == {"persons", "camera cam0", "camera cam1", "cameras (all)"}
    assert main(["eval", str(rec), str(res)]) == 0
    assert "J Err (PST)" in capsys.readouterr().out


def test_end_to_end_known_perturbations(tmp_path):
    synthetic = pytest.importorskip("freecap_core.synthetic")
    scene = synthetic.build_scene("mixed5", seed=1, seconds=2.0)
    _record_scene(tmp_path / "rec", scene)
    poses, estimates = _scene_results(scene, offset=np.array([0.0, 0.0, 0.010]), R_err=rot("x", 1.5))
    _write_results(tmp_path / "res", poses, estimates)
    rep = ev.evaluate(tmp_path / "rec", tmp_path / "res")
    assert rep["persons"]["j_err_pst_mm"] == pytest.approx(10.0, abs=0.01)  # +10 mm -> 10 mm (float32 wire)
    assert rep["persons"]["j_err_ps_mm"] < 0.01
    for c in rep["cameras"].values():
        assert c["rot_err_deg"] == pytest.approx(1.5, abs=1e-6)
        # the centre was kept, only the rotation changed
        assert c["center_err_cm"] < 1e-6


def _append_results(path, poses, estimates):
    """Append result streams to an existing recording (what a live pipeline recording does)."""
    from services.bus import schema

    streams = path / "streams"
    with open(streams / "results.smpl.fcr", "ab") as f:
        for fr in poses:
            b = schema.encode(fr)
            f.write(len(b).to_bytes(4, "little") + b)
    for cid, est in estimates.items():
        with open(streams / f"camera.{cid}.estimate.fcr", "ab") as f:
            for e in est:
                b = schema.encode(e)
                f.write(len(b).to_bytes(4, "little") + b)
