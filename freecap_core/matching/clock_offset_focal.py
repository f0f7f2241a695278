"""Clock offset and focal length: the camera's calibration state and its refits.

:class:`Calibration` owns the clock offset (LiDAR time = camera time + offset), the focal length of a
camera without K, their priors fused over refits, and the refit in progress. A refit is a bounded
1-D search (grid, then Brent) over the offset and the focal length minimising the re-projection error
pooled over up to ``refit.frames`` window frames with matches (:func:`calibrate_steps`, a pure
generator of steps: one step = one window frame's LM pose at one candidate value), so that the live
matcher can time-slice it (:meth:`Calibration.advance`).

The slices are budgeted per second of camera time, not per frame: ``refit_steps_per_frame`` is the budget of a
frame at ``refit_reference_fps`` (30), and a camera of another rate gets it scaled by its frame interval (the median
of its last :data:`FRAME_INTERVALS` frame-to-frame intervals on its own clock) against the reference's,
:meth:`Calibration.slice_steps`. So a 10 fps phone finishes its acquisition's refit (~100-140 steps) in the same
0.3-0.5 s of camera time as a 30 fps camera, at the same refit CPU per second, instead of 3x later. Counted work and
the frames' own timestamps, never the clock: deterministic.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ..frames import CameraKeypoints
from ..pnp import MIN_POINTS, refine_lm, solve_sqpnp
from ..timesync import FrameInterval, LidarBuffer, frames_for_camera_time, minimize_bounded_steps, search_offset_steps
from .batch_lm import pack_problems, packed_squared_errors, refine_packed_lm, trimmed_sums
from .config import MatchingConfig, RefitConfig
from .costs import MAX_LM_POINTS, gather_pairs, quantile80, subsample
from .static_camera import FOCAL_SIGMA, StaticPool
from .types import CalibRecord, RefitResult, WindowRecord

log = logging.getLogger(__name__)

CALIB_LM_ITERATIONS = 10  # LM iterations of each record's pose at a candidate offset / focal length
# The tracked refits' schedule is counted in SLOTS: frames of a camera at ``refit_reference_fps`` (30) since the
# acquisition, i.e. an amount of camera time (slot / 30 s). A slot stands for time -- the window filling, the people
# moving, the gait's period, how long matches have held -- not for a number of samples: a refit's evidence is its
# records (``refit.frames`` window frames with matches, counted in frames wherever it runs). A camera slower than the
# reference runs the refit of a slot after :meth:`Calibration.slot_frames` tracked frames (the same camera time, never more
# frames than the slot itself; 30 fps and faster: the slot's count), as the flip checks go by camera time
# (``ambiguity.flip_check_frames``). Before, a 5 fps camera without K refitted at tracked frames 10, 20, 40 = 2, 4,
# 8 s (and over a 90-frame window reaching past the LiDAR history, :func:`calibration_records`: what held its focal
# sigma; docs/experiments/focal-time-2026-12-21f.md).
FIRST_REFIT_AT = 10  # slot of the first refit after an acquisition (0.33 s); later ones at 20, 40, 80, 160, 320, +900
COARSE_REFIT_AT = 40  # this refit re-searches the whole offset range (acquisition had a few frames; gait is periodic)
FOCAL_WALK_STEPS = 3  # a local focal search whose minimum sits on a bound walks on by up to 3 (log) steps of 0.3
FOCAL_WALK_AFTER = 80  # ... in the refits from this slot on (2.7 s: earlier ones may fit wrong matches)
LAST_DOUBLING_SLOT = 240  # a slot below this (8 s) is followed by twice it (... 160 -> 320), then REFIT_EVERY_SLOTS on
REFIT_EVERY_SLOTS = 900  # 30 s of camera time between the late refits
FOCAL_PRIOR_DECAY = 0.8  # the fused focal information is multiplied by this per refit (windows overlap; zoom)
FOCAL_PRIOR_SETTLE = 0.05  # without information, a refit moving log f by more keeps none (still converging)
OFFSET_PRIOR_DECAY = 0.8  # the fused offset information per refit (a clock may drift)
OFFSET_PRIOR_STEP_S = 0.01  # the offset information is the objective's curvature at +-10 ms
OFFSET_JUMP_S = 0.06  # a coarse re-search landing farther than this from a calibrated offset ...
OFFSET_JUMP_RATIO = 0.9  # ... must cost less than this x the best offset within 40 ms (gait aliases)
# the coarse offset grid (+-max_offset_s in 50-ms cells) is evaluated on every 3rd refit record (at least 3): it only
# picks the cell; the Brent search within it, the jump test and the focal searches use all records (issue 18: at 10
# steps a frame the full-record coarse refit took 2.3-2.8 s of camera time and finished on none of 17 wide cameras)
COARSE_GRID_STRIDE = 3
FRAME_INTERVALS = 9  # frame-to-frame intervals (camera clock) whose median is the camera's frame interval
# a camera slower than reference / 4 (7.5 fps at 30) gets at most 4x a frame's refit budget per call, so that one
# call stays within ~4 x 10 steps x 0.3 ms = 12 ms of refit CPU (a 1 fps camera would otherwise take 300 steps a call)
MAX_SLICE_SCALE = 4.0


@dataclass
class Refit:
    """A clock/focal refit in progress: its step generator (returning a
    :class:`~freecap_core.matching.types.RefitResult`), its kind and the tracked-frame count it was scheduled
    at (0: acquisition)."""

    steps: object
    coarse: bool
    slot: int = 0


def calibration_records(window, max_offset: float, lidar: LidarBuffer, frames: int,
                        window_s: float | None = None) -> list[CalibRecord]:
    """Window frames with matches for a refit, frozen: at most ``frames`` spread evenly, and only frames whose
    LiDAR data is interpolated (not extrapolated) for every offset up to ``max_offset`` -- extrapolated joints
    are noisier, which would bias the search towards small offsets -- unless fewer than 3 such frames exist.

    ``window_s`` (s of camera time, None: the whole window): only frames within this span of the window's newest
    frame. The refit window stands for camera time -- ``refit.window`` frames at ``refit_reference_fps``, 3 s, the
    span the matcher's LiDAR history of ``LIDAR_HORIZON_S`` = 4 s is sized to cover with the offset range -- so a
    camera slower than the reference rate gets that span (:meth:`Calibration.start`; 30 fps and faster: the whole
    window, as before); ``frames`` is the evidence (records) and stays a count. Without it, a 5 fps camera's 90-frame
    window reached 18 s back, past the LiDAR history, and every refit from its 4th second on found no offset covered
    (``calib_cost_steps``: inf) and kept no focal information (docs/experiments/focal-time-2026-12-21f.md)."""
    recs: list[WindowRecord] = [r for r in window if r.match]
    if window_s is not None and recs:
        t_new = window[-1].t
        recs = [r for r in recs if r.t >= t_new - window_s]
    span = lidar.t_range
    if span is not None:
        inner = [r for r in recs if r.t + max_offset <= span[1]]
        if len(inner) >= 3:
            recs = inner
    n = frames
    if len(recs) > n:
        idx = np.linspace(0, len(recs) - 1, n).round().astype(int)
        recs = [recs[i] for i in idx]
    return [CalibRecord(r.t, r.tids, r.x2, r.w2, r.pose, r.match) for r in recs]


class Calibration:
    """One camera's clock offset and focal length, and their refits.

    ``lidar``: the matcher's LiDAR buffer (refits run over a snapshot of it). ``offset`` s; ``f_est`` px (None until a camera without K is first seen);
    ``focal_prior`` / ``offset_prior``: (log focal px, information) and (offset s, information 1 / s^2)
    fused over refits ((0, 0) before the first: no information). ``steps`` / ``steps_last``: refit steps
    done in all / since :meth:`begin_frame`.
    """

    def __init__(self, config: MatchingConfig, lidar: LidarBuffer, name: str = ""):
        self.config = config
        self.lidar = lidar
        self.name = name
        self.offset = 0.0
        self.f_est: float | None = None
        self.f_calibrated = False
        self.o_calibrated = False  # the clock offset comes from a refit
        self.focal_prior: tuple[float, float] = (0.0, 0.0)
        self.focal_joints_per_unit = 1.0  # the last refit's joints per (record, person): focal_information's divisor
        # the log-focal information the static pool's scatter shows, while its focal length is in use
        self.focal_info_pool: float | None = None
        self.offset_prior: tuple[float, float] = (0.0, 0.0)
        self.running: Refit | None = None
        self.refits = 0
        self.rejected = 0  # refits whose focal length explained the frame worse than the one in use (not taken)
        self.steps = 0
        self.steps_last = 0
        self.next_at = 0  # the next refit's slot (frames at refit_reference_fps since the acquisition: camera time)
        self.next_due = 0  # ... and the tracked-frame count it runs at on this camera (slot_frames)
        self._interval = FrameInterval(FRAME_INTERVALS)

    def begin_frame(self, t: float | None = None) -> None:
        """A new camera frame at ``t`` s (camera clock; None: not known): the per-call step count starts over, and
        the interval since the last frame (positive ones only: a clock jump back is no interval) joins the frame
        interval's estimate (:meth:`frame_interval`)."""
        self.steps_last = 0
        self._interval.push(t)

    def frame_interval(self) -> float | None:
        """The camera's frame interval, s: the median of its last :data:`FRAME_INTERVALS` frame-to-frame intervals
        (camera clock); None before its second frame."""
        return self._interval.median_s

    def slice_steps(self, steps_per_frame: int | None) -> int | None:
        """Refit steps this call may take for a budget of ``steps_per_frame`` at ``refit_reference_fps``: scaled by
        the camera's frame interval against the reference's, ``round(steps x interval x reference_fps)``, the scale
        clipped to at most :data:`MAX_SLICE_SCALE`, at least 1 step (None / 0 -> unchanged: blocking refits; no
        reference rate, or no interval known yet -> unchanged). The budget per second of camera time is then the
        same at every frame rate: a 10 fps camera gets 30 steps a frame where a 30 fps one gets 10."""
        ref = self.config.refit_reference_fps
        dt = self.frame_interval()
        if not steps_per_frame or not ref or dt is None:
            return steps_per_frame
        scale = min(dt * ref, MAX_SLICE_SCALE)
        return max(1, int(round(steps_per_frame * scale)))

    _ESTIMATES = ("offset", "o_calibrated", "offset_prior", "f_est", "f_calibrated", "focal_prior",
                  "focal_joints_per_unit", "focal_info_pool", "rejected")

    def estimates(self) -> dict:
        """The clock offset and focal length estimates and their priors, for :meth:`restore` (a refit's answer that
        the frame rejects)."""
        return {k: getattr(self, k) for k in self._ESTIMATES}

    def restore(self, estimates: dict) -> None:
        """Put back the estimates of :meth:`estimates` (the refit taken since is undone; its steps stay counted)."""
        for k, v in estimates.items():
            setattr(self, k, v)

    # ------------------------------------------------------------------ intrinsics and time
    def estimate_focal(self, frame: CameraKeypoints) -> bool:
        ef = self.config.refit.estimate_focal
        return (frame.K is None) if ef is None else bool(ef)

    def focal_information(self) -> float:
        """What the data say about log f (1 / relative sigma^2; 0: nothing): the fused information of the refits (or the
        static pool) divided by the joints per (record, person) unit of the last refit. The refits fuse the
        information as if every joint were an independent measurement (their objective and its curvature, and the
        prior's weight in it, are in those units: the estimate is theirs); a person's joints in a frame share one
        error -- the offset between the LiDAR's and the detector's skeleton, a detector's bias -- so the reported
        uncertainty counts a (record, person) as one unit. On 19 cameras without K of the train scenes (wide seeds
        0-30 and the hand-made ones) the refits' own 2 sigma held the focal error on 61 % of the frames, this one on
        90 % of those of the 13 scenes with such cameras
        (docs/experiments/matching-focal-doubt-2026-12-21.md). A static camera whose focal length is the static
        pool's reports the pool's own (``StaticPool.focal_info_honest``: its pairs' scatter clustered by frame,
        blocks of frames and person), not the pool's joint count over this divisor (every pooled frame counted as
        independent: 2 sigma of 0.25 % on a camera 0.5 % off)."""
        if self.focal_info_pool is not None:
            return self.focal_info_pool
        info = self.focal_prior[1]
        return info / self.focal_joints_per_unit if info > 0 else 0.0

    def focal_rel_sigma(self) -> float:
        """The focal length's relative 1 sigma, 1 / sqrt(:meth:`focal_information`) (sigma_f / f, log units); inf when
        the data say nothing yet (the scale evidence is then off, the estimate's ``focal_sigma_px`` NaN)."""
        info = self.focal_information()
        return 1.0 / math.sqrt(info) if info > 0 else math.inf

    def intrinsics(self, frame: CameraKeypoints) -> np.ndarray:
        """K (3, 3) in use for ``frame``: the camera's own, or the estimated focal length at the image centre."""
        if frame.K is not None and not self.estimate_focal(frame):
            return np.asarray(frame.K, float)
        w, h = frame.image_size
        if self.f_est is None:
            self.f_est = float(math.hypot(w, h)) if frame.K is None else float(frame.K[0, 0])
        cx, cy = (w / 2.0 - 0.5, h / 2.0 - 0.5) if frame.K is None else (frame.K[0, 2], frame.K[1, 2])
        return np.array([[self.f_est, 0.0, cx], [0.0, self.f_est, cy], [0.0, 0.0, 1.0]])

    def extrapolation_inflation(self, t_cam: float, tau_s: float) -> float:
        """Variance factor of a frame whose LiDAR joints are extrapolated past the newest sweep: 1 + (h / tau)^2
        for a horizon h = t_cam + offset - newest sweep (s) > 0, else 1. Constant-velocity extrapolation of
        walking limbs errs more the further it reaches: the matcher's per-frame pose error at 75-100 ms
        past a sweep is 1.35-1.55x that at 0-25 ms."""
        rng = self.lidar.t_range
        if rng is None:
            return 1.0
        h = t_cam + self.offset - rng[1]
        return 1.0 + (h / tau_s) ** 2 if h > 0 else 1.0

    @property
    def offset_fused(self) -> bool:
        """Whether the clock offset is a fused estimate (the last refit kept offset information); False before the
        first refit and after one that started the offset estimate over (a jump, or a focal length still
        converging)."""
        return self.offset_prior[1] > 0

    def take_pooled_focal(self, f: float, info: float, honest_info: float | None = None) -> None:
        """A static camera without K: the focal length (px) pooled over the window, of information ``info``
        (1 / px^2, every pooled pair counted as independent, as the refits count their joints), becomes the
        estimate when it is at least as certain as the refits' fused prior (which it then replaces: the pool holds
        more frames than a refit's window). ``honest_info`` (1 / px^2): what the pooled pairs' own scatter shows
        (``StaticPool.focal_info_honest``), which :meth:`focal_information` then reports until a refit's focal
        length replaces the pool's."""
        lf, li = math.log(f), info * f * f  # in log focal: 1 / (relative error)^2
        if li < self.focal_prior[1] or li < 1.0 / FOCAL_SIGMA ** 2:
            return
        self.f_est = f
        self.f_calibrated = True
        self.focal_prior = (lf, li)
        self.focal_info_pool = None if honest_info is None else float(honest_info) * f * f

    # ------------------------------------------------------------------ refits
    def start(self, frame: CameraKeypoints, K, coarse: bool, window, pool: StaticPool, pool_pose,
              walk: bool = False) -> Refit | None:
        """Begin a refit over a snapshot of ``window`` and of the LiDAR history (None: nothing to do). A camera
        the ``pool`` holds static fits one pose (from ``pool_pose``) to all frames instead of one per frame."""
        cfg = self.config.refit
        self.refits += 1
        lidar = self.lidar.snapshot()  # the live buffer drops old frames while a time-sliced refit runs
        ref = self.config.refit_reference_fps
        slower = self.slot_frames(cfg.window) < cfg.window  # a camera slower than the reference rate
        recs = calibration_records(window, cfg.max_offset_s if coarse else self.offset + 0.05, lidar, cfg.frames,
                                   window_s=cfg.window / ref if slower else None)
        if len(recs) < 3:
            return None
        est_f = self.estimate_focal(frame)
        est_o = cfg.estimate_offset and cfg.max_offset_s > 0
        if not (est_f or est_o):
            return None
        f0 = float(math.hypot(*frame.image_size))
        joint = pool_pose if pool.static else None
        steps = calibrate_steps(recs, lidar, np.array(K, float), self.offset, f0, est_f, est_o, coarse, cfg,
                                focal_grid=not (coarse and self.f_calibrated), walk=walk, joint=joint,
                                focal_prior=self.focal_prior if est_f else None,
                                offset_prior=self.offset_prior if est_o else None,
                                offset_known=self.o_calibrated)
        return Refit(steps, coarse)

    def slot_frames(self, slot: int) -> int:
        """Tracked frames of this camera that stand for ``slot``: the same camera time at its frame interval
        (``timesync.frames_for_camera_time``), never more frames than the slot."""
        return frames_for_camera_time(slot, self.frame_interval(), self.config.refit_reference_fps)

    def schedule(self, frame: CameraKeypoints, K, tracked_frames: int, window, pool: StaticPool, pool_pose) -> None:
        """Start the refit due at ``tracked_frames`` tracked frames since the acquisition, if none runs: early refits
        while the window fills (offset / focal from few frames are rough), then rarely. Due by camera time: the
        slots 10, 20, 40, 80, 160, 320 (frames at ``refit_reference_fps``), then every 900 more, each after
        :meth:`slot_frames` tracked frames (a 5 fps camera: 2, 3, 7, 13, 27, 53, then every 150). The slot, not the
        frame count, says the refit's kind (coarse, focal walk, early budget)."""
        if self.running is not None or tracked_frames < self.next_due:
            return
        slot = self.next_at
        if slot < LAST_DOUBLING_SLOT:
            self.next_at = slot * 2
            self.next_due = self.slot_frames(self.next_at)
        else:
            self.next_at = slot + REFIT_EVERY_SLOTS
            self.next_due = tracked_frames + self.slot_frames(REFIT_EVERY_SLOTS)
        self.running = self.start(frame, K, coarse=slot == COARSE_REFIT_AT, window=window, pool=pool,
                                  pool_pose=pool_pose, walk=slot >= FOCAL_WALK_AFTER)
        if self.running is not None:
            self.running.slot = slot

    def advance(self, max_steps: int | None) -> RefitResult | None:
        """Run the refit in progress for at most ``max_steps`` steps (None / 0: to completion) -> its result
        once it has finished (the refit is then closed), else None. Counts work, never the clock."""
        r = self.running
        try:
            done = 0
            while True:
                next(r.steps)
                self.steps += 1
                self.steps_last += 1
                done += 1
                if max_steps and done >= max_steps:
                    return None
        except StopIteration as stop:
            self.running = None
            return stop.value
        except Exception as exc:  # never let a refit break tracking
            log.warning("camera %s: clock/focal refit abandoned (%s)", self.name, exc)
            self.running = None
            return None

    def scheduled_slice(self) -> int | None:
        """The steps of the running refit's slice on this frame (None / 0: to completion): the early refits (slot
        within ``refit.early_frames``, frames at ``refit_reference_fps``: camera time since an acquisition) get
        ``refit.early_steps_per_frame``, the later ones ``refit_steps_per_frame``, each per frame at ``refit_reference_fps`` (:meth:`slice_steps`: the same steps per
        second of camera time at any frame rate)."""
        early = self.running is not None and self.running.slot <= self.config.refit.early_frames
        return self.slice_steps(self.early_steps() if early else self.config.refit_steps_per_frame)

    def early_steps(self) -> int | None:
        """Steps per frame of the acquisition's and the early refits (``refit.early_steps_per_frame``, None: the
        general ``refit_steps_per_frame``)."""
        e = self.config.refit.early_steps_per_frame
        return self.config.refit_steps_per_frame if e is None else e

    def run_now(self, refit: Refit) -> RefitResult:
        """Run a refit to completion (its steps counted)."""
        gen = refit.steps
        while True:
            try:
                next(gen)
            except StopIteration as stop:
                return stop.value
            self.steps += 1
            self.steps_last += 1

    def apply(self, out: RefitResult, K, pool: StaticPool) -> bool:
        """Take a finished refit; K (3, 3) the intrinsics in use -> changed? While the static ``pool`` holds a
        certain focal length that the refit agrees with, the refit takes the clock offset only."""
        off, f, est_f, info, o_info, per_unit = out
        if o_info is not None:
            self.offset_prior = (o_info[0], o_info[1] * OFFSET_PRIOR_DECAY)
        moved = abs(off - self.offset) > 1e-9
        changed = moved or (est_f and abs(f - K[0, 0]) > 1e-6)
        self.offset = float(off)
        self.o_calibrated = True
        if est_f and pool.holds_focal(f):
            return moved  # the pool's focal length stands
        if est_f:
            self.f_est = float(f)
            self.f_calibrated = True
            self.focal_info_pool = None  # the refit's focal length replaces the pool's
            if info is not None:
                self.focal_prior = (info[0], info[1] * FOCAL_PRIOR_DECAY)
                self.focal_joints_per_unit = float(per_unit)
        return changed

    def calibrate(self, frame: CameraKeypoints, K, coarse: bool, window, pool: StaticPool, pool_pose) -> bool:
        """Estimate the clock offset and (without K) the focal length over the window, now -> changed?"""
        refit = self.start(frame, K, coarse, window, pool, pool_pose)
        return self.apply(self.run_now(refit), K, pool) if refit is not None else False

    def restart_schedule(self) -> None:
        """A new acquisition: the tracked refits start again at slot :data:`FIRST_REFIT_AT`."""
        self.next_at = FIRST_REFIT_AT
        self.next_due = self.slot_frames(FIRST_REFIT_AT)


def calib_cost_steps(recs, offset, f, Kc, lidar: LidarBuffer, cache: dict | None = None, joint=None):
    """The refits' pooled re-projection objective (mean of squared errors, px^2) as a generator: yields after
    each record's LM pose (one refit step).

    recs: :func:`calibration_records`; offset s; f px; Kc (3, 3) whose fx, fy are replaced by f;
    lidar: the buffer (a snapshot) the LiDAR joints come from. Per record, the pose is refined by LM
    from the record's tracked pose (SQPnP + LM without one) on its matched pairs' joints; the
    objective is the mean squared re-projection error (px^2) over all records' joints, each record's
    worst joints trimmed (at 4x its 80th percentile); inf without evidence. ``cache``: a dict kept over
    one refit for the pooled correspondences per (record, offset) (the focal searches revisit offsets).
    ``joint`` (R, t): the camera is static -- one LM pose for all records, from this start (the pooled
    pose), instead of one per record: a clock offset or focal length can then no longer be absorbed by
    per-frame poses."""
    K = Kc.copy()
    K[0, 0] = K[1, 1] = f
    span = lidar.t_range
    if span is None or recs[0].t + offset < span[0] - 0.02 or recs[-1].t + offset > span[1] + 0.2:
        return float("inf")  # the LiDAR history does not cover this offset: no evidence either way
    tot, n = 0.0, 0
    if joint is not None:
        # a static camera: one pose for every record (a clock offset then cannot hide in per-frame poses)
        Xs, xs = [], []
        for i, rec in enumerate(recs):
            Xx = _calib_pairs_cached(cache, i, rec, offset, lidar)
            if Xx:
                Xs.append(Xx[0])
                xs.append(Xx[1])
            yield
        if not Xs:
            return float("inf")
        X, x = np.concatenate(Xs), np.concatenate(xs)
        pose = refine_lm(*subsample(X, x, 4 * MAX_LM_POINTS), K, *joint, iterations=CALIB_LM_ITERATIONS)
        if pose is None:
            return float("inf")
        e2 = squared_errors(X, x, *pose, K)
        e2 = np.minimum(e2, quantile80(e2) * 4.0 + 1e-9)
        if cache is not None:
            cache["n"] = len(e2)
        return float(e2.mean())
    # every record's pose at this candidate in one batched LM from the records' tracked poses (batch_lm: the same
    # objective as OpenCV's solvePnPRefineLM at ~1/3 of 15 calls' CPU); the correspondences per offset are packed
    # once per refit (the focal searches revisit offsets). Still one step per record with pairs, as before.
    items = []
    for i, rec in enumerate(recs):
        Xx = _calib_pairs_cached(cache, i, rec, offset, lidar)
        if Xx:
            items.append((rec.pose, *Xx))
    packed = cache.get(("packed", offset)) if cache is not None else None
    if packed is None:
        packed = pack_problems([X for _, X, _ in items], [x for _, _, x in items])
        if cache is not None:
            cache[("packed", offset)] = packed
    # a record without a tracked pose starts from SQPnP at this candidate's K (before: SQPnP + its own LM)
    starts = [p if p is not None else solve_sqpnp(X, x, K) for p, X, x in items]
    poses = refine_packed_lm(packed, K, [p[0] if p is not None else None for p in starts],
                             [p[1] if p is not None else None for p in starts], iterations=CALIB_LM_ITERATIONS)
    # the objective's per-record sums over the packed arrays at once (records packed whole and with a pose); the
    # rest (a fallback pose, non-finite rows) record by record
    sums = {}
    fitted = [k for k, d in zip(packed.keep.tolist(), packed.dropped.tolist(), strict=True)
              if not d and poses[k] is not None]
    if fitted:
        e2 = packed_squared_errors(packed, K, poses)
        row = {k: i for i, k in enumerate(packed.keep.tolist())}
        sel = np.array([row[k] for k in fitted])
        s = trimmed_sums(e2[sel], packed.counts[sel])
        sums = {k: (float(v), int(c)) for k, v, c in zip(fitted, s.tolist(), packed.counts[sel].tolist(), strict=True)}
    for k, ((_, X, x), pose) in enumerate(zip(items, poses, strict=True)):
        hit = sums.get(k)
        if hit is None and pose is None and items[k][0] is not None:  # the batch failed from the tracked pose
            pose = solve_sqpnp(X, x, K)
            pose = refine_lm(X, x, K, *pose) if pose is not None else None
        yield
        if hit is not None:
            tot += hit[0]
            n += hit[1]
            continue
        if pose is None:
            continue
        e2 = squared_errors(X, x, *pose, K)
        e2 = np.minimum(e2, quantile80(e2) * 4.0 + 1e-9)  # trim outlier joints
        tot += float(e2.sum())
        n += len(e2)
    if cache is not None:
        cache["n"] = n
    return tot / n if n else float("inf")


def squared_errors(X, x, R, t, K) -> np.ndarray:
    """Squared re-projection errors (N,) px^2 of world points X (N, 3) m against pixels x (N, 2) under (R, t) and K:
    the values of ``((project_pinhole(X, R, t, K) - x) ** 2).sum(-1)`` (the same operations in the same order, NaN
    within 1 mm of the camera plane or behind it) without the stacked (N, 2) intermediates (the refits' objective
    evaluates it per record and candidate)."""
    pc = X @ R.T + t
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(z > 1e-3, z, np.nan)
        du = K[0, 0] * pc[:, 0] / z + K[0, 2] - x[:, 0]
        dv = K[1, 1] * pc[:, 1] / z + K[1, 2] - x[:, 1]
    return du * du + dv * dv


def _calib_pairs_cached(cache: dict | None, i: int, rec, offset: float, lidar: LidarBuffer):
    """:func:`calib_pairs` of record ``rec`` (the i-th of a refit) at ``offset``, through the refit's cache."""
    Xx = cache.get((i, offset)) if cache is not None else None
    if Xx is None:
        t, tids, x2, w2, _, match = rec
        wanted = cache.get(("wanted", i)) if cache is not None else None
        if wanted is None:
            wanted = matched_columns(tids, match)  # the record's own: the same at every candidate offset
            if cache is not None:
                cache[("wanted", i)] = wanted
        Xx = calib_pairs(lidar, t + offset, tids, x2, w2, match, wanted=wanted)
        if cache is not None:
            cache[(i, offset)] = Xx
    return Xx


def matched_columns(tids, match):
    """(cols (M,), LiDAR track ids (M,)) of a record's camera people with a match (2D track id -> LiDAR id in
    ``match``), or None when none has one."""
    want = [(c_i, match.get(tid)) for c_i, tid in enumerate(tids.tolist())]
    want = [(c_i, lid) for c_i, lid in want if lid is not None]
    if not want:
        return None
    cols, lids = np.array(want, np.int64).T
    return cols, lids


def calib_pairs(lidar, t_lidar, tids, x2, w2, match, wanted=None):
    """Pooled correspondences (X (N, 3), x (N, 2)) of a record's matched pairs at LiDAR time t_lidar,
    or () when there are fewer than PnP needs. ``wanted``: :func:`matched_columns` of (tids, match) when known."""
    ids, X3, w3 = lidar.at(t_lidar)  # PCM joints
    if len(ids) == 0:
        return ()
    if wanted is None:
        wanted = matched_columns(tids, match)
    if wanted is None:
        return ()
    cols, lids = wanted
    rows = np.searchsorted(ids, lids)
    found = rows < len(ids)
    found[found] = ids[rows[found]] == lids[found]
    if not found.any():
        return ()
    X, x = gather_pairs(X3, w3, x2, w2, rows[found], cols[found])
    return (X, x) if len(X) >= MIN_POINTS else ()


def calibrate_steps(recs, lidar, K, off, f0, est_f: bool, est_o: bool, coarse: bool, config: RefitConfig,
                    focal_grid: bool = True, walk: bool = False, joint=None, focal_prior=None,
                    offset_known: bool = False, offset_prior=None):
    """The refit's searches as a generator (a step per record LM): 1-D searches (grid, then Brent)
    minimising :func:`calib_cost_steps` pooled over ``recs``, alternating focal and offset (coarse: the
    whole ranges, twice; the offset grid on every :data:`COARSE_GRID_STRIDE`-th record; with a calibrated focal
    length (``focal_grid`` False) the offset first, so the order is offset, focal, offset). K (3, 3) and ``off`` (s) are the values when the refit started; f0 =
    sqrt(w^2 + h^2) px, the focal range's reference. ``focal_prior`` (log f, information): the focal
    length fused over earlier refits and its inverse variance (1 / log-units^2); the focal searches
    then minimise the objective plus that prior, and the information grows by this window's.
    ``offset_prior`` (offset s, information 1 / s^2): the same for the clock offset, in the local offset
    searches. Returns (offset s, focal px, est_f, (log f, information) or None, (offset s, information)
    or None). ``offset_known``: ``off`` comes from an earlier refit (a coarse re-search then keeps it
    unless a far offset is clearly better)."""
    cfg = config
    f = float(K[0, 0])
    big = 1e12  # Brent needs finite values: an uncovered offset is just very bad

    def memoised_cost(records):
        # the searches revisit points (the prior's focal length, the curvature's centre): each (offset,
        # focal) is evaluated once per refit and set of records, with its joint count (cache["n"])
        cache: dict = {}
        seen: dict = {}

        def cost(o, fv):
            hit = seen.get((o, fv))
            if hit is not None:
                cache["n"] = hit[1]
                return hit[0]
            c = yield from calib_cost_steps(records, o, fv, K, lidar, cache, joint=joint)
            seen[(o, fv)] = (c, cache.get("n", 0))
            return c

        return cost, cache

    cost, cache = memoised_cost(recs)

    def brent(fun, lo, hi, xatol):
        def fin(v):
            c = yield from fun(v)
            return c if np.isfinite(c) else big

        x, fx = yield from minimize_bounded_steps(fin, lo, hi, xatol=xatol)
        return (float(x), float(fx)) if fx < big else (None, float("inf"))

    def focal_cost(g, off, pen):
        c = yield from cost(off, math.exp(g))
        return c + pen[1] * (g - pen[0]) ** 2 if pen is not None and math.isfinite(c) else c

    def prior_penalty(prior, o, fv):
        # a prior (centre, information) as a quadratic penalty in this objective's units: chi^2 = n c / sigma^2
        # with sigma^2 ~ c at the prior's centre, evaluated at (offset o, focal fv) -> (centre, weight) or None
        if prior is None or prior[1] <= 0:
            return None
        c0 = yield from cost(o, fv)
        return (prior[0], c0 * prior[1] / cache["n"]) if math.isfinite(c0) and cache.get("n") else None

    def window_information(at, h):
        # this window's information about a parameter at its minimum: chi^2 curvature / 2 = n c'' / (2 c), from
        # the objective at the minimum and +-h around it (``at(k)``: the objective at minimum + k h)
        cc = yield from at(0)
        n = cache.get("n", 0)
        cp = yield from at(1)
        cm = yield from at(-1)
        curv = (cp + cm - 2.0 * cc) / (h * h)
        return n * curv / (2.0 * cc) if all(map(math.isfinite, (cc, cp, cm))) and cc > 0 and curv > 0 else 0.0

    # the coarse grid's records: every COARSE_GRID_STRIDE-th, spread over the window, with their own cache
    grid_cost = (memoised_cost(recs[::COARSE_GRID_STRIDE])[0] if len(recs) >= 3 * COARSE_GRID_STRIDE else cost)

    # a coarse refit of a calibrated focal length re-searches the offset first and the focal length then at the new
    # offset (searching it first at the offset about to be re-searched cost ~12 evaluations and was biased by that
    # offset: train wide18, +112 ms -> +4..+13 %)
    offset_first = coarse and est_f and est_o and not focal_grid
    info = None
    for it in range(2 if coarse else 1):
        if est_f and not (it == 0 and offset_first):
            # the focal length fused over earlier refits, as a penalty
            pen = (yield from prior_penalty(focal_prior, off, math.exp(focal_prior[0]))) \
                if focal_prior is not None else None
            if coarse and it == 0 and focal_grid:  # log-grid over the whole range, then Brent around the best
                lo, hi = math.log(f0 * cfg.focal_range[0]), math.log(f0 * cfg.focal_range[1])
                grid = np.linspace(lo, hi, 9)
                vals = []
                for g in grid:
                    vals.append((yield from focal_cost(g, off, pen)))
                k = int(np.argmin(vals))
                lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
            else:
                lo, hi = math.log(f) - 0.15, math.log(f) + 0.15
            g, val = yield from brent(lambda g, off=off, pen=pen: focal_cost(g, off, pen), lo, hi, 2e-3)
            # a local search whose minimum sits on a bound: the focal length is further off (an
            # acquisition from few frames can be 60 % off); walk on downhill, within focal_range
            flo, fhi = math.log(f0 * cfg.focal_range[0]), math.log(f0 * cfg.focal_range[1])
            for _walk in range(FOCAL_WALK_STEPS if g is not None and walk else 0):
                if g >= hi - 5e-3 and hi < fhi:
                    lo, hi = hi - 0.02, min(hi + 0.3, fhi)
                elif g <= lo + 5e-3 and lo > flo:
                    lo, hi = max(lo - 0.3, flo), lo + 0.02
                else:
                    break
                g2, val2 = yield from brent(lambda g, off=off, pen=pen: focal_cost(g, off, pen), lo, hi, 2e-3)
                if g2 is None or val2 >= val:
                    break
                g, val = g2, val2
            if g is not None:
                f = float(math.exp(g))
        if est_o:
            m = cfg.max_offset_s
            if coarse and it == 0:  # grid over +-max_offset_s, then Brent within one grid step
                o, val = yield from search_offset_steps(lambda o, f=f: grid_cost(o, f), -m, m, coarse_step=0.05,
                                                        fine_step=0.05)
                if not math.isfinite(o):
                    continue  # no offset in the range is covered by the LiDAR history: keep the offset
                lo, hi = o - 0.05, o + 0.05
                o_pen = None
            else:  # a local search: the offset fused over earlier refits as a penalty
                lo, hi = off - 0.04, off + 0.04
                o_pen = (yield from prior_penalty(offset_prior, offset_prior[0], f)) \
                    if offset_prior is not None else None

            def off_cost(o, f=f, pen=o_pen):
                c = yield from cost(o, f)
                return c + pen[1] * (o - pen[0]) ** 2 if pen is not None and math.isfinite(c) else c

            o, val = yield from brent(off_cost, max(lo, -m), min(hi, m), 2e-3)
            if coarse and it == 0 and offset_known and o is not None \
                    and abs(o - off) > OFFSET_JUMP_S:
                # a re-search of a calibrated offset found a far minimum: gait is periodic, and with few
                # people the objective has aliases within a percent of each other (even the true offset's
                # cost is no lower), so a far jump must clearly beat the best offset near the current one
                o2, val2 = yield from brent(lambda o, f=f: cost(o, f), max(off - 0.04, -m), min(off + 0.04, m), 2e-3)
                if o2 is not None and not val < OFFSET_JUMP_RATIO * val2:
                    o, val = o2, val2
            if o is not None:
                off = o
    per_unit = 1.0
    if est_f and focal_prior is not None:
        # this window's information about log f (chi^2 curvature / 2 = n c'' / (2 c)), added to the prior's
        g, h = math.log(f), 0.05
        gain = yield from window_information(lambda k: cost(off, f if k == 0 else math.exp(g + k * h)), h)
        # the joints the objective counted per (record, person) unit: the information's over-count
        units = sum(len(r.match) for i, r in enumerate(recs) if cache.get((i, off)))
        per_unit = max(1.0, cache.get("n", 0) / units) if units else 1.0
        # a refit that moved the focal length by more than the prior's 2 sigma (or, without a prior, by more
        # than focal_prior_settle) is still converging from a poor start -- its per-record poses began at the
        # old focal length: no information is kept, the next refit searches freely
        i0 = focal_prior[1]
        reach = max(FOCAL_PRIOR_SETTLE, 2.0 / math.sqrt(i0)) if i0 > 0 else FOCAL_PRIOR_SETTLE
        info = (g, i0 + gain if abs(g - focal_prior[0]) < reach else 0.0)
    o_info = None
    if est_o and offset_prior is not None:
        h = OFFSET_PRIOR_STEP_S
        gain = yield from window_information(lambda k: cost(off + k * h, f), h)
        i0 = offset_prior[1]
        reach = max(0.02, 2.0 / math.sqrt(i0)) if i0 > 0 else 1e9
        if (i0 > 0 and abs(off - offset_prior[0]) >= reach) or (est_f and (info is None or info[1] <= 0)):
            o_info = (off, 0.0)  # a jump (an alias fixed), or a focal length still converging: start over
        else:
            o_info = (off, i0 + gain)  # the penalised minimum is the fused estimate
    return RefitResult(float(off), float(f), bool(est_f), info, o_info, per_unit)
