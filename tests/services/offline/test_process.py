"""``freecap process``: a recording through the offline pipeline into a results recording that
``freecap eval`` and ``freecap export`` read; deterministic; partial LiDAR skeletons on the wire."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import coco17_recording

from services.bus.recording import Recording, RecordingWriter
from services.cli import main
from services.offline.evaluation import align_pose_results, load_ground_truth, read_results
from services.offline.process import ProcessError, process_recording


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("proc") / "rec"
    assert main(["simulate", "--scene", "mixed5", "--seconds", "3", "--seed", "1", "--no-points", "-o", str(out),
                 "--quiet"]) == 0
    return out


def _eval(rec, res, capsys):
    capsys.readouterr()
    assert main(["eval", str(rec), str(res), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    return {(r["section"], r["metric"]): r["value"] for r in rows}


def test_process_then_eval_and_export(recording, tmp_path, capsys):
    res = tmp_path / "res"
    assert main(["process", str(recording), "-o", str(res), "--json"]) == 0
    cap = capsys.readouterr()
    summary = json.loads(cap.out)
    assert summary["lidar_frames"] == 30 and summary["cameras"] == ["cam0", "cam1"]
    assert "freecap process [" in cap.err and "100.0%" in cap.err  # the progress bar
    rec = Recording(res)
    assert {"results.smpl", "fused.joints", "camera.cam0.estimate", "camera.cam1.estimate"} <= set(rec.streams)
    got = _eval(recording, res, capsys)
    # mixed5, 3 s, seed 1 (bench accuracy figures: 40 mm over 10 s); coverage = people in the LiDAR's view
    assert got[("persons", "J Err (PS)")] < 55.0 and got[("persons", "coverage")] > 0.9
    assert got[("camera cam0", "match accuracy")] > 0.85
    # per-person confidence of the fused joints travels with the results
    pr = next(rec.iter_frames("results.smpl")).persons[0]
    assert pr.confidence is not None and pr.confidence.shape == (24,)
    assert main(["export", str(res), "-f", "json", "-o", str(tmp_path / "exp"), "-q"]) == 0
    assert len(list((tmp_path / "exp").glob("person_*.json"))) == 5
    # LiDAR only and one camera
    assert main(["process", str(recording), "-o", str(tmp_path / "lo"), "--lidar-only", "-q"]) == 0
    assert not [s for s in Recording(tmp_path / "lo").streams if s.endswith(".estimate")]
    lo = _eval(recording, tmp_path / "lo", capsys)
    assert lo[("persons", "J Err (PS)")] > got[("persons", "J Err (PS)")]
    assert main(["process", str(recording), "-o", str(tmp_path / "c1"), "--cameras", "cam1", "-q"]) == 0
    assert [s for s in Recording(tmp_path / "c1").streams if s.endswith(".estimate")] == ["camera.cam1.estimate"]


def test_two_runs_give_identical_results(recording, tmp_path):
    for name in ("a", "b"):
        process_recording(recording, tmp_path / name)
    ra, rb = Recording(tmp_path / "a"), Recording(tmp_path / "b")
    assert ra.streams == rb.streams
    for s in ra.streams:
        assert list(ra.iter_bytes(s)) == list(rb.iter_bytes(s)), s


def test_errors(recording, tmp_path, capsys):
    assert main(["process", str(recording), "-o", str(tmp_path / "x"), "--cameras", "nope", "-q"]) == 2
    assert "nope" in capsys.readouterr().err
    empty = tmp_path / "empty"
    with RecordingWriter(empty):
        pass
    with pytest.raises(ProcessError, match="lidar"):
        process_recording(empty, tmp_path / "y")
    assert main(["process", str(recording), "-o", str(tmp_path / "x"), "-q"]) == 0
    assert main(["process", str(recording), "-o", str(tmp_path / "x"), "-q"]) == 2  # exists: needs --overwrite
    assert main(["process", str(recording), "-o", str(tmp_path / "x"), "-q", "--overwrite"]) == 0


def test_partial_skeletons_from_a_coco17_lidar_model(recording, tmp_path, capsys):
    """An outside LiDAR model sending COCO-17 joints (joint_set on the wire, 10 % of them NaN, no
    centroids): processed like any recording, every fused joint near the truth."""
    part = tmp_path / "coco"
    coco17_recording(recording, part, drop=0.1)
    assert main(["process", str(part), "-o", str(tmp_path / "res"), "-q"]) == 0
    got = _eval(part, tmp_path / "res", capsys)
    assert got[("persons", "J Err (PS)")] < 65.0
    gt = load_ground_truth(part / "ground_truth.npz")
    poses, _ = read_results(tmp_path / "res")
    J = align_pose_results(gt, poses)["joints"]
    assert np.nanmax(np.linalg.norm(J - gt.joints, axis=-1)) < 0.6
    conf = np.array([p.confidence for fr in poses for p in fr.persons])
    assert np.all(conf[:, [3, 6, 9]] < 1.0)  # spine: only what the cameras add
