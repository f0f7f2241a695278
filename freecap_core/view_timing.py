"""Which camera views are fused with which LiDAR frame, and how long a LiDAR frame waits for them.

One timing policy, used by the offline pipeline (:func:`freecap_core.pipeline.run_offline`) and by
the live fuser service; it knows no transport and no clock of its own.

- **History.** Each camera's views are kept in arrival order, at most ``history`` per camera. A view
  is anything with ``.estimate.t_lidar`` (a :class:`~freecap_core.fusion.CameraView`): the LiDAR
  time of the camera frame, s, with the camera's estimated clock offset applied.
- **Before / after.** For a LiDAR frame at LiDAR time ``t`` each camera contributes its view with the
  latest ``t_lidar <= t`` and its view with the earliest ``t_lidar > t`` (nearest in LiDAR time on each
  side, whatever the order they arrived in; of equal ``t_lidar`` the later arrival), each only when
  ``|t_lidar - t| <= max_dt_s``: the two views that bracket ``t``, so the fuser can interpolate
  (:class:`freecap_core.fusion.Fuser` pairs them, or uses a single one down-weighted by its time error).
  Before (2026-12-22) they were the last and the first *in arrival order*: one view kept in the history
  whose ``t_lidar`` lay beyond ``t`` though it arrived earlier (a phone's first frames, stamped on the host
  clock before the camera ingestor knew the LiDAR's time base: ``t`` ~1.8e9 s) took the "after" slot of
  every frame for the whole history, was then left out by ``max_dt_s``, and the camera's real after view
  (+43..+50 ms) was never offered: a joining phone whose views fell just after the LiDAR frames was not
  fused for seconds (``docs/experiments/phone-take-2026-12-22.md``).
- **Passed.** A camera has passed ``t`` once its newest view has ``t_lidar >= t - tolerance_s``.
- **Max wait.** A queued LiDAR frame is released once every camera it waits for has passed it or is
  past its own wait, ``now > since + wait(c)`` (``max_wait_s``, or more for a late camera: "Source lag"
  below); ``since`` and ``now`` are on the caller's clock (offline: the stream's LiDAR time, ``since`` = the
  frame's own time; live: wall time of arrival). Each camera is waited for its own allowance only: a camera
  that is allowed a short wait (its lag alone) never holds a frame for the longer allowance of another.
  Frames are released in queue order. :meth:`ViewSelector.ready` says whether the oldest may go without releasing
  it: a caller that is behind (camera views received but not yet added: the live fuser's inbox) takes those first
  and then releases it with :meth:`ViewSelector.pop_oldest` (``services.stages.fuser``, ``FuserService.flush``).
- **Source lag.** A camera whose frames reach the caller later than the LiDAR frames of the same instant
  (a phone: capture, JPEG, network, 2D pose on the host before its keypoints are on the bus; 0.3-1.3 s)
  would never be there within ``max_wait_s`` of its LiDAR frame. With ``max_lag_s > 0`` the caller gives,
  with each view, when its camera frame arrived (``source_arrived``, its clock), and each LiDAR frame
  ``since`` as its arrival: the LiDAR's arrival baseline is ``b = min(since - t)`` over its last
  ``LIDAR_BASELINE_FRAMES`` frames (the earliest a LiDAR frame arrives after its instant), a view's
  lag ``source_arrived - t_lidar - b`` (how much later than its instant's LiDAR frame the camera frame came,
  before any matching). A camera's lag is the ``lag_quantile`` (0.1) of its last ``lag_history`` lags, the floor
  of its delay, what its path always takes, not its jitter (which ``max_wait_s`` budgets, as for any camera: a
  camera that is on time by design but late now and then under load keeps lag ~0 and its latency budget, instead
  of holding every frame for its slow frames) -- unless that floor is itself beyond ``max_wait_s``: the camera is
  late by its path (a phone), every frame waits for it anyway, and its lag is then the ``late_lag_quantile`` (0.5,
  the median) of them, its typical delay, so that its typical view comes within the wait. With the floor alone a
  phone's path spread past the wait: its keypoint frames came 180-300 ms after their LiDAR frame on an idle host,
  floor 155-170 ms, and a LiDAR frame waited for it the floor plus 60 ms and then went, in most frames, without its
  view (its wait paid, its view missed; ``docs/experiments/phone-wait-2026-12-21e.md``). Both clipped to
  ``[0, max_lag_s]``. A LiDAR frame then waits for camera ``c`` until ``since + lag(c) + max_wait_s``;
  for a camera in ``lag_only`` (the live fuser's settling cameras, whose matching is known to be slow)
  until ``since + lag(c)``. A camera whose frames come on time has lag 0: its wait is ``max_wait_s`` as
  before. The lag counts the source's delay, not the matcher's (which ``max_wait_s`` is for), so a busy
  matcher does not lengthen every wait.

Example (one camera at 30 fps, a LiDAR frame at t = 1.0 s):

>>> from types import SimpleNamespace as NS
>>> view = lambda t: NS(estimate=NS(t_lidar=t))
>>> sel = ViewSelector(history=6, max_wait_s=0.12)
>>> for t in (0.94, 0.97, 0.99):
...     sel.add("cam0", view(t))
>>> sel.wait("lidar frame at 1.0", t=1.0, since=1.0)
>>> list(sel.pop_ready(now=0.99))  # cam0 has not passed 1.0 yet
[]
>>> sel.add("cam0", view(1.02))
>>> list(sel.pop_ready(now=1.02))
['lidar frame at 1.0']
>>> [v.estimate.t_lidar for v in sel.views_at(1.0)]
[0.99, 1.02]

A phone whose keypoint frames reach the fuser 0.4 s after the LiDAR frame of their instant (LiDAR frames
arrive 5 ms after theirs; all times on one clock):

>>> sel = ViewSelector(history=6, max_wait_s=0.06, max_lag_s=1.5)
>>> for t in (0.9, 1.0, 1.1):
...     sel.wait(f"lidar {t}", t=t, since=t + 0.005)
...     sel.add("phone-1", view(t + 0.01), source_arrived=t + 0.415)
>>> list(sel.pop_ready(now=1.515))  # each released by the phone's view past it, 0.41 s after it came
['lidar 0.9', 'lidar 1.0', 'lidar 1.1']
>>> round(sel.lag("phone-1"), 3)
0.4
>>> sel.wait("lidar 1.2", t=1.2, since=1.205)
>>> round(sel.deadline(), 3)  # since + lag + max_wait_s: 1.205 + 0.4 + 0.06
1.665
>>> list(sel.pop_ready(now=1.6)), list(sel.pop_ready(now=1.7))  # the phone's view never came: released then
([], ['lidar 1.2'])
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Collection, Iterator

#: LiDAR frames whose arrival sets the baseline of the cameras' lags (6.4 s at 10 Hz).
LIDAR_BASELINE_FRAMES = 64


def sample_quantiles(samples, *qs: float) -> tuple[float, ...]:
    """The ``qs`` quantiles (each in [0, 1]) of a few samples (non-empty), interpolated between the order statistics
    as ``np.quantile``'s default ("linear") does; one Python sort: for 16-32 samples 13 us against 390 us for
    ``np.median`` and ``np.quantile`` on a loaded 2-core machine (the live fuser takes them once per camera view)."""
    a = sorted(samples)
    out = []
    for q in qs:
        x = q * (len(a) - 1)
        i = int(x)
        out.append(float(a[i] if i + 1 >= len(a) else a[i] + (a[i + 1] - a[i]) * (x - i)))
    return tuple(out)


class ViewSelector:
    """Per-camera view history, the before/after choice of views and the max-wait rule (module docstring).

    history: views kept per camera. max_wait_s: longest wait of a LiDAR frame for the cameras, s on the
    caller's clock. max_dt_s: largest ``|t_lidar - t|`` of a chosen view, s (inf: no limit).
    tolerance_s: a camera whose newest view is this much before ``t`` counts as having passed it, s.
    max_lag_s: longest source lag waited for, s (0: lags are not measured, every camera waits ``max_wait_s``).
    lag_history: lags kept per camera. lag_quantile: the quantile of them that is the camera's lag (its floor).
    late_lag_quantile: the quantile that is the lag of a camera whose floor is beyond ``max_wait_s`` (late by its
    path: module docstring, "Source lag").
    """

    def __init__(self, *, history: int, max_wait_s: float, max_dt_s: float = math.inf, tolerance_s: float = 0.0,
                 max_lag_s: float = 0.0, lag_history: int = 32, lag_quantile: float = 0.1,
                 late_lag_quantile: float = 0.5):
        if history < 1:
            raise ValueError(f"ViewSelector: history must be >= 1, got {history}")
        if not max_lag_s >= 0.0:
            raise ValueError(f"ViewSelector: max_lag_s must be >= 0, got {max_lag_s}")
        if lag_history < 1 or not 0.0 <= lag_quantile <= late_lag_quantile <= 1.0:
            raise ValueError(f"ViewSelector: need lag_history >= 1 and 0 <= lag_quantile <= late_lag_quantile <= 1, "
                             f"got {lag_history}, {lag_quantile}, {late_lag_quantile}")
        self.history = int(history)
        self.max_wait_s = float(max_wait_s)
        self.max_dt_s = float(max_dt_s)
        self.tolerance_s = float(tolerance_s)
        self.max_lag_s = float(max_lag_s)
        self.lag_history = int(lag_history)
        self.lag_quantile = float(lag_quantile)
        self.late_lag_quantile = float(late_lag_quantile)
        self._views: dict[str, deque] = {}
        self._pending: deque = deque()  # (frame, t, since)
        self._lidar_delay: deque = deque(maxlen=LIDAR_BASELINE_FRAMES)  # since - t of the latest LiDAR frames
        self._lags: dict[str, deque] = {}  # camera -> its latest source lags, s
        self._lag: dict[str, float] = {}  # camera -> its lag (``lag``), updated with each sample

    # ------------------------------------------------------------------ camera views
    def add(self, camera_id: str, view, *, source_arrived: float | None = None) -> None:
        """Keep ``view`` as camera ``camera_id``'s newest (the oldest beyond ``history`` is forgotten).
        ``source_arrived``: when its camera frame arrived (the caller's clock, as ``since``): one lag sample
        (module docstring), once a LiDAR frame has set the baseline; None: no sample."""
        views = self._views.get(camera_id)
        if views is None:
            views = self._views[camera_id] = deque(maxlen=self.history)
        views.append(view)
        if source_arrived is not None and self.max_lag_s > 0 and self._lidar_delay:
            lag = float(source_arrived) - float(view.estimate.t_lidar) - min(self._lidar_delay)
            if math.isfinite(lag):
                lags = self._lags.setdefault(camera_id, deque(maxlen=self.lag_history))
                lags.append(lag)
                floor, typical = sample_quantiles(lags, self.lag_quantile, self.late_lag_quantile)
                q = floor if floor <= self.max_wait_s else typical
                self._lag[camera_id] = min(max(q, 0.0), self.max_lag_s)

    def lag(self, camera_id: str) -> float:
        """The camera's source lag, s: the ``lag_quantile`` of its latest lags (the ``late_lag_quantile`` where that
        is beyond ``max_wait_s``) clipped to ``[0, max_lag_s]``; 0 without samples."""
        return self._lag.get(camera_id, 0.0)

    def drop_camera(self, camera_id: str) -> None:
        """Forget a camera (it left): it is no longer waited for and contributes no views."""
        self._views.pop(camera_id, None)
        self._lags.pop(camera_id, None)
        self._lag.pop(camera_id, None)

    def cameras(self) -> list[str]:
        """Cameras with views, in the order they were first seen."""
        return list(self._views)

    def newest(self, camera_id: str):
        """The newest view of a camera, or None."""
        views = self._views.get(camera_id)
        return views[-1] if views else None

    def has_passed(self, camera_id: str, t: float) -> bool:
        """Has the camera's newest view reached LiDAR time ``t`` (within ``tolerance_s``)?"""
        views = self._views.get(camera_id)
        return bool(views) and views[-1].estimate.t_lidar >= t - self.tolerance_s

    def views_at(self, t: float, cameras: Collection[str] | None = None) -> list:
        """The views to fuse with a LiDAR frame at ``t``: per camera (of ``cameras``, default all, in
        first-seen order) the view nearest ``t`` in LiDAR time at or before it and the one nearest after it
        (of equal ``t_lidar``: the later arrival), each within ``max_dt_s``; a view with a NaN ``t_lidar``
        is never chosen (module docstring, "Before / after")."""
        chosen = []
        for camera_id, views in self._views.items():
            if cameras is not None and camera_id not in cameras:
                continue
            before = after = None
            tb, ta = -math.inf, math.inf
            for v in views:  # arrival order: ">=" / "<=" let the later of equal times win
                tv = v.estimate.t_lidar
                if tv <= t:
                    if tv >= tb:
                        before, tb = v, tv
                elif tv <= ta:  # tv > t (a NaN fails both tests)
                    after, ta = v, tv
            for v, tv in ((before, tb), (after, ta)):
                if v is not None and abs(tv - t) <= self.max_dt_s:
                    chosen.append(v)
        return chosen

    # ------------------------------------------------------------------ LiDAR frames waiting
    def wait(self, frame, *, t: float, since: float) -> None:
        """Queue a LiDAR ``frame`` at LiDAR time ``t``, arrived at ``since``; it waits until ``since`` plus the
        longest of its cameras' waits at most (module docstring)."""
        self._pending.append((frame, float(t), since))
        if math.isfinite(since - t):
            self._lidar_delay.append(float(since) - float(t))

    @property
    def pending(self) -> int:
        """LiDAR frames waiting."""
        return len(self._pending)

    def _waits(self, cameras: Collection[str] | None, lag_only: Collection[str]) -> dict[str, float]:
        """camera -> how long after its arrival a LiDAR frame waits for it, s: ``cameras`` (default: all with
        views) their lag plus ``max_wait_s``, ``lag_only`` their lag alone (not at all while it is 0)."""
        cams = self._views if cameras is None else cameras
        waits = {c: self.lag(c) + self.max_wait_s for c in cams}
        for c in lag_only:
            if c not in waits and self.lag(c) > 0:
                waits[c] = self.lag(c)
        return waits

    def deadline(self, cameras: Collection[str] | None = None, lag_only: Collection[str] = ()) -> float | None:
        """When the oldest waiting LiDAR frame's wait for ``cameras`` and ``lag_only`` (as in :meth:`pop_ready`)
        ends by time alone (the caller's clock): the latest end of the waits of the cameras that have not passed
        it (a camera passing it ends the wait earlier, and the caller hands its view in then); None when no frame
        waits. A caller that polls can wake then instead of at its next poll. Without lags: ``since +
        max_wait_s``."""
        if not self._pending:
            return None
        _, t, since = self._pending[0]
        waits = self._waits(cameras, lag_only)
        if not waits:
            return since + self.max_wait_s
        return since + max((w for c, w in waits.items() if not self.has_passed(c, t)), default=0.0)

    def pop_oldest(self):
        """Release the oldest waiting LiDAR frame now (a caller bounding its queue)."""
        return self._pending.popleft()[0]

    def _ready(self, now: float, waits: dict[str, float], final: bool) -> bool:
        """May the oldest waiting frame go at ``now`` under ``waits`` (:meth:`_waits`)?"""
        if not self._pending:
            return False
        _, t, since = self._pending[0]
        return final or all(now > since + w or self.has_passed(c, t) for c, w in waits.items())

    def ready(self, now: float, *, cameras: Collection[str] | None = None, lag_only: Collection[str] = ()) -> bool:
        """Would :meth:`pop_ready` release the oldest waiting LiDAR frame at ``now`` (same arguments)? Nothing is
        released; False when no frame waits."""
        return self._ready(now, self._waits(cameras, lag_only), False)

    def pop_ready(self, now: float, *, cameras: Collection[str] | None = None, lag_only: Collection[str] = (),
                  final: bool = False) -> Iterator:
        """Release, in queue order, the waiting LiDAR frames that every camera waited for has passed or waited
        for as long as it is allowed at ``now`` (its own wait: module docstring, "Max wait"); ``final`` releases
        them all. ``cameras`` (default: all with views) are waited
        for their lag plus ``max_wait_s``, ``lag_only`` for their lag alone (not at all while it is 0)."""
        waits = self._waits(cameras, lag_only)
        while self._ready(now, waits, final):
            yield self._pending.popleft()[0]


__all__ = ["LIDAR_BASELINE_FRAMES", "ViewSelector", "sample_quantiles"]
