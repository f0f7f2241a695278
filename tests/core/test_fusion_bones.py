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
