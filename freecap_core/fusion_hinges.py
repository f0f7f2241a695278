"""How far the body's hinges bend: the joint-angle prior of the fuser (``docs/fusion.md``, "Hinges").

A knee, elbow, ankle or wrist bends within a range. With the two bone lengths held by the
fuser's links, a bend is a distance: the hinge's root and end joints (hip and ankle, shoulder and
wrist, knee and foot, elbow and hand) are ``hinge_distance(l1, l2, bend)`` apart, so a bend range
is a soft two-sided link, cheap and exact, in the fusion objective
(:class:`freecap_core.fusion_solve.FusionObjective`). What matters is where it contradicts the
evidence: a joint the LiDAR gives at 16 cm per axis (occluded) that folds a limb beyond its range
is pulled back into it; a well-observed joint (4.5 cm) of a pose inside the range feels nothing.

The range is a property of the motions, like the LiDAR noise table is of the pose model, so it is
measured: :func:`fit_hinge_limits` takes the bends of joints with known truth (a training split,
never the scored scenes), per hinge kind (left and right pooled), from the ``q``-th to the
``100 - q``-th percentile, widened by ``margin_deg``. ``STAND_IN_HINGE_LIMITS_DEG`` is the synthetic
motion library's (the wide train split); a deployment on real people should use
``ANATOMICAL_HINGE_LIMITS_DEG`` (or a fit on its own motion data): the synthetic elbows never bend
beyond 94 degrees, real ones do to about 145.
"""

from __future__ import annotations

import numpy as np

from .errors import FrameError
from .fusion_solve import HINGE_KINDS, hinge_bend

#: Hinge ranges (kind, least bend, largest bend) degrees (0 = straight) of the synthetic motion library,
#: fitted on the wide distribution's *train* split (``freecap bench accuracy --fit-hinge-limits 12``:
#: 12 scenes of 10 s, seeds 0-11; q = 0.1 %, margin 5 degrees); never on the presets that are scored.
#: All four kinds are fitted; the fuser's default (``FusionConfig.hinge_limits_deg``) uses the true hinges,
#: knees and elbows (:data:`STAND_IN_HINGE_LIMITS_DEG`): ankle and wrist are two-axis joints, and the synthetic
#: hand, rigid on the forearm (bends of 7-12 degrees), would tie the forearm's direction to the noisy hand.
STAND_IN_ALL_HINGE_LIMITS_DEG: tuple[tuple[str, float, float], ...] = (
    ("knee", 1.0, 139.7), ("elbow", 4.5, 98.5), ("ankle", 48.0, 107.6), ("wrist", 2.3, 17.3))
STAND_IN_HINGE_LIMITS_DEG: tuple[tuple[str, float, float], ...] = STAND_IN_ALL_HINGE_LIMITS_DEG[:2]
#: Broad anatomical ranges (degrees, adult active range of motion, rounded outwards), for real people.
ANATOMICAL_HINGE_LIMITS_DEG: tuple[tuple[str, float, float], ...] = (
    ("knee", 0.0, 150.0), ("elbow", 0.0, 150.0), ("ankle", 40.0, 140.0), ("wrist", 0.0, 90.0))


def fit_hinge_limits(joints, *, q: float = 0.1, margin_deg: float = 5.0,
                     min_count: int = 200) -> tuple[tuple[str, float, float], ...]:
    """The bend range of each hinge kind from true joints (..., 24, 3) metres (NaN rows skipped).

    Per kind (knee, elbow, ankle, wrist; left and right pooled): the ``q``-th and ``(100 - q)``-th
    percentiles of the bend (degrees, 0 = straight), widened by ``margin_deg`` and clipped to
    [0, 180]. Raises :class:`FrameError` when a kind has fewer than ``min_count`` finite bends.

    >>> x = np.zeros((300, 24, 3)); x[:, :, 2] = -np.arange(24)  # every chain straight down
    >>> fit_hinge_limits(x)[0]
    ('knee', 0.0, 5.0)
    """
    x = np.asarray(joints, float).reshape(-1, 24, 3)
    with np.errstate(invalid="ignore"):
        bend = np.degrees(hinge_bend(x))  # (N, 8)
    out = []
    for kind in dict.fromkeys(HINGE_KINDS):
        cols = [k for k, h in enumerate(HINGE_KINDS) if h == kind]
        v = bend[:, cols].reshape(-1)
        v = v[np.isfinite(v)]
        if len(v) < min_count:
            raise FrameError(f"fit_hinge_limits: {len(v)} finite {kind} bends, need at least {min_count}")
        lo, hi = np.percentile(v, [q, 100.0 - q])
        out.append((kind, round(float(max(lo - margin_deg, 0.0)), 1), round(float(min(hi + margin_deg, 180.0)), 1)))
    return tuple(out)


__all__ = ["fit_hinge_limits", "STAND_IN_HINGE_LIMITS_DEG", "STAND_IN_ALL_HINGE_LIMITS_DEG", "ANATOMICAL_HINGE_LIMITS_DEG"]
