"""The fuser's per-track bone-length window (freecap_core.fusion_bones)."""

from __future__ import annotations

import numpy as np

from freecap_core.fusion_bones import BoneSampleWindow


def test_the_window_keeps_the_last_samples_in_one_array():
    """Three samples in a window of two: the first is overwritten, the array is the same object."""
    w = BoneSampleWindow(2)
    arr = w.samples
    assert len(w) == 0 and np.all(np.isnan(arr))
    for v in (1.0, 2.0, 3.0):
        w.append(np.full((23, 2), v))
    assert len(w) == 2 and w.samples is arr
    assert sorted(np.unique(arr).tolist()) == [2.0, 3.0]
