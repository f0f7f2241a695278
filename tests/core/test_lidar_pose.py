"""The LiDAR pose model contract, the default model's accuracy on unseen scans, and the scan simulator."""

import json

import numpy as np
import pytest

from freecap_core.errors import ModelError, ShapeError
from freecap_core.lidar_people import PeopleFrame, normalise_points
from freecap_core.lidar_pose import (
    LidarPersonsStage,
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


# Tolerances: the default model's root-relative MPJPE measured over 3 seeds each (32 beams:
# 66-72 mm; 64 beams: 57-64 mm; the synthetic capsule walker at 6-10 m: 45-53 mm; the previous,
# shorter-trained model: 73-80, 65-71, 51-58) plus a margin for a retrained model.
TOL_32, TOL_64, TOL_SYN = 95.0, 85.0, 75.0


def _root_rel_mm(pred, gt):
    return 1000 * np.linalg.norm((pred - pred[:, :1]) - (gt - gt[:, :1]), axis=-1).mean(axis=1)


@pytest.mark.parametrize("beams,ranges,tol_mm", [(32, (3.0, 15.0), TOL_32), (64, (3.0, 15.0), TOL_64)])
def test_default_model_on_unseen_scans(beams, ranges, tol_mm):
    est = LidarPoseEstimator()
    sets, gts = _heldout_scans(424242 + beams, 40, beams, ranges)
    pts, cent, yaw = normalise_points(sets, est.num_points)
    local, _ = est.predict(pts)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    world = np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1], local[..., 2]],
                     -1) + cent[:, None]
    err = _root_rel_mm(world, gts)
    assert len(err) > 50 and err.mean() < tol_mm, err.mean()


def test_stage_on_a_synthetic_capsule_scene():
    """Bodies, motions and placement of freecap_core.synthetic, never seen in training."""
    from dataclasses import replace

    from freecap_core.synthetic import build_scene, preset_config

    scene = build_scene(replace(preset_config("single_walker", 4.0), lidar_beams=32), seed=3, seconds=4.0)
    gt = scene.ground_truth
    stage = LidarPersonsStage()
    ids, errs = set(), []
    for seq in range(len(gt.lidar_t)):
        sweep, _ = scene.lidar_sweep(seq)
        persons = stage.process(sweep)
        if sweep.t - gt.lidar_t[0] <= 2.05:
            continue
        assert persons.num_persons == 1
        ids.add(int(persons.track_ids[0]))
        errs.append(_root_rel_mm(persons.joints, gt.joints[seq][:1])[0])
    assert len(ids) == 1 and np.mean(errs) < TOL_SYN, np.mean(errs)
