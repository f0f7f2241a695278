"""The real-video benchmark's reference association and its annotated frame, on small generated data (the real
videos are only needed by the slow ``tests/services/test_up_real_video.py``)."""

from __future__ import annotations

import numpy as np

from services.offline.bench.real import ASSOC_GATE, REF_TIE, reference_pairs
from services.offline.bench.real_frame import draw_people, small_png
from services.offline.real_data import RefCamera

K = np.array([[1000.0, 0, 540], [0, 1000.0, 960], [0, 0, 1]])
CAM = RefCamera("cam", K, np.zeros(4), np.eye(3), np.zeros(3), (1088, 1920))


def _body(rng, at):
    """17 joints (m) of a 0.4 x 1.7 x 0.3 m person standing at ``at`` (camera frame: y down, z forward)."""
    return np.asarray(at, float) + rng.uniform([-0.2, -0.85, -0.15], [0.2, 0.85, 0.15], (17, 3))


def _project(X):
    uv = X @ K.T
    return uv[:, :2] / uv[:, 2:]


def _people(*bodies):
    X = np.stack(bodies)
    return np.arange(len(X)), X, np.ones(X.shape[:2]), np.zeros(len(X))


def test_two_people_apart_are_both_sure():
    rng = np.random.default_rng(0)
    a, b = _body(rng, (-0.8, 0, 4)), _body(rng, (0.8, 0, 4))
    det = np.stack([_project(b), _project(a)]) + rng.normal(0, 3.0, (2, 17, 2))
    pairs, err_px, unsure = reference_pairs(CAM, _people(a, b), det, np.ones((2, 17)))
    assert sorted(pairs) == [(0, 1), (1, 0)]
    assert unsure == [] and max(err_px) < 10


def test_one_detection_of_two_people_one_behind_the_other_is_unsure():
    """The camera sees person 1 right behind person 0 and finds one body: the stand-in person left without a
    detection explains it within REF_TIE of the assigned one, so the pair is unsure (not scored)."""
    rng = np.random.default_rng(1)
    front = _body(rng, (0.0, 0, 4.0))
    behind = front + (0.02, 0.0, 0.2)  # the same posture 20 cm further, 2 cm aside (holds for 30 of 30 seeds)
    det = _project(front)[None] + rng.normal(0, 15.0, (1, 17, 2))
    pairs, _, unsure = reference_pairs(CAM, _people(front, behind), det, np.ones((1, 17)))
    assert len(pairs) == 1 and unsure == pairs


def test_one_detection_with_the_other_person_far_away_is_sure():
    rng = np.random.default_rng(2)
    a, b = _body(rng, (-0.8, 0, 4)), _body(rng, (0.9, 0, 5))
    det = _project(a)[None] + rng.normal(0, 15.0, (1, 17, 2))
    pairs, _, unsure = reference_pairs(CAM, _people(a, b), det, np.ones((1, 17)))
    assert pairs == [(0, 0)] and unsure == []
    assert REF_TIE > 1 and ASSOC_GATE > 0


def test_no_people_or_no_detections_give_no_pairs():
    rng = np.random.default_rng(3)
    a = _body(rng, (0, 0, 4))
    assert reference_pairs(CAM, _people(a), np.zeros((0, 17, 2)), np.zeros((0, 17))) == ([], [], [])
    empty = (np.zeros(0, np.int64), np.zeros((0, 17, 3)), np.zeros((0, 17)), np.zeros(0))
    assert reference_pairs(CAM, empty, _project(a)[None], np.ones((1, 17))) == ([], [], [])


def test_the_annotated_frame_draws_people_and_stays_small(tmp_path):
    rng = np.random.default_rng(4)
    img = rng.integers(0, 255, (1920, 1088, 3), dtype=np.uint8)  # noise: the hardest picture to compress
    kp = _project(_body(rng, (0, 0, 4)))[None]
    sc = np.ones((1, 17))
    out = draw_people(img, kp, sc, np.array([[300.0, 400, 800, 1500]]), ["track 0 (0.90)"])
    j = np.round(kp[0, 0]).astype(int)
    assert not np.array_equal(out[j[1], j[0]], img[j[1], j[0]])  # a keypoint was drawn
    assert np.array_equal(out[5, 5], img[5, 5])                   # far from everyone: untouched
    size = small_png(out, tmp_path / "frame.png", width=200)
    assert (tmp_path / "frame.png").stat().st_size == size
    import cv2

    assert cv2.imread(str(tmp_path / "frame.png")).shape == (353, 200, 3)
