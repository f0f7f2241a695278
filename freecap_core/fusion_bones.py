"""Per-track bone lengths of the fuser, estimated online (``docs/fusion.md``, "Bone lengths").

Each frame adds, per bone, a de-biased squared-length sample of the data-only estimate; the
held length is the square root of the window mean, pooled with the mirror bone and blended with
the template proportions at the person's height by precision. The sibling links (pelvis and
spine3 groups) follow from the bone lengths and the template's directions.
"""

from __future__ import annotations

import numpy as np

from .fusion_solve import LINKS
from .skeleton import NUM_BONES, SMPL_MIRROR, SMPL_PARENTS, TEMPLATE_BONE_DIRECTIONS, TEMPLATE_BONE_FRACTION

_MIRROR_BONE = SMPL_MIRROR[1:] - 1
#: Long bones (thighs, shins, upper arms, forearms) that set a person's height estimate.
_HEIGHT_BONES = np.array([3, 4, 6, 7, 17, 18, 19, 20], dtype=np.int64)


def _sibling_lengths(bones: np.ndarray) -> np.ndarray:
    """Lengths of the sibling links (LINKS[23:]) implied by bone lengths (..., 23) and the template directions."""
    sib = LINKS[NUM_BONES:]
    a = bones[..., sib[:, 0] - 1, None] * TEMPLATE_BONE_DIRECTIONS[sib[:, 0] - 1]
    b = bones[..., sib[:, 1] - 1, None] * TEMPLATE_BONE_DIRECTIONS[sib[:, 1] - 1]
    return np.linalg.norm(a - b, axis=-1)


def template_link_lengths(height_m: float = 1.7) -> np.ndarray:
    """The link lengths (NL,) metres (the 23 bones, then the sibling links) of the template at ``height_m``:
    a new track's links until it has its own estimate (held loosely: people's builds differ)."""
    bones = float(height_m) * TEMPLATE_BONE_FRACTION
    return np.concatenate([bones, _sibling_lengths(bones)])


def nanmedian(a: np.ndarray, axis: int) -> np.ndarray:
    """np.nanmedian along ``axis`` by one sort (NaN sorts last), without its masked-array path; NaN where all NaN.

    The array is sorted as contiguous rows (the axis last) and each row's middle entries are read by one flat
    index: the value is np.nanmedian's (the middle entry of the finite ones, or the mean of the middle two)."""
    a = np.moveaxis(np.asarray(a, dtype=float), axis, -1)
    shape, width = a.shape[:-1], a.shape[-1]
    if width == 0 or a.size == 0:
        return np.full(shape, np.nan)
    srt = np.sort(a.reshape(-1, width), axis=-1)  # (rows, width), C order: each row's sort is contiguous
    n = width - np.count_nonzero(np.isnan(srt), axis=-1)
    rows = np.arange(len(srt))
    lo = srt[rows, np.maximum((n - 1) // 2, 0)]
    hi = srt[rows, np.minimum(np.maximum(n // 2, 0), width - 1)]
    return np.where(n > 0, 0.5 * (lo + hi), np.nan).reshape(shape)


class BoneSampleWindow:
    """The last ``window`` bone-length samples of one track, kept in one running array.

    ``samples`` (window, 23, 2): per bone, (de-biased squared length m^2, joint-pair variance m^2),
    NaN where there is no sample (rows not yet filled, bones not observed). Rows fill in order and
    then wrap around (the oldest is overwritten); the statistics over the window do not depend on
    the order, so nothing is ever re-stacked.
    """

    def __init__(self, window: int):
        if window < 1:
            raise ValueError(f"window: must be >= 1, got {window}")
        self.samples = np.full((int(window), NUM_BONES, 2), np.nan)
        self._count = 0

    def __len__(self) -> int:
        return min(self._count, len(self.samples))

    def append(self, sample: np.ndarray) -> None:
        """Add one frame's samples (23, 2), replacing the oldest when the window is full."""
        self.samples[self._count % len(self.samples)] = sample
        self._count += 1


#: The population's height (m) and its std (m) that a track's height estimate is blended with: the template's
#: 1.7 m at ``FusionConfig.bone_population_frac`` (7 %, the spread of adults' heights).
POPULATION_HEIGHT_M: tuple[float, float] = (1.7, 0.07 * 1.7)


def update_track_bones(tracks, x, cov, *, min_samples: int, prior_frac: float,
                       population_height_m: tuple[float, float] | None = POPULATION_HEIGHT_M) -> None:
    """Add bone-length samples from the data-only estimate; update each track's link lengths.

    tracks: objects with ``bone_samples`` (a :class:`BoneSampleWindow`) and ``bone_lengths``
    (set here: (NL,) metres, the 23 bones then the sibling links); x (P, 24, 3) metres; cov
    (P, 24, 3, 3) m^2, the joints' covariance.

    A sample is the squared length |d|^2 with the joints' covariance trace subtracted
    (E|d|^2 = l^2 + tr(cov_a + cov_b) for unbiased joints). Per bone: the square root of the
    mean of the history's samples after dropping gross outliers (beyond 4x the median),
    averaged with its mirror bone (left/right builds are symmetric), then shrunk towards
    the template proportions at the person's estimated height in proportion to the two
    precisions (``prior_frac``). The sibling links follow from the bone lengths and the
    template's directions, so the rigid groups are always geometrically consistent.

    The height is itself an estimate from the track's few samples: the median of the long bones' ratios to the
    template, its variance that of the median of their ratios (each bone's length variance over its fraction^2),
    blended by precision with ``population_height_m`` (mean, std; None: the samples' height alone, as before); a
    long bone whose de-biased squared length is floored (its samples do not rise above their variance) is left out
    of the height. A
    young, occluded track's samples (joint-pair variances near the 0.05 m^2 gate, their squared lengths minus those
    variances at or below zero, floored at 0.3 of their raw length) gave heights of 0.6 m, and the prior's proportions at that height held a 0.6 m
    skeleton (ankles 0.6 m off LiDAR readings 0.12 m off); the population's height keeps such a track near 1.7 m
    until its samples say otherwise.
    """
    d = x[:, 1:] - x[:, SMPL_PARENTS[1:]]
    var = np.trace(cov, axis1=-2, axis2=-1)  # (P, 24)
    vd = var[:, 1:] + var[:, SMPL_PARENTS[1:]]
    n2 = np.sum(d * d, axis=-1)
    ok = vd < 0.05  # both joints observed (per-joint std below ~9 cm)
    sample = np.where(ok[..., None], np.stack([n2, vd], -1), np.nan)  # (P, 23, 2)
    for k, tr in enumerate(tracks):
        tr.bone_samples.append(sample[k])
    # every track's history at once, NaN where a track has fewer samples: (P, W, 23, 2)
    W = max(len(tr.bone_samples) for tr in tracks)
    hist = np.stack([tr.bone_samples.samples[:W] for tr in tracks])
    h2, hv = hist[..., 0], hist[..., 1]
    cnt = np.sum(np.isfinite(h2), axis=1)
    with np.errstate(all="ignore"):
        med = nanmedian(np.where(cnt[:, None] > 0, h2, 1.0), axis=1)  # (P, 23)
        keep = np.isfinite(h2) & (h2 <= 4.0 * med[:, None])
    n = keep.sum(1).astype(float)
    sq = np.sum(np.where(keep, h2 - hv, 0.0), 1)
    sv = np.sum(np.where(keep, hv, 0.0), 1)
    # symmetric builds: pool each bone's samples with its mirror's
    n_sym = n + n[:, _MIRROR_BONE]
    mean = (sq + sq[:, _MIRROR_BONE]) / np.maximum(n_sym, 1)
    med_sym = np.maximum(0.5 * (med + med[:, _MIRROR_BONE]), 1e-6)
    est = np.sqrt(np.maximum(mean, 0.09 * med_sym))
    have = n_sym >= min_samples
    hb = have[:, _HEIGHT_BONES]
    # height from the long bones, then the template proportions as a prior
    vbar = (sv + sv[:, _MIRROR_BONE]) / np.maximum(n_sym, 1)
    hh = hb
    if population_height_m is not None:
        # a bone whose samples' squared length does not rise above their variance (the floor binds) has no
        # length to give the height: the noise says nothing about it but "short"
        hh = hb & (mean > 0.09 * med_sym)[:, _HEIGHT_BONES]
    ratio = np.where(hh, est[:, _HEIGHT_BONES] / TEMPLATE_BONE_FRACTION[_HEIGHT_BONES], np.nan)
    h = nanmedian(ratio, axis=1)  # NaN for rows without any long bone yet
    if population_height_m is not None:
        h0, s0 = population_height_m
        # each long bone's length variance (0.5 vbar / n, as below) in height units; the median of k of them
        # about as precise as their mean (pi / 2 more variance, left out: a bound, not a fit)
        var_ratio = np.where(hh, 0.5 * vbar[:, _HEIGHT_BONES] / np.maximum(n_sym[:, _HEIGHT_BONES], 1)
                             / TEMPLATE_BONE_FRACTION[_HEIGHT_BONES] ** 2, np.inf)
        p_h = np.sum(1.0 / var_ratio, axis=1)  # (P,) 1/m^2; 0 without long bones
        h = (p_h * np.where(np.isfinite(h), h, 0.0) + h0 / s0**2) / (p_h + 1.0 / s0**2)  # h0 without long bones
    prior = np.where(np.isfinite(h), h, 1.7)[:, None] * TEMPLATE_BONE_FRACTION
    # precision-weighted blend: the estimate's variance ~ (mean joint-pair variance / 2) / n,
    # the prior's (bone_prior_frac * prior)^2 -- short, noisy bones lean on the prior
    p_data = n_sym / np.maximum(0.5 * vbar, 1e-8)
    p_prior = 1.0 / (prior_frac * prior) ** 2
    w = np.where(have, p_data / (p_data + p_prior), 0.0)
    bones = w * est + (1.0 - w) * prior
    links = np.concatenate([bones, _sibling_lengths(bones)], axis=1)
    for k, tr in enumerate(tracks):
        if np.any(hb[k]):
            tr.bone_lengths = links[k]



__all__ = ["update_track_bones", "nanmedian", "BoneSampleWindow", "template_link_lengths", "POPULATION_HEIGHT_M"]
