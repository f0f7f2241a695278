"""Which way a LiDAR person faces, decided from the cameras that see them: a front/back hypothesis test.

A one-sided LiDAR scan often fits the body facing either way; the LiDAR stage keeps a tracked
heading (:class:`freecap_core.lidar_pose.FacingConfig`) but a person who never walks keeps what
the model says most of the time. A matched camera with a pose tells the two apart: it sees the
left/right order of the shoulders, hips and limbs, and whether the face (nose, eyes) is towards it.

Two hypotheses per person, tested against each camera's 2D keypoints of that person:

- ``H0``: the LiDAR joints as given, ``J`` (24, 3) metres, world (= LiDAR) frame, z up;
- ``H1``: the same body turned round, ``front_back_flip(J)``
  (:func:`freecap_core.lidar_pose.front_back_flip`: reflected in the vertical plane through the
  pelvis across the facing, left and right swapped -- the body turned 180 deg about the vertical
  with the same bone lengths, the other answer of the scan).

Evidence, a log-likelihood ratio ``LLR = log p(views | H0) - log p(views | H1)`` in nats, summed
over the cameras (independent views):

1. body: the 12 COCO body keypoints (shoulders, elbows, wrists, hips, knees, ankles) against the
   pinhole projection (the camera's ``K``, ``R_cam_from_world``, ``t_cam_from_world``) of the
   hypothesis' joints. Each hypothesis' projection is first shifted by the median residual of
   the person's keypoints (an error of the LiDAR person's position or of the camera pose moves
   all of them alike, and says nothing about front and back). Per keypoint the residual ``r`` px
   scores ``-0.5 min(|r|^2 / s^2, clip_sigmas^2)`` with ``s = f / z * sqrt(joint_sigma_m^2 +
   keypoint_sigma_m^2)`` (at least ``keypoint_floor_px``): a Gaussian with an outlier floor, so one
   wrong limb or one wrong detection cannot decide; the sum is divided by ``keypoint_correlation`` (2:
   a LiDAR pose errs alike over many joints -- a lean, a scale -- so its keypoints are not independent),
   and integrated over a scale ``s`` of the joints' std (``error_scales``, prior ``error_scale_weights``,
   each term with its normaliser ``-2 log s`` per keypoint): how far off this estimate is, is
   unknown. The detector's own left/right labels may be swapped (a back view fools some
   detectors): ``p(body | H) = (1 - q) p(keypoints | H) + q p(mirrored keypoints | H)`` with
   ``q = label_swap_prob``, which bounds one camera's body evidence by about ``log((1 - q) / q)``.
   The estimate's facing is itself uncertain, and the turned-round body is reflected across it (a
   facing error ``d`` turns that body by ``2 d`` about the pelvis: two reflections make a rotation),
   so each hypothesis' likelihood is integrated over a turn ``y`` of the body about the vertical
   through its pelvis, prior ``(1 - rho) N(0, facing_sigma_rad^2) + rho U(-90 deg, 90 deg)`` (13 turns over
   +-3 std, and 9 over +-90 deg, the ends at half weight, where the two hypotheses meet; ``rho =
   facing_outlier_share``: some estimates are read side-on, 52-90 deg off, where the normal prior reaches
   neither hypothesis' body and a view would pick the one whose +-3 std lies nearer);
2. face: when the camera sees the person's head (any of nose, eyes, ears at ``min_score``), whether
   it sees the face (the nose or an eye). With ``c`` the cosine between the hypothesis' facing
   (:func:`freecap_core.lidar_pose.body_facing_xy`) and the ground direction from the pelvis to the
   camera centre, ``p(face seen | c) = lo + (hi - lo) / (1 + exp(-c / face_width))`` (``lo`` =
   ``face_seen_away``, ``hi`` = ``face_seen_toward``; the head turns on the body, hence the soft
   step). Under ``H1`` the cosine is ``-c``.

Two things the matcher knows and a camera's figures cannot show for themselves: its measured residual
(``CameraEstimate.reproj_err_px``, the median re-projection error of its matched joints, px): where larger
than the sigmas above predict (``sqrt(2 ln 2)`` x their median over the camera's keypoints), that camera's
sigmas are scaled up by the ratio, never down; and each match's confidence ``c`` (``match_confidence``):
a doubtful match may be of someone else, so each (camera, person) pair's evidence is multiplied by ``c``
(a tempered likelihood; :func:`camera_facing_llr` is the figure at ``c = 1``).

The LiDAR's own evidence is the prior: a LiDAR person may carry ``facing_llr`` (nats for the facing as given,
:attr:`freecap_core.frames.LidarPersons.facing_llr`: the LiDAR stage's votes, ``FacingConfig`` step 4). Those
votes are counted as independent, but consecutive sweeps of a standing person give the model nearly the same
points, so its wrong answers come in runs, and some tracks' votes say nothing of the person at all (a heading
that walked round with a sparse waver's answers, a track that took over another person's history). The prior is
that LLR tempered and bounded: with ``l = facing_llr / lidar_vote_correlation``,
``p = (1 - e) sigmoid(l) + e / 2`` the chance the facing as given is right (``e = lidar_outlier_share``: the
share of tracks whose votes are no evidence), ``prior = log p - log(1 - p)``, so at most ``log((2 - e) / e)``
either way. The verdict is on ``LLR + prior`` (a camera needs less to confirm a facing the LiDAR's votes
support, more to overturn it), but only where a camera gave evidence: without one the LiDAR stage's own
decision stands.

Beyond front and back, the views say how far the decided body is turned (``turn_to_views``): each (camera, person)
pair's likelihood per hypothesis and turn (the 22 turns above), tempered by its match confidence and summed over
the cameras, is a likelihood of the body's facing over the circle (the two hypotheses' turns cover it). Where at
least two cameras gave evidence, the most likely of all these bodies is one of the decided hypothesis (the
estimate as given when ``kept`` or ``undecided``, turned round when ``turned``) at one of the wide turns (+-22.5 to
+-90 deg: a body read side-on, not the normal prior's small error), and it beats that body unturned by
``decide_llr``, the person is turned to it too (:attr:`FacingDecision.turn_rad`; joints about the pelvis and the body pose's global orientation):
an estimate read side-on is brought back, which turning it round could not do. A body of the other hypothesis
being the views' best (a view that reads the person turned round, outweighed by the LiDAR's prior) turns nothing,
and one camera turns nothing either: a turn of the body absorbs part of an error of that camera's pose (a wrong
extrinsic, a noisy detector) that a front/back flip cannot, and only a second view tells the two apart
(``tests/core/test_fusion.py::test_a_bad_camera_never_makes_things_worse`` fails with one).

What a view cannot tell: a camera that sees the person from the side (``c`` near 0) projects both
hypotheses of a front/back-symmetric pose (standing, arms down) onto nearly the same pixels, with
the left and right joints one behind the other, and its face cosine is 0 under both: its LLR is
near 0 (only the perspective of the near and far joints differs, a weak cue). The decision is
``kept`` (``LLR >= decide_llr``), ``turned`` (``LLR <= -decide_llr``) or ``undecided``; it carries
its evidence (:class:`FacingDecision`).

:func:`decide_facing` is the pure test of one LiDAR frame against its camera views;
:class:`CameraFacing` applies it per frame and remembers each track's decided heading for
``memory_s``, so a person stays re-faced between the frames a camera decides. The fuser runs it
before fusion (``Fuser.process``).

>>> round(float(face_visibility_llr(True, 1.0, CameraFacingConfig())), 2)  # face seen, facing the camera
2.19
>>> float(face_visibility_llr(True, 0.0, CameraFacingConfig()))  # seen from the side: no evidence
0.0
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from .errors import FrameError
from .frames import LidarPersons
from .fusion_bones import nanmedian
from .lidar_pose import body_facing_xy, front_back_flip, turn_persons_round
from .skeleton import COCO17_MIRROR, COCO_TO_SMPL_DIRECT, NUM_JOINTS
from .view_clock import clock_provisional

#: Camera statuses whose view is tested here: a pose fitted to this frame's matches (``tracking``, a pose coasted
#: on its prediction, comes without matches; ``ambiguous``, a pose the data admit another of, is not used).
USABLE_STATUSES = ("ok",)
#: COCO-17 face keypoints: nose, eyes (the face) and ears (the head, from any side).
FACE_COCO = np.array([0, 1, 2])
HEAD_COCO = np.array([0, 1, 2, 3, 4])

VERDICTS = ("kept", "turned", "undecided")
#: the turns of a hypothesis' body about its pelvis integrated over: 2 * _HALF_GRID + 1 over +-3 std
_HALF_GRID = 6


@dataclass(frozen=True)
class CameraFacingConfig:
    """The front/back test of :mod:`freecap_core.camera_facing` (units in the names).

    joint_sigma_m: per-axis error of a LiDAR joint, metres (the pose model's, some 5-7 cm; raise it
    if well-faced people come out ``turned``). keypoint_sigma_m: a 2D keypoint's error in metres at
    the person (as ``FusionConfig.camera_sigma_m``); keypoint_floor_px its least value in pixels.
    facing_sigma_rad: the error of the LiDAR estimate's facing, radians (both hypotheses are integrated
    over a turn about the pelvis with this prior std).
    keypoint_correlation: the keypoints' log-likelihood is divided by this (a LiDAR pose's errors are
    correlated over the body -- a lean, a scale -- so its 12 keypoints are worth fewer independent ones;
    raise it if weak views decide wrongly). error_scales / error_scale_weights: how much worse than
    joint_sigma_m this estimate may be, and how likely (a pose the model reads badly, a scan pattern it
    never saw, errs 2-4x more): both hypotheses are integrated over these scales of the joints' std, so a
    poor estimate, fitting neither hypothesis well, tells less. clip_sigmas: a keypoint's residual
    counts at most this many sigmas (lower: one limb decides less). label_swap_prob: how often the
    detector gives a person's left and right swapped (raise it for a detector that does so on back
    views: one camera's body evidence then weighs less).
    min_score: keypoints below this score are not used. max_offset_m: a detection whose keypoints lie
    farther than this (median, metres at the person) from the LiDAR person's projection is taken for a
    wrong match and not used. min_keypoints: body keypoints a camera must
    give for a person before its body term counts. face_seen_toward / face_seen_away: the chance a
    camera that sees the head sees the face (nose or an eye) when the body faces it / faces away;
    face_width: the softness of that step in the cosine (the head turns on the body).
    decide_llr: the evidence needed to decide, nats (4.6 = 100 : 1; raise it for fewer wrong
    decisions, lower it for fewer undecided). max_view_dt_s: a view farther than this from the
    LiDAR time is not used. memory_s: how long :class:`CameraFacing` keeps a track's decided heading
    (world x/y, as decided: a sparse person's estimates swing too much to be followed) without a new
    decision (lower it if people who turn round are turned back; a fast turn is the LiDAR stage's to
    follow); memory_flip_below: an undecided estimate with ``facing . heading`` below this is turned
    round (the heading is one estimate's, itself some 30-60 deg off for a sparse person: only one
    clearly the other way is turned; side-on ones are left as they are).
    lidar_vote_correlation: >= 1, the LiDAR's facing evidence (``LidarPersons.facing_llr``, its votes' LLR) is
    divided by this before it is taken as the prior (a tempered likelihood): the stage counts its sweeps' votes
    as independent, but a standing person's consecutive sweeps give the model nearly the same points, so n
    votes are worth about n / this independent ones (raise it if LiDAR-decided facings that are wrong outlast
    the cameras). lidar_outlier_share: in (0, 1), the share of tracks whose votes are no evidence of the
    person's facing (its heading walked round with scattered answers, it took over another person's history):
    the prior is bounded by ``log((2 - e) / e)`` nats either way, so enough camera evidence always overturns
    it (raise it if cameras fail to turn wrong LiDAR facings, lower it if one weak view turns right ones).
    """

    joint_sigma_m: float = 0.06
    keypoint_sigma_m: float = 0.02
    keypoint_floor_px: float = 1.5
    clip_sigmas: float = 3.0
    facing_sigma_rad: float = 0.3
    keypoint_correlation: float = 2.0
    error_scales: tuple[float, ...] = (1.0, 1.6, 2.5, 4.0)
    error_scale_weights: tuple[float, ...] = (0.55, 0.25, 0.13, 0.07)
    label_swap_prob: float = 0.002
    min_score: float = 0.3
    max_offset_m: float = 0.5
    min_keypoints: int = 4
    face_seen_toward: float = 0.9
    face_seen_away: float = 0.1
    face_width: float = 0.15
    decide_llr: float = 4.6
    max_view_dt_s: float = 0.1
    memory_s: float = 1.0
    memory_flip_below: float = -0.7
    #: the LiDAR votes' integrated autocorrelation time (1 + 2 x the positive lags' within-track correlation of
    #: the model's wrong answers: 1.39 on the development rows, lag 1 0.17; the calibration of the prior by maximum
    #: likelihood gives 1.25): docs/experiments/facing-prior-2026-12-22.md
    lidar_vote_correlation: float = 1.4
    #: the share of tracks whose votes are no evidence (maximum likelihood of the posterior, LiDAR prior + views, on
    #: the development rows' 3 964 viewed estimates: 0.011; bound log 199 = 5.3 nats)
    lidar_outlier_share: float = 0.01
    #: the share of estimates whose facing is off by more than the normal turn prior allows (a body read side-on):
    #: each hypothesis' turn prior is ``(1 - rho) N(0, facing_sigma_rad^2) + rho U(-90 deg, 90 deg)``, so a view of a
    #: person the estimate faces some 60-90 deg wrong weighs the two half circles by their fit near where they meet
    #: instead of picking the one whose +-3 std reaches nearer (maximum likelihood of the development rows' 4 324
    #: matched estimates' facing errors, folded to +-90 deg, at facing_sigma_rad 0.3: 0.071;
    #: docs/experiments/facing-view-2026-12-22.md). 0: the normal prior alone.
    facing_outlier_share: float = 0.07
    #: turn a person the views see to their most likely turn of the decided body (:attr:`FacingDecision.turn_rad`,
    #: module docstring; two cameras at least, the margin decide_llr): False, front/back only (development rows: wrong estimates
    #: 53 -> 45 of 4 324 at seed 0, 82 -> 78 of 4 203 at seed 1; docs/experiments/facing-view-2026-12-22.md)
    turn_to_views: bool = True

    def __post_init__(self):
        for name in ("joint_sigma_m", "keypoint_sigma_m", "keypoint_floor_px", "facing_sigma_rad", "clip_sigmas",
                     "keypoint_correlation",
                     "face_width",
                     "decide_llr", "max_view_dt_s", "max_offset_m"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise FrameError(f"CameraFacingConfig.{name}: must be a finite number > 0, got {v!r}")
        if (len(self.error_scales) == 0 or len(self.error_scales) != len(self.error_scale_weights)
                or min(self.error_scales) <= 0 or min(self.error_scale_weights) <= 0):
            raise FrameError("CameraFacingConfig: error_scales and error_scale_weights: as many, all > 0; got "
                             f"{self.error_scales!r}, {self.error_scale_weights!r}")
        if not 0.0 < self.label_swap_prob < 0.5:
            raise FrameError(f"CameraFacingConfig.label_swap_prob: must lie in (0, 0.5), got {self.label_swap_prob!r}")
        if not 0.0 < self.face_seen_away < self.face_seen_toward < 1.0:
            raise FrameError("CameraFacingConfig: need 0 < face_seen_away < face_seen_toward < 1, got "
                             f"{self.face_seen_away!r}, {self.face_seen_toward!r}")
        if self.min_keypoints < 1 or self.memory_s < 0:
            raise FrameError("CameraFacingConfig: min_keypoints must be >= 1 and memory_s >= 0")
        if not (np.isfinite(self.lidar_vote_correlation) and self.lidar_vote_correlation >= 1.0):
            raise FrameError("CameraFacingConfig.lidar_vote_correlation: must be a finite number >= 1, got "
                             f"{self.lidar_vote_correlation!r}")
        if not 0.0 <= self.facing_outlier_share < 1.0:
            raise FrameError("CameraFacingConfig.facing_outlier_share: must lie in [0, 1), got "
                             f"{self.facing_outlier_share!r}")
        if not 0.0 < self.lidar_outlier_share < 1.0:
            raise FrameError("CameraFacingConfig.lidar_outlier_share: must lie in (0, 1), got "
                             f"{self.lidar_outlier_share!r}")


@dataclass(frozen=True)
class FacingDecision:
    """The front/back test of one LiDAR person against the views of one frame.

    track_id: the LiDAR track; llr: ``log p(views | as given) - log p(views | turned round)``, nats
    (body_llr + face_llr, summed over cameras); cameras: the ids of the cameras that gave evidence;
    prior_llr: the LiDAR's evidence as the prior log-odds for the facing as given, nats (:func:`lidar_prior_llr`
    of ``LidarPersons.facing_llr``; 0 without it); verdict: ``kept`` | ``turned`` | ``undecided``
    (:data:`VERDICTS`), on ``llr + prior_llr`` (:attr:`log_odds`), and ``undecided`` where no camera gave evidence.
    """

    track_id: int
    llr: float
    body_llr: float
    face_llr: float
    cameras: tuple[str, ...]
    verdict: str
    prior_llr: float = 0.0
    #: radians about the vertical through the pelvis (counter-clockwise seen from above): the views' most likely turn
    #: of the decided hypothesis' body (the estimate as given when ``kept`` or ``undecided``, turned round when
    #: ``turned``), where two cameras or more see the person and it beats that body unturned by ``decide_llr`` (body
    #: evidence only; see the module docstring); else 0
    turn_rad: float = 0.0

    @property
    def log_odds(self) -> float:
        """The posterior log-odds, nats, that the person faces as given: the views' ``llr`` plus ``prior_llr``."""
        return self.llr + self.prior_llr


def lidar_prior_llr(facing_llr, config: CameraFacingConfig) -> np.ndarray:
    """The LiDAR's facing evidence (..., nats, for the facing as given; NaN: none) -> the prior log-odds (...) nats.

    ``l = facing_llr / lidar_vote_correlation`` (the votes' correlation), then the share
    ``e = lidar_outlier_share`` of tracks whose votes are no evidence: ``p = (1 - e) sigmoid(l) + e / 2``,
    ``log p - log(1 - p)``; odd in ``l``, bounded by ``log((2 - e) / e)``; 0 for NaN.

    >>> cfg = CameraFacingConfig(lidar_vote_correlation=4.0, lidar_outlier_share=0.02)  # (not the defaults)
    >>> [round(float(v), 2) for v in lidar_prior_llr(np.array([0.0, 4.0, -40.0, np.nan]), cfg)]
    [0.0, 0.98, -4.59, 0.0]
    """
    llr = np.asarray(facing_llr, float)
    l = np.where(np.isfinite(llr), llr, 0.0) / config.lidar_vote_correlation
    e = config.lidar_outlier_share
    a, b = np.log1p(-e), np.log(0.5 * e)
    # log sigmoid(+-l) = -log(1 + exp(-+l)); each side's mixture with the outliers' coin
    return np.logaddexp(a - np.logaddexp(0.0, -l), b) - np.logaddexp(a - np.logaddexp(0.0, l), b)


def face_visibility_llr(face_seen, cos_to_camera, config: CameraFacingConfig):
    """Face evidence: ``log p(seen | c) - log p(seen | -c)`` nats, for a camera that sees the head.

    face_seen (...,) bool: the nose or an eye detected; cos_to_camera (...,): cosine between the body's
    facing as given and the ground direction from the person to the camera (under the turned-round
    hypothesis it is ``-c``). Zero at ``c = 0`` (a side view), bounded by
    ``log(face_seen_toward / face_seen_away)``.
    """
    lo, hi = config.face_seen_away, config.face_seen_toward
    c = np.asarray(cos_to_camera, float)
    p0 = lo + (hi - lo) / (1.0 + np.exp(-c / config.face_width))
    p1 = lo + (hi - lo) / (1.0 + np.exp(c / config.face_width))
    seen = np.asarray(face_seen, bool)
    return np.where(seen, np.log(p0) - np.log(p1), np.log1p(-p0) - np.log1p(-p1))


def _project_pairs(X, person, camera, R, t, K):
    """Points X (G, P, K, 3) m of P persons, seen by N (camera, person) pairs in camera order (pair i: person
    person[i] in camera camera[i] of R (C, 3, 3), t (C, 3), K (C, 3, 3)) -> pixels (G, N, 2, K) (u row, v row),
    depth (G, N, K) m (pinhole, no distortion; NaN pixels within 0.1 m of the camera or behind it). One matrix
    product ``X @ R.T + t`` per camera, on that camera's persons."""
    pc = np.empty((len(X), len(person)) + X.shape[2:])
    bounds = np.flatnonzero(np.diff(camera, prepend=-1, append=-1))
    for lo, hi in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
        c = camera[lo]
        Xc = X[:, person[lo:hi]]
        pc[:, lo:hi] = (Xc.reshape(-1, 3) @ R[c].T).reshape(Xc.shape) + t[c]  # one (G n K, 3) x (3, 3) product
    z = pc[..., 2]
    Kn = K[camera]
    with np.errstate(divide="ignore", invalid="ignore"):
        zz = np.where(z > 0.1, z, np.nan)
        uv = np.empty(z.shape[:-1] + (2,) + z.shape[-1:])
        uv[..., 0, :] = Kn[:, 0, 0, None] * pc[..., 0] / zz + Kn[:, 0, 2, None]
        uv[..., 1, :] = Kn[:, 1, 1, None] * pc[..., 1] / zz + Kn[:, 1, 2, None]
    return uv, z


def _shifted_d2(uv_obs, valid, proj, sigma):
    """Squared normalised residuals of L labellings' observed keypoints uv_obs (L, N, 2, K) px (valid (L, N, K))
    against H hypotheses' projections proj (H, G, N, 2, K) px at G turns, sigma (N, K) px, each residual set shifted
    by its median over the valid keypoints (axis K): (d2 (H, L, G, N, K), 0 where not valid; median (H, L, G, N, 2)
    px of ``uv_obs - proj``, NaN where no keypoint is valid; the shift is 0 there).

    The median is np.nanmedian's: one sort of all H x L x G residual sets at once (the keypoints last, so each
    set is contiguous; NaN, the invalid ones, sorts last), each set's middle entries read at its own count of
    valid keypoints (the same for every hypothesis and turn)."""
    obs = np.where(valid[:, :, None, :], uv_obs, np.nan)  # NaN - anything is NaN: the residuals' mask, once
    res = obs[None, :, None] - proj[:, None]  # (H, L, G, N, 2, K)
    K = res.shape[-1]
    srt = np.sort(res, axis=-1).reshape(-1)
    n = valid.sum(axis=-1)  # (L, N)
    # flat positions of each set's lower and upper middle entry: set (h, l, g, i, u/v) starts at its row * K
    row = np.arange(res.size // K).reshape(res.shape[:-1] + (1,)) * K
    mid = np.stack([np.maximum((n - 1) // 2, 0), np.maximum(n // 2, 0)], axis=-1)[None, :, None, :, None, :]
    m = srt[row + mid]  # (H, L, G, N, 2, 2): lower, upper middle
    med = 0.5 * (m[..., 0] + m[..., 1])  # NaN where no keypoint is valid (all entries NaN)
    r = res - np.where((n > 0)[None, :, None, :, None], med, 0.0)[..., None]
    d2 = (r[..., 0, :] ** 2 + r[..., 1, :] ** 2) / sigma**2  # the sum over u, v (as np.sum's: u^2 + v^2)
    return np.where(valid[None, :, None], d2, 0.0), med


def _turned_about_pelvis(X, pelvis, yaw_rad):
    """Points X (H, P, K, 3) turned by each yaw (G,) radians about the vertical through pelvis (H, P, 3)
    -> (H, G, P, K, 3)."""
    c, s = np.cos(yaw_rad)[:, None, None], np.sin(yaw_rad)[:, None, None]
    d = (X - pelvis[:, :, None, :])[:, None]
    out = np.broadcast_to(X[:, None], (len(X), len(yaw_rad)) + X.shape[1:]).copy()
    px, py = pelvis[:, None, :, None, 0], pelvis[:, None, :, None, 1]
    out[..., 0] = px + c * d[..., 0] - s * d[..., 1]
    out[..., 1] = py + s * d[..., 0] + c * d[..., 1]
    return out


#: the turns of the facing-outlier component: uniform over +-90 deg (the half circle either hypothesis stands for)
_OUTLIER_TURNS = 9


def _turn_grid(cfg: CameraFacingConfig):
    """The turns (G,) radians about the pelvis that each hypothesis' likelihood is integrated over, and their log prior
    weights (G,) (summing to 1): ``(1 - rho) N(0, facing_sigma_rad^2)`` on 2 * _HALF_GRID + 1 turns over +-3 std (the
    unturned body at index _HALF_GRID), plus, where ``rho = facing_outlier_share > 0``, ``rho`` spread uniformly over
    +-90 deg (_OUTLIER_TURNS turns, the end points at half weight: the two hypotheses meet there)."""
    yaw = np.linspace(-3.0, 3.0, 2 * _HALF_GRID + 1) * cfg.facing_sigma_rad
    log_prior = -0.5 * (yaw / cfg.facing_sigma_rad) ** 2
    log_prior -= np.logaddexp.reduce(log_prior)
    rho = cfg.facing_outlier_share
    if rho <= 0.0:
        return yaw, log_prior
    wide = np.linspace(-0.5 * np.pi, 0.5 * np.pi, _OUTLIER_TURNS)
    w = np.ones(_OUTLIER_TURNS)
    w[[0, -1]] = 0.5
    return (np.concatenate([yaw, wide]),
            np.concatenate([np.log1p(-rho) + log_prior, np.log(rho) + np.log(w / w.sum())]))


def camera_facing_llr(joints, keypoints, scores, R_cam_from_world, t_cam_from_world, K,
                      config: CameraFacingConfig | None = None, reproj_err_px: float = float("nan")):
    """One camera's front/back evidence for P people: (body_llr (P,), face_llr (P,), n_keypoints (P,)).

    joints (P, 24, 3) metres, world frame, z up (the LiDAR persons, SMPL-24); keypoints (P, 17, 2) px
    (COCO-17, this camera's detection matched to each person; NaN where none) with scores (P, 17);
    R_cam_from_world (3, 3), t_cam_from_world (3,) metres, K (3, 3) px: the camera's estimated pose
    and intrinsics; reproj_err_px: the camera's measured median re-projection error (the matcher's
    ``CameraEstimate.reproj_err_px``, NaN: not known): where larger than the model predicts, the keypoints'
    sigmas are scaled up to it. Positive evidence: the joints face the way they are given; negative: turned
    round (see the module docstring for the likelihoods). People with hips or shoulders not given
    get 0.
    """
    cfg = config or CameraFacingConfig()
    J0 = np.asarray(joints, float)
    kp = np.asarray(keypoints, float)
    sc = np.asarray(scores, float)
    R, t, K = (np.asarray(a, float) for a in (R_cam_from_world, t_cam_from_world, K))
    P = len(J0)
    if J0.shape != (P, NUM_JOINTS, 3) or kp.shape != (P, 17, 2) or sc.shape != (P, 17):
        raise FrameError(f"camera_facing_llr: joints (P, 24, 3), keypoints (P, 17, 2), scores (P, 17); got "
                         f"{J0.shape}, {kp.shape}, {sc.shape}")
    if P == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
    rows = np.arange(P)
    return _facing_evidence(J0, kp, sc, rows, np.zeros(P, np.int64), R[None], t[None], K[None], cfg,
                            np.array([float(reproj_err_px)]))


#: the median of the norm of a 2-D isotropic normal residual, in units of its per-axis std (sqrt(2 ln 2))
_MEDIAN_NORM_2D = float(np.sqrt(2.0 * np.log(2.0)))


def _residual_scale(sigma, valid, camera, residual_px):
    """Per pair (N,): ``max(1, residual / predicted)`` of its camera, with ``residual_px`` (C,) the camera's measured
    median re-projection error (px; NaN: not known, scale 1) and ``predicted`` the median that this model's sigmas
    (N, 12) px predict for that camera's valid (N, 12) keypoints (``sqrt(2 ln 2)`` x their median sigma)."""
    scale = np.ones(len(camera))
    if residual_px is None:
        return scale
    bounds = np.flatnonzero(np.diff(camera, prepend=-1, append=-1))
    for lo, hi in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
        r = float(residual_px[camera[lo]])
        s = sigma[lo:hi][valid[lo:hi]]
        if np.isfinite(r) and len(s):
            srt, m = np.sort(s), len(s) // 2  # np.median's value: the middle entry, or the mean of the middle two
            med = float(srt[m]) if len(s) % 2 else float((srt[m - 1] + srt[m]) / 2.0)
            scale[lo:hi] = max(1.0, r / (_MEDIAN_NORM_2D * med))
    return scale


def _facing_evidence(joints, kp, sc, person, camera, R, t, K, cfg: CameraFacingConfig, residual_px=None,
                     diag: dict | None = None):
    """The front/back evidence of N (camera, person) pairs at once: (body_llr (N,), face_llr (N,), n_keypoints (N,)).

    joints (P, 24, 3) metres, world frame (all persons of the frame); kp (N, 17, 2) px and sc (N, 17): each
    pair's keypoints; person (N,) its row of joints, camera (N,) its row of R (C, 3, 3), t (C, 3) metres and
    K (C, 3, 3) px; residual_px (C,) or None: each camera's measured median re-projection error (px, NaN: not
    known; it scales up the sigmas of a camera whose residuals are larger than predicted); the pairs in camera
    order. diag: a dict that receives each pair's log-likelihood per hypothesis and turn, ``ll_turn`` (H, G, N)
    (0 where its body evidence does not count), the turns ``yaw`` (G,) radians, and a study's intermediate terms.
    Each pair's figures are :func:`camera_facing_llr`'s for that camera and person, bit for
    bit: every operation is per pair, and each camera's projection the same matrix product.
    """
    core_p = np.all(np.isfinite(joints[:, [0, 1, 2, 16, 17]]), axis=(1, 2))
    J0_p = np.where(core_p[:, None, None], joints, 0.0)
    J1_p = front_back_flip(J0_p)
    J1_p = np.where(np.isfinite(J1_p), J1_p, np.nan)
    coco, smpl = COCO_TO_SMPL_DIRECT[:, 0], COCO_TO_SMPL_DIRECT[:, 1]
    core, J0 = core_p[person], J0_p[person]
    ok_kp = np.all(np.isfinite(kp), axis=-1) & (sc >= cfg.min_score)  # (N, 17)
    # the facing of either hypothesis is known to about facing_sigma_rad (and the turned-round body is
    # reflected across the estimate's own facing: an error d of it turns that body by 2 d about the pelvis):
    # both are integrated over a turn about the pelvis, on a grid with a normal prior
    yaw, log_prior = _turn_grid(cfg)
    # (G, N, 2, 12) px and (G, N, 12) m: each pair's person turned, projected into its camera
    # (both hypotheses' turns stacked on the first axis: one projection, H0's 13 turns then H1's)
    G = len(yaw)
    turned = _turned_about_pelvis(np.stack([J0_p[:, smpl], J1_p[:, smpl]]), np.stack([J0_p[:, 0], J1_p[:, 0]]), yaw)
    proj, z = _project_pairs(turned.reshape((2 * G,) + turned.shape[2:]), person, camera, R, t, K)
    proj = proj.reshape((2, G) + proj.shape[1:])  # (H, G, N, 2, 12): H0, H1
    p0, p1, z0 = proj[0], proj[1], z[:G]
    # (N, 12): the keypoints both hypotheses project (p0[_HALF_GRID]: the unturned body)
    base = np.isfinite(p0[_HALF_GRID]).all(-2) & np.isfinite(p1[_HALF_GRID]).all(-2) & core[:, None]
    f = (0.5 * (K[:, 0, 0] + K[:, 1, 1]))[camera]  # (N,)
    sigma = np.maximum(f[:, None] / np.where(base, z0[_HALF_GRID], 1.0)
                       * np.hypot(cfg.joint_sigma_m, cfg.keypoint_sigma_m), cfg.keypoint_floor_px)
    # the camera's own measured residual (the matcher's median re-projection error of its matched joints, px)
    # says how far its keypoints really lie from the LiDAR joints: where it is larger than this model's
    # sigma predicts (a noisier detector, a blurred or distant view), every sigma of that camera is scaled up
    # to it, so a camera cannot be more sure than its own residuals allow
    sigma = sigma * _residual_scale(sigma, ok_kp[:, coco] & base, camera, residual_px)[:, None]
    clip2 = cfg.clip_sigmas**2
    # the detector's labels as given, and swapped left/right (its own mistake, probability q)
    q = cfg.label_swap_prob
    # how far off this LiDAR estimate is, is not known either (a pose the model reads badly errs 2-3x more):
    # the joints' std is integrated over error_scales, with the Gaussian's normaliser (2 log s per keypoint)
    scales = np.asarray(cfg.error_scales, float)
    log_scale_w = np.log(np.asarray(cfg.error_scale_weights, float) / np.sum(cfg.error_scale_weights))
    # the two labellings' keypoints and valid masks (L = 2: as given, mirrored), each against both hypotheses
    perms = (np.arange(17), COCO17_MIRROR)
    log_w = np.array([np.log1p(-q), np.log(q)])[None, :, None]  # (1, L, 1)
    valid_l = np.stack([ok_kp[:, perm][:, coco] & base for perm in perms])  # (L, N, 12)
    n_l = valid_l.sum(axis=-1)  # (L, N)
    kp_t = np.swapaxes(kp, 1, 2)  # (N, 2, 17): u row, v row
    d2, med = _shifted_d2(np.stack([kp_t[..., perm][..., coco] for perm in perms]), valid_l, proj, sigma)
    inv_s2 = np.array([1.0 / s**2 for s in scales])[:, None, None, None, None, None]
    log_s = np.array([np.log(s) for s in scales])[:, None, None, None, None]
    per_scale = ((-0.5 * np.minimum(d2[None] * inv_s2, clip2).sum(axis=-1) - 2.0 * n_l[:, None] * log_s)
                 / cfg.keypoint_correlation + log_scale_w[:, None, None, None, None])  # (S, H, L, G, N)
    ll = np.logaddexp.reduce(per_scale, axis=0)  # (H, L, G, N)
    terms = log_w + np.logaddexp.reduce(ll + log_prior[:, None], axis=2)  # (H, L, N)
    lp = np.logaddexp(terms[:, 0], terms[:, 1])  # (H, N)
    n_used = (ok_kp[:, coco] & base).sum(axis=1)
    # a detection far from where the LiDAR person projects is not of this person (a wrong match)
    valid = ok_kp[:, coco] & base
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        # (the median residual of the labels as given against the unturned body: that of the test above)
        off_px = np.linalg.norm(med[0, 0, _HALF_GRID], axis=-1)
        off_m = off_px * nanmedian(np.where(valid, z0[_HALF_GRID], np.nan), 1) / f
    n_used = np.where(np.nan_to_num(off_m, nan=np.inf) <= cfg.max_offset_m, n_used, 0)
    body = np.where(n_used >= cfg.min_keypoints, lp[0] - lp[1], 0.0)
    # face: does the camera see the face of a head it sees?
    head_seen = ok_kp[:, HEAD_COCO].any(axis=1)
    face_seen = ok_kp[:, FACE_COCO].any(axis=1)
    centre = np.stack([-Rc.T @ tc for Rc, tc in zip(R, t)])  # (C, 3): each camera's centre, world
    to_cam = centre[camera, :2] - J0[:, 0, :2]
    to_cam /= np.maximum(np.linalg.norm(to_cam, axis=1, keepdims=True), 1e-9)
    c = np.sum(body_facing_xy(J0_p)[person] * to_cam, axis=1)
    face = np.where(head_seen & core & (n_used >= 1), face_visibility_llr(face_seen, c, cfg), 0.0)
    if diag is not None:
        # each pair's log-likelihood per hypothesis and turn (H, G, N), the labels' mixture taken; 0 where its body
        # evidence does not count (too few keypoints, a detection of someone else)
        ll_turn = np.logaddexp(ll[:, 0] + log_w[0, 0, 0], ll[:, 1] + log_w[0, 1, 0])
        diag["ll_turn"] = np.where(n_used >= cfg.min_keypoints, ll_turn, 0.0)
        diag["yaw"] = yaw
        # (and a study's diagnostics, docs/experiments/facing_view_study.py: each hypothesis' log-likelihood, per
        # scale and turn, the residuals, the cosine)
        diag.update(lp=lp, ll=ll, yaw=yaw, per_scale=per_scale, n=n_used, cos=c, sigma=sigma, z=z0[_HALF_GRID], d2=d2)
    return body, face, n_used


def _nearest_views(views, t: float, max_dt_s: float):
    """Per camera, its usable view (a pose, a trusted status, a clock offset that is not provisional) nearest to
    LiDAR time t within max_dt_s. A view under a provisional clock offset (:func:`freecap_core.view_clock.clock_provisional`)
    shows the people of another instant: the fusion does not fuse it, and it does not face or turn anyone here."""
    best: dict[str, tuple[float, object]] = {}
    for v in views:
        e = v.estimate
        if not e.has_pose or e.status not in USABLE_STATUSES or clock_provisional(e):
            continue
        dt = abs(float(e.t_lidar) - t)
        if dt <= max_dt_s and (e.camera_id not in best or dt < best[e.camera_id][0]):
            best[e.camera_id] = (dt, v)
    return [v for _, v in sorted(best.values(), key=lambda x: x[1].estimate.camera_id)]


def decide_facing(lidar: LidarPersons, views: Sequence,
                  config: CameraFacingConfig | None = None) -> list[FacingDecision]:
    """The front/back test of every person of one LiDAR frame against the camera views (pure).

    lidar: the LiDAR persons (joints (P, 24, 3) metres, world frame); views: camera frames with the
    matcher's estimate (``freecap_core.fusion.CameraView``: ``.frame`` CameraKeypoints, ``.estimate``
    CameraEstimate with ``matches`` (track id, detection index), pose and K). Per camera the usable
    view nearest to ``lidar.t`` is used; each (camera, person) pair's evidence is that of
    :func:`camera_facing_llr` (with the camera's ``reproj_err_px``) times the match's confidence. The LiDAR's
    own evidence (``lidar.facing_llr``, where given) is the prior (:func:`lidar_prior_llr`): the verdict is on
    the views' LLR plus it, for a person some camera gave evidence on. Returns one :class:`FacingDecision` per
    person, in order.
    """
    cfg = config or CameraFacingConfig()
    P = lidar.num_persons
    body, face = np.zeros(P), np.zeros(P)
    cams: list[list[str]] = [[] for _ in range(P)]
    index_of = {int(tid): k for k, tid in enumerate(lidar.track_ids.tolist())}
    # every usable camera's matched persons, as (camera, person) pairs in camera order: one test for all
    pair_kp, pair_sc, pair_person, pair_camera, pair_weight, used = [], [], [], [], [], []
    for v in _nearest_views(views, float(lidar.t), cfg.max_view_dt_s) if P else ():
        est, fr = v.estimate, v.frame
        kp = np.full((P, 17, 2), np.nan)
        sc = np.zeros((P, 17))
        weight = np.zeros(P)
        conf = np.asarray(est.match_confidence, float).reshape(-1)
        for m, (tid, det) in enumerate(np.asarray(est.matches, np.int64).reshape(-1, 2).tolist()):
            k = index_of.get(tid)
            if k is not None and 0 <= det < fr.num_detections:
                kp[k], sc[k] = fr.keypoints[det], fr.scores[det]
                c = float(conf[m]) if m < len(conf) else 1.0
                weight[k] = min(max(c, 0.0), 1.0) if np.isfinite(c) else 0.0
        # only the persons matched in this view: the others' keypoints are all missing, their evidence 0
        rows = np.flatnonzero(sc.any(axis=1) | np.isfinite(kp).any(axis=(1, 2)))
        if not len(rows):
            continue
        pair_kp.append(kp[rows])
        pair_sc.append(sc[rows])
        pair_person.append(rows)
        pair_weight.append(weight[rows])
        pair_camera.append(np.full(len(rows), len(used)))
        used.append(est)
    if used:
        person = np.concatenate(pair_person)
        diag: dict = {}
        b, f, n_used = _facing_evidence(
            np.asarray(lidar.joints, float), np.concatenate(pair_kp), np.concatenate(pair_sc), person,
            np.concatenate(pair_camera), *(np.stack([np.asarray(getattr(e, name), float) for e in used])
                                           for name in ("R_cam_from_world", "t_cam_from_world", "K")), cfg,
            np.array([float(e.reproj_err_px) for e in used]), diag=diag)
        # a match the matcher doubts (near its gate, or another pairing about as good: a neighbour, a split
        # person) may be of someone else, whose keypoints say nothing of this person's facing: each pair's
        # evidence is weighed by its match confidence (a tempered likelihood: 0 gives none, 1 all)
        w = np.concatenate(pair_weight)
        b, f = b * w, f * w
        # each person's log-likelihood per hypothesis and turn, its cameras' tempered the same way
        turn_ll = np.zeros(diag["ll_turn"].shape[:2] + (P,))
        np.add.at(turn_ll.transpose(2, 0, 1), person, (diag["ll_turn"] * w).transpose(2, 0, 1))
        turn_yaw = diag["yaw"]
        np.add.at(body, person, b)  # in pair order: each person's cameras summed in camera order
        np.add.at(face, person, f)
        for k, cam in zip(person[(b != 0) | (f != 0)].tolist(),
                          np.concatenate(pair_camera)[(b != 0) | (f != 0)].tolist()):
            cams[k].append(used[cam].camera_id)
        # the cameras whose body evidence counted, per person: a views' turn needs two (a face-only view adds
        # nothing to the turn's likelihood)
        body_cams = np.zeros(P, np.int64)
        np.add.at(body_cams, person, ((n_used >= cfg.min_keypoints) & (w > 0)).astype(np.int64))
    prior = (lidar_prior_llr(lidar.facing_llr, cfg) if lidar.facing_llr is not None else np.zeros(P)).tolist()
    if not used:
        body_cams = np.zeros(P, np.int64)
    out = []
    for k, tid in enumerate(lidar.track_ids.tolist()):
        llr = float(body[k] + face[k])
        # the LiDAR's evidence is a prior, not a verdict of its own: with no camera's evidence the stage's decision
        # stands (it has acted on it already)
        post = llr + prior[k]
        verdict = ("undecided" if not cams[k] else "kept" if post >= cfg.decide_llr else
                   "turned" if post <= -cfg.decide_llr else "undecided")
        turn = 0.0
        if body_cams[k] >= 2 and cfg.turn_to_views:  # (one camera: its pose error and a turn are confounded)
            h = 1 if verdict == "turned" else 0
            wide = slice(2 * _HALF_GRID + 1, None)  # only the wide turns (+-22.5 deg and beyond): a side-on reading
            g = 2 * _HALF_GRID + 1 + int(np.argmax(turn_ll[h, wide, k])) if cfg.facing_outlier_share > 0 else _HALF_GRID
            # the views' most likely body of all (either hypothesis, any turn) must be this hypothesis' (a view that
            # reads the other one, outweighed by the LiDAR's prior, would otherwise pull this body half way round: a
            # compromise neither the views nor the prior support), and beat it unturned by decide_llr
            if (turn_ll[h, g, k] >= turn_ll[1 - h, :, k].max()
                    and turn_ll[h, g, k] - turn_ll[h, _HALF_GRID, k] >= cfg.decide_llr):
                turn = float(turn_yaw[g])
        out.append(FacingDecision(int(tid), llr, float(body[k]), float(face[k]), tuple(cams[k]), verdict, prior[k],
                                  turn))
    return out


@dataclass
class _DecidedHeading:
    heading: np.ndarray  # (2,) unit, world x/y: the front the cameras decided
    t_decided: float
    # nats for "faces along heading", the views' evidence only (no LiDAR prior: the stage's facing_llr is its
    # current belief, given afresh with each frame, so it is added per frame, never stored): the deciding frame's
    # views' LLR signed for the heading, plus the undecided frames' views' LLR since
    views_log_odds: float


class CameraFacing:
    """Re-faces LiDAR persons by the cameras that see them (:func:`decide_facing`), per track over time.

    ``process(lidar, views) -> LidarPersons``: a person decided ``turned`` is turned round
    (:func:`freecap_core.lidar_pose.turn_persons_round`: joints, body pose and its sigma); a decided
    track keeps its front (world x/y, as decided) for ``memory_s`` after its last decision, and an
    undecided estimate facing against it (below ``memory_flip_below``) is turned round too. The memory
    holds the views' evidence only, as log-odds ``m`` (nats) for that front: the deciding frame's views' ``llr``
    signed for the front (``-llr`` when turned, ``llr`` when kept), never the LiDAR prior, which each frame brings
    afresh (``FacingDecision.prior_llr``, for the estimate as given) and which would be counted twice if the
    memory held it too. Each undecided frame with an estimate along the front or against it
    (``|facing . heading| >= -memory_flip_below``) adds its views' LLR, signed for the front; that frame's
    posterior for the front is ``m + prior_llr`` (estimate along it) or ``m - prior_llr`` (against it), and at
    a posterior <= 0 the memory is forgotten (a verdict later views, or the LiDAR's evidence, contradict is not
    carried). An estimate against the front is turned round when ``m > prior_llr`` (the posterior for the front
    positive), unless its own frame's LLR is positive (its views favour it as given: a person may have turned).
    A person's :attr:`FacingDecision.turn_rad` (the views' turn of the decided body) is applied after (not to a
    person the memory turned round: that turn was of the estimate as given). ``last_decisions`` holds the frame's
    :class:`FacingDecision` list; ``stats`` counts ``decided``, ``turned`` (by a decision),
    ``turned_by_memory``, ``turned_by_views`` (turned by a ``turn_rad``) and ``undecided`` person-frames, and
    ``lidar_prior``: those that came with the LiDAR's
    facing evidence (a finite ``LidarPersons.facing_llr``).
    """

    def __init__(self, config: CameraFacingConfig | None = None):
        self.config = config or CameraFacingConfig()
        self.last_decisions: list[FacingDecision] = []
        self._tracks: dict[int, _DecidedHeading] = {}
        self.stats = {"decided": 0, "turned": 0, "turned_by_memory": 0, "undecided": 0, "lidar_prior": 0,
                      "turned_by_views": 0}

    def process(self, lidar: LidarPersons, views: Sequence = ()) -> LidarPersons:
        cfg = self.config
        t = float(lidar.t)
        self._tracks = {k: v for k, v in self._tracks.items() if t - v.t_decided <= cfg.memory_s}
        decisions = decide_facing(lidar, views, cfg) if lidar.num_persons else []
        self.last_decisions = decisions
        if lidar.facing_llr is not None:
            self.stats["lidar_prior"] += int(np.count_nonzero(np.isfinite(lidar.facing_llr)))
        if not decisions:
            return lidar
        # a person without pelvis, hips or shoulders has no facing to test or turn
        core = np.all(np.isfinite(lidar.joints[:, [0, 1, 2, 16, 17]]), axis=(1, 2))
        fwd = body_facing_xy(np.where(core[:, None, None], lidar.joints, 0.0))
        turn = np.zeros(lidar.num_persons, bool)
        for i, d in enumerate(decisions):
            f = fwd[i]
            if not core[i] or not np.any(f):
                continue
            mem = self._tracks.get(d.track_id)
            if d.verdict != "undecided":
                self.stats["decided"] += 1
                turn[i] = d.verdict == "turned"
                self.stats["turned"] += int(turn[i])
                # the views' evidence for the decided front (the prior, this frame's, is not stored: see above)
                # (the heading of the body as output: after the views' turn of it, below)
                h = -f if turn[i] else f.copy()
                if d.turn_rad:
                    c, sn = np.cos(d.turn_rad), np.sin(d.turn_rad)
                    h = np.array([c * h[0] - sn * h[1], sn * h[0] + c * h[1]])
                self._tracks[d.track_id] = _DecidedHeading(h, t, -d.llr if turn[i] else d.llr)
                continue
            self.stats["undecided"] += 1
            if mem is None:
                continue
            along = float(f @ mem.heading)
            if abs(along) >= -cfg.memory_flip_below:
                # this frame's own views, too weak to decide, still count for or against the remembered front (an
                # estimate along it: the LLR as given; against it: its opposite); the frame's posterior for the
                # front adds this frame's LiDAR prior, signed the same way; a verdict the views since, or the
                # LiDAR's evidence, no longer support is forgotten, not carried
                sign = 1.0 if along > 0 else -1.0
                mem.views_log_odds += sign * d.llr
                if mem.views_log_odds + sign * d.prior_llr <= 0.0:
                    del self._tracks[d.track_id]
                    continue
            # the memory bridges frames whose views do not speak against it (none, or weakly for turning): an
            # estimate the frame's own views favour as given is left as it is (a person may have turned since), and
            # so is one the LiDAR's evidence for it as given outweighs the views' (remembered, this frame's
            # included) for the remembered front
            turn[i] = along < cfg.memory_flip_below and d.llr <= 0.0 and d.prior_llr < mem.views_log_odds
            self.stats["turned_by_memory"] += int(turn[i])
        out = turn_persons_round(lidar, turn) if turn.any() else lidar
        # the views' turn is of the decided body (the estimate as given, or turned round by the verdict): not of one the
        # memory turned round
        yaw = np.array([d.turn_rad if core[i] and (d.verdict != "undecided" or not turn[i]) else 0.0
                        for i, d in enumerate(decisions)])
        self.stats["turned_by_views"] += int(np.count_nonzero(yaw))
        return _turned_by(out, yaw) if np.any(yaw) else out


def _turned_by(persons: LidarPersons, yaw_rad: np.ndarray) -> LidarPersons:
    """Each person turned by yaw_rad (P,) radians about the vertical through its pelvis: joints, and the body pose's
    global orientation (row 0) premultiplied by the turn about world z; the local pose, its sigma and the facing
    evidence as they are."""
    from scipy.spatial.transform import Rotation

    which = np.flatnonzero(yaw_rad)
    joints = persons.joints.copy()
    c, s = np.cos(yaw_rad[which])[:, None], np.sin(yaw_rad[which])[:, None]
    pel = joints[which, :1]
    d = joints[which] - pel
    joints[which, :, 0] = pel[..., 0] + c * d[..., 0] - s * d[..., 1]
    joints[which, :, 1] = pel[..., 1] + s * d[..., 0] + c * d[..., 1]
    body = persons.body_pose
    if body is not None:
        body = body.copy()
        rz = Rotation.from_euler("z", yaw_rad[which][:, None])
        body[which, 0] = (rz * Rotation.from_rotvec(body[which, 0])).as_rotvec()
    return replace(persons, joints=joints, body_pose=body)


__all__ = ["CameraFacing", "CameraFacingConfig", "FacingDecision", "VERDICTS", "camera_facing_llr",
           "decide_facing", "face_visibility_llr", "lidar_prior_llr"]
