"""Graceful degradation: shed camera work first, LiDAR frames (the same on every shard) last, by counted backlog.

Under overload the matcher already sheds the camera frames it cannot take (its per-camera queue keeps the
newest, and says so in its status). What remains is the fuser's own cost per
LiDAR frame, which grows with the cameras fused and their refinement. :class:`LoadShedder` watches the
LiDAR frames queued at the fuser each time it fuses one (``backlog``; not those waiting for late cameras)
and steps through levels, one step per :data:`STEP_FRAMES` fused frames at most:

0. everything; 1. no camera refinement (nor the learned refiner); 2. and at most half the cameras
(the ones with the lowest reprojection error); 3. at most one camera; 4. LiDAR only.

It steps up while the backlog is at least :data:`HIGH_BACKLOG` frames. It steps down by evidence: after
:data:`MIN_CALM_FRAMES` fused frames in a row with no backlog, one level when the lower level's predicted
wall time per frame fits the LiDAR frame interval with a margin,

    predicted_wall(L - 1) = cpu(L - 1) / share,    share = cpu(L) / wall(L) (now, at the current level L)
    step down when predicted_wall(L - 1) <= FIT_MARGIN * interval,

where ``cpu(L)`` is the stage's measured CPU time per frame fused at level ``L`` (its own thread's: the work,
which the machine's load hardly changes, so a figure measured a while ago still holds) and ``share`` the CPU
share the stage gets now (its CPU over its wall time per frame at the current level, the contention measured
fresh); the interval is the median gap of the LiDAR frames' own timestamps. Stepping up needs a queue of
:data:`HIGH_BACKLOG`, stepping down a prediction of at most :data:`FIT_MARGIN` of the interval: between the
two a steady load holds its level. A level below that was never measured (or a core that reports no cost)
falls back to the counted rule: down one level after :data:`RECOVER_FRAMES` calm frames. A step down taken
back (the next level change after it is a step up: the prediction was wrong, e.g. work outside the measured
frame, or the load rose) hands that level to the counted rule, its wait doubled each time
(``RECOVER_FRAMES``, then 2x, 4x ...), so not even a wrong prediction can make it oscillate: the level
changes of a steady load grow with the log of its length. The costs are wall-clock measurements: the shedder is a
live-path control only (offline and deterministic paths never run it), and without costs it is the counted
rule alone, the same frames giving the same levels on any machine. When the LiDAR stream ends (its last
liveliness token goes: a replay finished, the sensor left) there is no more work to shed for, so
:meth:`LoadShedder.stream_ended` returns to level 0 at once; before, the level of the last frames stayed in
``/status`` for ever, since only fused frames step it down.

Beyond camera work, a sharded stage that still falls behind thins the LiDAR frames themselves:
:class:`FrameThinner` keeps a frame when ``seq % 2**level == 0``, the level stepped by counted backlog, so
every shard of a stage keeps the same frames (a nested rule: what a higher level keeps, every lower one
keeps) and the frames that come out are complete; each shard answers the frames it sheds
(``services/bus/shards.py``). :class:`SeqGaps` counts the LiDAR seq numbers missing from a stream, so a frame
lost anywhere upstream is visible in ``/status``.
"""

from __future__ import annotations

from .timesync import FrameInterval

#: LiDAR frames waiting at the fuser that mean "falling behind".
HIGH_BACKLOG = 3
#: Fused frames between two steps up (each step gets the time to show its effect).
STEP_FRAMES = 4
#: Fused frames in a row without backlog before stepping down one level (3 s at 10 Hz).
RECOVER_FRAMES = 30
#: The highest level (LiDAR only).
MAX_LEVEL = 4
#: Fused frames in a row without backlog before an evidence step down (a start-up queue has drained).
MIN_CALM_FRAMES = 3
#: Fraction of the LiDAR frame interval the lower level's predicted wall time per frame may take (the rest:
#: the stage's other work -- camera estimates, decoding, publishing -- and jitter); 0.7 leaves 30 %.
FIT_MARGIN = 0.7
#: Weight of a new sample in the per-level cost averages (about the last 5 frames).
COST_ALPHA = 0.2
#: LiDAR timestamp gaps kept for the frame interval (their median).
INTERVAL_SAMPLES = 16


class LoadShedder:
    """Degradation level of the fuser from its counted backlog and measured per-frame cost (module docstring).

    Per fused frame: :meth:`observe` (the backlog behind it, its LiDAR time) gives the level to fuse it at;
    after the frame, :meth:`record_cost` (its wall and CPU seconds) feeds the prediction. ``transitions``
    counts level changes (``/status``).
    """

    def __init__(self, *, high: int = HIGH_BACKLOG, step_frames: int = STEP_FRAMES,
                 recover_frames: int = RECOVER_FRAMES, min_calm: int = MIN_CALM_FRAMES,
                 fit_margin: float = FIT_MARGIN):
        if high < 1 or step_frames < 1 or recover_frames < 1 or min_calm < 1 or not 0.0 < fit_margin <= 1.0:
            raise ValueError("LoadShedder: high, step_frames, recover_frames, min_calm >= 1; 0 < fit_margin <= 1")
        self.high, self.step_frames, self.recover_frames = high, step_frames, recover_frames
        self.min_calm, self.fit_margin = min_calm, fit_margin
        self.level = 0
        self._since_step = step_frames
        self._calm = 0
        self.shed_frames = 0  # fused frames with less than everything
        self.transitions = 0  # level changes
        #: level -> CPU seconds per frame fused at it (running average); the work, kept across load changes
        self.cpu_s: dict[int, float] = {}
        #: CPU over wall time per frame at the current level (running average; reset on each level change)
        self._share: float | None = None
        self._interval = FrameInterval(INTERVAL_SAMPLES)  # of the LiDAR frames' own timestamps
        #: level -> counted calm frames needed to step down to it after failed evidence steps (absent: evidence)
        self._backoff: dict[int, int] = {}
        self._last_move: str | None = None  # "up", "down": the last level change

    @property
    def interval_s(self) -> float | None:
        """Median gap of the LiDAR timestamps seen, s (None: fewer than two frames)."""
        return self._interval.median_s

    def predicted_wall_s(self, level: int) -> float | None:
        """Wall seconds per frame at ``level`` with the CPU share measured now (None: not measured)."""
        if level not in self.cpu_s or not self._share:
            return None
        return self.cpu_s[level] / self._share

    def record_cost(self, level: int, wall_s: float, cpu_s: float) -> None:
        """The frame just fused at ``level`` took ``wall_s`` of wall and ``cpu_s`` of its thread's CPU time."""
        if not (wall_s > 0.0 and cpu_s >= 0.0):
            return
        prev = self.cpu_s.get(level)
        self.cpu_s[level] = cpu_s if prev is None else prev + COST_ALPHA * (cpu_s - prev)
        if level == self.level:
            share = min(1.0, cpu_s / wall_s)
            self._share = share if self._share is None else self._share + COST_ALPHA * (share - self._share)

    def _set(self, level: int) -> None:
        if level > self.level:  # only a step up waits STEP_FRAMES for the next: after a step down, up at once
            self._since_step = 0
        self.level = level
        self._calm = 0
        self._share = None  # the share is re-measured at the new level
        self.transitions += 1

    def _step_down_wait(self) -> int | None:
        """Calm frames needed to step down one level now (None: the evidence says the level below does not fit)."""
        below = self.level - 1
        if below in self._backoff:  # its evidence was wrong before: the counted rule, waiting longer each time
            return self._backoff[below]
        wall, interval = self.predicted_wall_s(below), self.interval_s
        if wall is None or interval is None:  # no evidence: the counted rule
            return self.recover_frames
        if wall <= self.fit_margin * interval:
            return self.min_calm if self._since_step >= self.step_frames else None
        return None

    def observe(self, backlog: int, t: float | None = None) -> int:
        """Record one fused LiDAR frame (LiDAR time ``t``, s) with ``backlog`` frames waiting behind it; returns
        the level to use."""
        self._interval.push(t)
        self._since_step += 1
        if backlog >= self.high:
            self._calm = 0
            if self.level < MAX_LEVEL and self._since_step >= self.step_frames:
                if self._last_move == "down":  # the step down was taken back: its evidence (or count) was wrong
                    self._backoff[self.level] = 2 * self._backoff.get(self.level, max(1, self.recover_frames // 2))
                self._set(self.level + 1)
                self._last_move = "up"
        elif backlog == 0:
            self._calm += 1
            if self.level > 0:
                wait = self._step_down_wait()
                if wait is not None and self._calm >= wait:
                    self._set(self.level - 1)
                    self._last_move = "down"
        if self.level:
            self.shed_frames += 1
        return self.level

    def stream_ended(self) -> None:
        """The LiDAR stream ended (no LiDAR is alive): nothing is queued or coming, level 0, counts kept."""
        self.level = 0
        self._calm = 0
        self._since_step = self.step_frames
        self._share = None
        self._interval.restart()
        self._last_move = None
        self._backoff.clear()  # a new stream may load the machine differently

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


#: LiDAR frames queued at a stage that mean "shedding camera work was not enough": thin the LiDAR frames
#: (the fuser's queue holds 16: thinning starts where dropping the oldest would soon start).
THIN_BACKLOG = 12
#: Frames in a row with a short backlog (at most a quarter of ``high``) before thinning one level less.
THIN_RECOVER_FRAMES = 10
#: The highest thinning level: 1 LiDAR frame in ``2 ** THIN_MAX_LEVEL`` kept (8: 1.25 Hz out of 10 Hz).
THIN_MAX_LEVEL = 3


def keeps_seq(seq: int, level: int) -> bool:
    """Is the LiDAR frame ``seq`` processed at thinning ``level`` (``seq % 2**level == 0``)?

    The rule is nested: a frame kept at a level is kept at every lower one, so when shards of a stage sit at
    different levels (each decides from its own backlog) every frame the most thinned shard keeps is kept by
    all, and comes out complete; the others' extra frames are answered but cannot complete.

    >>> [s for s in range(9) if keeps_seq(s, 2)]
    [0, 4, 8]
    """
    return int(seq) % (1 << int(level)) == 0


class FrameThinner:
    """Which LiDAR frames a stage processes when it cannot keep up with all of them (counted backlog, by seq).

    :meth:`observe` is called for every LiDAR frame the stage takes from its queue, kept or not, with the
    frames still queued behind it (``backlog``). The level steps up one (at most once per ``step_frames``
    frames) while ``backlog >= high``, and down one after ``recover_frames`` frames in a row with a backlog of
    at most ``high // 4`` (not 0: a loaded stage that keeps up rarely empties its queue, and thinning is the
    costliest shedding, so it ends sooner than the camera shedding does);
    a frame is processed when :func:`keeps_seq` holds at the level. Counted work and the frame's own seq,
    never the wall clock: shards seeing the same backlog shed the same frames, on any machine. A shed frame
    is still answered by the stage (``services.bus.shards``), so nothing downstream waits for it.
    """

    def __init__(self, *, high: int = THIN_BACKLOG, step_frames: int = STEP_FRAMES,
                 recover_frames: int = THIN_RECOVER_FRAMES, max_level: int = THIN_MAX_LEVEL):
        if high < 1 or step_frames < 1 or recover_frames < 1 or max_level < 0:
            raise ValueError("FrameThinner: high, step_frames and recover_frames must be >= 1, max_level >= 0")
        self.high, self.step_frames, self.recover_frames, self.max_level = high, step_frames, recover_frames, max_level
        self.level = 0
        self._since_step = step_frames
        self._calm = 0
        self.kept = 0
        self.shed = 0

    def observe(self, seq: int, backlog: int) -> bool:
        """One LiDAR frame ``seq`` taken with ``backlog`` frames queued behind it; True: process it."""
        self._since_step += 1
        if backlog >= self.high:
            self._calm = 0
            if self.level < self.max_level and self._since_step >= self.step_frames:
                self.level += 1
                self._since_step = 0
        elif backlog <= self.high // 4:
            self._calm += 1
            if self.level > 0 and self._calm >= self.recover_frames:
                self.level -= 1
                self._calm = 0
        keep = keeps_seq(seq, self.level)
        if keep:
            self.kept += 1
        else:
            self.shed += 1
        return keep

    def stream_ended(self) -> None:
        """The LiDAR stream ended (no LiDAR is alive): nothing more to thin for, level 0, counts kept."""
        self.level = 0
        self._calm = 0
        self._since_step = self.step_frames

    def describe(self) -> list[str]:
        """The LiDAR frames being shed, for ``/status`` (``degraded``); empty at level 0."""
        return [f"1 LiDAR frame in {1 << self.level} processed"] if self.level else []

    def status(self) -> dict:
        return {"thin_level": self.level, "lidar_frames_kept": self.kept, "lidar_frames_shed": self.shed}


class SeqGaps:
    """LiDAR sequence numbers missing from a stream, per source: a frame lost upstream becomes visible.

    :meth:`see` takes each frame's seq in arrival order; a jump from ``last`` to ``seq > last + 1`` counts
    ``seq - last - 1`` missing frames; a repeated or older seq (a duplicate, or a replay that started over
    when it is far back) counts nothing and, when older, restarts the count from it.

    >>> g = SeqGaps(); [g.see("lidar0", s) for s in (0, 1, 4, 5, 5, 0, 2)]
    [0, 0, 2, 0, 0, 0, 1]
    >>> g.missing
    {'lidar0': 3}
    """

    def __init__(self):
        self.missing: dict[str, int] = {}
        self._last: dict[str, int] = {}

    def see(self, source: str, seq: int) -> int:
        """Record ``seq`` of ``source``; returns the frames found missing just before it."""
        seq = int(seq)
        last = self._last.get(source)
        self.missing.setdefault(source, 0)
        if last is not None and seq == last:
            return 0
        self._last[source] = seq
        if last is None or seq < last:
            return 0
        gap = seq - last - 1
        self.missing[source] += gap
        return gap

    def forget(self, source: str) -> None:
        self.missing.pop(source, None)
        self._last.pop(source, None)
