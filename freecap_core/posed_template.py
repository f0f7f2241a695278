"""The template skeleton posed by a person's observed joints: a prior for the joints no sensor saw.

A LiDAR pose model may give only some joints (COCO-17 has no spine, collars, feet or hands;
any joint may drop out in a frame). The fuser needs a position to pull such a joint towards
that is consistent with what *was* observed, so that it neither drifts nor runs away. This
module builds it, per person, from three things: the observed joints ``X`` (P, 24, 3) metres
(world frame) with a mask, the person's bone lengths (P, 23) metres, and the rest directions
of the FreeCap template (:func:`freecap_core.skeleton.template_offsets`).

The shape that is posed is the person's previous skeleton when there is one (so a joint that
drops out keeps the posture it had), else the neutral standing shape built from the bone lengths
(the template with its arms hanging down, :data:`NEUTRAL_BONE_DIRECTIONS`: a limb never seen is
nearer that than the T-pose).

1. **Torso**: the shape's torso (pelvis, hips, spine1-3, neck, collars, head, shoulders) is
   fitted rigidly (weighted Kabsch) to the observed torso joints; its unobserved joints take
   the fitted positions. It needs three observed torso joints that are not on one line (e.g.
   the two hips and the neck).
2. **Limbs**, root to leaves: an unobserved limb joint is placed at its parent plus the posed
   shape's bone, swung by the smallest rotation that takes the shape's chain from the parent
   to the next observed joint down the limb onto the observed one (a knee between an observed
   hip and ankle). With no observed joint below it, the template's bone follows the parent's
   placed bone (a foot continues the shin, a hand the forearm); the previous skeleton's bone
   is kept as posed. Given the observed joints' stds and the limbs' measured direction spreads,
   both turns are weighed (:func:`blend_fraction`): a bone follows its parent, or swings onto an
   observed joint below, only as far as that direction is better than the shape's own.

Degenerate cases: fewer than three usable torso joints (or all on one line), or a fit that
leaves the observed torso joints more than ``max_torso_rms_m`` (RMS) away -> the person
gets no prior (``valid`` False) and the fuser falls back to the previous frame; an observed
joint is returned unchanged. Orientation inside the torso plane comes from the observed
joints only; a bent spine is not modelled (the prior's std absorbs it).
"""

from __future__ import annotations

import numpy as np

from .geometry import min_rotation, weighted_kabsch
from .skeleton import NUM_JOINTS, SMPL_LEVELS, SMPL_PARENTS, TEMPLATE_BONE_DIRECTIONS

#: Joints fitted rigidly as one torso block (pelvis, hips, spine1-3, neck, collars, head, shoulders).
TORSO_JOINTS = np.array([0, 1, 2, 3, 6, 9, 12, 13, 14, 15, 16, 17], dtype=np.int64)
_IS_TORSO = np.zeros(NUM_JOINTS, bool)
_IS_TORSO[TORSO_JOINTS] = True
#: Unit rest direction of each bone (23, 3) of the neutral standing shape: the template's, with each arm
#: (upper arm, forearm, hand) turned as one so that the upper arm hangs straight down (-y) instead of the
#: T-pose's horizontal arms (the bends between the arm's bones kept).
NEUTRAL_BONE_DIRECTIONS = TEMPLATE_BONE_DIRECTIONS.copy()
for _arm in ((18, 20, 22), (19, 21, 23)):
    _down = min_rotation(TEMPLATE_BONE_DIRECTIONS[_arm[0] - 1], np.array([0.0, -1.0, 0.0]))
    NEUTRAL_BONE_DIRECTIONS[np.array(_arm) - 1] = TEMPLATE_BONE_DIRECTIONS[np.array(_arm) - 1] @ _down.T


#: How far (RMS angle, degrees) a limb bone's true direction is from (neutral) the neutral shape's, posed
#: with the torso, and from (continued) its parent's bone continued by the template's bend, for the bones a
#: template-shaped prior places (knee: the thigh; ankle: the shin; foot; elbow: the upper arm; wrist: the
#: forearm; hand; a thigh or upper arm has no continued parent, NaN). The synthetic motions', measured on
#: the true skeletons of the wide distribution's train split (seeds 0-3, 10 s, every third frame:
#: :func:`fit_limb_direction_spread`): the shin is nearer the neutral shape's (straight down) than the
#: thigh continued; the foot and hand follow their parents.
STAND_IN_LIMB_DIRECTION_SPREAD_DEG = ((4, 32.7, np.nan), (5, 32.7, np.nan), (7, 22.1, 36.2), (8, 22.1, 36.2),
                                      (10, 23.9, 7.2), (11, 23.9, 7.2), (18, 49.2, np.nan), (19, 49.2, np.nan),
                                      (20, 67.7, 39.8), (21, 67.7, 39.8), (22, 65.7, 2.9), (23, 65.7, 2.9))


def fit_limb_direction_spread(joints: np.ndarray) -> tuple[tuple[int, float, float], ...]:
    """The limb direction spreads (:data:`STAND_IN_LIMB_DIRECTION_SPREAD_DEG`'s form) of true skeletons
    ``joints`` (N, 24, 3) metres (any frame; rows with NaN skipped): per limb joint j, the RMS angle
    (degrees) between its true bone (parent -> j) and (neutral) the neutral shape's, posed by a rigid fit
    to the true torso joints, and (continued) its parent's true bone continued by the template's bend
    (NaN where the parent is a torso joint); left and right pooled (RMS of the two)."""
    X = np.asarray(joints, float).reshape(-1, NUM_JOINTS, 3)
    X = X[np.all(np.isfinite(X), axis=(1, 2))]
    src = rest_joints(np.linalg.norm(X[:, 1:] - X[:, SMPL_PARENTS[1:]], axis=-1), neutral=True)
    R, t, _ = weighted_kabsch(src[:, TORSO_JOINTS], X[:, TORSO_JOINTS], np.ones((len(X), len(TORSO_JOINTS))))
    fitted = np.einsum("pij,pkj->pki", R, src) + t[:, None]

    def angle_deg(a, b):
        a = a / np.linalg.norm(a, axis=-1, keepdims=True)
        b = b / np.linalg.norm(b, axis=-1, keepdims=True)
        return np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1.0, 1.0)))

    out = []
    for left, right in ((4, 5), (7, 8), (10, 11), (18, 19), (20, 21), (22, 23)):
        neutral, cont = [], []
        for j in (left, right):
            p = SMPL_PARENTS[j]
            true, shape = X[:, j] - X[:, p], fitted[:, j] - fitted[:, p]
            neutral.append(np.mean(angle_deg(true, shape) ** 2))
            if not _IS_TORSO[p]:
                gp = SMPL_PARENTS[p]
                swing = min_rotation(fitted[:, p] - fitted[:, gp], X[:, p] - X[:, gp])
                cont.append(np.mean(angle_deg(true, np.einsum("pij,pj->pi", swing, shape)) ** 2))
        n = round(float(np.sqrt(np.mean(neutral))), 1)
        c = round(float(np.sqrt(np.mean(cont))), 1) if cont else float("nan")
        out += [(left, n, c), (right, n, c)]
    return tuple(out)


def _toward(a, b, frac) -> np.ndarray:
    """The unit directions (P, 3) turned from a towards b (P, 3, any lengths > 0) by the fraction frac (P,)
    of the angle between them, in their common plane (slerp): the smallest rotation from a onto it is the
    one onto b with its angle scaled by frac. Nearly opposite a and b (no common plane) give b for frac
    above 0.5, else a."""
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)
    c = np.clip(np.sum(a * b, -1), -1.0, 1.0)
    th = np.arccos(c)
    s = np.sin(th)
    f = np.asarray(frac, float)
    ok = s > 1e-6
    wa = np.where(ok, np.sin((1.0 - f) * th) / np.where(ok, s, 1.0), 1.0 - f)
    wb = np.where(ok, np.sin(f * th) / np.where(ok, s, 1.0), f)
    out = wa[:, None] * a + wb[:, None] * b
    flat = ~ok & (c < 0)
    out = np.where(flat[:, None], np.where((f > 0.5)[:, None], b, a), out)
    return out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)


def blend_fraction(spread_deg, parent_direction_sigma_rad) -> np.ndarray:
    """The fraction (P,) of the parent bone's swing a placed limb bone follows: the two direction guesses
    (the neutral shape's, spread ``s_n``; the parent continued, spread ``s_c`` widened by the parent bone's
    own direction error ``parent_direction_sigma_rad`` (P,) rad) weighted by their inverse variances,
    ``s_n^2 / (s_n^2 + s_c^2 + sd^2)``."""
    s_n, s_c = np.deg2rad(spread_deg[0]), np.deg2rad(spread_deg[1])
    sd = np.asarray(parent_direction_sigma_rad, float)
    return s_n**2 / (s_n**2 + s_c**2 + sd**2)


def rest_joints(bone_lengths: np.ndarray, neutral: bool = False) -> np.ndarray:
    """Rest-pose joints (P, 24, 3) metres (pelvis at the origin, template frame: +y up, facing +z)
    of bone lengths (P, 23) metres along the template's rest directions (the T-pose), or with
    ``neutral`` along :data:`NEUTRAL_BONE_DIRECTIONS` (arms hanging down)."""
    b = np.asarray(bone_lengths, float)
    off = b[..., :, None] * (NEUTRAL_BONE_DIRECTIONS if neutral else TEMPLATE_BONE_DIRECTIONS)  # (P, 23, 3)
    out = np.zeros(b.shape[:-1] + (NUM_JOINTS, 3))
    for level in SMPL_LEVELS[1:]:
        out[..., level, :] = out[..., SMPL_PARENTS[level], :] + off[..., level - 1, :]
    return out


def _chain_descendants() -> dict[int, tuple[int, ...]]:
    """Per limb joint, the joints below it on its single-child chain (knee -> ankle, foot)."""
    children = {j: [k for k in range(NUM_JOINTS) if SMPL_PARENTS[k] == j] for j in range(NUM_JOINTS)}
    out = {}
    for j in range(NUM_JOINTS):
        chain, k = [], j
        while len(children[k]) == 1:
            k = children[k][0]
            chain.append(k)
        out[j] = tuple(chain)
    return out


_CHAIN_DESC = _chain_descendants()


def posed_template(joints: np.ndarray, observed: np.ndarray, bone_lengths: np.ndarray,
                   weights: np.ndarray | None = None, previous: np.ndarray | None = None,
                   max_torso_rms_m: float | np.ndarray = 0.15, sigma: np.ndarray | None = None,
                   direction_spread_deg=None, previous_spread_rad: np.ndarray | None = None,
                   sigma_placed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The template (or the previous frame) posed by the observed joints; see the module docstring.

    joints (P, 24, 3) metres world (values where ``observed`` is False are ignored, NaN
    allowed); observed (P, 24) bool; bone_lengths (P, 23) metres; weights (P, 24) optional
    fit weights of the observed joints (e.g. confidences); previous (P, 24, 3) optional, the
    person's previous skeleton (metres world, NaN rows where there is none): it replaces the
    template as the shape that is posed, so a joint keeps the posture it had; max_torso_rms_m:
    a torso fit whose weighted RMS residual on the observed torso joints is larger is rejected
    (metres; a scalar or one per person (P,), e.g. scaled with the observed joints' own noise:
    a fit to occluded readings 16 cm off per axis leaves more than 15 cm and is still the best
    placement there is); sigma (P, 24) optional per-axis stds (metres) of the observed joints and
    direction_spread_deg optional ((joint, neutral, continued), ...) degrees (e.g.
    :data:`STAND_IN_LIMB_DIRECTION_SPREAD_DEG`): with both, a template-shaped limb joint with no observed
    joint below it takes the direction between the neutral shape's (posed with the torso) and its
    parent's bone continued, weighted by their spreads (the continued one's widened by the parent
    bone's own direction error from sigma; :func:`blend_fraction`), and a limb joint swung onto an observed
    joint further down swings by the fraction that weighs the shape's direction (its neutral spread, or
    for the previous skeleton ``previous_spread_rad`` (P, 24) rad, how far its posture may have turned
    since) against the observed joint's direction error; without them it continues the parent's bone
    and swings fully. sigma_placed (P, 24) optional: ``posed_template_sigma(sigma, observed)`` when the caller
    has it already (it poses several shapes on the same joints): the same values, computed once. Returns (prior
    (P, 24, 3) metres: the observed joints themselves, every other joint placed; valid (P,)
    bool: False where the torso could not be fitted, and then prior holds the observed joints
    and NaN elsewhere).

    >>> from freecap_core.skeleton import bone_lengths as bl, template_joints
    >>> X = template_joints(1.7)[None] + [1.0, 2.0, 0.0]
    >>> obs = np.ones((1, 24), bool); obs[0, [3, 6, 9, 15, 22, 23]] = False
    >>> prior, ok = posed_template(X, obs, bl(X))
    >>> bool(ok[0]), float(np.abs(prior - X).max()) < 2e-3    # the hands continue the forearms (to 1.4 mm)
    (True, True)
    """
    X = np.asarray(joints, float)
    obs = np.asarray(observed, bool) & np.all(np.isfinite(X), axis=-1)
    spread = {int(j): (a, b) for j, a, b in (direction_spread_deg or ())}
    sig_all = None
    if sigma is not None and spread:
        sig_all = posed_template_sigma(sigma, obs) if sigma_placed is None else np.asarray(sigma_placed, float)
    w = obs.astype(float) if weights is None else np.where(obs, np.asarray(weights, float), 0.0)
    src = rest_joints(bone_lengths, neutral=True)  # the shape that is posed: the neutral template, or the previous skeleton
    from_prev = np.zeros(len(X), bool)
    if previous is not None:
        prev = np.asarray(previous, float)
        from_prev = np.all(np.isfinite(prev), axis=(1, 2))
        src = np.where(from_prev[:, None, None], prev, src)
    R, t, S = weighted_kabsch(src[:, TORSO_JOINTS], np.where(obs[:, TORSO_JOINTS, None], X[:, TORSO_JOINTS], 0.0),
                              w[:, TORSO_JOINTS])
    # three or more weighted points not on one line (a line leaves one non-zero singular value)
    ok = ((w[:, TORSO_JOINTS] > 0).sum(-1) >= 3) & (S[:, 1] > 1e-4 * np.maximum(S[:, 0], 1e-12)) & (S[:, 1] > 1e-6)
    out = np.where(obs[..., None], X, np.nan)
    fitted = np.einsum("pij,pkj->pki", R, src) + t[:, None]  # (P, 24, 3) the whole shape, rigidly posed
    # a fit that does not explain the observed torso (wrong rotation from few, noisy joints) is no prior
    wt = w[:, TORSO_JOINTS]
    res2 = np.sum(np.where(obs[:, TORSO_JOINTS], np.sum((fitted[:, TORSO_JOINTS] - np.nan_to_num(X[:, TORSO_JOINTS])) ** 2,
                                                         -1), 0.0) * wt, -1) / np.maximum(wt.sum(-1), 1e-12)
    ok = ok & (res2 <= np.asarray(max_torso_rms_m, float) ** 2)
    fill = ~obs & _IS_TORSO[None] & ok[:, None]
    out[fill] = fitted[fill]
    placed = obs | fill
    for level in SMPL_LEVELS[1:]:
        for j in level:
            if _IS_TORSO[j]:
                continue
            p = SMPL_PARENTS[j]
            need = ~placed[:, j] & placed[:, p] & ok
            if not np.any(need):
                continue
            r = np.flatnonzero(need)  # the rows placed here: every step below is row by row
            off = fitted[r, j] - fitted[r, p]  # the posed shape's bone
            Rs = np.broadcast_to(np.eye(3), (len(r), 3, 3))
            # an observed joint further down the chain: swing the shape's chain onto it
            d_idx = np.full(len(r), -1)
            for d in reversed(_CHAIN_DESC[j]):
                d_idx = np.where(obs[r, d], d, d_idx)
            has_d = d_idx >= 0
            good = np.zeros(len(r), bool)
            if np.any(has_d):
                di = np.maximum(d_idx, 0)
                v = fitted[r, di] - fitted[r, p]
                tgt = X[r, di] - out[r, p]
                nv, nt = np.linalg.norm(v, axis=-1, keepdims=True), np.linalg.norm(tgt, axis=-1, keepdims=True)
                good = has_d & (nv[:, 0] > 1e-6) & np.isfinite(nt[:, 0]) & (np.nan_to_num(nt[:, 0]) > 1e-6)
                tgt = np.where(good[:, None], tgt, v)
                nt = np.where(good[:, None], nt, nv)
                if sig_all is not None and j in spread:
                    # the shape's own direction against the observed joint's, weighted by their spreads: an
                    # occluded reading below (16 cm) does not swing a well-placed knee 0.4 m off
                    sd = np.sqrt(np.nan_to_num(sig_all[r, di], nan=1.0) ** 2
                                 + np.nan_to_num(sig_all[r, p], nan=1.0) ** 2) / np.maximum(nt[:, 0], 1e-9)
                    s_shape = np.full(len(r), np.deg2rad(spread[j][0]))
                    if previous_spread_rad is not None:
                        ps = np.asarray(previous_spread_rad, float)[r, j]
                        s_shape = np.where(from_prev[r] & np.isfinite(ps), ps, s_shape)
                    tgt = _toward(v, tgt, s_shape**2 / (s_shape**2 + sd**2))
                    nt = np.ones_like(nt)
                Rd = min_rotation(v / np.maximum(nv, 1e-9), tgt / np.maximum(nt, 1e-9))
                Rs = np.where(good[:, None, None], Rd, Rs)
            gp = SMPL_PARENTS[p]
            if not _IS_TORSO[p]:  # no such joint, template shape: follow the parent's (long) bone
                cur = out[r, p] - out[r, gp]
                base = fitted[r, p] - fitted[r, gp]
                n_c, n_b = np.linalg.norm(cur, axis=-1, keepdims=True), np.linalg.norm(base, axis=-1, keepdims=True)
                swing = ~good & ~from_prev[r] & placed[r, gp] & (n_c[:, 0] > 1e-6) & (n_b[:, 0] > 1e-6)
                if np.any(swing):
                    if sig_all is not None and j in spread and np.isfinite(spread[j][1]):
                        # the parent bone's own direction error (rad) from its two ends' stds
                        sd = np.sqrt(np.nan_to_num(sig_all[r, p], nan=1.0) ** 2
                                     + np.nan_to_num(sig_all[r, gp], nan=1.0) ** 2)
                        cur = _toward(base, cur, blend_fraction(spread[j], sd / np.maximum(n_c[:, 0], 1e-9)))
                        n_c = np.ones_like(n_c)
                    Rp = min_rotation(base / np.maximum(n_b, 1e-9), cur / np.maximum(n_c, 1e-9))
                    Rs = np.where(swing[:, None, None], Rp, Rs)
            out[r, j] = out[r, p] + np.einsum("pij,pj->pi", Rs, off)
            placed[r, j] = True
    return out, ok & np.all(placed, axis=-1)


def posed_template_sigma(sigma_observed: np.ndarray, observed: np.ndarray) -> np.ndarray:
    """How far (per-axis std, metres) the posed template's joints inherit the error of the observed
    joints they were placed from: (P, 24) from the observed joints' stds ``sigma_observed`` (P, 24)
    metres (any value where ``observed`` (P, 24) bool is False).

    The placement of :func:`posed_template` moves a joint with what it was placed from: an observed
    joint is itself; the torso's unobserved joints move with the rigid fit, whose error is about a
    typical observed torso joint's (the harmonic RMS of their stds: the fit's rotation error at the
    lever arm of one joint is that joint's error); a limb joint moves with its parent and, when
    swung onto an observed joint further down the chain, with that one too (the larger of the two).
    A prior placed from an occluded joint (16 cm) is no better than that joint, so its weight must
    say so: a foot placed below an occluded ankle, weighted as if exact, counts the ankle's reading
    twice (it did, 0.6 m off: docs/fusion.md).

    >>> obs = np.zeros((1, 24), bool); obs[0, [1, 2, 4, 5, 7, 8, 16, 17]] = True
    >>> sig = np.where(obs, 0.05, np.nan); sig[0, 7] = 0.16             # an occluded left ankle
    >>> s = posed_template_sigma(sig, obs)[0]
    >>> float(s[10]), float(s[11]), float(s[4])                          # left foot, right foot, left knee
    (0.16, 0.05, 0.05)
    """
    obs = np.asarray(observed, bool)
    sig = np.where(obs, np.asarray(sigma_observed, float), np.nan)
    info = np.where(obs[:, TORSO_JOINTS], 1.0 / np.maximum(np.nan_to_num(sig[:, TORSO_JOINTS], nan=1.0), 1e-9) ** 2, 0.0)
    n = obs[:, TORSO_JOINTS].sum(-1)
    torso = np.sqrt(np.maximum(n, 1) / np.maximum(info.sum(-1), 1e-12))  # (P,)
    out = np.where(obs, sig, np.where(_IS_TORSO[None], torso[:, None], np.nan))
    for level in SMPL_LEVELS[1:]:
        for j in level:
            if _IS_TORSO[j]:
                continue
            s_j = out[:, SMPL_PARENTS[j]]
            d_idx = np.full(len(obs), -1)
            for d in reversed(_CHAIN_DESC[j]):
                d_idx = np.where(obs[:, d], d, d_idx)
            below = np.where(d_idx >= 0, sig[np.arange(len(obs)), np.maximum(d_idx, 0)], 0.0)
            out[:, j] = np.where(obs[:, j], out[:, j], np.fmax(s_j, below))
    return out


__all__ = ["posed_template", "posed_template_sigma", "rest_joints", "TORSO_JOINTS", "NEUTRAL_BONE_DIRECTIONS",
           "STAND_IN_LIMB_DIRECTION_SPREAD_DEG", "blend_fraction", "fit_limb_direction_spread"]
