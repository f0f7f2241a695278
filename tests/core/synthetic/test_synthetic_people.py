"""Bodies and motions of the synthetic people: forward kinematics, sign conventions, ground contact."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from freecap_core.geometry import matrix_to_rotvec_shepperd, rotvec_to_matrix
from freecap_core.kinematics import forward_kinematics
from freecap_core.skeleton import SMPL_JOINT_INDEX as J
from freecap_core.skeleton import bone_lengths
from freecap_core.synthetic import MOTIONS, PersonSpec, SceneConfig
from freecap_core.synthetic._rot import euler_zyx_to_matrix
from freecap_core.synthetic.people import Crowd


def _one(motion, seed=0, height=1.75, seconds=6.0):
    cfg = SceneConfig(people=[PersonSpec(motion, height_m=height, start_xy_m=(8.0, 0.0))])
    crowd = Crowd(cfg, np.random.default_rng(seed), seconds)
    return cfg, crowd, crowd.evaluate(np.linspace(0.0, seconds, 121))


def test_fast_rotations_match_scipy():
    rng = np.random.default_rng(0)
    e = rng.uniform(-180, 180, (2000, 3))
    R = euler_zyx_to_matrix(e)
    # extrinsic z, then y, then x: scipy's "zyx" with angles in the same order; float64 round-off only
    np.testing.assert_allclose(R, Rotation.from_euler("zyx", e, degrees=True).as_matrix(), atol=1e-12)
    rv = matrix_to_rotvec_shepperd(R)
    np.testing.assert_allclose(rotvec_to_matrix(rv), R, atol=1e-12)
    near_pi = rng.normal(size=(200, 3))
    near_pi *= (np.pi - 1e-7) / np.linalg.norm(near_pi, axis=1, keepdims=True)
    np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec_shepperd(rotvec_to_matrix(near_pi))),
                               rotvec_to_matrix(near_pi), atol=1e-9)


@pytest.mark.parametrize("motion", MOTIONS)
def test_motion_is_a_rigid_skeleton_on_the_ground(motion):
    cfg, crowd, pb = _one(motion)
    # the stored theta reproduces the joints through the project's own FK (to float round-off)
    j2 = forward_kinematics(pb.theta, pb.trans, crowd.offsets[None])
    np.testing.assert_allclose(j2, pb.joints, atol=1e-9)
    # bones never stretch: lengths equal the template's over time (1e-9 m: float round-off)
    bl = bone_lengths(pb.joints)
    np.testing.assert_allclose(bl, np.broadcast_to(bl[0], bl.shape), atol=1e-9)
    # feet: the lowest sole point touches the ground except in flight (jump/run lift the body)
    ground = cfg.ground_z_m
    sole = np.minimum(pb.joints[..., [J["left_ankle"], J["right_ankle"]], 2].min(-1) - 0.039 * 1.75,
                      pb.joints[..., [J["left_foot"], J["right_foot"]], 2].min(-1) - 0.012 * 1.75)
    if motion in ("jump", "run", "dance"):
        assert np.all(sole >= ground - 1e-9)
        assert np.mean(np.abs(sole - ground) < 1e-6) > 0.3
    else:
        np.testing.assert_allclose(sole, ground, atol=1e-9)
    # the head stays above the pelvis (nobody falls over): at least 0.3 m in every frame
    assert np.all(pb.joints[..., J["head"], 2] - pb.joints[..., J["pelvis"], 2] > 0.3)


def test_walk_moves_forward_with_alternating_steps_and_left_is_left():
    _, crowd, pb = _one("walk", seconds=8.0)
    j = pb.joints[:, 0]
    R0 = rotvec_to_matrix(pb.theta[:, 0, 0])
    fwd = R0[:, :, 2]  # the template faces +z
    vel = np.gradient(j[:, 0, :2], pb.t, axis=0)
    speed = np.linalg.norm(vel, axis=1)
    # walking speed drawn in 1.0-1.5 m/s (slowing near others only; this walker is alone)
    assert 0.9 < np.median(speed) < 1.6
    # the person faces where they walk: cos(angle) > 0.95 (paths curve slowly)
    cosang = np.sum(fwd[:, :2] * vel, axis=1) / np.maximum(speed * np.linalg.norm(fwd[:, :2], axis=1), 1e-9)
    assert np.median(cosang) > 0.95
    # ankles alternate: left-minus-right ankle offset along the walking direction changes sign each step
    diff = np.sum((j[:, J["left_ankle"], :2] - j[:, J["right_ankle"], :2]) * fwd[:, :2], axis=1)
    assert np.ptp(diff) > 0.4  # stride of ~0.8 H means the feet separate by > 0.4 m
    assert np.sum(np.diff(np.sign(diff)) != 0) >= 8  # 8 s at ~0.9 strides/s -> >= 8 sign changes
    # subject's left (+x in the template) is on the left of the walking direction: up x forward
    left = np.cross(np.array([0.0, 0.0, 1.0]), fwd)
    assert np.all(np.sum((j[:, J["left_hip"]] - j[:, 0]) * left, axis=1) > 0)
    # pelvis bob from the grounding: a few centimetres
    assert 0.01 < np.ptp(j[:, 0, 2]) < 0.12


def test_heights_builds_and_spacing_of_a_crowd():
    cfg = SceneConfig(num_people=20, area_size_m=(12.0, 12.0), area_center_m=(11.0, 0.0))
    crowd = Crowd(cfg, np.random.default_rng(5), 10.0)
    assert np.all((crowd.heights_m >= 1.5) & (crowd.heights_m <= 1.95))
    assert np.std(crowd.heights_m) > 0.03
    assert np.all(np.abs(crowd.bone_scale - 1) < 0.2) and np.std(crowd.bone_scale) > 0.01
    xy = crowd.grid_xy  # (G, P, 2)
    d = np.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1) + np.eye(20) * 99
    # nobody walks through anybody: pelvis distance stays above 0.45 m (hard separation 0.55 m,
    # minus what one 40 ms step can close)
    assert d.min() > 0.45
    r = np.linalg.norm(xy, axis=-1)
    assert r.min() > 2.5  # people stay >= min_range (3 m) from the LiDAR, minus steering slack
