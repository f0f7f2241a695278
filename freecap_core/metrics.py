"""The paper's evaluation metrics (following LiveHPS), as pure NaN-aware numpy functions.

Every function takes batched arrays with any leading axes (frames, persons, ...) and treats
NaN as *absent*: an absent joint, person or frame is excluded from every mean, never counted
as zero error. A mean over nothing is NaN (no warning). Positions are metres in the world
(LiDAR) frame; errors are reported in the unit in the function name (``_mm``, ``_deg``,
``_cm``, ``_mps2``). Conventions: ``docs/conventions.md``.

Metrics (paper, "Following LiveHPS, our evaluation metrics include J/V Err (PS/PST) (mm),
Ang Err (degree), Accel Err (m/s^2)"):

- **J Err (PS)** :func:`j_err_ps_mm` — MPJPE over the SMPL-24 joints after subtracting each
  skeleton's own pelvis (pose + shape; translation removed).
- **J Err (PST)** :func:`j_err_pst_mm` — the same in world coordinates (pose, shape, translation).
- **V Err (PS/PST)** :func:`v_err_mm` — the same over mesh vertices, when a body model with
  vertices is available (the pelvis *joint* is subtracted in the PS form, as LiveHPS does).
- **PA-MPJPE** :func:`pa_mpjpe_mm` — MPJPE after a similarity (scale, rotation, translation)
  Procrustes alignment per person-frame.
- **Ang Err (LiveHPS)** :func:`ang_err_livehps_deg` — LiveHPS's released evaluation code
  (``test.py: cal_ang``): per joint of the 19 in :data:`LIVEHPS_ANGLE_JOINTS` it composes the
  local rotations from that joint down its kinematic chain to the chain's leaf
  (:func:`livehps_chain_rotations`), takes the rotation angle |θ| of that product in degrees,
  and averages ``| |θ_pred| - |θ_gt| |``. It compares angle *magnitudes* only (a rotation about
  the wrong axis by the right angle scores 0), so it is kept for comparability with the
  paper's tables, not as a measure of correctness.
- **Ang Err (global geodesic)** :func:`ang_err_global_deg` — the geodesic angle between
  predicted and true *global* joint rotations from forward kinematics; a true distance.
- **Accel Err** :func:`accel_err_mps2` — second differences of joint positions at the true
  frame rate; mean over joints of ``|a_pred - a_gt|``, m/s^2 (the usual HMR/VIBE definition).
  LiveHPS's released ``test.py`` instead prints a "jitter" (third differences of the predicted
  root-relative joints only, at dt = 0.1 s, divided by 100); the paper's table does not say
  which it reports, so this is the definition that compares prediction with truth.
- **Matching accuracy** :func:`matching_scores` — the share of ground-truth (LiDAR person,
  camera detection) pairs assigned correctly, and the count of false matches.
- **Camera pose error** :func:`rotation_error_deg` (geodesic, degrees) and
  :func:`center_error_cm` (camera-centre distance, cm).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import geometry
from .errors import ShapeError
from .geometry import rotation_angle, rotvec_to_matrix_scipy
from .kinematics import forward_kinematics
from .skeleton import NUM_JOINTS

#: The 19 SMPL joints of LiveHPS's Ang Err: 0-9, 12, 13, 14, 16-21 (the joints whose rotation
#: moves a child joint; feet, head and hands are leaves and excluded).
LIVEHPS_ANGLE_JOINTS = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21], dtype=np.int64)

# LiveHPS's chain composition (test.py, ``local2global``). Chains are walked leaf -> root with
# ``M = R_joint @ M`` and each joint keeps the product of the *last* chain that visited it, so
# joint j ends with M_j = R_j @ M_next(j), ``next`` below (-1: M_j = R_j). Levels run leaf-first.
_LIVEHPS_NEXT = {0: -1, 12: -1, 7: -1, 8: -1, 20: -1, 21: -1,
                 9: 12, 4: 7, 5: 8, 18: 20, 19: 21,
                 6: 9, 1: 4, 2: 5, 16: 18, 17: 19,
                 3: 6, 13: 16, 14: 17}
_LIVEHPS_LEVELS = (
    np.array([0, 12, 7, 8, 20, 21]),
    np.array([9, 4, 5, 18, 19]),
    np.array([6, 1, 2, 16, 17]),
    np.array([3, 13, 14]),
)


# --------------------------------------------------------------------------- helpers
def _arr(name: str, value, last: tuple[int, ...]) -> np.ndarray:
    """``value`` as a float array whose trailing axes are ``last`` (NaN allowed, inf rejected)."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name}: cannot convert to a float array ({exc})") from None
    if a.ndim < len(last) or a.shape[a.ndim - len(last):] != last:
        want = "(..., " + ", ".join(map(str, last)) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {a.shape}")
    if np.any(np.isinf(a)):
        raise ShapeError(f"{name}: contains inf (use NaN for absent values)")
    return a


def _same_shape(a_name: str, a: np.ndarray, b_name: str, b: np.ndarray) -> None:
    if a.shape != b.shape:
        raise ShapeError(f"{a_name} {a.shape} and {b_name} {b.shape} must have the same shape")


def nanmean(values) -> float:
    """Mean over the finite entries of ``values``; NaN (no warning) when there are none."""
    v = np.asarray(values, dtype=float)
    ok = np.isfinite(v)
    n = int(ok.sum())
    return float(v[ok].sum() / n) if n else float("nan")


def count_valid(values) -> int:
    """Number of finite entries (what a :func:`nanmean` averaged over)."""
    return int(np.isfinite(np.asarray(values, dtype=float)).sum())


def _rotmats(name: str, theta_or_R) -> np.ndarray:
    """Axis-angle (..., 3) -> (..., 3, 3) with NaN kept (scipy rejects NaN)."""
    th = np.asarray(theta_or_R, dtype=float)
    bad = ~np.all(np.isfinite(th), axis=-1)
    R = rotvec_to_matrix_scipy(np.where(bad[..., None], 0.0, th))
    R[bad] = np.nan
    return R


# --------------------------------------------------------------------------- positions
def joint_errors_m(pred_m, gt_m, *, align: str = "none", root: int = 0) -> np.ndarray:
    """Per-point Euclidean errors (..., N) metres between ``pred_m`` and ``gt_m`` (..., N, 3).

    align: ``"none"`` (world coordinates, PST), ``"root"`` (subtract point ``root`` of each
    skeleton, PS) or ``"procrustes"`` (similarity alignment per skeleton, PA). NaN where either
    point is absent (and everywhere in a skeleton whose root is absent under ``"root"``).
    """
    p = _arr("pred_m", pred_m, (3,))
    g = _arr("gt_m", gt_m, (3,))
    _same_shape("pred_m", p, "gt_m", g)
    if p.ndim < 2:
        raise ShapeError(f"pred_m: expected shape (..., N, 3), got {p.shape}")
    if align == "root":
        if not 0 <= root < p.shape[-2]:
            raise ShapeError(f"root: index {root} out of range for {p.shape[-2]} points")
        p = p - p[..., root : root + 1, :]
        g = g - g[..., root : root + 1, :]
    elif align == "procrustes":
        p = procrustes_align(p, g)
    elif align != "none":
        raise ShapeError(f"align: {align!r} is not one of 'none', 'root', 'procrustes'")
    return np.linalg.norm(p - g, axis=-1)


def j_err_pst_mm(pred_joints_m, gt_joints_m) -> float:
    """J Err (PST): MPJPE in world coordinates, mm. (..., 24, 3) metres each.

    >>> g = np.zeros((1, 24, 3)); p = g + [0.0, 0.0, 0.01]
    >>> round(j_err_pst_mm(p, g), 6)
    10.0
    """
    _check_joints("pred_joints_m", pred_joints_m)
    return 1000.0 * nanmean(joint_errors_m(pred_joints_m, gt_joints_m, align="none"))


def j_err_ps_mm(pred_joints_m, gt_joints_m) -> float:
    """J Err (PS): root-aligned MPJPE, mm — each skeleton's pelvis (joint 0) subtracted.

    (..., 24, 3) metres each. A person-frame whose pelvis is absent (NaN) in either is excluded.
    """
    _check_joints("pred_joints_m", pred_joints_m)
    return 1000.0 * nanmean(joint_errors_m(pred_joints_m, gt_joints_m, align="root", root=0))


def pa_mpjpe_mm(pred_joints_m, gt_joints_m) -> float:
    """PA-MPJPE, mm: MPJPE after a similarity Procrustes alignment (scale, R, t) per person-frame.

    (..., N, 3) metres each (usually N = 24). Person-frames with fewer than 3 joints present in
    both are excluded.
    """
    return 1000.0 * nanmean(joint_errors_m(pred_joints_m, gt_joints_m, align="procrustes"))


def v_err_mm(pred_vertices_m, gt_vertices_m, *, pred_root_m=None, gt_root_m=None) -> float:
    """V Err, mm: mean vertex error. Vertices (..., V, 3) metres.

    With ``pred_root_m`` and ``gt_root_m`` (..., 3) (each mesh's pelvis joint) the roots are
    subtracted first: V Err (PS). Without: V Err (PST).
    """
    p = _arr("pred_vertices_m", pred_vertices_m, (3,))
    g = _arr("gt_vertices_m", gt_vertices_m, (3,))
    _same_shape("pred_vertices_m", p, "gt_vertices_m", g)
    if (pred_root_m is None) != (gt_root_m is None):
        raise ShapeError("v_err_mm: give both pred_root_m and gt_root_m (PS) or neither (PST)")
    if pred_root_m is not None:
        pr = _arr("pred_root_m", pred_root_m, (3,))
        gr = _arr("gt_root_m", gt_root_m, (3,))
        if pr.shape != p.shape[:-2] + (3,) or gr.shape != g.shape[:-2] + (3,):
            raise ShapeError(f"roots must have shape {p.shape[:-2] + (3,)}, got {pr.shape} and {gr.shape}")
        p = p - pr[..., None, :]
        g = g - gr[..., None, :]
    return 1000.0 * nanmean(np.linalg.norm(p - g, axis=-1))


def procrustes_align(pred_m, gt_m) -> np.ndarray:
    """``pred_m`` (..., N, 3) mapped onto ``gt_m`` by the best similarity transform per skeleton.

    Umeyama's closed form (scale s, rotation R with det +1, translation t) minimising
    ``sum_j |s R p_j + t - g_j|^2`` over the points present (finite) in both. Returns the
    aligned points (..., N, 3); all NaN for a skeleton with fewer than 3 common points or a
    degenerate (all-coincident) prediction.
    """
    p = _arr("pred_m", pred_m, (3,))
    g = _arr("gt_m", gt_m, (3,))
    _same_shape("pred_m", p, "gt_m", g)
    w = (np.all(np.isfinite(p), axis=-1) & np.all(np.isfinite(g), axis=-1)).astype(float)  # (..., N)
    n = w.sum(axis=-1)  # (...,)
    p0 = np.where(w[..., None] > 0, p, 0.0)
    g0 = np.where(w[..., None] > 0, g, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mu_p = p0.sum(axis=-2) / n[..., None]
        mu_g = g0.sum(axis=-2) / n[..., None]
        pc = (p0 - mu_p[..., None, :]) * w[..., None]
        gc = (g0 - mu_g[..., None, :]) * w[..., None]
        cov = np.einsum("...ni,...nj->...ij", gc, pc) / n[..., None, None]  # (..., 3, 3) = E[g p^T]
        var_p = (pc**2).sum(axis=(-1, -2)) / n
    ok = (n >= 3) & (var_p > 1e-18)
    cov = np.where(ok[..., None, None], cov, np.eye(3))
    U, D, Vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    sign = np.where(sign == 0, 1.0, sign)
    S = np.ones(D.shape)
    S[..., 2] = sign
    R = np.einsum("...ij,...j,...jk->...ik", U, S, Vt)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (D * S).sum(axis=-1) / np.where(ok, var_p, 1.0)
    out = s[..., None, None] * np.einsum("...ij,...nj->...ni", R, p - mu_p[..., None, :]) + mu_g[..., None, :]
    out[~ok] = np.nan
    return out


def _check_joints(name: str, joints) -> None:
    a = np.asarray(joints)
    if a.ndim < 2 or a.shape[-2:] != (NUM_JOINTS, 3):
        raise ShapeError(f"{name}: expected shape (..., 24, 3) SMPL-24 joints, got {a.shape}")


# --------------------------------------------------------------------------- angles
def livehps_chain_rotations(theta) -> np.ndarray:
    """LiveHPS's per-joint chain products (..., 19, 3, 3) from local axis-angle ``theta`` (..., 24, 3).

    For joint j of :data:`LIVEHPS_ANGLE_JOINTS` (in that order): ``M_j = R_j @ R_c @ ... @ R_leaf``
    along j's chain towards the leaf that LiveHPS's ``local2global`` leaves in its cache —
    e.g. ``M_18 = R_18 R_20`` (left elbow, left wrist), ``M_3 = R_3 R_6 R_9 R_12``, ``M_0 = R_0``.
    NaN in theta propagates.
    """
    th = _arr("theta", theta, (NUM_JOINTS, 3))
    R = _rotmats("theta", th)
    M = np.empty_like(R)
    for level in _LIVEHPS_LEVELS:
        nxt = np.array([_LIVEHPS_NEXT[int(j)] for j in level])
        leaf = nxt < 0
        M[..., level[leaf], :, :] = R[..., level[leaf], :, :]
        if np.any(~leaf):
            M[..., level[~leaf], :, :] = R[..., level[~leaf], :, :] @ M[..., nxt[~leaf], :, :]
    return M[..., LIVEHPS_ANGLE_JOINTS, :, :]


def ang_err_livehps_deg(pred_theta, gt_theta, *, chain: bool = True) -> float:
    """Ang Err, LiveHPS-compatible form, degrees: mean over the 19 joints of ``| |θ_pred| - |θ_gt| |``.

    θ here is the rotation angle of LiveHPS's chain product (:func:`livehps_chain_rotations`),
    in [0, 180] degrees — what LiveHPS's released code computes. With ``chain=False`` it is the
    angle of each joint's own local rotation ``|theta_j|`` instead (the literal reading of
    "difference of axis-angle magnitudes"). pred_theta, gt_theta: (..., 24, 3) local
    axis-angle, radians (θ[0] the global orientation). Person-frames with NaN theta are excluded.

    >>> g = np.zeros((24, 3)); p = g.copy(); p[20] = [0.0, 0.0, np.radians(19.0)]
    >>> round(ang_err_livehps_deg(p, g), 6)  # left wrist 19 deg: in M_20, M_18, M_16, M_13 -> 4 * 19 / 19
    4.0
    """
    p = _arr("pred_theta", pred_theta, (NUM_JOINTS, 3))
    g = _arr("gt_theta", gt_theta, (NUM_JOINTS, 3))
    _same_shape("pred_theta", p, "gt_theta", g)
    if chain:
        ap = np.degrees(rotation_angle(livehps_chain_rotations(p)))
        ag = np.degrees(rotation_angle(livehps_chain_rotations(g)))
    else:
        j = LIVEHPS_ANGLE_JOINTS
        ap = np.degrees(rotation_angle(_rotmats("pred_theta", p[..., j, :])))
        ag = np.degrees(rotation_angle(_rotmats("gt_theta", g[..., j, :])))
    return nanmean(np.abs(ap - ag))


def global_rotations(theta) -> np.ndarray:
    """Global joint rotations (..., 24, 3, 3) from local axis-angle ``theta`` (..., 24, 3) by FK.

    ``G_j = G_parent @ R_j`` (:func:`freecap_core.kinematics.forward_kinematics`); NaN theta
    gives NaN rotations for that whole skeleton.
    """
    th = _arr("theta", theta, (NUM_JOINTS, 3))
    bad = ~np.all(np.isfinite(th), axis=(-1, -2))
    _, G = forward_kinematics(np.where(bad[..., None, None], 0.0, th), np.zeros(3), np.zeros((NUM_JOINTS, 3)),
                              return_rotations=True)
    G[bad] = np.nan
    return G


def geodesic_deg(R_a, R_b) -> np.ndarray:
    """Geodesic distance (...,) degrees between rotation matrices (..., 3, 3): angle of ``R_a^T R_b``.

    :func:`freecap_core.geometry.geodesic_deg` with the metrics' input checks (ShapeError on bad shapes)."""
    return geometry.geodesic_deg(_arr("R_a", R_a, (3, 3)), _arr("R_b", R_b, (3, 3)))


def ang_err_global_deg(pred_theta, gt_theta, *, joints=LIVEHPS_ANGLE_JOINTS) -> float:
    """Ang Err, global geodesic form, degrees: mean geodesic angle between global joint rotations.

    pred_theta, gt_theta: (..., 24, 3) local axis-angle radians; global rotations by FK
    (:func:`global_rotations`). ``joints`` selects the joints averaged over (default the 19
    LiveHPS joints, so both Ang Err forms cover the same joints; pass ``np.arange(24)`` for all).
    """
    p = _arr("pred_theta", pred_theta, (NUM_JOINTS, 3))
    g = _arr("gt_theta", gt_theta, (NUM_JOINTS, 3))
    _same_shape("pred_theta", p, "gt_theta", g)
    j = np.asarray(joints, dtype=np.int64)
    if j.ndim != 1 or np.any((j < 0) | (j >= NUM_JOINTS)):
        raise ShapeError(f"joints: expected SMPL joint indices 0-23, got {joints!r}")
    return nanmean(geodesic_deg(global_rotations(p)[..., j, :, :], global_rotations(g)[..., j, :, :]))


# --------------------------------------------------------------------------- motion
def accelerations(joints_m, dt_s: float) -> np.ndarray:
    """Second differences ``(x[t+1] - 2 x[t] + x[t-1]) / dt^2`` (F-2, ..., 3) m/s^2 along axis 0.

    joints_m: (F, ..., 3) metres, frames consecutive at period ``dt_s`` seconds (a missing frame
    is NaN, which makes the three accelerations that use it NaN).
    """
    x = _arr("joints_m", joints_m, (3,))
    if not (np.isfinite(dt_s) and dt_s > 0):
        raise ShapeError(f"dt_s: frame period must be > 0 seconds, got {dt_s!r}")
    if x.ndim < 2:
        raise ShapeError(f"joints_m: expected (F, ..., 3) with a frame axis, got {x.shape}")
    return (x[2:] - 2.0 * x[1:-1] + x[:-2]) / (dt_s * dt_s)


def accel_err_mps2(pred_joints_m, gt_joints_m, dt_s: float) -> float:
    """Accel Err, m/s^2: mean over frames and joints of ``|a_pred - a_gt|``.

    pred/gt: (F, ..., J, 3) metres, axis 0 = frames at the true period ``dt_s`` s (e.g. 0.1 s
    for a 10 Hz LiDAR). Triples of frames with a joint absent are excluded for that joint.
    """
    p = _arr("pred_joints_m", pred_joints_m, (3,))
    g = _arr("gt_joints_m", gt_joints_m, (3,))
    _same_shape("pred_joints_m", p, "gt_joints_m", g)
    if p.shape[0] < 3:
        return float("nan")
    return nanmean(np.linalg.norm(accelerations(p, dt_s) - accelerations(g, dt_s), axis=-1))


# --------------------------------------------------------------------------- matching
@dataclass(frozen=True)
class MatchingScore:
    """Matching against ground truth over a set of camera frames.

    num_gt: ground-truth (LiDAR person, detection) pairs; num_correct: of those, predicted;
    num_false: predicted pairs that are not ground truth (wrong person, or a false-positive
    detection matched); num_pred: all predicted pairs; accuracy = num_correct / num_gt
    (NaN when num_gt = 0).
    """

    num_gt: int
    num_correct: int
    num_false: int
    num_pred: int

    @property
    def accuracy(self) -> float:
        return self.num_correct / self.num_gt if self.num_gt else float("nan")


def _rows(name: str, value) -> np.ndarray:
    a = np.asarray(value)
    if a.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if a.ndim != 2 or a.shape[1] != 3 or a.dtype.kind not in "iu":
        raise ShapeError(f"{name}: expected (N, 3) integer rows (frame, person id, detection index), got "
                         f"{a.shape} {a.dtype}")
    return np.unique(a.astype(np.int64), axis=0)


def _row_isin(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Which rows of ``a`` (N, 3) occur in ``b`` (M, 3); both unique-sorted int64."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros(len(a), dtype=bool)
    both = np.concatenate([a, b])
    _, inv, counts = np.unique(both, axis=0, return_inverse=True, return_counts=True)
    return counts[inv.ravel()[: len(a)]] > 1


def matching_scores(pred_pairs, gt_pairs) -> MatchingScore:
    """Score predicted (LiDAR person, camera detection) pairs against the truth.

    pred_pairs, gt_pairs: (N, 3) integers ``(camera frame, LiDAR person id, detection index)``
    — one row per pair, all frames of one camera stacked. Duplicate rows count once.

    >>> s = matching_scores([[0, 7, 1], [0, 8, 0]], [[0, 7, 1], [0, 8, 2]])
    >>> (s.num_gt, s.num_correct, s.num_false, s.accuracy)
    (2, 1, 1, 0.5)
    """
    p = _rows("pred_pairs", pred_pairs)
    g = _rows("gt_pairs", gt_pairs)
    hit = _row_isin(p, g)
    return MatchingScore(num_gt=len(g), num_correct=int(hit.sum()), num_false=int((~hit).sum()), num_pred=len(p))


# --------------------------------------------------------------------------- cameras
def rotation_error_deg(R_pred_cam_from_world, R_gt_cam_from_world) -> np.ndarray:
    """Camera rotation error (...,) degrees: geodesic angle between estimated and true ``R_cam_from_world``."""
    return geodesic_deg(R_pred_cam_from_world, R_gt_cam_from_world)


def center_error_cm(R_pred, t_pred, R_gt, t_gt) -> np.ndarray:
    """Camera-centre distance (...,) cm between the estimated and true poses.

    R_* (..., 3, 3) ``R_cam_from_world``, t_* (..., 3) ``t_cam_from_world`` metres; the centre
    is ``-R^T t`` in the world (LiDAR) frame.
    """
    Rp = _arr("R_pred", R_pred, (3, 3))
    Rg = _arr("R_gt", R_gt, (3, 3))
    tp = _arr("t_pred", t_pred, (3,))
    tg = _arr("t_gt", t_gt, (3,))
    cp = -np.einsum("...ji,...j->...i", Rp, tp)
    cg = -np.einsum("...ji,...j->...i", Rg, tg)
    return 100.0 * np.linalg.norm(cp - cg, axis=-1)


__all__ = [
    "LIVEHPS_ANGLE_JOINTS", "MatchingScore", "accel_err_mps2", "accelerations", "ang_err_global_deg",
    "ang_err_livehps_deg", "center_error_cm", "count_valid", "geodesic_deg", "global_rotations", "j_err_ps_mm",
    "j_err_pst_mm", "joint_errors_m", "livehps_chain_rotations", "matching_scores", "nanmean", "pa_mpjpe_mm",
    "procrustes_align", "rotation_angle", "rotation_error_deg", "v_err_mm",
]
