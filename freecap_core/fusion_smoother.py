"""A fixed-lag smoother over the fused joints: the evidence of the frames after a frame, too.

The fuser is causal: frame t's joints come from frame t's sensors and a constant-velocity
prediction from frames t-1, t-2. When a person is occluded for a frame or two (every LiDAR joint
at low confidence, 16 cm per axis and more), the causal estimate is that frame's weak evidence
plus an extrapolation of the (equally weak) frames before it, and a limb in a fast swing ends
up 0.5-0.6 m off, even though the next frame sees it well again. Offline, and live wherever a
latency of ``lag_frames`` LiDAR periods is acceptable, that next frame is evidence too.

Per track and joint, over a window of frames k = 0..n-1 (times tau_k: the track's own last
``history_frames`` frames before the released frame, the released frame, and its frames among the
``lag_frames`` after it; frames the track is missing from are stepped over, and the window ends at a
gap longer than ``max_gap_s``) the smoothed joints y minimise::

    sum_k (y_k - z_k)^T Sigma_k^-1 (y_k - z_k)  +  sum_k |a_k(y)|^2 / sigma_a^2

z_k, Sigma_k: frame k's own evidence (:class:`FrameEvidence`: the fused joint with the causal
temporal prior taken out, and its covariance from the fusion objective's Gauss-Newton matrix;
LiDAR, cameras, links, posed-template prior, hinges); a_k the finite-difference acceleration
(m/s^2) at the inner frames, ``sigma_a = accel_sigma_mps2`` (the fuser's own motion prior).
It is a linear system per joint, solved in the accelerations' space (3(n-2) unknowns, Woodbury). A
well-observed joint (4-5 cm) is left nearly where it is (at 10 Hz, sigma_a dt^2 = 0.3 m); a joint with weak evidence in its frame is carried
by its neighbours in time on both sides. The window's past frames enter with their evidence,
not their smoothed values (a sliding-window approximation of a fixed-lag Kalman smoother).

**A robust acceleration prior per joint** (``joint_accel_scale_mps2``). People's joints accelerate little
most of the time and a lot now and then: on the synthetic train motions a wrist's acceleration is 8.4 m/s^2
RMS per axis, its 99.9th percentile about 70 m/s^2. The single Gaussian sigma_a = 30 m/s^2 fits neither: it is
far too loose for the usual frame (an occluded wrist read 0.5 m off, 0.3 m of acceleration-room away,
goes through) and too tight for the rare kick. So each inner frame's acceleration also pays a Cauchy
(Lorentzian) cost with the joint's own scale s_j (m/s^2 per axis, :func:`fit_joint_accel_scale`)::

    3 log(1 + |a_k|^2 / (3 s_j^2))

about the Gaussian |a_k|^2 / s_j^2 for small accelerations, a log cost for large ones, so a fast swing that
the evidence sees well is followed while a weakly seen joint is held to the smooth path. The sigma_a
Gaussian stays (the prior is never looser than before). It is minimised by iteratively reweighted least
squares from the Gaussian-only solution (``robust_iterations`` reweightings, counted, never timed): per
inner frame the quadratic weight 1 / sigma_a^2 + w_k / s_j^2, w_k = 1 / (1 + |a_k|^2 / (3 s_j^2)).

**A prior on each joint's offset from its parent** (``parent_relative``, the default; :func:`smooth_skeleton_window`).
A body moves together: a joint's offset from its parent accelerates far less than the joint (on the synthetic train
motions a hand's offset from its wrist 1.7 m/s^2 RMS per axis where the hand does 9.9, a foot's from its ankle 1.7
against 5.2, the torso's offsets 0.1-0.6 m/s^2; :data:`SYNTHETIC_RELATIVE_ACCEL_SCALE_MPS2`). Each offset
y_c - y_p pays the same robust cost at its own scale, which couples the joints along the tree; the skeleton's
(24 * 3n) system is solved exactly, leaves up, one (3n, 3n) inverse per joint. A weakly seen joint then follows
its well-seen parent's path, and a weakly seen person's limbs hold their posture through the weak frames.

**A bone-length limit after the solve** (``bone_sigma_m``, :func:`limit_bone_stretch`). Each joint is solved on
its own, so a weakly seen foot held to its smooth path can end further from a well-seen ankle than its bone
allows. The released frame's joints are then pulled in so that no bone is longer than the fused skeleton's
length, each stretch shared by the bone's two ends in proportion to their smoothed variances along it (the
window solve's posterior covariance at the released frame).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from .errors import FrameError
from .frames import FusedPersons
from .fusion_lidar_noise import STAND_IN_NOISE_CORRELATION_TIME_S
from .skeleton import NUM_JOINTS, SMPL_DEPTH, SMPL_PARENTS

#: Each SMPL joint's acceleration scale (m/s^2 per axis, RMS) on the synthetic motion library, at the LiDAR's
#: 10 Hz: :func:`fit_joint_accel_scale` on 12 scenes of the wide distribution's **train** split (``freecap bench
#: accuracy --fit-joint-accel 12``; never on the scored presets or the validation split). Real motion needs its
#: own fit (it is a property of the motions, like the hinge ranges).
SYNTHETIC_JOINT_ACCEL_SCALE_MPS2: tuple[float, ...] = (
    2.28, 2.28, 2.28, 2.28, 2.87, 2.87, 2.36, 4.8, 4.8, 2.42, 5.22, 5.22,  # pelvis .. feet
    2.64, 2.57, 2.57, 2.77, 2.63, 2.63, 4.92, 4.92, 8.4, 8.4, 9.94, 9.94)  # neck .. hands


#: Each joint's acceleration scale by the person's speed, the same synthetic motions:
#: :func:`fit_joint_accel_scale_by_speed` on 30 scenes of the wide distribution's **train** split (seeds 0-29, 10 s;
#: ``freecap bench accuracy --fit-joint-accel 30``; the faster bins need more scenes than the pooled fit to reach
#: 200 person-frames). ``(speeds (B,) m/s, scales (B, 24) m/s^2)``: a foot 2.4 m/s^2 standing, 9.0 at 1.2 m/s,
#: 22.4 at 2.6 m/s, 29.2 at 3.2 m/s.
SYNTHETIC_JOINT_ACCEL_SCALE_BY_SPEED: tuple[tuple[float, ...], tuple[tuple[float, ...], ...]] = (
    (0.02, 0.39, 0.62, 0.87, 1.22, 1.72, 2.55, 3.16),
    (
    (1.87, 1.87, 1.87, 1.87, 2.47, 2.47, 1.96, 2.38, 2.38, 2.03, 2.41, 2.41, 2.25, 2.18, 2.18, 2.41, 2.24, 2.24, 4.87, 4.87, 8.87, 8.87, 10.68, 10.68),
    (0.68, 0.7, 0.7, 0.68, 0.8, 0.8, 0.68, 1.45, 1.45, 0.69, 1.57, 1.57, 0.7, 0.71, 0.71, 0.73, 0.79, 0.79, 0.87, 0.87, 1.02, 1.02, 1.1, 1.1),
    (1.28, 1.3, 1.3, 1.28, 1.45, 1.45, 1.29, 2.9, 2.9, 1.29, 3.17, 3.17, 1.31, 1.32, 1.32, 1.35, 1.39, 1.39, 1.48, 1.48, 1.69, 1.69, 1.81, 1.81),
    (1.83, 1.84, 1.84, 1.83, 2.13, 2.13, 1.84, 4.79, 4.79, 1.85, 5.31, 5.31, 1.89, 1.88, 1.88, 1.93, 1.95, 1.95, 2.09, 2.09, 2.45, 2.45, 2.65, 2.65),
    (2.42, 2.44, 2.44, 2.43, 3.07, 3.07, 2.45, 8.1, 8.1, 2.47, 9.01, 9.01, 2.58, 2.55, 2.55, 2.66, 2.63, 2.63, 2.84, 2.84, 3.56, 3.56, 3.94, 3.94),
    (5.72, 5.73, 5.73, 5.72, 6.15, 6.15, 5.72, 12.05, 12.05, 5.73, 13.24, 13.24, 5.75, 5.75, 5.75, 5.78, 5.78, 5.78, 6.01, 6.01, 6.43, 6.43, 6.78, 6.78),
    (7.17, 7.18, 7.18, 7.17, 8.18, 8.18, 7.2, 20.35, 20.35, 7.22, 22.4, 22.4, 7.32, 7.3, 7.3, 7.42, 7.36, 7.36, 7.91, 7.91, 8.87, 8.87, 9.68, 9.68),
    (8.3, 8.32, 8.32, 8.31, 9.88, 9.88, 8.34, 26.46, 26.46, 8.36, 29.21, 29.21, 8.5, 8.46, 8.46, 8.62, 8.54, 8.54, 9.41, 9.41, 10.83, 10.83, 12.01, 12.01),
    ))


#: Each joint's offset from its parent (pelvis: the point itself), its acceleration scale (m/s^2 per axis, RMS) on
#: the synthetic motions at 10 Hz: :func:`fit_joint_accel_scale` of :func:`parent_relative` true skeletons, the same
#: 12 train scenes as :data:`SYNTHETIC_JOINT_ACCEL_SCALE_MPS2`. A body moves together: a hand's offset from its
#: wrist accelerates 1.7 m/s^2 where the hand itself does 9.9, the torso's offsets 0.1-0.6.
SYNTHETIC_RELATIVE_ACCEL_SCALE_MPS2: tuple[float, ...] = (
    2.28, 0.19, 0.19, 0.11, 2.58, 2.58, 0.29, 4.04, 4.04, 0.16, 1.67, 1.67,  # pelvis .. feet
    0.63, 0.47, 0.47, 0.42, 0.26, 0.26, 4.45, 4.45, 4.4, 4.4, 1.73, 1.73)  # neck .. hands

#: The same by the person's speed (:func:`fit_joint_accel_scale_by_speed` of :func:`parent_relative` skeletons, the
#: 30 train scenes of :data:`SYNTHETIC_JOINT_ACCEL_SCALE_BY_SPEED`).
SYNTHETIC_RELATIVE_ACCEL_SCALE_BY_SPEED: tuple[tuple[float, ...], tuple[tuple[float, ...], ...]] = (
    (0.02, 0.39, 0.62, 0.87, 1.22, 1.72, 2.55, 3.16),
    (
    (1.87, 0.12, 0.12, 0.1, 2.42, 2.42, 0.28, 1.36, 1.36, 0.14, 0.77, 0.77, 0.62, 0.45, 0.45, 0.55, 0.2, 0.2, 4.56, 4.56, 5.17, 5.17, 2.05, 2.05),
    (0.68, 0.18, 0.18, 0.03, 0.4, 0.4, 0.06, 1.12, 1.12, 0.05, 0.45, 0.45, 0.06, 0.15, 0.15, 0.13, 0.24, 0.24, 0.32, 0.32, 0.38, 0.38, 0.13, 0.13),
    (1.28, 0.22, 0.22, 0.06, 0.72, 0.72, 0.09, 2.35, 2.35, 0.07, 0.92, 0.92, 0.12, 0.19, 0.19, 0.15, 0.28, 0.28, 0.54, 0.54, 0.56, 0.56, 0.2, 0.2),
    (1.83, 0.26, 0.26, 0.09, 1.17, 1.17, 0.12, 4.05, 4.05, 0.08, 1.57, 1.57, 0.21, 0.24, 0.24, 0.18, 0.31, 0.31, 0.85, 0.85, 0.86, 0.86, 0.32, 0.32),
    (2.42, 0.32, 0.32, 0.17, 2.05, 2.05, 0.2, 7.18, 7.18, 0.12, 2.79, 2.79, 0.39, 0.36, 0.36, 0.25, 0.37, 0.37, 1.44, 1.44, 1.43, 1.43, 0.53, 0.53),
    (5.72, 0.31, 0.31, 0.14, 2.81, 2.81, 0.19, 10.5, 10.5, 0.12, 4.07, 4.07, 0.34, 0.33, 0.33, 0.26, 0.34, 0.34, 2.3, 2.3, 2.12, 2.12, 0.79, 0.79),
    (7.17, 0.52, 0.52, 0.27, 5.3, 5.3, 0.34, 18.57, 18.57, 0.21, 7.13, 7.13, 0.63, 0.57, 0.57, 0.43, 0.54, 0.54, 4.3, 4.3, 3.9, 3.9, 1.48, 1.48),
    (8.3, 0.62, 0.62, 0.36, 7.12, 7.12, 0.41, 24.44, 24.44, 0.25, 9.4, 9.4, 0.82, 0.7, 0.7, 0.49, 0.62, 0.62, 5.87, 5.87, 5.28, 5.28, 1.96, 1.96),
    ))


def parent_relative(joints: np.ndarray) -> np.ndarray:
    """Skeletons (..., 24, 3) with every joint but the pelvis replaced by its offset from its parent (m)."""
    X = np.asarray(joints, float)
    R = np.array(X)
    R[..., 1:, :] = X[..., 1:, :] - X[..., SMPL_PARENTS[1:], :]
    return R


#: SMPL joints by depth in the tree, root first.
_DEPTH_LEVELS = tuple(np.flatnonzero(SMPL_DEPTH == k) for k in range(int(SMPL_DEPTH.max()) + 1))


@dataclass(frozen=True)
class FrameEvidence:
    """What one fused frame's own evidence says about each joint, the causal temporal prior taken out.

    joints (P, 24, 3) metres world: the minimiser of the fusion objective without its temporal
    term (one Newton step from the fused joints); cov (P, 24, 3, 3) m^2: its per-joint covariance
    (the diagonal blocks of the inverse Gauss-Newton matrix). Rows follow the fused frame's people.
    """

    joints: np.ndarray
    cov: np.ndarray


def second_difference_matrix(times: np.ndarray) -> np.ndarray:
    """Acceleration operator D (n-2, n) for samples at ``times`` (n,) seconds: (D y)_k is the
    finite-difference acceleration at the inner sample k+1, in units of y per s^2."""
    t = np.asarray(times, float)
    n = len(t)
    D = np.zeros((max(n - 2, 0), n))
    for k in range(1, n - 1):
        h1, h2 = t[k] - t[k - 1], t[k + 1] - t[k]
        s = 2.0 / (h1 + h2)
        D[k - 1, k - 1], D[k - 1, k], D[k - 1, k + 1] = s / h1, -s * (1.0 / h1 + 1.0 / h2), s / h2
    return D


def sqrt_cov(cov: np.ndarray) -> np.ndarray:
    """The symmetric square root (..., 3, 3) of covariances ``cov`` (..., 3, 3)."""
    w, V = np.linalg.eigh(cov)
    return (V * np.sqrt(np.maximum(w, 0.0))[..., None, :]) @ np.swapaxes(V, -1, -2)


def fit_joint_accel_scale(joints: np.ndarray, dt: float) -> tuple[float, ...]:
    """Each joint's acceleration scale (24,) m/s^2: the RMS per axis of the finite-difference accelerations
    of true skeletons ``joints`` (F, P, 24, 3) metres sampled every ``dt`` s (the LiDAR period the smoother
    runs at), left and right pooled; person-frames with a NaN anywhere in the three samples are left out.
    A property of the motions, as the hinge ranges are: fit it on a training split, never on scored scenes.

    >>> t = np.arange(50)[:, None, None, None] * 0.1
    >>> J = np.zeros((50, 1, 24, 3)); J[..., 0] = 0.5 * 2.0 * t[..., 0] ** 2   # 2 m/s^2 along x everywhere
    >>> fit_joint_accel_scale(J, 0.1)[0]                                      # RMS over the 3 axes, 2 / sqrt(3)
    1.15
    """
    _, a = _finite_difference_accel(joints, dt, "fit_joint_accel_scale")
    a = a[np.all(np.isfinite(a), axis=(1, 2))]
    if len(a) == 0:
        raise FrameError("fit_joint_accel_scale: no person-frame with three finite samples")
    return _mirror_pooled_rms(a)


def _finite_difference_accel(joints, dt: float, who: str) -> tuple[np.ndarray, np.ndarray]:
    """``joints`` (F >= 3, P, 24, 3) m every ``dt`` s checked, as an array, and their central second differences
    (every person-frame of the middle samples: ((F - 2) P, 24, 3) m/s^2, NaN where a sample is)."""
    G = np.asarray(joints, float)
    if G.ndim != 4 or G.shape[2:] != (NUM_JOINTS, 3) or len(G) < 3 or not dt > 0:
        raise FrameError(f"{who}: joints (F >= 3, P, 24, 3) and dt > 0, got {G.shape}, {dt}")
    return G, ((G[2:] - 2.0 * G[1:-1] + G[:-2]) / dt**2).reshape(-1, NUM_JOINTS, 3)


def _mirror_pooled_rms(a: np.ndarray) -> tuple[float, ...]:
    """Each joint's RMS per axis (24,) of accelerations ``a`` (N, 24, 3), left and right pooled, rounded to 0.01."""
    from .skeleton import SMPL_MIRROR

    ms = np.mean(a * a, axis=(0, 2))  # (24,) mean square per axis
    ms = 0.5 * (ms + ms[SMPL_MIRROR])
    return tuple(round(float(v), 2) for v in np.sqrt(ms))


#: The speed bins (m/s, the pelvis's horizontal speed) of :func:`fit_joint_accel_scale_by_speed`: a person standing,
#: stepping, walking slowly, walking, walking fast, jogging, running.
ACCEL_SPEED_EDGES_MPS: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, np.inf)


def fit_joint_accel_scale_by_speed(joints: np.ndarray, dt: float, edges=ACCEL_SPEED_EDGES_MPS,
                                   min_samples: int = 200) -> tuple[tuple[float, ...], tuple[tuple[float, ...], ...]]:
    """Each joint's acceleration scale as a function of the person's speed: per bin of the pelvis's horizontal
    speed (``edges`` m/s; central difference over the same three samples), the bin's mean speed (B,) m/s and the
    RMS per axis of every joint's finite-difference acceleration (B, 24) m/s^2, left and right pooled, bins with
    fewer than ``min_samples`` person-frames left out. joints (F, P, 24, 3) metres every ``dt`` s, as
    :func:`fit_joint_accel_scale`. A running person's foot accelerates ten times a standing one's (the synthetic
    train motions: 1.5 m/s^2 standing, 9.7 walking at 1-1.5 m/s, 21 running at 2.5-3.5 m/s), so one scale pooled
    over all motions is too tight for a runner's feet and too loose for a standing person's.

    >>> t = np.arange(50)[:, None, None, None] * 0.1
    >>> J = np.zeros((50, 1, 24, 3)); J[..., 0] = 0.5 * 2.0 * t[..., 0] ** 2   # 2 m/s^2 along x: 0.2 .. 9.6 m/s
    >>> v, s = fit_joint_accel_scale_by_speed(J, 0.1, edges=(0.0, 2.5, 9.0), min_samples=10)
    >>> v, s[0][0], s[1][0]
    ((1.3, 5.7), 1.15, 1.15)
    """
    G, a = _finite_difference_accel(joints, dt, "fit_joint_accel_scale_by_speed")
    v = (np.linalg.norm(G[2:, :, 0, :2] - G[:-2, :, 0, :2], axis=-1) / (2.0 * dt)).reshape(-1)
    ok = np.all(np.isfinite(a), axis=(1, 2)) & np.isfinite(v)
    a, v = a[ok], v[ok]
    speeds, scales = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (v >= lo) & (v < hi)
        if m.sum() < min_samples:
            continue
        speeds.append(round(float(np.mean(v[m])), 2))
        scales.append(_mirror_pooled_rms(a[m]))
    if not speeds:
        raise FrameError(f"fit_joint_accel_scale_by_speed: no speed bin with {min_samples} person-frames")
    return tuple(speeds), tuple(scales)


def joint_accel_scale_at_speed(table, speed_mps: np.ndarray) -> np.ndarray:
    """The joints' acceleration scales (P, 24) m/s^2 at the people's speeds ``speed_mps`` (P,) m/s: the table
    ``(speeds (B,), scales (B, 24))`` of :func:`fit_joint_accel_scale_by_speed` interpolated linearly in speed,
    constant outside its bins; a NaN speed gets the fastest bin's scales (the loosest prior: the evidence decides)."""
    speeds, scales = np.asarray(table[0], float), np.asarray(table[1], float)
    v = np.asarray(speed_mps, float)
    v = np.where(np.isfinite(v), v, speeds[-1])
    return np.stack([np.interp(v, speeds, scales[:, j]) for j in range(NUM_JOINTS)], axis=-1)


def smooth_window(times: np.ndarray, z: np.ndarray, cov: np.ndarray, accel_sigma: float,
                  noise_correlation_time_s: float = 0.0, cov_sqrt: np.ndarray | None = None,
                  accel_scale: np.ndarray | None = None, robust_iterations: int = 3,
                  posterior_at: int | None = None) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """The smoothed joints (n, J, 3) of a window: samples at ``times`` (n,) s, measurements z (n, J, 3)
    with covariances cov (n, J, 3, 3), acceleration std ``accel_sigma`` (m/s^2), the measurements' errors
    correlated between samples by ``exp(-|t_k - t_l| / noise_correlation_time_s)`` (0: independent);
    cov_sqrt: :func:`sqrt_cov` of cov, when already known; accel_scale (J,) m/s^2: each joint's robust
    (Cauchy) acceleration scale, minimised by ``robust_iterations`` reweightings (None: the Gaussian
    alone); see the module doc. posterior_at: a sample index k; then ``(y, cov_k)`` is returned, cov_k
    (J, 3, 3) m^2 the smoothed joints' covariance at sample k (of the last reweighted quadratic problem).

    >>> t = np.arange(5) * 0.1
    >>> z = np.zeros((5, 1, 3)); z[2, 0, 0] = 1.0            # one frame 1 m off, weak evidence there
    >>> cov = np.tile(np.eye(3) * 1e-4, (5, 1, 1, 1)); cov[2] = np.eye(3)
    >>> float(smooth_window(t, z, cov, 30.0)[2, 0, 0]) < 0.1
    True
    """
    n, J = z.shape[:2]
    if n < 3:
        y = np.array(z, float)
        return y if posterior_at is None else (y, np.array(cov[posterior_at], float))
    D = second_difference_matrix(times)
    if noise_correlation_time_s > 0:
        # the window's measurement covariance S_kl = corr_kl cov_k^1/2 cov_l^1/2 per joint
        t = np.asarray(times, float)
        corr = np.exp(-np.abs(t[:, None] - t[None, :]) / noise_correlation_time_s)  # (n, n)
        half = np.swapaxes(sqrt_cov(cov) if cov_sqrt is None else cov_sqrt, 0, 1)  # (J, n, 3, 3)
        # the blocks cov_k^1/2 cov_l^1/2 = V V^T with V the square roots stacked (J, 3n, 3) (they are symmetric):
        # one product per joint, already in the (frame, axis) x (frame, axis) layout
        V = half.reshape(J, 3 * n, 3)
        S = (V @ np.swapaxes(V, -1, -2)) * np.kron(corr, np.ones((3, 3)))  # (J, 3n, 3n)
    else:
        S = np.zeros((J, n, 3, n, 3))
        ks = np.arange(n)
        S[:, ks, :, ks, :] = cov  # the advanced indices come first: (n, J, 3, 3) diagonal blocks
        S = S.reshape(J, 3 * n, 3 * n)
    zz = np.transpose(z, (1, 0, 2)).reshape(J, 3 * n, 1)
    DK = np.kron(D, np.eye(3))  # (3(n-2), 3n): the acceleration operator on the stacked (frame, axis) vector
    SD = (S.reshape(J * 3 * n, 3 * n) @ DK.T).reshape(J, 3 * n, 3 * (n - 2))  # S D^T, once per window
    DSD = DK[None] @ SD  # (J, 3(n-2), 3(n-2)): D S D^T
    Dz = DK[None] @ zz  # the evidence's accelerations

    last = {}

    def solve(weight):
        """minimise (y - z)^T S^-1 (y - z) + sum_k weight_k |a_k(y)|^2 (weight (J, n-2) s^4/m^2, > 0):
        (S^-1 + D^T W D) y = S^-1 z, solved in the accelerations' space (Woodbury, no inverse of S):
        y = z - S D^T (W^-1 + D S D^T)^-1 D z, a 3(n-2) system instead of 3n."""
        A = DSD.copy()
        A.reshape(J, -1)[:, ::3 * (n - 2) + 1] += 1.0 / np.repeat(weight, 3, axis=1)  # + W^-1 on the diagonal
        last["A"] = A
        return (zz - SD @ np.linalg.solve(A, Dz))[..., 0].reshape(J, n, 3)

    gauss = np.full((J, n - 2), 1.0 / accel_sigma**2)
    y = solve(gauss)
    if accel_scale is not None:
        s2 = 3.0 * np.broadcast_to(np.asarray(accel_scale, float), (J,))[:, None] ** 2  # (J, 1): 3 s_j^2
        for _ in range(int(robust_iterations)):
            a = np.einsum("kn,jna->jka", D, y)  # (J, n-2, 3) m/s^2
            w = 1.0 / (1.0 + np.sum(a * a, -1) / s2)
            y = solve(gauss + 3.0 * w / s2)
    y = y.transpose(1, 0, 2)
    if posterior_at is None:
        return y
    # (S^-1 + D^T W D)^-1 = S - S D^T A^-1 D S (Woodbury), its (k, k) block
    rows = SD[:, 3 * posterior_at:3 * posterior_at + 3, :]  # (J, 3, 3(n-2)): [S D^T]_k
    Skk = S[:, 3 * posterior_at:3 * posterior_at + 3, 3 * posterior_at:3 * posterior_at + 3]
    post = Skk - rows @ np.linalg.solve(last["A"], np.swapaxes(rows, -1, -2))
    return y, 0.5 * (post + np.swapaxes(post, -1, -2))


def smooth_skeleton_window(times: np.ndarray, z: np.ndarray, cov: np.ndarray, accel_sigma: float,
                           noise_correlation_time_s: float = 0.0, world_scale: np.ndarray | None = None,
                           offset_scale: np.ndarray | None = None, robust_iterations: int = 3,
                           posterior_at: int = 0, cov_sqrt: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Whole skeletons smoothed over a window, each joint's motion prior on its world path and on its offset from
    its parent: the joints (G, 24, 3) m at sample ``posterior_at`` and their covariances (G, 24, 3, 3) m^2.

    times (n,) s, or (G, n) each person's own; z (n, G, 24, 3) m the evidence of G people's skeletons, cov (n, G, 24, 3, 3) m^2 its per-joint
    covariance (errors correlated between samples by ``exp(-|t_k - t_l| / noise_correlation_time_s)``, as
    :func:`smooth_window`; cov_sqrt: :func:`sqrt_cov` of cov, when already known). The smoothed paths y minimise,
    per person::

        sum_j (y_j - z_j)^T S_j^-1 (y_j - z_j) + sum_j sum_k rho(a_k(y_j); s_j) + sum_{j > 0} sum_k rho(a_k(y_j - y_p(j)); o_j)

    rho(a; s) = |a|^2 / sigma_a^2 + 3 log(1 + |a|^2 / (3 s^2)) (the Gaussian ``accel_sigma`` plus the Cauchy term
    at the scale s; without a scale the Gaussian alone), a_k the finite-difference acceleration at the inner samples,
    s_j = ``world_scale`` (G, 24) m/s^2 of the joint's path, o_j = ``offset_scale`` (G, 24) of its offset from its
    parent p(j) (pelvis: no offset term). A body moves together: on the synthetic train motions a hand's offset from
    its wrist accelerates 1.7 m/s^2 where the hand does 9.9, the torso's offsets 0.1-0.6 m/s^2, so a weakly seen
    joint follows its parent's path where its own evidence is weak, and two well-seen neighbours are not held to
    a common motion. The offset terms couple the joints along the tree: per quadratic subproblem the (24 * 3n)
    system is solved exactly by eliminating the tree from the leaves up, in the accelerations' space (one
    (3(n-2), 3(n-2)) inverse per joint and reweighting), the robust terms by ``robust_iterations`` reweightings from
    the Gaussian solution, as :func:`smooth_window`.
    """
    n, G = z.shape[:2]
    N, m3 = 3 * n, 3 * (n - 2)
    t = np.broadcast_to(np.asarray(times, float), (G, n))
    h1, h2 = t[:, 1:-1] - t[:, :-2], t[:, 2:] - t[:, 1:-1]
    sc = 2.0 / (h1 + h2)
    D = np.zeros((G, n - 2, n))
    k_in = np.arange(n - 2)
    D[:, k_in, k_in], D[:, k_in, k_in + 1], D[:, k_in, k_in + 2] = sc / h1, -sc * (1.0 / h1 + 1.0 / h2), sc / h2
    DK = (D[:, :, None, :, None] * np.eye(3)[None, None, :, None, :]).reshape(G, m3, N)
    corr = (np.exp(-np.abs(t[:, :, None] - t[:, None, :]) / noise_correlation_time_s) if noise_correlation_time_s > 0
            else np.broadcast_to(np.eye(n), (G, n, n)))
    corr3 = np.repeat(np.repeat(corr, 3, axis=-1), 3, axis=-2)
    V = np.moveaxis(sqrt_cov(cov) if cov_sqrt is None else cov_sqrt, 0, 2).reshape(G, NUM_JOINTS, N, 3)
    S = (V @ np.swapaxes(V, -1, -2)) * corr3[:, None]  # (G, 24, N, N): each joint's window covariance
    zz = np.moveaxis(z, 0, 2).reshape(G, NUM_JOINTS, N)
    b = np.linalg.solve(S, zz[..., None])[..., 0]  # S^-1 z
    DKg = DK[:, None]  # (G, 1, m, N), m = 3(n-2)
    DKgT = np.swapaxes(DKg, -1, -2)
    R = DKg @ S  # (G, 24, m, N): DK S
    Psi_inv = np.linalg.inv(R @ DKgT)  # (G, 24, m, m): (DK S DK^T)^-1
    parent = SMPL_PARENTS
    g0 = 1.0 / accel_sigma**2
    k = int(posterior_at)
    Rk = R[..., 3 * k:3 * k + 3]  # (G, 24, m, 3)
    Skk = S[..., 3 * k:3 * k + 3, 3 * k:3 * k + 3]

    def solve(w_world, w_offset, with_cov):
        """The quadratic subproblem at per-sample weights w_world, w_offset (G, 24, n-2): the paths (G, 24, n, 3)
        and, with ``with_cov``, the covariances (G, 24, 3, 3) at sample k. Every prior term and every message of
        the elimination is D^T C D (C (m, m) per joint), so H_c = S_c^-1 + D^T C_c D is handled through
        Phi_c = D H_c^-1 D^T = (Psi_c^-1 + C_c)^-1 (Woodbury), one (m, m) inverse per joint:
        the message to the parent is C_p += W_c - W_c Phi_c W_c, b_p += D^T W_c Phi_c Psi_c^-1 D S_c b_c, and
        H_c^-1 r = S_c r - (D S_c)^T (C_c - C_c Phi_c C_c) D S_c r on the way back down."""
        ww = np.repeat(w_world, 3, axis=-1)  # (G, 24, m)
        wo = np.repeat(w_offset, 3, axis=-1)
        C = np.zeros((G, NUM_JOINTS, m3, m3))
        idx = np.arange(m3)
        C[..., idx, idx] = ww + wo
        bt = b.copy()
        Phi = np.empty_like(C)
        for js in reversed(_DEPTH_LEVELS[1:]):  # leaves up
            Ph = np.linalg.inv(Psi_inv[:, js] + C[:, js])
            Phi[:, js] = Ph
            W = wo[:, js]  # (G, k, m)
            msgC = -(W[..., :, None] * Ph * W[..., None, :])
            msgC[..., idx, idx] += W
            u = (Ph @ (Psi_inv[:, js] @ (R[:, js] @ bt[:, js, :, None])))[..., 0]  # Phi Psi^-1 DK S b
            msgb = (DKgT @ (W * u)[..., None])[..., 0]  # DK^T W (...)
            for i, c in enumerate(js):
                C[:, parent[c]] += msgC[:, i]
                bt[:, parent[c]] += msgb[:, i]
        Ph0 = np.linalg.inv(Psi_inv[:, 0] + C[:, 0])
        Phi[:, 0] = Ph0
        CPC = C - C @ Phi @ C  # (G, 24, m, m)
        def apply_Hinv(j, r):  # H_j^-1 r for the joints j, r (G, len(j), N)
            Rr = R[:, j] @ r[..., None]
            return (S[:, j] @ r[..., None] - np.swapaxes(R[:, j], -1, -2) @ (CPC[:, j] @ Rr))[..., 0]
        y = np.empty((G, NUM_JOINTS, N))
        y[:, [0]] = apply_Hinv([0], bt[:, [0]])
        post = Pi = None
        if with_cov:  # the covariance's (k, k) block per joint, and Pi = D P D^T for the children's
            post = np.empty((G, NUM_JOINTS, 3, 3))
            Pi = np.empty((G, NUM_JOINTS, m3, m3))
            post[:, 0] = Skk[:, 0] - np.swapaxes(Rk[:, 0], -1, -2) @ CPC[:, 0] @ Rk[:, 0]
            Pi[:, 0] = Phi[:, 0]
        for js in _DEPTH_LEVELS[1:]:
            W = wo[:, js]
            r = bt[:, js] + (DKgT @ (W * (DKg @ y[:, parent[js], :, None])[..., 0])[..., None])[..., 0]
            y[:, js] = apply_Hinv(js, r)
            if with_cov:
                WPW = W[..., :, None] * Pi[:, parent[js]] * W[..., None, :]
                Ph = Phi[:, js]
                Pi[:, js] = Ph + Ph @ WPW @ Ph
                L = Ph @ Psi_inv[:, js] @ Rk[:, js]  # (G, k, m, 3)
                post[:, js] = (Skk[:, js] - np.swapaxes(Rk[:, js], -1, -2) @ CPC[:, js] @ Rk[:, js]
                               + np.swapaxes(L, -1, -2) @ WPW @ L)
        return y.reshape(G, NUM_JOINTS, n, 3), post

    w_world = np.full((G, NUM_JOINTS, n - 2), g0)
    w_offset = np.full((G, NUM_JOINTS, n - 2), g0)
    w_offset[:, 0] = 0.0
    iterations = int(robust_iterations) if world_scale is not None or offset_scale is not None else 0
    y, post = solve(w_world, w_offset, iterations == 0)
    for it in range(iterations):
        off = y.copy()
        off[:, 1:] = y[:, 1:] - y[:, parent[1:]]
        for w, path, scale in ((w_world, y, world_scale), (w_offset, off, offset_scale)):
            if scale is not None:
                s2 = 3.0 * np.asarray(scale, float)[..., None] ** 2
                a = np.einsum("gkn,gjna->gjka", D, path)
                w[:] = g0 + 3.0 / (1.0 + np.sum(a * a, -1) / s2) / s2
        w_offset[:, 0] = 0.0
        y, post = solve(w_world, w_offset, it == iterations - 1)
    return y[:, :, k], 0.5 * (post + np.swapaxes(post, -1, -2))


def _bone_batches() -> tuple[np.ndarray, ...]:
    """The 23 bones (named by their child joint) in batches that share no joint: a greedy edge colouring of
    the skeleton tree, root to leaves (4 batches for SMPL-24, its largest joint degree)."""
    colour: dict[int, int] = {}
    for c in sorted(range(1, NUM_JOINTS), key=lambda j: (SMPL_DEPTH[j], j)):
        p = SMPL_PARENTS[c]
        used = {colour[b] for b in colour if b in (p, c) or SMPL_PARENTS[b] in (p, c)}
        colour[c] = min(k for k in range(NUM_JOINTS) if k not in used)
    return tuple(np.array(sorted(b for b in colour if colour[b] == k)) for k in range(max(colour.values()) + 1))


_BONE_BATCHES = _bone_batches()


def limit_bone_stretch(joints: np.ndarray, cov: np.ndarray, bone_lengths: np.ndarray, bone_sigma_m: float,
                       sweeps: int = 3) -> np.ndarray:
    """Joints (P, 24, 3) metres with no bone stretched past its length, each correction shared by the bone's
    two ends in proportion to their variances along it.

    joints (P, 24, 3) m; cov (P, 24, 3, 3) m^2 their covariances; bone_lengths (P, 23) m (the fuser's per-track
    estimate, bone b from ``SMPL_PARENTS[b + 1]`` to joint b + 1; NaN: that bone is left alone); bone_sigma_m
    the bone length's own std (m). For a bone stretched by r = |x_c - x_p| - l > 0 along its unit direction u,
    with variances v_c = u^T C_c u and v_p = u^T C_p u of child and parent, the linearised constraint's
    Kalman update shortens it by r (v_c + v_p) / (v_c + v_p + sigma_l^2): the child moves v_c / (v_c + v_p)
    of that towards the parent, the parent the rest towards the child. A well-seen joint under a weakly seen
    one hardly moves; a bone shorter than its length (a bend seen end-on) is not touched. ``sweeps``
    Gauss-Seidel passes over the 23 bones (counted, never timed), in batches of bones that share no joint.

    >>> from freecap_core.skeleton import bone_lengths, template_joints
    >>> X = template_joints(1.7)[None]; ell = bone_lengths(X)
    >>> X[0, 10, 0] += 1.0                                   # the left foot 1 m off, seen weakly ...
    >>> C = np.tile(np.eye(3) * 1e-3, (1, 24, 1, 1)); C[0, 10] = np.eye(3) * 0.1   # ... the ankle well
    >>> Y = limit_bone_stretch(X, C, ell, 0.0)
    >>> round(float(np.linalg.norm(Y[0, 10] - Y[0, 7]) - ell[0, 9]), 4), float(np.abs(Y[0, 7] - X[0, 7]).max()) < 0.01
    (0.0, True)
    """
    x = np.array(joints, float)
    C = np.asarray(cov, float)
    ell = np.asarray(bone_lengths, float)
    P = len(x)
    if x.shape != (P, NUM_JOINTS, 3) or C.shape != (P, NUM_JOINTS, 3, 3) or ell.shape != (P, NUM_JOINTS - 1):
        raise FrameError(f"limit_bone_stretch: joints (P, 24, 3), cov (P, 24, 3, 3), bone_lengths (P, 23), got "
                         f"{x.shape}, {C.shape}, {ell.shape}")
    s2 = float(bone_sigma_m) ** 2
    for _ in range(int(sweeps)):
        for child in _BONE_BATCHES:  # bones that share no joint, solved together
            parent = SMPL_PARENTS[child]
            d = x[:, child] - x[:, parent]  # (P, B, 3)
            dist = np.linalg.norm(d, axis=-1)
            r = dist - ell[:, child - 1]
            act = np.isfinite(r) & (r > 0) & np.all(np.isfinite(d), axis=-1)  # (P, B)
            if not np.any(act):
                continue
            u = d / np.where(act, dist, 1.0)[..., None]
            vc = np.einsum("pba,pbac,pbc->pb", u, C[:, child], u)
            vp = np.einsum("pba,pbac,pbc->pb", u, C[:, parent], u)
            vc = np.where(np.isfinite(vc), np.maximum(vc, 0.0), 1e12)
            vp = np.where(np.isfinite(vp), np.maximum(vp, 0.0), 1e12)
            v = vc + vp
            short = np.where(act, r * v / np.maximum(v + s2, 1e-300), 0.0)  # m the bone is shortened by
            share = np.where(v > 0, vc / np.maximum(v, 1e-300), 0.5)
            x[:, child] -= (short * share)[..., None] * u
            x[:, parent] += (short * (1.0 - share))[..., None] * u
    return x


class FixedLagSmoother:
    """Delays fused frames by ``lag_frames`` and smooths each joint over a window around it.

    lag_frames: frames after the released one that are waited for (latency = lag_frames LiDAR
    periods); history_frames: the track's own frames before it in the window (its last ones, however many
    frames it was missing from in between, each step at most ``max_gap_s``); accel_sigma_mps2: acceleration
    std of the motion prior (m/s^2); max_gap_s: a track unseen longer than this starts a new window;
    noise_correlation_time_s: the evidence's errors correlate between frames as ``exp(-dt / this)``
    (the LiDAR pose model's, measured: :func:`freecap_core.fusion_lidar_noise.fit_noise_correlation_time`;
    the default is the synthetic stand-in's; 0: independent); joint_accel_scale_mps2 (24,): each joint's
    robust acceleration scale (m/s^2 per axis, :func:`fit_joint_accel_scale`; the default is the synthetic
    train motions'; None: the Gaussian sigma_a alone, as before), minimised by ``robust_iterations``
    reweightings (module doc); bone_sigma_m: after the per-joint solve no bone is left stretched past the
    fused skeleton's length (:func:`limit_bone_stretch`, ``bone_sweeps`` passes), the length's std this (m; the
    default is the fuser's own bone term, ``FusionConfig.bone_sigma_m``; None: joints left as solved).
    parent_relative: each joint's offset from its parent has a motion prior too, and the whole skeleton is solved
    at once (:func:`smooth_skeleton_window`; the default); its scales ``relative_accel_scale_mps2`` (24,) m/s^2 per
    axis and ``relative_accel_scale_by_speed`` (speeds, scales), as the world ones (the synthetic train motions'
    by default; None: the Gaussian sigma_a alone on the offsets; the pooled scale is the floor, as for the world
    prior). False: each joint smoothed on its own (:func:`smooth_window`), as before 2026-12-22.
    :meth:`push` returns the frames released (in order), :meth:`flush` the rest at the end.
    """

    def __init__(self, lag_frames: int = 2, history_frames: int = 2, accel_sigma_mps2: float = 30.0,
                 max_gap_s: float = 0.5, noise_correlation_time_s: float = STAND_IN_NOISE_CORRELATION_TIME_S,
                 joint_accel_scale_mps2: tuple[float, ...] | None = SYNTHETIC_JOINT_ACCEL_SCALE_MPS2,
                 robust_iterations: int = 3, bone_sigma_m: float | None = 0.005, bone_sweeps: int = 3,
                 joint_accel_scale_by_speed=SYNTHETIC_JOINT_ACCEL_SCALE_BY_SPEED, parent_relative: bool = True,
                 relative_accel_scale_mps2: tuple[float, ...] | None = SYNTHETIC_RELATIVE_ACCEL_SCALE_MPS2,
                 relative_accel_scale_by_speed=SYNTHETIC_RELATIVE_ACCEL_SCALE_BY_SPEED):
        if lag_frames < 1 or history_frames < 0:
            raise FrameError(f"FixedLagSmoother: lag_frames >= 1 and history_frames >= 0, got {lag_frames}, "
                             f"{history_frames}")
        if not np.isfinite(accel_sigma_mps2) or accel_sigma_mps2 <= 0 or not max_gap_s > 0:
            raise FrameError("FixedLagSmoother: accel_sigma_mps2 and max_gap_s must be > 0")
        self.lag_frames = int(lag_frames)
        self.history_frames = int(history_frames)
        self.accel_sigma_mps2 = float(accel_sigma_mps2)
        self.max_gap_s = float(max_gap_s)
        self.noise_correlation_time_s = float(noise_correlation_time_s)
        if joint_accel_scale_mps2 is not None:
            scale = np.asarray(joint_accel_scale_mps2, float)
            if scale.shape != (NUM_JOINTS,) or not np.all(np.isfinite(scale) & (scale > 0)):
                raise FrameError(f"FixedLagSmoother: joint_accel_scale_mps2 must be {NUM_JOINTS} values > 0 m/s^2")
            self.joint_accel_scale_mps2 = scale
        else:
            self.joint_accel_scale_mps2 = None
        if robust_iterations < 0:
            raise FrameError(f"FixedLagSmoother: robust_iterations >= 0, got {robust_iterations}")
        self.robust_iterations = int(robust_iterations)
        if joint_accel_scale_by_speed is not None:
            speeds, scales = (np.asarray(x, float) for x in joint_accel_scale_by_speed)
            if (speeds.ndim != 1 or scales.shape != (len(speeds), NUM_JOINTS) or not len(speeds)
                    or np.any(np.diff(speeds) <= 0) or not np.all(np.isfinite(scales) & (scales > 0))):
                raise FrameError("FixedLagSmoother: joint_accel_scale_by_speed must be (speeds (B,) increasing m/s, "
                                 f"scales (B, {NUM_JOINTS}) > 0 m/s^2)")
            self.joint_accel_scale_by_speed = (speeds, scales)
        else:
            self.joint_accel_scale_by_speed = None
        if bone_sigma_m is not None and not (np.isfinite(bone_sigma_m) and bone_sigma_m >= 0) or bone_sweeps < 0:
            raise FrameError(f"FixedLagSmoother: bone_sigma_m >= 0 (or None) and bone_sweeps >= 0, got {bone_sigma_m}, "
                             f"{bone_sweeps}")
        self.bone_sigma_m = None if bone_sigma_m is None else float(bone_sigma_m)
        self.bone_sweeps = int(bone_sweeps)
        self.parent_relative = bool(parent_relative)
        self.relative_accel_scale_mps2 = (None if relative_accel_scale_mps2 is None
                                          else np.asarray(relative_accel_scale_mps2, float))
        if self.relative_accel_scale_mps2 is not None and (
                self.relative_accel_scale_mps2.shape != (NUM_JOINTS,)
                or not np.all(np.isfinite(self.relative_accel_scale_mps2) & (self.relative_accel_scale_mps2 > 0))):
            raise FrameError(f"FixedLagSmoother: relative_accel_scale_mps2 must be {NUM_JOINTS} values > 0 m/s^2")
        self.relative_accel_scale_by_speed = (None if relative_accel_scale_by_speed is None else
                                              tuple(np.asarray(x, float) for x in relative_accel_scale_by_speed))
        if self.relative_accel_scale_by_speed is not None:
            speeds, scales = self.relative_accel_scale_by_speed
            if (speeds.ndim != 1 or scales.shape != (len(speeds), NUM_JOINTS) or not len(speeds)
                    or np.any(np.diff(speeds) <= 0) or not np.all(np.isfinite(scales) & (scales > 0))):
                raise FrameError("FixedLagSmoother: relative_accel_scale_by_speed must be (speeds (B,) increasing m/s, "
                                 f"scales (B, {NUM_JOINTS}) > 0 m/s^2)")
        self._pending: deque = deque()  # (FusedPersons, FrameEvidence) not yet released
        self._history: deque = deque()  # released (FusedPersons, FrameEvidence, cov sqrt), the last (history + 1) gaps
        self.frames_smoothed = 0  # person-frames that had a window of >= 3 frames
        # person-frames whose skeleton solve was singular (two samples at one time, a rank-deficient covariance):
        # smoothed by the per-joint prior instead
        self.skeleton_solve_fallbacks = 0

    def push(self, fused: FusedPersons, evidence: FrameEvidence) -> list[FusedPersons]:
        """Add one fused frame with its evidence; returns the frames now released (0 or 1)."""
        P = len(fused.person_ids)
        if evidence.joints.shape != (P, NUM_JOINTS, 3) or evidence.cov.shape != (P, NUM_JOINTS, 3, 3):
            raise FrameError(f"FixedLagSmoother.push: evidence of shape {evidence.joints.shape} / "
                             f"{evidence.cov.shape} for {P} people")
        self._pending.append((fused, evidence, sqrt_cov(evidence.cov) if self.noise_correlation_time_s > 0 else
                              evidence.cov))
        return [self._release()] if len(self._pending) > self.lag_frames else []

    def flush(self) -> list[FusedPersons]:
        """Release every frame still waiting (end of a recording)."""
        out = []
        while self._pending:
            out.append(self._release())
        return out

    def _release(self) -> FusedPersons:
        fused, ev, half = self._pending[0]
        while self._history and fused.t - self._history[0][0].t > self.max_gap_s * (self.history_frames + 1):
            self._history.popleft()
        past = list(self._history) if self.history_frames else []
        future = list(self._pending)[1:]
        joints = np.array(fused.joints, float)
        post = np.array(ev.cov, float)  # the released joints' covariances: the smoothed ones where smoothed
        groups: dict = {}  # people with the same window times are smoothed in one batch
        for k, pid in enumerate(fused.person_ids):
            times, z, cov, sq, m = self._window(int(pid), fused.t, (ev.joints[k], ev.cov[k], half[k]), past, future)
            if len(times) >= 3:  # batched by window times (the skeleton solve: by length, each its own times)
                key = (len(times), m) if self.parent_relative else (tuple(times), m)
                groups.setdefault(key, []).append((k, np.stack(z), np.stack(cov), np.stack(sq), np.array(times)))
        for (_, m), members in groups.items():
            if self.parent_relative:
                try:
                    y, cy = self._smooth_relative(m, members)
                except np.linalg.LinAlgError:  # one singular person fails the batch: each alone, the failing ones
                    parts = []                 # by the per-joint prior
                    for g in members:
                        try:
                            parts.append(self._smooth_relative(m, [g]))
                        except np.linalg.LinAlgError:
                            self.skeleton_solve_fallbacks += 1
                            parts.append(self._smooth_per_joint(m, [g]))
                    y, cy = np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
            else:
                y, cy = self._smooth_per_joint(m, members)
            y = y.reshape(len(members), NUM_JOINTS, 3)
            cy = cy.reshape(len(members), NUM_JOINTS, 3, 3)
            for (k, *_), yk, ck in zip(members, y, cy):
                if np.all(np.isfinite(yk)):
                    joints[k] = yk
                    post[k] = ck
                    self.frames_smoothed += 1
        if self.bone_sigma_m is not None and len(joints):
            joints = limit_bone_stretch(joints, post, fused.bone_lengths, self.bone_sigma_m, self.bone_sweeps)
        self._pending.popleft()
        if self.history_frames:
            self._history.append((fused, ev, half))
        return replace(fused, joints=joints)

    def _smooth_per_joint(self, m: int, members: list) -> tuple[np.ndarray, np.ndarray]:
        """The released sample's smoothed joints (G * 24, 3) and covariances (G * 24, 3, 3) of people with the same
        window times (``members`` as :meth:`_smooth_relative`'s) by the per-joint prior (:func:`smooth_window`):
        the smoother's path without ``parent_relative``, and a singular skeleton solve's fallback (one person). A
        window it cannot smooth gives non-finite joints, and that person keeps the frame's own."""
        z, cov, sq = (np.concatenate([g[i] for g in members], axis=1) for i in (1, 2, 3))  # (n, G * 24, ...)
        times = members[0][4]
        scale = self._accel_scales(times, [g[1] for g in members])
        y, cy = smooth_window(times, z, cov, self.accel_sigma_mps2, self.noise_correlation_time_s, cov_sqrt=sq,
                              accel_scale=scale, robust_iterations=self.robust_iterations, posterior_at=m)
        return y[m], cy

    def _smooth_relative(self, m: int, members: list) -> tuple[np.ndarray, np.ndarray]:
        """The released sample's smoothed joints (G * 24, 3) and their covariances (G * 24, 3, 3) of a group's
        people (``members``: (row, z (n, 24, 3), cov (n, 24, 3, 3), cov sqrt, times (n,)) each, the released sample
        at index m): :func:`smooth_skeleton_window` with each joint's world scale and its offset's (at the person's
        speed, :meth:`_accel_scales`)."""
        G = len(members)
        times = np.stack([g[4] for g in members])  # (G, n)
        z = np.stack([g[1] for g in members], axis=1)  # (n, G, 24, 3)
        cov = np.stack([g[2] for g in members], axis=1)
        sq = np.stack([g[3] for g in members], axis=1) if self.noise_correlation_time_s > 0 else None
        zs = [g[1] for g in members]
        world = self._accel_scales(times, zs)
        offset = self._accel_scales(times, zs, relative=True)
        y, post = smooth_skeleton_window(times, z, cov, self.accel_sigma_mps2, self.noise_correlation_time_s,
                                         None if world is None else world.reshape(G, NUM_JOINTS),
                                         None if offset is None else offset.reshape(G, NUM_JOINTS),
                                         self.robust_iterations, m, cov_sqrt=sq)
        return y.reshape(G * NUM_JOINTS, 3), post.reshape(G * NUM_JOINTS, 3, 3)

    def _accel_scales(self, times: np.ndarray, z: list, relative: bool = False) -> np.ndarray | None:
        """The robust acceleration scales (G * 24,) m/s^2 of a group's people, z their windows' evidence joints
        (n, 24, 3) each: the pooled scale, raised to the speed table's at the person's speed, the pelvis's
        horizontal displacement over the window divided by its span (m/s, from the evidence). Never below the
        pooled scale: a speed read from noisy evidence that is too high loosens the prior (the evidence decides),
        one too low must not tighten it below what every motion needs (a standing person's gesturing wrist)."""
        base, table = ((self.relative_accel_scale_mps2, self.relative_accel_scale_by_speed) if relative
                       else (self.joint_accel_scale_mps2, self.joint_accel_scale_by_speed))
        if base is None:
            return None
        pooled = np.tile(base, len(z))
        if table is None:
            return pooled
        span = times[..., -1] - times[..., 0]  # (times (n,): one window's; (G, n): each person's)
        speed = np.array([np.linalg.norm(w[-1, 0, :2] - w[0, 0, :2]) for w in z]) / span
        return np.maximum(pooled, joint_accel_scale_at_speed(table, speed).reshape(-1))

    def _window(self, pid, t0, sample0, past, future):
        """The track's samples around t0: times, evidence joints, covariances, their square roots, and the index
        of t0 (``sample0``: its (joints, cov, cov_sqrt); ``past``/``future``: pending tuples). A frame the track is
        missing from is stepped over (a LiDAR model that loses an occluded person every other frame still gets
        a window); the window ends at a gap longer than ``max_gap_s`` between its samples."""
        times, samples = [t0], [sample0]
        for fr, ev, half in reversed(past):
            if len(times) > self.history_frames:  # the track's own history_frames samples before t0
                break
            row = np.nonzero(fr.person_ids == pid)[0]
            if times[0] - fr.t > self.max_gap_s:
                break
            if len(row) == 0:  # missing in that frame only: the window goes on past it (uneven times)
                continue
            if not np.all(np.isfinite(ev.joints[row[0]])):
                break
            times.insert(0, fr.t)
            samples.insert(0, (ev.joints[row[0]], ev.cov[row[0]], half[row[0]]))
        m = len(times) - 1
        for fr, ev, half in future:
            row = np.nonzero(fr.person_ids == pid)[0]
            if fr.t - times[-1] > self.max_gap_s:
                break
            if len(row) == 0:
                continue
            if not np.all(np.isfinite(ev.joints[row[0]])):
                break
            times.append(fr.t)
            samples.append((ev.joints[row[0]], ev.cov[row[0]], half[row[0]]))
        z, cov, sq = zip(*samples)
        return times, z, cov, sq, m


__all__ = ["FixedLagSmoother", "FrameEvidence", "smooth_window", "smooth_skeleton_window", "parent_relative", "second_difference_matrix", "sqrt_cov",
           "fit_joint_accel_scale", "limit_bone_stretch", "SYNTHETIC_JOINT_ACCEL_SCALE_MPS2",
           "fit_joint_accel_scale_by_speed", "joint_accel_scale_at_speed", "SYNTHETIC_JOINT_ACCEL_SCALE_BY_SPEED",
           "ACCEL_SPEED_EDGES_MPS", "SYNTHETIC_RELATIVE_ACCEL_SCALE_MPS2", "SYNTHETIC_RELATIVE_ACCEL_SCALE_BY_SPEED"]
