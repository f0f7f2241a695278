"""Which LiDAR joints the camera can see: the depth order of the LiDAR people's bodies under a camera pose.

A LiDAR person standing behind another one, on the camera's ray, is hidden from the camera: the joints the nearer
body covers cannot be detected as theirs, and a detection there is the nearer person's (or of someone the LiDAR does
not report). Without a visibility model the tracked assignment compares a hidden person's projected joints with the
keypoints of whoever stands in front, which fit about as well as the right pair: of the 150 false matches on 20 wide
train seeds, 44 give a reported person's detection to another LiDAR person, 21 of them to one at least 3/4 hidden
behind reported people (docs/experiments/match-occlusion-2026-12-22.md).

:func:`hidden_joints` models every LiDAR person as capsules on its PCM joints (:data:`BODY_CAPSULES`: torso, head,
limbs; radii of an adult body, metres, times :data:`CAPSULE_SHRINK`) and marks a joint hidden when its projection lies
inside the projected capsule of another LiDAR person whose axis is at least ``depth_margin_m`` nearer to the camera at
that point. :func:`hidden_fraction` is a person's hidden share of its in-image joint weight. With
``tracking.occlusion_cost`` > 0 the tracked assignment (:meth:`~freecap_core.matching.PoseTracker.assign`) adds that
cost per unit hidden fraction to every pair of the person: a LiDAR person the camera should not see needs more evidence
to take a detection, and a detection no visible LiDAR person explains (someone the LiDAR does not report) stays
unmatched. Pure numpy, vectorised over the (occluded person, occluder) pairs whose image boxes overlap.

**How well it predicts what the camera sees** (`python docs/experiments/match_occlusion_study.py visibility
0,3,12,17,18`: wide train seeds, every 2nd camera frame, true camera pose, LiDAR people interpolated to the camera
time). The LiDAR's joints are noisy (5-10 cm at 10 m, more for joints the LiDAR itself does not see), so a joint near a
silhouette's edge is often put on the wrong side: of the joints the defaults call hidden, 11.9 % are detected at score
>= 0.5 (full-size capsules from every joint: 20 %, seeds 0, 3, 12). Per person it is informative: the share of LiDAR
people detected falls from 89 % (hidden fraction < 0.2) through 68 % (0.2-0.4), 53 % (0.4-0.5), 42 % (0.5-0.6) and
27 % (0.6-0.7) to 12 % (>= 0.7).
"""

from __future__ import annotations

import numpy as np

from ..geometry import project_pinhole_uv

#: Body capsules on the 15 PCM joints (bodypose.PCM_JOINT_NAMES): (joint a, joint b, radius m). Torso core mid-hip ->
#: mid-shoulder and its two sides, the head (a sphere on the ears' mean) and neck, upper and lower arms and legs.
#: Radii of an adult (shoulders ~0.4 m wide, head ~0.2 m): a body's projected silhouette, slightly inside it.
BODY_CAPSULES = np.array([
    (12, 13, 0.12), (0, 6, 0.08), (1, 7, 0.08),          # torso: core, left and right sides
    (14, 14, 0.10), (13, 14, 0.06),                      # head, neck
    (6, 8, 0.045), (7, 9, 0.045), (8, 10, 0.035), (9, 11, 0.035),  # arms
    (0, 2, 0.075), (1, 3, 0.075), (2, 4, 0.05), (3, 5, 0.05),      # legs
])
_CAP_A = BODY_CAPSULES[:, 0].astype(np.int64)
_CAP_B = BODY_CAPSULES[:, 1].astype(np.int64)
_CAP_R = BODY_CAPSULES[:, 2]
#: A joint is hidden behind a capsule whose axis is at least this much nearer to the camera there (m): about a body's
#: half depth (a person's own joints lie on its axis) plus the LiDAR joints' noise at 10 m (5-10 cm).
DEPTH_MARGIN_M = 0.25
MIN_DEPTH_M = 0.1  # points nearer to the camera than this (or behind it) are not projected
#: The capsules' radii are scaled by this: a joint counts as hidden only well inside the nearer body's silhouette, where
#: the LiDAR's joint noise does not put it on the wrong side (12 % of hidden joints detected, against 20 % at 1.0).
CAPSULE_SHRINK = 0.6
#: Only LiDAR joints of at least this weight build an occluder's capsules (a joint the LiDAR does not see itself has
#: 2x the noise and a weight of 0.03-0.3 in the stand-in; on real LiveHPS-class output the same low confidence).
OCCLUDER_MIN_WEIGHT = 0.5


def hidden_joints(X3: np.ndarray, w3: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray,
                  depth_margin_m: float = DEPTH_MARGIN_M, uv: tuple[np.ndarray, np.ndarray] | None = None,
                  shrink: float = CAPSULE_SHRINK, occluder_min_weight: float = OCCLUDER_MIN_WEIGHT) -> np.ndarray:
    """Which LiDAR joints are hidden from the camera behind another LiDAR person's body.

    X3 (P, J, 3) LiDAR PCM joints, m, world; w3 (P, J) their weights (a joint of weight 0 is neither tested nor part
    of a capsule); R (3, 3), t (3,) world -> camera; K (3, 3) px -> hidden (P, J) bool: the joint's projection lies
    inside the projected capsule (:data:`BODY_CAPSULES`, radius times ``shrink``, scaled by f / depth; built from joints
    of weight >= ``occluder_min_weight``) of another person, whose axis at the closest point is at least
    ``depth_margin_m`` nearer to the camera than the joint. Joints behind the camera are
    not marked (they are never matched anyway). People with no usable joint hide nothing. ``uv``: the joints'
    projections (u, v) (P, J) px under this pose when the caller has them (else they are computed).
    """
    X3 = np.asarray(X3, float)
    P, J = X3.shape[:2]
    hidden = np.zeros((P, J), bool)
    if P < 2:
        return hidden
    R = np.asarray(R, float)
    t = np.asarray(t, float)
    z = X3 @ R[2] + t[2]                                                    # (P, J) depth m
    if uv is None:
        u, v = project_pinhole_uv(X3, R[None], t[None], K)
        u, v = u[0], v[0]                                                   # (P, J) px
    else:
        u, v = uv
    ok = (np.asarray(w3) > 0) & (z > MIN_DEPTH_M) & np.isfinite(u) & np.isfinite(v)
    if ok.sum(1).max(initial=0) == 0:
        return hidden
    f = float(K[0, 0])
    # capsules of every person (P, S): endpoints px, depth m, radius px
    occ_ok = ok & (np.asarray(w3) >= occluder_min_weight)
    seg_ok = occ_ok[:, _CAP_A] & occ_ok[:, _CAP_B]
    za, zb = z[:, _CAP_A], z[:, _CAP_B]
    ua, va, ub, vb = u[:, _CAP_A], v[:, _CAP_A], u[:, _CAP_B], v[:, _CAP_B]
    with np.errstate(invalid="ignore", divide="ignore"):
        r_px = np.where(seg_ok, (shrink * _CAP_R)[None] * f / (0.5 * (za + zb)), 0.0)
    # image boxes (P, 2) of the capsules and of the joints, and each person's nearest capsule / farthest joint
    big = np.inf
    seg_lo_u = np.where(seg_ok, np.minimum(ua, ub) - r_px, big).min(1)
    seg_hi_u = np.where(seg_ok, np.maximum(ua, ub) + r_px, -big).max(1)
    seg_lo_v = np.where(seg_ok, np.minimum(va, vb) - r_px, big).min(1)
    seg_hi_v = np.where(seg_ok, np.maximum(va, vb) + r_px, -big).max(1)
    j_lo_u = np.where(ok, u, big).min(1)
    j_hi_u = np.where(ok, u, -big).max(1)
    j_lo_v = np.where(ok, v, big).min(1)
    j_hi_v = np.where(ok, v, -big).max(1)
    z_near = np.where(seg_ok, np.minimum(za, zb), big).min(1)               # occluder's nearest capsule
    z_far = np.where(ok, z, -big).max(1)                                    # occludee's farthest joint
    # candidate (occludee i, occluder j): boxes overlap, j nearer somewhere
    cand = ((j_lo_u[:, None] <= seg_hi_u[None]) & (seg_lo_u[None] <= j_hi_u[:, None])
            & (j_lo_v[:, None] <= seg_hi_v[None]) & (seg_lo_v[None] <= j_hi_v[:, None])
            & (z_near[None] < z_far[:, None] - depth_margin_m))
    np.fill_diagonal(cand, False)
    ii, jj = np.nonzero(cand)
    if len(ii) == 0:
        return hidden
    qx, qy, qz = u[ii][:, :, None], v[ii][:, :, None], z[ii][:, :, None]    # (M, J, 1)
    ax, ay = ua[jj][:, None, :], va[jj][:, None, :]                         # (M, 1, S)
    dx, dy = ub[jj][:, None, :] - ax, vb[jj][:, None, :] - ay
    den = np.maximum(dx * dx + dy * dy, 1e-12)
    with np.errstate(invalid="ignore"):
        s = np.clip(((qx - ax) * dx + (qy - ay) * dy) / den, 0.0, 1.0)     # (M, J, S) closest point on the axis
        d2 = (qx - ax - s * dx) ** 2 + (qy - ay - s * dy) ** 2
        zs = za[jj][:, None, :] + s * (zb[jj][:, None, :] - za[jj][:, None, :])
        rr = r_px[jj][:, None, :]
        hit = (seg_ok[jj][:, None, :] & (d2 < rr * rr) & (zs < qz - depth_margin_m)).any(-1) & ok[ii]  # (M, J)
    acc = np.zeros((P, J), np.int64)
    np.add.at(acc, ii, hit.astype(np.int64))
    return acc > 0


def hidden_fraction(hidden: np.ndarray, w3: np.ndarray, uv: tuple[np.ndarray, np.ndarray],
                    image_size: tuple[int, int]) -> np.ndarray:
    """Each LiDAR person's hidden share (P,) in [0, 1] of its joint weight inside the image: ``hidden`` (P, J) from
    :func:`hidden_joints`, ``w3`` (P, J) the joints' weights, ``uv`` (u, v) (P, J) their projections px, ``image_size``
    (width, height) px. 0 for a person with no weighted joint in the image (out of frame is not "hidden": it is never
    matched anyway, a detection needs keypoints)."""
    u, v = uv
    W, H = image_size
    with np.errstate(invalid="ignore"):
        inimg = (np.asarray(w3) > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    w = np.where(inimg, w3, 0.0)
    return (w * hidden).sum(1) / np.maximum(w.sum(1), 1e-12)


__all__ = ["BODY_CAPSULES", "CAPSULE_SHRINK", "DEPTH_MARGIN_M", "OCCLUDER_MIN_WEIGHT", "hidden_fraction", "hidden_joints"]
