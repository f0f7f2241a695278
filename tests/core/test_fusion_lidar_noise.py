"""The LiDAR confidence -> error table (freecap_core.fusion_lidar_noise)."""

from __future__ import annotations

import numpy as np
import pytest

from freecap_core.errors import FrameError
from freecap_core.fusion_lidar_noise import STAND_IN_NOISE_TABLE, fit_lidar_noise_table, lidar_sigma


def test_the_fit_recovers_a_confidence_that_says_nothing_below_a_threshold():
    """Joints below confidence 0.4 all err 12 cm per axis, above 4 cm, then 3 cm at the top: the table
    is flat where the confidence carries no information, monotone, and 1 at the top (seeds 0-2; the
    tolerance is ~4 standard errors of an RMS over >= 1000 joints)."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        c = rng.uniform(0.02, 1.0, 20000)
        sig = np.where(c < 0.4, 0.12, np.where(c < 0.9, 0.04, 0.03))
        t = np.array(fit_lidar_noise_table(c, rng.normal(size=(20000, 3)) * sig[:, None], bins=10))
        assert np.all(np.diff(t[:, 0]) > 0) and np.all(np.diff(t[:, 1]) <= 0) and t[-1, 1] == 1.0
        low, mid = t[t[:, 0] < 0.4, 1], t[(t[:, 0] > 0.4) & (t[:, 0] < 0.9), 1]
        np.testing.assert_allclose(low, 4.0, rtol=0.06)
        np.testing.assert_allclose(mid, 4.0 / 3.0, rtol=0.06)


def test_adjacent_violators_are_pooled():
    """A bin that errs less than the next, more confident one is pooled with it (non-increasing)."""
    rng = np.random.default_rng(4)
    c = np.repeat([0.15, 0.55, 0.95], 4000)
    sig = np.repeat([0.05, 0.08, 0.04], 4000)
    t = fit_lidar_noise_table(c, rng.normal(size=(12000, 3)) * sig[:, None], bins=5)
    assert t[0][1] == t[1][1] and t[1][1] > t[2][1] == 1.0


def test_bad_input_and_the_sigma_it_gives():
    with pytest.raises(FrameError, match="usable joints"):
        fit_lidar_noise_table(np.ones(10), np.zeros((10, 3)))
    with pytest.raises(FrameError, match="different lengths"):
        fit_lidar_noise_table(np.ones(10), np.zeros((9, 3)))
    c = np.array([0.0, 0.05, 0.25, 0.97, 1.0])
    s = lidar_sigma(c, 0.045, STAND_IN_NOISE_TABLE)
    assert np.isinf(s[0]) and s[1] == s[2] and s[3] == s[4] == pytest.approx(0.045)
    np.testing.assert_allclose(lidar_sigma(c[1:], 0.045, None, 1.5), 0.045 / c[1:] ** 0.75)
