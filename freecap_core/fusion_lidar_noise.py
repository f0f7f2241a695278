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


def lidar_sigma(confidence, sigma_m: float, table=None, power: float = 1.5) -> np.ndarray:
    """Per-axis std (same shape as ``confidence``) metres of LiDAR joints; inf where confidence is 0.

    With ``table`` ((c_k, s_k), ...) from :func:`fit_lidar_noise_table`: ``sigma_m * s(c)``,
    interpolated linearly in c and held constant outside the bins; without: ``sigma_m / c^(power/2)``.
    """
    c = np.asarray(confidence, float)
    cs = np.maximum(c, 1e-12)
    if table is not None:
        tc, ts = np.array(table, float).T
        s = sigma_m * np.interp(cs, tc, ts)
    else:
        s = sigma_m / cs ** (power / 2)
    return np.where(c > 0, s, np.inf)


#: The table of the synthetic scenes' LiDAR person stand-in (``freecap_core.synthetic.detectors``), fitted on
#: the wide distribution's *train* split (``freecap bench accuracy --fit-lidar-noise 12``: 12 scenes of 10 s,
#: seeds 0-11); never on the presets that ``bench accuracy`` scores. Its occluded joints (confidence
#: 0.03-0.3) err 3.6x a confidence-0.96 joint whatever their confidence.
STAND_IN_NOISE_TABLE: tuple[tuple[float, float], ...] = (
    (0.04, 3.586), (0.0754, 3.586), (0.1251, 3.586), (0.1755, 3.586), (0.2251, 3.586), (0.2753, 3.586),
    (0.7876, 1.424), (0.8314, 1.339), (0.8748, 1.206), (0.9177, 1.088), (0.9627, 1.0))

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

__all__ = ["fit_lidar_noise_table", "fit_noise_correlation_time", "lidar_sigma", "STAND_IN_NOISE_TABLE",
           "STAND_IN_NOISE_CORRELATION_TIME_S"]
