"""Which camera views are fused with which LiDAR frame, and how long a LiDAR frame waits for them.

One timing policy, used by the offline pipeline (:func:`freecap_core.pipeline.run_offline`) and by
the live fuser service; it knows no transport and no clock of its own.

- **History.** Each camera's views are kept in arrival order, at most ``history`` per camera. A view
  is anything with ``.estimate.t_lidar`` (a :class:`~freecap_core.fusion.CameraView`): the LiDAR
  time of the camera frame, s, with the camera's estimated clock offset applied.
- **Before / after.** For a LiDAR frame at LiDAR time ``t`` each camera contributes the last view
  with ``t_lidar <= t`` and the first with ``t_lidar > t`` (in arrival order), each only when
  ``|t_lidar - t| <= max_dt_s``: the two views that bracket ``t``, so the fuser can interpolate.
- **Passed.** A camera has passed ``t`` once its newest view has ``t_lidar >= t - tolerance_s``.
- **Max wait.** A queued LiDAR frame is released once every camera it waits for has passed it, or
  once ``now > since + max_wait_s``; ``since`` and ``now`` are on the caller's clock (offline: the
  stream's LiDAR time, ``since`` = the frame's own time; live: wall time of arrival). Frames are
  released in queue order. A caller that is behind (camera views received but not yet added) says when
  the oldest of those arrived (``queued_since``): a frame's wait is then over only once that is past its
  deadline too, so the views that came within the wait are fused however late the caller adds them.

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
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Collection, Iterator


class ViewSelector:
    """Per-camera view history, the before/after choice of views and the max-wait rule (module docstring).

    history: views kept per camera. max_wait_s: longest wait of a LiDAR frame for the cameras, s on the
    caller's clock. max_dt_s: largest ``|t_lidar - t|`` of a chosen view, s (inf: no limit).
    tolerance_s: a camera whose newest view is this much before ``t`` counts as having passed it, s.
    """

    def __init__(self, *, history: int, max_wait_s: float, max_dt_s: float = math.inf, tolerance_s: float = 0.0):
        if history < 1:
            raise ValueError(f"ViewSelector: history must be >= 1, got {history}")
        self.history = int(history)
        self.max_wait_s = float(max_wait_s)
        self.max_dt_s = float(max_dt_s)
        self.tolerance_s = float(tolerance_s)
        self._views: dict[str, deque] = {}
        self._pending: deque = deque()  # (frame, t, since)

    # ------------------------------------------------------------------ camera views
    def add(self, camera_id: str, view) -> None:
        """Keep ``view`` as camera ``camera_id``'s newest (the oldest beyond ``history`` is forgotten)."""
        views = self._views.get(camera_id)
        if views is None:
            views = self._views[camera_id] = deque(maxlen=self.history)
        views.append(view)

    def drop_camera(self, camera_id: str) -> None:
        """Forget a camera (it left): it is no longer waited for and contributes no views."""
        self._views.pop(camera_id, None)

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
        first-seen order) the last view at or before ``t`` and the first after it, within ``max_dt_s``."""
        chosen = []
        for camera_id, views in self._views.items():
            if cameras is not None and camera_id not in cameras:
                continue
            before = [v for v in views if v.estimate.t_lidar <= t]
            after = [v for v in views if v.estimate.t_lidar > t]
            for v in before[-1:] + after[:1]:
                if abs(v.estimate.t_lidar - t) <= self.max_dt_s:
                    chosen.append(v)
        return chosen

    # ------------------------------------------------------------------ LiDAR frames waiting
    def wait(self, frame, *, t: float, since: float) -> None:
        """Queue a LiDAR ``frame`` at LiDAR time ``t``; it waits until ``since + max_wait_s`` at most."""
        self._pending.append((frame, float(t), since))

    @property
    def pending(self) -> int:
        """LiDAR frames waiting."""
        return len(self._pending)

    def deadline(self) -> float | None:
        """When the oldest waiting LiDAR frame's wait is over (``since + max_wait_s``, the caller's clock), or
        None when none waits: a caller that polls can wake then instead of at its next poll."""
        return self._pending[0][2] + self.max_wait_s if self._pending else None

    def pop_oldest(self):
        """Release the oldest waiting LiDAR frame now (a caller bounding its queue)."""
        return self._pending.popleft()[0]

    def pop_ready(self, now: float, *, cameras: Collection[str] | None = None, final: bool = False,
                  queued_since: float | None = None) -> Iterator:
        """Release, in queue order, the waiting LiDAR frames that every camera of ``cameras`` (default:
        all with views) has passed or whose wait is over at ``now``; ``final`` releases them all.
        ``queued_since``: when (the caller's clock) the oldest camera view received but not yet added
        arrived (None: none waits); a wait is over only once both ``now`` and that are past its deadline."""
        if queued_since is not None:
            now = min(now, queued_since)
        while self._pending:
            _, t, since = self._pending[0]
            cams = self._views if cameras is None else cameras
            ready = final or now > since + self.max_wait_s or all(self.has_passed(c, t) for c in cams)
            if not ready:
                return
            yield self._pending.popleft()[0]


__all__ = ["ViewSelector"]
