"""Pose-aware Cross-sensor Matching (PCM, the paper's Alg. 1 and 2), streaming, one camera at a time.

:class:`CameraMatcher` takes every LiDAR persons frame (:meth:`CameraMatcher.add_lidar`) and
every camera keypoints frame of ONE camera (:meth:`CameraMatcher.process`) and says, per camera
frame, which 2D person is which LiDAR track and where the camera is (world -> camera), with
no calibration: no extrinsics, no clock sync, and no intrinsics when the camera reports none.
Cameras are independent: run one matcher per camera. See ``docs/matching.md`` for the
algorithm, its states and its tuning; units and frames as in ``docs/conventions.md``.

Outline (full method, ``method="P&T&K"``):

* Every camera frame is associated with LiDAR joints interpolated to ``t + clock_offset_s``
  (:class:`~freecap_core.timesync.LidarBuffer`); 2D detections get track ids from a per-camera
  :class:`~freecap_core.tracking2d.Tracker2D`, and evidence is accumulated per
  (LiDAR track, 2D track), never per detection.
* **searching** (no pose yet): body-pose similarity
  (:mod:`freecap_core.bodypose`) averaged over the window gives C_init by Hungarian assignment
  and M_init by robust PnP; if M_init's camera centre varies less than ``delta_m2`` over the
  window, C_init is accepted. Otherwise OptMatch runs on each frame -- one SQPnP proposal from
  every (LiDAR person, camera person) pair, projection of all LiDAR people under all proposals
  at once, Hungarian assignment on normalised re-projection error + ``lambda0`` x body-pose
  cost, ``n_iter`` refinements of the best proposals, best total cost -- and its per-pair costs
  are accumulated into Q over the window; Hungarian on Q gives the match.
* At acquisition the clock offset and (without K) the focal length are estimated by 1-D
  searches minimising the re-projection error pooled over the window (per-frame poses, so the
  camera may move).
* **tracking**: a constant-velocity Kalman filter on the pose predicts the next frame; all
  LiDAR people are projected, assigned (Hungarian, gated), and the pose is refined by LM on the
  inlier joints of every matched person. The full proposal search runs again only when the
  tracked fit degrades for a few frames; when nobody fits for ``lost_after_s`` the camera is
  **lost**, its pose is dropped and the search restarts.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from .bodypose import (
    NUM_PCM,
    CameraBodyPose,
    OrthoViewSimilarity,
    body_pose_similarity,
    camera_pcm_keypoints,
    lidar_pcm_joints,
)
from .camera import project_points_batch
from .errors import ShapeError
from .frames import CameraEstimate, CameraKeypoints, LidarPersons
from .pnp import (
    MIN_POINTS,
    pose_focal_jacobian,
    pose_jacobian,
    refine_gn,
    refine_lm,
    rodrigues,
    rvec_of,
    skew,
    solve_pnp_robust,
    solve_sqpnp,
)
from .timesync import LidarBuffer, minimize_bounded_steps, run_steps, search_offset_steps
from .tracking2d import Tracker2D, Tracker2DConfig

log = logging.getLogger(__name__)

METHODS = ("P", "P&T", "KP", "KPs", "P&K", "P&T&K")


@dataclass(frozen=True)
class MatchingConfig:
    """Tuning of :class:`CameraMatcher` (defaults: the full method).

    method: one of :data:`METHODS` -- "P" body pose per frame, "P&T" body pose over the window,
    "KP" key-point proposals from one LiDAR person, "KPs" exhaustive assignments (small scenes),
    "P&K" pose + key points per frame (OptMatch, no temporal evidence, no tracking), "P&T&K" the
    full streaming method.
    Costs are normalised re-projection errors: the score-weighted mean distance of a person's
    joints, each divided by the 2D person's size (keypoint-box diagonal, px) and capped at 1.
    gate: largest cost of a tracked match; search_gate: the same while searching (offset and
    focal not yet estimated); lambda0: weight of the body-pose cost (1 - similarity) in OptMatch;
    n_iter: OptMatch refinements of each of the ``refine_top`` best proposals.
    window: frames of evidence kept while searching; min_acquire_frames: OptMatch frames before a
    match is committed; min_hit_ratio: how often a pair must win OptMatch to be committed.
    delta_m2: the variance threshold (m^2) of M_init's camera centre (the paper's delta).
    estimate_offset / max_offset_s: clock-offset search range; estimate_focal: None = only when
    the camera reports no K; focal_range: search range as multiples of the initial guess.
    calib_window / calib_frames: the refits use up to calib_frames frames spread over the last
    calib_window frames (15 since 2026-12-15, 10 before; benchmark, 5 seeds, blocking refits: 99.21 ->
    99.29 %, false 0.303 -> 0.283 %, no_K focal error 2.7 -> 0.9 %, worst offset errors people10 61 -> 38,
    people2 109 -> 72 ms; static centre no_K 8.1 -> 10.5, blackout 5.2 -> 5.7 cm; 20 frames: 99.15 %;
    each refit costs 1.5x the CPU).
    lost_after_s: with no fitting person this long, the camera is lost; degrade_frames: bad
    tracked frames before a full search; inlier_frac: a joint is an inlier of the pose when its
    error is below this fraction of its person's size.
    accel_rot / accel_trans: process noise of the pose filter (white acceleration spectral
    density, rad^2/s^3 and m^2/s^3, of the rotation vector and of the camera centre); large values
    follow a hand-held camera without lag. filter_centre: the filter's state is (rvec, camera centre in
    world metres) rather than (rvec, tvec): a hand-held camera shakes in rotation while its centre drifts
    slowly, and tvec = -R c couples the two (0.8 deg of shake moves tvec by ~14 cm at 10 m), so only a
    centre state can be smoothed without lagging the rotation (benchmark, 5 seeds, blocking refits,
    against (rvec, tvec) at accel 2 / 2: moving-camera centre medians people5 11.5 -> 9.2, people10
    11.7 -> 10.4, people20 9.7 -> 8.4, offset 10.6 -> 8.7 cm; people2 accuracy 98.1 -> 99.4 %, rotation
    1.91 -> 1.22 deg; overall 98.88 -> 98.93 %, false 0.29 -> 0.30 %; no_K 98.8 -> 98.5 %);
    adaptive_min: the filter scales its process noise down to this fraction while innovations stay
    consistent (a steady camera: poses average over time) and back up at once when they do not;
    meas_inflation: factor on the per-frame pose covariance (joint errors are correlated over joints
    and frames, so the independent-noise covariance is overconfident: ~3x in standard deviation
    measured on the synthetic scenes). two_pass: tracked frames assign with the loose gate first,
    refine, then assign with the tight gate (robust to a poor prediction of a shaking camera), when fewer
    people fit than in the last frame -- unless every usable detection is matched with costs below
    ``two_pass_fit`` x gate (fewer people detected, not a poor prediction: skipped, ~7% of tracked frames
    at 10 people; skipping it whenever every detection is matched cost 5 more wrong matches over 5
    benchmark seeds).
    track_min_joints: joints a tracked person needs to be assigned (the pose comes from everyone's
    joints pooled, so a partly occluded person can still be matched); max_lm_points: the tracked LM
    refinement uses at most this many joints, evenly spread (speed); track_lm_iterations: its LM iterations
    from the filter's prediction; hysteresis: factor on the cost
    of a committed (LiDAR track, 2D track) pair in the assignment (< 1: keeps matches through
    occlusions); gate_hysteresis: the same factor for the gate test (< 1 widens the gate for committed
    pairs; 1 by default: it also keeps a LiDAR person on an untracked look-alike); held_s: a LiDAR
    person whose committed 2D track was seen this recently is dearer (1 / hysteresis) for other tracks
    (0 = off by default: 2D track fragmentation then delays re-matching, -0.3 to -0.4 points of accuracy
    on the benchmark crowds, for fewer look-alike false matches). keep_gate: a committed pair (LiDAR track,
    2D track) with at least ``keep_min_hits`` frames of evidence that the tight gate left unmatched is still
    reported while its cost is below keep_gate x gate and its LiDAR person is the detection's best fit; the
    pose is fitted without it (widening the gate of the fit itself, gate_hysteresis 0.8, raised 5-seed
    accuracy too but let hand-held cameras' poses drift onto wrong people: false matches 0.37 -> 0.61%);
    1 = off. 2.0 and 10 frames since the centre-state filter (benchmark, 5 seeds, blocking refits: 98.93 ->
    99.12 %, false matches 0.304 -> 0.327 %; 1.5 and 25 before, when 2.0 / 10 cost 0.03 points of false
    matches more for less gain). (Jump tests on the tracked / searched pose and a decaying coasting velocity were tried on
    hand-held cameras seeing 2-5 people and rejected: docs/matching.md.)
    guard_*: the few-people guard of tracked frames (:meth:`CameraMatcher._guard`; a hand-held camera whose pose
    locked onto a wrong solution that fits 1-2 of the people it sees): when at most half of at least
    guard_min_usable usable detections fit (or none does), on the first such frame after a good one and then
    at most once per guard_interval_s (s; 0 = off), the last pose that explained >= 75% of the usable
    detections (at most guard_good_s old) is re-fitted on the people it matches under the loose gate
    guard_gate, else a full proposal search with that gate runs; the candidate replaces the tracked pose only
    when, under the tight gate, it matches a strict majority of the usable detections and more people than
    the tracked pose -- guard_min_gain more when it is over guard_near_deg from that good pose -- with a mean
    cost below guard_max_cost x gate, and is not the tracked solution itself (within guard_same_deg, or it
    keeps all of >= 3 tracked matches and adds one). Benchmark, 5 seeds, blocking refits: accuracy 98.13 ->
    98.82%, false matches 0.451 -> 0.280% (docs/matching.md). guard_near_m / guard_near_speed: for a camera
    with K, "near the good pose" also needs the candidate's centre within this many metres plus this speed
    (m/s) x the good pose's age of the good pose's centre (0 = angle only; people10 seed 18: the hand-held
    phone, 2 of its 5 people missed and one not seen by the LiDAR, took a search pose 3 deg but 2.2 m off that
    paired 2 people wrongly, and kept it for 1 s). 20 seeds, blocking refits: 99.03 -> 99.055 %, false
    matches 0.400 -> 0.376 %, people10 98.47 -> 98.57 %, every other scene identical; with the check on
    cameras without K too, the follow camera's guard recoveries were blocked (people10 seed 13 96.4 -> 90.2 %).
    relock_s: for this long after a loss,
    the pose held before it is tried first when people reappear (a camera pointed away and back); 0 = off.
    relock_motion / relock_motion_window_s / relock_motion_max_s: a camera that was moving when it lost
    everyone (a blackout, people out of view) is then tried on its motion carried on: a straight-line fit of
    its filtered (rvec, centre) over the last window_s of tracked frames, extrapolated to the frame (at most
    max_s after the last tracked one), refined three times on the people it matches under ``guard_gate`` and
    accepted under the held pose's test (:meth:`CameraMatcher._relock`). Benchmark blackout, 20 seeds,
    blocking refits: the orbiting camera re-locks on the first frame after the 2 s blackout instead of
    searching 3-4 frames; scene 98.08 -> 99.61 %, worst offset error 26 -> 11 ms, 20-seed mean 99.055 ->
    99.134 %, every other scene identical; blackout moving-centre error (median over seeds) 10.7 -> 11.6 cm,
    the first frames after a re-lock now count.
    static_window_s: a camera whose tracked poses show no drift over this window (s) is static: its
    reported pose is the information-weighted mean of the per-frame LM poses of the window (pooling
    every matched person of every frame; 0 = off; the pool holds at most 256 frames, 8.5 s at 30 fps).
    8 s instead of 5 (20 seeds, blocking refits, with ``pool_focal``): median static-centre error no_K
    5.7 -> 4.6, people5 2.6 -> 2.5, offset 2.6 -> 2.5, blackout 4.5 -> 4.5 (seed 0: 6.1 -> 4.5), people20
    1.72 -> 1.79 cm, moving cameras and accuracy unchanged. static_min_frames / static_min_span_s: frames and
    seconds of tracking needed first; static_drift_m / static_drift_deg: largest drift of the camera
    centre (m) and of its axes (deg) over the window, from a linear fit of the per-frame poses, that
    still counts as static (measured on the quick benchmark: static cameras' fitted drift is 0.04-0.2 m /
    0.4-1.3 deg at the median, an orbit's 1-1.6 m / 7-11 deg; a hand-held camera drifts 0.1-0.4 m /
    2-6 deg per 2 s, and looser angle thresholds (1.2-1.5 deg) let its slow phases pass as static:
    +0.5-0.9 cm of centre error on it -- with the (rvec, tvec) filter; since the centre-state filter, 2 deg
    leaves every moving camera's figures unchanged and keeps people5's static camera pooled: 5 seeds,
    blocking refits, its median centre error 5.0 -> 3.8 cm; 2.5 deg: people20's hand-held camera
    8.3 -> 8.6 cm). static_drift_sigmas: the drift limits widen to this many standard
    errors of the fitted drift (from the poses' scatter about the linear fit), so a static camera seeing
    few people, whose per-frame poses scatter by metres and degrees, still pools (people2's static
    camera: static 0 -> 38 % of its frames at 2 sigmas, 5-seed median centre error 29 -> 21 cm with the pool
    kept through filter resets it explains, :meth:`StaticPool.consistent`); 0 = the fixed limits only.
    5 seeds, blocking refits, 2 -> 3 sigmas: static centre people2 20.5 -> 17.1, people5 5.4 -> 5.1, blackout
    8.8 -> 5.1, no_K 15.7 -> 14.7 cm, a hand-held camera's centre 10.2 -> 10.6 cm (its slow phases pool);
    4 sigmas: 16.8 / 4.7 / 5.1 / 14.4 cm static, hand-held 11.0 cm.
    pool_keep_offset_s / pool_keep_focal: a refit that moves the clock
    offset by less than this (s) and the focal length by less than this fraction keeps the pooled frames
    (their poses stay valid to ~1-4 cm: joints move ~1.4 cm per 10 ms at walking speed, in different
    directions for different people; the refits' own scatter is 5-15 ms / 0.5-2%, so tighter thresholds
    cleared the pool at nearly every refit: 5 benchmark seeds, static centre 7.6 -> 5.8 cm on people5,
    6.1 -> 3.7 on offset, 9.3 -> 7.7 on blackout with 30 ms / 0.5% instead of 5 ms / 0.1%, and a 5 s
    window instead of 3 s).
    pool_focal / pool_focal_sigma: a camera without K also pushes each frame's (rvec, tvec, f) information
    and cost gradient, and its pool solves for the focal length with the pose (one Gauss-Newton step on
    the sum of the frames' quadratic costs, :class:`StaticPool`); once the pooled focal length is known to
    ``pool_focal_sigma`` (relative, 1 sigma) and at least as well as the refits' fused prior, it becomes the
    estimate and the prior. Benchmark no_K, 20 seeds, blocking refits: median static-centre error 10.4 ->
    5.7 cm (seed 0: 7.6 -> 3.2 cm, focal error 1.21 -> 0.51 %), accuracy unchanged; with ``static_window_s``
    8 instead of 5, 4.6 cm (the refits see 15 frames, the pool every frame of the window).
    pool_focal_rules: while the pool holds the focal length, a finished refit takes the clock offset only
    (its frames are among the pool's: no new focal information, and its focal move -- 0.6 % on no_K seed 0
    at 3 s, against the pool's 0.34 % sigma -- would clear the pool). 20 seeds, time-sliced refits: no_K
    static centre 5.0-5.2 -> 4.6 cm, people10 98.63 -> 98.72 %; blocking, without the gate below: people10
    seed 13 95.9 -> 94.8 % (with it: unchanged).
    pool_focal_gate: the refit's focal length still wins when the pool's is uncertain (sigma over
    ``pool_focal_sigma``) or the refit's lies beyond this many of the pool's sigmas: a pool built from frames fitted 50 % long (no_K seed 1
    without the acquisition's focal search) put f 10 % short, sigma 2.8 %, where the refit found +1.1 %.
    extrapolation_tau_s: a camera frame past the newest LiDAR sweep (horizon h on the LiDAR clock, 0-100 ms
    at 10 Hz) is matched against joints extrapolated at constant velocity, whose error grows with h: its
    pose measurement's variance (pose filter and static pool) is multiplied by 1 + (h / tau)^2 (0 = off).
    20 seeds, blocking refits, tau 50 ms against off: mean accuracy 99.168 -> 99.178 %, false 0.362 ->
    0.348 % (people2 98.07 -> 98.94, people10 98.67 -> 98.63, people20 98.85 -> 98.79 %); moving-camera
    centre medians 0.4-1.1 cm lower on every scene (people2 33.3 -> 30.5, people5 9.2 -> 8.1, people20 8.2
    -> 7.6, blackout 11.0 -> 10.2 cm), static ones 0.03-2 cm lower (people2 9.6 -> 7.6, blackout 4.5 -> 4.0
    cm), rotation 0-0.28 deg lower. tau 76 ms: people2 98.77 %, 35 ms: people2 static 11.3 cm.
    pool_keep_relock: a static camera that is lost keeps its pool, and a re-lock on the pose it held (see
    relock_s) resumes it (benchmark, blocking refits: blackout seed 0 static centre 8.5 -> 7.3 cm, seeds 1-4
    within 0.1 cm).
    refit_budget_ms: the clock-offset / focal refits while tracking (a bounded 1-D search, 30-250 ms of
    work) run time-sliced: each :meth:`CameraMatcher.process` call advances a running refit by at most
    about this many milliseconds (wall clock; one step -- one window frame's LM pose at one candidate
    offset / focal, ~0.2-0.6 ms -- is always done, and a step is never interrupted), over a snapshot of the
    window and of the LiDAR history taken when the refit started; the result is applied when the search
    ends. 0 or None: run every refit to completion in the frame that starts it (the blocking behaviour;
    offline use, tests). The refit at (re-)acquisition always runs to completion (tracking needs its offset
    and focal length). refit_early_frames / refit_early_budget_ms: the refits scheduled within this many
    tracked frames of an acquisition (at 10, 20, 40: they correct the rough estimate from the few frames of
    an acquisition) get this budget instead; 0 = they run to completion (the default: sliced, a rough focal
    length tracked a second longer sent the next searches astray on some benchmark seeds).
    refit_local_focal: once the focal length has been estimated, the coarse refits (40 tracked frames after
    an acquisition, and re-acquisitions) search it locally (Brent within +-16%) instead of over the whole
    ``focal_range`` grid, which can pick a far minimum when the offset is still poor (benchmark, 5 seeds:
    no_K accuracy 95.1 -> 97.2%, focal error 6.9 -> 5.3%; a 10-person camera once went to 2.7x the focal
    length with the grid). focal_walk_steps / focal_walk_after: a local focal search whose minimum sits on
    a bound of its window walks on downhill by up to this many 0.3 (log) steps, within ``focal_range``, in
    the refits scheduled from this many tracked frames on (earlier ones may still fit wrong matches: from
    the second refit on, a follow camera acquired on 2 wrong people walked to 3.7x its focal length). An
    acquisition 60 % off then converges in one refit instead of creeping by 16 % per refit (benchmark,
    5 seeds, blocking refits: no_K seed 1 92.3 -> 95.8 %, every other scene and seed identical).
    calib_joint_static: the refits of a camera the static pool holds static fit one pose to all their frames
    instead of one per frame (benchmark, 5 seeds, blocking refits: no_K static centre 14.7 -> 9.6 cm, rotation
    0.93 -> 0.74 deg; clock offset error people5 10 -> 6, people2 13 -> 6, people20 15 -> 12 ms; accuracy
    99.12 -> 99.09 %, all of it no_K seed 1, a camera acquired with its focal length 67 % off).
    acquire_focal_search / acquire_focal_steps / acquire_focal_ratio: a camera without K, at its first
    acquisition, runs OptMatch on the acquisition frame under this many focal lengths spread (log) over
    ``focal_range`` and takes the one whose best assignment costs less than this fraction of the current
    guess's, with its pose, before the pairs are committed: under the guess sqrt(w^2 + h^2) (up to 1.9x a
    phone's focal length) a LiDAR person the camera does not see can project onto a detected neighbour,
    and the wrong pair then holds every refit's focal length far off (benchmark no_K seed 1: +60 % for
    5 s; with the search 1.4 % off by 0.5 s, scene accuracy 91.7 -> 98.6 %, 5-seed mean 99.09 -> 99.21 %,
    every other scene identical). Cost: 9 extra OptMatch calls once per camera (~5 ms each at 6 people).
    acquire_retries: a camera without K whose focal length no refit has estimated yet drops an acquisition
    whose pose matches, under the tight gate, fewer than half of the usable people in view, and searches
    again -- at most this many times (then it commits anyway; 0 = off): under a guessed focal length a wrong
    pairing of few people fits as well as the right one (benchmark people10 seed 2, the follow camera 43 %
    long: 1 of 3 people matched, wrongly). 20 seeds, blocking refits: people10 98.25 -> 98.47 %, the mean
    98.99 -> 99.03 %, false matches 0.418 -> 0.400 %, every other scene identical.
    focal_prior / focal_prior_decay / focal_prior_settle: a camera without K fuses its refits' focal lengths
    instead of taking each window's alone. Each refit's focal search minimises its window's objective plus
    a quadratic prior: the fused log focal length with its information (inverse variance), and adds its own
    window's information (chi^2 curvature / 2 = n c'' / (2 c) at its minimum, c the mean squared error over
    n joints). The information is multiplied by ``focal_prior_decay`` per refit (windows overlap, and a
    camera may zoom). A refit that moves the focal length beyond the prior's 2 sigma (without information:
    by more than ``focal_prior_settle``, log units) is still converging from a poor start and keeps no
    information, so the next refit searches freely. Why: with 2-3 people in view, a moving camera's window
    objective is nearly flat in the focal length -- even with the true matches and clock the truth and
    +20 % differ by 1-2 % of cost -- and one refit walked from +13.5 % to +106 % (ten_people_4cams seed 9).
    Benchmark, 20 seeds, blocking refits: people10 98.04 -> 98.35 %, no_K 99.51 -> 99.48 %, all scenes
    98.89 -> 98.95 %; people10 seeds with a median focal error > 3 %: 8 -> 5 of 20. The price: windows that
    agree on a wrong focal length (a wrong pair held them there) lock it in -- the walk test's camera, with
    the acquisition's focal search off, stays 53 % off instead of walking to 0.5 %.
    offset_prior / offset_prior_decay / offset_prior_step_s: the clock offset is fused over refits the same
    way: the local offset searches minimise the window's objective plus a quadratic prior at the fused offset
    (information from the chi^2 curvature at +-offset_prior_step_s s), decayed per refit (a clock may drift;
    refits come every ~30 s in the steady state). A refit that moves the offset beyond the prior's 2 sigma (at
    least 20 ms: an alias fixed by a coarse re-search), or runs while a camera without K has no settled focal
    length (its offset then is biased by the wrong focal length: no_K seed 1 +17 ms held while the focal
    length converged from -47 %), keeps no information. Benchmark, 20 seeds, blocking refits: clock offset
    error median / max over seeds people5 7 / 39 -> 4 / 10, people10 21 / 98 -> 12 / 98, people20 19 / 34 ->
    8 / 27, sync_crowd 13 / 22 -> 6 / 10, offset 11 / 29 -> 6 / 15, no_K 9 / 30 -> 8 / 14 ms; accuracy 99.134 ->
    99.167 %, false matches 0.376 -> 0.363 % (people2 98.19 -> 98.07 %, blackout 99.61 -> 99.54 %, the other
    scenes up to +0.1).
    degrade_static_near: the full search of a degraded frame does not move a camera the pool holds static to a
    pose over ``guard_near_deg`` from its pooled one unless that pose explains more than half of the usable
    detections (people2 seed 5: two people crossing, neither matched for two frames, and the search found the
    mirrored camera 176 deg off fitting one of them; 0.6 s of wrong poses. Benchmark, 20 seeds, blocking:
    people2 97.98 -> 98.19 %, that seed 86.9 -> 91.2 %, nothing else changed).
    reacquire_single_near / reacquire_single_deg / reacquire_single_m: within ``relock_s`` of a loss, an
    acquisition from a single (LiDAR person, camera person) pair must be within this rotation and camera-centre
    distance of the pose held before the loss; otherwise the search goes on until more people are seen. One
    person fits almost any LiDAR person under some pose (blackout seed 17: the mirrored camera, 162 deg off, for
    1.3 s. Benchmark, 20 seeds, blocking: blackout 98.07 -> 98.08 %, its wrong matches after the blackout
    34 -> 0, worst offset error 101 -> 26 ms, that seed's re-acquisition 0.16 s (wrong) -> 0.96 s; all scenes'
    false matches 0.425 -> 0.418 %).
    offset_jump_check / offset_jump_s / offset_jump_ratio: a coarse refit of a camera whose clock offset was
    already estimated (the re-search 40 tracked frames after an acquisition, a re-acquisition) that lands
    more than ``offset_jump_s`` from the current offset keeps the best offset within 40 ms of the current
    one unless the far one costs less than ``offset_jump_ratio`` times as much. Why: gait is periodic, and
    with few people the objective's aliases are within a percent of each other -- the true offset's cost is
    often no lower -- so 12 of the 17 such jumps over 20 seeds went the wrong way (people2 seed 11: +15 ->
    +267 ms, true 0, scene accuracy 69.8 %); the wrong ones gained 0.1-5 % of cost, the one real alias fix
    12 % (people20 seed 14: +174 -> +10 ms). Benchmark, 20 seeds, blocking: people2 96.35 -> 97.98 %, all
    scenes 98.95 -> 98.98 %; worst offset error people2 279 -> 82, blackout 188 -> 101 ms.
    body_pose: optional learned camera-side estimator (:class:`~freecap_core.bodypose.CameraBodyPose`).
    use_frame_track_ids: use ``CameraKeypoints.track_ids`` when the producer tracks.
    """

    method: str = "P&T&K"
    gate: float = 0.15
    search_gate: float = 0.3
    lambda0: float = 0.1
    n_iter: int = 2
    refine_top: int = 4
    window: int = 10
    min_acquire_frames: int = 4
    min_hit_ratio: float = 0.6
    delta_m2: float = 0.01
    estimate_offset: bool = True
    max_offset_s: float = 0.3
    estimate_focal: bool | None = None
    focal_range: tuple[float, float] = (0.4, 2.5)
    calib_window: int = 90
    calib_frames: int = 15
    lost_after_s: float = 0.5
    degrade_frames: int = 3
    inlier_frac: float = 0.25
    min_joints: int = MIN_POINTS
    accel_rot: float = 2.0
    accel_trans: float = 0.5
    meas_inflation: float = 2.0
    adaptive_min: float = 0.1
    two_pass: bool = True
    two_pass_fit: float = 0.5
    track_min_joints: int = 4
    max_lm_points: int = 80
    track_lm_iterations: int = 2
    hysteresis: float = 0.7
    gate_hysteresis: float = 1.0
    held_s: float = 0.0
    keep_gate: float = 2.0
    keep_min_hits: float = 10.0
    relock_s: float = 10.0
    relock_motion: bool = True
    relock_motion_window_s: float = 1.5
    relock_motion_max_s: float = 3.0
    guard_interval_s: float = 0.2
    guard_min_usable: int = 3
    guard_min_gain: int = 2
    guard_max_cost: float = 0.8
    guard_gate: float = 0.3
    guard_good_s: float = 3.0
    guard_near_deg: float = 15.0
    guard_near_m: float = 1.0
    guard_near_speed: float = 2.0
    guard_same_deg: float = 2.0
    static_window_s: float = 8.0
    static_min_frames: int = 15
    static_min_span_s: float = 0.8
    static_drift_m: float = 0.35
    static_drift_deg: float = 2.0
    static_drift_sigmas: float = 3.0
    filter_centre: bool = True
    calib_joint_static: bool = True
    pool_keep_offset_s: float = 0.03
    pool_keep_focal: float = 5e-3
    pool_focal: bool = True
    pool_focal_sigma: float = 0.02
    pool_focal_rules: bool = True
    pool_focal_gate: float = 5.0
    extrapolation_tau_s: float = 0.05
    pool_keep_relock: bool = True
    acquire_focal_search: bool = True
    acquire_focal_steps: int = 9
    acquire_focal_ratio: float = 0.8
    acquire_retries: int = 2
    refit_budget_ms: float | None = 3.0
    refit_early_frames: int = 40
    refit_early_budget_ms: float | None = 0.0
    refit_local_focal: bool = True
    focal_walk_steps: int = 3
    focal_walk_after: int = 80
    focal_prior: bool = True
    focal_prior_decay: float = 0.8
    focal_prior_settle: float = 0.05
    offset_prior: bool = True
    offset_prior_decay: float = 0.8
    offset_prior_step_s: float = 0.01
    degrade_static_near: bool = True
    reacquire_single_near: bool = True
    reacquire_single_deg: float = 45.0
    reacquire_single_m: float = 4.0
    offset_jump_check: bool = True
    offset_jump_s: float = 0.06
    offset_jump_ratio: float = 0.9
    body_pose: CameraBodyPose | None = None
    body_pose_views: int = 64
    use_frame_track_ids: bool = True
    tracker: Tracker2DConfig = field(default_factory=Tracker2DConfig)
    lidar_horizon_s: float = 4.0
    seed: int = 0

    def __post_init__(self):
        if self.method not in METHODS:
            raise ShapeError(f"MatchingConfig.method: {self.method!r} is not one of {METHODS}")
        if not (0 < self.gate <= 1 and 0 < self.search_gate <= 1):
            raise ShapeError("MatchingConfig: gate and search_gate are normalised costs in (0, 1]")
        if self.window < 1 or self.min_acquire_frames < 1 or self.n_iter < 0 or self.refine_top < 1:
            raise ShapeError("MatchingConfig: window, min_acquire_frames, refine_top >= 1 and n_iter >= 0")
        if not 0 <= self.max_offset_s <= 1.0:
            raise ShapeError("MatchingConfig.max_offset_s: 0-1 s")
        if self.static_window_s < 0 or self.static_drift_m <= 0 or self.static_drift_deg <= 0 \
                or self.static_min_frames < 2:
            raise ShapeError("MatchingConfig: static_window_s >= 0 (0 = off), static_drift_m and static_drift_deg > 0, "
                             "static_min_frames >= 2")
        if self.refit_budget_ms is not None and not (self.refit_budget_ms >= 0 and math.isfinite(self.refit_budget_ms)):
            raise ShapeError("MatchingConfig.refit_budget_ms: milliseconds >= 0 per process() call, or 0 / None = "
                             "run refits to completion")
        if not (self.keep_gate >= 1.0 and self.keep_min_hits >= 0):
            raise ShapeError("MatchingConfig: keep_gate >= 1 (a factor on the gate; 1 = off) and keep_min_hits >= 0")
        if self.acquire_focal_steps < 2 or not (0.0 < self.acquire_focal_ratio <= 1.0) or self.calib_frames < 3:
            raise ShapeError("MatchingConfig: acquire_focal_steps >= 2, 0 < acquire_focal_ratio <= 1, calib_frames >= 3")
        if not (0.0 < self.offset_prior_decay <= 1.0 and self.offset_prior_step_s > 0.0):
            raise ShapeError("MatchingConfig: 0 < offset_prior_decay <= 1 and offset_prior_step_s > 0")
        if self.acquire_retries < 0:
            raise ShapeError("MatchingConfig: acquire_retries >= 0")
        if not (self.relock_motion_window_s >= 0.8 and self.relock_motion_max_s > 0.0):
            raise ShapeError("MatchingConfig: relock_motion_window_s >= 0.8 s (the fit needs 0.8 s of frames) and "
                             "relock_motion_max_s > 0")
        if not (0.0 < self.focal_prior_decay <= 1.0 and self.focal_prior_settle > 0.0):
            raise ShapeError("MatchingConfig: 0 < focal_prior_decay <= 1 and focal_prior_settle > 0")
        if not (self.reacquire_single_deg > 0.0 and self.reacquire_single_m > 0.0):
            raise ShapeError("MatchingConfig: reacquire_single_deg and reacquire_single_m > 0")
        if not (self.offset_jump_s > 0.0 and 0.0 < self.offset_jump_ratio <= 1.0):
            raise ShapeError("MatchingConfig: offset_jump_s > 0 and 0 < offset_jump_ratio <= 1")
        if not (self.guard_interval_s >= 0 and self.guard_min_usable >= 2 and self.guard_min_gain >= 1
                and 0 < self.guard_max_cost <= 1 and 0 < self.guard_gate <= 1 and self.guard_good_s >= 0
                and self.guard_near_deg >= 0 and self.guard_same_deg >= 0
                and self.guard_near_m >= 0 and self.guard_near_speed >= 0):
            raise ShapeError("MatchingConfig: guard_interval_s >= 0 s (0 = off), guard_min_usable >= 2, guard_min_gain "
                             ">= 1, guard_max_cost and guard_gate in (0, 1], guard_good_s, guard_near_deg and "
                             "guard_same_deg >= 0, guard_near_m and guard_near_speed >= 0")
        lo, hi = self.focal_range
        if not 0 < lo < 1 < hi:
            raise ShapeError("MatchingConfig.focal_range: (lo, hi) with 0 < lo < 1 < hi")


@dataclass(frozen=True)
class MatcherState:
    """A small summary of one camera's matcher for /status.

    status: the last frame's status; clock_offset_s; focal_px (fx as estimated, or as reported by
    the camera); reproj_err_px
    of the last frame; matched: number of matched people in the last frame; frames: camera
    frames processed; searches: full proposal searches run; acquisitions: times a pose was
    (re-)acquired; refits: clock/focal refits started; refit_running: one is in progress (time-sliced);
    refit_steps: refit steps done in all (one step = one window frame's LM pose at one candidate value);
    refit_steps_last: steps done during the last :meth:`CameraMatcher.process` call.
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

    def as_dict(self) -> dict:
        return dict(self.__dict__)


# ----------------------------------------------------------------------------- helpers


def person_sizes(x2: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """2D person size (D,) px: diagonal of the box of its weighted keypoints (at least 10 px)."""
    if len(x2) == 0:
        return np.zeros(0)
    m = (w2 > 0)[..., None]
    d = np.where(m, x2, -np.inf).max(1) - np.where(m, x2, np.inf).min(1)
    d = np.where(np.isfinite(d), d, 0.0)  # no weighted keypoint: -inf - inf
    return np.maximum(np.sqrt((d * d).sum(-1)), 10.0)


def reprojection_costs(proj: np.ndarray, w3: np.ndarray, x2: np.ndarray, w2: np.ndarray, size: np.ndarray,
                       min_joints: int = MIN_POINTS, *, return_dist: bool = False):
    """Normalised re-projection cost of LiDAR people against camera people under N poses.

    proj (N, P, J, 2) projected LiDAR joints px (NaN behind the camera); w3 (P, J); x2 (D, J, 2)
    px; w2 (D, J); size (D,) px -> cost (N, P, D) in [0, 1]: the weighted mean over joints of
    min(distance / size, 1); 1 where fewer than ``min_joints`` joints are seen by both. With
    ``return_dist`` also the normalised per-joint distances (N, P, D, J).
    """
    N, P = proj.shape[:2]
    D = len(x2)
    if N == 0 or P == 0 or D == 0:
        return (np.ones((N, P, D)), np.ones((N, P, D, x2.shape[1] if x2.ndim == 3 else NUM_PCM))) if return_dist \
            else np.ones((N, P, D))
    W, sw, ok = _pair_weights(w3, w2, min_joints)
    d = _joint_dist(proj[..., 0], proj[..., 1], x2, size)       # (N, P, D, J)
    cost = np.where(ok[None], (d * W).sum(-1) / sw, 1.0)
    return (cost, d) if return_dist else cost


def _pair_weights(w3: np.ndarray, w2: np.ndarray, min_joints: int):
    """Joint weights of every (LiDAR person, camera person) pair: W (P, D, J) = w3 w2, their sum
    sw (P, D) (at least 1e-12) and ok (P, D): at least ``min_joints`` joints seen by both."""
    W = w3[:, None, :] * w2[None]
    ok = ((w3[:, None, :] > 0) & (w2[None] > 0)).sum(-1) >= min_joints
    return W, np.maximum(W.sum(-1), 1e-12), ok


def _joint_dist(u: np.ndarray, v: np.ndarray, x2: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Normalised joint distances min(|proj - x| / size, 1) (..., P, D, J) of projected LiDAR joints
    u, v (..., P, J) px (NaN behind the camera: distance 1) against camera people x2 (D, J, 2) px of
    sizes (D,) px."""
    du = u[..., :, None, :] - x2[:, :, 0]
    dv = v[..., :, None, :] - x2[:, :, 1]
    d = np.sqrt(du * du + dv * dv)
    d /= size[:, None]
    return np.fmin(d, 1.0)  # fmin: NaN (behind the camera) -> 1


def _project_uv(X3: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """LiDAR joints X3 (P, J, 3) m under N poses R (N, 3, 3), t (N, 3) -> pixels u, v (N, P, J)
    (NaN behind the camera). The batched projection of the proposal search and of tracking."""
    P, J = X3.shape[:2]
    pc = np.matmul(X3.reshape(1, P * J, 3), R.transpose(0, 2, 1))
    pc += t[:, None, :]
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = 1.0 / np.where(z > 1e-3, z, np.nan)
    u = pc[..., 0] * iz
    u *= K[0, 0]
    u += K[0, 2]
    v = pc[..., 1] * iz
    v *= K[1, 1]
    v += K[1, 2]
    return u.reshape(-1, P, J), v.reshape(-1, P, J)


def assign(cost: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Hungarian assignment on a (P, D) cost with gating -> (rows, cols, total).

    Pairs at or above ``gate`` are left unmatched; the total charges ``gate`` for every camera
    person left unmatched, so totals of different proposals for the same frame compare.
    """
    P, D = cost.shape
    if P == 0 or D == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), gate * D
    c = np.minimum(cost, gate)
    r, k = linear_sum_assignment(c)
    keep = cost[r, k] < gate
    total = float(c[r, k].sum() + gate * (D - len(r)))
    return r[keep].astype(np.int64), k[keep].astype(np.int64), total


def _gather(X3, w3, x2, w2, rows, cols, mask=None):
    """Pooled correspondences of matched pairs: (X (N, 3), x (N, 2))."""
    if len(rows) == 0:
        return np.zeros((0, 3)), np.zeros((0, 2))
    m = (w3[rows] > 0) & (w2[cols] > 0)
    if mask is not None:
        m &= mask
    return np.ascontiguousarray(X3[rows][m]), np.ascontiguousarray(x2[cols][m])


class PoseFilter:
    """Constant-velocity Kalman filter on the camera pose (rvec, tvec) (6,) with velocity (6,).

    Measurements come with their covariance (6, 6) from the LM fit. A measurement whose
    normalised innovation is implausible (the camera jerked) resets the filter onto it, so a
    hand-held camera is followed without lag; a static camera's poses are averaged over time.
    """

    def __init__(self, accel_rot: float, accel_trans: float, adaptive_min: float = 1.0, centre: bool = False):
        self.q = np.array([accel_rot] * 3 + [accel_trans] * 3)
        self.centre = bool(centre)
        self.adaptive_min = float(adaptive_min)
        self.scale = 1.0
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t: float | None = None
        self._fq = None  # ((dt, scale), F, Q) of the last prediction
        self.resets = 0  # times the filter jumped onto a measurement (implausible innovation)

    def reset(self):
        self.x = self.P = self.t = None
        self.scale = 1.0

    @property
    def ready(self) -> bool:
        return self.x is not None

    def _to_state(self, z, S, R=None):
        """Measurement (rvec, tvec) with covariance S (6, 6) -> the state's coordinates: (rvec, camera centre
        in world metres) and the propagated covariance when ``centre``, else unchanged. R: rodrigues(rvec)
        when the caller has it."""
        if not self.centre:
            return z, S
        r = z[:3]
        if R is None:
            R = rodrigues(r)
        c = -R.T @ z[3:6]
        # dc/dr = [c]x Jr(r) (Jr the right Jacobian of SO(3)), dc/dt = -R^T
        th2 = float(r @ r)
        W = skew(r)
        if th2 < 1e-12:
            Jr = _EYE3 - 0.5 * W
        else:
            th = math.sqrt(th2)
            Jr = _EYE3 - ((1 - math.cos(th)) / th2) * W + ((th - math.sin(th)) / (th2 * th)) * (W @ W)
        J = np.zeros((6, 6))
        J[0, 0] = J[1, 1] = J[2, 2] = 1.0
        J[3:, :3] = skew(c) @ Jr
        J[3:, 3:] = -R.T
        return np.concatenate([r, c]), J @ S @ J.T

    def _to_pose_vec(self, x) -> np.ndarray:
        """State x (>= 6,) -> (rvec, tvec) (6,)."""
        if not self.centre:
            return x[:6].copy()
        return np.concatenate([x[:3], -rodrigues(x[:3]) @ x[3:6]])

    def pose(self, x=None) -> tuple[np.ndarray, np.ndarray]:
        """(R world->camera (3, 3), tvec (3,) m) of the state x (12,) (default: the current state)."""
        v = self._to_pose_vec(self.x if x is None else x)
        return rodrigues(v[:3]), v[3:6]

    def init(self, t, z, S, R=None):
        z, S = self._to_state(z, S, R)
        self.x = np.concatenate([z, np.zeros(6)])
        self.P = np.zeros((12, 12))
        self.P[:6, :6] = S
        self.P[6:, 6:] = np.diag(np.array([0.5] * 3 + [2.0] * 3) ** 2)
        self.t = float(t)

    def predict(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Predicted pose at t -> (x (12,), P (12, 12)), without committing."""
        dt = max(0.0, float(t) - self.t)
        key = (dt, self.scale)
        if self._fq is None or self._fq[0] != key:  # camera frames come at a steady rate: dt repeats
            F = np.eye(12)
            F[:6, 6:] = dt * np.eye(6)
            q = self.q * self.scale
            Q = np.zeros((12, 12))
            i6 = np.arange(6)
            Q[i6, i6] = q * dt ** 3 / 3
            Q[i6, i6 + 6] = Q[i6 + 6, i6] = q * dt ** 2 / 2
            Q[i6 + 6, i6 + 6] = q * dt
            self._fq = (key, F, Q)
        _, F, Q = self._fq
        return F @ self.x, F @ self.P @ F.T + Q

    def update(self, t, z, S, prediction=None, R=None) -> np.ndarray:
        x, P = self.predict(t) if prediction is None else prediction
        z, S = self._to_state(z.copy(), S, R)
        # rvec is a chart: keep the measurement on the same branch as the prediction
        y = z - x[:6]
        H_P = P[:6]
        Sy = P[:6, :6] + S
        try:
            Z = np.linalg.solve(Sy, np.concatenate([y[:, None], H_P], axis=1))  # one factorisation
            nis = float(y @ Z[:, 0])
            K = Z[:, 1:].T
        except np.linalg.LinAlgError:
            nis = np.inf
        # adaptive process noise: consistent innovations (a steady camera) shrink it towards
        # ``adaptive_min`` so that poses average over time; surprising ones restore it at once
        if np.isfinite(nis) and nis > 12.6:  # chi^2(6) 95%
            self.scale = min(1.0, self.scale * 8.0)
        else:
            self.scale = max(self.adaptive_min, self.scale * 0.85)
        if not np.isfinite(nis) or nis > 40.0:
            self.resets += 1
            dt = max(1e-3, float(t) - self.t)
            vel = (z - self.x[:6]) / dt if nis < 400.0 else np.zeros(6)
            self.x = np.concatenate([z, vel])
            self.P = np.zeros((12, 12))
            self.P[:6, :6] = S
            self.P[6:, 6:] = np.diag(np.array([0.5] * 3 + [2.0] * 3) ** 2)
        else:
            self.x = x + K @ y
            self.P = P - K @ H_P
        self.t = float(t)
        return self._to_pose_vec(self.x)


class StaticPool:
    """Per-frame pose measurements of the last ``window_s`` seconds and the pooled pose of a static camera.

    Every tracked frame pushes its LM pose z = (rvec, tvec) (6,) with its information H (6, 6) =
    J^T J / sigma^2 (the inverse of the LM covariance) and its geometry g = (R row 0, R row 2, camera
    centre) (9,). When a linear fit of g over the window shows no drift (centre < ``drift_m``, axes <
    ``drift_rad`` over the window), the camera is static and :meth:`push` returns the pooled pose: the
    H-weighted mean of the window's z (to first order the Gauss-Newton solution over every matched
    joint of every frame), with one Huber re-weighting of frames whose Mahalanobis distance to the
    mean is implausible. Otherwise None (the caller keeps its filtered pose). Fixed-size ring
    buffers; the test and the pooled solve run every ``every`` frames (~150 us each on the shared
    2-core machine), in between the last answer is returned (a static camera's pooled pose moves by
    far less than its noise in a few frames).
    """

    def __init__(self, window_s: float, min_frames: int, min_span_s: float, drift_m: float, drift_rad: float,
                 capacity: int = 256, every: int = 8, drift_sigmas: float = 0.0):
        self.window_s, self.min_frames, self.min_span_s = float(window_s), int(min_frames), float(min_span_s)
        self.drift_m, self.drift_rad = float(drift_m), float(drift_rad)
        self.drift_sigmas = float(drift_sigmas)
        self.cap = int(capacity)
        self.t = np.full(self.cap, -np.inf)
        self.z = np.zeros((self.cap, 6))
        self.H = np.zeros((self.cap, 6, 6))
        self.g = np.zeros((self.cap, 9))
        self.k = 0
        self.static = False
        self.every = int(every)
        self._last: np.ndarray | None = None
        self.last_drift = (float("nan"), float("nan"))
        # a camera without K: each frame's focal length f0 (px), the (rvec, tvec, f) information H7 (7, 7) and
        # cost gradient g7 (7,) at (z, f0); with them the pooled solve also gives the focal length
        self.f0 = np.zeros(self.cap)
        self.H7 = np.zeros((self.cap, 7, 7))
        self.g7 = np.zeros((self.cap, 7))
        self.has_f = np.zeros(self.cap, bool)
        self.focal: tuple[float, float] | None = None  # pooled (f px, information 1 / px^2) while static

    def clear(self):
        self.t[:] = -np.inf
        self.k = 0
        self.static = False
        self._last = None
        self.focal = None

    def consistent(self, z: np.ndarray, S: np.ndarray, max_d2: float = 40.0) -> bool:
        """Whether a static camera's pooled pose explains the measurement z (6,) of covariance S (6, 6).

        The pose filter resets on an implausible innovation (the camera jerked); its prediction is far
        more confident than the per-frame fit, so a static camera's noisier frames (few people) reset it
        too. Such a frame, within ``max_d2`` (the filter's reset threshold) of the pooled pose, keeps the
        pool."""
        if not self.static or self._last is None:
            return False
        r = z - self._last
        r[:3] = _same_branch(z[:3], self._last[:3]) - self._last[:3]
        try:
            return float(r @ np.linalg.solve(S, r)) < max_d2
        except np.linalg.LinAlgError:
            return False

    def push(self, t: float, z: np.ndarray, H: np.ndarray, R: np.ndarray, tvec: np.ndarray,
             focal: tuple[float, np.ndarray, np.ndarray] | None = None) -> np.ndarray | None:
        """Add one frame's measurement; -> pooled z (6,) when the camera is static, else None.

        ``focal`` (f0 px, H7 (7, 7), g7 (7,)): the frame's focal length and the information and gradient of its
        re-projection cost in (rvec, tvec, f) at (z, f0). When every frame of the window has them, the pooled
        solve is one Gauss-Newton step on the sum of the frames' quadratic costs -- the camera's focal length
        from every pooled joint of every frame (:attr:`focal`), and its pose at that focal length."""
        if self.k and self.t[(self.k - 1) % self.cap] == t:
            self.k -= 1  # the same frame again (refined after a refit): replace it
        i = self.k % self.cap
        self.k += 1
        self.t[i] = t
        self.z[i] = z
        self.H[i] = H
        self.has_f[i] = focal is not None
        if focal is not None:
            self.f0[i], self.H7[i], self.g7[i] = focal
        g = self.g[i]
        g[0:3] = R[0]
        g[3:6] = R[2]
        g[6:9] = -R.T @ tvec
        if self.k % self.every and self._last is not None:
            return self._last.copy() if self.static else None  # re-solved every ``every`` frames (speed)
        self._last = self._solve(t)
        return None if self._last is None else self._last.copy()

    def _solve(self, t: float) -> np.ndarray | None:
        sel = self.t >= t - self.window_s
        n = int(sel.sum())
        self.static = False
        if n < self.min_frames:
            return None
        ts = self.t[sel]
        span = float(ts.max() - ts.min())
        if span < self.min_span_s:
            return None
        tau = ts - ts.mean()
        G = self.g[sel]
        slope = tau @ (G - G.mean(0)) / float(tau @ tau)  # (9,) per second
        drift = slope * span
        dc2 = float(drift[6:9] @ drift[6:9])
        dr2 = max(float(drift[0:3] @ drift[0:3]), float(drift[3:6] @ drift[3:6]))
        self.last_drift = (dc2, dr2)  # squared centre (m^2) and axis (rad^2) drift over the window
        lim_c2, lim_r2 = self.drift_m ** 2, self.drift_rad ** 2
        if self.drift_sigmas > 0 and (dc2 > lim_c2 or dr2 > lim_r2):
            # few people: per-frame poses are noisy and so is the fitted drift; the limits widen to
            # drift_sigmas x the drift's standard error (from the scatter about the linear fit)
            res = G - G.mean(0) - tau[:, None] * slope
            se2 = (res * res).sum(0) / max(n - 2, 1) / float(tau @ tau) * span * span  # (9,)
            k2 = self.drift_sigmas ** 2
            lim_c2 = max(lim_c2, k2 * float(se2[6:9].sum()))
            lim_r2 = max(lim_r2, k2 * max(float(se2[0:3].sum()), float(se2[3:6].sum())))
        if dc2 > lim_c2 or dr2 > lim_r2:
            return None
        if self.has_f[sel].all():
            return self._solve_focal(sel)
        self.focal = None
        Z = self.z[sel]
        Hs = self.H[sel]
        HZ = np.matmul(Hs, Z[:, :, None])[:, :, 0]
        try:
            zbar = np.linalg.solve(Hs.sum(0), HZ.sum(0))
            r = Z - zbar
            d2 = (r * np.matmul(Hs, r[:, :, None])[:, :, 0]).sum(1)
            w = np.minimum(1.0, np.sqrt(12.6 / np.maximum(d2, 1e-12)))  # Huber on chi^2(6) 95%
            if (w < 1.0).any():
                zbar = np.linalg.solve(np.tensordot(w, Hs, axes=1), w @ HZ)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(zbar)):
            return None
        self.static = True
        return zbar

    def _solve_focal(self, sel: np.ndarray) -> np.ndarray | None:
        """The pooled (rvec, tvec, f) minimising the sum of the window frames' quadratic costs, with one Huber
        re-weighting of frames whose own optimum is implausibly far from it -> pooled z (6,); sets :attr:`focal`."""
        self.focal = None
        th = np.concatenate([self.z[sel], self.f0[sel][:, None]], axis=1)  # (n, 7) expansion points
        H7, g7 = self.H7[sel], self.g7[sel]
        b = np.matmul(H7, th[:, :, None])[:, :, 0] - g7  # sum_i H_i (theta - th_i) + g_i = 0
        try:
            Hsum = H7.sum(0)
            theta = np.linalg.solve(Hsum, b.sum(0))
            opt = th - np.linalg.solve(H7, g7[:, :, None])[:, :, 0]  # each frame's own optimum
            r = theta - opt
            d2 = (r * np.matmul(H7, r[:, :, None])[:, :, 0]).sum(1)
            w = np.minimum(1.0, np.sqrt(14.07 / np.maximum(d2, 1e-12)))  # Huber on chi^2(7) 95%
            if (w < 1.0).any():
                Hsum = np.tensordot(w, H7, axes=1)
                theta = np.linalg.solve(Hsum, w @ b)
            var_f = float(np.linalg.inv(Hsum)[6, 6])
        except np.linalg.LinAlgError:
            return None
        if not (np.all(np.isfinite(theta)) and theta[6] > 0 and var_f > 0):
            return None
        self.static = True
        self.focal = (float(theta[6]), 1.0 / var_f)
        return theta[:6].copy()


@dataclass
class _Record:
    """One camera frame kept in the window (camera clock t)."""

    t: float
    tids: np.ndarray
    x2: np.ndarray
    w2: np.ndarray
    size: np.ndarray
    pose: tuple[np.ndarray, np.ndarray] | None = None
    pairs: dict | None = None  # tid -> lidar id matched in this frame


# ----------------------------------------------------------------------------- matcher


class CameraMatcher:
    """Streaming PCM for one camera (module docstring). Never raises from :meth:`process`."""

    def __init__(self, camera_id: str, config: MatchingConfig | None = None):
        self.camera_id = str(camera_id)
        self.config = config or MatchingConfig()
        cfg = self.config
        # the buffer keeps the 15 PCM joints (reduced once per LiDAR frame, then interpolated)
        self._lidar = LidarBuffer(horizon_s=cfg.lidar_horizon_s, max_extrapolation_s=cfg.max_offset_s + 0.2,
                                  reduce=lidar_pcm_joints)
        self._tracker = Tracker2D(cfg.tracker)
        self._ortho = OrthoViewSimilarity(num_views=cfg.body_pose_views)
        self._filter = PoseFilter(cfg.accel_rot, cfg.accel_trans, cfg.adaptive_min, centre=cfg.filter_centre)
        self._pool = StaticPool(cfg.static_window_s, cfg.static_min_frames, cfg.static_min_span_s,
                                cfg.static_drift_m, math.radians(cfg.static_drift_deg),
                                drift_sigmas=cfg.static_drift_sigmas)
        self._pool_resets = 0
        self._pool_pose = None  # the last pooled pose while the camera counts as static
        self._rng = np.random.default_rng(cfg.seed)
        self._offset = 0.0
        self._f_est: float | None = None       # estimated focal (when K is not reported)
        self._f_calibrated = False
        self._o_calibrated = False  # the clock offset comes from a refit
        # (log focal px, information) fused over refits; (0, 0) before the first: no information, and that
        # refit's move from log f = 0 counts as far, so it keeps none (it converges from the guess)
        self._f_prior: tuple[float, float] = (0.0, 0.0)
        self._o_prior: tuple[float, float] = (0.0, 0.0)  # fused clock offset (s) and its information (1 / s^2)
        self._pairs: dict[int, int] = {}         # 2D track id -> LiDAR track id (committed)
        self._hits: dict[tuple[int, int], float] = {}
        self._window: deque[_Record] = deque(maxlen=max(cfg.window, cfg.calib_window))
        self._search_Q: dict[tuple[int, int], list] = {}
        self._search_frames = 0
        self._init_centres: deque = deque(maxlen=cfg.window)
        self._last_good_t: float | None = None
        self._bad_frames = 0
        self._tracked_frames = 0
        self._next_calib = 0
        self._status = "searching"
        self._last_err = float("nan")
        self._last_matched = 0
        self._frames = 0
        self._searches = 0
        self._acquisitions = 0
        self._acquire_retries = 0
        self._last_t: float | None = None
        self._calib_iters = 10
        self._prev_matched = 0
        self._refits = 0
        self._last_fx = float("nan")
        self._prediction = None
        self._tid_seen: dict[int, float] = {}
        self._coarse_refit_at = 40
        self._refit: _Refit | None = None  # the time-sliced refit in progress
        self._refit_steps = 0
        self._refit_steps_last = 0
        self._clock = time.perf_counter  # the refit budget's clock (s); tests replace it
        self._pw_cache = None
        self._last_gate_cost = np.ones((0, 0))  # gate-test costs (P, D) of the last _assign_tracked
        self._lost_pose = None  # (R, t, t_last_good) of the pose before the last loss
        self._lost_state = None  # (filter state (12,), its time s) at the last loss
        self._state_hist: deque = deque(maxlen=64)  # (t, filter state (6,)) of the last tracked frames
        self._guard_t = -np.inf  # camera time of the last few-people guard search
        self._good_pose = None  # the last tracked pose that explained most usable detections
        self._guard_counts = {"fired": 0, "switched": 0}
        self._guard_armed = True  # the guard may fire at once (the last frame was good)

    # ------------------------------------------------------------------ public API
    def add_lidar(self, frame: LidarPersons) -> None:
        """Feed one LiDAR persons frame (LiDAR clock). Frames must come in time order."""
        try:
            self._lidar.push(frame.t, frame.track_ids, frame.joints, frame.confidence)
        except Exception as exc:  # never let a bad frame break the matcher
            log.warning("camera %s: LiDAR frame %s ignored (%s)", self.camera_id, getattr(frame, "seq", "?"), exc)

    @property
    def state(self) -> MatcherState:
        return MatcherState(
            camera_id=self.camera_id, status=self._status, clock_offset_s=float(self._offset),
            focal_px=float(self._f_est) if self._f_est is not None else float(self._last_fx),
            reproj_err_px=float(self._last_err), matched=int(self._last_matched), frames=self._frames,
            searches=self._searches, acquisitions=self._acquisitions, focal_estimated=self._f_calibrated,
            refits=self._refits, refit_running=self._refit is not None, refit_steps=self._refit_steps,
            refit_steps_last=self._refit_steps_last,
        )

    @property
    def clock_offset_s(self) -> float:
        return float(self._offset)

    def reset(self) -> None:
        """Forget everything but the LiDAR buffer (e.g. the camera was restarted)."""
        lidar = self._lidar
        self.__init__(self.camera_id, self.config)
        self._lidar = lidar

    def process(self, frame: CameraKeypoints) -> CameraEstimate:
        """Match one camera frame and estimate the camera pose. Never raises.

        Returns a :class:`~freecap_core.frames.CameraEstimate`: matches (LiDAR track id, detection
        index), their confidence and 2D track ids, the pose (None unless status is "ok" or
        "tracking"), K as estimated, the clock offset, the median re-projection error (px) and
        the inlier count. Bad input (no LiDAR yet, empty frame, NaN keypoints, too few points)
        gives status "no_solution" / "searching" / "lost" and no pose.
        """
        self._frames += 1
        self._refit_steps_last = 0
        try:
            return self._process(frame)
        except Exception as exc:  # the contract: a clear "no solution", never an exception escaping
            log.exception("camera %s: frame %s failed: %s", self.camera_id, getattr(frame, "seq", "?"), exc)
            self._status = "no_solution"
            return self._estimate(frame, self._K_for(frame), status="no_solution")

    # ------------------------------------------------------------------ plumbing
    def _K_for(self, frame: CameraKeypoints) -> np.ndarray:
        if frame.K is not None and not self._estimate_focal(frame):
            return np.asarray(frame.K, float)
        w, h = frame.image_size
        if self._f_est is None:
            self._f_est = float(math.hypot(w, h)) if frame.K is None else float(frame.K[0, 0])
        cx, cy = (w / 2.0 - 0.5, h / 2.0 - 0.5) if frame.K is None else (frame.K[0, 2], frame.K[1, 2])
        return np.array([[self._f_est, 0.0, cx], [0.0, self._f_est, cy], [0.0, 0.0, 1.0]])

    def _estimate_focal(self, frame) -> bool:
        ef = self.config.estimate_focal
        return (frame.K is None) if ef is None else bool(ef)

    def _estimate(self, frame, K, *, status, rows=None, cols=None, lids=None, tids=None, costs=None, pose=None,
                  err=float("nan"), inliers=0) -> CameraEstimate:
        if rows is None or len(rows) == 0:
            matches = np.zeros((0, 2), np.int64)
            conf = np.zeros(0)
            ctids = np.zeros(0, np.int64)
        else:
            matches = np.stack([lids[rows], cols], axis=1).astype(np.int64)
            gate = self.config.gate if self.config.method == "P&T&K" else self.config.search_gate
            conf = np.clip(1.0 - np.asarray(costs, float) / gate, 0.0, 1.0) if costs is not None else np.ones(len(rows))
            if self.config.method == "P&T&K" and tids is not None:
                hits = self._hits
                h = np.array([hits.get(k, 0.0) for k in zip(lids[rows].tolist(), tids[cols].tolist())])
                conf = conf * np.minimum(1.0, 0.5 + h / 10.0)
            ctids = tids[cols].astype(np.int64) if tids is not None else np.full(len(rows), -1, np.int64)
        R = t = None
        if pose is not None:
            R, t = pose
        self._status = status
        self._last_fx = float(K[0, 0])
        self._last_err = float(err)
        self._last_matched = len(matches)
        try:
            # the frame's fields were checked when it arrived, the arrays are built above: a pose takes the
            # lighter constructor (it still checks shapes and finiteness)
            build = CameraEstimate.from_own_arrays if R is not None else CameraEstimate
            return build(
                camera_id=frame.camera_id, t=frame.t, t_lidar=frame.t + self._offset, seq=frame.seq, matches=matches,
                match_confidence=conf, cam_track_ids=ctids, R_cam_from_world=R, t_cam_from_world=t, K=K,
                image_size=frame.image_size, clock_offset_s=float(self._offset), reproj_err_px=float(err),
                inliers=int(inliers), status=status)
        except Exception:  # a non-finite pose slipped through: report it as no solution
            return CameraEstimate(
                camera_id=frame.camera_id, t=frame.t, t_lidar=frame.t + self._offset, seq=frame.seq,
                matches=np.zeros((0, 2), np.int64), match_confidence=np.zeros(0), cam_track_ids=np.zeros(0, np.int64),
                R_cam_from_world=None, t_cam_from_world=None, K=np.eye(3) if not np.all(np.isfinite(K)) else K,
                image_size=frame.image_size, clock_offset_s=float(self._offset), status="no_solution")

    def _lidar_at(self, t_cam: float, offset: float | None = None):
        ids, X3, w3 = self._lidar.at(t_cam + (self._offset if offset is None else offset))  # PCM joints
        if X3.shape[1] != NUM_PCM:  # the empty answer of a buffer with nothing in it
            X3, w3 = np.zeros((0, NUM_PCM, 3)), np.zeros((0, NUM_PCM))
        return ids, X3, w3

    # ------------------------------------------------------------------ main step
    def _process(self, frame: CameraKeypoints) -> CameraEstimate:
        cfg = self.config
        if self._last_t is not None and frame.t < self._last_t - 1.0:
            self.reset()  # camera clock jumped back (restart / loop): start over
        self._last_t = frame.t
        K = self._K_for(frame)
        kp, sc = frame.keypoints, frame.scores
        if frame.track_ids is not None and cfg.use_frame_track_ids:
            tids = np.asarray(frame.track_ids, np.int64)
        else:
            tids = self._tracker.update(kp, sc, frame.t)
        for tid in tids.tolist():
            self._tid_seen[tid] = frame.t
        if len(self._tid_seen) > 512:
            self._tid_seen = {k: v for k, v in self._tid_seen.items() if v >= frame.t - 5.0}
        x2, w2 = camera_pcm_keypoints(kp, sc)
        w2 = np.where((tids >= 0)[:, None], w2, 0.0)
        size = person_sizes(x2, w2)
        if len(self._lidar) == 0:
            return self._estimate(frame, K, status="no_solution")
        lids, X3, w3 = self._lidar_at(frame.t)
        rec = _Record(frame.t, tids, x2, w2, size)
        self._window.append(rec)
        m = cfg.method
        if m == "P&T&K":
            if self._filter.ready:
                return self._track(frame, K, rec, lids, X3, w3)
            return self._search(frame, K, rec, lids, X3, w3)
        return self._per_frame(frame, K, rec, lids, X3, w3)

    # ------------------------------------------------------------------ ablations (per frame)
    def _per_frame(self, frame, K, rec, lids, X3, w3):
        cfg = self.config
        x2, w2, size, tids = rec.x2, rec.w2, rec.size, rec.tids
        usable = (w2 > 0).sum(1) >= cfg.min_joints
        if len(lids) == 0 or not usable.any():
            return self._estimate(frame, K, status="no_solution")
        m = cfg.method
        if m in ("P", "P&T"):
            sim = self._bp_sim(X3, w3, x2, w2, K, frame.image_size)
            if m == "P&T":
                rec.pairs = {"sim": sim, "lids": lids}
                sim = self._window_sim(lids, tids, n=cfg.window)
            cost = np.where(usable[None], 1.0 - sim, 1.0)
            rows, cols, _ = assign(cost, 0.5)
            pose, err, inl = self._pose_from_pairs(X3, w3, x2, w2, rows, cols, K)
            return self._estimate(frame, K, status="ok" if pose else "no_solution", rows=rows, cols=cols, lids=lids,
                                  tids=tids, costs=cost[rows, cols] * cfg.search_gate / 0.5, pose=pose, err=err,
                                  inliers=inl)
        if m == "KPs":
            res = self._exhaustive(X3, w3, x2, w2, size, K)
        else:
            bp = None
            if m == "P&K":
                bp = np.where(usable[None], 1.0 - self._bp_sim(X3, w3, x2, w2, K, frame.image_size), 1.0)
            only = [int(self._rng.integers(len(lids)))] if m == "KP" else None
            res = self.opt_match(X3, w3, x2, w2, size, K, bp_cost=bp, gate=cfg.search_gate, only_lidar=only)
        if res is None:
            return self._estimate(frame, K, status="no_solution")
        rows, cols, pose, total, costs = res
        pose2, err, inl = self._pose_from_pairs(X3, w3, x2, w2, rows, cols, K, init=pose)
        return self._estimate(frame, K, status="ok" if pose2 else "no_solution", rows=rows, cols=cols, lids=lids,
                              tids=tids, costs=costs, pose=pose2, err=err, inliers=inl)

    def _bp_sim(self, X3, w3, x2, w2, K, image_size):
        return body_pose_similarity(X3, w3, x2, w2, estimator=self.config.body_pose, K=K, image_size=image_size,
                                    ortho=self._ortho)

    def _window_sim(self, lids, tids, n):
        """Body-pose similarity (P, D) of the current LiDAR tracks and 2D tracks averaged over the last n records."""
        acc = np.zeros((len(lids), len(tids)))
        cnt = np.zeros((len(lids), len(tids)))
        recs = list(self._window)[-n:]
        for r in recs:
            if not r.pairs or "sim" not in r.pairs:
                continue
            rl = r.pairs["lids"]
            li = np.searchsorted(lids, rl)
            lok = (li < len(lids)) & (lids[np.minimum(li, len(lids) - 1)] == rl) if len(lids) else np.zeros(len(rl), bool)
            order = np.argsort(r.tids)
            st = r.tids[order]
            if len(st) == 0:
                continue
            ti = np.searchsorted(st, tids)
            tok = (ti < len(st)) & (st[np.minimum(ti, len(st) - 1)] == tids) & (tids >= 0)
            if not lok.any() or not tok.any():
                continue
            src_t = order[np.minimum(ti, len(st) - 1)]
            sub = r.pairs["sim"][np.ix_(np.flatnonzero(lok), src_t[tok])]
            acc[np.ix_(li[lok], np.flatnonzero(tok))] += sub
            cnt[np.ix_(li[lok], np.flatnonzero(tok))] += 1
        return np.where(cnt > 0, acc / np.maximum(cnt, 1), 0.0)

    # ------------------------------------------------------------------ OptMatch (Alg. 2)
    def opt_match(self, X3, w3, x2, w2, size, K, *, bp_cost=None, gate=None, extra=(), only_lidar=None):
        """One frame's OptMatch -> (rows, cols, (R, t), total, per-pair costs) or None.

        X3 (P, J, 3) m, w3 (P, J): LiDAR PCM joints at the frame's time; x2 (D, J, 2) px, w2 (D, J),
        size (D,) px: camera people; K (3, 3); bp_cost (P, D) body-pose cost (1 - similarity) or
        None. A proposal pose comes from SQPnP on every (LiDAR person, camera person) pair (only
        LiDAR people ``only_lidar`` when given: the KP ablation) plus the poses in ``extra``; all
        LiDAR people are projected under every proposal at once, each proposal is scored by a gated
        Hungarian assignment on re-projection + lambda0 x body-pose cost, and the ``refine_top``
        best are refined ``n_iter`` times (pose from all their matched pairs, re-assign).
        """
        cfg = self.config
        gate = cfg.search_gate if gate is None else gate
        P, D = len(X3), len(x2)
        if P == 0 or D == 0:
            return None
        self._searches += 1
        common = (w3[:, None, :] > 0) & (w2[None] > 0)                # (P, D, J)
        ok_pairs = np.argwhere(common.sum(-1) >= cfg.min_joints)
        if only_lidar is not None:
            ok_pairs = ok_pairs[np.isin(ok_pairs[:, 0], only_lidar)]
        Rs, ts = [], []
        Kc = np.ascontiguousarray(K, np.float64)
        for i, j in ok_pairs.tolist():
            mk = common[i, j]
            pose = solve_sqpnp(X3[i][mk], x2[j][mk], Kc, clean=True)
            if pose is not None:
                Rs.append(pose[0])
                ts.append(pose[1])
        for R, t in extra:
            Rs.append(np.asarray(R, float))
            ts.append(np.asarray(t, float))
        if not Rs:
            return None
        Rs, ts = np.stack(Rs), np.stack(ts)
        bp = 0.0 if bp_cost is None else cfg.lambda0 * bp_cost
        W, sw, okp = _pair_weights(w3, w2, cfg.min_joints)

        def score(R, t):
            u, v = _project_uv(X3, R, t, K)
            d = _joint_dist(u, v, x2, size)                              # (N, P, D, J)
            return np.where(okp[None], (d * W).sum(-1) / sw, 1.0) + bp

        costs = score(Rs, ts)
        results = [assign(c, gate) for c in costs]
        totals = np.array([r[2] for r in results])
        order = np.argsort(totals, kind="stable")[: cfg.refine_top]
        best = None
        for n in order:
            rows, cols, total = results[n]
            R, t = Rs[n], ts[n]
            cand = (rows, cols, (R, t), total, costs[n][rows, cols])
            if best is None or total < best[3]:
                best = cand
            for _ in range(cfg.n_iter):
                if len(rows) == 0:
                    break
                pose = self._fit_pairs(X3, w3, x2, w2, size, rows, cols, K, (R, t))
                if pose is None:
                    break
                R, t = pose
                c = score(R[None], t[None])[0]
                rows, cols, total = assign(c, gate)
                if total < best[3] - 1e-12:
                    best = (rows, cols, (R, t), total, c[rows, cols])
        return best

    def _fit_pairs(self, X3, w3, x2, w2, size, rows, cols, K, init):
        """LM from ``init`` on matched pairs' joints with a trimmed inlier set -> (R, t) or None."""
        X, x = _gather(X3, w3, x2, w2, rows, cols)
        if len(X) < MIN_POINTS:
            return None
        # inliers under the proposal (a loose threshold: the proposal comes from one person), then one LM
        m = (w3[rows] > 0) & (w2[cols] > 0)
        sz = np.broadcast_to(size[cols][:, None], m.shape)[m]
        err = np.linalg.norm(_project(X, *init, K) - x, axis=-1) / sz
        inl = err < 2.0 * self.config.inlier_frac
        if inl.sum() >= MIN_POINTS and not inl.all():
            X, x = np.ascontiguousarray(X[inl]), np.ascontiguousarray(x[inl])
        return refine_lm(*_subsample(X, x, self.config.max_lm_points), K, *init, iterations=6)

    def _exhaustive(self, X3, w3, x2, w2, size, K, limit=20000):
        """KPs ablation: every injective assignment of camera people to LiDAR people, PnP on all of them."""
        cfg = self.config
        P = len(X3)
        usable = np.flatnonzero((w2 > 0).sum(1) >= cfg.min_joints)
        if P == 0 or len(usable) == 0:
            return None
        n = min(P, len(usable))
        best = None
        self._searches += 1
        for count, perm in enumerate(itertools.permutations(range(P), n)):
            if count >= limit:
                break
            rows = np.array(perm, np.int64)
            cols = usable[:n]
            X, x = _gather(X3, w3, x2, w2, rows, cols)
            pose = solve_sqpnp(X, x, K)
            if pose is None:
                continue
            proj = project_points_batch(X3.reshape(-1, 3), pose[0][None], pose[1][None], K).reshape(1, P, NUM_PCM, 2)
            c = reprojection_costs(proj, w3, x2, w2, size, cfg.min_joints)[0]
            r, k, total = assign(c, cfg.search_gate)
            if best is None or total < best[3]:
                best = (r, k, pose, total, c[r, k])
        return best

    def _pose_from_pairs(self, X3, w3, x2, w2, rows, cols, K, init=None):
        """Robust pose (RANSAC + LM on inliers) from all matched pairs -> ((R, t) | None, median err px, inliers)."""
        X, x = _gather(X3, w3, x2, w2, rows, cols)
        if len(X) < MIN_POINTS:
            return None, float("nan"), 0
        thr = self._px_threshold(x2, w2, cols)
        res = solve_pnp_robust(X, x, K, init=init, threshold_px=thr, rng_seed=self.config.seed)
        if not res.ok and init is not None:
            res = solve_pnp_robust(X, x, K, threshold_px=thr, rng_seed=self.config.seed)
        if not res.ok:
            return None, float("nan"), 0
        return (res.R_cam_from_world, res.t_cam_from_world), res.median_err_px, res.num_inliers

    def _px_threshold(self, x2, w2, cols):
        if len(cols) == 0:
            return 8.0
        return float(max(4.0, self.config.inlier_frac * np.median(person_sizes(x2[cols], w2[cols]))))

    # ------------------------------------------------------------------ full method: searching (Alg. 1)
    def _search(self, frame, K, rec, lids, X3, w3):
        cfg = self.config
        x2, w2, size, tids = rec.x2, rec.w2, rec.size, rec.tids
        usable = (w2 > 0).sum(1) >= cfg.min_joints
        if len(lids) == 0 or not usable.any():
            return self._estimate(frame, K, status="searching")
        lp = self._lost_pose
        if lp is not None:
            if frame.t - lp[2] > cfg.relock_s:
                self._lost_pose = None
            elif self._relock(rec, lids, X3, w3, K, lp[:2], usable):
                # the pose before the loss explains this frame at once (the camera did not move): resume
                # without the evidence window of a fresh search
                self._lost_pose = None
                return self._commit(frame, K, rec, lids, X3, w3, lp[:2], relock=True)
            else:
                pose_x = self._relock_extrapolated(frame, K, rec, lids, X3, w3, usable)
                if pose_x is not None:
                    self._lost_pose = None
                    return self._commit(frame, K, rec, lids, X3, w3, pose_x)
        sim = self._bp_sim(X3, w3, x2, w2, K, frame.image_size)
        rec.pairs = {"sim": sim, "lids": lids}
        # --- C_init, M_init from body pose averaged over the window; the variance check
        avg = self._window_sim(lids, tids, n=cfg.window)
        bp_cost = np.where(usable[None], 1.0 - avg, 1.0)
        r0, c0, _ = assign(bp_cost, 0.5)
        pose0, _, _ = self._pose_from_pairs(X3, w3, x2, w2, r0, c0, K)
        if pose0 is not None:
            self._init_centres.append(-pose0[0].T @ pose0[1])
        extra = [pose0] if pose0 is not None else []
        if pose0 is not None and len(self._init_centres) >= cfg.min_acquire_frames:
            C = np.array(self._init_centres)[-cfg.min_acquire_frames:]
            v = float(((C - C.mean(0)) ** 2).sum(1).mean())
            if v < cfg.delta_m2 and self._verify(rec, lids, X3, w3, K, pose0, r0, c0, usable) \
                    and not (len(r0) == 1 and self._far_from_lost(pose0)):
                # C_init is consistent over the window and its pose explains the frame: accept it
                return self._commit(frame, K, rec, lids, X3, w3, pose0)
        # --- OptMatch on this frame, accumulated into Q per (LiDAR track, 2D track)
        res = self.opt_match(X3, w3, x2, w2, size, K, bp_cost=bp_cost, gate=cfg.search_gate, extra=extra)
        if res is None:
            return self._estimate(frame, K, status="searching")
        rows, cols, pose, total, costs = res
        self._search_frames += 1
        present = set()
        for r, c, cst in zip(rows, cols, costs):
            key = (int(lids[r]), int(tids[c]))
            q = self._search_Q.setdefault(key, [0.0, 0])
            q[0] += cfg.search_gate - float(cst)
            q[1] += 1
            present.add(key)
        rec.pairs["opt"] = {int(tids[c]): int(lids[r]) for r, c in zip(rows, cols)}
        if self._search_frames < cfg.min_acquire_frames:
            return self._estimate(frame, K, status="searching")
        # Hungarian on the accumulated Q of the tracks present now
        Q = np.zeros((len(lids), len(tids)))
        H = np.zeros((len(lids), len(tids)))
        for a, lid in enumerate(lids):
            for b, tid in enumerate(tids):
                q = self._search_Q.get((int(lid), int(tid)))
                if q is not None:
                    Q[a, b], H[a, b] = q
        if not Q.any():
            return self._estimate(frame, K, status="searching")
        seen = np.array([self._frames_seen(int(t)) for t in tids], float)
        ratio = H / np.maximum(seen[None], 1.0)
        r, c = linear_sum_assignment(-Q)
        keep = (Q[r, c] > 0) & (ratio[r, c] >= cfg.min_hit_ratio) & (H[r, c] >= min(cfg.min_acquire_frames, 3))
        r, c = r[keep], c[keep]
        if len(r) == 0:
            self._trim_search()
            return self._estimate(frame, K, status="searching")
        pose1, _, _ = self._pose_from_pairs(X3, w3, x2, w2, r, c, K, init=pose)
        if pose1 is None or (len(r) == 1 and self._far_from_lost(pose1)):
            return self._estimate(frame, K, status="searching")
        for a, b in zip(r, c):
            self._pairs[int(tids[b])] = int(lids[a])
        return self._commit(frame, K, rec, lids, X3, w3, pose1)

    def _far_from_lost(self, pose) -> bool:
        """Is ``pose`` implausibly far from the pose held before a recent loss (over ``reacquire_single_deg``
        or ``reacquire_single_m`` away)? One matched person fits almost any LiDAR person under some pose -- the
        mirrored camera, on the far side of the scene, among them -- so a re-acquisition from one pair has to be
        near where the camera was (people2/blackout: an orbiting camera seeing one person after a 2 s blackout
        took another LiDAR person under a pose 162 deg off and kept it for 1.3 s)."""
        lp = self._lost_pose
        cfg = self.config
        if lp is None or not cfg.reacquire_single_near:
            return False
        return _rot_deg(pose[0], lp[0]) > cfg.reacquire_single_deg or \
            _centre_distance(pose, lp) > cfg.reacquire_single_m

    def _verify(self, rec, lids, X3, w3, K, pose, rows, cols, usable) -> bool:
        """Does ``pose`` explain the frame? Under it, the tight-gate assignment must reproduce at least
        80% of the pairs (rows, cols), with a mean cost below half the gate, and match at least half of
        the usable camera people. Guards the variance-check shortcut: a static scene is consistent
        over time under a wrong solution too."""
        r, c, costs, _ = self._assign_tracked(X3, w3, rec, K, pose, self.config.gate)
        if len(r) == 0 or 2 * len(r) < int(usable.sum()):
            return False
        got = set(zip(r.tolist(), c.tolist()))
        same = sum((int(a), int(b)) in got for a, b in zip(rows, cols))
        return same >= 0.8 * len(rows) and float(np.mean(costs)) < 0.5 * self.config.gate

    def _relock(self, rec, lids, X3, w3, K, pose, usable) -> bool:
        """Does the pose held before a loss explain this frame? Under it, the tight-gate assignment must
        match at least 2 and at least 60% of the usable camera people with a mean cost below 40% of the
        gate (a camera that moved meanwhile fails this and searches from scratch)."""
        r, c, costs, _ = self._assign_tracked(X3, w3, rec, K, pose, self.config.gate)
        n = int(usable.sum())
        return len(r) >= 2 and len(r) >= 0.6 * n and float(np.mean(costs)) < 0.4 * self.config.gate

    def _fit_motion(self):
        """A straight-line fit of the filter's (rvec, camera centre) over the tracked frames of the last
        ``relock_motion_window_s`` -> (state (12,): pose at the last frame and its velocity per s, that frame's
        time s), or None with fewer than 10 frames over 0.8 s."""
        h = list(self._state_hist)
        if len(h) < 10:
            return None
        t_last = h[-1][0]
        h = [e for e in h if e[0] >= t_last - self.config.relock_motion_window_s]
        ts = np.array([e[0] for e in h])
        if len(h) < 10 or ts[-1] - ts[0] < 0.8:
            return None
        Z = np.array([e[1] for e in h])
        ref = Z[-1, :3]
        Z[:, :3] = np.array([_same_branch(r, ref) for r in Z[:, :3]])  # one rvec chart
        A = np.stack([np.ones_like(ts), ts - t_last], 1)
        coef = np.linalg.lstsq(A, Z, rcond=None)[0]
        return np.concatenate([coef[0], coef[1]]), t_last

    def _relock_extrapolated(self, frame, K, rec, lids, X3, w3, usable):
        """A moving camera lost for a while (people out of view, a blackout): its motion before the loss
        (:meth:`_fit_motion`) carried on to this frame, refined three times on the people it matches under the
        loose gate ``guard_gate`` -> that pose when it passes :meth:`_relock`, else None."""
        cfg = self.config
        if not cfg.relock_motion or self._lost_state is None:
            return None
        x, t0 = self._lost_state
        dt = frame.t - t0
        if not (0.0 < dt <= cfg.relock_motion_max_s):
            return None
        if float(np.linalg.norm(x[9:12])) < 0.05 and float(np.linalg.norm(x[6:9])) < 0.005:
            return None  # it was not moving (< 5 cm/s, < 0.3 deg/s): the held pose was tried
        xp = x.copy()
        xp[:6] += dt * x[6:12]
        pose = self._filter.pose(xp)
        for _ in range(3):
            r0, c0, _, _ = self._assign_tracked(X3, w3, rec, K, pose, cfg.guard_gate)
            if len(r0) < 2:
                return None
            pose = self._fit_pairs(X3, w3, rec.x2, rec.w2, rec.size, r0, c0, K, pose)
            if pose is None:
                return None
        return pose if self._relock(rec, lids, X3, w3, K, pose, usable) else None

    def _frames_seen(self, tid: int) -> int:
        n = 0
        for r in list(self._window)[-self._search_frames:] if self._search_frames else []:
            if r.pairs is not None and "opt" in r.pairs and np.any(r.tids == tid):
                n += 1
        return n

    def _trim_search(self):
        """Keep Q to the evidence of the last ``window`` search frames (decay)."""
        if self._search_frames > self.config.window:
            for q in self._search_Q.values():
                q[0] *= 0.8
                q[1] *= 0.8

    def _acquire_focal(self, frame, K, rec, X3, w3, pose):
        """A camera without K at its first acquisition: OptMatch on this frame under focal lengths over
        ``focal_range``; a focal length whose best assignment costs clearly less than the current guess's
        is taken, with its pose -> (K, pose)."""
        cfg = self.config
        f_cur = float(K[0, 0])
        base = self.opt_match(X3, w3, rec.x2, rec.w2, rec.size, K, extra=[pose])
        if base is None:
            return K, pose
        best_total, best_f, best_pose = base[3], f_cur, pose
        f_ref = float(math.hypot(*frame.image_size))
        for g in np.linspace(math.log(cfg.focal_range[0]), math.log(cfg.focal_range[1]), cfg.acquire_focal_steps):
            f = f_ref * math.exp(g)
            if abs(math.log(f / f_cur)) < 0.05:
                continue
            Kf = K.copy()
            Kf[0, 0] = Kf[1, 1] = f
            r = self.opt_match(X3, w3, rec.x2, rec.w2, rec.size, Kf)
            if r is not None and r[3] < best_total:
                best_total, best_f, best_pose = r[3], f, r[2]
        if best_f != f_cur and best_total < cfg.acquire_focal_ratio * base[3]:
            self._f_est = best_f
            return self._K_for(frame), best_pose
        return K, pose

    def _commit(self, frame, K, rec, lids, X3, w3, pose, relock: bool = False):
        """Acquisition: calibrate offset / focal over the window, start the pose filter, emit this frame.
        ``relock``: the pose held before a loss explained the frame -- a static camera keeps the pool of its
        poses from before the loss (unless the calibration below moves the offset or focal length)."""
        cfg = self.config
        uncalibrated_focal = not relock and self._estimate_focal(frame) and not self._f_calibrated
        if cfg.acquire_focal_search and uncalibrated_focal:
            K, pose = self._acquire_focal(frame, K, rec, X3, w3, pose)
        off0, f0 = self._offset, float(K[0, 0])
        if uncalibrated_focal and cfg.acquire_retries > self._acquire_retries:
            # under a guessed focal length, a pose that explains fewer than half of the usable people in view
            # (tight gate) is likely a wrong pairing: drop the evidence and search again
            n_usable = int(((rec.w2 > 0).sum(1) >= cfg.min_joints).sum())
            if 2 * len(self._assign_tracked(X3, w3, rec, K, pose, cfg.gate)[0]) < n_usable:
                self._acquire_retries += 1
                self._pairs.clear()
                self._search_Q.clear()
                self._search_frames = 0
                self._init_centres.clear()
                return self._estimate(frame, K, status="searching")
        self._acquisitions += 1
        rows, cols, _, _ = self._assign_tracked(X3, w3, rec, K, pose, cfg.search_gate)
        for a, b in zip(rows, cols):
            self._pairs[int(rec.tids[b])] = int(lids[a])
            self._hits[(int(lids[a]), int(rec.tids[b]))] = max(3.0, self._hits.get((int(lids[a]), int(rec.tids[b])), 0))
        rec.pose = pose
        rec.pairs = {**(rec.pairs or {}), "match": {int(rec.tids[b]): int(lids[a]) for a, b in zip(rows, cols)}}
        # store per-frame matches in the window from the evidence, for calibration
        for r in self._window:
            if r is rec or r.pairs is None:
                continue
            opt = r.pairs.get("opt") or {}
            r.pairs["match"] = {t: lid for t, lid in opt.items() if self._pairs.get(t) == lid}
        self._refit = None
        if self._calibrate(frame, K, coarse=True):  # run to completion: tracking starts from its answer
            K = self._K_for(frame)
            lids, X3, w3 = self._lidar_at(frame.t)
        self._search_Q.clear()
        self._search_frames = 0
        self._init_centres.clear()
        self._filter.reset()
        self._tracked_frames = 0
        self._next_calib = 10
        self._coarse_refit_at = 40
        keep_pool = relock and cfg.pool_keep_relock and self._pool_survives(off0, f0, K)
        if not keep_pool:
            self._pool.clear()
        res = self._refine(frame, K, rec, lids, X3, w3, pose, cfg.gate, init_filter=True, keep_pool=keep_pool)
        if res is None:
            self._filter.reset()
            return self._estimate(frame, K, status="searching")
        rows, cols, costs, pose, err, inl = res
        self._last_good_t = frame.t
        return self._estimate(frame, K, status="ok", rows=rows, cols=cols, lids=lids, tids=rec.tids, costs=costs,
                              pose=pose, err=err, inliers=inl)

    # ------------------------------------------------------------------ full method: tracking
    def _assign_tracked(self, X3, w3, rec, K, pose, gate, lids=None):
        """Project every LiDAR person under ``pose`` and assign (gated Hungarian, hysteresis on committed
        pairs) -> (rows, cols, costs (M,), normalised joint distances (M, J))."""
        R, t = pose
        cfg = self.config
        if len(X3) == 0 or len(rec.x2) == 0:
            e = np.zeros(0, np.int64)
            return e, e, np.zeros(0), np.zeros((0, NUM_PCM))
        pw = self._pw_cache
        if pw is None or pw[0] is not w3 or pw[1] is not rec:
            # the pair weights depend on the frame only: computed once for the (up to 4) assignments of a frame
            pw = self._pw_cache = (w3, rec, *_pair_weights(w3, rec.w2, cfg.track_min_joints))
        W, sw, okp = pw[2:]
        u, v = _project_uv(X3, np.asarray(R, float)[None], np.asarray(t, float)[None], K)
        dist = _joint_dist(u[0], v[0], rec.x2, rec.size)                     # (P, D, J)
        cost = np.where(okp, (dist * W).sum(-1) / sw, 1.0)
        c = cost
        if lids is not None and self._pairs and len(lids):
            # hysteresis: a committed (LiDAR track, 2D track) pair is cheaper to keep in the assignment
            # (gate_hysteresis < 1 would also widen its gate)
            pairs = self._pairs
            want = np.array([pairs.get(tid, -1) for tid in rec.tids.tolist()], np.int64)
            committed = lids[:, None] == want[None, :]
            other = np.zeros_like(committed)
            if cfg.held_s > 0:
                # a LiDAR person committed to another 2D track seen within held_s (missed in this frame)
                # is dearer for a new track: an untracked look-alike nearby should not take its place
                now = set(rec.tids.tolist())
                recent = rec.t - cfg.held_s
                held = np.isin(lids, [lid for tid, lid in self._pairs.items()
                                      if tid not in now and self._tid_seen.get(tid, -np.inf) >= recent])
                other = held[:, None] & ~committed
            c = np.where(committed, cost * cfg.hysteresis, np.where(other, cost / cfg.hysteresis, cost))
            g = np.where(committed, cost * cfg.gate_hysteresis, np.where(other, cost / cfg.hysteresis, cost))
        else:
            g = cost
        rows, cols, _ = assign(c, gate)
        keep = g[rows, cols] < gate
        rows, cols = rows[keep], cols[keep]
        self._last_gate_cost = g
        return rows, cols, cost[rows, cols], dist[rows, cols]

    def _refine(self, frame, K, rec, lids, X3, w3, pose, gate, init_filter=False, keep_pool=False):
        """Assign under ``pose``, refine the pose by LM on the inlier joints of every matched person, update
        the pose filter -> (rows, cols, costs, pose, median err px, inliers) or None when nothing fits."""
        cfg = self.config
        new = pose
        rows, cols, costs, dist = self._assign_tracked(X3, w3, rec, K, new, gate, lids)
        n_dets = int(((rec.w2 > 0).sum(1) >= cfg.track_min_joints).sum())
        if cfg.two_pass and (len(rows) == 0 or (len(rows) < self._prev_matched and (
                len(rows) < n_dets or float(costs.max()) >= cfg.two_pass_fit * gate))):
            # fewer people fit than in the last frame, and not because fewer were detected: the prediction
            # may be off (a hand-held camera shakes). Assign with the loose gate, correct the pose, then
            # assign tightly again.
            r1, c1, _, d1 = self._assign_tracked(X3, w3, rec, K, new, max(gate, cfg.search_gate), lids)
            m1 = (w3[r1] > 0) & (rec.w2[c1] > 0) & (d1 < 2 * cfg.inlier_frac)
            if m1.sum() >= MIN_POINTS:
                corr = refine_lm(np.ascontiguousarray(X3[r1][m1]), np.ascontiguousarray(rec.x2[c1][m1]), K, *new,
                                 iterations=3)
                if corr is not None:
                    new = corr
                    rows, cols, costs, dist = self._assign_tracked(X3, w3, rec, K, new, gate, lids)
        if len(rows) == 0:
            self._prev_matched = 0
            return None
        m = (w3[rows] > 0) & (rec.w2[cols] > 0) & (dist < cfg.inlier_frac)
        if m.sum() < MIN_POINTS:
            return None
        X = np.ascontiguousarray(X3[rows][m])
        x = np.ascontiguousarray(rec.x2[cols][m])
        # from the filter's prediction 2 iterations converge to ~2 um of camera centre (1 iteration: 0.7 mm
        # median, 4 mm max at 10 people, but -0.2 points of accuracy and +0.04 of false matches over 5
        # benchmark seeds). Undamped Gauss-Newton takes half the time of OpenCV's LM for the same result
        # (it falls back to the LM when a step fails); a fresh start (acquisition, a search's pose) gets 4
        # damped LM iterations
        if init_filter:
            new = refine_lm(*_subsample(X, x, cfg.max_lm_points), K, *new, iterations=4, clean=True)
        else:
            new = refine_gn(*_subsample(X, x, cfg.max_lm_points), K, *new, iterations=cfg.track_lm_iterations,
                            clean=True)
        if new is None:
            return None
        usable = n_dets
        free = np.ones(len(rec.x2), bool)
        free[cols] = False
        # people left unmatched under the prediction may fit the refined pose -- if one of them was near
        # the gate at all (the refinement moves projections by a few px, not by a person's size)
        if len(rows) < min(usable, len(X3)) and (self._last_gate_cost[:, free] < 2.0 * gate).any():
            r2, c2, k2, d2 = self._assign_tracked(X3, w3, rec, K, new, gate, lids)
            if len(r2) > len(rows):
                rows, cols, costs, dist = r2, c2, k2, d2
                m = (w3[rows] > 0) & (rec.w2[cols] > 0) & (dist < cfg.inlier_frac)
                X = np.ascontiguousarray(X3[rows][m])
                x = np.ascontiguousarray(rec.x2[cols][m])
                new = refine_gn(X, x, K, *new, iterations=2, clean=True) or new
        self._prev_matched = len(rows)
        e = np.linalg.norm(_project(X, *new, K) - x, axis=-1)
        sz = np.broadcast_to(rec.size[cols][:, None], m.shape)[m]
        inl = e / sz < cfg.inlier_frac
        if inl.sum() < MIN_POINTS:
            return None
        ei = e[inl]
        # residual variance per coordinate, inflated for errors correlated over joints and frames
        sigma2 = cfg.meas_inflation * max(float(np.mean(ei ** 2)) / 2.0, 0.25)
        if cfg.extrapolation_tau_s > 0:
            sigma2 *= self._extrapolation_inflation(frame.t)
        if inl.sum() > cfg.max_lm_points:  # the Jacobian below uses a subsample: scale to all points
            sigma2 *= cfg.max_lm_points / float(inl.sum())
        pool_f = None
        if cfg.pool_focal and cfg.static_window_s > 0 and self._estimate_focal(frame):
            # a camera without K: the (rvec, tvec, f) information and gradient of this frame's cost, so a
            # static camera's pool also estimates the focal length (StaticPool.push)
            Xs, xs = _subsample(X[inl], x[inl], cfg.max_lm_points)
            uv, J7 = pose_focal_jacobian(Xs, *new, K)
            J = J7[:, :6]
            pool_f = (float(K[0, 0]), (J7.T @ J7 + 1e-9 * np.eye(7)) / sigma2, J7.T @ (uv - xs).ravel() / sigma2)
        else:
            J = pose_jacobian(_subsample(X[inl], X[inl], cfg.max_lm_points)[0], *new, K)
        JtJ = J.T @ J + 1e-9 * np.eye(6)
        try:
            S = sigma2 * np.linalg.inv(JtJ)
        except np.linalg.LinAlgError:
            return None
        z = np.concatenate([rvec_of(new[0]), new[1]])
        if init_filter or not self._filter.ready:
            self._filter.init(frame.t, z, S, new[0])
            if not keep_pool:
                self._pool.clear()
            zf = z
        else:
            prediction = self._prediction if self._prediction is not None else self._filter.predict(frame.t)
            z[:3] = _same_branch(z[:3], prediction[0][:3])
            zf = self._filter.update(frame.t, z, S, prediction, new[0])
        if cfg.static_window_s > 0:
            if self._filter.resets != self._pool_resets:  # the camera jerked: earlier frames are stale --
                self._pool_resets = self._filter.resets   # unless it still sits where the pool puts it
                if not self._pool.consistent(z, S):
                    self._pool.clear()
            zs = self._pool.push(frame.t, z, JtJ / sigma2, new[0], new[1], focal=pool_f)
            if zs is not None:
                zs[:3] = _same_branch(zs[:3], zf[:3])
                zf = zs  # a static camera: the pose pooled over the window
                if pool_f is not None and self._pool.focal is not None:
                    self._take_pooled_focal(*self._pool.focal)
        pose_f = (rodrigues(zf[:3]), zf[3:].copy())
        self._pool_pose = pose_f if self._pool.static else None
        err = _median(ei)
        if cfg.keep_gate > 1.0 and self._pairs and len(rows) < min(len(X3), len(rec.x2)):
            rows, cols, costs = self._keep_committed(rec, lids, rows, cols, costs, gate * cfg.keep_gate)
        rec.pose = pose_f
        rec.pairs = {**(rec.pairs or {}), "match": dict(zip(rec.tids[cols].tolist(), lids[rows].tolist()))}
        return rows, cols, costs, pose_f, err, int(inl.sum())

    def _guard(self, frame, K, rec, lids, X3, w3, res, n_usable, pred, usable):
        """The few-people guard of a tracked frame -> ``res``, or a pose that explains clearly more people.

        A hand-held camera seeing 2-10 people can lock onto a wrong pose (35-165 deg off) that fits 1-2 of
        the usable detections, and LM and the filter's velocity keep it there for 1-2 s. On a frame where at
        most half of at least ``guard_min_usable`` usable detections are matched (or nobody is, while
        people are in view), the guard tries (1) the last pose that explained most detections (at most
        ``guard_good_s`` old), refined on the people it matches under the loose gate ``guard_gate``, and if
        that does not explain the frame, (2) a full proposal search with the loose gate (the prediction,
        this frame's pose and that good pose as extra proposals). A candidate is counted under the tight gate
        without hysteresis; it replaces the tracked pose when it matches a strict majority of the usable
        detections, at least one person more than the tracked pose -- ``guard_min_gain`` more when it is
        over ``guard_near_deg`` from the good pose -- with a mean cost below ``guard_max_cost`` x gate.
        It runs on the first bad frame after a good one, then at most once per ``guard_interval_s`` while
        the frames stay bad (counted in ``_guard_counts``).
        """
        cfg = self.config
        m = 0 if res is None else len(res[0])
        if res is not None and 2 * m > n_usable:
            if 4 * m >= 3 * n_usable and m >= 2:
                self._good_pose = (res[3], frame.t)
            self._guard_armed = True
            return res
        if n_usable < cfg.guard_min_usable or not len(lids) or \
                (not self._guard_armed and frame.t - self._guard_t < cfg.guard_interval_s):
            return res
        self._guard_armed = False
        self._guard_t = frame.t
        counts = self._guard_counts
        counts["fired"] += 1
        # a camera without K: the depth of its centre follows its focal length estimate, so "near" is by angle only
        centre_near = cfg.guard_near_m > 0 and not self._estimate_focal(frame)
        good = self._good_pose if self._good_pose is not None and \
            frame.t - self._good_pose[1] <= cfg.guard_good_s else None
        base = max(m + 1, n_usable // 2 + 1)
        gate = cfg.gate

        def judge(pose):
            """-> (rows, cols, costs) under the tight gate when ``pose`` passes, else None."""
            r1, c1, k1, _ = self._assign_tracked(X3, w3, rec, K, pose, gate)  # no hysteresis: a fair count
            need = base if good is not None and _rot_deg(pose[0], good[0][0]) <= cfg.guard_near_deg \
                and (not centre_near or self._guard_near_centre(pose, good, frame.t)) \
                else max(base, m + cfg.guard_min_gain)
            if len(r1) < need or float(np.mean(k1)) >= cfg.guard_max_cost * gate:
                return None
            return r1, c1, k1

        cand = None
        if good is not None:
            pose = good[0]
            for _ in range(2):
                r0, c0, _, _ = self._assign_tracked(X3, w3, rec, K, pose, cfg.guard_gate)
                pose = self._fit_pairs(X3, w3, rec.x2, rec.w2, rec.size, r0, c0, K, pose) if len(r0) else None
                if pose is None:
                    break
            if pose is not None and judge(pose) is not None:
                cand = pose
                counts["good"] = counts.get("good", 0) + 1
        if cand is None:
            counts["search"] = counts.get("search", 0) + 1
            extra = [pred] + ([res[3]] if res is not None else []) + ([good[0]] if good is not None else [])
            sim = self._bp_sim(X3, w3, rec.x2, rec.w2, K, frame.image_size)
            bp = np.where(usable[None], 1.0 - sim, 1.0)
            om = self.opt_match(X3, w3, rec.x2, rec.w2, rec.size, K, bp_cost=bp, gate=cfg.guard_gate, extra=extra)
            if om is None or len(om[0]) < base - 1:
                return res
            pose1, _, _ = self._pose_from_pairs(X3, w3, rec.x2, rec.w2, om[0], om[1], K, init=om[2])
            if pose1 is None or judge(pose1) is None:
                return res
            cand = pose1
        r1, c1, _ = judge(cand)
        if res is not None and (_rot_deg(cand[0], res[3][0]) < cfg.guard_same_deg or (
                len(r1) < m + cfg.guard_min_gain and m >= 3 and
                set(zip(res[0].tolist(), res[1].tolist())) <= set(zip(r1.tolist(), c1.tolist())))):
            # the tracked solution itself, a person missing, not a wrong pose (the candidate keeps the >= 3
            # tracked matches and adds one): keep its filter and static pool; one extra match is no better evidence
            counts["same"] = counts.get("same", 0) + 1
            return res
        for a, b in zip(r1, c1):
            self._pairs[int(rec.tids[b])] = int(lids[a])
        res2 = self._refine(frame, K, rec, lids, X3, w3, cand, gate, init_filter=True)
        if res2 is None:
            return res
        counts["switched"] += 1
        return res2

    def _guard_near_centre(self, pose, good, t: float) -> bool:
        """Is the camera centre of ``pose`` within ``guard_near_m`` + ``guard_near_speed`` x the good pose's age
        (m) of the good pose's centre? ``good``: ((R, t), camera time s)."""
        cfg = self.config
        return _centre_distance(pose, good[0]) <= cfg.guard_near_m + cfg.guard_near_speed * max(0.0, t - good[1])

    def _keep_committed(self, rec, lids, rows, cols, costs, wide):
        """Add the committed (LiDAR track, 2D track) pairs left unmatched by the tight gate whose cost in the
        frame's last assignment is below ``wide`` -> (rows, cols, costs). Reported matches only: the pose was
        fitted without them (a wider gate in the fit let hand-held cameras' poses drift onto wrong people)."""
        c = self._last_gate_cost
        if c is None or c.shape != (len(lids), len(rec.x2)):
            return rows, cols, costs
        free_d = np.ones(len(rec.x2), bool)
        free_d[cols] = False
        free_l = np.ones(len(lids), bool)
        free_l[rows] = False
        want = np.array([self._pairs.get(tid, -1) for tid in rec.tids.tolist()], np.int64)
        hit = free_d & (want >= 0)
        if not hit.any():
            return rows, cols, costs
        add_r, add_c = [], []
        # a Python loop over the few unmatched committed detections: cheaper (~40 us per call at 20 people, loaded
        # machine) than the equivalent dozen small numpy operations (~60-75 us)
        for d in np.flatnonzero(hit).tolist():
            i = np.flatnonzero(lids == want[d])
            # the committed LiDAR person must be this detection's best fit, and the pair an established one
            if len(i) and free_l[i[0]] and c[i[0], d] < wide and c[i[0], d] <= c[:, d].min() and \
                    self._hits.get((int(want[d]), int(rec.tids[d])), 0.0) >= self.config.keep_min_hits:
                add_r.append(int(i[0]))
                add_c.append(d)
                free_l[i[0]] = False
        if not add_r:
            return rows, cols, costs
        ar, ac = np.array(add_r, np.int64), np.array(add_c, np.int64)
        return np.concatenate([rows, ar]), np.concatenate([cols, ac]), np.concatenate([costs, c[ar, ac]])

    def _track(self, frame, K, rec, lids, X3, w3):
        cfg = self.config
        self._prediction = self._filter.predict(frame.t)
        pred = self._filter.pose(self._prediction[0])
        usable = (rec.w2 > 0).sum(1) >= cfg.min_joints
        res = None
        if len(lids) and usable.any():
            res = self._refine(frame, K, rec, lids, X3, w3, pred, cfg.gate)
        self._prediction = None  # valid for the first refinement of this frame only
        n_usable = int(usable.sum())
        good = res is not None and (2 * len(res[0]) >= n_usable
                                    or len(res[0]) >= max(1, int(0.5 * self._expected(rec, lids, X3, w3, K, pred))))
        if res is not None and good:
            self._bad_frames = 0
        elif usable.any() and len(lids):
            self._bad_frames += 1
        searched = False
        if self._bad_frames >= cfg.degrade_frames and len(lids) and usable.any():
            # the tracked solution degraded: full proposal search, the prediction as one proposal
            self._bad_frames = 0
            searched = True
            sim = self._bp_sim(X3, w3, rec.x2, rec.w2, K, frame.image_size)
            bp = np.where(usable[None], 1.0 - sim, 1.0)
            om = self.opt_match(X3, w3, rec.x2, rec.w2, rec.size, K, bp_cost=bp, gate=cfg.gate, extra=[pred])
            if om is not None and len(om[0]):
                rows, cols, pose, total, costs = om
                pose1, _, _ = self._pose_from_pairs(X3, w3, rec.x2, rec.w2, rows, cols, K, init=pose)
                if pose1 is not None and cfg.degrade_static_near and self._pool.static and self._pool_pose is not None \
                        and 2 * len(rows) <= n_usable and _rot_deg(pose1[0], self._pool_pose[0]) > cfg.guard_near_deg:
                    # a camera the pool holds static, and a pose far from the pooled one that explains no more
                    # than half of the people in view (2 people crossing: the mirrored camera fits one of them)
                    self._guard_counts["static_kept"] = self._guard_counts.get("static_kept", 0) + 1
                    pose1 = None
                if pose1 is not None:
                    for a, b in zip(rows, cols):
                        self._pairs[int(rec.tids[b])] = int(lids[a])
                    res2 = self._refine(frame, K, rec, lids, X3, w3, pose1, cfg.gate, init_filter=True)
                    if res2 is not None and (res is None or len(res2[0]) >= len(res[0])):
                        res = res2
        if not searched and cfg.guard_interval_s > 0 and usable.any():
            res = self._guard(frame, K, rec, lids, X3, w3, res, n_usable, pred, usable)
        if res is None:
            if self._last_good_t is None or frame.t - self._last_good_t > cfg.lost_after_s:
                self._lose()
                return self._estimate(frame, K, status="lost")
            # coasting on the prediction (a static camera: on its pooled pose): people briefly out of view
            if self._pool.static and self._pool_pose is not None:
                pred = self._pool_pose
            return self._estimate(frame, K, status="tracking", pose=pred)
        rows, cols, costs, pose, err, inl = res
        self._last_good_t = frame.t
        self._tracked_frames += 1
        if self._filter.x is not None:
            self._state_hist.append((frame.t, self._filter.x[:6].copy()))
        hits = self._hits
        for lid, tid in zip(lids[rows].tolist(), rec.tids[cols].tolist()):
            hits[(lid, tid)] = min(hits.get((lid, tid), 0.0) + 1.0, 30.0)
            self._pairs[tid] = lid
        if len(self._hits) > 4096:
            self._hits = dict(sorted(self._hits.items(), key=lambda kv: -kv[1])[:1024])
        if self._refit is None and self._tracked_frames >= self._next_calib:
            # early refits while the window fills (offset / focal from few frames are rough), then rarely
            slot = self._next_calib
            self._next_calib = slot * 2 if slot < 240 else self._tracked_frames + 900
            # the first refit after a second of tracking searches the whole offset range again: at
            # acquisition only a few frames were there, and gait is periodic (a step ~0.5 s)
            self._refit = self._start_refit(frame, K, coarse=slot == self._coarse_refit_at,
                                            walk=slot >= cfg.focal_walk_after)
            if self._refit is not None:
                self._refit.slot = slot
        if self._refit is not None:
            # the early refits right after an acquisition (offset / focal still rough) run to completion
            early = self._refit.slot <= cfg.refit_early_frames
            out = self._advance_refit(cfg.refit_early_budget_ms if early else cfg.refit_budget_ms)
            if out is not None:
                off0, f0 = self._offset, float(K[0, 0])
                if self._apply_refit(out, K):
                    K = self._K_for(frame)
                    lids, X3, w3 = self._lidar_at(frame.t)
                    keep = self._pool_survives(off0, f0, K)
                    res = self._refine(frame, K, rec, lids, X3, w3, pose, cfg.gate, init_filter=True,
                                       keep_pool=keep) or res
                    rows, cols, costs, pose, err, inl = res
        return self._estimate(frame, K, status="ok", rows=rows, cols=cols, lids=lids, tids=rec.tids, costs=costs,
                              pose=pose, err=err, inliers=inl)

    def _expected(self, rec, lids, X3, w3, K, pose) -> int:
        """How many usable camera people could be matched: min(usable detections, LiDAR people in view)."""
        R, t = pose
        c = X3[:, -3] @ R.T + t  # mid-hip in the camera
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * c[:, 0] / c[:, 2] + K[0, 2]
            v = K[1, 1] * c[:, 1] / c[:, 2] + K[1, 2]
        w, h = 2 * K[0, 2], 2 * K[1, 2]
        inview = int(np.sum((c[:, 2] > 0.5) & (u > 0) & (u < w) & (v > 0) & (v < h)))
        usable = int(((rec.w2 > 0).sum(1) >= self.config.min_joints).sum())
        return min(inview, usable)

    def _lose(self):
        if self._filter.ready and self._last_good_t is not None:
            # remembered for a quick re-lock when people reappear (a camera that was only pointed away)
            self._lost_pose = (*self._filter.pose(), self._last_good_t)
            self._lost_state = self._fit_motion()
        self._state_hist.clear()
        self._filter.reset()
        if not (self.config.pool_keep_relock and self._pool.static):
            self._pool.clear()  # a static camera's pool is kept for a re-lock on the pose held (_commit)
        self._refit = None  # a refit in progress is about the tracking just given up
        self._pairs.clear()
        self._search_Q.clear()
        self._search_frames = 0
        self._init_centres.clear()
        self._bad_frames = 0
        self._last_good_t = None

    # ------------------------------------------------------------------ clock offset and focal length
    def _calib_records(self, max_offset: float, lidar: LidarBuffer | None = None):
        """Window frames with matches for the refits, as frozen tuples (t, tids, x2, w2, pose, match): only
        frames whose LiDAR data is interpolated (not extrapolated) for every offset up to ``max_offset`` --
        extrapolated joints are noisier, which would bias the search towards small offsets -- unless fewer
        than 3 such frames exist yet."""
        recs = [r for r in self._window if r.pairs and r.pairs.get("match")]
        span = (lidar or self._lidar).t_range
        if span is not None:
            inner = [r for r in recs if r.t + max_offset <= span[1]]
            if len(inner) >= 3:
                recs = inner
        n = self.config.calib_frames
        if len(recs) > n:
            idx = np.linspace(0, len(recs) - 1, n).round().astype(int)
            recs = [recs[i] for i in idx]
        return [(r.t, r.tids, r.x2, r.w2, r.pose, r.pairs["match"]) for r in recs]

    def _calib_cost(self, recs, offset, f, Kc, lidar: LidarBuffer | None = None) -> float:
        """Pooled re-projection objective over records (mean of squared errors, px^2), run to completion."""
        return run_steps(self._calib_cost_steps(recs, offset, f, Kc, lidar or self._lidar))

    def _calib_cost_steps(self, recs, offset, f, Kc, lidar: LidarBuffer, cache: dict | None = None, joint=None):
        """:meth:`_calib_cost` as a generator: yields after each record's LM pose (one refit step).

        recs: tuples of :meth:`_calib_records`; offset s; f px; Kc (3, 3) whose fx, fy are replaced by f;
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
        if span is None or recs[0][0] + offset < span[0] - 0.02 or recs[-1][0] + offset > span[1] + 0.2:
            return float("inf")  # the LiDAR history does not cover this offset: no evidence either way
        tot, n = 0.0, 0
        if joint is not None:
            # a static camera: one pose for every record (a clock offset then cannot hide in per-frame poses)
            Xs, xs = [], []
            for i, rec in enumerate(recs):
                Xx = self._calib_pairs_cached(cache, i, rec, offset, lidar)
                if Xx:
                    Xs.append(Xx[0])
                    xs.append(Xx[1])
                self._refit_steps += 1
                self._refit_steps_last += 1
                yield
            if not Xs:
                return float("inf")
            X, x = np.concatenate(Xs), np.concatenate(xs)
            pose = refine_lm(*_subsample(X, x, 4 * self.config.max_lm_points), K, *joint, iterations=self._calib_iters)
            if pose is None:
                return float("inf")
            e2 = ((_project(X, *pose, K) - x) ** 2).sum(-1)
            e2 = np.minimum(e2, _quantile80(e2) * 4.0 + 1e-9)
            if cache is not None:
                cache["n"] = len(e2)
            return float(e2.mean())
        for i, rec in enumerate(recs):
            init = rec[4]
            Xx = self._calib_pairs_cached(cache, i, rec, offset, lidar)
            if not Xx:
                continue
            X, x = Xx
            pose = refine_lm(X, x, K, *init, iterations=self._calib_iters) if init is not None else None
            if pose is None:
                pose = solve_sqpnp(X, x, K)
                pose = refine_lm(X, x, K, *pose) if pose is not None else None
            self._refit_steps += 1
            self._refit_steps_last += 1
            yield
            if pose is None:
                continue
            e2 = ((_project(X, *pose, K) - x) ** 2).sum(-1)
            e2 = np.minimum(e2, _quantile80(e2) * 4.0 + 1e-9)  # trim outlier joints
            tot += float(e2.sum())
            n += len(e2)
        if cache is not None:
            cache["n"] = n
        return tot / n if n else float("inf")

    def _calib_pairs_cached(self, cache: dict | None, i: int, rec, offset: float, lidar: LidarBuffer):
        """:meth:`_calib_pairs` of record ``rec`` (the i-th of a refit) at ``offset``, through the refit's cache."""
        Xx = cache.get((i, offset)) if cache is not None else None
        if Xx is None:
            t, tids, x2, w2, _, match = rec
            Xx = self._calib_pairs(lidar, t + offset, tids, x2, w2, match)
            if cache is not None:
                cache[(i, offset)] = Xx
        return Xx

    @staticmethod
    def _calib_pairs(lidar, t_lidar, tids, x2, w2, match):
        """Pooled correspondences (X (N, 3), x (N, 2)) of a record's matched pairs at LiDAR time t_lidar,
        or () when there are fewer than PnP needs."""
        ids, X3, w3 = lidar.at(t_lidar)  # PCM joints
        if len(ids) == 0:
            return ()
        rows, cols = [], []
        for c_i, tid in enumerate(tids):
            lid = match.get(int(tid))
            if lid is None:
                continue
            a = np.searchsorted(ids, lid)
            if a < len(ids) and ids[a] == lid:
                rows.append(a)
                cols.append(c_i)
        if not rows:
            return ()
        X, x = _gather(X3, w3, x2, w2, np.array(rows), np.array(cols))
        return (X, x) if len(X) >= MIN_POINTS else ()

    def _calibrate(self, frame, K, coarse: bool) -> bool:
        """Estimate the clock offset and (without K) the focal length over the window, now. -> changed?"""
        refit = self._start_refit(frame, K, coarse)
        return self._apply_refit(run_steps(refit.steps), K) if refit is not None else False

    def _start_refit(self, frame, K, coarse: bool, walk: bool = False) -> _Refit | None:
        """Begin a refit over a snapshot of the window and of the LiDAR history (None: nothing to do)."""
        cfg = self.config
        self._refits += 1
        lidar = self._lidar.snapshot()  # the live buffer drops old frames while a time-sliced refit runs
        recs = self._calib_records(cfg.max_offset_s if coarse else self._offset + 0.05, lidar)
        if len(recs) < 3:
            return None
        est_f = self._estimate_focal(frame)
        est_o = cfg.estimate_offset and cfg.max_offset_s > 0
        if not (est_f or est_o):
            return None
        f0 = float(math.hypot(*frame.image_size))
        joint = self._pool_pose if (cfg.calib_joint_static and self._pool.static) else None
        steps = self._calibrate_steps(recs, lidar, np.array(K, float), self._offset, f0, est_f, est_o, coarse,
                                      focal_grid=not (coarse and self._f_calibrated and self.config.refit_local_focal),
                                      walk=walk, joint=joint,
                                      focal_prior=self._f_prior if (est_f and cfg.focal_prior) else None,
                                      offset_prior=self._o_prior if (est_o and cfg.offset_prior) else None,
                                      offset_known=self._o_calibrated)
        return _Refit(steps, coarse)

    def _advance_refit(self, budget_ms):
        """Run the refit in progress for about ``budget_ms`` ms of wall clock (None / 0: to completion; at
        least one step either way). -> its result (offset, focal, est_f, focal and offset information) once it has
        finished (the refit is then closed), else None."""
        r = self._refit
        clock = self._clock
        t_end = clock() + budget_ms * 1e-3 if budget_ms else None
        try:
            while True:
                next(r.steps)
                if t_end is not None and clock() >= t_end:
                    return None
        except StopIteration as stop:
            self._refit = None
            return stop.value
        except Exception as exc:  # never let a refit break tracking
            log.warning("camera %s: clock/focal refit abandoned (%s)", self.camera_id, exc)
            self._refit = None
            return None

    def _extrapolation_inflation(self, t_cam: float) -> float:
        """Variance factor of a frame whose LiDAR joints are extrapolated past the newest sweep: 1 + (h / tau)^2
        for a horizon h = t_cam + offset - newest sweep (s) > 0, else 1. Constant-velocity extrapolation of
        walking limbs errs more the further it reaches: the matcher's per-frame pose error at 75-100 ms
        past a sweep is 1.35-1.55x that at 0-25 ms (people2 / people5 / blackout orbits, seeds 0-2)."""
        rng = self._lidar.t_range
        if rng is None:
            return 1.0
        h = t_cam + self._offset - rng[1]
        return 1.0 + (h / self.config.extrapolation_tau_s) ** 2 if h > 0 else 1.0

    def _pool_survives(self, off0: float, f0: float, K: np.ndarray) -> bool:
        """Whether the static pool's frames stay valid after the clock offset moved from ``off0`` (s) and the
        focal length from ``f0`` (px) to K's: an offset move under ``pool_keep_offset_s`` shifts the LiDAR
        joints by ~1-4 cm; a focal move under ``pool_keep_focal`` moves depths by as little."""
        cfg = self.config
        return abs(self._offset - off0) < cfg.pool_keep_offset_s and abs(float(K[0, 0]) - f0) < cfg.pool_keep_focal * f0

    def _pool_focal_rules(self, f_refit: float) -> bool:
        """Whether a finished refit keeps the focal length the static pool holds (it still takes the refit's
        offset): the refit's frames are among the pool's, so it brings no new focal information, and its
        focal move would clear the pool -- when the pool's focal length is certain (``pool_focal_sigma``, as
        for taking it) and the refit's ``f_refit`` (px) lies within ``pool_focal_gate`` of its sigmas. Else the
        pool may be wrong (built under a wrong pair, or from frames fitted under a focal length far off: its
        expansion is first order) and the refit wins."""
        cfg = self.config
        if not (cfg.pool_focal_rules and self._pool.static and self._pool.focal is not None):
            return False
        f, info = self._pool.focal
        sigma = 1.0 / (f * math.sqrt(info))  # relative
        return sigma < cfg.pool_focal_sigma and abs(math.log(f_refit / f)) < cfg.pool_focal_gate * sigma

    def _take_pooled_focal(self, f: float, info: float) -> None:
        """A static camera without K: the focal length (px) pooled over the window, of information ``info``
        (1 / px^2), becomes the estimate when it is at least as certain as the refits' fused prior (which it
        then replaces: the pool holds more frames than a refit's window)."""
        lf, li = math.log(f), info * f * f  # in log focal: 1 / (relative error)^2
        if li < self._f_prior[1] or li < 1.0 / self.config.pool_focal_sigma ** 2:
            return
        self._f_est = f
        self._f_calibrated = True
        self._f_prior = (lf, li)

    def _apply_refit(self, out, K) -> bool:
        """Take a finished refit's (offset s, focal px, est_f, (log f, information) or None, (offset s,
        information) or None); K (3, 3) the intrinsics in use. -> changed?"""
        off, f, est_f, info, o_info = out
        if o_info is not None:
            self._o_prior = (o_info[0], o_info[1] * self.config.offset_prior_decay)
        moved = abs(off - self._offset) > 1e-9
        changed = moved or (est_f and abs(f - K[0, 0]) > 1e-6)
        self._offset = float(off)
        self._o_calibrated = True
        if est_f and self._pool_focal_rules(f):
            return moved  # the pool's focal length stands
        if est_f:
            self._f_est = float(f)
            self._f_calibrated = True
            if info is not None:
                self._f_prior = (info[0], info[1] * self.config.focal_prior_decay)
        return changed

    def _calibrate_steps(self, recs, lidar, K, off, f0, est_f: bool, est_o: bool, coarse: bool,
                         focal_grid: bool = True, walk: bool = False, joint=None, focal_prior=None,
                         offset_known: bool = False, offset_prior=None):
        """The refit's searches as a generator (a step per record LM): 1-D searches (grid, then Brent)
        minimising :meth:`_calib_cost` pooled over ``recs``, alternating focal and offset (coarse: the
        whole ranges, twice). K (3, 3) and ``off`` (s) are the values when the refit started; f0 =
        sqrt(w^2 + h^2) px, the focal range's reference. ``focal_prior`` (log f, information): the focal
        length fused over earlier refits and its inverse variance (1 / log-units^2); the focal searches
        then minimise the objective plus that prior, and the information grows by this window's.
        ``offset_prior`` (offset s, information 1 / s^2): the same for the clock offset, in the local offset
        searches. Returns (offset s, focal px, est_f, (log f, information) or None, (offset s, information)
        or None). ``offset_known``: ``off`` comes from an earlier refit (a coarse re-search then keeps it
        unless a far offset is clearly better)."""
        cfg = self.config
        f = float(K[0, 0])
        big = 1e12  # Brent needs finite values: an uncovered offset is just very bad

        cache: dict = {}
        seen: dict = {}

        def cost(o, fv):
            # the searches revisit points (the prior's focal length, the curvature's centre): each (offset,
            # focal) is evaluated once per refit, with its joint count
            hit = seen.get((o, fv))
            if hit is not None:
                cache["n"] = hit[1]
                return hit[0]
            c = yield from self._calib_cost_steps(recs, o, fv, K, lidar, cache, joint=joint)
            seen[(o, fv)] = (c, cache.get("n", 0))
            return c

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

        info = None
        for it in range(2 if coarse else 1):
            if est_f:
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
                for _walk in range(cfg.focal_walk_steps if g is not None and walk else 0):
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
                    o, val = yield from search_offset_steps(lambda o, f=f: cost(o, f), -m, m, coarse_step=0.05,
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
                if coarse and it == 0 and offset_known and cfg.offset_jump_check and o is not None \
                        and abs(o - off) > cfg.offset_jump_s:
                    # a re-search of a calibrated offset found a far minimum: gait is periodic, and with few
                    # people the objective has aliases within a percent of each other (even the true offset's
                    # cost is no lower), so a far jump must clearly beat the best offset near the current one
                    o2, val2 = yield from brent(lambda o, f=f: cost(o, f), max(off - 0.04, -m), min(off + 0.04, m), 2e-3)
                    if o2 is not None and not val < cfg.offset_jump_ratio * val2:
                        o, val = o2, val2
                if o is not None:
                    off = o
        if est_f and focal_prior is not None:
            # this window's information about log f (chi^2 curvature / 2 = n c'' / (2 c)), added to the prior's
            g, h = math.log(f), 0.05
            gain = yield from window_information(lambda k: cost(off, f if k == 0 else math.exp(g + k * h)), h)
            # a refit that moved the focal length by more than the prior's 2 sigma (or, without a prior, by more
            # than focal_prior_settle) is still converging from a poor start -- its per-record poses began at the
            # old focal length: no information is kept, the next refit searches freely
            i0 = focal_prior[1]
            reach = max(cfg.focal_prior_settle, 2.0 / math.sqrt(i0)) if i0 > 0 else cfg.focal_prior_settle
            info = (g, i0 + gain if abs(g - focal_prior[0]) < reach else 0.0)
        o_info = None
        if est_o and offset_prior is not None:
            h = cfg.offset_prior_step_s
            gain = yield from window_information(lambda k: cost(off + k * h, f), h)
            i0 = offset_prior[1]
            reach = max(0.02, 2.0 / math.sqrt(i0)) if i0 > 0 else 1e9
            if (i0 > 0 and abs(off - offset_prior[0]) >= reach) or (est_f and (info is None or info[1] <= 0)):
                o_info = (off, 0.0)  # a jump (an alias fixed), or a focal length still converging: start over
            else:
                o_info = (off, i0 + gain)  # the penalised minimum is the fused estimate
        return float(off), float(f), bool(est_f), info, o_info


@dataclass
class _Refit:
    """A clock/focal refit in progress: its step generator (returns (offset s, focal px, est_f, focal information,
    offset information)) and kind."""

    steps: object
    coarse: bool
    slot: int = 0  # the tracked-frame count it was scheduled at (0: acquisition)


_SUBSAMPLE_IDX: dict[tuple[int, int], np.ndarray] = {}


def _subsample(X, x, n):
    """At most n evenly spread rows of the correspondences (LM cost grows with the points; 60-odd
    joints of several people pin a pose as well as 300)."""
    N = len(X)
    if N <= n:
        return X, x
    idx = _SUBSAMPLE_IDX.get((N, n))
    if idx is None:
        if len(_SUBSAMPLE_IDX) > 4096:
            _SUBSAMPLE_IDX.clear()
        idx = _SUBSAMPLE_IDX[(N, n)] = np.linspace(0, N - 1, n).round().astype(np.int64)
    return X[idx], x[idx]  # fancy indexing copies: contiguous


def _quantile80(v: np.ndarray) -> float:
    """np.quantile(v, 0.8) (linear interpolation) of a 1-D array by partial sort, without its overhead."""
    n = len(v)
    h = 0.8 * (n - 1)
    lo = int(h)
    hi = min(lo + 1, n - 1)
    p = np.partition(v, (lo, hi)) if hi > lo else np.partition(v, lo)
    a, b = float(p[lo]), float(p[hi])
    g = h - lo
    d = b - a
    return b - d * (1.0 - g) if g >= 0.5 else a + d * g  # numpy's lerp


def _median(v: np.ndarray) -> float:
    """np.median of a 1-D array without its overhead (a sort; the steady-state path calls it per frame)."""
    s = np.sort(v)
    k = len(s)
    return float(s[k // 2]) if k % 2 else float(0.5 * (s[k // 2 - 1] + s[k // 2]))


def _project(X, R, t, K):
    pc = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(pc[:, 2] > 1e-3, pc[:, 2], np.nan)
        return np.stack([K[0, 0] * pc[:, 0] / z + K[0, 2], K[1, 1] * pc[:, 1] / z + K[1, 2]], axis=-1)


_EYE3 = np.eye(3)


def _rot_deg(Ra, Rb) -> float:
    """Angle (deg) between two rotation matrices (3, 3)."""
    c = (float(np.trace(Ra @ Rb.T)) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _centre_distance(a, b) -> float:
    """Distance (m) between the camera centres of poses a and b ((R world->camera, t, ...))."""
    return float(np.linalg.norm(-a[0].T @ a[1] + b[0].T @ b[1]))


def _same_branch(r, ref):
    """The rotation vector equivalent to ``r`` closest to ``ref`` (rvec charts wrap at pi)."""
    th = math.sqrt(float(r @ r))
    if th < 1e-9:
        return r
    axis = r / th
    best = r
    bd = float((r - ref) @ (r - ref))
    for k in (-1, 1):
        cand = axis * (th + 2 * np.pi * k)
        dc = float((cand - ref) @ (cand - ref))
        if dc < bd:
            best, bd = cand, dc
    return best


__all__ = ["CameraMatcher", "MatchingConfig", "MatcherState", "METHODS", "PoseFilter", "StaticPool", "assign",
           "reprojection_costs", "person_sizes"]
