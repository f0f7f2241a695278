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
# Link incidence matrix (NL, 24): +1 at the first joint, -1 at the second.
_INCIDENCE = np.zeros((NUM_LINKS, NUM_JOINTS))
_INCIDENCE[np.arange(NUM_LINKS), LINKS[:, 0]] = 1.0
_INCIDENCE[np.arange(NUM_LINKS), LINKS[:, 1]] = -1.0
_ABS_INCIDENCE_T = np.abs(_INCIDENCE).T  # (24, NL): a link's block adds to both joints' diagonal blocks
_N = 3 * NUM_JOINTS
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
class CamStack:
    """The cameras of one frame stacked for vectorised terms (C cameras, P people).

    R (C, 3, 3) R_cam_from_world, t (C, 3), f2 (C, 2) focal lengths (fx, fy) px, c2 (C, 2)
    principal point px, uv0 (C, P, 24, 2) px (0 where unobserved), w (C, P, 24), has
    (C, P, 24) observed and used, sig0 (C, 24) the pixel-std factor per joint
    (f * camera_sigma_m * extremity * quality), floor (C, 24) its floor in px.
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

    def rows(self, idx: np.ndarray) -> CamStack:
        """The same cameras for the people ``idx`` only."""
        return CamStack(self.R, self.t, self.f2, self.c2, self.uv0[:, idx], self.w[:, idx], self.has[:, idx],
                        self.sig0, self.floor)


def data_terms(x, L, wL, st: CamStack | None, cauchy_k: float, with_cost: bool = False):
    """Block-diagonal Gauss-Newton system of the LiDAR and camera terms, all cameras at once.

    x, L (P, 24, 3) metres, wL (P, 24) per-joint LiDAR information. Returns H (P, 24, 3, 3),
    gradient g (P, 24, 3) (of half the sum of squared residuals) and, with ``with_cost``, the
    cost (P,) (else None). The pixel std is ``max(sig0 / z, floor)``; residuals are
    Cauchy-reweighted (IRLS, scale ``cauchy_k``).
    """
    H = wL[..., None, None] * np.eye(3)
    dL = x - L
    g = wL[..., None] * dL
    cost = 0.5 * np.sum(wL * np.sum(dL * dL, -1), -1) if with_cost else None
    if st is None:
        return H, g, cost
    pc = x[None] @ np.swapaxes(st.R, -1, -2)[:, None] + st.t[:, None, None, :]  # (C, P, 24, 3)
    z = pc[..., 2]
    ok = st.has & (z > 0.1)
    zs = np.where(ok, z, 1.0)
    ab = pc[..., :2] / zs[..., None]  # (C, P, 24, 2) normalised image coordinates
    f2 = st.f2[:, None, None, :]  # (C, 1, 1, 2)
    sig = np.maximum(st.sig0[:, None] / np.maximum(zs, 0.1), st.floor[:, None])  # (C, P, 24) px
    r = (f2 * ab + st.c2[:, None, None, :] - st.uv0) * (ok / sig)[..., None]  # normalised residuals
    # rows of d(u, v)/dx / sig: (f / z) (R_row - (x_c / z) R_2) / sig, (C, P, 24, 2, 3)
    B = (f2 / (zs * sig)[..., None])[..., None] * (st.R[:, None, None, :2] - ab[..., None] * st.R[:, None, None, None, 2])
    r2 = np.sum(r * r, -1)
    k2 = cauchy_k**2
    irls = 1.0 / (1.0 + r2 / k2)  # Cauchy weights
    w = np.where(ok, st.w * irls, 0.0)
    if with_cost:
        cost = cost + 0.5 * np.sum(np.where(ok, st.w * k2 * np.log1p(r2 / k2), 0.0), axis=(0, 2))
    # sum over cameras and (u, v) rows as one (P, 24, 3, 2C) @ (P, 24, 2C, 3) product
    C, P = B.shape[:2]
    Bs = np.moveaxis(B, 0, 2).reshape(P, NUM_JOINTS, 2 * C, 3)
    wB = np.moveaxis(B * w[..., None, None], 0, 2).reshape(P, NUM_JOINTS, 2 * C, 3)
    wr = np.moveaxis(r * w[..., None], 0, 2).reshape(P, NUM_JOINTS, 2 * C, 1)
    H = H + np.swapaxes(wB, -1, -2) @ Bs
    g = g + (np.swapaxes(Bs, -1, -2) @ wr)[..., 0]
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

    def system(self, x: np.ndarray):
        """Cost (P,), Gauss-Newton matrix H (P, 72, 72) and gradient g (P, 72) at x (P, 24, 3)."""
        P = len(x)
        Hd, g, cost = data_terms(x, self.L, self.wL, self.stack, self.cauchy_k, with_cost=True)
        wd = self.w_t[:, None] + self.wP  # (P, 24) isotropic diagonal weights
        dt, dp = x - self.pred, x - self.prior
        g = g + self.w_t[:, None, None] * dt + self.wP[..., None] * dp
        cost = cost + 0.5 * (self.w_t * np.sum(dt * dt, axis=(1, 2)) + np.sum(self.wP * np.sum(dp * dp, -1), -1))
        la, lb = LINKS[:, 0], LINKS[:, 1]
        d = x[:, la] - x[:, lb]  # (P, NL, 3)
        n = np.linalg.norm(d, axis=-1)
        u = d / np.maximum(n, 1e-9)[..., None]
        rb = n - self.ell  # (P, NL)
        cost = cost + 0.5 * np.sum(self.wb * rb * rb, -1)
        # Gauss-Newton block wb u u^T, plus the exact curvature wb (rb / n) (I - u u^T) of a stretched
        # link (positive; a compressed link's is negative and left out, so H stays positive definite)
        uu = u[..., :, None] * u[..., None, :]
        c = self.wb * np.maximum(rb, 0.0) / np.maximum(n, 1e-9)
        Wb = (self.wb - c)[..., None, None] * uu + c[..., None, None] * np.eye(3)  # (P, NL, 3, 3)
        diag = Hd + (_ABS_INCIDENCE_T @ Wb.reshape(P, NUM_LINKS, 9)).reshape(P, NUM_JOINTS, 3, 3)
        diag[..., [0, 1, 2], [0, 1, 2]] += wd[..., None]
        g = g + _INCIDENCE.T @ ((self.wb * rb)[..., None] * u)
        flex = None
        if self.wF is not None and np.any(self.wF > 0):
            # hinge ranges: soft links root-end, active only outside [dmin, dmax] (bent beyond its range);
            # Gauss-Newton block wF u u^T
            ra, rc = HINGES[:, 0], HINGES[:, 2]
            dF = x[:, rc] - x[:, ra]  # (P, 4, 3)
            nF = np.linalg.norm(dF, axis=-1)
            uF = dF / np.maximum(nF, 1e-9)[..., None]
            rF = nF - np.clip(nF, self.dmin, self.dmax)
            wF = np.where(rF != 0, self.wF, 0.0)
            if np.any(wF > 0):  # the roots and the ends are distinct joints: plain indexed adds
                cost = cost + 0.5 * np.sum(wF * rF * rF, -1)
                gF = (wF * rF)[..., None] * uF
                g[:, rc] += gF
                g[:, ra] -= gF
                WF = wF[..., None, None] * (uF[..., :, None] * uF[..., None, :])  # (P, 8, 3, 3)
                diag[:, rc] += WF
                diag[:, ra] += WF
                flex = (ra, rc, np.moveaxis(-WF, 1, 0))
        H = np.zeros((P, NUM_JOINTS, 3, NUM_JOINTS, 3))
        jd = np.arange(NUM_JOINTS)
        H[:, jd, :, jd, :] = np.moveaxis(diag, 1, 0)
        nW = np.moveaxis(-Wb, 1, 0)  # (NL, P, 3, 3), symmetric blocks
        H[:, la, :, lb, :] = nW
        H[:, lb, :, la, :] = nW
        if flex is not None:  # root-end pairs are no links: their off-diagonal blocks are empty before
            ra, rc, nF = flex
            H[:, ra, :, rc, :] += nF
            H[:, rc, :, ra, :] += nF
        return cost, H.reshape(P, _N, _N), g.reshape(P, _N)


@dataclass(frozen=True)
class SolveStats:
    """What :func:`solve_damped` did per person: iterations (P,) int, converged (P,) bool, cost (P,) final."""

    iterations: np.ndarray
    converged: np.ndarray
    cost: np.ndarray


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
        return x, SolveStats(iters, conv, np.zeros(0))
    E, H, g = objective.system(x)
    active = np.arange(P)
    for _ in range(max_iterations):
        if len(active) == 0:
            break
        every = len(active) == P
        sub = objective if every else objective.rows(active)
        Ha, ga, Ea, xa, la = (H, g, E, x, lam) if every else (H[active], g[active], E[active], x[active], lam[active])
        dg = np.maximum(np.diagonal(Ha, axis1=1, axis2=2), 1e-9)  # (A, 72)
        A = Ha.copy()
        A[:, np.arange(_N), np.arange(_N)] += la[:, None] * dg
        step = spd_solve(A, ga)  # x_new = x - step, (H + lam D) step = g
        jn = np.linalg.norm(step.reshape(-1, NUM_JOINTS, 3), axis=-1).max(-1)  # largest joint move (A,)
        s = np.minimum(1.0, max_step_m / np.maximum(jn, 1e-12))
        # predicted decrease of the quadratic model for the step scaled by s, with step^T H step
        # = step^T g - lam step^T D step from the damped system
        sg = np.sum(step * ga, -1)
        sds = la * np.sum(dg * step * step, -1)
        pred_dec = s * sg - 0.5 * s * s * (sg - sds)
        step = step * s[:, None]
        jn = np.minimum(jn, max_step_m)
        xt = xa - step.reshape(-1, NUM_JOINTS, 3)
        Et, Ht, gt = sub.system(xt)
        dec = Ea - Et
        acc = np.isfinite(Et) & (dec > 0)
        rho = dec / np.maximum(pred_dec, 1e-300)
        ia, ir = active[acc], active[~acc]
        la_acc, la_rej = la[acc], la[~acc]
        x[ia], E[ia], H[ia], g[ia] = xt[acc], Et[acc], Ht[acc], gt[acc]
        lam[ia] = la_acc * np.maximum(1.0 / 3.0, 1.0 - (2.0 * np.clip(rho[acc], 0.0, 1.0) - 1.0) ** 3)
        nu[ia] = 2.0
        lam[ir] = la_rej * nu[ir]
        nu[ir] = nu[ir] * 2.0
        iters[active] += 1
        small = jn < step_tol_m
        done = (acc & ((dec <= np.maximum(rel_tol * Ea, abs_tol)) | small)) | (~acc & small)
        conv[active[done]] = True
        active = active[~done]
    return x, SolveStats(iters, conv, E)


__all__ = ["FusionObjective", "CamStack", "SolveStats", "solve_damped", "data_terms", "LINKS", "NUM_LINKS", "HINGES",
           "HINGE_KINDS", "NUM_HINGES", "hinge_distance", "hinge_bend"]
