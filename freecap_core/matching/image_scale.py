"""Image-scale evidence of a (LiDAR person, camera person) pair: is the detection as large in the image as the
LiDAR person would look at its depth?

A LiDAR person projected through the camera's K under the frame's pose has a predicted image extent; the detection
of the same person has that extent up to keypoint noise. A different person along the same camera ray -- a person
the LiDAR does not report, with a LiDAR person hidden 2-3 m behind them -- projects onto the detection with about
the right shape but 20-40 % smaller (its depth ratio). Re-projection costs normalised by the person's size see
that only weakly (0.05-0.1 of a 0.15 gate); the scale says it directly.

Per frame (:func:`scale_log_ratios`): over the joints the pair has in common, the log ratio of every detected
joint-to-joint distance to the same distance of the projected LiDAR joints; the frame's sample ``r`` is their
weighted median (a heavy-tailed keypoint moves 12 of the 78 distances, not the median) and its standard error
``s`` comes from their spread (MAD). Over frames (:class:`ScaleEvidence`) the samples of a pair (LiDAR track, 2D
track) are pooled with inverse-variance weights, and a likelihood ratio compares

    H0 (the same person):                  r_bar ~ N(0, v0),  v0 = se^2 + sigma_sys^2
    H1 (a nearer person on the same ray):  r_bar = delta + N(0, v0),  delta ~ half-normal(tau)

with se^2 = 1 / sum_i s_i^-2 the pooled standard error, sigma_sys the part that does not average out over frames
(:func:`systematic_variance`: the LiDAR joints' and the keypoints' systematic differences, a focal length that is
only estimated, the camera centre's uncertainty along the ray) and tau (:data:`TAU_LOG`) the spread of log depth
ratios of a nearer person. H1 is one-sided: a LiDAR person in front of the detected one would hide them. The pair
is vetoed when LR = p(r_bar | H1) / p(r_bar | H0) >= :data:`VETO_LR` (a decisive Bayes factor); below that, its
match confidence is scaled by P(H0 | r_bar) / P(H0 | 0) (equal prior odds), which is 1 when the scales agree and
falls as the evidence turns against the pair. docs/matching.md "Image-scale evidence per pair" has the figures.

Shapes: projected LiDAR joints u, v (P, J) px; camera people x2 (D, J, 2) px; weights w3 (P, J), w2 (D, J).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf

from ..bodypose import NUM_PCM
from ..geometry import project_pinhole_uv

# the PCM joints whose distances measure the scale: the 12 limb joints and the head (mid-hip and mid-shoulder are
# means of two of them and would only repeat their distances)
SCALE_JOINTS = np.array([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 14], np.int64)
_IA, _IB = np.triu_indices(len(SCALE_JOINTS), k=1)
_JA, _JB = SCALE_JOINTS[_IA], SCALE_JOINTS[_IB]
_JAB = np.concatenate([_JA, _JB])  # both ends of every distance, gathered at once
MIN_SCALE_JOINTS = 5  # common scale joints a pair needs for a frame's sample
OUTLIER_FRAC = 0.5  # a joint this x the detection's size off its projection is left out (a 40 % scale error moves one ~0.2)
OUTLIER_REL = 3.0  # a joint this x the pair's median joint offset off its projection is left out (a merged body)
OUTLIER_FLOOR_FRAC = 0.05  # ... where the median offset is at least this x the detection's size
MIN_BASE_FRAC = 0.15  # distances shorter than this x the pair's longest projected distance are left out (foreshortened)
MEDIAN_SE = 1.2533  # the standard error of a median is this x sigma / sqrt(n) (normal samples)
MAD_SIGMA = 1.4826  # sigma = this x the median absolute deviation (normal samples)
MIN_FRAME_SE = 0.02  # scale_log_ratios' standard error is at least this (log units): 2 % of scale
FRAME_SIGMA = 0.03  # frame-to-frame scale noise the joints' spread does not show (log units): s_eff^2 = s^2 + this^2
MAX_SAMPLE = 0.7  # a frame's log ratio is clipped to +-this before pooling (a split or merged detection's frame)
TAU_LOG = 0.3  # H1: the spread (half-normal) of the log depth ratio of a nearer person on the same ray (1-5 m at 5-15 m)
SIGMA_SYS = 0.03  # H0: the pooled log ratio's floor that does not average out over frames (measured on train scenes)
VETO_LR = 100.0  # a pair whose likelihood ratio H1 : H0 reaches this is not matched (a decisive Bayes factor)
MAX_FRAMES = 30  # a pair's evidence keeps its last this many frames
CHANGE_Z = 3.0  # a sample this many sigma below its pair's history starts the history anew (the 2D track changed person)


def scale_log_ratios(u: np.ndarray, v: np.ndarray, x2: np.ndarray, w3: np.ndarray, w2: np.ndarray,
                     rows: np.ndarray, cols: np.ndarray, size: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The frame's scale samples of the pairs (rows[k], cols[k]) -> (r (M,), s (M,)) log units.

    r: the weighted median over the pair's common :data:`SCALE_JOINTS` (both weights > 0, the projection in front of
    the camera, and with ``size`` (D,) px given, the joint within :data:`OUTLIER_FRAC` x the detection's size of its
    projection and within :data:`OUTLIER_REL` x the pair's median joint offset, that at least
    :data:`OUTLIER_FLOOR_FRAC` x the size: a limb detected on another body is no scale) of
    log(|x_a - x_b| / |p_a - p_b|), detected distances over projected ones, weights w_a w_b |p_a - p_b| (a long
    baseline is less affected by keypoint noise); distances under :data:`MIN_BASE_FRAC` x the pair's
    longest projected one are left out. s: its standard error, :data:`MEDIAN_SE` x :data:`MAD_SIGMA` x MAD /
    sqrt(common joints - 1), at least :data:`MIN_FRAME_SE`.

    The offset rule is for a body MoveNet merged from two overlapping people (the head, shoulders and an arm of
    one, the legs and the other arm of a nearer one): the other body's farthest joints (its arm, its ankles) lie
    3.5-4 x the median offset off the projection, and with them the head-to-ankle distances that join the two bodies -- the longest baselines,
    which carry the weighted median -- read the nearer body's scale (on the real MultiPerson video, cam03 with K:
    +0.3 for the person whose upper body it was; the veto gave the detection to the nearer person). A person
    nearer than the projection and scaled alike keeps every joint: its offsets grow with the joint's distance from
    the body's centre, at most about twice their median. NaN for both where fewer than
    :data:`MIN_SCALE_JOINTS` joints are in common. u, v (P, J) px; x2 (D, J, 2) px; w3 (P, J); w2 (D, J);
    rows, cols (M,) int.
    """
    M = len(rows)
    if M == 0:
        return np.zeros(0), np.zeros(0)
    if x2.shape[1] != NUM_PCM or u.shape[1] != NUM_PCM:
        raise ValueError(f"scale_log_ratios: PCM joints expected ({NUM_PCM}), got {x2.shape[1]} / {u.shape[1]}")
    Q = len(_JA)
    pu, pv = u[rows], v[rows]                                              # (M, J)
    xd = x2[cols]                                                          # (M, J, 2)
    w3r, w2c = w3[rows], w2[cols]
    # one error state for the whole function and one gather of both ends of every distance (_JAB): the same values as
    # an operation per end, in fewer numpy calls (a tracked frame samples 10-20 pairs: the per-call cost dominates)
    with np.errstate(divide="ignore", invalid="ignore"):
        seen = (w3r > 0) & (w2c > 0) & np.isfinite(pu) & np.isfinite(pv)
        if size is not None:
            sz = size[cols]
            res = np.hypot(pu - xd[..., 0], pv - xd[..., 1])                # (M, J) px
            seen &= res < OUTLIER_FRAC * sz[:, None]
            med = _nanmedian_rows(np.where(seen, res, np.nan))  # a pair with no joint seen: NaN, its sample NaN below
            # med is finite or NaN (no joint seen): NaN -> 0 as np.nan_to_num does, without its per-call cost
            seen &= res <= OUTLIER_REL * np.maximum(np.where(med == med, med, 0.0), OUTLIER_FLOOR_FRAC * sz)[:, None]
        wj = np.where(seen, w3r * w2c, 0.0)
        gu, gv = pu[:, _JAB], pv[:, _JAB]                                  # (M, 2Q): the joints a, then the joints b
        dp = np.hypot(gu[:, :Q] - gu[:, Q:], gv[:, :Q] - gv[:, Q:])       # (M, Q) projected distances px
        gx = xd[:, _JAB]
        dx = gx[:, :Q] - gx[:, Q:]
        dd = np.sqrt((dx * dx).sum(-1))                                   # (M, Q) detected distances px
        sj = seen[:, _JAB]
        ok = sj[:, :Q] & sj[:, Q:]
        longest = np.where(ok, dp, 0.0).max(1, initial=0.0)
        ok &= (dp >= MIN_BASE_FRAC * longest[:, None]) & (dd > 0) & (dp > 0)
        n_common = seen[:, SCALE_JOINTS].sum(1)
        lr = np.where(ok, np.log(dd / dp), np.inf)  # taken where ok (dd, dp > 0); elsewhere discarded
        wjj = wj[:, _JAB]
        wq = np.where(ok, wjj[:, :Q] * wjj[:, Q:] * dp, 0.0)  # dp where ok: the product taken only there
        r = _weighted_median(lr, wq)
        dev = np.where(ok, np.abs(lr - r[:, None]), np.inf)
        mad = _weighted_median(dev, wq)
        s = np.maximum(MEDIAN_SE * MAD_SIGMA * mad / np.sqrt(np.maximum(n_common - 1, 1)), MIN_FRAME_SE)
        bad = (n_common < MIN_SCALE_JOINTS) | (wq.sum(1) <= 0) | ~np.isfinite(r)
    return np.where(bad, np.nan, r), np.where(bad, np.nan, s)


def _nanmedian_rows(a: np.ndarray) -> np.ndarray:
    """Row-wise median (M,) of a (M, J) over its non-NaN entries, NaN for a row with none: the same values as
    ``np.nanmedian(a, axis=1)`` bit for bit (the mean of the two middle values of the sorted row, the middle one
    twice for an odd count) at a tenth of its cost on small rows (no masked array)."""
    s = np.sort(a, axis=1)                                                  # NaN sort last
    n = (~np.isnan(s)).sum(1)
    h = n // 2
    lo = np.where(n % 2 == 1, h, h - 1)
    idx = np.arange(len(a))
    out = (s[idx, np.maximum(lo, 0)] + s[idx, np.minimum(h, max(a.shape[1] - 1, 0))]) / 2.0
    return np.where(n > 0, out, np.nan)


def _weighted_median(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Row-wise weighted median (M,) of x (M, Q) with weights w (M, Q) >= 0 (entries of weight 0 ignored; NaN for
    a row with no weight): the smallest value where the cumulative weight reaches half the row's total."""
    M, Q = x.shape
    if Q == 0:
        return np.full(M, np.nan)
    order = np.argsort(x, axis=1, kind="stable")
    ar = np.arange(M)
    cw = np.cumsum(w[ar[:, None], order], axis=1)
    tot = cw[:, -1]
    k = np.minimum((cw < 0.5 * tot[:, None]).sum(1), Q - 1)
    return np.where(tot > 0, x[ar, order[ar, k]], np.nan)


def likelihood_ratio(r_bar: np.ndarray, se2: np.ndarray, sys2: float | np.ndarray) -> np.ndarray:
    """LR = p(r_bar | H1) / p(r_bar | H0) of pooled log ratios r_bar (...) with pooled variances se2 (...) and
    systematic variances sys2 (module docstring): H0 N(0, v0), v0 = se2 + sys2; H1 the detection is a nearer person
    than the candidate (delta = log depth ratio ~ half-normal(:data:`TAU_LOG`), r_bar = delta + N(0, v0)): the
    skew-normal 2 N(r_bar; 0, v1) Phi(r_bar tau / sqrt(v0 v1)), v1 = v0 + tau^2."""
    r_bar = np.asarray(r_bar, float)
    v0 = np.asarray(se2, float) + sys2
    v1 = v0 + TAU_LOG ** 2
    skew = 1.0 + erf(r_bar * TAU_LOG / np.sqrt(2.0 * v0 * v1))  # 2 Phi(.)
    return np.sqrt(v0 / v1) * np.exp(0.5 * r_bar * r_bar * (1.0 / v0 - 1.0 / v1)) * skew


def confidence_factor(lr: np.ndarray, se2: np.ndarray, sys2: float | np.ndarray) -> np.ndarray:
    """P(H0 | r_bar) / P(H0 | r_bar = 0) at equal prior odds, (1 + LR(0)) / (1 + LR) in (0, 1]: 1 where the scales
    agree, falling as the pair's scale evidence turns against it. lr, se2 (...)."""
    lr0 = likelihood_ratio(np.zeros_like(np.asarray(se2, float)), se2, sys2)
    return np.minimum(1.0, (1.0 + lr0) / (1.0 + lr))


class ScaleEvidence:
    """Pooled scale samples per pair (LiDAR track id, 2D track id) over the last :data:`MAX_FRAMES` frames.

    :meth:`observe` adds one frame's samples (a second call for the same frame time replaces that frame's
    samples: a frame refined twice counts once); :meth:`judge` gives the likelihood ratio and the confidence factor
    of any pairs. ``sys_extra`` (log units) adds to :data:`SIGMA_SYS` in quadrature: a camera whose focal length is
    estimated passes its relative focal uncertainty (a wrong focal length scales every projection alike, which
    the pose absorbs only partly). ``counts``: frames observed, pairs vetoed by :meth:`judge` callers."""

    def __init__(self):
        self._pairs: dict[tuple[int, int], _PairSamples] = {}  # (LiDAR track id, 2D track id) -> its samples
        self.counts = {"observed": 0, "vetoed": 0}

    def clear(self) -> None:
        self._pairs.clear()

    def observe(self, t: float, lids, tids, r: np.ndarray, s: np.ndarray) -> None:
        """Add the samples r, s (M,) of pairs (lids[k], tids[k]) at frame time ``t`` s; NaN samples are skipped."""
        pairs = self._pairs
        for lid, tid, rk, sk in zip(np.asarray(lids).tolist(), np.asarray(tids).tolist(), r.tolist(), s.tolist()):
            if not (math.isfinite(rk) and math.isfinite(sk)) or tid < 0:
                continue
            e = pairs.get((lid, tid))
            if e is None:
                e = pairs[(lid, tid)] = _PairSamples()
            ts = e.ts
            if ts and ts[-1] == t:
                e.pop()
            if ts and _changed(e.num, e.den, rk, sk):
                e.clear()
            ivar = 1.0 / (sk * sk)
            e.append(t, min(max(rk, -MAX_SAMPLE), MAX_SAMPLE) * ivar, ivar)
        self.counts["observed"] += 1
        if len(pairs) > 4096:  # forget the pairs not seen for longest
            keep = sorted(pairs.items(), key=lambda kv: -kv[1].ts[-1] if kv[1].ts else np.inf)[:1024]
            self._pairs = dict(keep)

    def pooled(self, lids, tids, r_now=None, s_now=None, t: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(r_bar (M,), se2 (M,)) of pairs (lids[k], tids[k]), with this frame's samples r_now, s_now (M,) added when
        given (not stored; NaN: none); r_bar 0 and se2 inf for a pair with no sample. ``t``: the frame's time s; a
        pair whose stored samples already hold this frame's (a second refine of the frame, after :meth:`observe`)
        has that one replaced by r_now, as :meth:`observe` would, so that no frame counts twice."""
        # one Python pass over the pairs (a frame judges 10-20): the history's sums and this frame's sample added in
        # floats, the same operations in the same order as elementwise numpy, without a dozen small-array calls
        now = r_now is not None
        rl = np.asarray(r_now, float).tolist() if now else None
        sl = np.asarray(s_now, float).tolist() if now else None
        pairs = self._pairs
        r_bar, se2 = [], []
        for k, key in enumerate(zip(np.asarray(lids).tolist(), np.asarray(tids).tolist())):
            hn = hd = 0.0
            have_now = now and math.isfinite(rl[k]) and math.isfinite(sl[k])
            e = pairs.get(key)
            if e is not None and e.ts:
                hn, hd = e.num, e.den
                if have_now and t is not None and e.ts[-1] == t:  # the frame's own stored sample gives way to r_now
                    hn, hd = (sum(e.nums[:-1]), sum(e.dens[:-1])) if len(e.ts) > 1 else (0.0, 0.0)
                if have_now and hd != 0.0 and _changed(hn, hd, rl[k], sl[k]):
                    hn = hd = 0.0
            if have_now:
                sk = sl[k]
                iv = 1.0 / (sk * sk)
                hn = hn + min(max(rl[k], -MAX_SAMPLE), MAX_SAMPLE) * iv
                hd = hd + iv
            if hd > 0:
                r_bar.append(hn / hd)
                se2.append(1.0 / hd)
            else:
                r_bar.append(0.0)
                se2.append(math.inf)
        return np.array(r_bar, float), np.array(se2, float)

    def judge(self, lids, tids, sys2, r_now=None, s_now=None, t: float | None = None,
              factor: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """(LR (M,), confidence factor (M,)) of pairs (lids[k], tids[k]) with systematic variances sys2 (M,) (log
        units^2, :func:`systematic_variance`): :func:`likelihood_ratio` and :func:`confidence_factor` of their pooled
        samples (:meth:`pooled`, with this frame's r_now, s_now when given, in place of a stored sample of the frame at
        ``t``); 1 and 1 for a pair with no sample or a
        systematic variance that is not finite (the scale says nothing). ``factor`` False: the confidence factor is not
        computed (None; the veto needs the ratio only)."""
        r_bar, se2 = self.pooled(lids, tids, r_now, s_now, t)
        sys2 = np.broadcast_to(np.asarray(sys2, float), r_bar.shape)
        have = np.isfinite(se2) & np.isfinite(sys2)
        if not have.any():
            return np.ones(len(r_bar)), (np.ones(len(r_bar)) if factor else None)
        se2f, sys2f = np.where(have, se2, 1.0), np.where(have, sys2, 1.0)
        lr = np.where(have, likelihood_ratio(r_bar, se2f, sys2f), 1.0)
        return lr, (np.where(have, confidence_factor(lr, se2f, sys2f), 1.0) if factor else None)


class _PairSamples:
    """One pair's samples, oldest first: frame times ``ts`` (s), ``nums`` (r / s^2) and ``dens`` (1 / s^2), at most
    :data:`MAX_FRAMES`, and their sums ``num``, ``den`` (summed afresh in order after every change, so that they do
    not depend on the history of changes)."""

    __slots__ = ("ts", "nums", "dens", "num", "den")

    def __init__(self):
        self.ts: list[float] = []
        self.nums: list[float] = []
        self.dens: list[float] = []
        self.num = self.den = 0.0

    def pop(self) -> None:
        """Drop the newest sample."""
        self.ts.pop()
        self.nums.pop()
        self.dens.pop()
        self.num, self.den = sum(self.nums), sum(self.dens)

    def clear(self) -> None:
        """Drop every sample (the sums stay until the next :meth:`append`)."""
        self.ts.clear()
        self.nums.clear()
        self.dens.clear()

    def append(self, t: float, num: float, den: float) -> None:
        """Add the newest sample (the oldest goes beyond :data:`MAX_FRAMES`)."""
        self.ts.append(t)
        self.nums.append(num)
        self.dens.append(den)
        if len(self.ts) > MAX_FRAMES:
            del self.ts[0], self.nums[0], self.dens[0]
        self.num, self.den = sum(self.nums), sum(self.dens)


def _changed(num: float, den: float, r: float, s: float) -> bool:
    """Does the sample (r, s) lie :data:`CHANGE_Z` sigma or more below the pooled history (sums ``num`` = sum r / s^2,
    ``den`` = sum 1 / s^2, den > 0) of its pair (a 2D track
    that now follows another person: two people crossed)? Only this direction: a sample can restart the evidence
    towards "the same person", never away from it (a wrong pair that one low frame restarts is judged again on the
    next frames)."""
    r_hist = num / den
    return (min(max(r, -MAX_SAMPLE), MAX_SAMPLE) - r_hist) < -CHANGE_Z * math.sqrt(s * s + 1.0 / den)


def systematic_variance(X3: np.ndarray, R: np.ndarray, t: np.ndarray, *, focal_rel_sigma: float = 0.0,
                        centre_cov: np.ndarray | None = None) -> np.ndarray:
    """The variance (P,) (log scale units^2) of each LiDAR person's scale evidence that does not average out over
    frames: :data:`SIGMA_SYS`^2, plus ``focal_rel_sigma``^2 (the relative uncertainty of an estimated focal length;
    inf: unknown, the evidence is off), plus the camera centre's variance along the ray to the person over the
    squared distance (d^T C d / Z^2: a camera centre known to +-0.5 m at 10 m knows each person's scale to 5 %).
    X3 (P, J, 3) m world (the mid-hip, PCM joint 12, is the person's point); R, t world -> camera; centre_cov
    (3, 3) m^2 world or None."""
    P = len(X3)
    v = np.full(P, SIGMA_SYS ** 2 + float(focal_rel_sigma) ** 2)
    if centre_cov is not None and P:
        c = -R.T @ t
        ray = X3[:, 12] - c                                                  # (P, 3) world
        z2 = np.maximum((ray * ray).sum(1), 1e-6)
        v = v + np.einsum("pi,ij,pj->p", ray, np.asarray(centre_cov, float), ray) / (z2 * z2)
    return np.where(np.isfinite(v), v, np.inf)


class ScaleCheck:
    """A tracked camera's image-scale evidence (module docstring): the frame's samples under its pose, the veto of
    the assignment (:meth:`veto`), the pooled evidence after the frame (:meth:`observe`) and the confidence factor of
    the reported matches (:meth:`confidence`). ``counts``: ``vetoed`` pairs (one per assignment that left a
    candidate out), ``observed`` frames."""

    def __init__(self):
        self.evidence = ScaleEvidence()
        self.counts = self.evidence.counts
        self._factor: dict[tuple[int, int], float] = {}
        self._vetoed = (np.zeros(0, np.int64), np.zeros(0, np.int64))  # (rows, cols) the last veto set to 1
        # the frame sampled, and its samples: r, s (P, D) and whether each pair was sampled (P, D) bool
        self._frame_key, self._frame_cache = None, None

    def clear(self) -> None:
        """Forget every pair (a new acquisition: the evidence was gathered under another pose)."""
        self.evidence.clear()
        self._factor = {}

    @staticmethod
    def samples(X3, w3, x2, w2, size, R, t, K, rows, cols, uv=None) -> tuple[np.ndarray, np.ndarray]:
        """The frame's samples (r, s) (M,) of pairs (rows, cols) under the pose (R, t) and K (detection sizes ``size``
        (D,) px): :func:`scale_log_ratios`
        with s widened to sqrt(s^2 + :data:`FRAME_SIGMA`^2) (on 56 train scenes the right pairs' r / s scatter with a
        standard deviation of 1.46, r / s_eff with 1.08). ``uv``: the LiDAR joints projected under (R, t) and K,
        (u (P, J), v (P, J)) px, when the caller has them (:func:`~freecap_core.geometry.project_pinhole_uv`'s)."""
        if len(rows) == 0:
            return np.zeros(0), np.zeros(0)
        if uv is None:
            u, v = project_pinhole_uv(X3, np.asarray(R, float)[None], np.asarray(t, float)[None], K)
            uv = (u[0], v[0])
        r, s = scale_log_ratios(uv[0], uv[1], x2, w3, w2, rows, cols, size)
        return r, np.sqrt(s * s + FRAME_SIGMA ** 2)

    def frame_samples(self, key, X3, w3, x2, w2, size, pose, K, rows, cols, uv=None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`samples` of pairs (rows, cols), once per frame: ``key`` names the frame as sampled, a tuple of the
        objects a sample depends on besides the pose (compared by identity: the frame's context -- its K and LiDAR
        people, whose rows ``rows`` index -- and its keypoints); a pair already sampled under the same key keeps the
        sample of the first pose it was sampled under (the frame's later poses move its projection by pixels, its
        scale by far less than the sample's error). A refit gives the frame a new context (a new K, the LiDAR people
        at a new offset, whose rows may be other people): its samples are taken afresh. ``uv`` as for :meth:`samples`."""
        old = self._frame_key
        shape = (len(X3), len(x2))
        cache = self._frame_cache
        if old is None or len(old) != len(key) or any(a is not b for a, b in zip(old, key)) or \
                cache[0].shape != shape:
            # the frame's samples as (P, D) arrays (r, s, sampled?): looked up and filled by fancy indexing
            cache = self._frame_cache = (np.full(shape, np.nan), np.full(shape, np.nan), np.zeros(shape, bool))
            self._frame_key = key
        r_all, s_all, done = cache
        want = ~done[rows, cols]
        if want.any():
            rw, cw = rows[want], cols[want]
            r, s = self.samples(X3, w3, x2, w2, size, pose[0], pose[1], K, rw, cw, uv)
            r_all[rw, cw], s_all[rw, cw] = r, s
            done[rw, cw] = True
        return r_all[rows, cols], s_all[rows, cols]

    def veto(self, lids, tids, X3, w3, x2, w2, size, pose, K, cost: np.ndarray, gate: float, sys2,
             key=None, t: float | None = None, uv=None) -> np.ndarray:
        """``cost`` (P, D) with every pair below ``gate`` whose pooled evidence, this frame's sample included (not
        stored; in place of the frame's own stored sample when ``t``, the frame's time s, is given and the frame was
        already observed: a second refine of it), reaches LR >= :data:`VETO_LR` set to 1 (never matched). lids (P,),
        tids (D,) track ids; sys2 (P,); ``key``: the frame (:meth:`frame_samples`; None: sampled under ``pose``
        afresh); ``uv`` the LiDAR joints projected under ``pose`` when the caller has them (:meth:`samples`)."""
        rows, cols = np.nonzero(cost < gate)
        self._vetoed = (rows[:0], cols[:0])
        if len(rows) == 0:
            return cost
        if key is None:
            r, s = self.samples(X3, w3, x2, w2, size, pose[0], pose[1], K, rows, cols, uv)
        else:
            r, s = self.frame_samples(key, X3, w3, x2, w2, size, pose, K, rows, cols, uv)
        lr, _ = self.evidence.judge(lids[rows], tids[cols], np.asarray(sys2)[rows], r, s, t, factor=False)
        out = lr >= VETO_LR
        if not out.any():
            return cost
        self.counts["vetoed"] += int(out.sum())
        self._vetoed = (rows[out], cols[out])
        cost = cost.copy()
        cost[rows[out], cols[out]] = 1.0
        return cost

    def observe(self, t: float, lids, tids, X3, w3, x2, w2, size, pose, K, cost: np.ndarray, limit: float, sys2,
                key=None) -> None:
        """Pool the frame's samples of every pair below ``limit`` in ``cost`` (P, D) under ``pose`` (and of the pairs
        the last :meth:`veto` took out of it), and keep their confidence factors for :meth:`confidence`. t: the
        frame's time s; lids (P,), tids (D,); sys2 (P,); ``key`` as for :meth:`veto`."""
        near = cost < limit
        vr, vc = self._vetoed
        if len(vr) and vr.max() < near.shape[0] and vc.max() < near.shape[1]:
            near = near.copy()
            near[vr, vc] = True
        rows, cols = np.nonzero(near)
        if key is None:
            r, s = self.samples(X3, w3, x2, w2, size, pose[0], pose[1], K, rows, cols)
        else:
            r, s = self.frame_samples(key, X3, w3, x2, w2, size, pose, K, rows, cols)
        la, ta = np.asarray(lids)[rows], np.asarray(tids)[cols]
        self.evidence.observe(t, la, ta, r, s)
        _, f = self.evidence.judge(la, ta, np.asarray(sys2)[rows])
        self._factor = dict(zip(zip(la.tolist(), ta.tolist()), f.tolist()))

    def confidence(self, lids, tids) -> np.ndarray:
        """The confidence factor (M,) of pairs (lids[k], tids[k]) after the last :meth:`observe` (1 for a pair it did
        not see)."""
        return np.array([self._factor.get(k, 1.0) for k in zip(np.asarray(lids).tolist(), np.asarray(tids).tolist())])
