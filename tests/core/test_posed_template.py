"""The template posed by a person's observed joints (freecap_core.posed_template)."""

from __future__ import annotations

import numpy as np

from freecap_core.posed_template import TORSO_JOINTS, posed_template
from freecap_core.skeleton import SMPL_JOINT_INDEX, bone_lengths, template_joints


def test_a_limb_turned_against_the_template_is_swung_all_the_way():
    """A leg raised straight up (hip and ankle observed, the knee not): the template's leg points
    down, opposite to the observed hip -> ankle direction; the prior knee must still be the template's
    hip-knee-ankle triangle turned onto the observed leg, above the hip (an identity fallback for
    nearly opposite directions left it below the hip, a thigh and a shin from the observed ankle)."""
    X = template_joints(1.7)[None].copy()
    hip, knee, ankle = (SMPL_JOINT_INDEX[n] for n in ("left_hip", "left_knee", "left_ankle"))
    lengths = bone_lengths(X)
    thigh, shin = np.linalg.norm(X[0, knee] - X[0, hip]), np.linalg.norm(X[0, ankle] - X[0, knee])
    down = (X[0, ankle] - X[0, hip]) / np.linalg.norm(X[0, ankle] - X[0, hip])  # the template's leg
    side = np.cross(down, [0.0, 0.0, 1.0])
    for tilt in (0.0, 1e-3):  # exactly and nearly opposite to the template's leg
        leg = -down + tilt * side
        leg /= np.linalg.norm(leg)
        Y = X.copy()
        Y[0, ankle] = Y[0, hip] + np.linalg.norm(X[0, ankle] - X[0, hip]) * leg
        obs = np.ones((1, 24), bool)
        obs[0, [knee, SMPL_JOINT_INDEX["left_foot"]]] = False
        prior, ok = posed_template(Y, obs, lengths)
        assert ok[0]
        # the template's hip-knee-ankle triangle, turned onto the observed leg: the knee above the hip
        np.testing.assert_allclose(np.linalg.norm(prior[0, knee] - Y[0, hip]), thigh, rtol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(prior[0, knee] - Y[0, ankle]), shin, rtol=1e-6)
        assert np.dot(prior[0, knee] - Y[0, hip], leg) > 0.95 * thigh


def test_a_torso_fit_to_noisy_readings_is_kept_when_the_gate_allows_their_noise():
    """The torso fit's gate may be one per person: a fit to occluded torso readings (16 cm per axis, the
    LiDAR stand-in's) leaves more than the default 15 cm RMS and is rejected, but with the gate widened to
    what that noise explains it is kept, and the unobserved knee is placed below its hip (the template
    posed by noisy joints is still the best placement there is)."""
    rng = np.random.default_rng(3)
    X = template_joints(1.7)[None] + np.array([5.0, 0.0, 2.0])
    lengths = bone_lengths(X)
    knee = SMPL_JOINT_INDEX["left_knee"]
    obs = np.ones((1, 24), bool)
    obs[0, knee] = False
    Y = X.copy()
    Y[0, TORSO_JOINTS] += rng.normal(0.0, 0.16, (len(TORSO_JOINTS), 3))  # occluded torso readings, 16 cm per axis
    _, ok_default = posed_template(Y, obs, lengths)
    prior, ok = posed_template(Y, obs, lengths, max_torso_rms_m=np.array([2.0 * np.sqrt(3.0) * 0.16]))
    assert not ok_default[0]  # this draw leaves > 15 cm RMS: the default gate rejects it
    assert ok[0]
    thigh = np.linalg.norm(X[0, knee] - X[0, SMPL_JOINT_INDEX["left_hip"]])
    # swung from the (noisy) hip reading onto the observed ankle: a thigh from that hip, and near the true knee
    np.testing.assert_allclose(np.linalg.norm(prior[0, knee] - Y[0, SMPL_JOINT_INDEX["left_hip"]]), thigh, rtol=1e-6)
    assert np.linalg.norm(prior[0, knee] - X[0, knee]) < 0.5  # 0.08-0.44 m over seeds 0-7 (this one 0.08)
