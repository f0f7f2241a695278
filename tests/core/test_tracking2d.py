"""Tests of freecap_core.tracking2d: stable ids for moving people, misses, new people, NaN keypoints."""

from __future__ import annotations

import numpy as np
import pytest

from freecap_core.errors import ShapeError
from freecap_core.tracking2d import Tracker2D, Tracker2DConfig


def _skeleton(rng, n):
    """n person-like keypoint sets of ~120 x 250 px."""
    return rng.uniform([0, 0], [120, 250], (n, 17, 2))


def test_ids_stay_with_people_through_shuffles_misses_and_noise():
    rng = np.random.default_rng(0)
    P = 6
    base = _skeleton(rng, P) + np.c_[np.arange(P) * 180.0, np.zeros(P)][:, None, :]
    vel = rng.uniform(-150, 150, (P, 1, 2))  # px / s
    tr = Tracker2D()
    owner = {}  # track id -> person
    switches = 0
    for k in range(90):
        t = k / 30
        seen = np.flatnonzero(rng.random(P) > 0.1)  # 10% misses per frame
        kp = base[seen] + vel[seen] * t + rng.normal(0, 2.0, (len(seen), 17, 2))
        perm = rng.permutation(len(seen))
        ids = tr.update(kp[perm], np.full((len(seen), 17), 0.9), t)
        for tid, p in zip(ids, seen[perm]):
            if tid in owner and owner[tid] != p:
                switches += 1
            owner.setdefault(int(tid), int(p))
    # people 180 px apart moving <= 150 px/s: no identity switch, and one track per person
    assert switches == 0
    assert len(owner) == P


def test_new_people_lost_tracks_and_unusable_detections():
    rng = np.random.default_rng(1)
    tr = Tracker2D(Tracker2DConfig(max_age_s=0.2))
    a = _skeleton(rng, 1)
    assert tr.update(a, np.ones((1, 17)), 0.0).tolist() == [0]
    b = a + 600.0
    assert tr.update(np.concatenate([a, b]), np.ones((2, 17)), 0.03).tolist() == [0, 1]
    # person a gone for longer than max_age_s, then back: it gets a new id
    for t in (0.1, 0.25, 0.4):
        assert tr.update(b, np.ones((1, 17)), t).tolist() == [1]
    assert tr.update(np.concatenate([b, a]), np.ones((2, 17)), 0.45).tolist() == [1, 2]
    # a detection with NaN / zero-score keypoints only gets -1 and changes nothing
    bad = np.full((1, 17, 2), np.nan)
    assert tr.update(bad, np.zeros((1, 17)), 0.5).tolist() == [-1]
    # partly NaN keypoints still track
    part = b.copy()
    part[0, :8] = np.nan
    assert tr.update(part, np.ones((1, 17)), 0.55).tolist() == [1]
    # empty frame
    assert tr.update(np.zeros((0, 17, 2)), np.zeros((0, 17)), 0.6).shape == (0,)


def test_shape_errors():
    with pytest.raises(ShapeError):
        Tracker2D().update(np.zeros((2, 12, 2)), np.zeros((2, 12)), 0.0)
