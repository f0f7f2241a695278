"""Skeleton conventions (freecap_core/skeleton.py): T-pose, +y up, facing +z, left at +x."""

from __future__ import annotations

import numpy as np
import pytest

from freecap_core.errors import ShapeError
from freecap_core.skeleton import (
    COCO17_MIRROR,
    COCO17_NAMES,
    COCO_TO_SMPL_DIRECT,
    FACE_OFFSETS_PER_H,
    NUM_BONES,
    SMPL_DEPTH,
    SMPL_JOINT_INDEX,
    SMPL_JOINT_NAMES,
    SMPL_LEVELS,
    SMPL_MIRROR,
    SMPL_PARENTS,
    bone_lengths,
    coco_to_smpl,
    smpl_to_coco,
    template_joints,
    template_offsets,
)

J = SMPL_JOINT_INDEX


def test_tree_matches_smpl():
    assert SMPL_JOINT_NAMES[:4] == ("pelvis", "left_hip", "right_hip", "spine1")
    assert len(SMPL_JOINT_NAMES) == 24 and NUM_BONES == 23
    assert SMPL_PARENTS.tolist() == [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
    # levels: every joint once, parents always on the level above
    flat = np.sort(np.concatenate(SMPL_LEVELS))
    assert flat.tolist() == list(range(24))
    for d, level in enumerate(SMPL_LEVELS[1:], start=1):
        assert np.all(SMPL_DEPTH[SMPL_PARENTS[level]] == d - 1)
    assert SMPL_DEPTH[J["left_hand"]] == 8  # 8 bones: pelvis-spine1-spine2-spine3-collar-shoulder-elbow-wrist-hand


def test_rest_pose_is_a_t_pose_y_up_facing_z_left_at_plus_x():
    t = template_joints(1.70)
    # +y up: head above neck above pelvis above knees above ankles; feet on the ground (y ~ 0)
    y = t[:, 1]
    assert y[J["head"]] > y[J["neck"]] > y[J["pelvis"]] > y[J["left_knee"]] > y[J["left_ankle"]] > y[J["left_foot"]] >= 0
    assert y[J["left_foot"]] < 0.05
    # facing +z: the toes (SMPL foot joints) are in front of the ankles, the nose in front of the head
    assert np.all(t[[J["left_foot"], J["right_foot"]], 2] > t[[J["left_ankle"], J["right_ankle"]], 2] + 0.1)
    face = smpl_to_coco(t[None], height_m=1.70)[0]
    assert face[COCO17_NAMES.index("nose"), 2] > t[J["head"], 2] + 0.05
    # subject's left at +x
    for name in ("left_hip", "left_knee", "left_ankle", "left_shoulder", "left_elbow", "left_wrist", "left_hand"):
        assert t[J[name], 0] > 0.04, name
        assert t[J[name.replace("left", "right")], 0] == pytest.approx(-t[J[name], 0])
    # T-pose: the arms are horizontal and straight along x
    arm = t[[J["left_shoulder"], J["left_elbow"], J["left_wrist"], J["left_hand"]]]
    assert np.ptp(arm[:, 1]) < 1e-9 and np.ptp(arm[:, 2]) < 0.01
    assert np.all(np.diff(arm[:, 0]) > 0)
    # left/right mirror of the whole template is itself
    np.testing.assert_allclose(t[SMPL_MIRROR] * [-1, 1, 1], t, atol=1e-12)


def test_anthropometric_proportions_scale_with_height():
    H = 1.70
    t = template_joints(H)
    # Winter 2009 segment lengths as fractions of height (tolerance: the template's joint sites
    # sit up to 0.01 H off the segment axis)
    upper_arm = np.linalg.norm(t[J["left_elbow"]] - t[J["left_shoulder"]]) / H
    forearm = np.linalg.norm(t[J["left_wrist"]] - t[J["left_elbow"]]) / H
    shank = np.linalg.norm(t[J["left_ankle"]] - t[J["left_knee"]]) / H
    assert upper_arm == pytest.approx(0.186, abs=0.002)
    assert forearm == pytest.approx(0.146, abs=0.002)
    assert shank == pytest.approx(0.285 - 0.039, abs=0.01)
    assert np.linalg.norm(t[J["left_shoulder"]] - t[J["right_shoulder"]]) / H == pytest.approx(0.21, abs=0.06)
    # every length scales linearly with height
    np.testing.assert_allclose(template_joints(2.0), template_joints(1.0) * 2.0, rtol=1e-12)
    np.testing.assert_allclose(bone_lengths(template_joints(1.5)), bone_lengths(template_joints(1.0)) * 1.5)
    assert np.all(bone_lengths(t) > 0.01)


def test_offsets_per_person_and_bone_scale():
    heights = np.array([1.5, 1.8])
    off = template_offsets(heights)
    assert off.shape == (2, 24, 3)
    np.testing.assert_allclose(off[:, 0], 0.0)
    rest = template_joints(1.8)
    np.testing.assert_allclose(off[1, 1:], rest[1:] - rest[SMPL_PARENTS[1:]], atol=1e-12)
    scale = np.ones((2, 23))
    scale[:, J["left_knee"] - 1] = 1.2  # bone 3 ends at joint 4 (left thigh)
    off2 = template_offsets(heights, scale)
    lens = np.linalg.norm(off2[:, 1:], axis=-1) / np.linalg.norm(off[:, 1:], axis=-1)
    want = np.ones(23)
    want[J["left_knee"] - 1] = 1.2
    np.testing.assert_allclose(lens, np.broadcast_to(want, (2, 23)), rtol=1e-12)
    with pytest.raises(ShapeError, match="bone_scale"):
        template_offsets(1.7, np.ones(22))


@pytest.mark.parametrize("h", [0.3, 3.0, float("nan"), float("inf")])
def test_implausible_heights_are_rejected(h):
    with pytest.raises(ShapeError, match="height"):
        template_joints(h)
    with pytest.raises(ShapeError, match="height"):
        template_offsets(np.array([1.7, h]))


def test_coco_names_and_direct_mapping():
    assert COCO17_NAMES[0] == "nose" and COCO17_NAMES[16] == "right_ankle" and len(COCO17_NAMES) == 17
    for c, s in COCO_TO_SMPL_DIRECT:
        assert COCO17_NAMES[c] == SMPL_JOINT_NAMES[s]
    for i, j in enumerate(COCO17_MIRROR):
        a, b = COCO17_NAMES[i], COCO17_NAMES[j]
        assert a == b.replace("left", "#").replace("right", "left").replace("#", "right")
    for i, j in enumerate(SMPL_MIRROR):
        a, b = SMPL_JOINT_NAMES[i], SMPL_JOINT_NAMES[j]
        assert a == b.replace("left", "#").replace("right", "left").replace("#", "right")


def test_coco_to_smpl_derived_joints_and_missing():
    rng = np.random.default_rng(0)
    kp = rng.uniform(0, 640, size=(3, 17, 2))
    sc = rng.uniform(0.6, 1.0, size=(3, 17))
    out, osc = coco_to_smpl(kp, sc)
    assert out.shape == (3, 24, 2) and osc.shape == (3, 24)
    np.testing.assert_array_equal(out[:, COCO_TO_SMPL_DIRECT[:, 1]], kp[:, COCO_TO_SMPL_DIRECT[:, 0]])
    np.testing.assert_allclose(out[:, J["pelvis"]], (kp[:, 11] + kp[:, 12]) / 2)
    np.testing.assert_allclose(out[:, J["neck"]], (kp[:, 5] + kp[:, 6]) / 2)
    np.testing.assert_allclose(out[:, J["head"]], (kp[:, 3] + kp[:, 4]) / 2)
    np.testing.assert_allclose(osc[:, J["pelvis"]], np.minimum(sc[:, 11], sc[:, 12]))
    for name in ("spine1", "spine2", "spine3", "left_collar", "left_foot", "right_hand"):
        assert np.all(np.isnan(out[:, J[name]])) and np.all(osc[:, J[name]] == 0), name
    # ears missing -> head from the nose
    kp2, sc2 = kp.copy(), sc.copy()
    kp2[1, 3:5] = np.nan
    sc2[1, 3:5] = 0.0
    out2, osc2 = coco_to_smpl(kp2, sc2)
    np.testing.assert_allclose(out2[1, J["head"]], kp[1, 0])
    assert osc2[1, J["head"]] == sc[1, 0]
    np.testing.assert_allclose(out2[0, J["head"]], out[0, J["head"]])


def test_smpl_to_coco_round_trip():
    H = 1.8
    t = template_joints(H)
    coco = smpl_to_coco(t, height_m=H)
    back, _ = coco_to_smpl(coco, np.ones(17))
    direct = COCO_TO_SMPL_DIRECT[:, 1]
    np.testing.assert_allclose(back[direct], t[direct], atol=1e-12)
    # derived joints differ from SMPL's by the template's geometry: pelvis vs hip midpoint
    # (0.035 H), head vs ear midpoint (the ears sit 0.010 H above the head joint)
    assert np.linalg.norm(back[J["pelvis"]] - t[J["pelvis"]]) == pytest.approx(0.035 * H, abs=0.01 * H)
    np.testing.assert_allclose(back[J["head"]] - t[J["head"]], [0, FACE_OFFSETS_PER_H[3, 1] * H, 0], atol=1e-12)
    # head rotation turns the face: yaw the head 90 deg about +y -> the nose points to +x
    Ry = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    turned = smpl_to_coco(t, head_rotation=Ry, height_m=H)
    nose = turned[0] - t[J["head"]]
    assert nose[0] == pytest.approx(FACE_OFFSETS_PER_H[0, 2] * H) and abs(nose[2]) < 1e-12
