"""A ground truth with only the fields evaluation needs (an outside data set's): build, save, load."""

import numpy as np
import pytest

from freecap_core.errors import ShapeError
from freecap_core.synthetic.truth import CameraTruth, GroundTruth


def test_minimal_truth_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    J = rng.normal(size=(5, 2, 24, 3))
    J[3, 1] = np.nan  # person 1 not annotated at sweep 3
    gt = GroundTruth(person_ids=[4, 7], lidar_t=np.arange(5) * 0.1, joints=J,
                     cameras={"cam0": CameraTruth("cam0", t_lidar=np.arange(9) / 30.0)})
    assert gt.lidar_hz == pytest.approx(10.0) and gt.present.tolist()[3] == [True, False]
    assert gt.theta is None and not gt.cameras["cam0"].has_detections
    gt.save(tmp_path / "gt.npz")
    back = GroundTruth.load(tmp_path / "gt.npz")
    np.testing.assert_array_equal(back.joints, J)
    assert back.theta is None and back.heights_m is None and back.cameras["cam0"].R_cam_from_world is None
    assert back.cameras["cam0"].clock_offset_s is None and back.cameras["cam0"].num_frames == 9
    with pytest.raises(ShapeError):
        back.cameras["cam0"].detection_persons(0)
    with pytest.raises(ShapeError, match="joints"):
        GroundTruth(person_ids=[1], lidar_t=[0.0], joints=np.zeros((1, 2, 24, 3)))
