"""The offline pipeline: a scene's or recording's frames -> per-camera matching -> fusion -> SMPL solver.

``run_offline(frames)`` consumes any time-ordered iterable of
:class:`~freecap_core.frames.LidarPersons` and :class:`~freecap_core.frames.CameraKeypoints`
(``LidarSweep`` and other frames are skipped), e.g. ``build_scene(...).iter_frames()`` or the
merged streams of a recording, and returns every :class:`~freecap_core.frames.PoseResults`,
the :class:`~freecap_core.frames.FusedPersons` and each camera's
:class:`~freecap_core.frames.CameraEstimate` list.

Flow per frame:
- LiDAR persons: fed to every camera's matcher (``add_lidar``) and queued for fusion.
- Camera keypoints: matched by that camera's matcher (created on first sight and primed with
  the recent LiDAR frames); the :class:`~freecap_core.fusion.CameraView` is kept (a few per
  camera).
- A queued LiDAR frame at time t is fused once every camera has delivered a view at or after
  t on the LiDAR clock (so its views bracket t and the fuser interpolates), or once the stream
  has moved ``max_wait_s`` past t; then the solver runs on the fused frame. At the end of the
  stream everything queued is flushed. Results come out in LiDAR time order. The timing policy
  (views kept, which bracket t, how long to wait) is :class:`~freecap_core.view_timing.ViewSelector`,
  shared with the live fuser service.

Two-way matching (``PipelineConfig.two_way_matching``, default on): before fusion the matchers run over the
frames forwards and, where some forward estimate is not fusable (a camera's warm-up before its acquisition, an
ambiguous or lost stretch), backwards in time too; such a frame takes the backward matcher's estimate where that
one is fusable. The frames are then held in memory (the iterable is read to its end first).

The "calibration-based" setting of the benchmark replaces the matchers with
:class:`OracleMatcher` (true camera poses, true clock offsets and true detection identities
from a synthetic scene's ground truth).
"""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import numpy as np

from .frames import CameraEstimate, CameraKeypoints, FusedPersons, LidarPersons, PoseResults
from .fusion import CameraView, Fuser, FusionConfig
from .fusion_smoother import FixedLagSmoother
from .smpl_solver import SmplSolver, SolverConfig
from .view_timing import ViewSelector

#: LiDAR frames a new camera's matcher is primed with (4 s at 10 Hz; the live matcher service primes it with the
#: LiDAR frames of its last LIDAR_HISTORY_S, 2 s).
PRIMING_LIDAR_FRAMES = 40


@dataclass(frozen=True)
class PipelineConfig:
    """cameras: camera ids to use (None = all, () = LiDAR only); max_wait_s: how long (LiDAR
    clock, s) a LiDAR frame waits for the cameras' next views; history: views kept per camera;
    use_body_pose: pass the LiDAR frames' ``body_pose`` (when present) to the solver as its prior;
    camera_delay_s: how much later (LiDAR clock, s) than its capture instant a camera frame may
    come in the input: a LiDAR frame waits ``max_wait_s + camera_delay_s`` for the views (a
    :func:`freecap_core.replay.lookahead_order` replay with lookahead L: ``2 L``); smoother_lag_frames:
    fused frames go through a :class:`~freecap_core.fusion_smoother.FixedLagSmoother` that waits this many
    LiDAR frames for the evidence after each (0: the causal fuser's joints, as live). two_way_matching: the
    matchers also run over the recording backwards in time, and a camera frame whose forward estimate the fuser
    cannot use (:func:`~freecap_core.fusion.fusable` false: before the camera's acquisition, an ambiguous or lost
    stretch) takes the backward matcher's estimate where that one is fusable (offline only: it needs the frames
    after it; "Two-way matching" in ``docs/fusion.md``); backward_lead_s (LiDAR clock s, > 0): the backward pass
    starts this long after the last frame it is needed for, so that its matchers have acquired by then (the
    forward ones take 0.1-0.8 s on the presets)."""

    fusion: FusionConfig = field(default_factory=FusionConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    matching: object | None = None  # freecap_core.matching.MatchingConfig; None = its defaults
    cameras: tuple[str, ...] | None = None
    max_wait_s: float = 0.12
    history: int = 6
    use_body_pose: bool = True
    camera_delay_s: float = 0.0
    smoother_lag_frames: int = 2
    two_way_matching: bool = True
    backward_lead_s: float = 2.0


@dataclass(frozen=True)
class OfflineResult:
    """Everything the pipeline produced, in LiDAR time order.

    fusion_s / solver_s: process time (s, this thread) spent in Fuser.process and
    SmplSolver.process; person_frames: number of (person, LiDAR frame) pairs fused.
    """

    results: tuple[PoseResults, ...]
    fused: tuple[FusedPersons, ...]
    estimates: dict[str, tuple[CameraEstimate, ...]]
    fusion_s: float
    solver_s: float
    person_frames: int

    @property
    def person_frames_per_s(self) -> float:
        """Fusion + solver throughput, person-frames per second of process time."""
        total = self.fusion_s + self.solver_s
        return float(self.person_frames / total) if total > 0 else float("nan")


class OracleMatcher:
    """A stand-in matcher that knows the truth of a synthetic camera (the calibration-based method).

    ``truth``: a :class:`freecap_core.synthetic.truth.CameraTruth`. Each frame's estimate has the
    true pose and K, the true clock offset, and every detection of a real person matched to that
    person's LiDAR track id (when the LiDAR saw the person recently).
    """

    def __init__(self, camera_id: str, truth):
        self.camera_id = camera_id
        self.truth = truth
        self._seen: deque = deque(maxlen=4)

    def add_lidar(self, frame: LidarPersons) -> None:
        self._seen.append(set(int(i) for i in frame.track_ids))

    def process(self, frame: CameraKeypoints) -> CameraEstimate:
        tr = self.truth
        k = int(frame.seq)
        persons = tr.detection_persons(k)
        seen = set().union(*self._seen) if self._seen else set()
        det = np.array([d for d, p in enumerate(persons) if p >= 0 and int(p) in seen], dtype=np.int64)
        matches = np.c_[persons[det], det].astype(np.int64) if len(det) else np.zeros((0, 2), np.int64)
        return CameraEstimate(
            camera_id=frame.camera_id, t=frame.t, t_lidar=float(tr.t_lidar[k]), seq=k, matches=matches,
            match_confidence=np.ones(len(matches)), cam_track_ids=matches[:, 0].copy(),
            R_cam_from_world=tr.R_cam_from_world[k], t_cam_from_world=tr.t_cam_from_world[k], K=tr.K,
            image_size=frame.image_size, clock_offset_s=float(tr.clock_offset_s), reproj_err_px=float("nan"),
            inliers=int(12 * len(matches)), status="ok")


def _default_factory(matching_config):
    def make(camera_id: str):
        from .matching import CameraMatcher

        return CameraMatcher(camera_id, matching_config)

    return make


def run_offline(
    frames: Iterable,
    *,
    config: PipelineConfig | None = None,
    matcher_factory: Callable[[str], object] | None = None,
    progress: Callable[[float], None] | None = None,
    matching_progress: Callable[[str, int, int], None] | None = None,
) -> OfflineResult:
    """Run matching + fusion + solver over time-ordered frames; see the module docstring.

    matcher_factory(camera_id) -> an object with ``add_lidar(LidarPersons)`` and
    ``process(CameraKeypoints) -> CameraEstimate`` (default: :class:`~freecap_core.matching.CameraMatcher`).
    progress(t) is called with each fused LiDAR time (s). matching_progress(pass, done, total), with two-way
    matching: after each camera frame a matching pass has matched (``pass`` ``"forward"`` or ``"backward"``;
    ``done`` of ``total`` camera frames of that pass), before any frame is fused.
    """
    cfg = config or PipelineConfig()
    factory = matcher_factory or _default_factory(cfg.matching)
    # the smoother's bone limit is the fuser's bone term (one value: FusionConfig.bone_sigma_m)
    smoother = (FixedLagSmoother(cfg.smoother_lag_frames, bone_sigma_m=cfg.fusion.bone_sigma_m)
                if cfg.smoother_lag_frames > 0 else None)
    fuser = Fuser(dataclasses.replace(cfg.fusion, report_evidence=True) if smoother else cfg.fusion)
    solver = SmplSolver(cfg.solver)
    matchers = _CameraMatchers(factory)
    views = ViewSelector(history=cfg.history, max_wait_s=cfg.max_wait_s + cfg.camera_delay_s)  # stream's LiDAR clock
    estimates: dict[str, list] = {}
    results, fused_all = [], []
    clock = {"fusion": 0.0, "solver": 0.0, "pf": 0, "now": -np.inf}

    def fuse(lid: LidarPersons) -> None:
        t = lid.t
        chosen = views.views_at(t)
        t0 = time.process_time()
        fused = fuser.process(lid, chosen)
        released = [fused] if smoother is None else smoother.push(fused, fuser.last_evidence)
        clock["fusion"] += time.process_time() - t0
        for fr in released:
            solve(fr)
        if progress is not None:
            progress(t)

    def solve(fused: FusedPersons) -> None:
        if not cfg.use_body_pose and fused.body_pose is not None:
            fused = dataclasses.replace(fused, body_pose=None, body_pose_sigma_rad=None)
        t1 = time.process_time()
        res = solver.process(fused)  # the fused frame carries the LiDAR body_pose prior
        clock["solver"] += time.process_time() - t1
        clock["pf"] += len(fused.person_ids)
        fused_all.append(fused)
        results.append(res)

    def flush(final: bool = False) -> None:
        for lid in views.pop_ready(clock["now"], final=final):
            fuse(lid)

    if cfg.two_way_matching:
        frames = [fr for fr in frames if isinstance(fr, (LidarPersons, CameraKeypoints))]
        matched = _match_two_way(frames, factory, cfg.cameras, cfg.backward_lead_s, matching_progress)
    for pos, fr in enumerate(frames):
        if isinstance(fr, LidarPersons):
            if not cfg.two_way_matching:
                matchers.add_lidar(fr)
            views.wait(fr, t=fr.t, since=fr.t)
            clock["now"] = max(clock["now"], fr.t)
        elif isinstance(fr, CameraKeypoints):
            cid = fr.camera_id
            if cfg.cameras is not None and cid not in cfg.cameras:
                continue
            if cid not in estimates:
                estimates[cid] = []
            est = matched[pos] if cfg.two_way_matching else matchers.process(fr)
            estimates[cid].append(est)
            views.add(cid, CameraView(fr, est))
            clock["now"] = max(clock["now"], est.t_lidar)
        else:
            continue
        flush()
    flush(final=True)
    for fr in smoother.flush() if smoother is not None else ():
        solve(fr)
    return OfflineResult(tuple(results), tuple(fused_all), {k: tuple(v) for k, v in estimates.items()},
                         clock["fusion"], clock["solver"], int(clock["pf"]))


class _CameraMatchers:
    """One matcher per camera from ``factory``, created on the camera's first frame and primed with the
    :data:`PRIMING_LIDAR_FRAMES` LiDAR frames before it (as the live matcher service); every LiDAR frame goes to
    every matcher."""

    def __init__(self, factory):
        self.factory = factory
        self.matchers: dict[str, object] = {}
        self.recent: deque = deque(maxlen=PRIMING_LIDAR_FRAMES)

    def add_lidar(self, fr: LidarPersons) -> None:
        for m in self.matchers.values():
            m.add_lidar(fr)
        self.recent.append(fr)

    def process(self, fr: CameraKeypoints) -> CameraEstimate:
        m = self.matchers.get(fr.camera_id)
        if m is None:
            m = self.matchers[fr.camera_id] = self.factory(fr.camera_id)
            for lf in self.recent:
                m.add_lidar(lf)
        return m.process(fr)


def _match_one_way(frames, factory, cameras, positions, progress=None) -> dict[int, CameraEstimate]:
    """Every camera frame at ``positions`` (the frames' indices, in the order to feed them) matched by one matcher
    per camera (:class:`_CameraMatchers`): {position: estimate}. ``progress(done, total)`` after each camera frame
    matched."""
    matchers = _CameraMatchers(factory)
    out: dict[int, CameraEstimate] = {}
    total = 0
    if progress is not None:
        positions = list(positions)
        total = sum(1 for pos in positions if isinstance(frames[pos], CameraKeypoints)
                    and (cameras is None or frames[pos].camera_id in cameras))
    for pos in positions:
        fr = frames[pos]
        if isinstance(fr, LidarPersons):
            matchers.add_lidar(fr)
            continue
        if cameras is not None and fr.camera_id not in cameras:
            continue
        out[pos] = matchers.process(fr)
        if progress is not None:
            progress(len(out), total)
    return out


def _reversed_frame(fr):
    """The frame on a reversed time axis (t -> -t, on its own clock): played backwards, a camera clock that is
    ``o`` s behind the LiDAR's is ``-o`` s behind it."""
    return dataclasses.replace(fr, t=-fr.t)


def _forward_time(est: CameraEstimate, fr: CameraKeypoints) -> CameraEstimate:
    """A backward matcher's estimate of frame ``fr`` on the forward time axis (clock offset and its observation
    negated; poses, matches and their uncertainty are the same geometry)."""
    neg = -est.clock_residual_s if np.isfinite(est.clock_residual_s) else est.clock_residual_s
    return dataclasses.replace(est, t=fr.t, t_lidar=-est.t_lidar, clock_offset_s=-est.clock_offset_s,
                               clock_residual_s=neg)


def _match_two_way(frames, factory, cameras, lead_s: float, progress=None) -> dict[int, CameraEstimate]:
    """The estimate of every camera frame (``frames``: LidarPersons and CameraKeypoints in stream order, as
    :func:`run_offline` plays them): the forward matcher's, or, where that one is not fusable, the backward
    matcher's when that one is (:func:`freecap_core.fusion.fusable`). The backward pass (new matchers from the
    same factory, fed the frames in reverse on a reversed time axis) starts at the first LiDAR frame
    ``lead_s`` after the last unfusable forward estimate's LiDAR time and runs from there back to the start, every
    camera (one late unfusable estimate makes it cover the whole recording before it). ``frames`` must be in
    capture order (a replay that delivers camera frames late gives the backward pass frames ahead of their LiDAR),
    and the factory's matchers must behave the same on a reversed time axis."""
    from .fusion import fusable

    def pass_progress(name):
        return None if progress is None else (lambda done, total: progress(name, done, total))

    fwd = _match_one_way(frames, factory, cameras, range(len(frames)), pass_progress("forward"))
    unfit = [pos for pos, est in fwd.items() if not fusable(est)]
    if not unfit:
        return fwd
    t_need = max(fwd[pos].t_lidar for pos in unfit) + lead_s
    end = next((pos for pos, fr in enumerate(frames) if isinstance(fr, LidarPersons) and fr.t >= t_need), len(frames) - 1)
    end = max(end, max(unfit))
    rev = [_reversed_frame(fr) for fr in frames[: end + 1]]
    bwd = _match_one_way(rev, factory, cameras, range(end, -1, -1), pass_progress("backward"))
    out = dict(fwd)
    for pos in unfit:
        b = bwd.get(pos)
        if b is not None and fusable(b):
            out[pos] = _forward_time(b, frames[pos])
    return out


def oracle_factory(ground_truth) -> Callable[[str], OracleMatcher]:
    """Matcher factory for the calibration-based setting (true poses) of a synthetic ground truth."""

    def make(camera_id: str) -> OracleMatcher:
        return OracleMatcher(camera_id, ground_truth.cameras[camera_id])

    return make


def _on_grid(results: Iterable[PoseResults], lidar_t: np.ndarray, person_ids: np.ndarray):
    """(frame index, person column, person result) of each result person on a ground truth's grid: frames
    matched by time (nearest ``lidar_t`` within 1 ms), people by id; the others are skipped."""
    lidar_t = np.asarray(lidar_t, float)
    col = {int(p): k for k, p in enumerate(person_ids)}
    for res in results:
        f = int(np.argmin(np.abs(lidar_t - res.t)))
        if abs(lidar_t[f] - res.t) > 1e-3:
            continue
        for pr in res.persons:
            k = col.get(pr.person_id)
            if k is not None:
                yield f, k, pr


def results_to_arrays(results: Iterable[PoseResults], lidar_t: np.ndarray, person_ids: np.ndarray):
    """Stack results onto a ground truth's grid: joints (F, P, 24, 3), theta (F, P, 24, 3), trans (F, P, 3).

    Frames are matched by time (nearest ``lidar_t`` within 1 ms), people by id; absent = NaN.
    """
    F, P = len(lidar_t), len(person_ids)
    J = np.full((F, P, 24, 3), np.nan)
    TH = np.full((F, P, 24, 3), np.nan)
    TR = np.full((F, P, 3), np.nan)
    for f, k, pr in _on_grid(results, lidar_t, person_ids):
        J[f, k] = pr.joints
        TH[f, k] = pr.theta
        TR[f, k] = pr.trans
    return J, TH, TR


def results_confidence_to_array(results: Iterable[PoseResults], lidar_t: np.ndarray,
                                person_ids: np.ndarray) -> np.ndarray:
    """The results' reported joint confidence (F, P, 24) on a ground truth's grid, matched as
    :func:`results_to_arrays`: 0 where a joint was reported unseen or a person absent; a result without
    confidence counts as seen (1)."""
    C = np.zeros((len(lidar_t), len(person_ids), 24))
    for f, k, pr in _on_grid(results, lidar_t, person_ids):
        C[f, k] = 1.0 if pr.confidence is None else pr.confidence
    return C


__all__ = ["run_offline", "PipelineConfig", "OfflineResult", "OracleMatcher", "oracle_factory", "results_to_arrays",
           "results_confidence_to_array"]
