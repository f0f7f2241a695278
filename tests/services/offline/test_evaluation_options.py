"""``freecap eval`` on outside data: a minimal ground truth, any joint subset, --warmup-s, the final clock error."""

from __future__ import annotations

import json

import numpy as np
import pytest

from freecap_core.frames import CameraEstimate, PersonResult, PoseResults
from freecap_core.skeleton import COCO_TO_SMPL_DIRECT
from freecap_core.synthetic.truth import CameraTruth, GroundTruth
from services.bus.recording import RecordingWriter
from services.cli import main
from services.offline import evaluation as ev


def _truth(rng, F=30, P=2, coco_only=False):
    J = rng.normal(size=(F, P, 24, 3)) * 0.3 + [8.0, 0.0, 0.0]
    if coco_only:  # an outside data set annotated in COCO-17: no pelvis, spine, neck, head, feet, hands
        keep = np.zeros(24, bool)
        keep[COCO_TO_SMPL_DIRECT[:, 1]] = True
        J[:, :, ~keep] = np.nan
    return GroundTruth(person_ids=[3, 5], lidar_t=np.arange(F) * 0.1, joints=J,
                       cameras={"cam0": CameraTruth("cam0", t_lidar=np.arange(F) * 0.1, clock_offset_s=0.05)})


def _results(gt, offset, first_bad=0):
    out = []
    for f, t in enumerate(gt.lidar_t):
        persons = []
        for k, pid in enumerate(gt.person_ids):
            X = np.nan_to_num(gt.joints[f, k], nan=1.0) + offset
            if f < first_bad:
                X = X + [0.0, 0.5, 0.0]  # a bad start (before the warm-up ends)
            persons.append(PersonResult(int(pid), X, np.zeros((24, 3)), X[0], 1.7, np.ones(23)))
        out.append(PoseResults(float(t), f, tuple(persons)))
    return out


def _estimates(offsets):
    return [CameraEstimate("cam0", 0.1 * k, 0.1 * k, k, np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.eye(3),
                           np.zeros(3), np.eye(3), (640, 480), clock_offset_s=o) for k, o in enumerate(offsets)]


def test_minimal_truth_coco_subset_warmup_and_final_clock(tmp_path, capsys):
    rng = np.random.default_rng(0)
    gt = _truth(rng, coco_only=True)
    res = _results(gt, offset=np.array([0.0, 0.0, 0.02]), first_bad=10)
    est = _estimates(np.linspace(0.15, 0.05, 30))  # converging to the true 0.05 s
    rep = ev.evaluate_truth(gt, res, {"cam0": est}, warmup_s=1.0)
    p, c = rep["persons"], rep["cameras"]["cam0"]
    assert p["joints_scored"] == 12
    assert p["j_err_ps_mm"] == pytest.approx(0.0, abs=1e-6)  # mid-hip aligned: a pure shift scores 0
    assert p["j_err_pst_mm"] == pytest.approx(20.0, abs=1e-6) and p["max_joint_err_mm"] == pytest.approx(20.0)
    assert np.isnan(p["ang_err_global_deg"])  # no theta in the truth
    assert c["clock_err_final_ms"] == pytest.approx(0.0, abs=1e-9) and c["clock_err_ms"] > 10
    assert np.isnan(c["match_accuracy"]) and np.isnan(c["rot_err_deg"])  # no detections / poses in the truth
    # without the warm-up the bad start counts
    rep0 = ev.evaluate_truth(gt, res, {"cam0": est})
    assert rep0["persons"]["j_err_pst_mm"] > 100 and rep0["persons"]["person_frames"] == 60
    assert rep["persons"]["person_frames"] == 40
    # a subset of the subset
    p2 = ev.evaluate_persons(gt, res, joints=["left_knee", "right_knee"], warmup_s=1.0)
    assert p2["joints_scored"] == 2
    # through the command line: recording with the minimal truth, results as a recording
    rec, out = tmp_path / "rec", tmp_path / "res"
    with RecordingWriter(rec):
        pass
    gt.save(rec / "ground_truth.npz")
    with RecordingWriter(out) as w:
        for r in res:
            w.append("results.smpl", r)
        for e in est:
            w.append("camera.cam0.estimate", e)
    assert main(["eval", str(rec), str(out), "--json", "--warmup-s", "1", "--joints", "coco17"]) == 0
    rows = {(r["section"], r["metric"]): r for r in json.loads(capsys.readouterr().out)["rows"]}
    assert rows[("persons", "J Err (PST)")]["value"] == pytest.approx(20.0, abs=1e-3)
    assert rows[("persons", "joints scored")]["value"] == 12
    assert rows[("camera cam0", "clock offset error (final)")]["value"] == pytest.approx(0.0, abs=1e-3)
    assert main(["eval", str(rec), str(out), "--joints", "nose"]) == 2
