"""Joint sets a LiDAR pose model may give, and their mapping onto SMPL-24 (the only place it is done).

FreeCap's 3D joints are SMPL-24 everywhere (``docs/conventions.md``). A LiDAR-side keypoint
source may give fewer: :func:`to_smpl24` maps
- ``"smpl24"``: the 24 SMPL joints in order (nothing to do);
- ``"coco17"``: COCO-17 keypoints; the 12 body joints that are SMPL joints (hips, knees,
  ankles, shoulders, elbows, wrists, :data:`~freecap_core.skeleton.COCO_TO_SMPL_DIRECT`) are
  copied, the five face points are dropped (SMPL has no face joint, and the head joint is not
  at any of them), and pelvis, spine, neck, collars, head, feet and hands are missing;
- a sequence of SMPL joint names (any subset, any order, no repeats): each to its slot.

A missing joint comes out NaN with confidence 0; the fuser then places it from the template
skeleton posed by the observed joints (``docs/fusion.md``).

>>> import numpy as np
>>> J, c = to_smpl24(np.ones((1, 2, 3)), np.ones((1, 2)), ("neck", "pelvis"))
>>> int(np.isfinite(J[0, :, 0]).sum()), float(c[0, 12]), float(c[0, 1])
(2, 1.0, 0.0)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .errors import FrameError
from .skeleton import COCO17_NAMES, COCO_TO_SMPL_DIRECT, NUM_JOINTS, SMPL_JOINT_INDEX, SMPL_JOINT_NAMES

#: Named joint sets (name -> the joint names in the order a source sends them).
JOINT_SETS: dict[str, tuple[str, ...]] = {"smpl24": SMPL_JOINT_NAMES, "coco17": COCO17_NAMES}


def smpl_slots(joint_set: str | Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(source index (M,), SMPL-24 slot (M,)) of the joints of ``joint_set`` that are SMPL joints.

    ``joint_set``: a name of :data:`JOINT_SETS` or a sequence of distinct SMPL-24 joint names.
    Raises :class:`FrameError` for an unknown set, an unknown or repeated name.
    """
    if isinstance(joint_set, str):
        if joint_set == "coco17":
            return COCO_TO_SMPL_DIRECT[:, 0].copy(), COCO_TO_SMPL_DIRECT[:, 1].copy()
        if joint_set == "smpl24":
            return np.arange(NUM_JOINTS), np.arange(NUM_JOINTS)
        raise FrameError(f"joint set {joint_set!r}: not one of {sorted(JOINT_SETS)} (or give a list of SMPL joint names)")
    names = [str(n) for n in joint_set]
    unknown = [n for n in names if n not in SMPL_JOINT_INDEX]
    if unknown:
        raise FrameError(f"joint names {unknown}: not SMPL-24 joints (names: {', '.join(SMPL_JOINT_NAMES)})")
    if len(set(names)) != len(names):
        raise FrameError(f"joint names {names}: a joint is named twice")
    if not 1 <= len(names) <= NUM_JOINTS:
        raise FrameError(f"joint names: expected 1-{NUM_JOINTS} names, got {len(names)}")
    return np.arange(len(names)), np.array([SMPL_JOINT_INDEX[n] for n in names], np.int64)


def joint_count(joint_set: str | Sequence[str]) -> int:
    """How many joints a source of ``joint_set`` sends per person."""
    return len(JOINT_SETS[joint_set]) if isinstance(joint_set, str) and joint_set in JOINT_SETS else len(
        smpl_slots(joint_set)[0])


def to_smpl24(joints: np.ndarray, confidence: np.ndarray, joint_set: str | Sequence[str]):
    """Joints (P, K, 3) and confidences (P, K) of ``joint_set`` -> SMPL-24 (P, 24, 3), (P, 24).

    Missing joints are NaN with confidence 0 (NaN in the input stays NaN, confidence 0).
    """
    src, dst = smpl_slots(joint_set)
    J = np.asarray(joints, float)
    c = np.asarray(confidence, float)
    K = joint_count(joint_set)
    if J.ndim != 3 or J.shape[1:] != (K, 3) or c.shape != J.shape[:2]:
        raise FrameError(f"joints {J.shape} / confidence {c.shape}: expected (P, {K}, 3) / (P, {K}) for joint set "
                         f"{joint_set if isinstance(joint_set, str) else list(joint_set)}")
    out = np.full((len(J), NUM_JOINTS, 3), np.nan)
    oc = np.zeros((len(J), NUM_JOINTS))
    out[:, dst] = J[:, src]
    oc[:, dst] = c[:, src]
    oc = np.where(np.all(np.isfinite(out), axis=-1), oc, 0.0)
    return out, oc


__all__ = ["JOINT_SETS", "to_smpl24", "smpl_slots", "joint_count"]
