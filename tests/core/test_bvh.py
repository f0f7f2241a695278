"""BVH writer/reader: positions and poses survive a round trip; the axis convention is y-up."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from freecap_core.bvh import (
    R_BVH_FROM_WORLD,
    bvh_joint_positions,
    bvh_to_smpl,
    offsets_from_bone_lengths,
    read_bvh,
    write_bvh,
)
from freecap_core.errors import FrameError, ShapeError
from freecap_core.kinematics import TEMPLATE_TO_ZUP, forward_kinematics
from freecap_core.skeleton import SMPL_JOINT_NAMES, bone_lengths, template_offsets


def random_motion(rng, frames=20):
    """Upright people turning and walking, with random joint rotations up to ~0.5 rad."""
    yaw = rng.uniform(-np.pi, np.pi) + np.linspace(0, 2.0, frames)
    root = Rotation.from_euler("z", yaw[:, None]) * Rotation.from_matrix(TEMPLATE_TO_ZUP) * Rotation.from_rotvec(
        rng.normal(0, 0.1, (frames, 3)))
    theta = rng.normal(0, 0.3, (frames, 24, 3))
    theta[:, 0] = root.as_rotvec()
    trans = np.cumsum(rng.normal(0, 0.03, (frames, 3)), axis=0) + [2.0, -1.0, -0.85]
    offsets = template_offsets(rng.uniform(1.5, 1.95), rng.uniform(0.9, 1.1, 23))
    return theta, trans, offsets


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("units", ["cm", "m"])
def test_round_trip_positions_and_pose(seed, units):
    rng = np.random.default_rng(seed)
    theta, trans, offsets = random_motion(rng)
    want = forward_kinematics(theta, trans, offsets)
    text = write_bvh(theta=theta, trans_m=trans, offsets_m=offsets, frame_time_s=0.05, units=units)
    motion = read_bvh(text)
    assert motion.joint_names[0] == "pelvis" and set(motion.joint_names) == set(SMPL_JOINT_NAMES)
    assert motion.num_frames == 20 and motion.frame_time_s == pytest.approx(0.05)
    back = bvh_to_smpl(motion, units=units)
    # 6 decimals in the file: 1e-6 deg on rotations and 1e-6 file units on lengths; over a
    # ~1 m chain that is < 1e-7 m; 1e-6 m leaves margin (checked over seeds 0-2).
    np.testing.assert_allclose(back.joints_m, want, atol=1e-6)
    np.testing.assert_allclose(back.offsets_m, offsets, atol=1e-6)
    np.testing.assert_allclose(back.trans_m, trans, atol=1e-6)
    # the recovered theta reproduces the same rotations (axis-angle may differ by 2*pi wraps)
    r_back = Rotation.from_rotvec(back.theta.reshape(-1, 3))
    r_want = Rotation.from_rotvec(theta.reshape(-1, 3))
    assert np.degrees((r_back.inv() * r_want).magnitude()).max() < 1e-4
    np.testing.assert_allclose(forward_kinematics(back.theta, back.trans_m, back.offsets_m), want, atol=1e-6)


def test_file_is_y_up_and_upright():
    """In the file the person stands along +y: head above pelvis, feet below, in file units (cm)."""
    rng = np.random.default_rng(3)
    theta = np.zeros((1, 24, 3))
    theta[0, 0] = Rotation.from_matrix(TEMPLATE_TO_ZUP).as_rotvec()
    trans = np.array([[1.0, 2.0, -0.8]])
    offsets = template_offsets(1.70)
    motion = read_bvh(write_bvh(theta=theta, trans_m=trans, offsets_m=offsets, frame_time_s=0.1))
    pos = bvh_joint_positions(motion)[0]
    names = list(motion.joint_names)
    head, pelvis, ankle = pos[names.index("head")], pos[names.index("pelvis")], pos[names.index("left_ankle")]
    # upright T-pose: head 0.37 H = 62.9 cm above the pelvis along file +y, ankle below it
    assert head[1] - pelvis[1] == pytest.approx(0.37 * 170, abs=0.01)
    assert ankle[1] < pelvis[1] - 70
    # the root is at R_BVH_FROM_WORLD @ trans in cm: (x, z, -y)
    np.testing.assert_allclose(pelvis, [100.0, -80.0, -200.0], atol=1e-6)
    np.testing.assert_allclose(R_BVH_FROM_WORLD @ [0, 0, 1], [0, 1, 0], atol=1e-12)
    assert rng is not None


def test_offsets_from_bone_lengths_keep_lengths():
    rng = np.random.default_rng(4)
    lengths = bone_lengths(forward_kinematics(np.zeros((24, 3)), np.zeros(3), template_offsets(1.8)))
    lengths = lengths * rng.uniform(0.9, 1.1, 23)
    off = offsets_from_bone_lengths(lengths, 1.8)
    np.testing.assert_allclose(np.linalg.norm(off[1:], axis=1), lengths, rtol=1e-12)
    with pytest.raises(ShapeError, match="> 0"):
        offsets_from_bone_lengths(np.zeros(23))


def test_reader_handles_generic_channel_orders():
    """A hand-written two-joint BVH with XYZ rotations and positions: positions by hand."""
    text = """HIERARCHY
ROOT hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Xrotation Yrotation Zrotation
  JOINT knee
  {
    OFFSET 0 -10 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 -10 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
1 2 3 0 0 0 0 0 0
0 0 0 0 0 90 0 0 0
"""
    m = read_bvh(text)
    pos = bvh_joint_positions(m)
    np.testing.assert_allclose(pos[0], [[1, 2, 3], [1, -8, 3]], atol=1e-12)
    # root turned 90 deg about z: the knee offset (0, -10, 0) becomes (10, 0, 0)
    np.testing.assert_allclose(pos[1], [[0, 0, 0], [10, 0, 0]], atol=1e-12)
    assert len(m.end_sites) == 1 and m.end_sites[0][0] == 1


@pytest.mark.parametrize("bad, msg", [
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n", "file ends|end of file"),
    ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Wrotation\n}\n", "unknown channel"),
    ("MOTION\n", "HIERARCHY"),
])
def test_reader_rejects_malformed(bad, msg):
    with pytest.raises(FrameError, match=msg):
        read_bvh(bad)


def test_writer_rejects_bad_input():
    with pytest.raises(ShapeError, match="theta"):
        write_bvh(theta=np.zeros((2, 23, 3)), trans_m=np.zeros((2, 3)), offsets_m=template_offsets(), frame_time_s=0.1)
    with pytest.raises(ShapeError, match="frame_time_s"):
        write_bvh(theta=np.zeros((2, 24, 3)), trans_m=np.zeros((2, 3)), offsets_m=template_offsets(), frame_time_s=0)
    with pytest.raises(ShapeError, match="units"):
        write_bvh(theta=np.zeros((1, 24, 3)), trans_m=np.zeros((1, 3)), offsets_m=template_offsets(),
                  frame_time_s=0.1, units="in")


def test_humanoid_names_same_motion():
    """The humanoid BVH is the SMPL one with Mixamo names: same numbers, and our reader takes both."""
    from freecap_core.humanoid import MIXAMO_JOINT_NAMES

    rng = np.random.default_rng(5)
    theta, trans, offsets = random_motion(rng, frames=5)
    smpl = write_bvh(theta=theta, trans_m=trans, offsets_m=offsets, frame_time_s=0.1)
    hum = write_bvh(theta=theta, trans_m=trans, offsets_m=offsets, frame_time_s=0.1, joint_names=MIXAMO_JOINT_NAMES)
    m = read_bvh(hum)
    assert m.joint_names[0] == "mixamorig:Hips" and set(m.joint_names) == set(MIXAMO_JOINT_NAMES)
    np.testing.assert_array_equal(m.motion, read_bvh(smpl).motion)
    np.testing.assert_allclose(bvh_to_smpl(m).joints_m, forward_kinematics(theta, trans, offsets), atol=1e-6)
    with pytest.raises(ShapeError):
        write_bvh(theta=theta, trans_m=trans, offsets_m=offsets, frame_time_s=0.1, joint_names=("a",) * 24)
