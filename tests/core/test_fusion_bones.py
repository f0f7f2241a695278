"""The fuser's per-track bone-length window (freecap_core.fusion_bones)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from freecap_core.fusion_bones import BoneSampleWindow, nanmedian


def test_the_window_keeps_the_last_samples_in_one_array():
    """Three samples in a window of two: the first is overwritten, the array is the same object."""
    w = BoneSampleWindow(2)
    arr = w.samples
    assert len(w) == 0 and np.all(np.isnan(arr))
    for v in (1.0, 2.0, 3.0):
        w.append(np.full((23, 2), v))
    assert len(w) == 2 and w.samples is arr
    assert sorted(np.unique(arr).tolist()) == [2.0, 3.0]


@pytest.mark.parametrize("shape,axis", [((10, 120, 23), 1), ((22, 12, 2), 1), ((22, 12), 1), ((3, 4, 5), 0),
                                        ((3, 4, 5), 2), ((7,), 0), ((1, 1), 1)])
def test_nanmedian_is_numpys_nanmedian_bit_for_bit(shape, axis):
    """Odd and even counts, rows with every entry NaN (NaN out), any axis: np.nanmedian's values exactly."""
    rng = np.random.default_rng(len(shape) * 100 + axis)
    for frac in (0.0, 0.1, 0.5, 0.95, 1.0):
        a = rng.normal(size=shape)
        a[rng.random(shape) < frac] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # np.nanmedian's all-NaN slices
            want = np.nanmedian(a, axis=axis)
        got = nanmedian(a, axis)
        assert got.shape == want.shape
        assert np.array_equal(got, want, equal_nan=True), frac


class _Track:
    def __init__(self, window=30):
        self.bone_samples = BoneSampleWindow(window)
        self.bone_lengths = None


def test_a_young_occluded_tracks_height_leans_on_the_population_a_well_seen_one_keeps_its_own():
    """A 1.75 m person read twice with every bone at 0.4 of its length and a joint-pair variance of 0.04 m^2 (an
    occluded reading just inside the 0.05 m^2 sample gate: the squared lengths minus the variance fall below zero,
    floored): from the samples alone the held thigh collapses to a fifth of the truth (the template's
    proportions at the collapsed height); with the population's height it is the template's at 1.7 m (6 % short
    of this person's, inside the population's 7 % std).
    A 1.55 m person seen well (3 cm per axis) for 20 frames keeps its own height (the same thigh as from its samples alone, within 1 %)."""
    from freecap_core.fusion_bones import update_track_bones
    from freecap_core.skeleton import bone_lengths, template_joints

    thigh = 3  # bone index of the left knee (hip -> knee)
    for height, shrink, var_joint, frames, tol in ((1.75, 0.4, 0.02, 2, 0.07), (1.55, 1.0, 0.0027, 20, 0.03)):
        X = template_joints(height)
        truth = bone_lengths(X[None])[0]
        held = {}
        for name, kw in (("population", {}), ("samples", {"population_height_m": None})):
            tr = _Track()
            r = np.random.default_rng(int(100 * height))
            for _ in range(frames):
                x = X[0] + shrink * (X - X[0]) + r.normal(0, 0.01, X.shape)
                cov = np.tile(np.eye(3) * var_joint / 3.0, (24, 1, 1))
                update_track_bones([tr], x[None], cov[None], min_samples=3, prior_frac=0.04, **kw)
            held[name] = tr.bone_lengths[thigh]
        rel = abs(held["population"] - truth[thigh]) / truth[thigh]
        assert rel < tol, (height, held, truth[thigh])
        if shrink < 1:
            assert held["samples"] < 0.3 * truth[thigh], held  # the collapse the population's height prevents
        else:
            assert abs(held["samples"] - held["population"]) < 0.01 * truth[thigh], held
