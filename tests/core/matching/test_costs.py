"""costs: person sizes, normalised re-projection costs and the gated assignment."""

from __future__ import annotations

import numpy as np

from freecap_core.matching import assign, person_sizes, reprojection_costs


def test_person_sizes_are_keypoint_box_diagonals_of_weighted_keypoints():
    x2 = np.zeros((2, 3, 2))
    x2[0] = [[0, 0], [30, 40], [1000, 1000]]  # the third keypoint has no weight
    w2 = np.array([[1.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    s = person_sizes(x2, w2)
    assert s[0] == 50.0 and s[1] == 10.0  # a person without weighted keypoints gets the 10 px floor
    assert person_sizes(np.zeros((0, 3, 2)), np.zeros((0, 3))).shape == (0,)


def test_reprojection_costs_are_capped_normalised_distances():
    # one LiDAR person, two camera people of size 100 px: one 20 px off on every joint (cost 0.2), one far (1)
    J = 8
    x_true = np.stack([np.linspace(0, 60, J), np.linspace(0, 80, J)], -1)  # box 60 x 80: size 100
    proj = x_true[None, None] + np.array([12.0, 16.0])  # 20 px off
    x2 = np.stack([x_true, x_true + 5000.0])
    w2 = np.ones((2, J))
    w3 = np.ones((1, J))
    size = person_sizes(x2, w2)
    c = reprojection_costs(proj, w3, x2, w2, size, min_joints=6)
    assert c.shape == (1, 1, 2) and np.isclose(c[0, 0, 0], 0.2) and c[0, 0, 1] == 1.0
    w2[0, :3] = 0.0  # 5 joints seen by both: fewer than min_joints
    assert reprojection_costs(proj, w3, x2, w2, size, min_joints=6)[0, 0, 0] == 1.0


def test_assign_gates_and_charges_unmatched_camera_people():
    cost = np.array([[0.05, 0.9, 0.9], [0.9, 0.1, 0.9]])  # 2 LiDAR people, 3 camera people
    rows, cols, total = assign(cost, 0.3)
    assert rows.tolist() == [0, 1] and cols.tolist() == [0, 1]
    assert np.isclose(total, 0.05 + 0.1 + 0.3)  # the third camera person pays the gate
    rows, cols, total = assign(cost, 0.08)
    assert rows.tolist() == [0] and cols.tolist() == [0] and np.isclose(total, 0.05 + 2 * 0.08)
    r, c, t = assign(np.zeros((0, 2)), 0.3)
    assert len(r) == 0 and t == 0.6
