"""The joint-angle prior of the fuser: knees and elbows bend within the range measured on training motions.

An occluded LiDAR wrist (confidence 0.1: 16 cm per axis) that folds the elbow to 160 degrees is pulled
back into the fitted range; a pose inside the range is left as it was; the fit recovers a known range.
"""

import numpy as np
import pytest

from freecap_core.errors import FrameError
from freecap_core.frames import LidarPersons
from freecap_core.fusion import Fuser, FusionConfig
from freecap_core.fusion_hinges import STAND_IN_HINGE_LIMITS_DEG, fit_hinge_limits
from freecap_core.fusion_solve import HINGE_KINDS, HINGES, hinge_bend, hinge_distance
from freecap_core.posed_template import rest_joints
from freecap_core.skeleton import SMPL_JOINT_INDEX, TEMPLATE_BONE_FRACTION

R_SHOULDER, R_ELBOW, R_WRIST, R_HAND = (SMPL_JOINT_INDEX[n] for n in ("right_shoulder", "right_elbow", "right_wrist",
                                                                      "right_hand"))
ELBOW_MAX_DEG = dict((k, hi) for k, _, hi in STAND_IN_HINGE_LIMITS_DEG)["elbow"]


def _rotate(v, axis, ang):
    axis = axis / np.linalg.norm(axis)
    return v * np.cos(ang) + np.cross(axis, v) * np.sin(ang) + axis * (axis @ v) * (1 - np.cos(ang))


def pose_with_elbow(bend_deg):
    """A 1.7 m template skeleton (metres, 5 m from the LiDAR) with the right elbow bent by ``bend_deg``."""
    x = rest_joints(1.7 * TEMPLATE_BONE_FRACTION[None])[0] + np.array([5.0, 0.0, 1.0])
    upper = x[R_ELBOW] - x[R_SHOULDER]
    axis = np.cross(upper, [0.0, 0.0, 1.0])  # any axis across the upper arm
    forearm = _rotate(upper / np.linalg.norm(upper), axis, np.deg2rad(bend_deg))  # the forearm chain's direction
    lf, lh = np.linalg.norm(x[R_WRIST] - x[R_ELBOW]), np.linalg.norm(x[R_HAND] - x[R_WRIST])
    x[R_WRIST] = x[R_ELBOW] + lf * forearm
    x[R_HAND] = x[R_WRIST] + lh * forearm
    return x


def fuse(pose, wrist_conf, config, frames=12):
    fuser = Fuser(config)
    conf = np.full((1, 24), 0.95)
    conf[0, [R_WRIST, R_HAND]] = wrist_conf
    out = None
    for k in range(frames):
        lp = LidarPersons("lidar0", 0.1 * k, k, np.array([1]), pose[None], conf, pose[None, 0])
        out = fuser.process(lp)
    return out.joints[0]


def test_rest_pose_bends_are_zero_and_distance_matches():
    x = rest_joints(1.7 * TEMPLATE_BONE_FRACTION[None])[0]
    rest = np.degrees(hinge_bend(x)[:4])  # the template's knees and elbows, nearly straight (6 / 3.5 degrees)
    assert np.all(rest < 10.0) and rest[0] == rest[1] and rest[2] == rest[3]
    assert abs(float(hinge_distance(0.3, 0.25, 0.0)) - 0.55) < 1e-12
    assert abs(float(hinge_distance(0.3, 0.25, np.pi)) - 0.05) < 1e-12


def test_occluded_wrist_folding_the_elbow_is_pulled_into_the_range():
    pose = pose_with_elbow(160.0)
    assert abs(np.degrees(hinge_bend(pose)[3]) - 160.0) < 0.5
    free = fuse(pose, 0.1, FusionConfig(hinge_limits_deg=None))
    held = fuse(pose, 0.1, FusionConfig())
    assert np.degrees(hinge_bend(free)[3]) > 150.0  # nothing else contradicts the occluded wrist
    assert np.degrees(hinge_bend(held)[3]) < ELBOW_MAX_DEG + 5.0
    # the well-observed shoulder and elbow stay where the LiDAR put them
    assert np.linalg.norm(held[R_ELBOW] - pose[R_ELBOW]) < 0.05


def test_pose_inside_the_range_is_unchanged():
    pose = pose_with_elbow(60.0)
    pose[SMPL_JOINT_INDEX["left_knee"]] += np.array([0.0, 0.05, 0.0])  # a slightly bent knee
    free = fuse(pose, 0.95, FusionConfig(hinge_limits_deg=None), frames=5)
    held = fuse(pose, 0.95, FusionConfig(), frames=5)
    bend = np.degrees(hinge_bend(held))
    assert 4.5 < bend[3] < ELBOW_MAX_DEG
    # only the straight joints (bend below the fitted least bend) move, and by millimetres
    assert np.max(np.linalg.norm(held - free, axis=-1)) < 0.01


def test_fit_recovers_a_known_range():
    rng = np.random.default_rng(0)
    n = 2000
    x = np.zeros((n, 24, 3))
    x[..., 2] = -np.arange(24.0)  # every chain straight down: bend 0
    bends = rng.uniform(10.0, 80.0, (n, 2))
    for side, (_, h, e) in enumerate(HINGES[:2]):  # the knees bent by known angles
        b = np.deg2rad(bends[:, side])
        x[:, e] = x[:, h] + 3.0 * np.stack([np.sin(b), np.zeros(n), -np.cos(b)], -1)
    limits = {k: (lo, hi) for k, lo, hi in fit_hinge_limits(x, q=0.0, margin_deg=5.0)}
    assert set(limits) == set(HINGE_KINDS)
    lo, hi = limits["knee"]
    assert abs(lo - (bends.min() - 5.0)) < 0.06 and abs(hi - (bends.max() + 5.0)) < 0.06
    assert limits["elbow"] == (0.0, 5.0)  # straight elbows: widened by the margin, clipped at 0


@pytest.mark.parametrize("bad", [("shoulder", 0.0, 90.0), ("knee", 90.0, 10.0), ("elbow", -5.0, 90.0),
                                 ("elbow", 0.0, float("nan"))])
def test_bad_hinge_range_is_refused(bad):
    with pytest.raises(FrameError, match="hinge_limits_deg"):
        FusionConfig(hinge_limits_deg=(bad,))
