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


def test_a_shin_below_an_occluded_knee_hangs_down_rather_than_continuing_the_thigh():
    """A standing person (seeded): the knee an occluded reading (16 cm per axis off), the ankle and foot not
    given. Continuing the hip -> knee direction turns the reading's error into the shin's direction (ankle
    0.46 m off on average over these 40 draws, 0.86 m at worst); weighed against the neutral shape's shin
    (straight down, with the measured spreads: STAND_IN_LIMB_DIRECTION_SPREAD_DEG) it is 0.29 m, 0.50 m at
    worst, no further than the knee reading itself plus a fraction of the shin."""
    from freecap_core.posed_template import STAND_IN_LIMB_DIRECTION_SPREAD_DEG

    X = template_joints(1.7)[None] + np.array([5.0, 0.0, 2.0])
    lengths = bone_lengths(X)
    knee, ankle, foot = SMPL_JOINT_INDEX["left_knee"], SMPL_JOINT_INDEX["left_ankle"], SMPL_JOINT_INDEX["left_foot"]
    rng = np.random.default_rng(0)
    continued, blended = [], []
    for _ in range(40):
        Y = X.copy()
        Y[0, knee] += rng.normal(0.0, 0.16, 3)
        obs = np.ones((1, 24), bool)
        obs[0, [ankle, foot]] = False
        sigma = np.where(obs, 0.05, np.nan)
        sigma[0, knee] = 0.16
        p0, _ = posed_template(Y, obs, lengths)
        p1, ok = posed_template(Y, obs, lengths, sigma=sigma, direction_spread_deg=STAND_IN_LIMB_DIRECTION_SPREAD_DEG)
        assert ok[0]
        continued.append(np.linalg.norm(p0[0, ankle] - X[0, ankle]))
        blended.append(np.linalg.norm(p1[0, ankle] - X[0, ankle]))
        shin = np.linalg.norm(X[0, ankle] - X[0, knee])
        np.testing.assert_allclose(np.linalg.norm(p1[0, ankle] - Y[0, knee]), shin, rtol=1e-6)  # still a shin
    assert np.mean(blended) < 0.32 and np.max(blended) < 0.55  # measured 0.29 / 0.50 m
    assert np.mean(continued) > 0.4  # measured 0.46 m: the blend is what helps
