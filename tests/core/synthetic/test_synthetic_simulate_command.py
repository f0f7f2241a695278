"""``freecap simulate`` end to end: a 2-second scene into a recording, read back."""

from __future__ import annotations

import json

import numpy as np

from freecap_core.frames import CameraKeypoints, LidarPersons, LidarSweep
from freecap_core.synthetic import GroundTruth, build_scene
from services.bus.recording import Recording
from services.cli import main


def test_simulate_writes_a_readable_recording(tmp_path, capsys):
    out = tmp_path / "rec"
    rc = main(["simulate", "--scene", "mixed5", "--seconds", "2", "--seed", "7", "-o", str(out), "--json"])
    assert rc == 0
    cap = capsys.readouterr()
    rows = json.loads(cap.out)["rows"]
    assert rows[0]["scene"] == "mixed5" and rows[0]["speed_x"] > 0
    assert "simulated 2 s in" in cap.err and "x real time" in cap.err and "%" in cap.err  # progress bar
    rec = Recording(out)
    assert set(rec.streams) == {"lidar.lidar0.persons", "lidar.lidar0.points", "camera.cam0.keypoints",
                                "camera.cam1.keypoints"}
    assert rec.metadata["scene"] == "mixed5" and rec.metadata["seed"] == 7 and rec.metadata["seconds"] == 2.0
    # the recorded frames are exactly the scene's frames (same seed -> same frames)
    sc = build_scene("mixed5", seed=7, seconds=2.0)
    want = list(sc.iter_frames(points=True))
    got = [f for _, f in rec.iter_merged()]
    assert len(got) == len(want)
    persons = [f for f in got if isinstance(f, LidarPersons)]
    persons_w = [f for f in want if isinstance(f, LidarPersons)]
    assert len(persons) == 20
    for a, b in zip(persons, persons_w):
        np.testing.assert_array_equal(a.track_ids, b.track_ids)
        np.testing.assert_allclose(a.joints, b.joints, rtol=0, atol=1e-5)  # float32 metres on the wire
    cams = [f for f in got if isinstance(f, CameraKeypoints) and f.camera_id == "cam1"]
    cams_w = [f for f in want if isinstance(f, CameraKeypoints) and f.camera_id == "cam1"]
    for a, b in zip(cams, cams_w):
        assert a.seq == b.seq and a.t == b.t
        # the wire format carries float32 pixels: 1e-3 px is float32 round-off at 2000 px
        np.testing.assert_allclose(a.keypoints, b.keypoints, rtol=0, atol=1e-3)
    sweeps = [f for f in got if isinstance(f, LidarSweep)]
    assert len(sweeps) == 20 and all(len(s.points) > 10000 for s in sweeps)
    gt = GroundTruth.load(rec.ground_truth_path())
    assert gt.joints.shape == (20, 5, 24, 3)
    # labels of every recorded sweep
    assert all(len(gt.point_labels(s.seq)) == len(s.points) for s in sweeps)
    assert set(gt.cameras) == {"cam0", "cam1"} and gt.cameras["cam1"].num_frames == len(cams)


def test_scenes_command_lists_presets(capsys):
    assert main(["scenes"]) == 0
    out = capsys.readouterr().out
    assert "ten_people_4cams" in out and "sync_crowd" in out


def test_simulate_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["simulate", "--scene", "single_walker", "--seconds", "0.5", "-o", str(out), "--no-points",
                 "--quiet"]) == 0
    assert "lidar.lidar0.points" not in Recording(out).streams
    assert main(["simulate", "--scene", "single_walker", "--seconds", "0.5", "-o", str(out), "--quiet"]) == 1
    assert "already holds a recording" in capsys.readouterr().err
