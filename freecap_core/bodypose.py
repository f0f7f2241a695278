"""Viewpoint-invariant body-pose similarity between LiDAR people (3D) and camera people (2D).

The paper compares a LiDAR-side body pose (LiveHPS) with a camera-side body pose from a
monocular network (WHAM) by cosine similarity. FreeCap's default needs no learned weights:

**Best-view weak-perspective similarity** (:class:`OrthoViewSimilarity`). A person seen from
5-20 m is well described by a weak-perspective camera: the 2D keypoints are, up to noise, an
orthographic projection of the 3D joints along the viewing direction, followed by an in-image
rotation, a scale and a shift. So for a LiDAR person ``X`` (J, 3) and a camera person ``x``
(J, 2) the similarity is

    sim(X, x) = max over viewing directions v of  max over 2D similarity S of  1 - |S(P_v X) - x|^2 / |x - mean x|^2

where ``P_v`` projects orthographically along ``v``. The inner maximum over S (rotation, scale,
shift, no reflection) has a closed form: with the weighted, centred point sets ``A = P_v X`` and
``B = x``, ``a = sum A.B``, ``b = sum A x B``, it equals ``(a^2 + b^2) / (|A|^2 |B|^2)`` -- the
squared cosine of the best 2D alignment, in [0, 1]. The outer maximum runs over a fixed
Fibonacci set of directions on the whole sphere (front and back views differ: their
projections are mirror images, and reflections are not allowed). The result is invariant to
the camera's position, orientation (including roll), distance and focal length, and sensitive
to the body's articulation -- which is exactly what cross-sensor matching needs. Everything is
vectorised over (LiDAR person, camera person, view, joint).

A learned camera-side model can replace it: anything with the :class:`CameraBodyPose`
interface that lifts 2D keypoints to root-relative 3D joints; :class:`LiftedSimilarity` then
compares them with the LiDAR joints after the best 3D rotation (Kabsch), again viewpoint
invariant.

Joint set used by the matcher (15 points, :data:`PCM_JOINT_NAMES`): the 12 COCO keypoints that
are SMPL joints (shoulders, elbows, wrists, hips, knees, ankles), mid-hip, mid-shoulder and the
head. Mid-hip and mid-shoulder are built the same way on both sides (means of the two hips /
shoulders), so they correspond exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from .skeleton import COCO_TO_SMPL_DIRECT, SMPL_JOINT_INDEX

PCM_JOINT_NAMES: tuple[str, ...] = (
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "mid_hip", "mid_shoulder", "head",
)
NUM_PCM = len(PCM_JOINT_NAMES)
#: Left/right mirror of the PCM joints.
PCM_MIRROR = np.array([1, 0, 3, 2, 5, 4, 7, 6, 9, 8, 11, 10, 12, 13, 14], dtype=np.int64)

_SMPL_DIRECT = COCO_TO_SMPL_DIRECT[:, 1]
_COCO_DIRECT = COCO_TO_SMPL_DIRECT[:, 0]
# (15, 17): PCM points as combinations of COCO keypoints (direct ones, mid-hip, mid-shoulder, ears' mean)
_COCO_TO_PCM = np.zeros((NUM_PCM, 17))
_COCO_TO_PCM[np.arange(12), _COCO_DIRECT] = 1.0
_COCO_TO_PCM[12, [11, 12]] = 0.5
_COCO_TO_PCM[13, [5, 6]] = 0.5
_COCO_TO_PCM[14, [3, 4]] = 0.5
_SMPL_HIPS = np.array([SMPL_JOINT_INDEX["left_hip"], SMPL_JOINT_INDEX["right_hip"]])
_SMPL_SHOULDERS = np.array([SMPL_JOINT_INDEX["left_shoulder"], SMPL_JOINT_INDEX["right_shoulder"]])
_SMPL_HEAD = SMPL_JOINT_INDEX["head"]


def lidar_pcm_joints(joints: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SMPL-24 joints (..., 24, 3) metres and confidence (..., 24) -> PCM joints (..., 15, 3), (..., 15)."""
    J = np.asarray(joints, float)
    C = np.asarray(confidence, float)
    out = np.empty(J.shape[:-2] + (NUM_PCM, 3))
    w = np.empty(C.shape[:-1] + (NUM_PCM,))
    out[..., :12, :] = J[..., _SMPL_DIRECT, :]
    w[..., :12] = C[..., _SMPL_DIRECT]
    out[..., 12, :] = J[..., _SMPL_HIPS, :].mean(-2)
    w[..., 12] = C[..., _SMPL_HIPS].min(-1)
    out[..., 13, :] = J[..., _SMPL_SHOULDERS, :].mean(-2)
    w[..., 13] = C[..., _SMPL_SHOULDERS].min(-1)
    out[..., 14, :] = J[..., _SMPL_HEAD, :]
    w[..., 14] = C[..., _SMPL_HEAD]
    return out, w


def camera_pcm_keypoints(keypoints: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COCO-17 keypoints (..., 17, 2) px and scores (..., 17) -> PCM keypoints (..., 15, 2), weights (..., 15).

    NaN keypoints get weight 0 (and coordinates 0, so sums stay finite). The head is the mean of
    the ears when both are seen, else the nose at half weight (it sits ~6% of body height in
    front of the head joint).
    """
    kp = np.asarray(keypoints, float)
    sc = np.asarray(scores, float)
    bad = ~np.isfinite(kp).all(-1)
    sc = np.where(bad, 0.0, sc)
    kp = np.where(bad[..., None], 0.0, kp)
    # every PCM point is a fixed combination of COCO points (weights 1 and 0.5: exact in floating point),
    # one matmul; the head row is the ears' mean, replaced by the nose where the ears are not seen
    out = _COCO_TO_PCM @ kp
    w = np.empty(sc.shape[:-1] + (NUM_PCM,))
    w[..., :12] = sc[..., _COCO_DIRECT]
    w[..., 12] = np.minimum(sc[..., 11], sc[..., 12])
    w[..., 13] = np.minimum(sc[..., 5], sc[..., 6])
    ears = np.minimum(sc[..., 3], sc[..., 4])
    use_ears = ears >= 0.5 * sc[..., 0]
    if not use_ears.all():
        out[..., 14, :] = np.where(use_ears[..., None], out[..., 14, :], kp[..., 0, :])
    w[..., 14] = np.where(use_ears, ears, 0.5 * sc[..., 0])
    return out, w


def fibonacci_directions(n: int) -> np.ndarray:
    """n roughly uniform unit vectors (n, 3) on the sphere."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (1.0 + 5 ** 0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def view_projections(n: int) -> np.ndarray:
    """(n, 2, 3) orthographic projections: rows are the image axes for a view along each direction."""
    d = fibonacci_directions(n)
    ref = np.where(np.abs(d[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    x = np.cross(ref, d)
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(d, x)
    return np.stack([x, y], axis=1)


@runtime_checkable
class CameraBodyPose(Protocol):
    """A camera-side body-pose estimator (e.g. a monocular 3D lifter).

    ``lift(keypoints (D, 15, 2) px, weights (D, 15), K (3, 3), image_size)`` returns
    root-relative 3D PCM joints (D, 15, 3) in any per-person frame (metres or unitless), or
    None to fall back on the weak-perspective default.
    """

    def lift(self, keypoints: np.ndarray, weights: np.ndarray, K: np.ndarray, image_size) -> np.ndarray | None: ...


@dataclass(frozen=True)
class OrthoViewSimilarity:
    """Best-view weak-perspective similarity (module docstring). ``num_views`` directions on the sphere;
    ``min_joints`` jointly weighted joints needed for a meaningful score (else similarity 0)."""

    num_views: int = 96
    min_joints: int = 6

    def __post_init__(self):
        object.__setattr__(self, "_proj", view_projections(int(self.num_views)))

    def similarity(self, X3: np.ndarray, w3: np.ndarray, x2: np.ndarray, w2: np.ndarray) -> np.ndarray:
        """LiDAR PCM joints X3 (P, J, 3), weights w3 (P, J); camera keypoints x2 (D, J, 2), weights w2 (D, J)
        -> similarity (P, D) in [0, 1] (1 = identical up to viewpoint and 2D similarity)."""
        X3 = np.nan_to_num(np.asarray(X3, float))
        x2 = np.nan_to_num(np.asarray(x2, float))
        P, D = len(X3), len(x2)
        if P == 0 or D == 0:
            return np.zeros((P, D))
        # centre each LiDAR person on its own weighted mean first: numerically kinder, exact later
        X3 = X3 - (w3[..., None] * X3).sum(1, keepdims=True) / np.maximum(w3.sum(1), 1e-9)[:, None, None]
        x2 = x2 - (w2[..., None] * x2).sum(1, keepdims=True) / np.maximum(w2.sum(1), 1e-9)[:, None, None]
        W = w3[:, None, :] * w2[None, :, :]                       # (P, D, J)
        sw = W.sum(-1)                                            # (P, D)
        A = np.einsum("vcx,pjx->pvjc", self._proj, X3)            # (P, V, J, 2)
        A2 = (A * A).sum(-1)                                      # (P, V, J)
        B = x2                                                    # (D, J, 2)
        Bp = np.stack([-B[..., 1], B[..., 0]], axis=-1)           # B rotated 90 deg
        WB = W[..., None] * B[None]                               # (P, D, J, 2)
        WBp = W[..., None] * Bp[None]
        sA = np.einsum("pdj,pvjc->pdvc", W, A)                    # (P, D, V, 2)
        sB = WB.sum(2)                                            # (P, D, 2)
        sBp = WBp.sum(2)
        inv = 1.0 / np.maximum(sw, 1e-9)
        a = np.einsum("pdjc,pvjc->pdv", WB, A) - inv[..., None] * np.einsum("pdvc,pdc->pdv", sA, sB)
        b = np.einsum("pdjc,pvjc->pdv", WBp, A) - inv[..., None] * np.einsum("pdvc,pdc->pdv", sA, sBp)
        AA = np.einsum("pdj,pvj->pdv", W, A2) - inv[..., None] * (sA * sA).sum(-1)
        BB = np.einsum("pdj,djc->pd", W, B * B) - inv * (sB * sB).sum(-1)
        with np.errstate(divide="ignore", invalid="ignore"):
            sim = (a * a + b * b) / (AA * BB[..., None])
        sim = np.nan_to_num(sim, nan=0.0, posinf=0.0, neginf=0.0).max(-1)
        enough = ((w3[:, None, :] > 0) & (w2[None, :, :] > 0)).sum(-1) >= self.min_joints
        return np.clip(np.where(enough, sim, 0.0), 0.0, 1.0)


@dataclass(frozen=True)
class LiftedSimilarity:
    """Similarity of LiDAR joints (P, J, 3) with lifted camera-side joints (D, J, 3) after the best 3D
    rotation and scale (weighted Kabsch): the squared cosine of the best alignment, in [0, 1]."""

    min_joints: int = 6

    def similarity(self, X3, w3, Y3, w2) -> np.ndarray:
        X3 = np.nan_to_num(np.asarray(X3, float))
        Y3 = np.nan_to_num(np.asarray(Y3, float))
        P, D = len(X3), len(Y3)
        if P == 0 or D == 0:
            return np.zeros((P, D))
        W = w3[:, None, :] * w2[None, :, :]
        sw = np.maximum(W.sum(-1), 1e-9)
        mX = np.einsum("pdj,pjc->pdc", W, X3) / sw[..., None]
        mY = np.einsum("pdj,djc->pdc", W, Y3) / sw[..., None]
        Xc = X3[:, None] - mX[:, :, None]
        Yc = Y3[None] - mY[:, :, None]
        H = np.einsum("pdj,pdja,pdjb->pdab", W, Xc, Yc)
        s = np.linalg.svd(H, compute_uv=False)
        det = np.sign(np.linalg.det(H))
        trace = s[..., 0] + s[..., 1] + det * s[..., 2]
        nx = np.einsum("pdj,pdjc->pd", W, Xc * Xc)
        ny = np.einsum("pdj,pdjc->pd", W, Yc * Yc)
        with np.errstate(divide="ignore", invalid="ignore"):
            sim = np.nan_to_num(trace * trace / (nx * ny))
        enough = ((w3[:, None, :] > 0) & (w2[None, :, :] > 0)).sum(-1) >= self.min_joints
        return np.clip(np.where(enough, sim, 0.0), 0.0, 1.0)


def body_pose_similarity(X3, w3, x2, w2, *, estimator: CameraBodyPose | None = None, K=None, image_size=None,
                         ortho: OrthoViewSimilarity | None = None) -> np.ndarray:
    """(P, D) similarity in [0, 1] of LiDAR PCM joints with camera PCM keypoints.

    Uses ``estimator.lift`` (a learned model) when given and it returns joints, else the default
    :class:`OrthoViewSimilarity`.
    """
    if estimator is not None and len(x2):
        Y3 = estimator.lift(x2, w2, K, image_size)
        if Y3 is not None:
            return LiftedSimilarity().similarity(X3, w3, Y3, w2)
    return (ortho or OrthoViewSimilarity()).similarity(X3, w3, x2, w2)


__all__ = [
    "PCM_JOINT_NAMES", "NUM_PCM", "PCM_MIRROR", "lidar_pcm_joints", "camera_pcm_keypoints", "fibonacci_directions",
    "view_projections", "CameraBodyPose", "OrthoViewSimilarity", "LiftedSimilarity", "body_pose_similarity",
]
