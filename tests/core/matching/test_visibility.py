"""visibility: which LiDAR joints the camera can see (depth order of the LiDAR people's bodies), and the tracked
assignment that keeps a LiDAR person hidden behind another from taking the nearer person's detection."""

from __future__ import annotations

import numpy as np

from freecap_core.bodypose import lidar_pcm_joints
from freecap_core.matching import MatchingConfig, TrackingConfig
from freecap_core.matching.visibility import hidden_joints
from freecap_core.skeleton import template_joints
from tests.core.matching.test_image_scale import _run
from tests.fixtures.matching_scenes import hidden_double_scene

K = np.array([[1000.0, 0, 640], [0, 1000, 360], [0, 0, 1]])
# a camera at the origin, 1.2 m up, looking along world +y (x right, z up)
R_LOOK_Y = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
T_LOOK_Y = np.array([0.0, 1.2, 0.0])


def _standing(x: float, y: float) -> np.ndarray:
    """A 1.7 m person in the rest (T) pose at (x, y) on the floor, facing the camera: PCM joints (15, 3) m, z up."""
    tj = template_joints(1.7)
    X, _ = lidar_pcm_joints(np.stack([tj[:, 0], tj[:, 2], tj[:, 1]], -1), np.ones(24))
    return X + np.array([x, y, 0.0])


def test_a_person_behind_another_is_hidden_where_the_nearer_body_covers_them_and_nowhere_else():
    people = np.stack([_standing(0.0, 8.0),     # in front
                       _standing(0.0, 10.0),    # right behind them on the camera ray
                       _standing(2.0, 10.0),    # beside, in the clear
                       _standing(0.0, 8.1)])    # 10 cm behind the first: one body, not an occluder's depth
    hid = hidden_joints(people, np.ones(people.shape[:2]), R_LOOK_Y, T_LOOK_Y, K)
    assert not hid[0].any() and not hid[2].any()
    assert not hid[3].any()                    # within the depth margin of the body in front
    # the person behind: torso, hips, shoulders and head are behind the nearer body, the T-pose's outstretched wrists not
    assert hid[1, [0, 1, 6, 7, 12, 13, 14]].all() and not hid[1, 10:12].any(), hid[1]
    # weightless joints hide nothing and are not tested
    w = np.ones(people.shape[:2])
    w[[0, 3]] = 0.0  # both bodies in front
    assert not hidden_joints(people, w, R_LOOK_Y, T_LOOK_Y, K).any()
    # the same order whatever the order of the people (the test is per pair)
    perm = np.array([2, 3, 1, 0])
    assert np.array_equal(hidden_joints(people[perm], np.ones((4, 15)), R_LOOK_Y, T_LOOK_Y, K), hid[perm])


def test_people_behind_the_camera_hide_nothing():
    people = np.stack([_standing(0.0, -3.0), _standing(0.0, 10.0)])   # the first behind the camera
    assert not hidden_joints(people, np.ones((2, 15)), R_LOOK_Y, T_LOOK_Y, K).any()


def _hidden_behind_reported_scene(seed: int, seconds: float = 3.0, behind_m: float = 0.8, front_sigma_m: float = 0.06):
    """The LiDAR reports persons 0-4 and person 5 (person 0's double ``behind_m`` behind them on the camera's ray,
    hidden from the camera by them). Person 0's LiDAR joints are noisier (``front_sigma_m`` per joint and frame, the
    others 2 cm), as a person partly occluded from the LiDAR's own viewpoint is: the hidden double's projection then
    fits person 0's detection about as well as person 0's own. -> (LiDAR frames, camera frames, true person per
    detection (list of (D,)))."""
    return hidden_double_scene(seed, np.arange(6), [front_sigma_m] + [0.02] * 5, seconds=seconds, behind_m=behind_m)


def test_a_lidar_person_hidden_behind_a_reported_one_does_not_take_their_detection():
    # person 5 walks 0.8 m behind person 0 on the camera's ray (hidden by them), person 0's LiDAR joints are noisy:
    # without the occlusion cost person 5 takes person 0's detection on every frame after 1 s (the committed pair's
    # hysteresis holds it); with 0.15 per unit hidden fraction on 1 of 58 (the first: then person 0 takes it back), and
    # person 0 (and everyone else) keeps their own detection. At 0.09 (the log-odds prior) person 5 keeps it on 29 %.
    out = {}
    for on in (False, True):
        lidar, cams, truth = _hidden_behind_reported_scene(SEED)
        ests = _run(lidar, cams, MatchingConfig(tracking=TrackingConfig(occlusion_cost=OCCLUSION_COST if on else 0.0)))
        taken = frames = right0 = others = others_right = 0
        for e, pid in zip(ests, truth):
            if e.t < 1.0:
                continue
            frames += 1
            got = {int(d): int(lid) for lid, d in e.matches}
            d0 = int(np.flatnonzero(pid == 0)[0])
            taken += got.get(d0, -1) == 5
            right0 += got.get(d0, -1) == 0
            for d in np.flatnonzero(pid != 0):
                others += 1
                others_right += got.get(int(d), -1) == pid[d]
        out[on] = (taken / frames, right0 / frames, others_right / others)
    assert out[False][0] >= 0.1, out           # the false match this is about happens without the model
    assert out[True][0] <= 0.05, out
    assert out[True][1] >= 0.95 and out[True][2] >= 0.95, out


SEED = 0
OCCLUSION_COST = 0.15
