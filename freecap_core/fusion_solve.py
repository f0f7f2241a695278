"""The fusion objective and its damped, globally convergent solve (Levenberg-Marquardt).

Per person, the unknown is X (24, 3) metres (world frame). The objective (see
``docs/fusion.md`` for each weight) is half the sum of

- LiDAR:     wL_j |X_j - L_j|^2                               wL (P, 24) information, 1/m^2
- cameras:   w_cj k^2 log(1 + |r_cj|^2 / k^2)                  r normalised pixel residuals (Cauchy, scale k)
- links:     wb_l (|X_a - X_b| - ell_l)^2                       the 23 bones + the sibling links
- temporal:  w_t |X_j - pred_j|^2                              w_t (P,) one weight per person
- prior:     wP_j |X_j - prior_j|^2                            the posed template, for unobserved joints
- hinges:    wF_h (|X_end - X_root| - clip(., dmin_h, dmax_h))^2  hinge h (knees, elbows, ankles, wrists)
                                                               bent within its range (:data:`HINGES`)

:func:`solve_damped` minimises it for every person at once with Levenberg-Marquardt: the
Gauss-Newton system (IRLS weights for the Cauchy terms, ``u u^T`` for the links) plus
``lambda * diag(H)``, each step scaled down so that no joint moves more than ``max_step_m``,
accepted only when the objective decreases (then ``lambda`` shrinks by Nielsen's rule, else it
grows). A person stops when an accepted step lowers the cost by less than ``rel_tol`` of it
or moves no joint by more than ``step_tol_m``; ``max_iterations`` bounds the work (iterations,
never the wall clock), and :class:`SolveStats` says who converged.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .geometry import spd_solve
from .skeleton import NUM_JOINTS, SMPL_PARENTS

#: Rigid links held at a steady length: the 23 bones (child, parent), then the sibling pairs of
#: the two joints with three children (pelvis: hips + spine1; spine3: neck + collars), which
#: make those groups rigid so that the pelvis and neck follow the well-observed hips/shoulders.
LINKS = np.concatenate([
    np.c_[np.arange(1, NUM_JOINTS), SMPL_PARENTS[1:]],
    np.array([[1, 2], [1, 3], [2, 3], [12, 13], [12, 14], [13, 14]]),
]).astype(np.int64)
NUM_LINKS = len(LINKS)
_N = 3 * NUM_JOINTS
_EYE3 = np.eye(3)


def _block_index(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Flat positions (len(rows) * 9,) in a row-major (72, 72) matrix of the 3x3 blocks (rows[k], cols[k]),
    block by block, each row-major: ``H.reshape(-1)[_block_index(r, c)] = blocks.reshape(-1)`` writes blocks
    (K, 3, 3) where ``H.reshape(24, 3, 24, 3)[r[k], :, c[k], :] = blocks[k]`` would."""
    a = np.arange(3)
    return ((3 * rows[:, None, None] + a[None, :, None]) * _N + 3 * cols[:, None, None] + a[None, None, :]).reshape(-1)


_JOINTS = np.arange(NUM_JOINTS)
#: The hinges whose bend is limited, as (root, hinge, end) joints, left then right: knees (hip, knee,
#: ankle), elbows (shoulder, elbow, wrist), ankles (knee, ankle, foot), wrists (elbow, wrist, hand).
#: With the two bone lengths l1, l2 held by the links, a bend theta (0 = straight) gives
#: |X_end - X_root|^2 = l1^2 + l2^2 + 2 l1 l2 cos(theta), so "bent between theta_min and theta_max"
#: is a two-sided soft link: dmin <= |X_end - X_root| <= dmax.
HINGES = np.array([[1, 4, 7], [2, 5, 8], [16, 18, 20], [17, 19, 21],
                   [4, 7, 10], [5, 8, 11], [18, 20, 22], [19, 21, 23]], dtype=np.int64)
#: The hinge kinds in :data:`HINGES` order (each appears left, right).
HINGE_KINDS = ("knee", "knee", "elbow", "elbow", "ankle", "ankle", "wrist", "wrist")
NUM_HINGES = len(HINGES)
#: The pairs of joints the objective holds at a distance, as (a, b): the links, then the hinges as (end, root); a
#: pair's residual is ``|X_a - X_b| - target`` (a link's length, a hinge's distance clipped to its range), and it
#: adds one block w u u^T (u the unit vector from b to a) to the Gauss-Newton matrix at (a, a), (b, b) and, negated,
#: at (a, b) and (b, a). The links and the hinges are computed as one set of pairs.
_PAIRS = np.concatenate([LINKS, HINGES[:, [2, 0]]])
_PAIR_A, _PAIR_B = _PAIRS[:, 0], _PAIRS[:, 1]
NUM_PAIRS = len(_PAIRS)
_IS_HINGE = np.arange(NUM_PAIRS) >= NUM_LINKS
# Pair incidence matrix (NP, 24): +1 at the first joint, -1 at the second; transposed (24, NP) for the gradient, and
# its absolute value for the diagonal blocks (a pair's block adds to both joints')
_PAIR_INCIDENCE = np.zeros((NUM_PAIRS, NUM_JOINTS))
_PAIR_INCIDENCE[np.arange(NUM_PAIRS), _PAIR_A] = 1.0
_PAIR_INCIDENCE[np.arange(NUM_PAIRS), _PAIR_B] = -1.0
_PAIR_INCIDENCE_T = _PAIR_INCIDENCE.T.copy()
_ABS_PAIR_INCIDENCE_T = np.abs(_PAIR_INCIDENCE_T)
#: The flat positions in a (72, 72) matrix of the nonzero blocks of the fusion objective's Gauss-Newton matrix, in
#: the order of :meth:`FusionObjective.system_blocks`' values: the diagonal blocks, the pairs' (a, b) then (b, a)
#: blocks (:func:`_block_index`; all distinct: no link joins a hinge's root and end, no two pairs join the same
#: joints)
_DIAG_AT = _block_index(_JOINTS, _JOINTS)
SYSTEM_AT = np.concatenate([_DIAG_AT, _block_index(_PAIR_A, _PAIR_B), _block_index(_PAIR_B, _PAIR_A)])
SYSTEM_BLOCK_VALUES = len(SYSTEM_AT)
_DIAG_VALUES = slice(0, 9 * NUM_JOINTS)
_PAIR_AB_VALUES = slice(9 * NUM_JOINTS, 9 * (NUM_JOINTS + NUM_PAIRS))
_PAIR_BA_VALUES = slice(9 * (NUM_JOINTS + NUM_PAIRS), SYSTEM_BLOCK_VALUES)
#: where the main diagonal of H (72,) is among the values: each diagonal block's entries (0, 0), (1, 1), (2, 2)
_DIAG_OF_VALUES = (9 * np.arange(NUM_JOINTS)[:, None] + 4 * np.arange(3)[None, :]).reshape(-1)


def hinge_distance(l1, l2, bend_rad) -> np.ndarray:
    """Root-to-end distance (metres, broadcast shape) of a hinge with bone lengths l1, l2 metres bent by
    ``bend_rad`` (0 = straight): ``sqrt(l1^2 + l2^2 + 2 l1 l2 cos(bend))``.

    >>> round(float(hinge_distance(0.4, 0.4, np.pi / 2)), 4)
    0.5657
    """
    l1, l2 = np.asarray(l1, float), np.asarray(l2, float)
    return np.sqrt(np.maximum(l1 * l1 + l2 * l2 + 2.0 * l1 * l2 * np.cos(bend_rad), 0.0))


def hinge_bend(x: np.ndarray) -> np.ndarray:
    """Bend angle (..., 8) radians (0 = straight) of each of the :data:`HINGES` of joints x (..., 24, 3)."""
    a = x[..., HINGES[:, 1], :] - x[..., HINGES[:, 0], :]
    b = x[..., HINGES[:, 2], :] - x[..., HINGES[:, 1], :]
    c = np.sum(a * b, -1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-12)
    return np.arccos(np.clip(c, -1.0, 1.0))


@dataclass(frozen=True)
class CameraObservations:
    """The observed (person, joint, camera) entries of a :class:`CamStack`, M of them, in (person, joint,
    camera) order, with the camera and pixel values each needs gathered once (they do not change while
    the solve iterates): person p (M,) and joint j (M,) indices; R (M, 3, 3), t (M, 3), f2 (M, 2), c2 (M, 2)
    of the observing camera; uv0 (M, 2) px, w (M,), sig0 (M,), floor (M,) px of the observation. ``slot``
    (U,) the distinct ``p * 24 + j`` and ``starts`` (U,) where each one's run of entries begins.
    """

    p: np.ndarray
    j: np.ndarray
    R: np.ndarray
    t: np.ndarray
    f2: np.ndarray
    c2: np.ndarray
    uv0: np.ndarray
    w: np.ndarray
    sig0: np.ndarray
    floor: np.ndarray
    slot: np.ndarray
    starts: np.ndarray

    @cached_property
    def flat(self) -> np.ndarray:
        """(M,) each entry's row ``p * 24 + j`` in the joints as (P * 24, 3)."""
        return self.p * NUM_JOINTS + self.j

    @cached_property
    def R01(self) -> np.ndarray:
        """(M, 2, 3) the first two rows of each entry's R."""
        return np.ascontiguousarray(self.R[:, :2])

    @cached_property
    def R2(self) -> np.ndarray:
        """(M, 1, 3) the third row of each entry's R."""
        return np.ascontiguousarray(self.R[:, None, 2])

    @classmethod
    def of(cls, st: CamStack) -> CameraObservations:
        """Gather the entries where ``st.has`` is true."""
        p, j, c = np.nonzero(np.moveaxis(st.has, 0, -1))  # row-major order: by person, joint, then camera
        slot, starts = _runs(p, j)
        return cls(p, j, st.R[c], st.t[c], st.f2[c], st.c2[c], st.uv0[c, p, j], st.w[c, p, j], st.sig0[c, j],
                   st.floor[c, j], slot, starts)

    def rows(self, idx: np.ndarray, num_persons: int) -> CameraObservations:
        """The entries of the people ``idx`` (of ``num_persons``), renumbered 0..len(idx)-1 in that order."""
        new = np.full(num_persons, -1)
        new[idx] = np.arange(len(idx))
        q = new[self.p]
        keep = np.flatnonzero(q >= 0)
        if np.any(np.diff(idx) < 0):  # (increasing idx, the solve's active people: already in the new order)
            keep = keep[np.argsort(q[keep], kind="stable")]  # by the new person order, then joint and camera
        p, j = q[keep], self.j[keep]
        slot, starts = _runs(p, j)
        return CameraObservations(p, j, self.R[keep], self.t[keep], self.f2[keep], self.c2[keep], self.uv0[keep],
                                  self.w[keep], self.sig0[keep], self.floor[keep], slot, starts)


def _runs(p: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct ``p * 24 + j`` (U,) of entries sorted by them, and where each one's run starts (U,)."""
    flat = p * NUM_JOINTS + j
    starts = np.flatnonzero(np.r_[True, flat[1:] != flat[:-1]]) if len(flat) else np.zeros(0, np.int64)
    return flat[starts], starts


@dataclass(frozen=True)
class CamStack:
    """The cameras of one frame stacked for vectorised terms (C cameras, P people).

    R (C, 3, 3) R_cam_from_world, t (C, 3), f2 (C, 2) focal lengths (fx, fy) px, c2 (C, 2)
    principal point px, uv0 (C, P, 24, 2) px (0 where unobserved), w (C, P, 24), has
    (C, P, 24) observed and used, sig0 (C, 24) the pixel-std factor per joint
    (f * camera_sigma_m * extremity * quality), floor (C, 24) its floor in px. ``observations``: the
    entries where ``has`` is true (:class:`CameraObservations`), gathered on first use; the camera terms
    are computed on those only, so their cost grows with the observations, not with C x P x 24.
    """

    R: np.ndarray
    t: np.ndarray
    f2: np.ndarray
    c2: np.ndarray
    uv0: np.ndarray
    w: np.ndarray
    has: np.ndarray
    sig0: np.ndarray
    floor: np.ndarray

    @cached_property
    def observations(self) -> CameraObservations:
        """The entries where ``has`` is true, gathered once (the camera terms are computed on those only)."""
        return CameraObservations.of(self)

    def rows(self, idx: np.ndarray) -> CamStack:
        """The same cameras for the people ``idx`` only (their observations cut from this stack's, when gathered)."""
        out = CamStack(self.R, self.t, self.f2, self.c2, self.uv0[:, idx], self.w[:, idx], self.has[:, idx],
                       self.sig0, self.floor)
        if "observations" in self.__dict__:
            out.__dict__["observations"] = self.observations.rows(np.asarray(idx), self.has.shape[1])
        return out


def data_terms(x, L, wL, st: CamStack | None, cauchy_k: float, with_cost: bool = False):
    """Block-diagonal Gauss-Newton system of the LiDAR and camera terms, all cameras at once.

    x, L (P, 24, 3) metres, wL (P, 24) per-joint LiDAR information. Returns H (P, 24, 3, 3),
    gradient g (P, 24, 3) (of half the sum of squared residuals) and, with ``with_cost``, the
    cost (P,) (else None). The pixel std is ``max(sig0 / z, floor)``; residuals are
    Cauchy-reweighted (IRLS, scale ``cauchy_k``).
    """
    H = wL[..., None, None] * _EYE3
    dL = x - L
    g = wL[..., None] * dL
    cost = 0.5 * (wL * (dL * dL).sum(-1)).sum(-1) if with_cost else None
    if st is None:
        return H, g, cost
    ob = st.observations
    if len(ob.p) == 0:
        return H, g, cost
    pc = np.einsum("mij,mj->mi", ob.R, x.reshape(-1, 3)[ob.flat]) + ob.t  # (M, 3) camera frame
    z = pc[:, 2]
    ok = z > 0.1
    every = bool(ok.all())  # (nearly always: then the masks below are left out, the same values)
    zs = z if every else np.where(ok, z, 1.0)  # >= 0.1
    ab = pc[:, :2] / zs[:, None]  # (M, 2) normalised image coordinates
    sig = np.maximum(ob.sig0 / zs, ob.floor)  # (M,) px
    r = (ob.f2 * ab + ob.c2 - ob.uv0) * ((1.0 if every else ok) / sig)[:, None]  # (M, 2) normalised residuals
    # rows of d(u, v)/dx / sig: (f / z) (R_row - (x_c / z) R_2) / sig, (M, 2, 3)
    B = (ob.f2 / (zs * sig)[:, None])[..., None] * (ob.R01 - ab[..., None] * ob.R2)
    r2 = (r * r).sum(-1)
    k2 = cauchy_k**2
    s2 = r2 / k2
    w = ob.w / (1.0 + s2)  # Cauchy (IRLS) weights times the observations'
    if not every:
        w = np.where(ok, w, 0.0)
    if with_cost:
        c = ob.w * k2 * np.log1p(s2)
        cost = cost + 0.5 * np.bincount(ob.p, weights=c if every else np.where(ok, c, 0.0), minlength=len(x))
    # each observation's block w B^T B and gradient B^T w r, summed over the cameras of each (person, joint): one
    # product w B^T [B | r] (M, 3, 4) and one sum over each run of entries
    wB = B * w[:, None, None]
    Br = np.concatenate([B, r[..., None]], -1)  # (M, 2, 4)
    Hg = np.add.reduceat((np.swapaxes(wB, -1, -2) @ Br).reshape(-1, 12), ob.starts).reshape(-1, 3, 4)
    H.reshape(-1, 3, 3)[ob.slot] += Hg[..., :3]
    g.reshape(-1, 3)[ob.slot] += Hg[..., 3]
    return H, g, cost


@dataclass(frozen=True)
class FusionObjective:
    """Everything the full objective needs for P people (arrays indexed by person first).

    L (P, 24, 3) LiDAR joints metres (any value where wL is 0); wL (P, 24) 1/m^2; stack the
    cameras or None; cauchy_k; w_t (P,) temporal weight 1/m^2 towards pred (P, 24, 3); ell
    (P, NL) link lengths metres with weights wb (P, NL) 1/m^2 (0: link free); prior (P, 24, 3)
    metres with weights wP (P, 24) 1/m^2; dmin, dmax (P, 8) metres the range of the root-to-end
    distance of each of the :data:`HINGES` with weights wF (P, 8) 1/m^2 (0: no limit; None: none).
    """

    L: np.ndarray
    wL: np.ndarray
    stack: CamStack | None
    cauchy_k: float
    w_t: np.ndarray
    pred: np.ndarray
    ell: np.ndarray
    wb: np.ndarray
    prior: np.ndarray
    wP: np.ndarray
    dmin: np.ndarray | None = None
    dmax: np.ndarray | None = None
    wF: np.ndarray | None = None

    def rows(self, idx: np.ndarray) -> FusionObjective:
        """The objective of the people ``idx`` only."""
        return FusionObjective(self.L[idx], self.wL[idx], None if self.stack is None else self.stack.rows(idx),
                               self.cauchy_k, self.w_t[idx], self.pred[idx], self.ell[idx], self.wb[idx],
                               self.prior[idx], self.wP[idx], *(None if a is None else a[idx] for a in (self.dmin, self.dmax, self.wF)))

    @cached_property
    def _pairs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The pairs' fixed parts (:data:`_PAIRS`): weights (P, NP) 1/m^2 (the links' ``wb``, the hinges' ``wF``, 0
        without hinges), the links' lengths (P, NL) m, and the hinges' range dmin, dmax (P, 8) m."""
        P = len(self.wb)
        if self.wF is None:
            wF, dmin, dmax = np.zeros((P, NUM_HINGES)), np.zeros((P, NUM_HINGES)), np.zeros((P, NUM_HINGES))
        else:
            wF, dmin, dmax = self.wF, self.dmin, self.dmax
        return np.concatenate([self.wb, wF], axis=1), self.ell, dmin, dmax

    @cached_property
    def _diagonal_weight(self) -> np.ndarray:
        """(P, 24) 1/m^2: the isotropic diagonal weight of each joint (temporal + prior), fixed for the objective."""
        return self.w_t[:, None] + self.wP

    def system_blocks(self, x: np.ndarray):
        """Cost (P,), the Gauss-Newton matrix's nonzero 3x3 blocks (P, SYSTEM_BLOCK_VALUES) and gradient g (P, 72)
        at x (P, 24, 3). The blocks are the values of H (P, 72, 72) at the flat positions :data:`SYSTEM_AT` (every
        other entry is 0): the 24 diagonal blocks, the pairs' (:data:`_PAIRS`: links, then hinges) (a, b) and (b, a)
        blocks (0 where a hinge is inside its range); :func:`dense_system` writes them out."""
        P = len(x)
        Hd, g, cost = data_terms(x, self.L, self.wL, self.stack, self.cauchy_k, with_cost=True)
        dt, dp = x - self.pred, x - self.prior
        g += self.w_t[:, None, None] * dt  # g is data_terms' own array
        g += self.wP[..., None] * dp
        # links and hinges as one set of pairs: d = X_a - X_b, n = |d|, residual n - target
        w, ell, dmin, dmax = self._pairs
        d = x[:, _PAIR_A] - x[:, _PAIR_B]  # (P, NP, 3)
        n = np.sqrt((d * d).sum(-1))  # as np.linalg.norm(d, axis=-1) computes it
        n9 = np.maximum(n, 1e-9)
        u = d / n9[..., None]
        nF = n[:, NUM_LINKS:]
        rb = n - np.concatenate([ell, np.clip(nF, dmin, dmax)], axis=1)  # (P, NP): a hinge's 0 inside its range
        w = np.where(_IS_HINGE & (rb == 0.0), 0.0, w)  # a hinge weighs only outside its range
        cost = cost + 0.5 * (self.w_t * (dt * dt).sum(axis=(1, 2)) + (self.wP * (dp * dp).sum(-1)).sum(-1)
                             + (w * rb * rb).sum(-1))
        # Gauss-Newton block w u u^T, plus the exact curvature w (rb / n) (I - u u^T) of a stretched link
        # (positive; a compressed link's is negative and left out, so H stays positive definite; a hinge has none):
        # (w - c) u u^T + c I, built in place
        c = w * np.maximum(rb, 0.0) / n9
        c[:, NUM_LINKS:] = 0.0
        W = u[..., :, None] * u[..., None, :]  # (P, NP, 3, 3)
        W *= (w - c)[..., None, None]
        W9 = W.reshape(P, NUM_PAIRS, 9)
        W9[..., ::4] += c[..., None]
        diag = Hd.reshape(P, NUM_JOINTS, 9)
        diag += _ABS_PAIR_INCIDENCE_T @ W9  # Hd is data_terms' own array
        diag[..., ::4] += self._diagonal_weight[..., None]  # the 3x3 blocks' diagonals
        g += _PAIR_INCIDENCE_T @ ((w * rb)[..., None] * u)
        blocks = np.empty((P, SYSTEM_BLOCK_VALUES))
        blocks[:, _DIAG_VALUES] = diag.reshape(P, NUM_JOINTS * 9)
        blocks[:, _PAIR_AB_VALUES] = -W9.reshape(P, NUM_PAIRS * 9)  # symmetric blocks
        blocks[:, _PAIR_BA_VALUES] = blocks[:, _PAIR_AB_VALUES]
        return cost, blocks, g.reshape(P, _N)

    def system(self, x: np.ndarray):
        """Cost (P,), Gauss-Newton matrix H (P, 72, 72) and gradient g (P, 72) at x (P, 24, 3)."""
        cost, blocks, g = self.system_blocks(x)
        return cost, dense_system(blocks), g


def dense_system(blocks: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """The Gauss-Newton matrices H (P, 72, 72) of :meth:`FusionObjective.system_blocks`' blocks (P,
    SYSTEM_BLOCK_VALUES); ``out`` (at least P, 72 * 72): a buffer whose entries off the blocks are 0, written."""
    P = len(blocks)
    H = np.zeros((P, _N * _N)) if out is None else out[:P]
    H[:, SYSTEM_AT] = blocks
    return H.reshape(P, _N, _N)


@dataclass(frozen=True)
class SolveStats:
    """What :func:`solve_damped` did per person: iterations (P,) int, converged (P,) bool, cost (P,) final;
    blocks (P, SYSTEM_BLOCK_VALUES) the undamped Gauss-Newton matrix's nonzero 3x3 blocks at the solution (1/m^2;
    None where not kept), so that a caller that needs the matrix there (the fuser's frame evidence) does not build
    the system again; :attr:`matrix` writes them out as (P, 72, 72) only when asked (41 KB a person)."""

    iterations: np.ndarray
    converged: np.ndarray
    cost: np.ndarray
    blocks: np.ndarray | None = None

    @property
    def matrix(self) -> np.ndarray | None:
        """The undamped Gauss-Newton matrices (P, 72, 72) at the solution, 1/m^2 (None where not kept)."""
        return None if self.blocks is None else dense_system(self.blocks)


def solve_damped(x0: np.ndarray, objective: FusionObjective, *, max_iterations: int = 30, max_step_m: float = 0.25,
                 rel_tol: float = 1e-4, abs_tol: float = 0.0, step_tol_m: float = 2e-5,
                 lambda0: float = 1e-4) -> tuple[np.ndarray, SolveStats]:
    """Levenberg-Marquardt on ``objective`` from x0 (P, 24, 3) metres; see the module docstring.

    Returns the solution (P, 24, 3) metres (never with a higher cost than x0) and its
    :class:`SolveStats`. A person whose system is singular along some direction is still
    solved: the damping keeps every step finite, and rejected steps leave it where it was.
    """
    x = np.array(x0, dtype=float)
    P = len(x)
    lam = np.full(P, float(lambda0))
    nu = np.full(P, 2.0)
    iters = np.zeros(P, np.int64)
    conv = np.zeros(P, bool)
    if P == 0:
        return x, SolveStats(iters, conv, np.zeros(0), np.zeros((0, SYSTEM_BLOCK_VALUES)))
    # the matrices are kept as their nonzero blocks (P, SYSTEM_BLOCK_VALUES), a sixth of the dense (72, 72): each
    # iteration writes the active people's damped ones into one buffer whose other entries stay 0
    E, Hb, g = objective.system_blocks(x)
    buf = np.zeros((P, _N * _N))
    active = np.arange(P)
    # the objective of the people ``rows`` (a superset of the active ones), cut again only when the active people
    # are half of them or fewer: a trial's system is evaluated for all of its rows (those that stopped at the x
    # they stopped at, their values unused), which costs less than cutting the objective each time someone stops
    # (its camera observations are gathered again) at the 10 people of a frame; every person's values are computed
    # row by row, so the active people's are the same whichever rows are evaluated beside them
    sub, rows = objective, np.arange(P)
    for _ in range(max_iterations):
        if len(active) == 0:
            break
        if 2 * len(active) <= len(rows):
            sub, rows = sub.rows(np.searchsorted(rows, active)), active
        every = len(active) == P
        whole = len(active) == len(rows)  # the trial's rows are the active people
        Hba, ga, Ea, xa, la = (Hb, g, E, x, lam) if every else (Hb[active], g[active], E[active], x[active], lam[active])
        dg = np.maximum(Hba[:, _DIAG_OF_VALUES], 1e-9)  # (A, 72) the diagonal of H
        A = dense_system(Hba, buf)
        A.reshape(len(active), _N * _N)[:, :: _N + 1] += la[:, None] * dg  # the main diagonal, a strided view
        step = spd_solve(A, ga)  # x_new = x - step, (H + lam D) step = g
        s3 = step.reshape(-1, NUM_JOINTS, 3)
        jn = np.sqrt((s3 * s3).sum(-1)).max(-1)  # largest joint move (A,) (np.linalg.norm's sum, without its call)
        s = np.minimum(1.0, max_step_m / np.maximum(jn, 1e-12))
        # predicted decrease of the quadratic model for the step scaled by s, with step^T H step
        # = step^T g - lam step^T D step from the damped system
        sg = (step * ga).sum(-1)
        sds = la * (dg * step * step).sum(-1)
        pred_dec = s * sg - 0.5 * s * s * (sg - sds)
        jn = np.minimum(jn, max_step_m)
        xt = xa - s3 * s[:, None, None]
        if whole:
            Et, Hbt, gt = sub.system_blocks(xt)
        else:
            at = np.searchsorted(rows, active)  # the active people among the trial's rows
            xr = x[rows]
            xr[at] = xt
            Et, Hbt, gt = (a[at] for a in sub.system_blocks(xr))
        dec = Ea - Et
        acc = np.isfinite(Et) & (dec > 0)
        rho = dec / np.maximum(pred_dec, 1e-300)
        ia, ir = active[acc], active[~acc]
        la_acc, la_rej = la[acc], la[~acc]
        if every and len(ia) == P:  # every step taken: the trial's system is the new one
            x, E, Hb, g = xt, Et, Hbt, gt
        else:
            x[ia], E[ia], Hb[ia], g[ia] = xt[acc], Et[acc], Hbt[acc], gt[acc]
        lam[ia] = la_acc * np.maximum(1.0 / 3.0, 1.0 - (2.0 * np.minimum(np.maximum(rho[acc], 0.0), 1.0) - 1.0) ** 3)
        nu[ia] = 2.0
        lam[ir] = la_rej * nu[ir]
        nu[ir] = nu[ir] * 2.0
        iters[active] += 1
        small = jn < step_tol_m
        done = (acc & ((dec <= np.maximum(rel_tol * Ea, abs_tol)) | small)) | (~acc & small)
        conv[active[done]] = True
        active = active[~done]
    return x, SolveStats(iters, conv, E, Hb)


__all__ = ["FusionObjective", "CamStack", "dense_system", "SYSTEM_AT", "SYSTEM_BLOCK_VALUES", "CameraObservations", "SolveStats", "solve_damped", "data_terms", "LINKS", "NUM_LINKS", "HINGES",
           "HINGE_KINDS", "NUM_HINGES", "hinge_distance", "hinge_bend"]
