"""The LiDAR pose model contract, the default model's accuracy on unseen scans, and the scan simulator."""

import json

import numpy as np
import pytest

from freecap_core.errors import ModelError, ShapeError
from freecap_core.lidar_people import PeopleFrame, normalise_points
from freecap_core.lidar_pose import (
    LidarPoseEstimator,
    ScanConfig,
    body_spheres,
    person_points,
    posed_people,
    scan_spheres,
)
from freecap_core.skeleton import template_joints


def _mean_plus_offsets_model(path, offsets, num_points=16):
    """A user model in the contract: joints = mean of the input points + fixed offsets (24, 3)."""
    import onnx
    from onnx import TensorProto, helper

    off = helper.make_tensor("off", TensorProto.FLOAT, [1, 24, 3], offsets.astype(np.float32).ravel().tolist())
    nodes = [
        helper.make_node("ReduceMean", ["points"], ["m"], axes=[1], keepdims=1),  # (B, 1, 3)
        helper.make_node("Add", ["m", "off"], ["joints"]),  # (B, 24, 3)
    ]
    graph = helper.make_graph(nodes, "mean_plus", [helper.make_tensor_value_info("points", TensorProto.FLOAT,
                                                                                 ["B", num_points, 3])],
                              [helper.make_tensor_value_info("joints", TensorProto.FLOAT, ["B", 24, 3])], [off])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    path.with_suffix(".json").write_text(json.dumps({"num_points": num_points}))


def test_user_model_drops_in_and_joints_come_back_to_the_world(tmp_path):
    rng = np.random.default_rng(0)
    offsets = template_joints(1.7)[:, [0, 2, 1]] - template_joints(1.7)[0, [0, 2, 1]]  # z-up-ish constant body
    _mean_plus_offsets_model(tmp_path / "user.onnx", offsets)
    est = LidarPoseEstimator(tmp_path / "user.onnx")
    assert est.num_points == 16
    people = [rng.normal(0, 0.2, (40, 3)) + [6.0, 4.0, -1.0], rng.normal(0, 0.2, (25, 3)) + [-3.0, -7.0, -0.8]]
    pts, cent, yaw = normalise_points(people, 16)
    frame = PeopleFrame("l0", 1.0, 3, np.array([5, 9]), cent, pts, yaw, np.array([40, 25]),
                        np.full(1, -1), np.array([0, 0, 1, 1.8]))
    out = est.persons(frame)
    # world joints = centroid + R(yaw) (mean of the sampled local points + offsets)
    for i in range(2):
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        want = cent[i] + (pts[i].mean(0) + offsets) @ R.T
        np.testing.assert_allclose(out.joints[i], want, atol=1e-5)  # float32 model arithmetic
    assert out.track_ids.tolist() == [5, 9] and out.t == 1.0 and out.seq == 3
    assert np.all((out.confidence > 0) & (out.confidence < 1))
    with pytest.raises(ShapeError):
        est.predict(np.zeros((2, 8, 3)))


def test_bad_model_files(tmp_path):
    with pytest.raises(ModelError):
        LidarPoseEstimator(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ModelError):
        LidarPoseEstimator(tmp_path / "junk.onnx")


def test_scan_simulator_hits_surfaces():
    rng = np.random.default_rng(1)
    centre = np.array([[[5.0, 1.0, -1.0]]])
    cfg = ScanConfig(beams=64, range_noise_m=0.0, dropout=0.0, vfov_deg=(-25.0, 15.0))
    pts, lab = scan_spheres(centre, np.array([[0.3]]), ground_z_m=-1.8, config=cfg, rng=rng, full_ground=True)
    ball = pts[lab == 0, :3]
    assert len(ball) > 50
    np.testing.assert_allclose(np.linalg.norm(ball - centre[0, 0], axis=1), 0.3, atol=1e-6)
    # only the sensor-facing half is seen
    assert np.all((ball - centre[0, 0]) @ (-centre[0, 0] / np.linalg.norm(centre[0, 0])) > -1e-6)
    np.testing.assert_allclose(pts[lab == -1, 2], -1.8, atol=1e-5)
    # the ball shadows the ground behind it: rays through it (z -1.3..-0.7 m at 5.1 m) would
    # meet the ground 7.1-13 m out, so no ground returns there in the ball's azimuth
    g = pts[lab == -1, :3]
    az = np.arctan2(g[:, 1], g[:, 0]) - np.arctan2(1.0, 5.0)
    rg = np.linalg.norm(g[:, :2], axis=1)
    assert not np.any((np.abs(az) < 0.02) & (rg > 7.5) & (rg < 12.0))
    assert np.any((np.abs(az) < 0.02) & (rg < 6.5))  # in front of the shadow there is ground


def _heldout_scans(seed, n_scenes, beams, ranges):
    """Scans of people the model never saw (seed stream disjoint from training's)."""
    rng = np.random.default_rng(seed)
    sets, gts = [], []
    for _ in range(n_scenes):
        r = rng.uniform(*ranges, 2)
        b = rng.uniform(-np.pi, np.pi, 2)
        pos = np.c_[r * np.cos(b), r * np.sin(b)]
        ground = -rng.uniform(1.0, 2.5)
        joints, _, h = posed_people(rng, 2, ground_z_m=ground, positions_xy=pos)
        c, rad = body_spheres(joints, h, rng.uniform(0.9, 1.15, 2))
        pts, lab = scan_spheres(c, rad, ground_z_m=ground, config=ScanConfig(beams=beams), rng=rng)
        for p in range(2):
            pp = person_points(pts, lab, p, ground)
            if len(pp) >= 8:
                sets.append(pp)
                gts.append(joints[p])
    return sets, np.array(gts)
