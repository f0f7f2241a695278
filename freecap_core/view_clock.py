"""Whether a camera view's clock offset can be trusted: the one agreement test of two clock offsets, and the
provisional offset (one the matcher's own observation contradicts) whose views the fusion does not use.

A view's LiDAR time is ``t_lidar = t + o``, ``o`` the matcher's clock offset in use (s). The matcher also reports
what it observed of the offset (``CameraEstimate.clock_residual_s``, with its 1-sigma ``clock_residual_sigma_s``):
a refit's (or a declared) offset as the offset itself, before the first refit the arrival residual. Used by the
fusion (:func:`freecap_core.fusion.fusable`), the cameras' front/back test (:mod:`freecap_core.camera_facing`) and
the live fuser's lag samples (``services.stages.fuser``); ``docs/fusion.md``, "Provisional clock offsets".
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .frames import CameraEstimate

#: A view's clock offset in use is provisional when the matcher's observed offset is farther from it than this many
#: sigma (plus ``CLOCK_AGREE_TOL_S``): see :func:`clock_provisional`.
CLOCK_AGREE_SIGMA = 3.0
CLOCK_AGREE_TOL_S = 1e-3


def clock_agrees(a: float, b: float, sigma: float) -> bool:
    """Do two clock offsets (or times) ``a`` and ``b`` (s) agree: ``|a - b| <= CLOCK_AGREE_SIGMA * sigma +
    CLOCK_AGREE_TOL_S``, ``sigma`` (s) the 1-sigma uncertainty of their difference? The one agreement test of a clock
    offset: :func:`clock_provisional` and the live fuser's declared stamps (``services.stages.fuser``) use it.
    ``sigma`` must be finite and >= 0: anything else (and a NaN ``a`` or ``b``) agrees with nothing."""
    if not (np.isfinite(sigma) and sigma >= 0.0):
        return False
    return bool(abs(a - b) <= CLOCK_AGREE_SIGMA * sigma + CLOCK_AGREE_TOL_S)


def clock_provisional(est: CameraEstimate) -> bool:
    """Does the estimate carry a provisional clock offset, one the matcher's own observation contradicts? True when
    its observed offset (``clock_residual_s``, s) is known and farther than ``CLOCK_AGREE_SIGMA`` of its sigma
    (``clock_residual_sigma_s``; unknown: 0) plus ``CLOCK_AGREE_TOL_S`` from the one in use (``clock_offset_s``).
    A refit's (or a declared) offset never is: the matcher reports it as the observed one. Right after an acquisition
    the offset in use is 0 until the first refit, while the observed one is the arrival residual (offset plus the
    difference of the two pipelines' delays): the view's ``t_lidar`` is then wrong by up to the offset search's range
    (0.3 s), which for a walking person (1-1.5 m/s) is 0.3-0.45 m of motion against 2D joint noise of a few cm, so
    such a view is not fused (``docs/fusion.md``, "Provisional clock offsets"). Unknown (NaN, nothing observed yet,
    or a source that reports no observation): not provisional, the offset in use stands. An offset in use that is
    itself not finite is provisional whatever was observed (it agrees with nothing)."""
    r, sigma = est.clock_residual_s, est.clock_residual_sigma_s
    if not np.isfinite(est.clock_offset_s):
        return True
    if not np.isfinite(r):
        return False
    sigma = sigma if np.isfinite(sigma) else 0.0
    return not clock_agrees(r, est.clock_offset_s, sigma)


__all__ = ["CLOCK_AGREE_SIGMA", "CLOCK_AGREE_TOL_S", "clock_agrees", "clock_provisional"]
