"""The streaming matcher of one camera: the searching -> tracking -> lost state machine.

:class:`CameraMatcher` takes every LiDAR persons frame (:meth:`CameraMatcher.add_lidar`) and every camera
keypoints frame of ONE camera (:meth:`CameraMatcher.process`) and says, per camera frame, which 2D person
is which LiDAR track and where the camera is (world -> camera). It owns one of each part:

* the LiDAR buffer (joints interpolated to camera time + clock offset) and the 2D tracker;
* :class:`~freecap_core.matching.optmatch.ProposalSearch` (OptMatch and the pose fits);
* :class:`~freecap_core.matching.clock_offset_focal.Calibration` (clock offset, focal length, their refits);
* :class:`~freecap_core.matching.tracking.PairBook` and :class:`~freecap_core.matching.tracking.PoseTracker`
  (committed pairs; pose filter, static pool, per-frame refinement);
* :class:`~freecap_core.matching.guards.FewPeopleGuard` and
  :class:`~freecap_core.matching.acquisition.Acquisition` (the searching state's evidence).

States: **searching** (no pose: :meth:`Acquisition.search` until a match is committed; the commit
refits offset / focal length over the window and starts the filter), **tracking** (predict, refine; a
degraded fit triggers a full search, the guard watches for wrong locks; scheduled refits), **lost**
(nobody fits for ``tracking.lost_after_s``: the pose is dropped, the search restarts with a re-lock
on the pose and motion held before the loss).

A call is :meth:`CameraMatcher.estimate` (the frame's estimate) and :meth:`CameraMatcher.finish` (its deferred work:
the running refit's slice, and taking its answer when it ends); :meth:`CameraMatcher.process` does both. A live caller
publishes the estimate before it finishes (LiDAR frames may come between: the deferred work keeps the history its
frame saw); the work, and every estimate, is the same either way.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..bodypose import NUM_PCM, camera_pcm_keypoints, lidar_pcm_joints
from ..frames import CameraEstimate, CameraKeypoints, LidarPersons
from ..timesync import LidarBuffer
from ..tracking2d import Tracker2D
from .ablations import per_frame
from .acquisition import (
    ACQUIRE_FOCAL_STEPS,
    CARRY_FIT_STEPS,
    INIT_POSE_STEPS,
    Acquisition,
    commit_steps,
    similarity_steps,
)
from .ambiguity import FOCAL_REL_SIGMA, AmbiguityCheck, pose_widely_uncertain
from .clock_offset_focal import Calibration, Refit
from .clock_range import ClockRangeCheck
from .config import MatchingConfig
from .continuity import TrackContinuity
from .costs import MIN_JOINTS, person_sizes
from .focal_doubt import focal_robust_keep, focal_robust_units, focal_span
from .guards import FewPeopleGuard, explains_few, sliced_search_budget
from .optmatch import ProposalSearch, advance_units
from .static_camera import pool_survives
from .tracking import TRACK_MIN_JOINTS, PairBook, PoseTracker, SearchJob
from .types import FrameContext, HeldPose, LidarPeople, Pose, WindowRecord

log = logging.getLogger(__name__)

MARGIN_GATES_FULL = 0.5  # a match whose margin to the second-best assignment is under this x gate loses confidence
CARRY_MAX_FITS = 6  # a pose found on an earlier frame is carried over at most this many frames to the current one
AMBIGUOUS_CONFIDENCE = 0.5  # match confidences of an ambiguous frame are scaled by this (a mirror swaps them)
# the counted work (SQPnP-solve units) of taking a degraded search's answer: its robust pose from all its pairs (as
# M_init's) and the LM fit that carries it to the current frame; the refinement that follows is the tracked frame's own
DEGRADED_TAKE_STEPS = INIT_POSE_STEPS + CARRY_FIT_STEPS
LIDAR_HORIZON_S = 4.0  # LiDAR history kept (s): the refits' window (90 frames at 30 fps) plus the offset range


@dataclass(frozen=True)
class MatcherState:
    """A small summary of one camera's matcher for /status.

    status: the last frame's status; clock_offset_s; focal_px (fx as estimated, or as reported by the
    camera); reproj_err_px of the last frame; matched: number of matched people in the last frame; frames:
    camera frames processed; searches: full proposal searches run; acquisitions: times a pose was
    (re-)acquired; refits: clock/focal refits started; refit_running: one is in progress (time-sliced);
    refit_steps: refit steps done in all (one step = one window frame's LM pose at one candidate value);
    refit_steps_last: steps done during the last :meth:`CameraMatcher.process` call; search_units_last: the counted
    search work of the last call, in units of one SQPnP proposal solve (the acquisition's, the first focal search's,
    the guard's and the degraded search's sliced OptMatch steps, a searched frame's body pose and M_init, a commit and
    its carried pose's fits, the taking of a degraded search's answer, the ambiguity check's rival search, the
    focal-doubt test of the reported matches (:func:`~.focal_doubt.focal_robust_units`: two LM fits, three
    assignments, after every search of the call); bounded by ``search.steps_per_frame`` plus one step and the
    focal-doubt test, or the work of a searched frame's start); focal_withheld: matches left out of the reports
    because they did not hold over the unpinned focal length's interval (``focal_doubt.py``), in all.
    """

    camera_id: str
    status: str
    clock_offset_s: float
    focal_px: float
    reproj_err_px: float
    matched: int
    frames: int
    searches: int
    acquisitions: int
    focal_estimated: bool
    refits: int = 0
    refit_running: bool = False
    refit_steps: int = 0
    refit_steps_last: int = 0
    search_units_last: int = 0
    focal_withheld: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class _DeferredRefit:
    """A tracked frame's deferred work (:meth:`CameraMatcher.finish`): the running refit's slice after the frame
    ``ctx`` (a FrameContext) fitted as ``res``; ``steps_left`` of the slice (None before it starts); ``lidar``: the
    LiDAR history as the frame saw it, kept once LiDAR frames came after it (None: none came)."""

    ctx: object
    res: object
    steps_left: float | None = None
    lidar: object = None


class CameraMatcher:
    """Streaming PCM for one camera (module docstring). Never raises from :meth:`process`; deterministic (the
    same stream gives bit-identical estimates whatever the machine's load: work is sliced by counted steps)."""

    def __init__(self, camera_id: str, config: MatchingConfig | None = None):
        self.camera_id = str(camera_id)
        self.config = config or MatchingConfig()
        # the buffer keeps the 15 PCM joints (reduced once per LiDAR frame, then interpolated)
        self._lidar = LidarBuffer(horizon_s=LIDAR_HORIZON_S, max_extrapolation_s=self.config.refit.max_offset_s + 0.2,
                                  reduce=lidar_pcm_joints)
        self._start()

    def _start(self) -> None:
        cfg = self.config
        self._tracker2d = Tracker2D(cfg.tracker)
        self._continuity = TrackContinuity()
        self.proposals = ProposalSearch(cfg)
        self.calibration = Calibration(cfg, self._lidar, self.camera_id)
        self.clock_range = ClockRangeCheck(cfg.refit.max_offset_s)
        self.pairs = PairBook()
        self.tracker = PoseTracker(cfg, self.calibration, self.pairs, self.proposals)
        self.guard = FewPeopleGuard(cfg, self.tracker)
        self.acquisition = Acquisition(cfg, self.tracker)
        self.ambiguity = AmbiguityCheck(cfg.gate, cfg.inlier_frac)
        self._rng = np.random.default_rng(cfg.seed)
        self._window: deque[WindowRecord] = deque(maxlen=max(cfg.search.window, cfg.refit.window))
        self._status = "searching"
        self._last_err = float("nan")
        self._last_fx = float("nan")
        self._last_matched = 0
        self._frames = 0
        self._acquisitions = 0
        self._last_t: float | None = None
        self._search_units = 0  # counted search work of this call (MatcherState.search_units_last)
        self._explains_few = False  # this call's tracked pose explains at most half its usable detections
        self.focal_withheld = 0  # matches not reported: they did not hold over the unpinned focal interval
        self._focal_search = None  # a sliced first focal search: (its step generator, the searched frame's time)
        # a search's answer whose commit waits for the next call (its counted work): (pose, the time it was found
        # at, relock, focal_done)
        self._held = None
        # a sliced degraded search (PoseTracker.degraded_search_steps) in progress: a tracking.SearchJob
        self._degraded = None
        # the last estimated frame's deferred work (finish), None when there is none
        self._deferred: _DeferredRefit | None = None

    # ------------------------------------------------------------------ public API
    def add_lidar(self, frame: LidarPersons) -> None:
        """Feed one LiDAR persons frame (LiDAR clock). Frames must come in time order. The last frame's deferred work
        (:meth:`finish`), if any is left, keeps the LiDAR history its frame saw (a snapshot, taken once: O(frames), the
        frames are shared), so it gives the same answer whenever it runs."""
        job = self._deferred
        if job is not None and job.lidar is None:
            job.lidar = self._lidar.snapshot()
        try:
            self._lidar.push(frame.t, frame.track_ids, frame.joints, frame.confidence)
        except Exception as exc:  # never let a bad frame break the matcher
            log.warning("camera %s: LiDAR frame %s ignored (%s)", self.camera_id, getattr(frame, "seq", "?"), exc)

    @property
    def state(self) -> MatcherState:
        calib = self.calibration
        return MatcherState(
            camera_id=self.camera_id, status=self._status, clock_offset_s=float(calib.offset),
            focal_px=float(calib.f_est) if calib.f_est is not None else float(self._last_fx),
            reproj_err_px=float(self._last_err), matched=int(self._last_matched), frames=self._frames,
            searches=self.proposals.searches, acquisitions=self._acquisitions, focal_estimated=calib.f_calibrated,
            refits=calib.refits, refit_running=calib.running is not None, refit_steps=calib.steps,
            refit_steps_last=calib.steps_last, search_units_last=self._search_units,
            focal_withheld=self.focal_withheld,
        )

    @property
    def clock_offset_s(self) -> float:
        return float(self.calibration.offset)

    @property
    def lidar_buffer(self) -> LidarBuffer:
        """The LiDAR history (PCM joints, LiDAR clock) the matcher interpolates from."""
        return self._lidar

    @property
    def window(self) -> list[WindowRecord]:
        """The camera frames kept (oldest first), with what was matched in each."""
        return list(self._window)

    @property
    def is_static(self) -> bool:
        """Whether the static pool holds the camera static (its pose is pooled over the window)."""
        return self.tracker.pool.static

    @property
    def static_pose(self):
        """The pooled pose (R, t) while the camera counts as static, else None."""
        return self.tracker.pool_pose

    def intrinsics_for(self, frame: CameraKeypoints) -> np.ndarray:
        """K (3, 3) the matcher uses for ``frame`` (the camera's, or with the estimated focal length)."""
        return self.calibration.intrinsics(frame)

    def lidar_people_at(self, t_cam: float, offset: float | None = None) -> LidarPeople:
        """LiDAR people (PCM joints) at camera time ``t_cam`` + the clock offset (or ``offset`` s)."""
        ids, X3, w3 = self._lidar.at(t_cam + (self.calibration.offset if offset is None else offset))
        if X3.shape[1] != NUM_PCM:  # the empty answer of a buffer with nothing in it
            X3, w3 = np.zeros((0, NUM_PCM, 3)), np.zeros((0, NUM_PCM))
        return LidarPeople(ids, X3, w3)

    def opt_match(self, X3, w3, x2, w2, size, K, **kw):
        """One frame's OptMatch with this matcher's settings (:meth:`ProposalSearch.opt_match`)."""
        return self.proposals.opt_match(X3, w3, x2, w2, size, K, **kw)

    def start_refit(self, frame: CameraKeypoints, K, coarse: bool = False) -> Refit | None:
        """Begin a clock/focal refit over the current window (not scheduled, not applied): its ``steps``
        generator returns the :class:`~freecap_core.matching.types.RefitResult`."""
        return self.calibration.start(frame, K, coarse, self._window, self.tracker.pool, self.tracker.pool_pose)

    def reset(self) -> None:
        """Forget everything but the LiDAR buffer (e.g. the camera was restarted)."""
        self._start()

    def process(self, frame: CameraKeypoints) -> CameraEstimate:
        """Match one camera frame and estimate the camera pose, then do the frame's deferred work: ``estimate(frame)``
        followed by :meth:`finish`. Never raises.

        Returns a :class:`~freecap_core.frames.CameraEstimate`: matches (LiDAR track id, detection
        index), their confidence and 2D track ids, the pose (None unless status is "ok" or
        "tracking"), K as estimated, the clock offset, the median re-projection error (px) and
        the inlier count. Bad input (no LiDAR yet, empty frame, NaN keypoints, too few points)
        gives status "no_solution" / "searching" / "lost" and no pose.
        """
        est = self.estimate(frame)
        self.finish()
        return est

    @property
    def pending(self) -> bool:
        """Whether the last estimated frame's deferred work (:meth:`finish`) is still to do."""
        return self._deferred is not None

    def finish(self, max_steps: int | None = None) -> bool:
        """The deferred work of the last frame :meth:`estimate` returned: the clock / focal refit's slice on a tracked
        frame (:meth:`Calibration.scheduled_slice` steps: ``refit_steps_per_frame`` scaled by the camera's frame
        interval) and, when the refit ends, taking its answer (the filter restarted on that frame's fit under the new
        calibration: the next frame is matched with it). At most ``max_steps`` refit steps now (>= 1; None: all of
        it) -> whether it is done (nothing pending: True). Never raises.

        The estimate does not wait for it: a live caller publishes the estimate first and calls this after, in pieces
        if it likes, while LiDAR frames come (it keeps the LiDAR history its frame saw: :meth:`add_lidar`);
        :meth:`estimate` finishes it first when it was not. So every estimate is the same whoever calls it, when and in
        how many pieces: counted work, never the clock."""
        job = self._deferred
        if job is None:
            return True
        try:
            done = self._refit_slice(job, max_steps)
        except Exception as exc:  # the contract: never an exception escaping
            log.exception("camera %s: deferred work failed: %s", self.camera_id, exc)
            done = True
        if done:
            self._deferred = None
        return done

    def estimate(self, frame: CameraKeypoints) -> CameraEstimate:
        """The estimate of one camera frame (:meth:`process`), its deferred work (:meth:`finish`) left pending. The
        previous frame's deferred work is done first if it still is. Never raises."""
        self.finish()
        self._frames += 1
        self._search_units = 0
        self._explains_few = False
        self.calibration.begin_frame(getattr(frame, "t", None))
        try:
            return self._process(frame)
        except Exception as exc:  # the contract: a clear "no solution", never an exception escaping
            log.exception("camera %s: frame %s failed: %s", self.camera_id, getattr(frame, "seq", "?"), exc)
            self._status = "no_solution"
            return self._estimate(frame, self.calibration.intrinsics(frame), status="no_solution")

    # ------------------------------------------------------------------ one frame
    def _process(self, frame: CameraKeypoints) -> CameraEstimate:
        cfg = self.config
        if self._last_t is not None and frame.t < self._last_t - 1.0:
            self.reset()  # camera clock jumped back (restart / loop): start over
        self._last_t = frame.t
        K = self.calibration.intrinsics(frame)
        kp, sc = frame.keypoints, frame.scores
        if frame.track_ids is not None and cfg.use_frame_track_ids:
            tids = np.asarray(frame.track_ids, np.int64)
        else:
            tids = self._tracker2d.update(kp, sc, frame.t)
        x2, w2 = camera_pcm_keypoints(kp, sc)
        w2 = np.where((tids >= 0)[:, None], w2, 0.0)
        size = person_sizes(x2, w2)
        if cfg.tracking.split_jumps:  # a track carried onto another body continues under a new id (continuity.py)
            tids = self._continuity.check(frame.t, tids, x2, w2, size)
            self.pairs.retire(self._continuity.retired)  # their committed pairs were about the bodies they left
        if len(self._lidar) == 0:
            return self._estimate(frame, K, status="no_solution")
        self.clock_range.observe(frame.t, self._lidar.t_range[1])
        rec = WindowRecord(frame.t, tids, x2, w2, size)
        ctx = FrameContext(frame, K, rec, self.lidar_people_at(frame.t))
        self._window.append(rec)
        if cfg.method == "P&T&K":
            if self.tracker.filter.ready:
                return self._track(ctx)
            if self._focal_search is not None:
                return self._advance_focal_search(ctx)
            if self._held is not None:  # found on an earlier call whose counted work left no room for the commit
                pose, t0, relock, focal_done = self._held
                self._held = None
                return self._commit_or_hold(ctx, pose, t0, 0, relock=relock, focal_done=focal_done)
            acquired = self.acquisition.search(ctx, self._window)
            self._search_units += self.acquisition.spent
            if acquired is None:
                return self._estimate(frame, K, status="searching")
            return self._commit_or_hold(ctx, acquired.pose, acquired.t, self.acquisition.spent, relock=acquired.relock)
        a = per_frame(cfg.method, ctx, self.proposals, self._window, self._rng)
        return self._estimate(frame, K, status=a.status, rows=a.rows, cols=a.cols, lids=ctx.lids, tids=tids,
                              costs=a.costs, pose=a.pose, err=a.err, inliers=a.inliers)

    def _advance_focal_search(self, ctx: FrameContext) -> CameraEstimate:
        """One step of the sliced first focal search of a camera without K (on the frame that started it) ->
        "searching", or, once the search has its answer, the commit on this frame ``ctx`` (on the next call when the
        commit's counted work would pass this call's budget: :meth:`_commit_or_hold`)."""
        gen, t0 = self._focal_search
        done, value, spent = advance_units(gen, self.config.search.steps_per_frame)
        self._search_units += spent
        if not done:
            return self._estimate(ctx.frame, ctx.K, status="searching")
        self._focal_search = None
        K, pose = self.acquisition.take_focal(ctx, *value)
        ctx = FrameContext(ctx.frame, K, ctx.rec, ctx.lidar)
        return self._commit_or_hold(ctx, pose, t0, spent, focal_done=True)

    def _commit_or_hold(self, ctx: FrameContext, pose, t0: float | None, spent: int, *, relock: bool = False,
                        focal_done: bool = False) -> CameraEstimate:
        """A search's answer ``pose`` (found on the frame at ``t0`` s, camera clock; None: this frame) -> the commit
        on this frame, the pose carried here first (:meth:`_carry_pose`), when the call's counted work (``spent``
        units done, the carry's fits and the commit's) stays within ``search.steps_per_frame``; else "searching",
        the answer held for the next call (counted work, never the clock: the same calls commit on any machine)."""
        budget = self.config.search.steps_per_frame
        fits = self._carry_count(t0) if t0 is not None else 0
        work = fits * CARRY_FIT_STEPS + commit_steps(len(ctx.lids), len(ctx.rec.tids))
        if budget > 0 and spent > 0 and spent + work > budget:
            self._held = (pose, ctx.frame.t if t0 is None else t0, relock, focal_done)
            return self._estimate(ctx.frame, ctx.K, status="searching")
        if t0 is not None:
            pose = self._carry_pose(ctx, ctx.K, pose, t0)
        self._search_units += work
        return self._commit(ctx, pose, relock=relock, focal_done=focal_done)

    def _carry_frames(self, t0: float) -> list[WindowRecord]:
        """The window's frames after ``t0`` (s, camera clock) a carried pose is fitted on: at most
        :data:`CARRY_MAX_FITS`, evenly spread, the last (this frame's) included (bounded work)."""
        recs = [r for r in self._window if r.t > t0]
        if len(recs) > CARRY_MAX_FITS:
            recs = [recs[int(i)] for i in np.linspace(0, len(recs) - 1, CARRY_MAX_FITS).round()]
        return recs

    def _carry_count(self, t0: float) -> int:
        """The LM fits :meth:`_carry_pose` does for a pose found at ``t0``."""
        return len(self._carry_frames(t0))

    def _carry_pose(self, ctx: FrameContext, K, pose, t0: float):
        """A pose found on the frame at ``t0`` (s, camera clock; a sliced search) carried over the window's frames
        seen since (a moving camera moved; at most :data:`CARRY_MAX_FITS` of them, evenly spread), one LM fit on the
        people it matches in each, up to ``ctx``'s frame."""
        for r in self._carry_frames(t0):
            p = self.tracker.carry_fit(FrameContext(ctx.frame, K, r, self.lidar_people_at(r.t)), pose,
                                       self.config.search_gate)
            if p is None:
                break
            pose = p
        return pose

    def _commit(self, ctx: FrameContext, pose, relock: bool = False, focal_done: bool = False) -> CameraEstimate:
        """searching -> tracking: calibrate offset / focal over the window, start the pose filter, emit this
        frame. ``relock``: the pose held before a loss explained the frame -- a static camera keeps the pool of
        its poses from before the loss (unless the calibration below moves the offset or focal length)."""
        cfg = self.config
        calib, tracker, acq, pairs = self.calibration, self.tracker, self.acquisition, self.pairs
        frame, rec = ctx.frame, ctx.rec
        uncalibrated_focal = not relock and calib.estimate_focal(frame) and not calib.f_calibrated
        if uncalibrated_focal and not focal_done:
            if cfg.search.steps_per_frame > 0:
                # sliced (search.steps_per_frame): OptMatch's steps on this frame's people, the commit follows when
                # it is done
                self._focal_search = (acq.acquire_focal_steps(ctx, pose), frame.t)
                return self._estimate(frame, ctx.K, status="searching")
            K, pose = acq.acquire_focal(ctx, pose)
            ctx = FrameContext(frame, K, rec, ctx.lidar)
        off0, f0 = calib.offset, float(ctx.K[0, 0])
        if uncalibrated_focal and acq.retry_under_guessed_focal(ctx, pose):
            return self._estimate(frame, ctx.K, status="searching")
        self._acquisitions += 1
        lids = ctx.lids
        rows, cols, _, _ = tracker.assign(ctx, pose, cfg.search_gate)
        for a, b in zip(rows, cols):
            pairs.pairs[int(rec.tids[b])] = int(lids[a])
            pairs.hits[(int(lids[a]), int(rec.tids[b]))] = max(3.0, pairs.hits.get((int(lids[a]), int(rec.tids[b])), 0))
        rec.pose = pose
        rec.match = {int(rec.tids[b]): int(lids[a]) for a, b in zip(rows, cols)}
        # the window's per-frame matches from the evidence, for the refits
        for r in self._window:
            if r is rec or not r.has_evidence:
                continue
            opt = r.opt or {}
            r.match = {t: lid for t, lid in opt.items() if pairs.pairs.get(t) == lid}
        calib.running = None
        if calib.early_steps():
            # sliced like the tracked refits (no stall): tracking starts on the current offset / focal length and
            # takes the refit's answer when it finishes (slot 0: an early refit)
            calib.running = calib.start(frame, ctx.K, True, self._window, tracker.pool, tracker.pool_pose)
        elif calib.calibrate(frame, ctx.K, True, self._window, tracker.pool, tracker.pool_pose):
            # run to completion: tracking starts from its answer
            ctx = FrameContext(frame, calib.intrinsics(frame), rec, self.lidar_people_at(frame.t))
        acq.clear_evidence()
        tracker.start()
        calib.restart_schedule()
        keep_pool = relock and pool_survives(off0, calib.offset, f0, float(ctx.K[0, 0]), calib.offset_fused)
        if not keep_pool:
            tracker.pool.clear()
        res = tracker.refine(ctx, pose, cfg.gate, init_filter=True, keep_pool=keep_pool)
        if res is None:
            tracker.filter.reset()
            return self._estimate(frame, ctx.K, status="searching")
        tracker.last_good_t = frame.t
        self.ambiguity.reset(keep_flips=relock)  # a re-lock resumes the held pose: its flip evidence still holds
        self._update_ambiguity(ctx, res)
        res = self._take_flip(ctx, res)
        res = self._focal_robust(ctx, res)
        return self._estimate(frame, ctx.K, status="ok", rows=res.rows, cols=res.cols, lids=ctx.lids, tids=rec.tids,
                              costs=res.costs, pose=res.pose, err=res.err, inliers=res.inliers,
                              margins=res.margins)

    def _track(self, ctx: FrameContext) -> CameraEstimate:
        """One tracked frame: refine from the prediction, search when degraded, guard, refits; or lose."""
        cfg = self.config
        tracker, calib = self.tracker, self.calibration
        frame, rec, lids = ctx.frame, ctx.rec, ctx.lids
        tracker.prediction = tracker.filter.predict(frame.t)
        pred = tracker.filter.pose(tracker.prediction[0])
        usable = (rec.w2 > 0).sum(1) >= MIN_JOINTS
        res = None
        if len(lids) and usable.any():
            res = tracker.refine(ctx, pred, cfg.gate)
        tracker.prediction = None  # valid for the first refinement of this frame only
        n_usable = int(usable.sum())
        good = res is not None and (2 * len(res.rows) >= n_usable
                                    or len(res.rows) >= max(1, int(0.5 * tracker.expected(ctx, pred))))
        if res is not None and good:
            tracker.bad_frames = 0
        elif usable.any() and len(lids):
            tracker.bad_frames += 1
        searched = self._degraded is not None  # a sliced degraded search runs: the guard waits for it
        if searched:
            res = self._advance_degraded(ctx, res)
        elif tracker.bad_frames >= cfg.tracking.degrade_frames and len(lids) and usable.any():
            tracker.bad_frames = 0
            searched = True
            res = self._start_degraded(ctx, pred, usable, res)
        if not searched and cfg.guards.interval_s > 0 and usable.any():
            res = self.guard.check(ctx, res, n_usable, pred, usable)
            self._search_units += self.guard.spent
        if res is None:
            if usable.any() and len(lids):
                tracker.pool.note_miss(frame.t)  # people in view and nobody fits: evidence that a static camera moved
            if tracker.last_good_t is None or frame.t - tracker.last_good_t > cfg.tracking.lost_after_s:
                self._lose()
                return self._estimate(frame, ctx.K, status="lost")
            # coasting on the prediction (a static camera: on its pooled pose): people briefly out of view
            if tracker.pool.static and tracker.pool_pose is not None:
                pred = tracker.pool_pose
            return self._estimate(frame, ctx.K, status="tracking", pose=pred)
        tracker.last_good_t = frame.t
        tracker.tracked_frames += 1
        if tracker.filter.x is not None:
            tracker.state_hist.append((frame.t, tracker.filter.x[:6].copy()))
        self.pairs.count(lids[res.rows].tolist(), rec.tids[res.cols].tolist(), res.costs.tolist())
        calib.schedule(frame, ctx.K, tracker.tracked_frames, self._window, tracker.pool, tracker.pool_pose)
        self._update_ambiguity(ctx, res)
        res = self._take_flip(ctx, res)
        if calib.running is not None:
            self._deferred = _DeferredRefit(ctx, res)  # the refit's slice, after the estimate (finish)
        # the guard's rule (guards.explains_few): the pose in hand explains at most half the people in view -> not `ok`
        self._explains_few = explains_few(len(res.rows), n_usable)
        res = self._focal_robust(ctx, res)
        return self._estimate(frame, ctx.K, status="ok", rows=res.rows, cols=res.cols, lids=ctx.lids, tids=rec.tids,
                              costs=res.costs, pose=res.pose, err=res.err, inliers=res.inliers,
                              margins=res.margins)

    def _refit_slice(self, job: _DeferredRefit, max_steps: int | None) -> bool:
        """Up to ``max_steps`` (None: all) of the running refit's slice after the tracked frame ``job.ctx`` was
        estimated (:meth:`finish`) -> whether the slice is done. When the refit ends, its answer is taken (:meth:`_take_refit`). The next frame is
        matched under it."""
        calib, tracker = self.calibration, self.tracker
        left = job.steps_left
        if calib.running is None or not tracker.filter.ready:
            return True
        if left is None:
            left = calib.scheduled_slice() or math.inf  # None / 0: to completion (blocking refits)
        n = left if max_steps is None else min(left, max(1, int(max_steps)))
        steps0 = calib.steps
        out = calib.advance(0 if n == math.inf else int(n))
        if calib.running is not None:  # the refit goes on: the slice is done once its steps are
            job.steps_left = left - (calib.steps - steps0)
            return job.steps_left <= 0
        if out is None:
            return True
        if job.lidar is None:
            self._take_refit(job.ctx, job.res, out)
            return True
        live = self._lidar  # LiDAR frames came after the estimate: its answer is taken on the history the frame saw
        self._lidar = calib.lidar = job.lidar
        try:
            self._take_refit(job.ctx, job.res, out)
        finally:
            self._lidar = calib.lidar = live
        return True

    def _take_refit(self, ctx: FrameContext, res, out) -> None:
        """The ended refit's answer ``out`` after the tracked frame ``ctx`` (fitted as ``res``): taken unless its focal
        length explains fewer of this frame's people (:meth:`_explains_as_well`); the filter restarts on this frame's
        fit when the new calibration made its poses stale."""
        cfg, calib, tracker = self.config, self.calibration, self.tracker
        frame, rec = ctx.frame, ctx.rec
        off0, f0 = calib.offset, float(ctx.K[0, 0])
        before = calib.estimates()
        if not calib.apply(out, ctx.K, tracker.pool):
            return
        new_ctx = FrameContext(frame, calib.intrinsics(frame), rec, self.lidar_people_at(frame.t))
        if abs(float(new_ctx.K[0, 0]) - f0) > 1e-6 and not self._explains_as_well(ctx, new_ctx, res):
            # the refit's focal length (and offset) explain fewer of the people in view than the ones in use: not
            # taken (a wrong focal length fitted the window's pooled pairs -- a per-frame pose absorbs much of a focal
            # error -- and then lost half the people of a crowd)
            calib.restore(before)
            calib.rejected += 1
            log.info("camera %s: refit focal %.0f px not taken (explains fewer people than %.0f px)",
                     self.camera_id, float(new_ctx.K[0, 0]), f0)
            return
        keep = pool_survives(off0, calib.offset, f0, float(new_ctx.K[0, 0]), calib.offset_fused)
        if not keep or abs(float(new_ctx.K[0, 0]) - f0) > 1e-6:
            # the filter restarts on this frame's fit only when the refit made its poses stale (a new focal length, an
            # offset move the static pool does not survive); a small offset move keeps them (a restart on a frame of
            # one merged body re-seated the pose on that body: real cam03, 32 deg)
            tracker.refine(new_ctx, res.pose, cfg.gate, init_filter=True, keep_pool=keep)

    def _units_left(self) -> int | None:
        """Units of counted work a sliced search (the degraded search, the rival search) may do in this call (None:
        unsliced): :func:`~freecap_core.matching.guards.sliced_search_budget` less what the call already did."""
        if self.config.search.steps_per_frame <= 0:
            return None
        return max(0, sliced_search_budget(self.config.search.steps_per_frame) - self._search_units)

    def _start_degraded(self, ctx: FrameContext, pred, usable, res):
        """The tracked fit degraded for ``tracking.degrade_frames`` frames: a full proposal search on this frame
        (:meth:`PoseTracker.degraded_search_steps`), unsliced when ``search.steps_per_frame`` is 0, else a step job
        over this and the next calls (:meth:`_advance_degraded`; its body-pose cost counted in this call) -> ``res``
        or the searched fit."""
        if self._units_left() is None:
            return self.tracker.degraded_search(ctx, pred, usable, res)
        job = SearchJob(self.tracker.degraded_search_steps(ctx, pred, usable), ctx, self.tracker.tracked_frames)
        self._search_units += similarity_steps(len(ctx.lids), len(ctx.rec.tids))
        self._degraded = job
        return self._advance_degraded(ctx, res)

    def _advance_degraded(self, ctx: FrameContext, res):
        """The sliced degraded search's next steps in this call (:meth:`_units_left`; the tracked fit ``res``
        stands, or the pose coasts, on the frames in between); once done, its answer is taken on this frame
        (:meth:`PoseTracker.take_degraded`: found on an earlier frame, it is carried here) when the call's counted
        work leaves room for :data:`DEGRADED_TAKE_STEPS` in ``search.steps_per_frame`` (the whole budget, as for a
        commit: the refinement that follows is the tracked frame's own work), else on the next call -> ``res`` or the
        searched fit."""
        job = self._degraded
        if job.stale(self.tracker):  # the tracking it was searched for has been restarted
            self._degraded = None
            return res
        units = self._units_left()
        if not job.done:
            n = job.advance(units) if units > 0 else 0
            self._search_units += n
            budget = self.config.search.steps_per_frame
            if not job.done or (n > 0 and self._search_units + DEGRADED_TAKE_STEPS > budget):
                return res  # still searching, or its answer taken on the next call (as a commit is held)
        self._degraded = None
        self.tracker.bad_frames = 0  # the next search after as many bad frames as an unsliced one
        self._search_units += DEGRADED_TAKE_STEPS
        return self.tracker.take_degraded(ctx, job, res)

    def _update_ambiguity(self, ctx: FrameContext, res) -> None:
        """The ambiguity check on a tracked frame (:meth:`AmbiguityCheck.update`), its rival search given what this
        call's counted work leaves of ``search.steps_per_frame`` after the tracked frame's own work
        (:data:`~freecap_core.matching.guards.TRACKED_FRAME_STEPS`, at most half the budget; 0 = unsliced: the search
        ends in its check's call)."""
        self.ambiguity.update(ctx, res.pose, len(res.rows), self._units_left(),
                              interval_s=self.calibration.frame_interval())
        self._search_units += self.ambiguity.spent

    def _explains_as_well(self, ctx: FrameContext, new_ctx: FrameContext, res) -> bool:
        """Does the calibration of ``new_ctx`` (a refit's focal length and clock offset: its K and LiDAR people)
        explain as many of this frame's people as that of ``ctx`` under which ``res`` was fitted? Both are scored the
        same way: the frame's matched pairs refitted by LM under each calibration, every LiDAR person assigned under
        the tracking gate, the people matched counted. A gross failure test only: the refit's own objective over
        its window decides between calibrations that explain the same people (a cost comparison on one frame
        would override it on noise: small focal moves were then rejected half the time). Reads the tracker's
        state, changes none of it."""
        tracker, gate, rec = self.tracker, self.config.gate, ctx.rec
        saved_cost = tracker.last_gate_cost

        def matched(c: FrameContext, rows, cols, init) -> int:
            if len(rows) == 0:
                return 0
            pose = self.proposals.fit_pairs(c.X3, c.w3, rec.x2, rec.w2, rec.size, rows, cols, c.K, init)
            return 0 if pose is None else len(tracker.assign(c, pose, gate).rows)

        try:
            old = matched(ctx, res.rows, res.cols, res.pose)
            # the same pairs among the LiDAR people at the new offset (people may come or go between the two instants)
            lids_new = new_ctx.lids.tolist()
            pairs = [(lids_new.index(int(ctx.lids[a])), int(b)) for a, b in zip(res.rows, res.cols)
                     if int(ctx.lids[a]) in lids_new]
            rows = np.array([a for a, _ in pairs], np.int64)
            cols = np.array([b for _, b in pairs], np.int64)
            new = matched(new_ctx, rows, cols, res.pose)
        finally:
            tracker.last_gate_cost = saved_cost
        return new >= old

    def _focal_robust(self, ctx: FrameContext, res):
        """The matches of ``res`` to report: a camera without K whose focal length is not pinned reports only those
        that hold at both ends of the interval its focal length is known in (``focal_doubt.py``); the tracker's
        state (pairs, evidence, filter) is the frame's as fitted, only the report leaves the others out."""
        cfg, calib = self.config, self.calibration
        if cfg.method != "P&T&K" or not calib.estimate_focal(ctx.frame) or len(res.rows) == 0:
            return res
        span = focal_span(calib.focal_information(), rel_sigma_pinned=FOCAL_REL_SIGMA, focal_range=cfg.refit.focal_range,
                          grid_steps=ACQUIRE_FOCAL_STEPS)
        if span <= 0:
            return res
        rec = ctx.rec
        keep = focal_robust_keep(ctx.X3, ctx.w3, rec.x2, rec.w2, rec.size, ctx.K, res.pose, res.rows, res.cols,
                                 span=span, gate=cfg.gate, inlier_frac=cfg.inlier_frac, min_joints=TRACK_MIN_JOINTS,
                                 weights=self.tracker.frame_pair_weights(ctx.w3, rec))
        self._search_units += focal_robust_units(len(ctx.X3), len(rec.x2))  # counted work, whatever it keeps
        self.focal_withheld += int((~keep).sum())
        if keep.all():
            return res
        return res._replace(rows=res.rows[keep], cols=res.cols[keep], costs=np.asarray(res.costs)[keep],
                            margins=None if res.margins is None else np.asarray(res.margins)[keep])

    def _take_flip(self, ctx: FrameContext, res):
        """The ambiguity check found the tracked pose's flip better explained (``ambiguity.flips.take``: its evidence
        over the last checks passes the paired test, Z < -FLIP_Z): commit the flip's pairs, restart the filter (and static pool) on
        its pose, and forget what was learnt under the old pose (the guard's good pose, the motion history) ->
        the refined result of the flip, or ``res`` when the flip does not refine."""
        take = self.ambiguity.flips.take
        if take is None:
            return res
        name, pose, fit = take
        tracker, rec, lids = self.tracker, ctx.rec, ctx.lids
        old_pairs = dict(self.pairs.pairs)
        for a, b in zip(fit.rows, fit.cols):
            self.pairs.pairs[int(rec.tids[b])] = int(lids[a])
        res2 = tracker.refine(ctx, pose, self.config.gate, init_filter=True)
        if res2 is None:
            self.pairs.pairs = old_pairs
            self.ambiguity.flips.take = None
            return res
        log.info("camera %s: took the %s flip of its pose (better explained over the last checks)", self.camera_id, name)
        self.ambiguity.flip_taken(name)
        self.guard.good_pose = None  # the held good pose and a sliced search are about the old pose
        self.guard.reset()
        self._degraded = None
        tracker.state_hist.clear()
        tracker.last_good_t = ctx.frame.t
        return res2

    def _lose(self) -> None:
        """tracking -> lost: remember the pose and motion for a re-lock, drop pose, pairs, refit and evidence."""
        tracker = self.tracker
        if tracker.filter.ready and tracker.last_good_t is not None:
            # remembered for a quick re-lock when people reappear (a camera that was only pointed away)
            self.acquisition.remember_loss(HeldPose(Pose(*tracker.filter.pose()), tracker.last_good_t),
                                           tracker.fit_motion())
        tracker.lose()
        self._degraded = None  # a sliced degraded search is about the tracking given up
        self.guard.reset()  # a sliced guard search is about the tracking given up
        self.ambiguity.reset(keep_flips=True)  # kept for a re-lock on the held pose; a new acquisition resets it
        self.calibration.running = None  # a refit in progress is about the tracking just given up
        self.pairs.pairs.clear()
        self.acquisition.clear_evidence()

    def _uncertainty(self, frame, K):
        """(pose covariance (6, 6) of (rotation vector rad, centre m) or None, focal sigma px, doubt): the filter's
        covariance (measurements weighted by the LM information inflated by the residuals) corrected for errors
        correlated over frames (:meth:`PoseFilter.honest_cov`: the effective number of independent frames from
        the measurements' scatter and autocorrelation, not the frame count); doubt: another solution competes, the
        covariance is wider than a right pose, the focal length is not pinned, or the tracked frame's pose explains at
        most half of its usable detections (:func:`~.guards.explains_few`: the filter's covariance, smoothed over
        frames, does not see one frame's pose slide onto the neighbours in a crowd)."""
        cov = self.tracker.filter.honest_cov()
        calib = self.calibration
        f_sigma, focal_doubt = 0.0, False
        if calib.estimate_focal(frame):
            rel = calib.focal_rel_sigma()
            f_sigma = float(K[0, 0] * rel) if math.isfinite(rel) else float("nan")
            focal_doubt = not rel <= FOCAL_REL_SIGMA
        doubt = self.ambiguity.competing or pose_widely_uncertain(cov) or focal_doubt or self._explains_few
        return cov, f_sigma, doubt

    def _estimate(self, frame, K, *, status, rows=None, cols=None, lids=None, tids=None, costs=None, pose=None,
                  err=float("nan"), inliers=0, margins=None) -> CameraEstimate:
        cfg = self.config
        offset = self.calibration.offset
        if rows is None or len(rows) == 0:
            matches = np.zeros((0, 2), np.int64)
            conf = np.zeros(0)
            ctids = np.zeros(0, np.int64)
        else:
            matches = np.stack([lids[rows], cols], axis=1).astype(np.int64)
            gate = cfg.gate if cfg.method == "P&T&K" else cfg.search_gate
            # a probability-like score: (1 - (c / gate)^2) is ~0.9-0.96 at the costs of right matches (0.2-0.3 x the
            # gate) and falls to 0 at the gate, where wrong ones sit; times the pair's evidence (hits) below
            conf = (np.clip(1.0 - (np.asarray(costs, float) / gate) ** 2, 0.0, 1.0) if costs is not None
                    else np.ones(len(rows)))
            if cfg.method == "P&T&K" and tids is not None:
                hits = self.pairs.hits
                h = np.array([hits.get(k, 0.0) for k in zip(lids[rows].tolist(), tids[cols].tolist())])
                conf = conf * np.minimum(1.0, 0.5 + h / 10.0)
                if cfg.tracking.scale_evidence:  # and the pair's image-scale evidence (image_scale.py)
                    conf = conf * self.tracker.scale.confidence(lids[rows], tids[cols])
            if margins is not None and len(margins) == len(conf):
                # and the margin to the second-best assignment: a match another pairing explains about as well (a
                # split person's other half, a neighbour behind) is doubtful
                conf = conf * np.clip(np.asarray(margins, float) / (MARGIN_GATES_FULL * gate), 0.0, 1.0)
            ctids = tids[cols].astype(np.int64) if tids is not None else np.full(len(rows), -1, np.int64)
            if (cfg.method == "P&T&K" and cfg.tracking.withhold_tied and margins is not None and costs is not None
                    and len(margins) == len(conf)):
                # a pair the assignment chose (cost under the gate) with no margin to the second-best assignment:
                # another pairing explains it at least as well (the other half of a split person, a neighbour on the
                # same ray), so the frame cannot single it out -- left unmatched, not asserted at confidence 0
                tied = (np.asarray(margins, float) <= 0.0) & (np.asarray(costs, float) < gate)
                if tied.any():
                    matches, conf, ctids = matches[~tied], conf[~tied], ctids[~tied]
                    inliers = max(int(inliers) - int(tied.sum()), 0)  # the reported inliers are those reported
        R = t = None
        cov, f_sigma = None, float("nan")
        if pose is not None:
            R, t = pose
            if cfg.method == "P&T&K":
                cov, f_sigma, doubt = self._uncertainty(frame, K)
                if status == "ok" and doubt:
                    status = "ambiguous"
                    conf = conf * AMBIGUOUS_CONFIDENCE
        calib = self.calibration
        # an offset that is not searched (``refit.estimate_offset`` off, or a range of 0) is declared: it is the
        # camera's own, reported as observed (the fuser never takes it for a provisional one)
        searched = cfg.refit.estimate_offset and cfg.refit.max_offset_s > 0
        clock = self.clock_range.verdict(offset_s=calib.offset, offset_calibrated=calib.o_calibrated or not searched,
                                         offset_info=calib.offset_prior[1])
        if not clock.in_range and R is None and status in ("searching", "lost", "no_solution"):
            status = "clock_out_of_range"  # say why it never matches (freecap_core/matching/clock_range.py)
        elif not clock.in_range and status in ("ok", "tracking"):
            # a pose under a clock beyond the offset search matches LiDAR people of another instant (a phone 3 s
            # behind locks onto the people of 3 s before): never usable, whatever its fit says
            status = "clock_out_of_range"
            conf = conf * AMBIGUOUS_CONFIDENCE
        clock_fields = dict(clock_residual_s=clock.residual_s, clock_residual_sigma_s=clock.sigma_s,
                            clock_in_range=clock.in_range)
        self._status = status
        self._last_fx = float(K[0, 0])
        self._last_err = float(err)
        self._last_matched = len(matches)
        try:
            # the frame's fields were checked when it arrived, the arrays are built above: a pose takes the
            # lighter constructor (it still checks shapes and finiteness)
            build = CameraEstimate.from_own_arrays if R is not None else CameraEstimate
            return build(
                camera_id=frame.camera_id, t=frame.t, t_lidar=frame.t + offset, seq=frame.seq, matches=matches,
                match_confidence=conf, cam_track_ids=ctids, R_cam_from_world=R, t_cam_from_world=t, K=K,
                image_size=frame.image_size, clock_offset_s=float(offset), reproj_err_px=float(err),
                inliers=int(inliers), status=status, pose_cov=cov, focal_sigma_px=f_sigma, **clock_fields)
        except Exception:  # a non-finite pose slipped through: report it as no solution
            return CameraEstimate(
                camera_id=frame.camera_id, t=frame.t, t_lidar=frame.t + offset, seq=frame.seq,
                matches=np.zeros((0, 2), np.int64), match_confidence=np.zeros(0), cam_track_ids=np.zeros(0, np.int64),
                R_cam_from_world=None, t_cam_from_world=None, K=np.eye(3) if not np.all(np.isfinite(K)) else K,
                image_size=frame.image_size, clock_offset_s=float(offset), status="no_solution", **clock_fields)
