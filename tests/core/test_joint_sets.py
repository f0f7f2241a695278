"""Joint subsets of a LiDAR pose model mapped onto SMPL-24 (freecap_core.joint_sets) and LidarPersons.from_joint_set."""

import numpy as np
import pytest

from freecap_core.errors import FrameError
from freecap_core.frames import LidarPersons
from freecap_core.joint_sets import JOINT_SETS, smpl_slots, to_smpl24
from freecap_core.skeleton import COCO_TO_SMPL_DIRECT, SMPL_JOINT_INDEX, SMPL_JOINT_NAMES, smpl_to_coco


def test_coco17_gives_the_twelve_body_joints_and_nothing_else():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(3, 24, 3))
    coco = smpl_to_coco(X)
    J, c = to_smpl24(coco, np.full((3, 17), 0.8), "coco17")
    direct = COCO_TO_SMPL_DIRECT[:, 1]
    np.testing.assert_allclose(J[:, direct], X[:, direct])
    assert np.all(c[:, direct] == 0.8)
    others = np.setdiff1d(np.arange(24), direct)
    assert np.all(np.isnan(J[:, others])) and np.all(c[:, others] == 0.0)


def test_named_subset_any_order_and_errors():
    names = ("neck", "left_wrist", "pelvis")
    J, c = to_smpl24(np.arange(9.0).reshape(1, 3, 3), np.ones((1, 3)), names)
    for k, n in enumerate(names):
        np.testing.assert_array_equal(J[0, SMPL_JOINT_INDEX[n]], np.arange(3.0) + 3 * k)
    assert c.sum() == 3
    np.testing.assert_array_equal(smpl_slots("smpl24")[1], np.arange(24))
    assert JOINT_SETS["smpl24"] == SMPL_JOINT_NAMES
    for bad in ("coco18", ("neck", "neck"), ("nose",), ()):
        with pytest.raises(FrameError):
            smpl_slots(bad)
    with pytest.raises(FrameError, match=r"expected \(P, 3, 3\)"):
        to_smpl24(np.zeros((1, 4, 3)), np.ones((1, 4)), names)


def test_lidar_persons_from_a_joint_subset_with_nan_and_no_centroid():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(2, 24, 3)) + [8.0, 0.0, 0.0]
    coco = smpl_to_coco(X)
    coco[1, 5] = np.nan  # a joint the model dropped in this frame
    fr = LidarPersons.from_joint_set("lidar0", 1.0, 3, [4, 9], coco, np.ones((2, 17)), "coco17")
    assert fr.joints.shape == (2, 24, 3) and fr.confidence[1, SMPL_JOINT_INDEX["left_shoulder"]] == 0.0
    given = np.isfinite(fr.joints[..., 0])
    assert given[0].sum() == 12 and given[1].sum() == 11
    np.testing.assert_allclose(fr.centroids[1], np.nanmean(fr.joints[1], axis=0))
    with pytest.raises(FrameError, match="inf"):
        coco[0, 0, 0] = np.inf
        LidarPersons.from_joint_set("lidar0", 1.0, 3, [4, 9], coco, np.ones((2, 17)), "coco17")
