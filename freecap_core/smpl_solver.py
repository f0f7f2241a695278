"""SMPL solver: inverse kinematics from fused 3D joints to SMPL pose θ, translation T and shape.

Stand-in for the paper's learned SMPL solver. Per person and frame (vectorised over people):

1. **Shape.** The fuser's per-track bone lengths (held steady) give the person's height
   ``height_m`` (the ankle-to-head chain against the template's fractions) and the per-bone
   scale of :func:`freecap_core.skeleton.template_offsets`. With a user SMPL model
   (``SolverConfig.smpl_model_path``) β is fitted to the bone lengths
   (:func:`freecap_core.smpl_model.fit_betas`) and the model's own skeleton is used instead.
2. **Analytic swing initialisation**, level by level down the tree: a joint with one child
   gets the smallest rotation taking its rest bone onto the observed bone, composed onto its
   parent's rotation (its twist about the bone is not observable from joints and is kept at
   rest relative to the parent); the pelvis and spine3 (three children each) get the
   orthogonal-Procrustes (Kabsch) rotation of their child bones. Leaves (feet, head, hands)
   keep θ = 0.
3. **Least-squares refinement**: Gauss-Newton on confidence-weighted joint residuals, with a
   temporal prior to the previous frame's θ (std ``temporal_sigma_rad`` per frame at 20 Hz,
   scaled with the time step), a weak prior to the swing solution (keeps the unobservable
   twists at rest), and per-joint angle limits (|θ_j| clamped to ``JOINT_LIMITS_RAD``). Each
   step rotates joint j's subtree by a small world-frame rotation δ_j about joint j, whose
   Jacobian is ``-[p_k - p_j]x`` for every descendant k, then updates
   ``R_j <- exp(G_parent^T δ_j) R_j``.
4. **No flips**: each axis-angle is replaced by its equivalent closest to the previous frame's.

``PersonResult.joints`` are the fused joints (what the sensors say); ``fit_err_m`` is the
median distance between FK(θ) and them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import FrameError
from .frames import FusedPersons, PersonResult, PoseResults
from .geometry import matrix_to_rotvec, min_rotation, rotvec_to_matrix, spd_solve, weighted_kabsch
from .skeleton import NUM_BONES, NUM_JOINTS, SMPL_LEVELS, SMPL_PARENTS, template_joints, template_offsets

CHILDREN: tuple[tuple[int, ...], ...] = tuple(tuple(int(c) for c in np.flatnonzero(SMPL_PARENTS == j)) for j in range(NUM_JOINTS))
#: Joints whose rotation moves other joints (θ of the others, the leaves, stays 0).
FREE_JOINTS = np.array([j for j in range(NUM_JOINTS) if CHILDREN[j]], dtype=np.int64)
LEAF_JOINTS = np.array([j for j in range(NUM_JOINTS) if not CHILDREN[j]], dtype=np.int64)
#: Maximum rotation angle (radians) of each joint relative to its parent (a coarse joint-limit prior).
JOINT_LIMITS_RAD = np.deg2rad(np.array([
    180, 130, 130, 60, 160, 160, 45, 90, 90, 45, 60, 60,
    70, 45, 45, 70, 160, 160, 165, 165, 110, 110, 60, 60,
], dtype=float))
_TMPL_FRAC = np.linalg.norm(template_joints(1.0)[1:] - template_joints(1.0)[SMPL_PARENTS[1:]], axis=-1)
#: Bones along ankle -> knee -> hip -> pelvis -> spine -> neck -> head (both legs averaged) for height.
_HEIGHT_CHAIN_LEGS = (np.array([6, 3, 0]), np.array([7, 4, 1]))
_HEIGHT_CHAIN_TRUNK = np.array([2, 5, 8, 11, 14])
_HEIGHT_FRAC = 0.5 * (_TMPL_FRAC[_HEIGHT_CHAIN_LEGS[0]].sum() + _TMPL_FRAC[_HEIGHT_CHAIN_LEGS[1]].sum()) + _TMPL_FRAC[_HEIGHT_CHAIN_TRUNK].sum()

# descendant mask D[k, j] = k is in j's subtree (k != j)
_DESC = np.zeros((NUM_JOINTS, NUM_JOINTS), bool)
for _k in range(NUM_JOINTS):
    _a = SMPL_PARENTS[_k]
    while _a >= 0:
        _DESC[_k, _a] = True
        _a = SMPL_PARENTS[_a]


_FREE_PARENTS = np.maximum(SMPL_PARENTS[FREE_JOINTS], 0)
_FREE_IS_ROOT = FREE_JOINTS == 0
_DESC_FREE = _DESC[:, FREE_JOINTS]  # (24, F): k in free joint f's subtree
# per level of the tree: (single-child joints, their children), (three-child joints), leaves
_LEVEL_PLAN = tuple(
    (np.array([j for j in lv if len(CHILDREN[j]) == 1], dtype=np.int64),
     np.array([CHILDREN[j][0] for j in lv if len(CHILDREN[j]) == 1], dtype=np.int64),
     tuple(int(j) for j in lv if len(CHILDREN[j]) > 1),
     np.array([j for j in lv if not CHILDREN[j]], dtype=np.int64))
    for lv in SMPL_LEVELS
)


def _fk(theta, T, O, local=None):
    """Positions (P, 24, 3) and global rotations (P, 24, 3, 3) (same as kinematics.forward_kinematics);
    ``local`` (P, 24, 3, 3) reuses the already computed local rotations of ``theta``."""
    if local is None:
        local = rotvec_to_matrix(theta)
    glob = np.empty_like(local)
    pos = np.empty(theta.shape)
    glob[:, 0] = local[:, 0]
    pos[:, 0] = T
    for level in SMPL_LEVELS[1:]:
        par = SMPL_PARENTS[level]
        gp = glob[:, par]
        glob[:, level] = gp @ local[:, level]
        pos[:, level] = pos[:, par] + (gp @ O[:, level, :, None])[..., 0]
    return pos, glob


@dataclass(frozen=True)
class SolverConfig:
    """IK settings. smpl_model_path: a user's licensed SMPL file (.npz/.pkl) or None (template).

    ik_sigma_m: joint residual scale; temporal_sigma_rad: per-joint θ change std per 0.05 s;
    rest_sigma_rad: std of the prior to the swing (zero-twist) solution; iterations: Gauss-Newton
    steps; max_gap_s: a person unseen longer restarts its temporal prior; num_betas: β size;
    beta_reg: Tikhonov weight of |β|² in the bone-length fit (m² per unit β²). ref_sigma_rad: std
    of the prior to an external pose estimate passed as ``body_pose`` (the LiDAR pose model's), per
    joint where the estimate gives its own (``body_pose_sigma_rad``). ref_ik_sigma_m: the joint
    residual scale used instead of ``ik_sigma_m`` when such an estimate is given: the joints then
    carry their real error (fused 40-60 mm, LiDAR alone 50-100 mm: ``freecap bench accuracy``,
    ``freecap bench lidar``), not a 1 cm fit, so a 5 cm error on a 10 cm bone (collars, spine,
    hands, feet) no longer turns that bone by 30 deg against the estimate. If the angles follow
    joint noise: raise it; if the fitted skeleton drifts from good joints: lower it.
    """

    smpl_model_path: str | None = None
    ik_sigma_m: float = 0.01
    temporal_sigma_rad: float = 0.35
    rest_sigma_rad: float = 1.0
    iterations: int = 4
    max_gap_s: float = 0.5
    num_betas: int = 10
    beta_reg: float = 1e-5
    ref_sigma_rad: float = 0.25
    ref_ik_sigma_m: float = 0.04

    def __post_init__(self):
        for name in ("ik_sigma_m", "temporal_sigma_rad", "rest_sigma_rad", "max_gap_s", "ref_sigma_rad",
                     "ref_ik_sigma_m"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                raise FrameError(f"SolverConfig.{name}: must be a finite number > 0, got {v!r}")
        if self.iterations < 0 or self.num_betas < 1:
            raise FrameError("SolverConfig: iterations must be >= 0 and num_betas >= 1")


@dataclass
class _PersonState:
    t: float = -np.inf
    theta: np.ndarray | None = None
    extras: dict = field(default_factory=dict)


def shape_from_bone_lengths(bone_lengths_m) -> tuple[np.ndarray, np.ndarray]:
    """Height (...,) metres and per-bone scale (..., 23) of the FreeCap template from bone lengths (..., 23) m.

    >>> from freecap_core.skeleton import template_offsets
    >>> ell = np.linalg.norm(template_offsets(1.8)[1:], axis=-1)
    >>> h, s = shape_from_bone_lengths(ell)
    >>> round(float(h), 3), bool(np.allclose(s, 1.0))
    (1.8, True)
    """
    ell = np.asarray(bone_lengths_m, dtype=float)
    if ell.shape[-1] != NUM_BONES:
        raise FrameError(f"bone_lengths_m: expected (..., 23), got {ell.shape}")
    legs = 0.5 * (ell[..., _HEIGHT_CHAIN_LEGS[0]].sum(-1) + ell[..., _HEIGHT_CHAIN_LEGS[1]].sum(-1))
    h = np.clip((legs + ell[..., _HEIGHT_CHAIN_TRUNK].sum(-1)) / _HEIGHT_FRAC, 0.5, 2.6)
    scale = np.clip(ell / (h[..., None] * _TMPL_FRAC), 0.5, 2.0)
    return h, scale


def swing_init(joints_m: np.ndarray, offsets_m: np.ndarray, confidence=None) -> np.ndarray:
    """Analytic θ (P, 24, 3) that points every bone of ``offsets_m`` (P, 24, 3) at ``joints_m`` (P, 24, 3).

    Twists about single-child bones are at rest relative to the parent; leaves get θ = 0.
    """
    X = np.asarray(joints_m, float)
    O = np.asarray(offsets_m, float)
    P = X.shape[0]
    w = np.ones(X.shape[:2]) if confidence is None else np.maximum(np.asarray(confidence, float), 1e-3)
    G = np.broadcast_to(np.eye(3), (P, NUM_JOINTS, 3, 3)).copy()
    for single, child, multi, leaves in _LEVEL_PLAN:  # one batched step per level of the tree
        if len(single):
            par = SMPL_PARENTS[single]
            Gp = np.where((single > 0)[None, :, None, None], G[:, np.maximum(par, 0)], np.eye(3))
            a = (Gp @ O[:, child, :, None])[..., 0]
            G[:, single] = min_rotation(a, X[:, child] - X[:, single]) @ Gp
        if len(leaves):
            G[:, leaves] = G[:, SMPL_PARENTS[leaves]]
        for j in multi:
            ch = list(CHILDREN[j])
            G[:, j] = weighted_kabsch(O[:, ch], X[:, ch] - X[:, j, None], w[:, ch], translate=False)[0]
    local = G.copy()
    local[:, 1:] = np.swapaxes(G[:, SMPL_PARENTS[1:]], -1, -2) @ G[:, 1:]
    return matrix_to_rotvec(local)


def _unflip(theta, ref):
    """Equivalent axis-angles of ``theta`` (..., 3) closest to ``ref`` (..., 3)."""
    ang = np.linalg.norm(theta, axis=-1, keepdims=True)
    alt = theta * (1.0 - 2.0 * np.pi / np.maximum(ang, 1e-12))
    use = (np.linalg.norm(alt - ref, axis=-1) < np.linalg.norm(theta - ref, axis=-1)) & (ang[..., 0] > 1e-6)
    return np.where(use[..., None], alt, theta)


def _clamp_angles(theta):
    ang = np.linalg.norm(theta, axis=-1)
    lim = np.broadcast_to(JOINT_LIMITS_RAD, ang.shape)
    f = np.where(ang > lim, lim / np.maximum(ang, 1e-12), 1.0)
    f[..., 0] = 1.0  # global orientation is unlimited
    return theta * f[..., None]


def solve_ik(joints_m, offsets_m, *, confidence=None, theta_prev=None, temporal_w=None, theta_ref=None,
             theta_ref_sigma_rad=None, config: SolverConfig | None = None):
    """θ (P, 24, 3) and T (P, 3) whose FK with ``offsets_m`` (P, 24, 3) reproduces ``joints_m`` (P, 24, 3).

    confidence (P, 24) weights the joints; theta_prev (P, 24, 3) with temporal_w (P,) (0 = no prior)
    is the temporal prior. theta_ref (P, 24, 3): an external pose estimate (e.g. the LiDAR 3D
    pose model's ``body_pose``) used as the start and as the prior (std ``ref_sigma_rad``) in
    place of the zero-twist swing solution; it supplies the twists joints cannot see. With it the
    joints' residual scale is ``ref_ik_sigma_m``. theta_ref_sigma_rad (P, 24): that estimate's own
    expected error per joint (the prior's std; ``ref_sigma_rad`` when None), clipped to 0.03-1.5 rad.
    Returns (theta, trans, fk_joints).
    """
    cfg = config or SolverConfig()
    X = np.asarray(joints_m, float)
    O = np.asarray(offsets_m, float)
    P = X.shape[0]
    conf = np.ones((P, NUM_JOINTS)) if confidence is None else np.clip(np.asarray(confidence, float), 0.0, 1.0)
    ik_sigma = cfg.ik_sigma_m if theta_ref is None else cfg.ref_ik_sigma_m
    wj = np.maximum(conf, 0.02) / ik_sigma**2  # (P, 24)
    theta0 = swing_init(X, O, conf)
    w_rest = np.full((P, len(FREE_JOINTS)), 1.0 / cfg.rest_sigma_rad**2)
    if theta_ref is not None:
        theta0 = _unflip(np.asarray(theta_ref, float).copy(), theta0)
        sig = (np.full((P, NUM_JOINTS), cfg.ref_sigma_rad) if theta_ref_sigma_rad is None
               else np.clip(np.asarray(theta_ref_sigma_rad, float).reshape(P, NUM_JOINTS), 0.03, 1.5))
        w_rest = 1.0 / sig[:, FREE_JOINTS] ** 2
    theta = theta0.copy()
    T = X[:, 0].copy()
    tw = np.zeros(P) if temporal_w is None or theta_prev is None else np.asarray(temporal_w, float)
    tprev = theta0 if theta_prev is None else np.asarray(theta_prev, float)
    F = len(FREE_JOINTS)
    n = 3 * F + 3
    sw = np.sqrt(wj)
    Jfull = np.zeros((P, NUM_JOINTS, 3, F + 1, 3))  # rows (joint, xyz), columns (free joint or T, xyz)
    ax = np.arange(3)
    Jfull[:, :, ax, F, ax] = sw[..., None]
    mask_sw = _DESC_FREE[None] * sw[:, :, None]  # (P, 24, F)
    # the diagonal the priors add to H: temporal + rest per free joint's 3 entries, 1e-6 everywhere (T included)
    prior_diag = np.concatenate([tw[:, None] + np.repeat(w_rest, 3, axis=1) + 1e-6, np.full((P, 3), 1e-6)], axis=1)
    local = rotvec_to_matrix(theta)  # (P, 24, 3, 3), kept equal to theta's rotations (to rounding)
    for _ in range(cfg.iterations):
        p, G = _fk(theta, T, O, local)
        r = sw[..., None] * (p - X)  # (P, 24, 3)
        d = (p[:, :, None, :] - p[:, None, FREE_JOINTS, :]) * mask_sw[..., None]  # (P, 24, F, 3)
        # -[d]x: rows x, y, z of the moved joint, columns the world-frame δ of the free joint
        Jfull[:, :, 0, :F, 1], Jfull[:, :, 0, :F, 2] = d[..., 2], -d[..., 1]
        Jfull[:, :, 1, :F, 0], Jfull[:, :, 1, :F, 2] = -d[..., 2], d[..., 0]
        Jfull[:, :, 2, :F, 0], Jfull[:, :, 2, :F, 1] = d[..., 1], -d[..., 0]
        J = Jfull.reshape(P, 3 * NUM_JOINTS, n)
        Jt = np.swapaxes(J, 1, 2)
        H = Jt @ J
        g = (Jt @ r.reshape(P, -1, 1))[..., 0]
        # priors on local rotations: d(theta_j)/d(delta_j) ~ G_parent^T, whose normal matrix is I
        Gp = np.where(_FREE_IS_ROOT[None, :, None, None], np.eye(3), G[:, _FREE_PARENTS])
        resid = (tw[:, None, None] * (theta[:, FREE_JOINTS] - tprev[:, FREE_JOINTS])
                 + w_rest[..., None] * (theta[:, FREE_JOINTS] - theta0[:, FREE_JOINTS]))
        g[:, : 3 * F] += (Gp @ resid[..., None]).reshape(P, -1)
        H.reshape(P, n * n)[:, :: n + 1] += prior_diag  # the 3x3 priors' and T's diagonals
        step = -spd_solve(H, g)
        delta = step[:, : 3 * F].reshape(P, F, 3)
        dlocal = (np.swapaxes(Gp, -1, -2) @ delta[..., None])[..., 0]  # G_parent^T delta
        turned = rotvec_to_matrix(dlocal) @ local[:, FREE_JOINTS]  # (P, F, 3, 3) the new local rotations
        theta[:, FREE_JOINTS] = matrix_to_rotvec(turned)
        T = T + step[:, 3 * F:]
        clamped = _clamp_angles(theta)
        local[:, FREE_JOINTS] = turned  # theta's rotations (to rounding), but where a limit clamped the angle
        cut = np.any(clamped != theta, axis=-1)  # (P, 24)
        theta = clamped
        if cut.any():
            local[cut] = rotvec_to_matrix(theta[cut])
        if np.max(np.abs(step)) < 1e-6:
            break
    theta = _unflip(theta, tprev)  # equivalent axis-angles: the same rotations as ``local``
    p = _fk(theta, T, O, local)[0]
    return theta, T, p


class SmplSolver:
    """Stateful IK per person id (temporal prior, flip prevention); see the module docstring.

    ``process(fused) -> PoseResults``; ``shape_model`` is ``"smpl"`` with a user model (β set,
    :meth:`vertices` gives the mesh) and ``"template"`` otherwise (θ, T and bone scales only).
    """

    def __init__(self, config: SolverConfig | None = None):
        self.config = config or SolverConfig()
        self._state: dict[int, _PersonState] = {}
        self.model = None
        if self.config.smpl_model_path is not None:
            from .smpl_model import load_smpl_model

            self.model = load_smpl_model(self.config.smpl_model_path)

    @property
    def shape_model(self) -> str:
        return "template" if self.model is None else "smpl"

    def process(self, fused: FusedPersons, body_pose: np.ndarray | None = None) -> PoseResults:
        """Solve θ, T and shape for every person of one fused frame.

        body_pose: optional (P, 24, 3) local axis-angle per person of ``fused`` (same order), e.g.
        ``LidarPersons.body_pose`` from a LiDAR 3D pose model: the start and prior of the IK,
        which then keeps that model's joint twists (unobservable from joints alone). Defaults to
        ``fused.body_pose`` (the fuser passes the LiDAR frame's through).
        """
        if not isinstance(fused, FusedPersons):
            raise FrameError(f"fused: expected FusedPersons, got {type(fused).__name__}")
        sigma = None
        if body_pose is None:
            body_pose, sigma = fused.body_pose, fused.body_pose_sigma_rad
        if body_pose is not None:
            body_pose = np.asarray(body_pose, dtype=float)
            if body_pose.shape != (len(fused.person_ids), NUM_JOINTS, 3) or not np.all(np.isfinite(body_pose)):
                raise FrameError(f"body_pose: expected finite ({len(fused.person_ids)}, 24, 3), got {body_pose.shape}")
        cfg = self.config
        t = fused.t
        P = len(fused.person_ids)
        for pid in [k for k, s in self._state.items() if t - s.t > 60.0]:
            del self._state[pid]
        if P == 0:
            return PoseResults(t, fused.seq, (), self.shape_model)
        height, scale = shape_from_bone_lengths(fused.bone_lengths)
        betas = None
        if self.model is not None:
            from .smpl_model import fit_betas

            betas = fit_betas(self.model, fused.bone_lengths, num_betas=cfg.num_betas, reg=cfg.beta_reg)
            offsets = self.model.offsets(betas)
        else:
            offsets = template_offsets(height, scale)
        states = [self._state.setdefault(int(i), _PersonState()) for i in fused.person_ids]
        theta_prev = np.zeros((P, NUM_JOINTS, 3))
        tw = np.zeros(P)
        for k, s in enumerate(states):
            dt = t - s.t
            if s.theta is not None and 0 <= dt <= cfg.max_gap_s:
                theta_prev[k] = s.theta
                sig = cfg.temporal_sigma_rad * max(dt, 1e-3) / 0.05
                tw[k] = 1.0 / sig**2
        theta, T, fk = solve_ik(fused.joints, offsets, confidence=fused.confidence,
                                theta_prev=theta_prev if np.any(tw > 0) else None, temporal_w=tw,
                                theta_ref=body_pose, theta_ref_sigma_rad=sigma, config=cfg)
        err = np.median(np.linalg.norm(fk - fused.joints, axis=-1), axis=1)
        for k, s in enumerate(states):
            s.t = t
            s.theta = theta[k].copy()
        persons = PersonResult.many(person_ids=fused.person_ids, joints=fused.joints, theta=theta, trans=T,
                                    height_m=height, bone_scale=scale, betas=betas, sensors=fused.sensors,
                                    fit_err_m=err, confidence=fused.confidence)  # checked once for the frame
        return PoseResults(t, fused.seq, persons, self.shape_model)

    def vertices(self, result: PersonResult) -> np.ndarray:
        """Mesh vertices (V, 3) metres, world frame, of one result; needs a user SMPL model."""
        if self.model is None or result.betas is None:
            from .errors import ModelError

            raise ModelError("vertices need an SMPL model: set SolverConfig.smpl_model_path to your licensed SMPL file")
        v, _ = self.model.forward(result.theta, result.trans, result.betas)
        return v


__all__ = ["SmplSolver", "SolverConfig", "solve_ik", "swing_init", "shape_from_bone_lengths", "JOINT_LIMITS_RAD",
           "FREE_JOINTS", "LEAF_JOINTS", "CHILDREN"]
