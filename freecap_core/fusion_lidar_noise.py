"""How far a LiDAR pose model's joints are off, as a function of the confidence it reports.

The fuser weighs each LiDAR joint by its information ``1 / sigma(c)^2`` (``docs/fusion.md``). A
model's confidence is a score, not a calibrated variance: the stand-in's occluded joints, for
example, report 0.03-0.3 and all err about the same (3.3x a visible joint's error), so a power law
``sigma ~ c^-0.75`` trusts a joint at 0.03 30x less than one at 0.3 although both are as good, and
its neighbours then drag it (and it them) along the bone links. :func:`fit_lidar_noise_table`
measures the relation instead, from joints with known truth (a training split, never the scenes
that are scored): per confidence bin, the RMS per-axis error, made monotone (non-increasing in c)
by pooling adjacent violators, and expressed relative to the highest-confidence bin. The fuser then
uses ``sigma(c) = lidar_sigma_m * table(c)`` (linear interpolation between the bins' mean
confidences; ``FusionConfig.lidar_noise_table``): the scale stays the fuser's (it also absorbs the
temporally correlated part of the noise), the shape comes from the data. A new LiDAR model needs
its own table (``freecap bench accuracy --fit-lidar-noise N`` prints one).

A person the model sees little of is guessed worse on every joint, the visible ones included: the
person-level occlusion factor g (:func:`fit_lidar_noise`, fitted together with the table;
``FusionConfig.lidar_occlusion_factor``) multiplies each joint's std by a measured function of the
person's :func:`occluded_share` in that frame, one column for occluded and one for other joints.
"""

from __future__ import annotations

import numpy as np

from .errors import FrameError


def fit_lidar_noise_table(confidence, error_m, *, bins: int = 20, min_count: int = 200) -> tuple[tuple[float, float], ...]:
    """The relative per-axis error of LiDAR joints by confidence: ((c_k, s_k), ...) with c ascending.

    confidence (N,) in (0, 1] and error_m (N, 3) metres (joint - truth) of joints that were given
    (NaN rows are skipped). Bins are ``bins`` equal widths of [0, 1]; a bin with fewer than
    ``min_count`` joints is left out (interpolation bridges it); c_k is the bin's mean
    confidence and s_k its RMS per-axis error after pooling adjacent violators (non-increasing in c),
    divided by the last (most confident) bin's, so s = 1 at the top. Raises :class:`FrameError`
    with fewer than ``min_count`` usable joints.

    >>> rng = np.random.default_rng(0)
    >>> c = rng.uniform(0.05, 1.0, 4000)
    >>> e = rng.normal(size=(4000, 3)) * np.where(c < 0.4, 0.12, 0.04)[:, None]
    >>> t = fit_lidar_noise_table(c, e, bins=5)
    >>> [round(s, 1) for _, s in t]
    [3.1, 3.1, 1.0, 1.0, 1.0]
    """
    c = np.asarray(confidence, float).reshape(-1)
    e = np.asarray(error_m, float).reshape(-1, 3)
    if len(c) != len(e):
        raise FrameError(f"confidence ({len(c)},) and error_m ({len(e)}, 3): different lengths")
    ok = np.isfinite(c) & (c > 0) & np.all(np.isfinite(e), axis=-1)
    c, e2 = c[ok], np.sum(e[ok] ** 2, axis=-1) / 3.0
    if len(c) < min_count:
        raise FrameError(f"fit_lidar_noise_table: {len(c)} usable joints, need at least {min_count}")
    edges = np.linspace(0.0, 1.0, bins + 1)
    k_of = np.clip(np.searchsorted(edges, c, side="right") - 1, 0, bins - 1)
    groups = [np.nonzero(k_of == k)[0] for k in range(bins)]
    groups = [g for g in groups if len(g) >= min_count]  # sparse bins say nothing: left out
    nb = len(groups)
    cm = [float(c[g].mean()) for g in groups]
    ms = [float(e2[g].mean()) for g in groups]
    n = [len(g) for g in groups]
    # pool adjacent violators: mean squared error non-increasing in confidence
    blocks = [[ms[k], n[k], [k]] for k in range(nb)]
    merged = True
    while merged:
        merged = False
        for k in range(len(blocks) - 1):
            if blocks[k][0] < blocks[k + 1][0]:
                a, b = blocks[k], blocks[k + 1]
                blocks[k] = [(a[0] * a[1] + b[0] * b[1]) / (a[1] + b[1]), a[1] + b[1], a[2] + b[2]]
                del blocks[k + 1]
                merged = True
                break
    rms = np.empty(nb)
    for m, _, ks in blocks:
        rms[ks] = np.sqrt(m)
    rel = rms / max(rms[-1], 1e-12)
    return tuple((round(cm[k], 4), round(float(rel[k]), 3)) for k in range(nb))


def lidar_sigma(confidence, sigma_m: float, table=None, power: float = 1.5, occlusion=None,
                low_confidence: float = 0.3) -> np.ndarray:
    """Per-axis std (same shape as ``confidence``) metres of LiDAR joints; inf where confidence is 0.

    With ``table`` ((c_k, s_k), ...) from :func:`fit_lidar_noise_table`: ``sigma_m * s(c)``,
    interpolated linearly in c and held constant outside the bins; without: ``sigma_m / c^(power/2)``.
    With ``occlusion`` (the factor of :func:`fit_lidar_noise`; ``confidence`` then (..., J), one person's
    joints last), times the person-level :func:`occlusion_factor`.
    """
    c = np.asarray(confidence, float)
    cs = np.maximum(c, 1e-12)
    if table is not None:
        tc, ts = np.array(table, float).T
        s = sigma_m * np.interp(cs, tc, ts)
    else:
        s = sigma_m / cs ** (power / 2)
    if occlusion is not None:
        s = s * occlusion_factor(c, occlusion, low_confidence)
    return np.where(c > 0, s, np.inf)


#: Below this confidence a LiDAR joint counts as occluded for the person-level occlusion share.
LOW_CONFIDENCE = 0.3


def occluded_share(confidence, low_confidence: float = LOW_CONFIDENCE) -> np.ndarray:
    """The share (..., ) of a person's given joints (confidence (..., J) > 0) below ``low_confidence``:
    how occluded the person is in that frame, from what the model reports (0 where nothing is given)."""
    c = np.asarray(confidence, float)
    given = c > 0
    n = given.sum(-1)
    return np.where(n > 0, np.sum(given & (c < low_confidence), -1) / np.maximum(n, 1), 0.0)


def occlusion_factor(confidence, factor, low_confidence: float = LOW_CONFIDENCE) -> np.ndarray:
    """The person-level multiplier (..., J) of each joint's std (``confidence`` (..., J)) from ``factor``
    ((o_k, g_visible_k, g_occluded_k), ...) of :func:`fit_lidar_noise`: interpolated linearly in the
    person's :func:`occluded_share` o, the occluded column for joints below ``low_confidence``; 1 without
    ``factor``."""
    c = np.asarray(confidence, float)
    if factor is None:
        return np.ones(c.shape)
    o = occluded_share(c, low_confidence)[..., None]
    to, gv, go = np.array(factor, float).T
    return np.where(c < low_confidence, np.interp(o, to, go), np.interp(o, to, gv))


def _pav(values, counts, increasing: bool):
    """Pool adjacent violators: the weighted-mean blocks of ``values`` made monotone (non-decreasing when
    ``increasing``, else non-increasing); returns the pooled value per entry."""
    blocks = [[float(v), float(n), [k]] for k, (v, n) in enumerate(zip(values, counts))]
    merged = True
    while merged:
        merged = False
        for k in range(len(blocks) - 1):
            if (blocks[k][0] > blocks[k + 1][0]) if increasing else (blocks[k][0] < blocks[k + 1][0]):
                a, b = blocks[k], blocks[k + 1]
                blocks[k] = [(a[0] * a[1] + b[0] * b[1]) / (a[1] + b[1]), a[1] + b[1], a[2] + b[2]]
                del blocks[k + 1]
                merged = True
                break
    out = np.empty(len(values))
    for m, _, ks in blocks:
        out[ks] = m
    return out


def fit_lidar_noise(confidence, error_m, *, bins: int = 20, share_bins: int = 8, min_count: int = 200,
                    low_confidence: float = LOW_CONFIDENCE, iterations: int = 4):
    """The confidence table and the person-level occlusion factor of a LiDAR pose model, fitted together.

    confidence (N, J) and error_m (N, J, 3) metres: N person-frames of J joints (confidence 0 / NaN error:
    not given). The model is ``sigma = sigma_m * s(c) * g(o, c < low_confidence)``: s the confidence table
    (:func:`fit_lidar_noise_table`), g a multiplier in the person's :func:`occluded_share` o, one column
    for joints below ``low_confidence`` and one for the others, each the RMS of the table-normalised error
    in ``share_bins`` equal bins of [0, 1] (bins of fewer than ``min_count`` joints left out), made
    non-decreasing in o. The two are fitted alternately (``iterations`` rounds, s on errors divided by g,
    g on errors divided by s); g is scaled so that its mean square over all the given joints is 1 (the
    table's scale, sigma_m, keeps its meaning for the average person). Returns (table, factor) with factor
    ((o_k, g_visible_k, g_occluded_k), ...); a column with no usable bin is 1.

    >>> rng = np.random.default_rng(0)
    >>> c = np.where(rng.random((3000, 24)) < rng.uniform(0, 0.8, (3000, 1)), 0.1, 0.9)
    >>> o = occluded_share(c)[:, None, None]
    >>> e = rng.normal(size=(3000, 24, 3)) * np.where(c < 0.3, 0.12, 0.04)[..., None] * (1 + o)
    >>> table, factor = fit_lidar_noise(c, e, share_bins=4)
    >>> [(o_k, round(gv / factor[0][1], 1)) for o_k, gv, _ in factor]
    [(0.1027, 1.0), (0.352, 1.2), (0.6004, 1.4), (0.8007, 1.6)]
    """
    c = np.asarray(confidence, float)
    e = np.asarray(error_m, float)
    if c.ndim != 2 or e.shape != c.shape + (3,):
        raise FrameError(f"fit_lidar_noise: confidence (N, J) and error_m (N, J, 3), got {c.shape} and {e.shape}")
    o = np.broadcast_to(occluded_share(np.nan_to_num(c), low_confidence)[:, None], c.shape)
    ok = np.isfinite(c) & (c > 0) & np.all(np.isfinite(e), -1)
    c, o, e = c[ok], o[ok], e[ok]
    if len(c) < min_count:
        raise FrameError(f"fit_lidar_noise: {len(c)} usable joints, need at least {min_count}")
    e2 = np.sum(e**2, -1) / 3.0
    low = c < low_confidence  # the occluded class
    edges = np.linspace(0.0, 1.0, share_bins + 1)
    k_of = np.clip(np.searchsorted(edges, o, side="right") - 1, 0, share_bins - 1)
    g = np.ones(len(c))  # each joint's current factor
    for _ in range(iterations):
        table = fit_lidar_noise_table(c, e / g[:, None], bins=bins, min_count=min_count)
        r2 = e2 / lidar_sigma(c, 1.0, table) ** 2
        cols = []
        for cls in (~low, low):
            ks = [k for k in range(share_bins) if np.sum(cls & (k_of == k)) >= min_count]
            ms = [float(r2[cls & (k_of == k)].mean()) for k in ks]
            ns = [int(np.sum(cls & (k_of == k))) for k in ks]
            cols.append(dict(zip(ks, np.sqrt(_pav(ms, ns, increasing=True)))) if ks else {})
        used = sorted(set(cols[0]) | set(cols[1]))
        if not used:
            raise FrameError("fit_lidar_noise: no occlusion-share bin has enough joints")
        # o_k: the bin's mean share over both classes; a column missing a bin interpolates its neighbours
        share_k = [float(o[k_of == k].mean()) for k in used]
        gcols = []
        for col in cols:
            if col:
                xs = [share_k[used.index(k)] for k in sorted(col)]
                gcols.append(np.interp(share_k, xs, [col[k] for k in sorted(col)]))
            else:
                gcols.append(np.ones(len(used)))
        g = np.where(low, np.interp(o, share_k, gcols[1]), np.interp(o, share_k, gcols[0]))
        scale = np.sqrt(np.mean(g**2))
        g = g / scale
        factor = tuple((round(a, 4), round(float(b / scale), 3), round(float(d / scale), 3))
                       for a, b, d in zip(share_k, gcols[0], gcols[1]))
    table = fit_lidar_noise_table(c, e / g[:, None], bins=bins, min_count=min_count)
    return table, factor


#: The table of the synthetic scenes' LiDAR person stand-in (``freecap_core.synthetic.detectors``), fitted on
#: the wide distribution's *train* split together with :data:`STAND_IN_OCCLUSION_FACTOR`
#: (``freecap bench accuracy --fit-lidar-noise 12``: 12 scenes of 10 s, seeds 0-11); never on the presets that
#: ``bench accuracy`` scores nor on the validation split. Its occluded joints (confidence 0.03-0.3) err 3.4x a
#: confidence-0.96 joint whatever their confidence.
STAND_IN_NOISE_TABLE: tuple[tuple[float, float], ...] = (
    (0.04, 3.431), (0.0754, 3.431), (0.1251, 3.431), (0.1755, 3.431), (0.2251, 3.431), (0.2753, 3.431),
    (0.7876, 1.337), (0.8314, 1.269), (0.8748, 1.161), (0.9177, 1.071), (0.9627, 1.0))

#: The stand-in's person-level occlusion factor ((o, g_visible, g_occluded), ...), fitted with the table above
#: (same command, same train scenes): a visible joint of a person with 75 % of its joints occluded errs 1.74x
#: one of a fully visible person, an occluded joint 1.30x.
STAND_IN_OCCLUSION_FACTOR: tuple[tuple[float, float, float], ...] = (
    (0.0051, 0.947, 0.842), (0.1633, 1.045, 0.884), (0.2857, 1.129, 0.914), (0.4184, 1.27, 0.942),
    (0.5466, 1.433, 0.999), (0.6675, 1.563, 1.062), (0.75, 1.652, 1.097))


def fit_noise_correlation_time(error_m, period_s: float) -> float:
    """How long (s) a LiDAR pose model's joint errors stay correlated from frame to frame: the e-folding
    time ``tau`` of an exponential correlation ``exp(-dt / tau)``, from the lag-one correlation rho of the
    errors ``error_m`` (F, ..., 3) metres (frames first, at ``period_s`` seconds; NaN where not given):
    ``tau = period_s / ln(1 / rho)`` (0 when rho <= 0). The fixed-lag smoother needs it: two frames
    that err the same way are less evidence than two that err independently.

    >>> rng = np.random.default_rng(0)
    >>> e = np.empty((400, 50, 3)); e[0] = rng.normal(size=(50, 3))
    >>> for f in range(1, 400): e[f] = 0.6 * e[f - 1] + 0.8 * rng.normal(size=(50, 3))
    >>> round(fit_noise_correlation_time(e, 0.1), 2)
    0.2
    """
    e = np.asarray(error_m, float)
    a, b = e[1:].reshape(-1, 3), e[:-1].reshape(-1, 3)
    ok = np.all(np.isfinite(a), -1) & np.all(np.isfinite(b), -1)
    if ok.sum() < 10:
        raise FrameError(f"fit_noise_correlation_time: {int(ok.sum())} consecutive pairs, need at least 10")
    a, b = a[ok] - a[ok].mean(0), b[ok] - b[ok].mean(0)
    rho = float(np.sum(a * b) / np.sqrt(np.sum(a * a) * np.sum(b * b)))
    return float(period_s / np.log(1.0 / rho)) if 0.0 < rho < 1.0 else 0.0


#: The synthetic LiDAR stand-in's error correlation time (s), fitted on the wide distribution's train split
#: (``freecap bench accuracy --fit-lidar-noise 12``: lag-one correlation 0.60 at 10 Hz, visible and
#: occluded joints alike, 0.36 and 0.22 at lags two and three, i.e. exponential).
STAND_IN_NOISE_CORRELATION_TIME_S = 0.194

__all__ = ["fit_lidar_noise", "fit_lidar_noise_table", "fit_noise_correlation_time", "lidar_sigma", "occluded_share",
           "occlusion_factor", "LOW_CONFIDENCE", "STAND_IN_NOISE_TABLE", "STAND_IN_NOISE_CORRELATION_TIME_S",
           "STAND_IN_OCCLUSION_FACTOR"]
