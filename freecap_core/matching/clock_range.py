"""Is a camera's clock within the matcher's offset search? The arrival residual and the search's bound.

The matcher searches the clock offset (LiDAR time = camera time + offset) within ``+-max_offset_s``
(:class:`~freecap_core.matching.config.RefitConfig`). A camera whose clock is farther away never
matches -- it looks up LiDAR people at the wrong instants -- and without this check it would only say
``searching`` forever. Two observations tell it apart:

1. **The arrival residual** (every frame, also before any match): frames reach the matcher in arrival
   order, so when camera frame ``t_cam`` arrives the LiDAR buffer's newest sweep ``t_L`` is of about
   the same instant. ``a = t_L - t_cam`` (s) is the offset plus the difference of the two pipelines'
   delays (the camera's 2D model is usually the slower: ``a`` > offset), with the jitter of one LiDAR
   period and of the camera's own stamping (a phone's clock-sync uncertainty, a webcam's read time).
   Over the last :data:`ARRIVAL_FRAMES` frames: the residual is the median of ``a``, its sigma the
   spread 1.4826 x MAD. The true offset then lies in
   ``[a - camera_delay_s - n_sigma * sigma, a + lidar_delay_s + n_sigma * sigma]``; when that interval
   misses ``[-max_offset_s, +max_offset_s]`` the clock is out of range.
2. **The search's answer** (once matched): the calibrated offset, its sigma from the refits' fused
   information, reported while the arrival residual agrees it is in range. A refit whose offset sits
   within :data:`BOUND_TOL_S` of ``+-max_offset_s`` found its best value at the edge of what it may
   search -- the true offset may lie beyond: out of range. An arrival residual out of range stays so
   under a refit's offset: a camera 3 s behind can lock onto the LiDAR people of 3 s before (the matcher
   calls such poses ``ambiguous`` at best), which no offset within the range explains.

Limitation: a camera whose stamps are right but whose pipeline is slower than the LiDAR's by more than
``camera_delay_s`` reads as out of range (its arrival residual holds the delay); its matching is not
affected (the status is only changed while there is no pose), only ``clock_in_range``.

A pure policy (no clock of its own, no transport), fed by :class:`~freecap_core.matching.CameraMatcher`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .costs import fast_median

ARRIVAL_FRAMES = 30  # arrival residuals kept (s of frames at the camera's rate)
MIN_ARRIVAL_FRAMES = 10  # before this many the verdict is "in range" (nothing known yet)
CAMERA_DELAY_S = 0.5  # a camera's capture->matcher delay beyond the LiDAR's that the residual may hold, s
LIDAR_DELAY_S = 0.2  # the LiDAR's capture->matcher delay beyond the camera's, s
N_SIGMA = 3.0
BOUND_TOL_S = 0.005  # a calibrated offset this close to +-max_offset_s sits on the search's bound


@dataclass(frozen=True)
class ClockVerdict:
    """residual_s: the camera's clock offset to the LiDAR as observed (s; NaN: not known yet); sigma_s: its
    1-sigma spread (s); in_range: whether the offset search can reach it; basis: "arrival" (the arrival
    residual), "offset" (a refit's offset, inside the range), "offset_at_bound" (a refit ended on the search's
    bound) or "none" (nothing observed yet)."""

    residual_s: float
    sigma_s: float
    in_range: bool
    basis: str


class ClockRangeCheck:
    """Per-camera check that its clock offset lies within ``+-max_offset_s`` (module docstring)."""

    def __init__(self, max_offset_s: float, *, frames: int = ARRIVAL_FRAMES, min_frames: int = MIN_ARRIVAL_FRAMES,
                 camera_delay_s: float = CAMERA_DELAY_S, lidar_delay_s: float = LIDAR_DELAY_S,
                 n_sigma: float = N_SIGMA):
        self.max_offset_s = float(max_offset_s)
        self.min_frames = int(min_frames)
        self.camera_delay_s = float(camera_delay_s)
        self.lidar_delay_s = float(lidar_delay_s)
        self.n_sigma = float(n_sigma)
        self._arrival: deque[float] = deque(maxlen=int(frames))

    def observe(self, t_cam: float, lidar_newest_t: float | None) -> None:
        """One camera frame (camera clock, s) as it reaches the matcher, with the newest LiDAR time held then."""
        if lidar_newest_t is not None and math.isfinite(t_cam) and math.isfinite(lidar_newest_t):
            self._arrival.append(float(lidar_newest_t) - float(t_cam))

    def reset(self) -> None:
        self._arrival.clear()

    def verdict(self, *, offset_s: float, offset_calibrated: bool, offset_info: float) -> ClockVerdict:
        """The verdict now. offset_s: the matcher's clock offset (s); offset_calibrated: it comes from a refit;
        offset_info: the refits' fused information on it (1 / s^2; 0: none)."""
        arrival = self._arrival_verdict()
        sigma_o = 1.0 / math.sqrt(offset_info) if offset_info > 0 else float("nan")
        if offset_calibrated and self.max_offset_s > 0 and abs(offset_s) >= self.max_offset_s - BOUND_TOL_S:
            return ClockVerdict(float(offset_s), sigma_o, False, "offset_at_bound")
        if arrival is not None and not arrival.in_range:
            # even under a refit's offset: its match would be of LiDAR people at the wrong instant
            return arrival
        if offset_calibrated:
            return ClockVerdict(float(offset_s), sigma_o, True, "offset")
        return arrival or ClockVerdict(float("nan"), float("nan"), True, "none")

    def _arrival_verdict(self) -> ClockVerdict | None:
        if len(self._arrival) < self.min_frames:
            return None
        a = np.asarray(self._arrival)
        r = fast_median(a)
        sigma = float(1.4826 * fast_median(np.abs(a - r)))
        lo = r - self.camera_delay_s - self.n_sigma * sigma
        hi = r + self.lidar_delay_s + self.n_sigma * sigma
        in_range = hi >= -self.max_offset_s and lo <= self.max_offset_s
        return ClockVerdict(r, sigma, bool(in_range), "arrival")


__all__ = ["ClockRangeCheck", "ClockVerdict"]
