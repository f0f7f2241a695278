"""Graceful degradation of the fuser: shed camera work, never LiDAR frames, decided by counted backlog.

Under overload the matcher already sheds the camera frames it cannot take (its per-camera queue keeps the
newest, and says so in its status). What remains is the fuser's own cost per
LiDAR frame, which grows with the cameras fused and their refinement. :class:`LoadShedder` watches the
LiDAR frames queued at the fuser each time it fuses one (``backlog``; not those waiting for late cameras)
and steps through levels, one step per :data:`STEP_FRAMES` fused frames at most:

0. everything; 1. no camera refinement (nor the learned refiner); 2. and at most half the cameras
(the ones with the lowest reprojection error); 3. at most one camera; 4. LiDAR only.

It steps up while the backlog is at least :data:`HIGH_BACKLOG` frames, and down one level after
:data:`RECOVER_FRAMES` fused frames in a row with no backlog: counted work, no wall-clock decisions, so
the same frames give the same levels on a fast and a slow machine. When the LiDAR stream ends (its last
liveliness token goes: a replay finished, the sensor left) there is no more work to shed for, so
:meth:`LoadShedder.stream_ended` returns to level 0 at once; before, the level of the last frames stayed in
``/status`` for ever, since only fused frames step it down.
"""

from __future__ import annotations

#: LiDAR frames waiting at the fuser that mean "falling behind".
HIGH_BACKLOG = 3
#: Fused frames between two steps up (each step gets the time to show its effect).
STEP_FRAMES = 4
#: Fused frames in a row without backlog before stepping down one level (3 s at 10 Hz).
RECOVER_FRAMES = 30
#: The highest level (LiDAR only).
MAX_LEVEL = 4


class LoadShedder:
    """Degradation level of the fuser from its counted backlog (see the module docstring)."""

    def __init__(self, *, high: int = HIGH_BACKLOG, step_frames: int = STEP_FRAMES,
                 recover_frames: int = RECOVER_FRAMES):
        self.high, self.step_frames, self.recover_frames = high, step_frames, recover_frames
        self.level = 0
        self._since_step = step_frames
        self._calm = 0
        self.shed_frames = 0  # fused frames with less than everything

    def observe(self, backlog: int) -> int:
        """Record one fused LiDAR frame with ``backlog`` frames waiting behind it; returns the level to use."""
        self._since_step += 1
        if backlog >= self.high:
            self._calm = 0
            if self.level < MAX_LEVEL and self._since_step >= self.step_frames:
                self.level += 1
                self._since_step = 0
        elif backlog == 0:
            self._calm += 1
            if self.level > 0 and self._calm >= self.recover_frames:
                self.level -= 1
                self._calm = 0
        if self.level:
            self.shed_frames += 1
        return self.level

    def stream_ended(self) -> None:
        """The LiDAR stream ended (no LiDAR is alive): nothing is queued or coming, level 0, counts kept."""
        self.level = 0
        self._calm = 0
        self._since_step = self.step_frames

    @property
    def refine(self) -> bool:
        return self.level == 0

    def camera_cap(self, n: int) -> int:
        """How many of ``n`` cameras to fuse at this level."""
        return {0: n, 1: n, 2: max(1, n // 2), 3: min(n, 1)}.get(self.level, 0)

    def describe(self) -> list[str]:
        """The work being shed, for ``/status`` (``degraded``); empty at level 0."""
        return [[], ["camera refinement off"], ["camera refinement off", "half the cameras fused"],
                ["camera refinement off", "one camera fused"], ["LiDAR only: no camera fused"]][self.level]
