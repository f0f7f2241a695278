"""How far each camera's 2D keypoints are off, estimated while fusing (variance-component estimation).

The fuser weighs a camera's 2D keypoint by a modelled pixel std, ``sigma_px = f * camera_sigma_m / depth`` (floored,
times the joint's extremity factor and the camera's quality; ``docs/fusion.md``). ``camera_sigma_m`` is a guess for
"a detector": a real camera's detector, image size, blur and the keypoint definition's offset from the skeleton's
joint make it err more or less, and differently per keypoint. This module measures the ratio s of each camera's
actual error to the modelled one from the fused joints themselves, as a running, robust, prior-anchored estimate,
and the fuser multiplies the modelled std by it (``FusionConfig.camera_noise_memory``).

**Residuals at the solution are too small.** At the fused joints x each observation's whitened residual
r_i = (pi_c(x_j) - u_i) sqrt(w_i) / sigma_i (2,) is the observation's error minus what the solution absorbed of it:
in a linear Gaussian model with every weight right, E[r_i r_i^T] = s^2 (I - H_i), H_i = w_i B_i Sigma_j B_i^T the
observation's leverage (2, 2), B_i (2, 3) its whitened Jacobian d(pi)/dx / sigma_i and Sigma_j (3, 3) the solution's
covariance at the joint (the inverse Gauss-Newton matrix's block). The solve's weights are not all the model's (its
Cauchy factor), so the fuser uses the sandwich R_i of the weights used and the model's instead of I - H_i
(:meth:`freecap_core.fusion.Fuser._learn_camera_noise`; R_i = I - H_i when they agree). The sample whitens the
residual by its own redundancy,

    q_i = r_i^T R_i^-1 r_i / 2                 (q_i ~ s^2 chi2_2 / 2 = s^2 Exp(1) for Gaussian errors)

an unbiased sample of the variance ratio whatever the share of the joint the camera itself decided (a camera that
alone places a joint leaves it almost no residual, R_i -> 0, and its sample is discounted accordingly), and one
whose law is the same exponential whatever R_i's two eigenvalues: the median over ln 2 below is unbiased. (The
trace's sample |r_i|^2 / tr R_i, used before, has the right mean but is exponential only at equal eigenvalues; one
image axis absorbed more than the other, as where a second camera or the LiDAR fixes that direction, makes it
narrower and its median reads low, by up to 19 % in std at an eigenvalue ratio of 0.) This is Foerstner's
variance-component estimate (redundancy numbers), iterated over frames: the solution of the next frame
uses the new ratio, its leverage changes, and the estimate converges to the consistent one. "Every weight right"
is the catch: the other terms' errors enter the residuals too. Which Sigma_j the fuser uses
(``FusionConfig.camera_noise_leverage``, :meth:`freecap_core.fusion.Fuser._learn_camera_noise`) was chosen by
comparing the estimate with the synthetic truth's own ratio on the development scenes
(``docs/experiments/camera_noise_study.py``).

**Robust and bounded.** Per camera, the last ``memory`` samples s_used^2 q_i (s_used the ratio the frame was solved
with) are kept in a ring buffer; the estimate is the median of the buffer together with ``prior`` pseudo-samples of
the prior ratio 1 (the model as configured: the quantiles of an exponential of mean 1), divided by the median of |N(0, I_2)|^2 / 2, ln 2 (an exponential's
median over its mean): a wrong match or an occluded keypoint kept at 3x noise moves a median by its rank, not its
size. With few samples the prior dominates; with ``memory`` samples it weighs ``prior / (memory + prior)``.
Memory: ``memory + prior`` floats per camera and per joint group (below), all cameras' buffers in one array. Cost:
one update per frame for all its cameras (:meth:`CameraNoiseEstimate.update_frame`); a median is found exactly by
sorting only the values within the band that bracketed the row's middle at its last update (a frame replaces a few
of a row's ``memory`` samples: the middle moves by at most that many ranks), a row whose middle left its band by a
partition. Deterministic: no clock, no randomness.

**Per keypoint.** A detector errs more on some keypoints than on others (wrists, ankles; a hip keypoint sits off the
skeleton's hip joint). The ratio is kept per camera and per joint group (``JOINT_GROUPS``: the joint's slot in the
skeleton's left/right symmetric pairs, e.g. both wrists one group), each with its own buffer and the same prior;
a group seen little stays near the prior.
"""

from __future__ import annotations

import numpy as np

from .errors import FrameError
from .skeleton import NUM_JOINTS, SMPL_JOINT_NAMES

#: The most cameras whose samples are held ((1 + G) x (memory + prior) floats each, 250 kB at the defaults): beyond
#: it the least recently updated is forgotten. Camera ids come from outside (phones that join and leave); a site runs
#: tens of cameras, so 256 never evicts a live one.
MAX_CAMERAS = 256

#: median of a chi-square with 2 degrees of freedom over its mean (|N(0, I_2)|^2 / 2 is exponential: ln 2)
_MEDIAN_OVER_MEAN = float(np.log(2.0))


def _joint_groups() -> np.ndarray:
    """(24,) int: the group of each SMPL joint, a left/right pair sharing one (``left_x``/``right_x``, or ``l_x``/``r_x``)."""
    keys = []
    for name in SMPL_JOINT_NAMES:
        base = name
        for pre in ("left_", "right_", "l_", "r_"):
            if name.startswith(pre):
                base = name[len(pre):]
                break
        keys.append(base)
    uniq = {k: n for n, k in enumerate(dict.fromkeys(keys))}
    return np.array([uniq[k] for k in keys], dtype=np.int64)


#: (24,) the joint group of each SMPL joint (left and right of a pair together)
JOINT_GROUPS = _joint_groups()
NUM_JOINT_GROUPS = int(JOINT_GROUPS.max()) + 1


#: The smallest eigenvalue of an observation's redundancy (I - H_i, :func:`variance_ratio_samples`) for its sample to
#: be used: along a direction the solution took up all but this share of, the residual is all model error (the
#: other terms' weights, the linearisation), and whitening by it would magnify that. 0.025 per axis is the old test's
#: 0.05 on the trace (2 - tr H_i) per axis; an observation that alone decided its joint (eigenvalues ~0) says nothing.
MIN_REDUNDANCY = 0.025


def variance_ratio_samples(r: np.ndarray, redundancy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Samples of the variance ratio q (M,) and which are usable (M,) bool.

    r (M, d) whitened residuals (in the units the fuser weighed with: over the modelled std), d = 2 (a camera's
    keypoint) or 3 (a LiDAR joint, :meth:`freecap_core.fusion.Fuser._learn_lidar_noise`); redundancy (M, d, d)
    each residual's covariance over s^2 (I - H_i when the solve's weights are the inverse variances; the sandwich
    otherwise: :meth:`freecap_core.fusion.Fuser._learn_camera_noise`). The sample is the residual whitened by its
    own redundancy, q_i = r_i^T R_i^-1 r_i / d: for Gaussian errors of ratio s, s^2 chi2_d / d whatever R_i's
    eigenvalues, so that a median over chi2_d's median / d (ln 2 at d = 2) is unbiased (|r_i|^2 / tr R_i, the
    trace's sample, has the right mean but a narrower, skewed law when the eigenvalues differ: its median reads up
    to 19 % low in std at an eigenvalue ratio of 0, d = 2). d = 2: closed-form 2x2 inverse; d = 3: a symmetric
    eigen-decomposition; vectorised. Usable: finite, every eigenvalue of R_i above :data:`MIN_REDUNDANCY`."""
    r = np.asarray(r, float)
    R = np.asarray(redundancy, float)
    d_ = r.shape[-1]
    if R.shape[-2:] != (d_, d_) or d_ not in (2, 3):
        raise FrameError(f"variance_ratio_samples: r (M, d) with d 2 or 3 and redundancy (M, d, d), got {r.shape} and {R.shape}")
    if d_ == 3:  # the three eigen-directions' samples summed, usable when all three are
        qk, okk = direction_samples(r, R, MIN_REDUNDANCY)
        ok = okk.all(-1)
        return np.where(ok, np.sum(np.where(ok[..., None], qk, 0.0), -1) / 3.0, np.nan), ok
    a, b, d = R[..., 0, 0], 0.5 * (R[..., 0, 1] + R[..., 1, 0]), R[..., 1, 1]
    half_tr, det = 0.5 * (a + d), a * d - b * b
    lam_min = half_tr - np.sqrt(np.maximum(half_tr * half_tr - det, 0.0))
    ok = np.isfinite(r).all(-1) & np.isfinite(lam_min) & np.isfinite(b) & (lam_min > MIN_REDUNDANCY)
    r0, r1 = r[..., 0], r[..., 1]
    quad = d * r0 * r0 - 2.0 * b * r0 * r1 + a * r1 * r1  # r^T adj(R) r
    q = np.where(ok, quad / np.where(ok, 2.0 * det, 1.0), np.nan)
    return q, ok


def direction_samples(r: np.ndarray, redundancy: np.ndarray, min_redundancy: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples of the variance ratio along each eigen-direction of the redundancy: q (M, d) and usable (M, d) bool.

    r (M, d) whitened residuals, redundancy (M, d, d) as in :func:`variance_ratio_samples`; with R_i = V diag(lam) V^T,
    q_ik = (V^T r_i)_k^2 / lam_k ~ s^2 chi2_1 (the samples of one residual are independent for Gaussian errors), usable
    where lam_k > ``min_redundancy`` (and finite). For a residual whose redundancy the linearised model gets right only
    in its well-determined directions (a LiDAR joint's: :meth:`freecap_core.fusion.Fuser._learn_lidar_noise`)."""
    r = np.asarray(r, float)
    R = np.asarray(redundancy, float)
    Rs = 0.5 * (R + np.swapaxes(R, -1, -2))
    fin = np.isfinite(Rs).all((-1, -2)) & np.isfinite(r).all(-1)
    lam, V = np.linalg.eigh(np.where(fin[..., None, None], Rs, np.eye(R.shape[-1])))
    y = np.einsum("...ij,...i->...j", V, np.where(fin[..., None], r, 0.0))
    ok = fin[..., None] & (lam > min_redundancy)
    return np.where(ok, y * y / np.where(ok, lam, 1.0), np.nan), ok


def _empty(shape) -> np.ndarray:
    """A ring buffer's empty slots: -1e300 at even and +1e300 at odd positions (each distinct: a selection among many
    equal values is slow); the ring fills them in order, so a row's count says how many lie below its values."""
    out = np.empty(shape)
    n = shape[-1]
    lo, hi = np.arange(0, n, 2), np.arange(1, n, 2)
    out[..., lo] = -1e300 * (1.0 + 1e-6 * lo)  # distinct: a selection among many equal values is slow
    out[..., hi] = 1e300 * (1.0 + 1e-6 * hi)
    return out


class CameraNoiseEstimate:
    """Running per-camera, per-joint-group estimate of the ratio s of a camera's actual 2D error to the modelled one.

    Two levels, each the median of its last ``memory`` samples with ``prior`` pseudo-samples: the camera's ratio
    (all its keypoints; pseudo-samples of ratio 1, the model as configured) and each joint group's (its keypoints;
    pseudo-samples of the camera's ratio, so that a group seen little takes the camera's). memory (>= 1) samples
    per ring buffer, prior (>= 0) pseudo-samples; dof the samples' degrees of freedom (2: a camera's keypoints, q ~ s^2
    chi2_2 / 2; 1: a LiDAR's joints, one sample per well-determined direction, :func:`direction_samples`; 3: whole
    3-D residuals), which sets the pseudo-samples and the median over mean (chi2_dof / dof's). ``ratio(camera_id)`` (24,) multiplies the camera's modelled pixel
    std at each joint (1 for a camera never seen); ``update(camera_id, joints, q, used_ratio)`` adds one frame's
    samples.

    >>> est = CameraNoiseEstimate(memory=2000, prior=100)
    >>> rng = np.random.default_rng(0)
    >>> for _ in range(20):  # a camera whose keypoints err 1.8x the model, solved with the ratio estimated so far
    ...     j = rng.integers(0, 24, 200)
    ...     used = est.ratio("cam0")[j]
    ...     r = rng.normal(size=(200, 2)) * 1.8 / used[:, None]
    ...     est.update("cam0", j, (r * r).sum(-1) / 2.0, used)
    >>> float(est.camera_ratio("cam0")).__round__(1), bool(np.all(np.abs(est.ratio("cam0") - 1.8) < 0.2))
    (1.8, True)
    """

    def __init__(self, memory: int = 2000, prior: float = 100.0, max_cameras: int = MAX_CAMERAS, dof: int = 2):
        if not (int(memory) >= 1):
            raise FrameError(f"CameraNoiseEstimate: memory must be >= 1 samples, got {memory!r}")
        if not (np.isfinite(prior) and 0 <= prior <= 1e5):
            raise FrameError(f"CameraNoiseEstimate: prior must be in [0, 1e5] pseudo-samples, got {prior!r}")
        if not (int(max_cameras) >= 1):
            raise FrameError(f"CameraNoiseEstimate: max_cameras must be >= 1, got {max_cameras!r}")
        self.memory = int(memory)
        self.prior = float(prior)
        if dof not in (1, 2, 3):
            raise FrameError(f"CameraNoiseEstimate: dof must be 1, 2 (a camera's keypoints) or 3, got {dof!r}")
        self.max_cameras = int(max_cameras)
        self.dof = int(dof)
        self._median_over_mean = _median_over_mean(self.dof)
        self._unit = _prior_samples(self.prior, self.dof)  # pseudo-samples of ratio 1
        # a new camera's rows (1 + G, memory + prior): empty ring slots, then the pseudo-samples of ratio 1
        self._fresh = _empty((1 + NUM_JOINT_GROUPS, self.memory + len(self._unit)))
        self._fresh[:, self.memory:] = self._unit
        # all cameras' buffers in one array, one slot per camera (grown by doubling up to max_cameras): rows
        # (slots, 1 + G, memory + prior), row 0 the camera's, then each group's, each row's last ``prior`` columns
        # its pseudo-samples; ring positions and counts (slots, 1 + G); the current estimate (slots, 1 + G), the
        # camera's, then each group's
        self._slot: dict[str, int] = {}  # camera id -> slot, least recently updated first
        self._free: list[int] = []
        self._born: dict[str, int] = {}  # camera id -> when its slot was given (a count of slots given)
        self._given = 0
        self._rows = np.empty((0,) + self._fresh.shape)
        self._next = np.zeros((0, 1 + NUM_JOINT_GROUPS), np.int64)
        self._count = np.zeros((0, 1 + NUM_JOINT_GROUPS), np.int64)
        self._ratio = np.ones((0, 1 + NUM_JOINT_GROUPS))
        # per slot and row: the values (low, high) that bracketed its middle ranks at its last update, and how many
        # samples that update added (the next band's width); a fresh row has none (an empty band: a full selection)
        self._band = np.zeros((0, 1 + NUM_JOINT_GROUPS, 2))
        self._last_new = np.zeros((0, 1 + NUM_JOINT_GROUPS), np.int64)

    def cameras(self) -> list[str]:
        """The camera ids held, least recently updated first."""
        return list(self._slot)

    def forget(self, camera_id: str) -> None:
        """Drop a camera's samples (it left): if it comes back it starts again from the prior."""
        s = self._slot.pop(camera_id, None)
        self._born.pop(camera_id, None)
        if s is not None:
            self._free.append(s)

    def ratio(self, camera_id: str) -> np.ndarray:
        """(24,) the estimated std ratio of each joint's keypoint in this camera (1: never seen)."""
        s = self._slot.get(camera_id)
        return np.ones(NUM_JOINTS) if s is None else self._ratio[s, 1:][JOINT_GROUPS]

    def camera_ratio(self, camera_id: str) -> float:
        """The camera's estimated std ratio over all its keypoints (1: never seen)."""
        s = self._slot.get(camera_id)
        return 1.0 if s is None else float(self._ratio[s, 0])

    def samples(self, camera_id: str) -> np.ndarray:
        """(G,) samples held per joint group for this camera."""
        s = self._slot.get(camera_id)
        return np.zeros(NUM_JOINT_GROUPS, np.int64) if s is None else self._count[s, 1:].copy()

    def _medians(self, rows: np.ndarray, cnt: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """The median (...) of each row's samples and pseudo-samples (np.median's, the mean of the two middle
        ones of an even count), exactly: ranks among the row's empty slots known from its count. rows (...,
        memory + prior) (read only), cnt (...) their counts, cells (...) their places in the buffers (slot * (1 + G)
        + row), where each keeps the band of values that brackets its middle ranks for the next update
        (:func:`_select`)."""
        width = rows.shape[-1]
        lo = _low_slots(self.memory, cnt)  # empty slots below every value
        n = cnt + len(self._unit)  # values in each row
        # a row with no value (no sample, no pseudo-sample) has no median: its ranks are clipped into the row and
        # the caller discards it (one memory slot and no prior would otherwise rank past the row's end)
        k1, k2 = np.minimum(lo + (n - 1) // 2, width - 1), np.minimum(lo + n // 2, width - 1)
        # the band for the next update: 3 times the samples this update added (and 16) either side of the middle
        lo_b, hi_b = np.moveaxis(self._band.reshape(-1, 2)[cells], -1, 0)
        half = 3 * self._last_new.reshape(-1)[cells] + 16
        ks = np.stack([k1, k2, np.maximum(k1 - half, 0), np.minimum(k2 + half, width - 1)], axis=-1)
        val = _select(rows, ks, lo_b, hi_b)
        self._band.reshape(-1, 2)[cells] = val[..., 2:]
        return 0.5 * (val[..., 0] + val[..., 1])

    def _take_slot(self, camera_id: str) -> int:
        """The camera's slot, made the most recently updated; a new camera gets a fresh one (the least recently
        updated camera forgotten when ``max_cameras`` are held)."""
        s = self._slot.pop(camera_id, None)
        if s is None:
            while len(self._slot) >= self.max_cameras:  # bounded: ids come from outside (phones join and leave)
                self.forget(next(iter(self._slot)))
            if not self._free:  # grow: double the slots, at most max_cameras (a taken slot is set below)
                old = len(self._rows)
                new = min(self.max_cameras, max(4, 2 * old))
                for name in ("_rows", "_next", "_count", "_ratio", "_band", "_last_new"):
                    a = getattr(self, name)
                    setattr(self, name, np.concatenate([a, np.zeros((new - old,) + a.shape[1:], a.dtype)]))
                self._free.extend(range(new - 1, old - 1, -1))
            s = self._free.pop()
            self._rows[s] = self._fresh
            self._next[s] = 0
            self._count[s] = 0
            self._ratio[s] = 1.0  # the model's, until its first medians (the same update)
            self._band[s] = (np.inf, -np.inf)
            self._given += 1
            self._born[camera_id] = self._given
        self._slot[camera_id] = s  # the most recently updated last: the first is the one to evict
        return s

    def update(self, camera_id: str, joints: np.ndarray, q: np.ndarray, used_ratio: np.ndarray) -> None:
        """Add samples: joints (M,) SMPL indices, q (M,) variance-ratio samples in the units the frame was weighed
        with (:func:`variance_ratio_samples`; NaN skipped), used_ratio (M,) the std ratio the frame used at each."""
        j = np.asarray(joints, np.int64).reshape(-1)
        self.update_frame([camera_id], np.zeros(len(j), np.int64), j, q, used_ratio)

    def update_frame(self, camera_ids, camera: np.ndarray, joints: np.ndarray, q: np.ndarray,
                     used_ratio: np.ndarray) -> None:
        """Add one frame's samples of several cameras at once: camera (M,) each sample's index into camera_ids
        (C,), joints (M,) SMPL indices, q (M,) and used_ratio (M,) as in :meth:`update`. The same as calling
        :meth:`update` for each camera in the order of camera_ids with its samples (in their order), to the bit:
        one write into all cameras' buffers and two partitions (the cameras' rows, then all their groups')."""
        cam = np.asarray(camera, np.int64).reshape(-1)
        j = np.asarray(joints, np.int64).reshape(-1)
        v = np.asarray(q, float).reshape(-1) * np.asarray(used_ratio, float).reshape(-1) ** 2
        ok = np.isfinite(v)
        if not ok.any():
            return
        cam, j, v = cam[ok], j[ok], v[ok]
        seen = np.zeros(len(camera_ids), bool)
        seen[cam] = True
        slot_of = np.full(len(camera_ids), -1, np.int64)
        born = {}
        for k in np.flatnonzero(seen).tolist():  # in camera order, as one update each: the same cameras evicted
            slot_of[k] = self._take_slot(camera_ids[k])
            born[k] = self._born[camera_ids[k]]
        for k in born:  # samples given to a camera evicted later in the same frame are dropped with it
            if self._born.get(camera_ids[k]) != born[k]:
                slot_of[k] = -1
        live = slot_of[cam] >= 0
        cam, j, v = cam[live], j[live], v[live]
        if len(v) == 0:
            return
        m, G1, C = self.memory, 1 + NUM_JOINT_GROUPS, len(camera_ids)
        # every sample goes to its camera's row (0) and to its group's row, the newest ``memory`` of each kept; in
        # each (slot, row) the samples in camera order, then in their order (a stable sort)
        slot = slot_of[cam]
        row = np.concatenate([np.zeros(len(v), np.int64), 1 + JOINT_GROUPS[j]])
        key = (np.concatenate([slot, slot]) * G1 + row) * C + np.concatenate([cam, cam])
        order = np.argsort(key, kind="stable")
        cell = (key // C)[order]  # slot * (1 + G) + row, sorted
        val = np.concatenate([v, v])[order]
        cells, starts, n_cell = np.unique(cell, return_index=True, return_counts=True)
        which = np.repeat(np.arange(len(cells)), n_cell)
        rank = np.arange(len(cell)) - starts[which]  # the entry's place among its row's new ones
        keep = rank >= n_cell[which] - m
        cell, val, rank = cell[keep], val[keep], rank[keep] - np.maximum(n_cell[which[keep]] - m, 0)
        nxt, cnt = self._next.reshape(-1), self._count.reshape(-1)  # views, (slots * (1 + G),)
        self._rows.reshape(-1, self._rows.shape[-1])[cell, (nxt[cell] + rank) % m] = val
        n_new = np.minimum(n_cell, m)
        nxt[cells] = (nxt[cells] + n_new) % m
        cnt[cells] = np.minimum(m, cnt[cells] + n_new)
        self._last_new.reshape(-1)[cells] = n_new
        # the cameras' ratios (pseudo-samples of ratio 1), then each group's (pseudo-samples of the camera's ratio)
        s = np.unique(slot)  # (S,) the slots updated
        # their buffers: a view where they are the first S slots (the usual case: every camera sends every frame)
        held = self._rows[:len(s)] if s[-1] == len(s) - 1 else self._rows[s]
        c2 = self._medians(held[:, 0], self._count[s, 0], s * G1) / self._median_over_mean  # (S,)
        held[:, 1:, m:] = self._unit * c2[:, None, None]
        if held.base is not self._rows:  # a copy: the pseudo-samples kept in the buffers too
            self._rows[s, 1:, m:] = held[:, 1:, m:]
        cg = self._count[s, 1:]  # (S, G)
        g2 = np.repeat(c2[:, None], NUM_JOINT_GROUPS, axis=1)  # a group never seen: the camera's ratio
        seen = np.nonzero(cg > 0)  # (the medians of the others only)
        g2[seen] = self._medians(held[:, 1:][seen], cg[seen], s[seen[0]] * G1 + 1 + seen[1]) / self._median_over_mean
        self._ratio[s] = np.sqrt(np.concatenate([c2[:, None], g2], axis=1))


def _select(rows: np.ndarray, ks: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray) -> np.ndarray:
    """Each row's values (R, 4) at ranks ks (R, 4) of rows (R, N) (read only): the first two exactly
    (the row's order statistics), the last two (the band for the next update) as near their ranks as the band held.
    A row whose band [lo_b, hi_b] (R,) holds its first two ranks (fewer values below lo_b than the lower, more up to
    hi_b than the higher) sorts only the band's values: a frame replaces a few of a row's ``memory`` samples, so the
    band kept from its last update (:meth:`CameraNoiseEstimate._medians`) brackets the new middle; any other row
    (a new one, or a frame that moved the middle out of its band) is partitioned, one partition for all of them."""
    out = np.empty(ks.shape)
    low = rows < lo_b[..., None]
    below = np.count_nonzero(low, axis=-1)
    inb = (rows <= hi_b[..., None]) & ~low
    nb = np.count_nonzero(inb, axis=-1)
    ok = (below <= ks[..., :2].min(-1)) & (ks[..., :2].max(-1) < below + nb)
    if ok.any():
        r = np.nonzero(ok)
        nr = nb[r]
        inb &= ok[..., None]
        band = rows[inb]  # the rows' band values, row by row
        which = np.repeat(np.arange(len(nr)), nr)
        pad = np.full((len(nr), int(nr.max())), np.inf)
        pad[which, np.arange(len(band)) - (np.cumsum(nr) - nr)[which]] = band
        pad.sort(axis=1)
        kr = np.clip(ks[r], below[r][:, None], (below[r] + nr - 1)[:, None]) - below[r][:, None]
        out[r] = np.take_along_axis(pad, kr, axis=1)
    if not ok.all():
        r = np.nonzero(~ok)
        part = rows[r]  # a copy (R', N)
        part.partition(np.unique(ks[r]), axis=1)
        out[r] = np.take_along_axis(part, ks[r], axis=1)
    return out


def _low_slots(m: int, cnt: np.ndarray) -> np.ndarray:
    """How many of a ring's empty slots (positions cnt..m-1, of :func:`_empty`) hold the low sentinel (even positions)."""
    return (m + 1) // 2 - (cnt + 1) // 2


def _prior_samples(prior: float, dof: int = 2) -> np.ndarray:  # noqa: D401
    """``round(prior)`` pseudo-samples of ratio 1: the quantiles (k + 1/2) / n of chi2_dof / dof (d = 2: |N(0, I_2)|^2 / 2,
    exponential, in closed form)."""
    n = int(round(prior))
    if not n:
        return np.zeros(0)
    u = (np.arange(n) + 0.5) / n
    if dof == 2:
        return -np.log1p(-u)
    from scipy.stats import chi2

    return chi2.ppf(u, dof) / dof


def _median_over_mean(dof: int) -> float:
    """The median of chi2_dof / dof (its mean is 1): ln 2 at dof = 2."""
    if dof == 2:
        return _MEDIAN_OVER_MEAN
    from scipy.stats import chi2

    return float(chi2.median(dof) / dof)


__all__ = ["CameraNoiseEstimate", "JOINT_GROUPS", "MAX_CAMERAS", "MIN_REDUNDANCY", "NUM_JOINT_GROUPS", "direction_samples", "variance_ratio_samples"]
