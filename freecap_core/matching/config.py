"""Tuning of :class:`~freecap_core.matching.CameraMatcher`: one nested config per part of the matcher.

Every field says its unit, its range and which way to turn it. The defaults are the full method
(``method="P&T&K"``) as benchmarked in ``docs/matching.md``; the experiments that chose them are in
``docs/experiments/matching-2026-12.md``. Values that no caller sets are module constants next to
the code that uses them. :func:`load_matching_config` reads a config from a TOML or JSON file whose
tables are the nested configs::

    method = "P&T&K"
    refit_steps_per_frame = 10

    [tracking]
    lost_after_s = 0.8

    [guards]
    interval_s = 0.0   # guard off
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from ..bodypose import CameraBodyPose
from ..errors import ShapeError
from ..tracking2d import Tracker2DConfig

METHODS = ("P", "P&T", "KP", "KPs", "P&K", "P&T&K")
NOMINAL_REFIT_STEP_MS = 0.3  # CPU ms of one refit step at ~10 people (measured 0.2-0.6): maps a ms budget to steps


def refit_steps_for_ms(budget_ms: float | None) -> int | None:
    """The refit steps per frame that a budget of ``budget_ms`` ms per frame means at the nominal step cost
    (None -> None, 0 -> 0 = blocking; at least 1 step otherwise). A mapping, never a clock: deterministic."""
    if budget_ms is None or budget_ms <= 0:
        return None if budget_ms is None else 0
    return max(1, int(round(budget_ms / NOMINAL_REFIT_STEP_MS)))


class ConfigError(ShapeError):
    """A matching config (or config file) that does not fit the schema: unknown key, wrong type, bad range."""


@dataclass(frozen=True)
class SearchConfig:
    """The searching state (:mod:`~freecap_core.matching.acquisition`): evidence over a window, then commit.

    lambda0: weight of the body-pose cost (1 - similarity) in OptMatch, >= 0 (raise: body pose decides
    more, for scenes where key points are ambiguous; lower: geometry alone).
    window: camera frames of evidence kept while searching, >= 1 (raise: slower but surer acquisition).
    min_acquire_frames: OptMatch frames before a match is committed, >= 1 (raise: fewer wrong acquisitions,
    later first pose).
    min_hit_ratio: fraction of its frames a pair must win OptMatch to be committed, (0, 1] (raise: fewer
    wrong acquisitions in crowds).
    delta_m2: variance threshold (m^2) of the body-pose pose's camera centre over the window (the paper's
    delta), > 0 (raise: the body-pose shortcut accepts sooner, and more wrongly).
    relock_s: for this long (s) after a loss the pose held before it is tried first when people reappear,
    >= 0 (0 = off).
    acquire_retries: a camera without K drops an acquisition under a guessed focal length whose pose matches
    fewer than half of the usable people, at most this many times, >= 0 (0 = off).
    proposals_per_person: the searching state's OptMatch makes proposals only from the pairs of each camera
    person with its this many most similar LiDAR people (window body pose), >= 0 (0 = every pair): bounds the
    work of a searched frame (P x D SQPnP solves otherwise; lower: faster, more often the right pair is left out).
    steps_per_frame: a searched frame's OptMatch (and the first focal search of a camera without K, the guard's
    search, and the ambiguity check's rival search, which also spreads itself over the calls between checks) is sliced into counted steps (one SQPnP proposal, a chunk of scored proposals, one refinement fit) and
    advanced by at most this much counted work per ``process()`` call, in units of one SQPnP solve (a fit counts 3,
    a scoring chunk by its proposals x people; a searched frame's body pose and M_init, a commit and its carried
    pose's fits count against the same budget: a commit that would pass it waits for the next call); the frames in
    between wait for the answer, >= 0 (0 = a searched frame's search and its commit run to completion in its call;
    lower: shorter calls, slower acquisition; ~0.1-0.2 ms of CPU per unit).
    """

    lambda0: float = 0.1
    window: int = 10
    min_acquire_frames: int = 4
    min_hit_ratio: float = 0.6
    delta_m2: float = 0.01
    relock_s: float = 10.0
    acquire_retries: int = 2
    proposals_per_person: int = 3
    steps_per_frame: int = 128

    def __post_init__(self):
        if self.proposals_per_person < 0:
            raise ConfigError("SearchConfig: proposals_per_person >= 0 (0 = every pair)")
        if self.steps_per_frame < 0:
            raise ConfigError("SearchConfig: steps_per_frame >= 0 (0 = unsliced)")
        if self.window < 1 or self.min_acquire_frames < 1:
            raise ConfigError("SearchConfig: window and min_acquire_frames >= 1")
        if not (self.lambda0 >= 0 and 0 < self.min_hit_ratio <= 1 and self.delta_m2 > 0 and self.relock_s >= 0):
            raise ConfigError("SearchConfig: lambda0 >= 0, 0 < min_hit_ratio <= 1, delta_m2 > 0, relock_s >= 0")
        if self.acquire_retries < 0:
            raise ConfigError("SearchConfig: acquire_retries >= 0")


@dataclass(frozen=True)
class TrackingConfig:
    """The tracking state (:mod:`~freecap_core.matching.tracking`): predict, assign, refine.

    lost_after_s: with nobody fitting for this long (s) the camera is lost, > 0 (raise: coasts longer
    through occlusions; lower: re-searches sooner after a real move).
    degrade_frames: bad tracked frames before a full proposal search, >= 1 (lower: recovers sooner, costs
    more searches).
    hysteresis: factor on the cost of a committed (LiDAR track, 2D track) pair in the assignment, (0, 1]
    (lower: keeps matches through occlusions and crossings, and wrong ones longer).
    keep_gate: a committed pair that the tight gate left unmatched is still reported while its cost is
    below keep_gate x gate and its LiDAR person is the detection's best fit, >= 1 (1 = off; raise: more
    matches kept, more false ones).
    keep_min_hits: frames of evidence such a pair needs, >= 0.
    scale_evidence: each (LiDAR track, 2D track) pair's image-scale evidence over frames vetoes a pair whose
    detection is decisively larger than its LiDAR person looks at its depth (a nearer person the LiDAR does not
    report) and scales match confidences (:mod:`~freecap_core.matching.image_scale`); False: off.
    withhold_tied: True: a match the assignment chose (cost under the gate) whose margin to the second-best assignment
    is <= 0 -- another pairing explains it at least as well: the lower half of a split person beside its upper half, a
    neighbour on the same ray -- is not reported (left unmatched: the frame cannot single it out; its confidence is 0
    by the margin factor). Off by default: on the benchmark it withholds ~8 right matches per wrong one (train 99.14
    -> 99.01 % accuracy, 0.181 -> 0.166 % false; docs/experiments/match-false-2026-12-21f.md). Pairs kept on past
    evidence (``keep_gate``) are never affected.
    occlusion_cost: cost added to every pair of a LiDAR person per unit of its hidden fraction (the share of its
    in-image joint weight hidden from the camera behind nearer LiDAR people under the pose,
    :mod:`~freecap_core.matching.visibility`), in the pair cost's units (fractions of the person's size), >= 0; 0 = off.
    A LiDAR person >= 0.7 hidden is detected on 12 % of frames against 89 % in the clear (wide train scenes), a
    log-odds gap of ~4 (~5 per unit hidden fraction), and near the gate the right pairs' log-likelihood falls by ~60 per
    unit cost: 0.09 per unit hidden fraction is that prior in cost units. Off by default (decided on train): on 20 wide
    train seeds 0.09 took 14 false matches off 150 and 381 right ones off 27,556; bench matching train 99.14 -> 98.36 %
    accuracy, 0.181 -> 0.164 % false (docs/experiments/match-occlusion-2026-12-22.md).
    split_jumps: a 2D track whose detection jumps from its previous frame by more than a continuous person moves (the
    2D tracker carried it onto another body) continues under a new track id, so the new body does not inherit the
    old body's committed pair and evidence (:mod:`~freecap_core.matching.continuity`); False: the tracker's ids.
    ghost_s: a committed pair whose LiDAR track the LiDAR stopped reporting less than this long ago (s, >= 0; 0 = off)
    stays a candidate of the assignment (a "ghost", at the pair's last cost with the hysteresis), so its 2D track's
    detection is not given to another LiDAR person unless that one fits it better; a detection the ghost takes is
    matched to nobody (counted ``ghosted``; :mod:`~freecap_core.matching.ghosts`). 1 s: of the people the LiDAR did not
    report whose detections went to a neighbour on 20 wide train seeds, 47 of 76 had been reported within 1 s.
    """

    lost_after_s: float = 0.5
    degrade_frames: int = 3
    hysteresis: float = 0.7
    keep_gate: float = 2.0
    keep_min_hits: float = 10.0
    scale_evidence: bool = True
    withhold_tied: bool = False
    occlusion_cost: float = 0.0
    split_jumps: bool = True
    ghost_s: float = 1.0

    def __post_init__(self):
        if not (self.lost_after_s > 0 and self.degrade_frames >= 1 and 0 < self.hysteresis <= 1):
            raise ConfigError("TrackingConfig: lost_after_s > 0, degrade_frames >= 1, 0 < hysteresis <= 1")
        if not self.ghost_s >= 0:
            raise ConfigError("TrackingConfig: ghost_s >= 0 (0 = off)")
        if not self.occlusion_cost >= 0:
            raise ConfigError("TrackingConfig: occlusion_cost >= 0 (0 = off)")
        if not (self.keep_gate >= 1.0 and self.keep_min_hits >= 0):
            raise ConfigError("TrackingConfig: keep_gate >= 1 (a factor on the gate; 1 = off) and keep_min_hits >= 0")


@dataclass(frozen=True)
class FilterConfig:
    """The pose filter (:class:`~freecap_core.matching.PoseFilter`): a decaying velocity on (rvec, camera centre).

    accel_rot: process noise of the rotation vector, rad^2/s^3, > 0 (raise: follows a shaking hand-held
    camera without lag; lower: smoother poses of a steady camera).
    accel_trans: process noise of the camera centre, m^2/s^3, > 0 (the same for the centre).
    adaptive_min: the process noise shrinks down to this fraction while innovations stay consistent,
    (0, 1] (lower: a steady camera's poses average over longer).
    meas_inflation: factor on the per-frame pose covariance, >= 1 (joint errors are correlated over joints
    and frames; raise: trusts the prediction more).
    extrapolation_tau_s: a frame past the newest LiDAR sweep by h seconds counts (1 + (h / tau)^2) times
    less, s, >= 0 (0 = off; lower: extrapolated frames count less).
    velocity_tau_s: the correlation time of the camera's velocity, s, >= 0: the velocity decays towards 0 as
    exp(-dt / tau) between frames (an integrated Ornstein-Uhlenbeck model), so a coasting pose extrapolates at most
    tau x its velocity and its covariance grows linearly, not as dt^3 (0 = constant velocity; lower: a coasting
    camera stops sooner, a steadily turning one lags more).
    """

    accel_rot: float = 2.0
    accel_trans: float = 0.5
    adaptive_min: float = 0.1
    meas_inflation: float = 2.0
    extrapolation_tau_s: float = 0.05
    velocity_tau_s: float = 1.0

    def __post_init__(self):
        if not (self.accel_rot > 0 and self.accel_trans > 0 and 0 < self.adaptive_min <= 1
                and self.meas_inflation > 0 and self.extrapolation_tau_s >= 0 and self.velocity_tau_s >= 0):
            raise ConfigError("FilterConfig: accel_rot, accel_trans > 0, 0 < adaptive_min <= 1, meas_inflation > 0, "
                              "extrapolation_tau_s >= 0, velocity_tau_s >= 0")


@dataclass(frozen=True)
class StaticPoolConfig:
    """The static pool (:class:`~freecap_core.matching.StaticPool`): a camera that does not move is pooled.

    window_s: seconds of per-frame poses pooled, >= 0 (0 = off; raise: a static camera's pose averages over
    more frames; the pool holds at most 256 frames).
    min_frames / min_span_s: frames (>= 2) and seconds of tracking needed first.
    drift_m / drift_deg: largest drift of the camera centre (m, > 0) and of its axes (deg, > 0) over the
    window, from a linear fit, that still counts as static (raise: slow hand-held phases pool too).
    drift_sigmas: the drift limits widen to this many standard errors of the fitted drift, >= 0 (0 = the
    fixed limits only; raise: a static camera seeing few people still pools).
    leave_frames: a static camera counts as moving once this many more of its frames disagreed with the pooled
    pose than agreed, >= 1 (frames, never seconds; raise: more bad frames needed to flip it, a camera that
    really starts moving is followed later).
    """

    window_s: float = 8.0
    min_frames: int = 15
    min_span_s: float = 0.8
    drift_m: float = 0.35
    drift_deg: float = 2.0
    drift_sigmas: float = 3.0
    leave_frames: int = 10

    def __post_init__(self):
        if self.window_s < 0 or self.drift_m <= 0 or self.drift_deg <= 0 or self.min_frames < 2 \
                or self.min_span_s < 0 or self.drift_sigmas < 0 or self.leave_frames < 1:
            raise ConfigError("StaticPoolConfig: window_s >= 0 (0 = off), drift_m and drift_deg > 0, min_frames >= 2, "
                              "min_span_s >= 0, drift_sigmas >= 0, leave_frames >= 1")


@dataclass(frozen=True)
class RefitConfig:
    """The clock-offset and focal-length refits (:mod:`~freecap_core.matching.clock_offset_focal`).

    estimate_offset: search the clock offset (False: the camera is synchronised with the LiDAR).
    max_offset_s: the offset search range +-s, [0, 1] (raise for badly synchronised cameras; each 0.1 s
    widens the coarse grid by 4 steps).
    estimate_focal: None = only when the camera reports no K; True / False = always / never.
    focal_range: (lo, hi) search range as multiples of sqrt(w^2 + h^2), 0 < lo < 1 < hi.
    window / frames: a refit uses up to ``frames`` (>= 3) frames spread over the last ``window`` camera
    frames (raise frames: steadier estimates, each refit costs proportionally more CPU).
    early_frames / early_steps_per_frame: the refit at an acquisition and those scheduled within this many
    frames at ``refit_reference_fps`` of it (camera time: 40 = 1.33 s, the schedule's slots of
    ``Calibration.slot_frames``; the same tracked frames at 30 fps) get this budget (refit steps per frame; 0 = run to completion in the frame that
    starts them; None = ``refit_steps_per_frame``, so that 0 there makes every refit blocking).
    """

    estimate_offset: bool = True
    max_offset_s: float = 0.3
    estimate_focal: bool | None = None
    focal_range: tuple[float, float] = (0.4, 2.5)
    window: int = 90
    frames: int = 15
    early_frames: int = 40
    early_steps_per_frame: int | None = None

    def __post_init__(self):
        if not 0 <= self.max_offset_s <= 1.0:
            raise ConfigError("RefitConfig.max_offset_s: 0-1 s")
        lo, hi = self.focal_range
        if not 0 < lo < 1 < hi:
            raise ConfigError("RefitConfig.focal_range: (lo, hi) with 0 < lo < 1 < hi")
        if self.frames < 3 or self.window < 1 or self.early_frames < 0:
            raise ConfigError("RefitConfig: frames >= 3, window >= 1, early_frames >= 0")
        _check_budget("RefitConfig.early_steps_per_frame", self.early_steps_per_frame)


@dataclass(frozen=True)
class GuardConfig:
    """The guards of a tracked camera (:mod:`~freecap_core.matching.guards`).

    interval_s: the few-people guard (a pose locked onto a wrong solution that fits 1-2 of the people in
    view) runs on the first bad frame after a good one, then at most once per interval_s, s, >= 0 (0 = off;
    lower: recovers sooner, costs more searches).
    gate: the loose gate (normalised cost, (0, 1]) of the guard's and the re-lock's refits.
    near_deg: a candidate within this angle (deg, >= 0) of the last good pose needs one person more than
    the tracked pose, a farther one more.
    near_m: for a camera with K, "near" also needs the centre within this many metres (>= 0, plus 2 m/s x the
    good pose's age; 0 = angle only).
    """

    interval_s: float = 0.2
    gate: float = 0.3
    near_deg: float = 15.0
    near_m: float = 1.0

    def __post_init__(self):
        if not (self.interval_s >= 0 and 0 < self.gate <= 1 and self.near_deg >= 0 and self.near_m >= 0):
            raise ConfigError("GuardConfig: interval_s >= 0 s (0 = off), gate in (0, 1], near_deg and near_m >= 0")


@dataclass(frozen=True)
class MatchingConfig:
    """Tuning of :class:`~freecap_core.matching.CameraMatcher` (defaults: the full method).

    method: one of :data:`METHODS` -- "P" body pose per frame, "P&T" body pose over the window, "KP"
    key-point proposals from one LiDAR person, "KPs" exhaustive assignments (small scenes), "P&K" pose + key
    points per frame (OptMatch, no temporal evidence, no tracking): the paper's ablations
    (:mod:`~freecap_core.matching.ablations`); "P&T&K" the full streaming method.
    gate: largest normalised re-projection cost of a tracked match, (0, 1] (costs: the score-weighted mean
    of min(joint distance / person size, 1); raise: more matches, more false ones).
    search_gate: the same while searching (offset and focal length not yet estimated), (0, 1].
    inlier_frac: a joint is an inlier of the pose when its error is below this fraction of its person's
    size, (0, 1) (raise: more joints in the fit, more outliers).
    refit_steps_per_frame: refit steps (one window frame's LM pose at one candidate offset / focal length,
    ~0.2-0.6 ms of CPU at 10 people) a running refit may take per
    :meth:`~freecap_core.matching.CameraMatcher.process` call, >= 0; 0 or None: every refit runs to
    completion in the frame that starts it. Work is counted, never the clock: the output is the same on
    an idle and on a loaded machine.
    refit_reference_fps: the camera rate (frames per second of camera time, > 0) at which a frame gets
    ``refit_steps_per_frame`` (and ``refit.early_steps_per_frame``) steps; a camera of another rate gets them
    scaled by its frame interval (the median of its last frame intervals, camera clock), so the refits advance by
    the same steps per second of camera time whatever the rate -- a 10 fps phone settles its clock offset in the
    same seconds as a 30 fps camera (``docs/matching.md``, "Refits per second of camera time"); at most 4x a
    frame's budget a call (cameras under reference / 4). 0 or None: per frame, whatever the rate (the old rule).
    body_pose: optional learned camera-side estimator (:class:`~freecap_core.bodypose.CameraBodyPose`).
    use_frame_track_ids: use ``CameraKeypoints.track_ids`` when the producer tracks.
    tracker: the 2D tracker's config when it does not. seed: the RANSAC and ablation seed.
    """

    method: str = "P&T&K"
    gate: float = 0.15
    search_gate: float = 0.3
    inlier_frac: float = 0.25
    refit_steps_per_frame: int | None = 10
    refit_reference_fps: float | None = 30.0
    search: SearchConfig = field(default_factory=SearchConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    filter: FilterConfig = field(default_factory=FilterConfig)
    static_pool: StaticPoolConfig = field(default_factory=StaticPoolConfig)
    refit: RefitConfig = field(default_factory=RefitConfig)
    guards: GuardConfig = field(default_factory=GuardConfig)
    body_pose: CameraBodyPose | None = None
    use_frame_track_ids: bool = True
    tracker: Tracker2DConfig = field(default_factory=Tracker2DConfig)
    seed: int = 0

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"MatchingConfig.method: {self.method!r} is not one of {METHODS}")
        if not (0 < self.gate <= 1 and 0 < self.search_gate <= 1):
            raise ConfigError("MatchingConfig: gate and search_gate are normalised costs in (0, 1]")
        if not 0 < self.inlier_frac < 1:
            raise ConfigError("MatchingConfig.inlier_frac: in (0, 1)")
        _check_budget("MatchingConfig.refit_steps_per_frame", self.refit_steps_per_frame)
        r = self.refit_reference_fps
        if r is not None and (isinstance(r, bool) or not isinstance(r, (int, float)) or not 0 <= r <= 1000):
            raise ConfigError("MatchingConfig.refit_reference_fps: frames per second in [0, 1000] (0 / None: refit "
                              "budgets per frame)")


def _check_budget(name: str, v) -> None:
    if v is not None and not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
        raise ConfigError(f"{name}: refit steps (an int >= 0) per process() call, or 0 / None = run refits to "
                          "completion")


_SECTIONS = {"search": SearchConfig, "tracking": TrackingConfig, "filter": FilterConfig,
             "static_pool": StaticPoolConfig, "refit": RefitConfig, "guards": GuardConfig,
             "tracker": Tracker2DConfig}


def _build(cls, table: dict, where: str):
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {type(table).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(names))})")
    kw = {}
    for k, v in table.items():
        if cls is MatchingConfig and k in _SECTIONS:
            v = _build(_SECTIONS[k], v, f"{where}.{k}" if where != "matching config" else k)
        elif cls is MatchingConfig and k == "body_pose":
            raise ConfigError("body_pose: a learned estimator is an object, it cannot come from a config file")
        elif isinstance(v, list):
            v = tuple(v)
        kw[k] = v
    try:
        return cls(**kw)
    except TypeError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def matching_config_from_dict(data: dict) -> MatchingConfig:
    """A :class:`MatchingConfig` from nested plain data (the tables of a config file); unknown keys raise
    :class:`ConfigError`, missing ones keep their defaults."""
    return _build(MatchingConfig, data, "matching config")


def load_matching_config(path: str | Path) -> MatchingConfig:
    """Read a :class:`MatchingConfig` from a TOML (``.toml``) or JSON (any other suffix) file.

    Top-level keys are :class:`MatchingConfig`'s fields; its nested configs are tables (``[search]``,
    ``[tracking]``, ``[filter]``, ``[static_pool]``, ``[refit]``, ``[guards]``, ``[tracker]``). An unknown
    key, a wrong type or a value out of range raises :class:`ConfigError` naming it."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"matching config {p}: cannot read ({exc})") from None
    try:
        data = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"matching config {p}: not valid {'TOML' if p.suffix.lower() == '.toml' else 'JSON'} "
                          f"({exc})") from None
    try:
        return matching_config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"matching config {p}: {exc}") from None


def matching_config_to_dict(config: MatchingConfig) -> dict:
    """Nested plain data of a config (``body_pose`` left out), the inverse of :func:`matching_config_from_dict`."""
    d = dataclasses.asdict(dataclasses.replace(config, body_pose=None))
    d.pop("body_pose")
    return d
