"""The LiDAR confidence -> error table (freecap_core.fusion_lidar_noise)."""

from __future__ import annotations

import numpy as np
import pytest

from freecap_core.errors import FrameError
from freecap_core.fusion_lidar_noise import (
    STAND_IN_NOISE_TABLE,
    STAND_IN_OCCLUSION_FACTOR,
    fit_lidar_noise,
    fit_lidar_noise_table,
    lidar_sigma,
    occluded_share,
)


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


def _occluded_people(seed, n=4000, visible_sigma=0.04, occluded_sigma=0.12, slope=1.0):
    """n person-frames of 24 joints, each person with its own occluded share (confidence 0.1 occluded, 0.9
    visible) whose every joint errs ``(1 + slope * o)`` times its class's std."""
    rng = np.random.default_rng(seed)
    c = np.where(rng.random((n, 24)) < rng.uniform(0.0, 0.8, (n, 1)), 0.1, 0.9)
    o = occluded_share(c)
    sig = np.where(c < 0.3, occluded_sigma, visible_sigma) * (1.0 + slope * o)[:, None]
    return c, rng.normal(size=(n, 24, 3)) * sig[..., None], o


def test_the_joint_fit_recovers_a_person_level_occlusion_factor():
    """Every joint errs (1 + o) times its class's std: the fitted visible column rises as 1 + o (its ratios
    between bins within 5 %), the table keeps the classes' ratio (3x) once the factor is taken out, and the
    model's std predicts each bin's RMS error (seeds 0-2)."""
    for seed in range(3):
        c, e, o = _occluded_people(seed)
        table, factor = fit_lidar_noise(c, e, share_bins=4)
        ok, gv, go = np.array(factor).T
        np.testing.assert_allclose(gv / gv[0], (1 + ok) / (1 + ok[0]), rtol=0.05)
        assert np.all(np.diff(go) >= 0) and go[-1] / go[0] > 1.2
        np.testing.assert_allclose(table[0][1] * go.mean() / gv.mean(), 3.0, rtol=0.1)
        sig = lidar_sigma(c, 1.0, table, occlusion=factor)  # relative std of every joint
        z = np.sum(e**2, -1) / 3.0 / sig**2
        for lo_o in (0.0, 0.25, 0.5):  # the normalised error's scale is the same for light and heavy occlusion
            band = (o[:, None] >= lo_o) & (o[:, None] < lo_o + 0.25) & np.ones_like(c, bool)
            assert abs(np.sqrt(z[band & (c > 0.5)].mean()) / np.sqrt(z[c > 0.5].mean()) - 1.0) < 0.08


def test_without_occlusion_the_factor_is_flat():
    c, e, _ = _occluded_people(3, slope=0.0)
    _, factor = fit_lidar_noise(c, e, share_bins=4)
    _, gv, go = np.array(factor).T
    np.testing.assert_allclose(gv / gv.mean(), 1.0, atol=0.05)
    np.testing.assert_allclose(go / go.mean(), 1.0, atol=0.05)


def test_the_occlusion_factor_scales_a_more_occluded_persons_joints():
    """Two people, one fully visible and one with 18 of 24 joints occluded: the second's visible joints get the
    larger std; joints not given stay inf; without a factor the std is the table's."""
    c = np.full((2, 24), 0.96)
    c[1, :18] = 0.1
    c[1, 23] = 0.0
    s = lidar_sigma(c, 0.045, STAND_IN_NOISE_TABLE, occlusion=STAND_IN_OCCLUSION_FACTOR)
    assert s[1, 20] > 1.5 * s[0, 20] and np.isinf(s[1, 23])
    np.testing.assert_allclose(lidar_sigma(c, 0.045, STAND_IN_NOISE_TABLE)[0], 0.045, rtol=0.01)


def test_the_joint_fit_rejects_bad_shapes():
    with pytest.raises(FrameError):
        fit_lidar_noise(np.ones((10, 24)), np.zeros((10, 24)))
    with pytest.raises(FrameError):
        fit_lidar_noise(np.ones((3, 24)), np.zeros((3, 24, 3)))
