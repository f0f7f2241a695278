"""Sensor-expandable fusion: the best SMPL-24 joints per person from one LiDAR and any cameras.

Stand-in for the paper's Sensor-expandable Pose Optimizer (SPO): instead of a learned
transformer, a per-person, per-frame weighted least-squares problem, solved by a damped,
bounded Gauss-Newton (Levenberg-Marquardt, :mod:`freecap_core.fusion_solve`) vectorised over people
(one 72x72 Cholesky solve per person and iteration, all cameras' terms in one vectorised pass),
warm-started from the data-only estimate and run to convergence. See ``docs/fusion.md`` for the
derivation and every weight.

Objective for person p at LiDAR time t (unknown X, (24, 3) metres, world = LiDAR frame)::

    sum_j  c_j^1.5 / s3d^2    |X_j - L_j|^2                         (LiDAR 3D keypoints)
  + sum_c sum_j  rho( q_cj |proj_c(X_j) - u_cj|^2 / s_c^2 )          (2D keypoints, Cauchy)
  + sum_b  1 / sb^2  (|X_child(b) - X_parent(b)| - l_b)^2            (bone lengths, held steady)
  + sum_j  1 / st^2   |X_j - Xpred_j|^2                              (temporal smoothness)
  + sum_j  wP_j       |X_j - T_j|^2                                  (posed template, joints not given)

``Xpred`` is a damped constant-velocity prediction from the track's last two fused frames
(a short causal window); ``l_b`` is a robust running estimate (median of de-biased samples)
of each bone's length per LiDAR track. Camera terms use each camera's *estimated* pose and K
(from :class:`~freecap_core.matching.CameraMatcher`), so no calibration is needed.

Sensor handling:
- Zero cameras, or none matching a person: the LiDAR, bone and temporal terms alone
  (the LiDAR-only fallback).
- A camera view is used only when its estimate has a pose and a usable status; its pixel
  scale ``s_c`` grows with the matcher's re-projection error, and a camera whose 2D keypoints
  disagree with the LiDAR joints beyond what LiDAR noise explains (median normalised residual
  above ``FusionConfig.gate``) is left out for that person and frame: a bad camera (wrong
  intrinsics, wrong pose, heavy noise, wrong match) cannot drag the result.
- Time alignment: views arrive up to half a camera period away from the LiDAR time. For each
  camera the fuser keeps the previous view it was given; when two views of a camera bracket
  (or precede) the LiDAR time, the matched tracks' 2D keypoints and the camera pose are
  interpolated (extrapolated at most ``max_extrapolation`` periods) to ``lidar.t``; a single
  view is used as is, down-weighted by ``1 / (1 + (dt / time_tau_s)^2)``.

A learned refiner (:mod:`freecap_core.refiner`) can be plugged in after the optimisation
through ``FusionConfig.refiner_path``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from .camera_facing import CameraFacing
from .errors import FrameError
from .frames import CameraEstimate, CameraKeypoints, FusedPersons, LidarPersons
from .fusion_bones import BoneSampleWindow, nanmedian, template_link_lengths, update_track_bones
from .fusion_camera_noise import CameraNoiseEstimate, direction_samples, variance_ratio_samples
from .fusion_hinges import STAND_IN_HINGE_LIMITS_DEG
from .fusion_lidar_noise import LOW_CONFIDENCE, STAND_IN_NOISE_TABLE, STAND_IN_OCCLUSION_FACTOR, lidar_sigma
from .fusion_smoother import FrameEvidence
from .fusion_solve import (
    HINGE_KINDS,
    HINGES,
    NUM_LINKS,
    CamStack,
    FusionObjective,
    SolveStats,
    data_terms,
    dense_system,
    hinge_distance,
    solve_damped,
)
from .geometry import matrix_to_rotvec, rotvec_to_matrix
from .posed_template import STAND_IN_LIMB_DIRECTION_SPREAD_DEG, TORSO_JOINTS, posed_template, posed_template_sigma
from .skeleton import COCO_TO_SMPL_DIRECT, NUM_BONES, NUM_JOINTS, SMPL_PARENTS, TEMPLATE_BONE_FRACTION
from .view_clock import CLOCK_AGREE_SIGMA, CLOCK_AGREE_TOL_S, clock_agrees, clock_provisional  # noqa: F401 (re-exported)

#: Camera estimate statuses whose pose the fuser trusts (others are ignored).
USABLE_STATUSES = ("ok", "tracking")
def fusable(est: CameraEstimate) -> bool:
    """Can this estimate's view be fused: a pose, a matched or coasting status (``USABLE_STATUSES``) and a clock
    offset that is not provisional (:func:`clock_provisional`)? The live fuser waits for the cameras it holds for."""
    return est.has_pose and est.status in USABLE_STATUSES and not clock_provisional(est)

#: 2D joints derived from COCO points (SMPL index, COCO indices averaged, pixel-std factor for
#: the anatomical offset between them: the neck sits ~1.5 cm above the shoulders' midpoint, the
#: head joint ~1.7 cm below the ears' midpoint on a 1.7 m person).
DERIVED_2D = ((12, (5, 6), 1.5), (15, (3, 4), 1.5))
#: Joints whose 2D detections are noisier (wrists and ankles).
EXTREMITY_JOINTS = np.array([7, 8, 20, 21], dtype=np.int64)


def _EXTREMITY_SCALE(factor: float) -> np.ndarray:
    s = np.ones(NUM_JOINTS)
    s[EXTREMITY_JOINTS] = factor
    return s


def _camera_scale(cams, ext: np.ndarray) -> np.ndarray:
    """(C, 24) each camera's per-joint pixel-std factor: the extremity scale ``ext`` (24,) times its measured noise
    ratio (``_CamObs.noise``; 1 where none)."""
    return np.stack([ext if c.noise is None else ext * c.noise for c in cams]) if cams else np.zeros((0, len(ext)))


#: The measured camera noise ratio is used within this range (x the modelled std). Below 0.5 it would undo the pixel
#: floor (``camera_floor_px``, applied before the ratio) and make a camera with exact keypoints (a replay, a bench)
#: weigh up to 1e4x more; above 3 a camera is more likely wrong (a pose or K off) than noisy, and the gate and
#: consistency test, which divide by the ratio, must still see it. The dev scenes' cameras measure 1.1-1.3, by joint
#: 0.65-1.75 (docs/experiments/camera-noise-2026-12-21e.md): the range binds on neither.
CAMERA_NOISE_RATIO_RANGE = (0.5, 3.0)

#: The range the LiDAR's measured noise ratio (``lidar_noise_memory``) is held in: the same as the cameras'
#: (:data:`CAMERA_NOISE_RATIO_RANGE`), so that a LiDAR model far off its configured table is followed at most 2x
#: stiffer or 3x looser than configured.
LIDAR_NOISE_RATIO_RANGE = CAMERA_NOISE_RATIO_RANGE

#: The smallest redundancy eigenvalue of a direction of a LiDAR joint's residual for its sample to be used
#: (:func:`~freecap_core.fusion_camera_noise.direction_samples`): on white LiDAR noise of known ratio (the core test,
#: ``tests/core/test_fusion_lidar_noise_vc.py``) the residuals along directions of redundancy 0.6-0.9 carry the
#: variance the linearised model gives them (0.694 read for 0.70), those below 0.3 a fifth of it (the linearised
#: objective overstates what links and priors take up there; ``docs/experiments/lidar-noise-vc-2026-12-21f.md``).
LIDAR_NOISE_MIN_REDUNDANCY = 0.6


def _keypoint_px_std(f, z, cfg: FusionConfig, ext: np.ndarray, quality):
    """A camera's 2D keypoint std, px, at depth ``z`` m for focal length ``f`` px: ``cfg.camera_sigma_m`` at that
    depth, floored at ``cfg.camera_floor_px``, times the joint's extremity scale ``ext`` (24,) and the camera's
    ``quality`` (broadcast)."""
    return np.maximum(f * cfg.camera_sigma_m / z, cfg.camera_floor_px) * ext * quality


@dataclass(frozen=True)
class FusionConfig:
    """Weights and gates of the fusion objective (units in each name).

    lidar_sigma_m: per-axis std of a LiDAR joint at the top confidence; lidar_noise_table: the
    LiDAR model's measured confidence -> relative error relation ((c, s), ...; std
    ``lidar_sigma_m * s(c)``; :mod:`freecap_core.fusion_lidar_noise`; the default is the synthetic
    stand-in's, fitted on the wide train split; None: the power law ``lidar_sigma_m / c **
    (lidar_conf_power / 2)``, a guess for a model never measured). lidar_occlusion_factor: the model's
    measured person-level multiplier of that std ((o, g_visible, g_occluded), ...) by the share o of the
    person's given joints below ``lidar_low_confidence`` in that frame (a more occluded person errs more on
    every joint; fitted together with the table, :func:`freecap_core.fusion_lidar_noise.fit_lidar_noise`;
    None: no factor). weigh_by_match_confidence: multiply a
    camera's 2D weights by the matcher's match confidence (off: the confidence falls with the
    2D/3D cost, i.e. with the very LiDAR error the camera could correct; a match's identity is
    checked by ``gate`` and the Cauchy loss instead). camera_sigma_m: std of a detected 2D
    keypoint at score 1, expressed in metres at the person (2D detectors err in proportion to
    the person's size in the image: ``sigma_px = f * camera_sigma_m / depth``, at least
    camera_floor_px); extremity_factor multiplies it at wrists and ankles. reproj_ref_px: a
    camera's pixel std is scaled by ``max(1, reproj_err_px / reproj_ref_px)``. cauchy_k: Cauchy loss scale in normalised units.
    gate: a camera whose median normalised residual against the LiDAR joints exceeds this is
    left out for that person. bone_sigma_m: std of the bone-length term. bone_window /
    bone_min_samples: history length and samples needed before the track's own bone estimate is used.
    bone_population_frac: until then, the links hold the template's lengths (1.7 m) at this relative std (how
    much a bone's length varies across people: heights ~6 %, builds ~3 %); None: those links are free (a
    track's first frames, and an occluded person's, whose readings give no bone samples, were then its LiDAR
    readings as they came).
    smooth_accel_mps2: acceleration std of the constant-velocity prior (its std is
    ``smooth_accel_mps2 * dt^2``, floored by smooth_floor_m). velocity_damping: fraction of the
    last velocity kept in the prediction. max_gap_s: a track unseen longer than this restarts.
    time_tau_s / max_extrapolation: time alignment of camera views (see module doc).
    min_score: 2D keypoints below this score are ignored. consistency_alpha: smoothing of each
    camera's running consistency with the LiDAR (its pixel std is scaled by
    ``max(1, running median normalised residual / 1.18)``, residuals against the detector and LiDAR std; its gate
    is tightened by the same ratio of residuals that also count its pose covariance's pixel std). max_iterations: work bound of the
    damped (Levenberg-Marquardt) solve, in iterations; max_step_m: no joint moves more per
    iteration; rel_tol / abs_tol / step_tol_m: its convergence test (an accepted step lowering the
    cost by less than ``max(rel_tol * cost, abs_tol)``, cost in normalised squared residuals / 2,
    or moving no joint more than step_tol_m). prior_sigma_m: std of the posed-template prior of the joints the LiDAR did not
    give (confidence 0 or NaN); prior_memory_s: a joint with evidence within this keeps the posture
    of the previous frame, an older one takes the neutral shape's; prior_posture_motion: that previous
    posture's prior std adds how far the posture moved in the last step (one frame on only).
    limb_direction_spread_deg: the measured direction spreads ((joint, neutral, continued), ...) degrees
    by which a placed limb bone is weighed between the neutral shape and its parent continued
    (:data:`freecap_core.posed_template.STAND_IN_LIMB_DIRECTION_SPREAD_DEG`, the synthetic motions'; None:
    the parent continued, swings in full). torso_fit_rms_m / torso_fit_sigmas: the posed
    template's rigid torso fit is rejected (no prior for that person) when it leaves the observed torso joints
    further (RMS, metres) than the larger of torso_fit_rms_m and torso_fit_sigmas times what their own LiDAR
    noise explains (occluded readings leave ~28 cm and still give the best placement there is; the prior's std
    carries their noise). bound_sigmas / unobserved_bound_m: a fused joint stays within
    ``bound_sigmas`` LiDAR stds (as weighted) of its LiDAR joint, and a
    joint the LiDAR did not give within ``bound_sigmas`` stds of its prior's own evidence error (what it
    was placed from, how far the posture moved), at least ``unobserved_bound_m``, of its prior (none: within
    ``bound_sigmas`` stds of its temporal prediction, at least ``2 * unobserved_bound_m``).
    hinge_limits_deg: bend ranges ((kind, least, largest), ...) degrees (0 = straight) of the
    hinges in :data:`freecap_core.fusion_solve.HINGES` (kinds knee, elbow, ankle, wrist; a kind
    left out has no range; None: no joint-angle prior); the default is the synthetic motions'
    knees and elbows, fitted on the wide train split (:mod:`freecap_core.fusion_hinges`; use
    ``ANATOMICAL_HINGE_LIMITS_DEG`` for real people). hinge_sigma_m: std of the soft root-to-end
    distance bound that holds a hinge inside its range.
    refine_cameras: refine each camera's pose every frame on the frame's data-only joint estimates,
    each weighed by its own covariance (a one-frame bundle adjustment with the people as the target),
    before the damped solve; refine_sigma_rad /
    refine_sigma_m: prior std of that correction around the matcher's pose; refine_min_points:
    joints a camera must see to be refined.
    refiner_path: optional ONNX refiner run after the optimisation.
    pose_cov_weighting: weigh a camera's 2D keypoints by their detector noise plus what the camera's pose
    covariance (``CameraEstimate.pose_cov``, the matcher's) does at the joint, projected (``docs/fusion.md``,
    "Pose covariance in the 2D weights"); a camera the fuser refines is weighed by its detector noise alone after
    the refinement (its pose is then the unknown fitted, not noise); a camera without a covariance is unchanged.
    camera_noise_memory / camera_noise_prior: each camera's modelled pixel std is multiplied by its measured ratio of
    actual to modelled 2D error, per joint group (:mod:`freecap_core.fusion_camera_noise`: the fused joints'
    re-projection residuals over their redundancy, the median of the last ``camera_noise_memory`` samples per camera
    and group (>= 0; 0: off, the std as modelled) with ``camera_noise_prior`` (>= 0) pseudo-samples of the model's
    ratio 1; ``docs/fusion.md``, "Camera noise measured while fusing"); camera_noise_leverage: "joint" (the data
    terms at each joint) or "full" (the whole objective) for what the solution took up of each observation
    (:meth:`Fuser._learn_camera_noise`).
    lidar_noise_memory / lidar_noise_prior: the LiDAR's modelled std (``lidar_sigma_m`` x table x occlusion factor)
    is multiplied by its measured ratio, per LiDAR sensor and joint group, estimated as the cameras' is (the same
    estimator, 3-D samples: the fused joints' residuals against the LiDAR joints over their redundancy in the whole
    objective; :meth:`Fuser._learn_lidar_noise`), memory (>= 0 samples; 0: off, the std as modelled, the default:
    applied, it undoes the std's deliberate inflation for correlated error and costs 4-7 mm J Err (PS); ``docs/
    fusion.md``) and prior (>= 0 pseudo-samples of ratio 1), held in :data:`LIDAR_NOISE_RATIO_RANGE`.
    report_evidence: also give each frame's own evidence (the fused joints with the causal
    temporal prior taken out, and their covariance) in ``Fuser.last_evidence``, for the fixed-lag
    smoother (:mod:`freecap_core.fusion_smoother`); it costs one 72x72 inverse per person.
    """

    lidar_sigma_m: float = 0.045
    lidar_conf_power: float = 1.5
    lidar_noise_table: tuple[tuple[float, float], ...] | None = STAND_IN_NOISE_TABLE
    lidar_occlusion_factor: tuple[tuple[float, float, float], ...] | None = STAND_IN_OCCLUSION_FACTOR
    lidar_low_confidence: float = LOW_CONFIDENCE
    camera_sigma_m: float = 0.02
    extremity_factor: float = 1.6
    camera_floor_px: float = 1.0
    reproj_ref_px: float = 30.0
    cauchy_k: float = 3.0
    weigh_by_match_confidence: bool = False
    gate: float = 4.0
    bone_sigma_m: float = 0.005
    bone_window: int = 120
    bone_min_samples: int = 3
    bone_prior_frac: float = 0.04
    bone_noise_sigma_m: float = 0.03
    bone_population_frac: float | None = 0.07
    smooth_accel_mps2: float = 30.0
    smooth_floor_m: float = 0.004
    velocity_damping: float = 0.8
    max_gap_s: float = 0.5
    time_tau_s: float = 0.04
    max_extrapolation: float = 1.0
    min_score: float = 0.2
    max_iterations: int = 30
    max_step_m: float = 0.25
    rel_tol: float = 1e-4
    abs_tol: float = 0.0
    step_tol_m: float = 2e-5
    prior_sigma_m: float = 0.08
    prior_memory_s: float = 0.5
    prior_posture_motion: bool = True
    torso_fit_rms_m: float = 0.15
    torso_fit_sigmas: float = 2.0
    limb_direction_spread_deg: tuple[tuple[int, float, float], ...] | None = STAND_IN_LIMB_DIRECTION_SPREAD_DEG
    bound_sigmas: float = 5.0
    hinge_limits_deg: tuple[tuple[str, float, float], ...] | None = STAND_IN_HINGE_LIMITS_DEG
    hinge_sigma_m: float = 0.01
    unobserved_bound_m: float = 0.3
    consistency_alpha: float = 0.1
    refine_cameras: bool = True
    refine_sigma_rad: float = 0.01
    refine_sigma_m: float = 0.1
    refine_min_points: int = 20
    refiner_path: str | None = None
    report_evidence: bool = False
    pose_cov_weighting: bool = True
    camera_noise_memory: int = 2000
    camera_noise_prior: float = 100.0
    camera_noise_leverage: str = "joint"
    lidar_noise_memory: int = 0
    lidar_noise_prior: float = 100.0

    def __post_init__(self):
        for name in ("lidar_sigma_m", "lidar_conf_power", "lidar_low_confidence", "bone_noise_sigma_m", "camera_sigma_m", "extremity_factor", "camera_floor_px", "reproj_ref_px", "cauchy_k", "gate", "bone_sigma_m",
                     "smooth_accel_mps2", "smooth_floor_m", "max_gap_s", "time_tau_s"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise FrameError(f"FusionConfig.{name}: must be a finite number > 0, got {v!r}")
        for name in ("max_step_m", "rel_tol", "step_tol_m", "prior_sigma_m", "bound_sigmas", "unobserved_bound_m",
                     "hinge_sigma_m", "torso_fit_rms_m", "torso_fit_sigmas",
                     "prior_memory_s"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise FrameError(f"FusionConfig.{name}: must be a finite number > 0, got {v!r}")
        for entry in self.hinge_limits_deg or ():
            if (len(entry) != 3 or entry[0] not in HINGE_KINDS or not np.isfinite(entry[1:]).all()
                    or not 0.0 <= entry[1] <= entry[2] <= 180.0):
                raise FrameError(f"FusionConfig.hinge_limits_deg: expected (kind in {sorted(set(HINGE_KINDS))}, "
                                 f"least, largest) with 0 <= least <= largest <= 180 degrees, got {entry!r}")
        if self.bone_population_frac is not None and not (np.isfinite(self.bone_population_frac)
                                                          and self.bone_population_frac > 0):
            raise FrameError(f"FusionConfig.bone_population_frac: must be None or a finite number > 0, "
                             f"got {self.bone_population_frac!r}")
        if self.camera_noise_memory < 0 or not 0 <= self.camera_noise_prior <= 1e5:
            raise FrameError("FusionConfig: camera_noise_memory must be >= 0 and camera_noise_prior in [0, 1e5] "
                             "pseudo-samples (held as an array)")
        if self.lidar_noise_memory < 0 or not 0 <= self.lidar_noise_prior <= 1e5:
            raise FrameError("FusionConfig: lidar_noise_memory must be >= 0 and lidar_noise_prior in [0, 1e5] "
                             "pseudo-samples (held as an array)")
        if self.camera_noise_leverage not in ("joint", "full"):
            raise FrameError(f"FusionConfig.camera_noise_leverage: 'joint' or 'full', got {self.camera_noise_leverage!r}")
        if self.max_iterations < 1 or self.bone_window < 1 or self.bone_min_samples < 1:
            raise FrameError("FusionConfig: max_iterations, bone_window and bone_min_samples must be >= 1")


@dataclass(frozen=True)
class CameraView:
    """One camera frame and what the matcher said about it (same camera, same seq)."""

    frame: CameraKeypoints
    estimate: CameraEstimate

    def __post_init__(self):
        if self.frame.camera_id != self.estimate.camera_id:
            raise FrameError(f"CameraView: frame of {self.frame.camera_id!r} with the estimate of {self.estimate.camera_id!r}")
        if self.frame.seq != self.estimate.seq:
            raise FrameError(f"CameraView {self.frame.camera_id}: frame seq {self.frame.seq} != estimate seq {self.estimate.seq}")


@dataclass
class _Track:
    """Per-LiDAR-track state: last fused frames (for the temporal prior) and bone-length history."""

    times: deque = field(default_factory=lambda: deque(maxlen=2))
    joints: deque = field(default_factory=lambda: deque(maxlen=2))
    bone_samples: BoneSampleWindow = field(default_factory=lambda: BoneSampleWindow(120))
    bone_lengths: np.ndarray | None = None  # (NUM_LINKS,): the 23 bones, then the sibling links
    window: deque | None = None  # fused joints/conf for the refiner
    last_seen: float = -np.inf
    evidence_t: np.ndarray = field(default_factory=lambda: np.full(NUM_JOINTS, -np.inf))  # (24,) last time with evidence


@dataclass(frozen=True)
class _CamObs:
    """One camera's observations aligned to the LiDAR time, for the people of this frame."""

    camera_id: str
    R: np.ndarray  # (3, 3) R_cam_from_world
    t: np.ndarray  # (3,)
    K: np.ndarray  # (3, 3)
    uv: np.ndarray  # (P, 24, 2) px, NaN where none
    w: np.ndarray  # (P, 24) weights (score x time weight [x match confidence])
    quality: float  # multiplies the pixel std (>= 1)
    pose_cov: np.ndarray | None = None  # (6, 6) the matcher's pose covariance (rvec rad, centre m), None: unknown
    w_det: np.ndarray | None = None  # (P, 24) the weights before the pose covariance's share (None: not weighed)
    noise: np.ndarray | None = None  # (24,) the measured ratio of actual to modelled pixel std (None: 1)
    pose_var_px2: np.ndarray | None = None  # (P, 24) px^2 per axis: what the pose covariance gives at each joint


class _IndexOf:
    """A frame's track ids to their rows, for whole arrays of ids at once (built once per frame).

    ids: (P,) the frame's track ids; where an id repeats, its last row (as a dict built in order would give).
    """

    def __init__(self, ids: np.ndarray):
        ids = np.asarray(ids).astype(np.int64, copy=False).reshape(-1)
        self.order = np.argsort(ids, kind="stable")
        self.sorted = ids[self.order]

    def rows(self, tids: np.ndarray) -> np.ndarray:
        """Rows (M,) int64 of the ids ``tids`` (M,) int64, -1 where not in the frame."""
        if not len(self.sorted):
            return np.full(len(tids), -1, np.int64)
        k = np.searchsorted(self.sorted, tids, side="right") - 1
        kc = np.maximum(k, 0)
        return np.where((k >= 0) & (self.sorted[kc] == tids), self.order[kc], -1)


_DERIVED_J = np.array([j for j, _, _ in DERIVED_2D])
_DERIVED_A = np.array([ia for _, (ia, _), _ in DERIVED_2D])
_DERIVED_B = np.array([ib for _, (_, ib), _ in DERIVED_2D])
_DERIVED_F2 = np.array([factor**2 for _, _, factor in DERIVED_2D])


def _no_obs(P: int) -> tuple[np.ndarray, np.ndarray]:
    """A view's keypoints where it observed no one: uv (P, 24, 2) px all NaN, w (P, 24) all 0."""
    return np.full((P, NUM_JOINTS, 2), np.nan), np.zeros((P, NUM_JOINTS))


def _views_obs(views: Sequence[CameraView], index_of: _IndexOf, P: int, min_score: float,
               by_match_confidence: bool) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """Matched 2D keypoints of each view in SMPL slots, all views' matches at once: per view uv (P, 24, 2) px
    (NaN where none) and w (P, 24), or None where the view matched no person of the frame."""
    out: list[tuple[np.ndarray, np.ndarray] | None] = [None] * len(views)
    live, m_list, mc_list = [], [], []
    for k, view in enumerate(views):
        est = view.estimate
        if len(est.matches) == 0:
            continue
        m = np.asarray(est.matches, dtype=np.int64).reshape(-1, 2)
        mc = np.asarray(est.match_confidence, dtype=float)[: len(m)]
        live.append(k)
        m_list.append(m[: len(mc)])
        mc_list.append(mc)
    if not live:
        return out
    V = len(live)
    m, mc = np.concatenate(m_list), np.concatenate(mc_list)
    vk = np.repeat(np.arange(V), [len(a) for a in m_list])  # (M,) the live view of each match
    ndet = np.array([views[k].frame.num_detections for k in live])
    first = np.concatenate([[0], np.cumsum(ndet)[:-1]])  # each live view's first detection in the stacked ones
    p = index_of.rows(m[:, 0])
    keep = (p >= 0) & (m[:, 1] >= 0) & (m[:, 1] < ndet[vk])
    if not keep.any():
        return out
    p, det, mc, vk = p[keep], m[keep, 1], mc[keep], vk[keep]
    if not by_match_confidence:  # a match is a match: its identity is checked by the fuser's own gate
        mc = (mc > 0).astype(float)
    rows = first[vk] + det
    kp_all = np.concatenate([np.asarray(views[k].frame.keypoints, dtype=float).reshape(-1, 17, 2) for k in live])[rows]
    sc_all = np.concatenate([np.asarray(views[k].frame.scores, dtype=float).reshape(-1, 17) for k in live])[rows]
    uv = np.full((V, P, NUM_JOINTS, 2), np.nan)
    w = np.zeros((V, P, NUM_JOINTS))
    kp = kp_all[:, COCO_TO_SMPL_DIRECT[:, 0]]
    sc = sc_all[:, COCO_TO_SMPL_DIRECT[:, 0]]
    ok = np.isfinite(kp).all(axis=-1) & (sc >= min_score)
    slots = COCO_TO_SMPL_DIRECT[:, 1]
    uv[vk[:, None], p[:, None], slots] = np.where(ok[..., None], kp, np.nan)
    w[vk[:, None], p[:, None], slots] = np.where(ok, sc * mc[:, None], 0.0)
    # the derived joints (DERIVED_2D), all at once: the mean of two keypoints at the lower score, down-weighted
    fin = np.isfinite(kp_all).all(axis=-1)  # (M, 17)
    s2 = np.minimum(sc_all[:, _DERIVED_A], sc_all[:, _DERIVED_B])  # (M, D)
    good = (s2 >= min_score) & fin[:, _DERIVED_A] & fin[:, _DERIVED_B]
    gi, gd = np.nonzero(good)
    if len(gi):
        # row by row, as the joints one at a time did: a later derived joint's slot overwrites an earlier one's
        order = np.argsort(gd, kind="stable")
        gi, gd = gi[order], gd[order]
        uv[vk[gi], p[gi], _DERIVED_J[gd]] = 0.5 * (kp_all[gi, _DERIVED_A[gd]] + kp_all[gi, _DERIVED_B[gd]])
        w[vk[gi], p[gi], _DERIVED_J[gd]] = s2[gi, gd] * mc[gi] / _DERIVED_F2[gd]
    for n in np.unique(vk).tolist():
        out[live[n]] = (uv[n], w[n])
    return out


def _sign(x: float) -> float:
    """np.sign of one float: -1, 0 or 1 (0 for -0.0), NaN for NaN."""
    return float("nan") if x != x else float((x > 0) - (x < 0))


def _track_bones(tracks) -> np.ndarray:
    """Each track's bone lengths (P, 23) m: its estimate, or a 1.70 m template's until it has one."""
    return np.array([tr.bone_lengths[:NUM_BONES] if tr.bone_lengths is not None else 1.7 * TEMPLATE_BONE_FRACTION
                     for tr in tracks])


class Fuser:
    """Stateful multi-person fuser (one per site). See the module docstring for the objective.

    >>> import numpy as np
    >>> from freecap_core.frames import LidarPersons
    >>> L = np.zeros((1, 24, 3)); L[0, :, 2] = np.linspace(0, 1, 24)
    >>> f = Fuser().process(LidarPersons("lidar0", 0.0, 0, [7], L, np.ones((1, 24)), L.mean(1)), [])
    >>> f.person_ids.tolist(), f.sensors
    ([7], (('lidar0',),))
    """

    def __init__(self, config: FusionConfig | None = None):
        self.config = config or FusionConfig()
        self._tracks: dict[int, _Track] = {}
        self._last_view: dict[str, CameraView] = {}
        # per camera (gate, detector) running median normalised residuals: against everything the camera says it
        # knows (detector, LiDAR, its pose covariance), for its gate; against the detector and LiDAR only, for its
        # quality (the weights' std factor)
        self._consistency: dict[str, tuple[float, float]] = {}
        self._refiner = None
        self.last_solve: SolveStats | None = None  # what the damped solve did on the last frame
        self.last_evidence: FrameEvidence | None = None  # with ``report_evidence``: the last frame's own evidence
        self.camera_facing = CameraFacing()  # the cameras' front/back test of the LiDAR persons, before fusion
        #: each camera's measured 2D noise ratio (``camera_noise_memory``; None: off)
        self.camera_noise = (CameraNoiseEstimate(self.config.camera_noise_memory, self.config.camera_noise_prior)
                             if self.config.camera_noise_memory > 0 else None)
        #: diagnostics of the last frame's noise samples: (observing camera (M,), the stack's observations, sample q
        #: (M,), usable (M,), leverage 2 - tr R_i (M,), residual over the modelled std (M, 2), ratio in use (M,),
        #: camera ids, qualities (C,), redundancy R_i (M, 2, 2)); None until a frame with cameras
        self.last_camera_noise_samples = None
        #: each LiDAR sensor's measured 3-D joint noise ratio (``lidar_noise_memory``; None: off), the same estimator
        self.lidar_noise = (CameraNoiseEstimate(self.config.lidar_noise_memory, self.config.lidar_noise_prior, dof=1)
                            if self.config.lidar_noise_memory > 0 else None)
        #: diagnostics of the last frame's LiDAR samples: (person (M,), joint (M,), sample q (M,), usable (M,), ratio
        #: in use (M,), redundancy (M, 3, 3), whitened residual (M, 3)); None until a frame with LiDAR joints
        self.last_lidar_noise_samples = None
        if self.config.refiner_path is not None:
            from .refiner import OnnxRefiner

            self._refiner = OnnxRefiner(self.config.refiner_path)

    def forget_camera(self, camera_id: str) -> None:
        """Drop what the fuser keeps per camera (its last view, consistency and measured noise): the camera left.
        A camera that comes back starts again as a new one."""
        self._last_view.pop(camera_id, None)
        self._consistency.pop(camera_id, None)
        if self.camera_noise is not None:
            self.camera_noise.forget(camera_id)

    # ------------------------------------------------------------------ camera alignment
    def _camera_obs(self, views: Sequence[CameraView], t: float, ids: np.ndarray) -> list[_CamObs]:
        cfg = self.config
        index_of = _IndexOf(ids)  # once per frame, for every view's matches
        P = len(ids)
        by_cam: dict[str, list[CameraView]] = {}
        for v in views:
            by_cam.setdefault(v.estimate.camera_id, []).append(v)
        chosen = []  # (camera id, the nearest usable view, the bracketing pair or None)
        for cid, vs in by_cam.items():
            prev = self._last_view.get(cid)
            cand = sorted({v.estimate.seq: v for v in ([prev] if prev is not None else []) + vs}.values(),
                          key=lambda v: v.estimate.t_lidar)
            self._last_view[cid] = max(vs, key=lambda v: v.estimate.t_lidar)
            usable = [v for v in cand if fusable(v.estimate)]
            if not usable:
                continue
            # the two usable views nearest to t, preferring a pair that brackets it
            dts = np.array([v.estimate.t_lidar - t for v in usable])
            order = np.argsort(np.abs(dts)).tolist()
            b = usable[order[0]]
            pair = None
            if len(usable) >= 2:
                sign0 = _sign(float(dts[order[0]]))
                other = [k for k in order[1:] if _sign(float(dts[k])) != sign0]
                a = usable[other[0]] if other else usable[order[1]]
                period = abs(a.estimate.t_lidar - b.estimate.t_lidar)
                if 1e-6 < period <= 0.25:
                    pair = (a, b) if a.estimate.t_lidar < b.estimate.t_lidar else (b, a)
            chosen.append((cid, b, pair))
        # every chosen view's matched keypoints, all views at once
        needed = [v for _, b, pair in chosen for v in ((b,) if pair is None else pair)]
        obs_of = dict(zip(map(id, needed), _views_obs(needed, index_of, P, cfg.min_score, cfg.weigh_by_match_confidence)))
        # the bracketing pairs' keypoints interpolated to t, all pairs at once (Q, P, 24) where either view matched
        pairs = [k for k, (_, _, pair) in enumerate(chosen)
                 if pair is not None and (obs_of[id(pair[0])] is not None or obs_of[id(pair[1])] is not None)]
        interpolated = {}
        if pairs:
            ta = np.array([chosen[k][2][0].estimate.t_lidar for k in pairs])
            tb = np.array([chosen[k][2][1].estimate.t_lidar for k in pairs])
            alpha = np.clip((t - ta) / (tb - ta), -cfg.max_extrapolation, 1.0 + cfg.max_extrapolation)
            sides = [[obs_of[id(chosen[k][2][s])] or _no_obs(P) for k in pairs] for s in (0, 1)]
            uva, uvb = (np.stack([o[0] for o in side]) for side in sides)
            wa, wb = (np.stack([o[1] for o in side]) for side in sides)
            al = alpha[:, None, None, None]
            both = (wa > 0) & (wb > 0)
            uv = np.where(both[..., None], (1 - al) * uva + al * uvb, np.nan)
            w = np.where(both, np.minimum(wa, wb), 0.0)
            # tracks only in the nearer view: use it with its time weight
            near_b = np.abs(tb - t) <= np.abs(ta - t)
            near_uv = np.where(near_b[:, None, None, None], uvb, uva)
            near_w = np.where(near_b[:, None, None], wb, wa)
            dt_near = np.where(near_b, tb - t, ta - t)
            only = ~both & (near_w > 0)
            uv = np.where(only[..., None], near_uv, uv)
            w = np.where(only, near_w / (1.0 + (dt_near / cfg.time_tau_s) ** 2)[:, None, None], w)
            tq = np.clip(ta + alpha * (tb - ta), ta, tb)
            any_w = w.reshape(len(pairs), -1).any(1)
            for n, k in enumerate(pairs):
                if any_w[n]:
                    interpolated[k] = (uv[n], w[n], float(alpha[n]), float((tq[n] - ta[n]) / (tb[n] - ta[n])))
        pending = []  # (camera id, uv, w, estimate, R or None, the bracketing pair's slerp inputs)
        for k, (cid, b, pair) in enumerate(chosen):
            if pair is None:
                obs = obs_of[id(b)]
                if obs is None:  # no person of this frame matched in it
                    continue
                uv, w = obs
                dt = b.estimate.t_lidar - t
                w = w / (1.0 + (dt / cfg.time_tau_s) ** 2)
                if not w.any():
                    continue
                pending.append((cid, uv, w, b.estimate, b.estimate.R_cam_from_world, b.estimate.t_cam_from_world))
                continue
            if k not in interpolated:  # neither view matched a person of this frame, or no weight is left
                continue
            va, vb = pair
            uv, w, a_k, frac = interpolated[k]
            tc = (1 - a_k) * va.estimate.t_cam_from_world + a_k * vb.estimate.t_cam_from_world
            pending.append((cid, uv, w, vb.estimate, (va.estimate.R_cam_from_world, vb.estimate.R_cam_from_world,
                                                      frac), tc))
        # the bracketing pairs' rotations, slerped for all cameras of the frame at once
        slerp = [k for k, item in enumerate(pending) if isinstance(item[4], tuple)]
        if slerp:
            Ra = [np.asarray(pending[k][4][0], float) for k in slerp]
            rel = np.stack([ra.T @ np.asarray(pending[k][4][1], float) for k, ra in zip(slerp, Ra)])
            frac = np.array([pending[k][4][2] for k in slerp])
            steps = rotvec_to_matrix(matrix_to_rotvec(rel) * frac[:, None])
            for n, k in enumerate(slerp):
                cid, uv, w, est, _, tc = pending[k]
                pending[k] = (cid, uv, w, est, Ra[n] @ steps[n], tc)
        out = []
        for cid, uv, w, est, R, tc in pending:
            q = est.reproj_err_px / cfg.reproj_ref_px if np.isfinite(est.reproj_err_px) else 1.0
            out.append(_CamObs(cid, np.asarray(R, float), np.asarray(tc, float), np.asarray(est.K, float), uv, w, max(1.0, q),
                               None if est.pose_cov is None else np.asarray(est.pose_cov, float),
                               noise=None if self.camera_noise is None
                               else np.clip(self.camera_noise.ratio(cid), *CAMERA_NOISE_RATIO_RANGE)))
        return out

    # ------------------------------------------------------------------ main entry point
    def process(self, lidar: LidarPersons, views: Sequence[CameraView] = ()) -> FusedPersons:
        """Fuse one LiDAR persons frame with the camera views nearest to ``lidar.t``.

        lidar: people with SMPL-24 joints (P, 24, 3) metres, world frame. views: any number
        of :class:`CameraView` (possibly none; two views of one camera are used as a bracketing
        pair). Returns :class:`~freecap_core.frames.FusedPersons` with the fused joints, per-track
        bone lengths (23 per person, metres) and the contributing sensor ids.
        """
        if not isinstance(lidar, LidarPersons):
            raise FrameError(f"lidar: expected LidarPersons, got {type(lidar).__name__}")
        for v in views:
            if not isinstance(v, CameraView):
                raise FrameError(f"views: expected CameraView items, got {type(v).__name__}")
        lidar = self.camera_facing.process(lidar, views)  # a person the cameras see facing the other way is turned
        cfg = self.config
        t = lidar.t
        ids = lidar.track_ids
        P = len(ids)
        self._prune(t)
        cams = self._camera_obs(views, t, ids) if P else []
        if P == 0:
            if cfg.report_evidence:
                self.last_evidence = self._evidence(np.zeros((0, NUM_JOINTS, 3)), None, None, None)
            return FusedPersons(t, lidar.seq, ids, np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS)),
                                np.zeros((0, NUM_BONES)), ())
        cL = np.where(np.all(np.isfinite(lidar.joints), axis=-1), lidar.confidence, 0.0)  # NaN joint = not seen
        L = np.where(cL[..., None] > 0, lidar.joints, 0.0)
        seen = cL > 0
        tracks = [self._tracks.setdefault(int(i), _Track(bone_samples=BoneSampleWindow(cfg.bone_window))) for i in ids]

        sL = lidar_sigma(cL, cfg.lidar_sigma_m, cfg.lidar_noise_table, cfg.lidar_conf_power,
                         cfg.lidar_occlusion_factor, cfg.lidar_low_confidence)  # (P, 24), inf: not given
        # the LiDAR's measured noise ratio per joint (1: off or never seen), held in its range
        ratio_L = (np.ones(NUM_JOINTS) if self.lidar_noise is None
                   else np.clip(self.lidar_noise.ratio(str(lidar.sensor_id)), *LIDAR_NOISE_RATIO_RANGE))
        sL = sL * ratio_L
        any_unseen = bool(np.any(~seen))
        torso_gate = self._torso_fit_gate(sL, seen) if any_unseen else None
        # (P, 24) m: how far each joint's posture may have moved since the track's last fused frame
        moved = self._posture_motion(tracks, t) if any_unseen and cfg.prior_posture_motion else None
        # (P, 24) m: how far each joint placed from the observed ones inherits their error; the same for every
        # shape posed on this frame's joints (below), so computed once
        s_placed = posed_template_sigma(np.where(seen, sL, np.nan), seen) if any_unseen else None

        # ---- the template posed by the observed joints: the prior of the joints the LiDAR did not give
        bones = _track_bones(tracks)
        previous = np.array([tr.joints[-1] if len(tr.joints) else np.full((NUM_JOINTS, 3), np.nan) for tr in tracks])
        recent = np.array([t - tr.evidence_t <= cfg.prior_memory_s for tr in tracks])  # (P, 24)
        # placed here only to start a new track's unseen joints (its prediction below); stage 2 places them again
        if np.any(np.array([len(tr.times) == 0 for tr in tracks]) & np.any(~seen, axis=1)):
            prior, prior_ok, _ = self._prior(L, seen, bones, cL, previous, recent, torso_gate, sL, moved, s_placed)
        else:
            prior, prior_ok = np.full((P, NUM_JOINTS, 3), np.nan), np.zeros((P, NUM_JOINTS), bool)
        centroid = (L * cL[..., None]).sum(1) / np.maximum(cL.sum(1), 1e-9)[:, None]
        fallback = np.where(prior_ok[..., None], prior, centroid[:, None, :])
        fallback = np.where(np.isfinite(fallback), fallback, centroid[:, None, :])

        # ---- temporal prediction (a new track: the LiDAR joints, the posed template where none)
        pred = np.where(seen[..., None], L, fallback)
        w_t = np.zeros(P)
        for k, tr in enumerate(tracks):
            if len(tr.times) == 0:
                continue
            dt = t - tr.times[-1]
            if dt <= 0:
                pred[k] = tr.joints[-1]
                w_t[k] = 1.0 / cfg.smooth_floor_m**2
                continue
            if len(tr.times) == 2 and tr.times[-1] > tr.times[0]:
                vel = (tr.joints[-1] - tr.joints[0]) / (tr.times[-1] - tr.times[0])
                pred[k] = tr.joints[-1] + cfg.velocity_damping * vel * dt
                s = max(cfg.smooth_accel_mps2 * dt * dt, cfg.smooth_floor_m)
            else:
                pred[k] = tr.joints[-1]
                s = max(2.0 * dt, cfg.smooth_floor_m)  # unknown velocity: up to ~2 m/s
            w_t[k] = 1.0 / s**2

        # ---- LiDAR term (per joint isotropic information)
        wL = np.where(cL > 0, 1.0 / np.where(cL > 0, sL, 1.0) ** 2, 0.0)  # (P, 24) information, 1/m^2

        if cfg.pose_cov_weighting and cams:
            cams = self._pose_weighted(cams, np.where(seen[..., None], L, pred))

        # ---- gate cameras against the LiDAR joints, per person; track each camera's consistency
        used = np.zeros((P, len(cams)), bool)
        ext = _EXTREMITY_SCALE(cfg.extremity_factor)
        sL1 = np.minimum(sL, 1.0)  # (P, 24) m, the same for every camera
        seen_c = cL > 0.05
        if cams:  # every camera at once: (C, P, 24) arrays
            Rc = np.stack([cam.R for cam in cams])  # (C, 3, 3)
            Kc = np.stack([cam.K for cam in cams])
            pc = L[None] @ np.swapaxes(Rc, -1, -2)[:, None] + np.stack([cam.t for cam in cams])[:, None, None, :]
            z = pc[..., 2]
            valid_all = (np.stack([cam.w for cam in cams]) > 0) & (z > 0.1) & seen_c
            fc = (0.5 * (Kc[:, 0, 0] + Kc[:, 1, 1]))[:, None, None]  # (C, 1, 1) px
            qc = np.array([cam.quality for cam in cams])[:, None, None]
            ext_c = _camera_scale(cams, ext)[:, None, :]  # (C, 1, 24)
            with np.errstate(invalid="ignore", divide="ignore"):
                uvL = (pc[..., :2] / z[..., None] * np.stack([Kc[:, 0, 0], Kc[:, 1, 1]], -1)[:, None, None, :]
                       + Kc[:, None, None, :2, 2])
                z1 = np.maximum(z, 0.1)
                # the keypoints' pixel std at depth z (C, P, 24) px, and the LiDAR joint's std in pixels added
                sig_c = _keypoint_px_std(fc, z1, cfg, ext_c, qc)
                # and the pixel variance the camera's own pose covariance gives at the joint (``_pose_weighted``):
                # a camera whose pose is uncertain (a phone that just joined) is gated by what it says it knows,
                # as its weights are; a pose wrong beyond its covariance still sits far out
                s_pose2 = np.stack([np.zeros(z.shape[1:]) if cam.pose_var_px2 is None else cam.pose_var_px2
                                    for cam in cams])
                var_det = (sL1 * fc / z1) ** 2 + sig_c**2  # px^2: the LiDAR joint's and the detector's
                d_all = np.linalg.norm(uvL - np.stack([cam.uv for cam in cams]), axis=-1)  # (C, P, 24) px
                r_all = d_all / np.sqrt(var_det + s_pose2)
                r_det = np.where(valid_all, d_all / np.sqrt(var_det), np.nan)
            r_all = np.where(valid_all, r_all, np.nan)  # (C, P, 24) normalised residuals, NaN where not valid
            cnt_all = valid_all.sum(2)  # (C, P)
            # each person's median residual in each camera (C, P), all cameras in one sort
            meds = nanmedian(np.where(cnt_all[..., None] > 0, r_all, 0.0), axis=2)
        for c, cam in enumerate(list(cams)):
            r, valid, med = r_all[c], valid_all[c], meds[c]
            used[:, c] = (cnt_all[c] >= 3) & (med <= cfg.gate)
            # camera-level consistency: running median normalised residual over all its people;
            # a consistent camera sits at the Rayleigh median 1.18, a wrong K/pose/noisy one above.
            # The gate's reads the residuals against what the camera says it knows (its pose covariance too): a
            # phone that just joined with a pose a few degrees off and saying so is not gated out by its own
            # honest uncertainty; a pose wrong beyond its covariance still sits far above 1.18. The quality's
            # (the data weights' std factor) reads them against the detector and LiDAR only, as before: the
            # weights take the pose share as independent per-joint noise (``_pose_weighted``), while a pose error
            # is one systematic offset over all joints and frames, which the factor still absorbs
            if np.any(valid):
                frame_gate, frame_det = float(np.median(r[valid])), float(np.median(r_det[c][valid]))
                ema_gate, ema_det = self._consistency.get(cam.camera_id, (frame_gate, frame_det))
                ema_gate += cfg.consistency_alpha * (frame_gate - ema_gate)
                ema_det += cfg.consistency_alpha * (frame_det - ema_det)
                self._consistency[cam.camera_id] = (ema_gate, ema_det)
                cams[c] = replace(cam, quality=cam.quality * max(1.0, ema_det / 1.18))
                q = max(1.0, ema_gate / 1.18)
                used[:, c] &= med <= cfg.gate * min(q, 2.0) / q  # a doubtful camera gets a tighter gate

        # ---- stage 1: data-only estimate (block diagonal: LiDAR + cameras), for bone samples
        x = np.where(cL[..., None] > 0, L, pred)
        stack = self._stack(cams, used)
        eps = 1e-2 / cfg.lidar_sigma_m**2  # keeps unobserved joints near the prediction
        for _ in range(2):
            H, g = self._data_terms(x, L, wL, stack)
            H = H + eps * np.eye(3)
            g = g + eps * (x - pred)
            x = x - np.linalg.solve(H, g[..., None])[..., 0]
        # data-only joint covariance (P, 24, 3, 3) m^2: the camera refinement's target uncertainty; rescaled to the
        # LiDAR's nominal per-joint noise for de-biasing bone samples (the weighting sigma also absorbs correlated noise)
        cov_data = np.linalg.inv(H)
        self._update_bones(tracks, x, cov_data * (cfg.bone_noise_sigma_m / cfg.lidar_sigma_m) ** 2)
        x_data = x

        # ---- stage 2: the full objective (data, links, temporal, prior), damped and converged
        # a track without its own bone estimate yet (its first frames; an occluded person's, whose joints give no
        # samples, for longer) is held by the template's links at a population std, not left free
        own = np.array([tr.bone_lengths is not None for tr in tracks])
        ell = np.array([tr.bone_lengths if tr.bone_lengths is not None else np.full(NUM_LINKS, np.nan) for tr in tracks])
        wb = np.isfinite(ell) / cfg.bone_sigma_m**2  # (P, NL)
        wb_hinge = wb
        if cfg.bone_population_frac is not None and not np.all(own):
            tmpl = template_link_lengths()
            ell = np.where(own[:, None], ell, tmpl)
            wb = np.where(own[:, None], wb, 1.0 / (cfg.bone_population_frac * tmpl) ** 2)
        ell = np.where(np.isfinite(ell), ell, 0.0)
        use_prev = np.zeros((P, NUM_JOINTS), bool)
        if any_unseen:  # place the prior with this frame's bone lengths
            bones = _track_bones(tracks)
            prior, prior_ok, use_prev = self._prior(L, seen, bones, cL, previous, recent, torso_gate, sL, moved,
                                                    s_placed)
        # a prior is as good as the joints it was placed from: its std adds theirs (an occluded ankle's 16 cm
        # under a foot placed below it), so that the reading is not counted twice; the previous frame's
        # posture adds how far the posture moved since (a swinging leg's ankle moves 0.5 m in 0.1 s)
        wP = np.zeros((P, NUM_JOINTS))
        s_evid = np.zeros((P, NUM_JOINTS))
        if np.any(~seen & prior_ok):
            s_from = np.nan_to_num(s_placed, nan=0.0)
            s_move = np.nan_to_num(moved) if moved is not None else 0.0
            s_evid = np.sqrt(s_from**2 + np.where(use_prev, s_move, 0.0) ** 2)
            wP = np.where(~seen & prior_ok, 1.0 / (cfg.prior_sigma_m**2 + s_evid**2), 0.0)
        prior = np.where(wP[..., None] > 0, prior, 0.0)
        dmin, dmax, wF = self._hinge_limits(ell, wb_hinge)  # hinges need the track's own lengths
        if cfg.refine_cameras and cams:
            # each camera's pose refined on the frame's data-only joints (stage 1) before the one damped solve, each
            # target weighed by its own covariance (docs/fusion.md, "Solver"): the fused joints of a
            # first solve made a target only as good, at a second solve's cost (docs/experiments/fuse-cost-2026-12-22.md).
            # The pose is the unknown of the refinement, not noise: it weighs the views by their detector noise alone,
            # and a refined camera's views are weighed so in the solve (its pose error is what was corrected)
            base = [cam if cam.w_det is None else replace(cam, w=cam.w_det) for cam in cams]
            refined = self._refine_cameras(base, x_data, used, cov_data)
            if any(r is not b for r, b in zip(refined, base)):
                cams = [cam if r is b else r for r, b, cam in zip(refined, base, cams)]
                stack = self._stack(cams, used)
        objective = FusionObjective(L, wL, stack, cfg.cauchy_k, w_t + eps, pred, ell, wb, prior, wP, dmin, dmax, wF)
        x = np.where(wP[..., None] > 0, prior, x)  # start the joints the LiDAR did not give at their prior
        x, stats = self._solve(x, objective)
        if self.camera_noise is not None and objective.stack is not None:
            self._learn_camera_noise(x, objective, cams, stats)
        # the frame's own evidence (one 72 x 72 inverse per person), for the smoother and the LiDAR's noise samples
        evidence = (self._evidence(x, objective, w_t, pred, stats.matrix)
                    if cfg.report_evidence or (self.lidar_noise is not None and stats.blocks is not None) else None)
        if self.lidar_noise is not None:
            self._learn_lidar_noise(objective, stats, evidence, str(lidar.sensor_id), ratio_L)
        if cfg.report_evidence:
            self.last_evidence = evidence
        x = self._bound(x, L, sL, np.where(wP[..., None] > 0, prior, pred), wP > 0, w_t, s_evid)
        self.last_solve = stats

        # ---- outputs and state
        cam_conf = np.zeros((P, NUM_JOINTS))
        for c, cam in enumerate(cams):
            cam_conf += np.where(used[:, c, None], np.clip(cam.w, 0, 1), 0.0)
        conf = np.clip(cL + 0.5 * cam_conf, 0.0, 1.0)
        if self._refiner is not None:
            x = self._refine(tracks, x, conf)
        for k, tr in enumerate(tracks):
            tr.times.append(t)
            tr.joints.append(x[k].copy())
            tr.last_seen = t
            tr.evidence_t = np.where(conf[k] > 0, t, tr.evidence_t)
        bones_out = _lengths(x)
        for k, tr in enumerate(tracks):
            if tr.bone_lengths is not None:
                held = tr.bone_lengths[:NUM_BONES]
                bones_out[k] = np.where(np.isfinite(held), held, bones_out[k])
        sensors = tuple((lidar.sensor_id,) + tuple(cam.camera_id for c, cam in enumerate(cams) if used[k, c]) for k in range(P))
        return FusedPersons(t, lidar.seq, ids, x, conf, bones_out, sensors, lidar.body_pose, lidar.body_pose_sigma_rad)

    # ------------------------------------------------------------------ pieces
    def _learn_camera_noise(self, x: np.ndarray, objective: FusionObjective, cams: list[_CamObs], stats: SolveStats):
        """Add this frame's samples of each camera's noise ratio (:mod:`freecap_core.fusion_camera_noise`): every used
        observation's whitened re-projection residual r_i (2,) at the solution x (P, 24, 3) m, whitened by its own
        redundancy R_i (2, 2), q_i = r_i^T R_i^-1 r_i / 2 (:func:`variance_ratio_samples`).

        *Which weight where.* The residual is whitened by the observation's modelled weight w_i (score x time x the
        pose covariance's share: the model's inverse variance, over the modelled std), r_i = sqrt(w_i) e_i: the
        ratio s is the error's std over the model's, and the Cauchy factor is the solve's robustness, not a claim
        about the error (a Gaussian inlier at 1.4 sigma already gets 0.82 of its weight): whitening by it would read
        every camera 7 % low. What the solution took up of the error is set by the weights the solve used,
        w_eff,i = w_i / (1 + |e_i|^2 / k^2) (IRLS at convergence is the weighted least squares with these). With
        weights that are not the inverse variances the residual's covariance is not I - H but the sandwich

            R_i = I - 2 w_eff,i B_i S_j B_i^T + w_i B_i S_j M_j S_j B_i^T

        (linearised, weights held fixed; B_i (2, 3) the whitened Jacobian, S_j the inverse of the solve's
        information N with the weights used, S_j M_j S_j the solution's covariance at the joint with M = N - D,
        D = sum_k w_eff,k (1 - w_eff,k / w_k) B_k^T B_k over the joint's observations: the information the weights
        used claim beyond what they deliver). With w_eff = w it is I - w B_i S_j B_i^T, the usual redundancy; the old
        form 2 - tr(w_eff B S B^T) mixed the two (w in the residual, w_eff in the leverage) and held only then.
        ``camera_noise_leverage`` "joint": N from the data terms at the joint alone (the LiDAR joint and every
        camera's observation of it, as the solve's first stage); "full": the solve's whole Gauss-Newton matrix
        inverted (links, time, priors too; one (72, 72) inverse per person; (S M S)_jj = S_jj - sum_k S_jk D_k S_kj).
        Against the synthetic truth's ratio (``docs/experiments/camera_noise_study.py --oracle``), "joint" reads
        -2 to +7 % on ``ten_people_4cams`` (quick) and +10 / +20 % on ``mixed5`` (two cameras), "full" -7 to -15 %
        and -13 / -17 %: leaving out the links and time over-states the leverage (reads high); the whole objective's
        is exact only if every other weight is right, and the LiDAR's is modelled at 1.33x its per-frame error
        (reads low). The exact sample and the sandwich moved each camera by -2 to +3 % (they nearly cancel there:
        the redundancy's eigenvalue ratio is 0.6-0.8 at the median). Figures:
        ``docs/experiments/camera-noise-exact-2026-12-21f.md``."""
        cfg = self.config
        st = objective.stack
        ob = st.observations
        if len(ob.p) == 0:
            return
        _, _, c = np.nonzero(np.moveaxis(st.has, 0, -1))  # the observing camera, in the observations' order
        pc = np.einsum("mij,mj->mi", ob.R, x[ob.p, ob.j]) + ob.t
        z = pc[:, 2]
        ok = z > 0.1
        zs = np.where(ok, z, 1.0)
        ab = pc[:, :2] / zs[:, None]
        sig = np.maximum(ob.sig0 / np.maximum(zs, 0.1), ob.floor)
        e = (ob.f2 * ab + ob.c2 - ob.uv0) / sig[:, None]  # (M, 2) residual over the modelled std
        w = np.where(ok, ob.w, 0.0)  # the modelled weight (inverse variance over the modelled std)
        w_eff = w / (1.0 + (e * e).sum(-1) / cfg.cauchy_k**2)  # the solve's weight (IRLS)
        B = (ob.f2 / (zs * sig)[:, None])[..., None] * (ob.R[:, :2] - ab[..., None] * ob.R[:, None, 2])  # (M, 2, 3)
        BtB = np.einsum("mai,maj->mij", B, B)
        # the information the weights used claim beyond what they deliver, per observed joint (U, 3, 3)
        Dj = np.add.reduceat((BtB * (w_eff - np.where(w > 0, w_eff * w_eff / np.where(w > 0, w, 1.0), 0.0))[:, None, None])
                             .reshape(-1, 9), ob.starts).reshape(-1, 3, 3)
        run = np.repeat(np.arange(len(ob.starts)), np.diff(np.r_[ob.starts, len(ob.p)]))  # (M,) joint of each
        if cfg.camera_noise_leverage == "full":
            n = x.shape[1]
            cov = np.linalg.inv(dense_system(stats.blocks)).reshape(len(x), n, 3, n, 3)
            D = np.zeros((len(x), n, 3, 3))
            D.reshape(-1, 3, 3)[ob.slot] = Dj
            Sj = cov[ob.p, ob.j, :, ob.j, :]  # (M, 3, 3)
            SMS = Sj - np.einsum("pjakb,pkbc,pkcjd->pjad", cov, D, cov, optimize=True)[ob.p, ob.j]
        else:  # the data terms at each observed joint: LiDAR + every camera's observation of it (+ stage 1's eps)
            Hj = np.add.reduceat((BtB * w_eff[:, None, None]).reshape(-1, 9), ob.starts).reshape(-1, 3, 3)
            wl = objective.wL.reshape(-1)[ob.slot] + 1e-2 / cfg.lidar_sigma_m**2
            Sj_u = np.linalg.inv(Hj + wl[:, None, None] * np.eye(3))  # (U, 3, 3)
            Sj, SMS = Sj_u[run], (Sj_u - Sj_u @ Dj @ Sj_u)[run]
        red = (np.eye(2) - 2.0 * w_eff[:, None, None] * np.einsum("mai,mij,mbj->mab", B, Sj, B)
               + w[:, None, None] * np.einsum("mai,mij,mbj->mab", B, SMS, B))  # (M, 2, 2) the redundancy R_i
        lev = 2.0 - np.trace(red, axis1=1, axis2=2)  # (M,) its trace's complement (tr H_i when w_eff = w)
        q, good = variance_ratio_samples(e * np.sqrt(w)[:, None], red)
        good &= ok & (ob.w > 0)
        used = _camera_scale(cams, np.ones(NUM_JOINTS))[c, ob.j]  # (M,) the ratio each was weighed with
        self.last_camera_noise_samples = (c, ob, q, good, lev, e, used, [cam.camera_id for cam in cams],
                                          np.array([cam.quality for cam in cams]), red)
        # all cameras' samples in one update (the same as one update per camera in camera order, to the bit)
        self.camera_noise.update_frame([cam.camera_id for cam in cams], c[good], ob.j[good], q[good], used[good])

    def _learn_lidar_noise(self, objective: FusionObjective, stats: SolveStats, ev, sensor_id: str,
                           used_ratio: np.ndarray):
        """Add this frame's samples of the LiDAR's noise ratio (the cameras' estimator, 3-D samples): every given
        LiDAR joint's residual r = (z_j - L_j) sqrt(wL_j) (3,) at the frame's own evidence ``ev`` z (P, 24, 3) m (the
        solution with the temporal term taken out: :meth:`_evidence`), whitened by
        the weight it was solved with, over its redundancy R = I - wL_j C_jj (3, 3), C the evidence's covariance
        (the inverse of the objective's Gauss-Newton matrix without the temporal term: links, priors, cameras);
        q = r^T R^-1 r / 3 (:func:`variance_ratio_samples`), used_ratio (24,) the ratio it was weighed with.

        *Why without the temporal term.* The LiDAR model's errors are correlated from frame to frame (lag-one 0.6 at
        10 Hz, :data:`~freecap_core.fusion_lidar_noise.STAND_IN_NOISE_CORRELATION_TIME_S`): the prediction, made from
        the previous fused frames, carries part of this frame's error and is no independent evidence on it.

        *Per direction.* On white LiDAR noise of known ratio the linearised R holds along its well-determined
        eigen-directions (eigenvalue 0.6-0.9: 0.694 read for 0.70) but not along weak ones (0.1-0.3: the residual a
        fifth of the predicted variance; not explained), so each direction with eigenvalue above
        :data:`LIDAR_NOISE_MIN_REDUNDANCY` gives one chi2_1 sample (:func:`direction_samples`; the whole 3-D
        r^T R^-1 r / 3 read 0.52 for 0.70). The LiDAR term has no robust loss (its weight is the model's), so R is the
        plain redundancy; the cameras' Cauchy weights' share (the sandwich's D) is left out.

        *Off by default.* On the stand-in it reads the per-frame error (0.66-0.68 against 0.73-0.75 of the model,
        not applied), which is not the weight the fuser needs (``lidar_sigma_m`` is 1.33x it for the error's
        correlation): applied, J Err (PS) is 4-7 mm worse on every bench row
        (``docs/experiments/lidar-noise-vc-2026-12-21f.md``).
        One (72, 72) inverse per person."""
        if stats.blocks is None:
            return
        wL = objective.wL  # (P, 24) 1/m^2, 0 where not given
        p, j = np.nonzero(wL > 0)
        if len(p) == 0:
            return
        S = ev.cov[p, j]  # (M, 3, 3) m^2
        w = wL[p, j]
        r = (ev.joints[p, j] - objective.L[p, j]) * np.sqrt(w)[:, None]
        red = np.eye(3) - w[:, None, None] * S
        q, good = direction_samples(r, red, LIDAR_NOISE_MIN_REDUNDANCY)  # (M, 3)
        used = np.broadcast_to(used_ratio[j][:, None], q.shape)
        jj = np.broadcast_to(j[:, None], q.shape)
        self.last_lidar_noise_samples = (p, j, q, good, used, red, r)
        self.lidar_noise.update(sensor_id, jj[good], q[good], used[good])

    def _pose_weighted(self, cams: list[_CamObs], X: np.ndarray) -> list[_CamObs]:
        """The cameras with each 2D weight scaled by ``s_det^2 / (s_det^2 + s_pose^2)``: s_det the keypoint's pixel
        std (``f camera_sigma_m / depth``, floored, x extremity x quality), s_pose the pixel std (per axis, the
        trace's half) that the camera's pose covariance (``pose_cov`` (6, 6) of (rvec of R_cam_from_world rad,
        centre m)) gives at the joint X (P, 24, 3) m: J Sigma J^T with J = d(u, v)/d(rvec, centre) =
        A [-[Xc]x J_l(rvec), -R], A the projection's Jacobian at Xc = R (X - centre), J_l SO(3)'s left Jacobian.
        A camera without a covariance (a calibrated one) is unchanged."""
        from .geometry import matrix_to_rotvec, skew

        cfg = self.config
        ext = _EXTREMITY_SCALE(cfg.extremity_factor)
        out = list(cams)
        # the cameras with a covariance, all at once: (C', P, 24) arrays
        ks = [c for c, cam in enumerate(cams) if cam.pose_cov is not None and np.all(np.isfinite(cam.pose_cov))]
        if not ks:
            return out
        R = np.stack([cams[c].R for c in ks])  # (C', 3, 3)
        K = np.stack([cams[c].K for c in ks])
        S = np.stack([cams[c].pose_cov for c in ks])  # (C', 6, 6)
        r = matrix_to_rotvec(R)  # (C', 3)
        th = np.linalg.norm(r, axis=-1)[:, None, None]
        Kx = skew(r)
        small = th < 1e-8
        ths = np.where(small, 1.0, th)
        Jl = np.where(small, np.eye(3), np.eye(3) + (1 - np.cos(ths)) / ths**2 * Kx
                      + (ths - np.sin(ths)) / ths**3 * Kx @ Kx)  # (C', 3, 3)
        Xc = X[None] @ np.swapaxes(R, -1, -2)[:, None] + np.stack([cams[c].t for c in ks])[:, None, None, :]
        z = np.maximum(Xc[..., 2], 0.1)  # (C', P, 24)
        fx, fy = K[:, 0, 0, None, None], K[:, 1, 1, None, None]
        A = np.zeros(Xc.shape[:3] + (2, 3))
        A[..., 0, 0], A[..., 0, 2] = fx / z, -fx * Xc[..., 0] / z**2
        A[..., 1, 1], A[..., 1, 2] = fy / z, -fy * Xc[..., 1] / z**2
        Jr = -skew(Xc) @ Jl[:, None, None]  # (C', P, 24, 3, 3) d Xc / d rvec
        J = np.concatenate([A @ Jr, A @ -R[:, None, None]], -1)  # (C', P, 24, 2, 6)
        s_pose2 = 0.5 * ((J @ S[:, None, None]) * J).sum(axis=(-2, -1))  # (C', P, 24): the trace of J S J^T, halved
        q = np.array([cams[c].quality for c in ks])[:, None, None]
        # the modelled detector std, not times the measured noise ratio: the ratio is measured against the whole
        # modelled std (detector and pose share, as the solve weighs) and multiplies both (``_stack``)
        s_det = _keypoint_px_std(0.5 * (fx + fy), z, cfg, ext, q)
        share = s_det**2 / (s_det**2 + np.maximum(s_pose2, 0.0))
        for n, c in enumerate(ks):
            out[c] = replace(cams[c], w=cams[c].w * share[n], w_det=cams[c].w, pose_var_px2=np.maximum(s_pose2[n], 0.0))
        return out

    def _evidence(self, x, objective, w_t, pred, matrix=None) -> FrameEvidence:
        """This frame's own evidence (:class:`~freecap_core.fusion_smoother.FrameEvidence`) at the solution x
        (P, 24, 3) m: the objective without its temporal term (w_t (P,) 1/m^2 towards pred (P, 24, 3)) is
        minimised by one Newton step from x (at x the full gradient is zero, so the evidence's gradient is
        ``-w_t (x - pred)``), and its Gauss-Newton matrix's inverse gives the covariance. ``matrix`` (P, 72, 72):
        the full objective's Gauss-Newton matrix at x (the solve's, :attr:`SolveStats.matrix`); the temporal
        term's weight is taken off its diagonal (the same matrix as built without the term, to rounding);
        None: built again."""
        P = len(x)
        if P == 0:
            return FrameEvidence(np.zeros((0, NUM_JOINTS, 3)), np.zeros((0, NUM_JOINTS, 3, 3)))
        if matrix is None:
            eps = objective.w_t - w_t  # the small weight that keeps unobserved directions finite stays
            _, H, _ = replace(objective, w_t=eps).system(x)
        else:  # the temporal term's block is w_t I on every joint
            H = matrix.copy()
            H.reshape(P, -1)[:, ::3 * NUM_JOINTS + 1] -= w_t[:, None]
        cov = np.linalg.inv(H)  # (P, 72, 72) m^2
        z = x + (cov @ (w_t[:, None, None] * (x - pred)).reshape(P, -1, 1)).reshape(P, NUM_JOINTS, 3)
        blocks = cov.reshape(P, NUM_JOINTS, 3, NUM_JOINTS, 3)[:, np.arange(NUM_JOINTS), :, np.arange(NUM_JOINTS), :]
        return FrameEvidence(z, np.moveaxis(blocks, 0, 1))

    def _torso_fit_gate(self, sL, seen):
        """The largest RMS residual (P,) metres that the posed template's torso fit may leave on the observed
        torso joints: ``torso_fit_rms_m``, or ``torso_fit_sigmas`` times the RMS residual that their own noise
        gives (sqrt(3) x the harmonic RMS of their per-axis stds sL (P, 24) metres, as in
        :func:`~freecap_core.posed_template.posed_template_sigma`), whichever is larger. A fit to occluded
        readings (16 cm per axis) leaves about 28 cm: it is the best placement there is, and the prior's
        std carries that noise; rejecting it left the person's unobserved joints with no prior at all."""
        cfg = self.config
        obs = seen[:, TORSO_JOINTS]
        info = np.where(obs, 1.0 / np.where(obs, sL[:, TORSO_JOINTS], 1.0) ** 2, 0.0).sum(-1)
        sigma = np.sqrt(np.maximum(obs.sum(-1), 1) / np.maximum(info, 1e-12))  # (P,) m per axis
        return np.maximum(cfg.torso_fit_rms_m, cfg.torso_fit_sigmas * np.sqrt(3.0) * sigma)

    def _prior(self, L, seen, bones, cL, previous, recent, torso_gate, sL, moved=None, s_placed=None):
        """The prior (P, 24, 3) metres of the joints the LiDAR did not give, where it holds (P, 24) bool, and
        where it is the previous skeleton's posture (P, 24) bool.

        The previous skeleton posed by this frame's joints for a joint that had evidence within
        ``prior_memory_s`` (it keeps its posture), else the template posed by them (a joint never
        seen follows the template, and does not drift with its own past estimates). ``s_placed`` (P, 24) m:
        ``posed_template_sigma`` of this frame's observed joints, when the caller has it (else computed here).
        """
        sig = np.where(seen, sL, np.nan)
        if s_placed is None:
            s_placed = posed_template_sigma(sig, seen)
        tmpl, ok_t = posed_template(L, seen, bones, weights=cL, max_torso_rms_m=torso_gate, sigma=sig,
                                    direction_spread_deg=self.config.limb_direction_spread_deg, sigma_placed=s_placed)
        ok = np.broadcast_to(ok_t[:, None], seen.shape)
        use_prev = recent & ~seen & np.all(np.isfinite(previous), axis=(1, 2))[:, None]
        if not np.any(use_prev):
            return tmpl, ok, use_prev
        spread = None  # (P, 24) rad: how far each bone of the previous posture may have turned since
        if moved is not None:
            spread = np.concatenate([np.full((len(L), 1), np.nan),
                                     np.maximum(moved[:, 1:] / np.maximum(bones, 1e-3), 0.05)], axis=1)
        prev, ok_p = posed_template(L, seen, bones, weights=cL, previous=previous, max_torso_rms_m=torso_gate,
                                    sigma=sig, direction_spread_deg=self.config.limb_direction_spread_deg,
                                    previous_spread_rad=spread, sigma_placed=s_placed)
        use_prev &= ok_p[:, None]
        return np.where(use_prev[..., None], prev, tmpl), ok | use_prev, use_prev

    def _hinge_limits(self, ell, wb):
        """Range (dmin, dmax) (P, 8) metres of each hinge's root-to-end distance (:data:`HINGES`) and its
        weight (P, 8) 1/m^2, from the held bone lengths ``ell`` (P, NL) and ``hinge_limits_deg``;
        weight 0 where either bone has no estimate yet (``wb`` 0) or the hinge kind has no range."""
        cfg = self.config
        lim = {k: (a, b) for k, a, b in (cfg.hinge_limits_deg or ())}
        rng = np.array([lim.get(k, (np.nan, np.nan)) for k in HINGE_KINDS], dtype=float)  # (8, 2) deg
        b1, b2 = HINGES[:, 1] - 1, HINGES[:, 2] - 1  # bone index of a joint = joint - 1
        l1, l2 = ell[:, b1], ell[:, b2]
        dmin = hinge_distance(l1, l2, np.deg2rad(np.nan_to_num(rng[:, 1], nan=180.0)))  # most bent
        dmax = hinge_distance(l1, l2, np.deg2rad(np.nan_to_num(rng[:, 0], nan=0.0)))  # straightest
        on = np.isfinite(rng[:, 0])[None, :] & (wb[:, b1] > 0) & (wb[:, b2] > 0)
        return dmin, dmax, np.where(on, 1.0 / cfg.hinge_sigma_m**2, 0.0)

    def _solve(self, x, objective):
        cfg = self.config
        return solve_damped(x, objective, max_iterations=cfg.max_iterations, max_step_m=cfg.max_step_m,
                            rel_tol=cfg.rel_tol, abs_tol=cfg.abs_tol, step_tol_m=cfg.step_tol_m)

    def _posture_motion(self, tracks, t) -> np.ndarray:
        """How far (P, 24) metres each joint's posture may have moved since the track's last fused frame: its
        speed relative to the pelvis over the last two fused frames times the time since, when that is at most
        1.5 of their step (NaN otherwise: a track with fewer than two frames, or back after a gap). A previous
        posture is a prior only as good as the posture is still."""
        out = np.full((len(tracks), NUM_JOINTS), np.nan)
        for k, tr in enumerate(tracks):
            step = tr.times[-1] - tr.times[0] if len(tr.times) == 2 else 0.0
            # one frame on only (the rate is measured over one step): after a gap a swinging limb has not kept
            # going one way, and the prior stays the posture's own (tried: the rate over the gap, linear or as
            # a random walk; docs/experiments/fusion-limb-priors-2026-12-21.md)
            if step > 0 and tr.times[-1] < t <= tr.times[-1] + 1.5 * step:
                a, b = tr.joints[0], tr.joints[-1]
                rate = np.linalg.norm((b - b[0]) - (a - a[0]), axis=-1) / step  # (24,) m/s
                out[k] = rate * (t - tr.times[-1])
        return out

    def _bound(self, x, L, sL, prior, has_prior, w_t, s_prior=None):
        """Keep every joint within what its evidence allows (metres, (P, 24, 3) in and out).

        A LiDAR joint of per-axis std sL (P, 24) metres (inf: not given): within ``bound_sigmas * sL``
        of the LiDAR joint; a joint the LiDAR did not give: within ``bound_sigmas * s_prior`` (P, 24) metres
        of its prior (the std of the evidence it was placed from; None: 0), at least ``unobserved_bound_m``, or,
        without one, within ``bound_sigmas`` stds of its temporal prediction (the std ``1 / sqrt(w_t)``, w_t (P,) 1/m^2; at least ``2 * unobserved_bound_m``; a new track, w_t 0, has no
        prediction to bound it to): after a gap of 0.5 s a velocity extrapolation is no anchor (a foot
        clamped 0.6 m from it ended 1.2 m from its ankle, across the held bone).
        """
        cfg = self.config
        seen = np.isfinite(sL)
        anchor = np.where(seen[..., None], L, prior)
        with np.errstate(divide="ignore"):
            s_pred = np.where(w_t > 0, 1.0 / np.sqrt(np.maximum(w_t, 1e-300)), np.inf)  # (P,) m
        free = np.maximum(2.0 * cfg.unobserved_bound_m, cfg.bound_sigmas * s_pred)[:, None]
        r_prior = cfg.unobserved_bound_m if s_prior is None else np.maximum(cfg.unobserved_bound_m,
                                                                           cfg.bound_sigmas * s_prior)
        radius = np.where(seen, cfg.bound_sigmas * np.where(seen, sL, 0.0), np.where(has_prior, r_prior, free))
        d = x - anchor
        n = np.linalg.norm(d, axis=-1)
        over = n > radius
        if not np.any(over):
            return x
        return np.where(over[..., None], anchor + d * (radius / np.maximum(n, 1e-12))[..., None], x)

    def _stack(self, cams: list[_CamObs], used: np.ndarray) -> CamStack | None:
        """Stack the cameras (and the per-person gate ``used`` (P, C)) for :meth:`_data_terms`."""
        if not cams:
            return None
        cfg = self.config
        K = np.stack([c.K for c in cams])
        f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])
        q = np.array([c.quality for c in cams])
        ext = _camera_scale(cams, _EXTREMITY_SCALE(cfg.extremity_factor))  # (C, 24)
        uv = np.stack([c.uv for c in cams])
        w = np.stack([c.w for c in cams])
        has = used.T[:, :, None] & (w > 0)
        return CamStack(
            R=np.stack([c.R for c in cams]), t=np.stack([c.t for c in cams]),
            f2=np.stack([K[:, 0, 0], K[:, 1, 1]], -1), c2=K[:, :2, 2],
            uv0=np.where(has[..., None], uv, 0.0), w=w, has=has,
            sig0=(f * cfg.camera_sigma_m * q)[:, None] * ext, floor=(cfg.camera_floor_px * q)[:, None] * ext,
        )

    def _data_terms(self, x, L, wL, st: CamStack | None):
        """Block-diagonal LiDAR + camera system H (P, 24, 3, 3), g (P, 24, 3) (see :func:`fusion_solve.data_terms`)."""
        H, g, _ = data_terms(x, L, wL, st, self.config.cauchy_k)
        return H, g

    def _refine_cameras(self, cams: list[_CamObs], x: np.ndarray, used: np.ndarray,
                        target_cov: np.ndarray | None = None) -> list[_CamObs]:
        """Refine every camera's pose on this frame's joint estimates (the people as calibration target), all
        cameras at once.

        Per camera, Gauss-Newton on the 6-DOF correction (world-frame rotation of the camera frame, then a
        translation) of the Cauchy-robust re-projection error of every used person's joints x (P, 24, 3)
        metres (``used`` (P, C): the per-person camera gate), each residual's covariance the keypoint's pixel
        variance s^2 I and, with ``target_cov`` (P, 24, 3, 3) m^2 (the joints' covariance), the target's own in
        the image, ``s^2 I + J S J^T`` with J = d(u, v)/dX at the joint (errors in both variables: a joint known
        to 15 cm along the ray and 1 cm across it weighs as its 1 cm across, less so off the optical axis, where
        the depth error moves it in the image; one placed only by the temporal prediction weighs nearly nothing; the
        target includes this camera's own views, tried without them in docs/experiments/refine-leave-one-out-2026-12-22.md),
        with a prior keeping it near the matcher's pose
        (``refine_sigma_rad``, ``refine_sigma_m``); 3 steps at most, a camera stopping once its step is below
        1e-6. The cameras' joints are laid out padded, (C', n_max) for the C' cameras refined (padding rows
        weigh 0), so that each step is one batched call per operation whatever the number of cameras. Returns
        the cameras, each unchanged (the same object) when it sees fewer than ``refine_min_points`` joints.
        """
        cfg = self.config
        picks = []  # (camera index, person rows, joint rows) of the cameras refined
        for c, cam in enumerate(cams):
            pi, ji = np.nonzero(used[:, c, None] & (cam.w > 0))  # row-major order (as a mask takes)
            if len(pi) >= cfg.refine_min_points:
                picks.append((c, pi, ji))
        if not picks:
            return list(cams)
        nc = len(picks)
        n_max = max(len(pi) for _, pi, _ in picks)
        Xw = np.zeros((nc, n_max, 3))
        uv = np.zeros((nc, n_max, 2))
        w = np.zeros((nc, n_max))
        ext = np.ones((nc, n_max))
        Sw = np.zeros((nc, n_max, 3, 3))  # the targets' covariance, world frame, m^2 (0: exact, and padding)
        ext_j = _EXTREMITY_SCALE(cfg.extremity_factor)
        for k, (c, pi, ji) in enumerate(picks):
            n, cam = len(pi), cams[c]
            Xw[k, :n], uv[k, :n], w[k, :n], ext[k, :n] = x[pi, ji], cam.uv[pi, ji], cam.w[pi, ji], ext_j[ji]
            if target_cov is not None:
                Sw[k, :n] = target_cov[pi, ji]
        R = np.stack([cams[c].R for c, _, _ in picks])  # (C', 3, 3)
        t = np.stack([cams[c].t for c, _, _ in picks])  # (C', 3)
        K = np.stack([cams[c].K for c, _, _ in picks])
        f2, c2 = np.stack([K[:, 0, 0], K[:, 1, 1]], -1)[:, None, :], K[:, :2, 2][:, None, :]  # (C', 1, 2) px
        quality = np.array([cams[c].quality for c, _, _ in picks])
        prior = np.array([1.0 / cfg.refine_sigma_rad**2] * 3 + [1.0 / cfg.refine_sigma_m**2] * 3)
        prior_h = np.diag(prior)
        sig_m = (0.5 * (K[:, 0, 0] + K[:, 1, 1]) * cfg.camera_sigma_m)[:, None]  # (C', 1) px x m: pixel std at 1 m
        sig_scale = ext * quality[:, None]  # (C', n_max)
        k2 = cfg.cauchy_k**2
        total = np.zeros((nc, 6))
        S_cam = None if target_cov is None else np.einsum("cij,cnjk,clk->cnil", R, Sw, R)  # camera frame, (C', n_max, 3, 3)
        active = np.arange(nc)  # the cameras still stepping
        for _ in range(3):
            Ra, ta, Xa = R[active], t[active], Xw[active]
            Ja = np.zeros((len(active), n_max, 2, 6))
            Xc = Xa @ np.swapaxes(Ra, -1, -2) + ta[:, None, :]  # (A, n_max, 3) camera frame
            Zc = Xc[..., 2]
            z = np.maximum(Zc, 0.1)
            sig = np.maximum(sig_m[active] / z, cfg.camera_floor_px) * sig_scale[active]
            zc, sc = z[..., None], sig[..., None]
            XY = Xc[..., :2]
            fa = f2[active]
            r = (fa * XY / zc + c2[active] - uv[active]) / sc  # (A, n_max, 2): fx * X / z + cx less uv, over sig
            # d(u, v)/d(Xc) / sig, rows (a0, 0, a2), (0, b1, b2): A = (a0, b1), B = (a2, b2)
            Aq = fa / zc / sc
            Bq = -fa * XY / (z**2)[..., None] / sc
            X, Y = Xc[..., 0], Xc[..., 1]
            a0, b1, a2, b2 = Aq[..., 0], Aq[..., 1], Bq[..., 0], Bq[..., 1]
            # [d(u,v)/d(rotation) = A (-[Xc]x), d(u,v)/d(translation) = A] (A, n_max, 2, 6)
            Ja[..., 0, 0], Ja[..., 0, 1], Ja[..., 0, 2], Ja[..., 0, 3], Ja[..., 0, 5] = (a2 * Y, a0 * Zc - a2 * X,
                                                                                     -a0 * Y, a0, a2)
            Ja[..., 1, 0], Ja[..., 1, 1], Ja[..., 1, 2], Ja[..., 1, 4], Ja[..., 1, 5] = (b2 * Y - b1 * Zc, -b2 * X,
                                                                                     b1 * X, b1, b2)
            if S_cam is not None:
                # the target's own covariance in the image, J S J^T (J = (f / z) [I2 | -(x, y) / z] at the joint),
                # over sig^2: the residual's covariance is sig^2 (I + Q) = sig^2 L L^T, and r, J are whitened by L^-1
                Sa, fa, a, b = S_cam[active], f2[active] / (z * sig)[..., None], XY[..., 0] / z, XY[..., 1] / z
                q00 = fa[..., 0] ** 2 * (Sa[..., 0, 0] - 2.0 * a * Sa[..., 0, 2] + a * a * Sa[..., 2, 2])
                q11 = fa[..., 1] ** 2 * (Sa[..., 1, 1] - 2.0 * b * Sa[..., 1, 2] + b * b * Sa[..., 2, 2])
                q01 = fa[..., 0] * fa[..., 1] * (Sa[..., 0, 1] - a * Sa[..., 1, 2] - b * Sa[..., 0, 2] + a * b * Sa[..., 2, 2])
                # Q is positive semi-definite (S is a covariance), so q00 >= 0 and l22^2 = 1 + q11 - q01^2 / (1 + q00)
                # >= 1 + q11 / (1 + q00) >= 1: the clamps only undo rounding of S's inverse
                q00 = np.maximum(q00, 0.0)
                l11 = np.sqrt(1.0 + q00)
                l21 = q01 / l11
                l22 = np.sqrt(np.maximum(1.0 + q11 - l21 * l21, 1.0))
                r0 = r[..., 0] / l11
                r = np.stack([r0, (r[..., 1] - l21 * r0) / l22], -1)
                Ja[..., 0, :] /= l11[..., None]
                Ja[..., 1, :] = (Ja[..., 1, :] - l21[..., None] * Ja[..., 0, :]) / l22[..., None]
            irls = w[active] / (1.0 + np.sum(r * r, -1) / k2)  # padding rows: w 0
            J2a = Ja.reshape(len(active), -1, 6)
            Jw = (Ja * irls[..., None, None]).reshape(len(active), -1, 6)
            JwT = np.swapaxes(Jw, -1, -2)
            H = JwT @ J2a + prior_h
            g = (JwT @ r.reshape(len(active), -1, 1))[..., 0] + prior * total[active]
            step = -np.linalg.solve(H, g[..., None])[..., 0]  # (A, 6)
            # a camera whose step is not finite (a non-finite target or covariance at a picked joint) keeps its pose
            # and leaves the refinement, instead of turning its R, t into NaN for the frame's solve
            finite = np.isfinite(step).all(-1)
            step[~finite] = 0.0
            total[active] += step
            dR = rotvec_to_matrix(step[:, :3])
            R[active] = dR @ Ra
            t[active] = (dR @ ta[..., None])[..., 0] + step[:, 3:]
            active = active[finite & (np.max(np.abs(step), -1) >= 1e-6)]
            if not len(active):
                break
        out = list(cams)
        for k, (c, _, _) in enumerate(picks):
            out[c] = replace(cams[c], R=R[k], t=t[k])
        return out

    def _update_bones(self, tracks, x, cov):
        cfg = self.config
        update_track_bones(tracks, x, cov, min_samples=cfg.bone_min_samples, prior_frac=cfg.bone_prior_frac)

    def _refine(self, tracks, x, conf):
        ref = self._refiner
        for k, tr in enumerate(tracks):
            if tr.window is None or tr.window.maxlen != ref.window:
                tr.window = deque(maxlen=ref.window)
            tr.window.append((x[k].copy(), conf[k].copy()))
        ready = [k for k, tr in enumerate(tracks) if len(tr.window) == ref.window]
        if not ready:
            return x
        J = np.stack([np.stack([w[0] for w in tracks[k].window]) for k in ready])
        C = np.stack([np.stack([w[1] for w in tracks[k].window]) for k in ready])
        out = x.copy()
        out[ready] = ref.refine(J, C)
        for k in ready:
            tracks[k].window[-1] = (out[k].copy(), conf[k].copy())
        return out

    def _prune(self, t: float) -> None:
        gap = self.config.max_gap_s
        for tid, tr in list(self._tracks.items()):
            if t - tr.last_seen > 60.0:  # long gone: forget it (its bone estimate too)
                del self._tracks[tid]
            elif t - tr.last_seen > gap:  # a gap: restart the temporal prior, keep the bones
                tr.times.clear()
                tr.joints.clear()

    def bone_lengths(self, track_id: int) -> np.ndarray | None:
        """The current bone-length estimate (23,) metres of a track (NaN where not yet known), or None."""
        tr = self._tracks.get(int(track_id))
        return None if tr is None or tr.bone_lengths is None else tr.bone_lengths[:NUM_BONES].copy()


def _lengths(j: np.ndarray) -> np.ndarray:
    return np.linalg.norm(j[..., 1:, :] - j[..., SMPL_PARENTS[1:], :], axis=-1)


__all__ = ["Fuser", "FusionConfig", "CameraView", "USABLE_STATUSES", "clock_agrees", "clock_provisional", "fusable"]
