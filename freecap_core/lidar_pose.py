"""3D keypoints from a person's LiDAR points: a pluggable ONNX pose model and the LiDAR persons stage.

Model contract (any ONNX file that follows it drops in, e.g. an exported LiveHPS-like model):

- input ``points``: float32 ``(B, N, 3)``, metres, one person per row, normalised by
  :func:`freecap_core.lidar_people.normalise_points`: farthest-point samples of the person's
  points (a person of at most ``N`` points: all of them, repeated cyclically) minus their centroid
  (mean of the person's points), rotated about z by ``-yaw`` where ``yaw = atan2(cy, cx)`` is the
  centroid's azimuth from the sensor (the sensor lies towards -x), z up. Points within ``ground_threshold_m`` (0.08 m) of the ground are not among them.
- output ``joints``: float32 ``(B, 24, 3)``, metres, SMPL-24 order, in that same normalised frame;
  optional output ``body_pose``: float32 ``(B, 24, 3)`` local axis-angle (radians).
- a sidecar ``<model>.json`` (optional) may give ``num_points`` (default 256) and
  ``input_name``/``joints_output``/``body_pose_output``; ``set_input: {"multiple_of": k}`` says the
  answer is a function of the set of the points (per-point layers and maxima over them) and the
  point axis is dynamic, so a person of fewer distinct points runs on those alone (padded to a
  multiple of 16 ``k``, :data:`_POINT_GRANULE`); ours also records its training configuration and test figures.

:class:`LidarPoseEstimator` runs such a model with onnxruntime on the CPU (one intra-op thread
by default, as the live services run one estimator per core); :class:`LidarPersonsStage`
chains :class:`freecap_core.lidar_people.LidarPeople` and the estimator:
``LidarSweep -> LidarPersons``, keeping each track's front/back facing consistent
(:class:`FacingConfig`, :func:`front_back_flip`).

The training and test scans of our model come from :mod:`freecap_core.lidar_scan_sim`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import ModelError, ShapeError
from .frames import LidarPersons, LidarSweep
from .lidar_people import LidarPeople, PeopleConfig, PeopleFrame, denormalise_points
from .model_contract import load_session
from .skeleton import NUM_JOINTS, SMPL_MIRROR

DEFAULT_MODEL_PATH = Path(__file__).with_name("models") / "lidar_pose.onnx"


# ===================================================================== the estimator
class LidarPoseEstimator:
    """Runs a point-cloud pose model (see the module docstring for its contract).

    ``model_path=None`` loads the committed default ``freecap_core/models/lidar_pose.onnx``.
    Raises :class:`~freecap_core.errors.ModelError` when the file is missing, is not ONNX, or
    has the wrong input/output layout.
    """

    def __init__(self, model_path: str | Path | None = None, *, threads: int = 1, mirror_average: bool | None = None):
        path = Path(model_path) if model_path is not None else DEFAULT_MODEL_PATH
        meta_path = path.with_suffix(".json")
        self.metadata: dict = {}
        if meta_path.is_file():
            try:
                self.metadata = json.loads(meta_path.read_text())
            except ValueError as exc:
                raise ModelError(f"{meta_path}: not valid JSON ({exc})") from None
        self._sess = load_session("lidar pose model", path, intra_op_threads=int(threads))
        self.contract = check_lidar_pose_contract(path, self._sess, self.metadata)
        self.input_name = self.contract.input_name
        self.joints_output = self.contract.joints_output
        self.body_pose_output = self.contract.body_pose_output
        self.body_pose_sigma_output = self.contract.body_pose_sigma_output
        self.num_points = self.contract.num_points
        #: rows of at most this many distinct points run on those alone (a set model, :meth:`predict`); else None
        self.set_input_multiple = self.contract.set_input_multiple
        #: test-time mirror averaging (see :meth:`predict`); the sidecar's ``test_time_mirror`` by default
        self.mirror_average = bool(self.metadata.get("test_time_mirror", False) if mirror_average is None
                                   else mirror_average)
        self.path = path

    def predict(self, points: np.ndarray, *, distinct: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """Normalised points (B, N, 3) metres -> joints (B, 24, 3) metres, same frame; body_pose (B, 24, 3) or None.

        body_pose: axis-angle radians, row 0 the template's orientation in the normalised frame,
        rows 1-23 local (a 6-D model output is converted, :func:`rot6d_to_rotvec`).
        With ``mirror_average`` the model also sees the left/right mirror image of each person
        (``y -> -y``; the sensor stays at -x), its answer is mirrored back (``y -> -y``, left and
        right joints swapped) and the two are averaged; when the two disagree on which way the
        person faces (front/back), the mirrored answer is first turned to the direct one's
        facing (:func:`front_back_flip`). body_pose then comes from the direct pass only.

        ``distinct`` (B,) (optional): how many of each row's first points are its distinct ones, the rest
        repeating them (what :func:`~freecap_core.lidar_people.normalise_points` gives a person of fewer
        points than ``num_points``: the points' count, ``PeopleFrame.num_raw_points``). A model whose answer
        is a function of the set of its points (``set_input_multiple``: per-point layers and maxima over the
        points, the sidecar's ``set_input``) then runs such rows on fewer points, grouped by size
        (:func:`point_count_groups`): the same answers, to the bit, as on all N points.
        """
        joints, body, _ = self.predict_with_sigma(points, distinct=distinct)
        return joints, body

    def predict_with_sigma(self, points: np.ndarray, *, distinct: np.ndarray | None = None):
        """:meth:`predict` plus the body pose's expected angular error (B, 24) radians (None without it)."""
        joints, rot, sigma = self._estimate(points, distinct)
        return joints, None if rot is None else _matrix_to_rotvec(rot), sigma

    def _run(self, p: np.ndarray, names: list[str], distinct: np.ndarray | None) -> list[np.ndarray]:
        """The model's outputs ``names`` for the rows ``p`` (R, N, 3) float32, in groups of point counts if it can."""
        groups = ([(p.shape[1], None)] if distinct is None or self.set_input_multiple is None else
                  point_count_groups(distinct, p.shape[1], granule=_POINT_GRANULE * self.set_input_multiple))
        if len(groups) == 1:
            n = groups[0][0]
            return self._sess.run(names, {self.input_name: p if n == p.shape[1] else np.ascontiguousarray(p[:, :n])})
        outs = None
        for n, rows in groups:
            part = self._sess.run(names, {self.input_name: p[rows, :n]})
            if outs is None:
                outs = [np.empty((len(p),) + a.shape[1:], a.dtype) for a in part]
            for o, a in zip(outs, part):
                o[rows] = a
        return outs

    def _estimate(self, points: np.ndarray, distinct: np.ndarray | None = None):
        """:meth:`predict_with_sigma` with the body pose as rotation matrices (B, 24, 3, 3)."""
        p = np.ascontiguousarray(points, dtype=np.float32)
        if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] != self.num_points:
            raise ShapeError(f"points: expected (B, {self.num_points}, 3), got {p.shape}")
        B = len(p)
        if B == 0:
            return np.zeros((0, NUM_JOINTS, 3)), None, None
        if distinct is not None:
            distinct = np.asarray(distinct)
            if distinct.shape != (B,):
                raise ShapeError(f"distinct: expected ({B},), got {distinct.shape}")
        if self.mirror_average:
            p = np.concatenate([p, p * np.array([1.0, -1.0, 1.0], np.float32)])
            distinct = None if distinct is None else np.concatenate([distinct, distinct])
        names = [self.joints_output] + [n for n in (self.body_pose_output, self.body_pose_sigma_output) if n]
        out = dict(zip(names, self._run(p, names, distinct)))
        joints = np.asarray(out[self.joints_output], dtype=np.float64).reshape(len(p), NUM_JOINTS, 3)
        rot = sigma = None
        if self.body_pose_output:
            raw = np.asarray(out[self.body_pose_output], dtype=np.float64)[:B]
            rot = (_rot6d_to_matrix(raw) if self.contract.body_pose_format == "rot6d"
                   else _rotvec_to_matrix(raw.reshape(B, NUM_JOINTS, 3)))
        if self.body_pose_sigma_output:
            sigma = np.asarray(out[self.body_pose_sigma_output], dtype=np.float64)[:B].reshape(B, NUM_JOINTS)
        if self.mirror_average:
            direct, mirrored = joints[:B], joints[B:][:, SMPL_MIRROR] * np.array([1.0, -1.0, 1.0])
            # the facing of both passes in one call: the mirrored answer's facing is its raw pass's with y
            # negated (exactly: the left/right swap and y -> -y only permute and negate the same sums)
            facing = body_facing_xy(joints)
            disagree = np.sum(facing[:B] * (facing[B:] * np.array([1.0, -1.0])), axis=-1) < 0.0
            if disagree.any():
                mirrored[disagree] = front_back_flip(mirrored[disagree])
            joints = 0.5 * (direct + mirrored)
        return joints, rot, sigma

    def persons(self, frame: PeopleFrame) -> LidarPersons:
        """People found by :class:`LidarPeople` -> :class:`LidarPersons` (joints in the world frame).

        Confidence is a per-person figure from its point count, ``n / (n + 40)``, the same for all
        joints. A model with a body pose gives it in the world frame (:func:`body_pose_to_world`),
        turned round (:func:`front_back_flip_body_pose`) where it faces against the joints, with its
        per-joint ``body_pose_sigma_rad`` when the model has that output. (The rotations stay
        matrices until the end: one conversion to axis-angle for all people and joints.) A person of fewer
        points than ``num_points`` runs on its distinct points (``frame.num_raw_points``) where the model allows
        (:meth:`predict`'s ``distinct``): the same answers.
        """
        if frame.points.shape[1] != self.num_points:
            raise ShapeError(f"PeopleFrame has {frame.points.shape[1]} points per person, the model wants "
                             f"{self.num_points}; set PeopleConfig(num_points={self.num_points})")
        local, rot, sigma = self._estimate(frame.points, frame.num_raw_points)
        joints = denormalise_points(local, frame.centroids, frame.yaw_rad) if len(local) else local
        body = None
        if rot is not None and len(rot):
            rot[:, 0] = _turn_z(frame.yaw_rad) @ rot[:, 0]
            # the rotation head and the joint head may disagree on front/back: the joints decide
            against = np.sum(_facing_of_root(rot[:, 0]) * body_facing_xy(joints), axis=-1) < 0.0
            if against.any():
                rot[against] = _front_back_flip_matrices(rot[against])
                if sigma is not None:
                    sigma[against] = sigma[against][:, SMPL_MIRROR]
            body = _matrix_to_rotvec(rot)
        n = frame.num_raw_points.astype(float)
        conf = np.repeat((n / (n + 40.0))[:, None], NUM_JOINTS, axis=1)
        return LidarPersons(frame.sensor_id, frame.t, frame.seq, frame.track_ids, joints, conf, frame.centroids,
                            body, None if body is None else sigma)


#: the most points one chunk of a set model may hold (the sidecar's ``num_points / set_input.multiple_of``): up to
#: 64 points onnxruntime's CPU matrix product (MLAS) sums a per-point layer of <= 256 input channels in one pass, above
#: it in two, so only chunks this small give every point count the same bits (docs/lidar.md "Distinct points")
MAX_CHUNK_POINTS = 64
#: the point counts a set model runs at are multiples of this times its ``set_input_multiple`` (its chunks): the
#: matrix products of onnxruntime's CPU kernels (MLAS) work on 16 columns (points of a chunk) at a time, so 17 cost 32
_POINT_GRANULE = 16
#: the fixed cost of one more onnxruntime call, in rows x points of the network's work (~0.25 ms here, ~4 us a
#: row-point): :func:`point_count_groups` splits a batch only where the points it saves cost more
CALL_COST_POINT_ROWS = 64


def point_count_groups(distinct: np.ndarray, num_points: int, *, granule: int = 32,
                       call_cost: int = CALL_COST_POINT_ROWS) -> list[tuple[int, np.ndarray | None]]:
    """Rows of a set model's batch grouped by how many points each needs: [(n, rows (R_k,) or None for all), ...].

    ``distinct`` (R,) each row's distinct points; a row runs on its first ``n`` points with ``n`` the least of
    the sizes ``granule, 2 granule, ..., num_points`` that holds them (``n = num_points`` for the others).
    Neighbouring sizes share a call where that costs less work, counted as ``call_cost`` per call plus rows x
    points (a dynamic programme over the few sizes): every row in one call at ``num_points`` when the rows are
    few or most need all their points. Depends on the counts alone (no clock), so the same on every machine.

    >>> point_count_groups(np.array([96, 20, 40, 20, 20, 20]), 96, call_cost=64)  # 64 + 2 x 96, 64 + 4 x 32
    [(96, array([0, 2])), (32, array([1, 3, 4, 5]))]
    >>> point_count_groups(np.array([96, 40, 90]), 96, call_cost=64)  # one call: 64 + 3 x 96 < 2 x 64 + 2 x 96 + 64
    [(96, None)]
    """
    need = np.minimum(np.maximum(np.asarray(distinct, np.int64), 1), num_points)
    sizes = sorted({min(num_points, granule * k) for k in range(1, -(-num_points // granule) + 1)})
    bucket = np.searchsorted(sizes, need)
    count = np.bincount(bucket, minlength=len(sizes)).tolist()
    J = len(sizes)
    upto = [0]
    for c in count:
        upto.append(upto[-1] + c)
    # best[j]: the least work covering the rows of the sizes below j; a group covers sizes i..j-1 at sizes[j-1]
    best, cut = [0] + [None] * J, [0] * (J + 1)
    for j in range(1, J + 1):
        if count[j - 1] == 0:
            best[j], cut[j] = best[j - 1], -1
            continue
        for i in range(j):
            if best[i] is not None:
                work = best[i] + call_cost + (upto[j] - upto[i]) * sizes[j - 1]
                if best[j] is None or work < best[j]:
                    best[j], cut[j] = work, i
    groups, j = [], J
    while j > 0:
        if cut[j] < 0:
            j -= 1
            continue
        i = cut[j]
        groups.append((sizes[j - 1], (bucket >= i) & (bucket < j)))
        j = i
    if len(groups) == 1:
        return [(groups[0][0], None)]
    return [(n, np.flatnonzero(rows)) for n, rows in groups]


def body_facing_xy(joints: np.ndarray) -> np.ndarray:
    """Which way a body faces: joints (..., 24, 3) metres, z up -> unit forward (..., 2) in x/y.

    Forward is ``left x up`` with ``left`` the sum of the right->left hip and shoulder vectors
    projected on the ground plane (a zero vector when the body is degenerate).
    """
    j = np.asarray(joints, float)
    left = (j[..., 1, :2] - j[..., 2, :2]) + (j[..., 16, :2] - j[..., 17, :2])
    fwd = np.stack([left[..., 1], -left[..., 0]], axis=-1)
    n = _norm_last(fwd)
    return np.where(n > 1e-9, fwd / np.maximum(n, 1e-9), 0.0)


def front_back_flip(joints: np.ndarray) -> np.ndarray:
    """The other answer of a one-sided scan: joints (..., 24, 3) -> the body facing the other way.

    Reflects the joints in the vertical plane through the pelvis across the facing direction
    (:func:`body_facing_xy`) and swaps left and right, so the result is a real body (not a
    mirror image) whose front is where the back was. Applying it twice gives the input back.
    """
    j = np.asarray(joints, float)
    f = body_facing_xy(j)
    d = np.sum((j[..., :2] - j[..., :1, :2]) * f[..., None, :], axis=-1)
    out = j.copy()
    out[..., :2] -= 2.0 * d[..., None] * f[..., None, :]
    return out[..., SMPL_MIRROR, :]


def turn_persons_round(persons: LidarPersons, which: np.ndarray) -> LidarPersons:
    """The persons of ``which`` (P,) bool turned round: joints by :func:`front_back_flip`, the body pose by
    :func:`front_back_flip_body_pose`, its sigma with left and right swapped, the facing evidence
    (``facing_llr``, for the facing as given) negated; the others as they are."""
    which = np.asarray(which, bool)
    if which.shape != (persons.num_persons,):
        raise ShapeError(f"which: expected ({persons.num_persons},) bool, got {which.shape}")
    if not which.any():
        return persons
    joints = persons.joints.copy()
    joints[which] = front_back_flip(joints[which])
    body, sigma = persons.body_pose, persons.body_pose_sigma_rad
    if body is not None:
        body = body.copy()
        body[which] = front_back_flip_body_pose(body[which])
    if sigma is not None:
        sigma = sigma.copy()
        sigma[which] = sigma[which][:, SMPL_MIRROR]
    llr = persons.facing_llr
    if llr is not None:  # the evidence was for the facing as given: the turned person's is its opposite
        llr = np.where(which, -llr, llr)
    return replace(persons, joints=joints, body_pose=body, body_pose_sigma_rad=sigma, facing_llr=llr)


def front_back_flip_body_pose(body_pose: np.ndarray) -> np.ndarray:
    """Local axis-angle pose (..., 24, 3) of the body turned round: the local rotations mirrored
    left/right (template x = 0 plane), the global orientation (row 0) turned by pi about the
    vertical (world z). Its joints are :func:`front_back_flip`'s exactly when the hips and
    shoulders face the pelvis's way (an upright pelvis, no spine or collar turn), else nearly."""
    bp = np.asarray(body_pose, float)
    out = bp[..., SMPL_MIRROR, :] * np.array([1.0, -1.0, -1.0])
    out[..., 0, :] = _matrix_to_rotvec(_TURN_Z_PI @ _rotvec_to_matrix(bp[..., 0, :]))
    return out


def rot6d_to_rotvec(rot6d: np.ndarray) -> np.ndarray:
    """6-D rotations (..., 6) (the first two columns of the matrix, Zhou et al. 2019) -> axis-angle (..., 3).

    Gram-Schmidt: ``b1 = a1 / |a1|``, ``b2`` = ``a2`` minus its ``b1`` part, normalised, ``b3 = b1 x b2``.

    >>> np.round(rot6d_to_rotvec(np.array([0.0, 1.0, 0.0, -1.0, 0.0, 0.0])), 4) + 0.0  # 90 deg about z
    array([0.    , 0.    , 1.5708])
    """
    return _matrix_to_rotvec(_rot6d_to_matrix(rot6d))


def _rot6d_to_matrix(rot6d: np.ndarray) -> np.ndarray:
    """6-D rotations (..., 6) -> rotation matrices (..., 3, 3) (Gram-Schmidt, :func:`rot6d_to_rotvec`)."""
    r = np.asarray(rot6d, float)
    if r.shape[-1] != 6:
        raise ShapeError(f"rot6d: expected (..., 6), got {r.shape}")
    a1, a2 = r[..., 0:3], r[..., 3:6]
    b1 = a1 / np.maximum(_norm_last(a1), 1e-9)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(_norm_last(a2), 1e-9)
    # b1 x b2 with np.cross's products and differences (cp0 = a1 b2 - a2 b1, ...), all components at once
    b3 = b1[..., _CYC1] * b2[..., _CYC2] - b1[..., _CYC2] * b2[..., _CYC1]
    return np.stack([b1, b2, b3], axis=-1)


_CYC1, _CYC2 = [1, 2, 0], [2, 0, 1]


def _norm_last(x: np.ndarray) -> np.ndarray:
    """Euclidean norm over the last axis, kept: ``np.linalg.norm(x, axis=-1, keepdims=True)`` of a real array
    (its own arithmetic, ``sqrt(add.reduce(x * x))``) without its argument handling."""
    return np.sqrt(np.add.reduce(x * x, axis=-1, keepdims=True))


def body_pose_to_world(body_pose: np.ndarray, yaw_rad: np.ndarray) -> np.ndarray:
    """Body pose (P, 24, 3) of the normalised frame -> the world frame: row 0 turned by ``yaw_rad`` (P,) about z
    (the inverse of :func:`freecap_core.lidar_people.normalise_points`' rotation); local rows unchanged."""
    bp = np.array(body_pose, float)
    bp[:, 0] = _matrix_to_rotvec(_turn_z(yaw_rad) @ _rotvec_to_matrix(bp[:, 0]))
    return bp


def body_pose_facing_xy(body_pose: np.ndarray) -> np.ndarray:
    """Which way a body pose faces: (P, 24, 3) axis-angle -> unit forward (P, 2) in x/y (the template faces +z)."""
    return _facing_of_root(_rotvec_to_matrix(np.asarray(body_pose, float)[:, 0]))


def _facing_of_root(root: np.ndarray) -> np.ndarray:
    """Orientation matrices (P, 3, 3) of the template (facing +z) -> unit forward (P, 2) in x/y."""
    f = root[:, :2, 2]
    n = _norm_last(f)
    return np.where(n > 1e-9, f / np.maximum(n, 1e-9), 0.0)


def _turn_z(yaw_rad: np.ndarray) -> np.ndarray:
    """Rotations about z by ``yaw_rad`` (P,) -> (P, 3, 3)."""
    c, s = np.cos(np.asarray(yaw_rad, float)), np.sin(np.asarray(yaw_rad, float))
    out = np.zeros(c.shape + (3, 3))
    out[..., 0, 0], out[..., 0, 1], out[..., 1, 0], out[..., 1, 1], out[..., 2, 2] = c, -s, s, c, 1.0
    return out


def _front_back_flip_matrices(rot: np.ndarray) -> np.ndarray:
    """:func:`front_back_flip_body_pose` on rotation matrices (P, 24, 3, 3)."""
    out = rot[:, SMPL_MIRROR] * _MIRROR_CONJ
    out[:, 0] = _TURN_Z_PI @ rot[:, 0]
    return out


_TURN_Z_PI = np.diag([-1.0, -1.0, 1.0])
#: conjugation by the template mirror diag(-1, 1, 1), elementwise: M R M
_MIRROR_CONJ = np.outer([-1.0, 1.0, 1.0], [-1.0, 1.0, 1.0])



def _rotvec_to_matrix(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3) radians -> rotation matrices (..., 3, 3) (Rodrigues, series near 0)."""
    rv = np.asarray(rotvec, float)
    th2 = np.sum(rv * rv, axis=-1)[..., None, None]
    small = th2 < 1e-8
    th = np.sqrt(np.where(small, 1.0, th2))
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(th) / th)  # sin(t) / t
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(th)) / (th * th))  # (1 - cos t) / t^2
    x, y, z = rv[..., 0], rv[..., 1], rv[..., 2]
    zero = np.zeros_like(x)
    K = np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(rv.shape[:-1] + (3, 3))
    return np.eye(3) + a * K + b * (K @ K)


def _matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> axis-angle (..., 3) radians, angle in [0, pi].

    Through the quaternion by Shepperd's method (the largest of w, x, y, z taken from the
    diagonal, so no cancellation near 180 deg), then ``2 atan2(|v|, w)``. The four candidate
    quaternions share ten sums of the matrix entries (``1 + 2 r_ii - tr``, ``r_ij + r_ji``,
    ``r_ij - r_ji``, ``1 + tr``), computed once for all rotations; each rotation's chosen
    candidate is gathered from them (:data:`_QUAT_TERMS`).
    """
    R = np.asarray(R, float)
    lead = R.shape[:-2]
    Rf = R.reshape(-1, 3, 3)
    diag = np.diagonal(Rf, axis1=1, axis2=2)  # (N, 3)
    tr = diag[:, 0] + diag[:, 1] + diag[:, 2]
    Rt = Rf.transpose(0, 2, 1)
    plus, minus = (Rf + Rt).reshape(-1, 9), (Rf - Rt).reshape(-1, 9)
    # the ten terms: 1 + 2 r_ii - tr (3), r10 + r01, r20 + r02, r21 + r12, r21 - r12, r02 - r20, r10 - r01, 1 + tr
    terms = np.concatenate([1 + 2 * diag - tr[:, None], plus[:, [3, 6, 7]], minus[:, [7, 2, 3]], (1 + tr)[:, None]],
                           axis=1)
    choice = np.argmax(np.concatenate([diag, tr[:, None]], axis=1), axis=1)
    q = np.take_along_axis(terms, _QUAT_TERMS[choice], axis=1)  # (N, 4) as (x, y, z, w)
    q = q / _norm_last(q)
    q = np.where(q[..., 3:] < 0, -q, q)
    v = _norm_last(q[..., :3])[..., 0]
    angle = 2.0 * np.arctan2(v, q[..., 3])
    small = angle < 1e-3
    a = np.where(small, 1.0, angle)
    scale = np.where(small, 2.0 + angle ** 2 / 12.0 + 7.0 * angle ** 4 / 2880.0, a / np.sin(a / 2.0))
    return (scale[..., None] * q[..., :3]).reshape(lead + (3,))


#: per largest of (r00, r11, r22, tr): the columns of the ten terms of :func:`_matrix_to_rotvec` that make that
#: candidate quaternion (x, y, z, w), each exact but well conditioned only where its component is the largest
_QUAT_TERMS = np.array([[0, 3, 4, 6], [3, 1, 5, 7], [4, 5, 2, 8], [6, 7, 8, 9]])


@dataclass(frozen=True)
class LidarPoseContract:
    """What a LiDAR pose model file gives, read and checked at load (:func:`check_lidar_pose_contract`)."""

    input_name: str
    num_points: int
    joints_output: str
    body_pose_output: str | None
    body_pose_format: str | None  # "rotvec" (B, 24, 3) | "rot6d" (B, 24, 6)
    body_pose_sigma_output: str | None
    #: the sidecar's ``set_input.multiple_of`` where the answer is a function of the set of the points (per-point
    #: layers, maxima over the points) and the point axis is dynamic: any multiple of it up to ``num_points`` runs
    set_input_multiple: int | None = None


def _static(d) -> int | None:
    return d if isinstance(d, int) and d > 0 else None


def check_lidar_pose_contract(path, session, metadata: dict | None = None) -> LidarPoseContract:
    """The contract of a loaded LiDAR pose model (module docstring), or :class:`ModelError` saying what is wrong.

    Checks: one float32 input ``(B, N, 3)``; a float32 joints output ``(B, 24, 3)`` (or
    ``(B, 72)``); an optional body pose ``(B, 24, 3)`` axis-angle or ``(B, 24, 6)`` 6-D and an
    optional ``(B, 24)`` sigma. Names come from the sidecar (``input_name``, ``joints_output``,
    ``body_pose_output``, ``body_pose_sigma_output``) or the defaults ``points`` / ``joints`` /
    ``body_pose`` (or ``body_pose_6d``) / ``body_pose_sigma``.
    """
    meta = metadata or {}
    where = f"lidar pose model {Path(path)}"
    ins = session.get_inputs()
    outs = {o.name: o for o in session.get_outputs()}
    if len(ins) != 1:
        raise ModelError(f"{where}: has {len(ins)} inputs {[i.name for i in ins]}; the contract is one "
                         "float32 input (B, N, 3) of normalised points")
    inp = ins[0]
    want_in = meta.get("input_name", inp.name)
    if want_in != inp.name:
        raise ModelError(f"{where}: the sidecar names input {want_in!r}, the file has {inp.name!r}")
    shape = list(inp.shape)
    if inp.type != "tensor(float)" or len(shape) != 3 or _static(shape[2]) != 3:
        raise ModelError(f"{where}: input {inp.name!r} is {inp.type} {shape}; the contract is float32 (B, N, 3)")
    n_file = _static(shape[1])
    num_points = int(meta.get("num_points", n_file or 256))
    if n_file is not None and n_file != num_points:
        raise ModelError(f"{where}: input has {n_file} points, the sidecar says num_points {num_points}")

    def output(key, default, dims_ok, what, required):
        name = meta.get(key, default if default in outs else None)
        if name is None:
            if required:
                raise ModelError(f"{where}: no {what} output (have {sorted(outs)}); name it {default!r} or give "
                                 f"{key!r} in the sidecar")
            return None, None
        if name not in outs:
            raise ModelError(f"{where}: the sidecar names output {name!r} ({what}); the file has {sorted(outs)}")
        o = outs[name]
        sh = [_static(d) for d in o.shape] if o.shape is not None else []
        if o.type != "tensor(float)" or not dims_ok(sh):
            raise ModelError(f"{where}: output {name!r} ({what}) is {o.type} {list(o.shape or [])}")
        return name, sh

    def fits(sh, *tails):
        return any(len(sh) == 1 + len(t) and all(a in (None, b) for a, b in zip(sh[1:], t)) for t in tails)

    first = session.get_outputs()[0].name
    joints, _ = output("joints_output", "joints" if "joints" in outs else first,
                       lambda sh: fits(sh, (NUM_JOINTS, 3), (NUM_JOINTS * 3,)), "joints (B, 24, 3)", True)
    default_bp = "body_pose" if "body_pose" in outs else "body_pose_6d"
    body, bsh = output("body_pose_output", default_bp, lambda sh: fits(sh, (NUM_JOINTS, 3), (NUM_JOINTS, 6)),
                       "body pose (B, 24, 3) axis-angle or (B, 24, 6) 6-D", False)
    fmt = None
    if body is not None:
        fmt = meta.get("body_pose_format") or ("rot6d" if bsh[-1] == 6 else "rotvec" if bsh[-1] == 3 else None)
        if fmt not in ("rotvec", "rot6d") or (bsh[-1] is not None and bsh[-1] != {"rotvec": 3, "rot6d": 6}[fmt]):
            raise ModelError(f"{where}: body pose output {body!r} {bsh}: format {fmt!r} does not fit (rotvec: "
                             "last axis 3, rot6d: 6; set body_pose_format in the sidecar)")
    sigma, _ = output("body_pose_sigma_output", "body_pose_sigma", lambda sh: fits(sh, (NUM_JOINTS,)),
                      "body pose sigma (B, 24)", False)
    if sigma is not None and body is None:
        raise ModelError(f"{where}: a body pose sigma output {sigma!r} without a body pose output")
    set_input = meta.get("set_input")
    multiple = None
    if set_input is not None:
        multiple = set_input.get("multiple_of") if isinstance(set_input, dict) else None
        if not isinstance(multiple, int) or multiple < 1 or num_points % multiple:
            raise ModelError(f"{where}: the sidecar's set_input {set_input!r}: expected {{\"multiple_of\": k}} with k >= 1 "
                             f"dividing num_points {num_points}")
        if n_file is not None:
            raise ModelError(f"{where}: the sidecar says set_input, but the file's point axis is fixed at {n_file}; a set "
                             "model takes any multiple of set_input.multiple_of points (a dynamic axis)")
        if num_points // multiple > MAX_CHUNK_POINTS:
            raise ModelError(f"{where}: set_input's chunks of {num_points // multiple} points (num_points {num_points} / "
                             f"multiple_of {multiple}) exceed {MAX_CHUNK_POINTS}: onnxruntime sums such a chunk's matrix "
                             "products in another order than a smaller one, so a person's answer would depend on who "
                             "shares its batch (chunk the graph more: training/fold_pointnet_onnx.py --chunks)")
    return LidarPoseContract(inp.name, num_points, joints, body, fmt, sigma, multiple)


@dataclass(frozen=True)
class FacingConfig:
    """Per-track facing of :class:`LidarPersonsStage`: a tracked heading and a front/back test.

    A one-sided scan often fits the body facing either way (the front/back ambiguity), so each
    track keeps a heading ``h`` (unit, world x/y) and a signed evidence ``E`` (seconds) that
    ``h`` and not ``-h`` is the front. Per sweep, with the estimate's facing ``f``
    (:func:`body_facing_xy`):

    1. axis: of ``f`` and ``-f`` (of ``v`` and ``-v``, the track's velocity, while it walks) the
       one nearer ``h`` pulls ``h`` towards it with time constant ``axis_tau_s`` (walking: the
       speed has stayed >= ``walk_speed_mps`` for ``walk_min_s``, so a jump of the track's centroid
       when two people's points merge or split is not taken for a walk; for ``after_gap_s`` after
       the track was unseen for ``gap_s`` or more, a walk goes on down to ``walk_stop_mps``, as its
       speed lags then: a walker back from an occlusion is not left to the model's answers) -- so a person
       turning on the spot is followed through the turn whatever the model answers about front
       and back (continuity keeps the sign);
    2. test: ``E`` gains ``model_weight`` per second in the direction of ``sign(f . h)`` and,
       while the track walks (as in step 1), ``walk_weight`` per second in the
       direction of ``sign(v . h)`` (people walk forwards), clipped to ``+-max_evidence_s``;
       once ``E < -flip_evidence_s`` the other hypothesis wins: ``h = -h``, ``E = -E``;
    3. an estimate facing against ``h`` (``f . h < flip_below``) is turned round
       (:func:`front_back_flip`) when the evidence is for ``h`` (``E >= turn_min_evidence_s``);
       while it leans against ``h`` (not yet enough to turn ``h``) the estimate is left as the
       model gave it, and so is one seen side-on (``|f . h|`` small): turning it round would not
       make it right. :attr:`LidarPersonsStage.facing_evidence_s` reports each output's evidence.

    4. status: the track's facing counts as *decided* only when ``E >= flip_evidence_s`` and the evidence
       says more than a coin would. The model's votes relative to ``h`` (``k`` for, ``m`` against, each
       forgotten with time constant ``vote_memory_s``; swapped when ``h`` turns round) are tested as a
       mixture: a share ``reliable_share`` of tracks get answers right with probability
       ``vote_reliability``, the others as a coin (a sparse waver, a scan the model never saw), so
       ``LLR = log(w p^k (1-p)^m + (1-w) 2^-n) - log(w p^m (1-p)^k + (1-w) 2^-n)`` (nats, ``n = k + m``)
       saturates where the votes split: decided when ``LLR >= decide_llr`` or the track has walked along
       ``h`` for ``walk_decides_s`` (forgotten alike). :attr:`LidarPersonsStage.facing_decided` says so
       per output; the turning of step 3 does not depend on it.

    So a walker's facing is set within a few sweeps of walking, kept when they stop and followed
    when they turn on the spot (no flip is needed: the axis turns with them); a person never seen
    walking gets the model's majority over about ``flip_evidence_s / model_weight`` seconds;
    a model consistently wrong against a walked heading overturns it after about
    ``(max_evidence_s + flip_evidence_s) / model_weight`` seconds. Raise ``axis_tau_s`` if the
    heading jitters with the model's noise; lower it if a fast turn (more than ~90 deg per sweep)
    loses the sign. Tracks unseen for ``forget_after_s`` are forgotten.
    """

    enabled: bool = True
    walk_speed_mps: float = 0.6
    walk_stop_mps: float = 0.3
    gap_s: float = 0.25
    after_gap_s: float = 1.0
    walk_min_s: float = 0.3
    walk_weight: float = 4.0
    model_weight: float = 1.0
    max_evidence_s: float = 3.0
    flip_evidence_s: float = 0.4
    axis_tau_s: float = 0.15
    flip_below: float = -0.3
    turn_min_evidence_s: float = 0.0
    forget_after_s: float = 5.0
    #: step 4, probability (0.5, 1) that a reliable track's model answer faces the right way (standing people
    #: of the spinning development rows: 91-99 %)
    vote_reliability: float = 0.9
    #: step 4, the prior share (0, 1) of tracks whose answers are that reliable; the rest are taken for coins
    reliable_share: float = 0.8
    #: step 4, seconds (> 0): time constant with which the votes and the walked time are forgotten
    vote_memory_s: float = 3.0
    #: step 4, nats: the votes' mixture log-likelihood ratio for a decided facing (log 19: 95 %)
    decide_llr: float = 2.94
    #: step 4, seconds walked along the heading (forgotten as the votes) that decide by themselves
    walk_decides_s: float = 0.3

    def __post_init__(self):
        if not 0.5 < self.vote_reliability < 1.0 or not 0.0 < self.reliable_share < 1.0:
            raise ValueError("FacingConfig: vote_reliability must lie in (0.5, 1) and reliable_share in (0, 1), got "
                             f"{self.vote_reliability!r}, {self.reliable_share!r}")
        if not self.vote_memory_s > 0.0:
            raise ValueError(f"FacingConfig.vote_memory_s: must be > 0 s, got {self.vote_memory_s!r}")


def _sign(x: float) -> int:
    """np.sign of a finite Python float, as an int (the same product with a float)."""
    return (x > 0.0) - (x < 0.0)


@dataclass
class _FacingTrack:
    heading: np.ndarray  # (2,) unit, world x/y
    evidence_s: float
    t: float
    fast_since: float | None  # since when the track's speed has been >= walk_speed_mps
    back_at: float = -np.inf  # when the track was last seen again after a gap of >= gap_s
    votes_for: float = 0.0  # the model's answers along the heading, forgotten (FacingConfig step 4)
    votes_against: float = 0.0  # ... against it
    walked_s: float = 0.0  # seconds walked along the heading, forgotten alike


def vote_llr(votes_for: float, votes_against: float, cfg: FacingConfig) -> float:
    """:class:`FacingConfig` step 4: log p(votes | h is the front) - log p(votes | -h), nats, under the mixture
    of reliable tracks (answers right with ``vote_reliability``, share ``reliable_share``) and coins.

    >>> cfg = FacingConfig()
    >>> round(vote_llr(3, 0, cfg), 2), round(vote_llr(10, 0, cfg), 2), round(vote_llr(24, 15, cfg), 2)  # 3 agreeing: decided
    (3.16, 7.26, 0.0)
    """
    lp, lq = math.log(cfg.vote_reliability), math.log1p(-cfg.vote_reliability)
    w, coin = math.log(cfg.reliable_share), math.log1p(-cfg.reliable_share) - (votes_for + votes_against) * math.log(2.0)
    return (_logaddexp(w + votes_for * lp + votes_against * lq, coin)
            - _logaddexp(w + votes_against * lp + votes_for * lq, coin))


def _logaddexp(a: float, b: float) -> float:
    """log(exp(a) + exp(b)) of two Python floats."""
    hi, lo = (a, b) if a >= b else (b, a)
    return hi + math.log1p(math.exp(lo - hi))


class LidarPersonsStage:
    """``LidarSweep -> LidarPersons``: segmentation + tracking + the pose model, per sensor,
    with per-track front/back consistency (:class:`FacingConfig`).

    ``last_frame`` keeps the latest :class:`PeopleFrame` (per-point labels for benchmarks);
    ``stats`` merges the segmenter's counters with ``persons`` (estimates made) and
    ``facing_flips`` (predictions turned round by the track's facing) and ``facing_undecided`` (estimates that
    came out without a decided facing: ``facing_decided`` false). ``facing_evidence_s``
    (P,) seconds, for the last sweep's output in its order: the track's evidence (:class:`FacingConfig`,
    step 2) for the facing each estimate comes out with -- positive: the evidence is for it (at least
    ``flip_evidence_s`` for a decided facing, at most ``max_evidence_s``); negative: against it, the estimate
    left as the model gave it (the evidence not yet enough to turn the track's heading, or the estimate side-on
    to it, step 3); 0: none (no facing given, or the votes so far cancel). ``facing_decided`` (P,) bool, same
    order: the facing each estimate comes out with is decided (step 4: evidence for it of at least
    ``flip_evidence_s`` and votes or a walk that say more than a coin); ``facing_vote_llr`` (P,) nats: the
    votes' log-likelihood ratio (step 4) for that facing. The output frame carries that ratio as
    ``LidarPersons.facing_llr`` (NaN for a person without a tracked facing), so a consumer in another process (the
    fuser's cameras' test, :mod:`freecap_core.camera_facing`) gets the same evidence.
    """

    def __init__(self, estimator: LidarPoseEstimator | None = None, people_config: PeopleConfig | None = None,
                 facing: FacingConfig | None = None):
        self.estimator = estimator or LidarPoseEstimator()
        cfg = people_config or PeopleConfig(num_points=self.estimator.num_points)
        self.people = LidarPeople(cfg)
        self.facing = facing or FacingConfig()
        self.last_frame: PeopleFrame | None = None
        self._persons = 0
        self._flips = 0
        self._undecided = 0
        self._facing_state: dict[int, _FacingTrack] = {}
        self.facing_evidence_s = np.zeros(0)
        self.facing_decided = np.zeros(0, bool)
        self.facing_vote_llr = np.zeros(0)

    def process(self, sweep: LidarSweep) -> LidarPersons:
        frame = self.people.process(sweep)
        self.last_frame = frame
        self._persons += frame.num_persons
        return self.resolve_facing(frame, self.estimator.persons(frame))

    def resolve_facing(self, frame: PeopleFrame, persons: LidarPersons) -> LidarPersons:
        """Apply the per-track facing (:class:`FacingConfig`) to one sweep's estimates (updates the tracks)."""
        cfg = self.facing
        t = float(frame.t)
        self._facing_state = {k: v for k, v in self._facing_state.items() if t - v.t <= cfg.forget_after_s}
        self.facing_evidence_s = np.zeros(persons.num_persons)
        self.facing_decided = np.zeros(persons.num_persons, bool)
        self.facing_vote_llr = np.zeros(persons.num_persons)
        if not cfg.enabled or persons.num_persons == 0:
            return persons
        given = np.zeros(persons.num_persons, bool)  # the persons with a tracked facing (the others: NaN evidence)
        fwd = body_facing_xy(persons.joints)
        vel = frame.velocities_xy if frame.velocities_xy is not None else np.zeros((persons.num_persons, 2))
        speed = np.linalg.norm(vel, axis=1)
        flip = np.zeros(persons.num_persons, bool)
        # a handful of people, state per track: Python scalars where they give numpy's answers exactly (clip,
        # sign, comparisons); the dot products, norms and exp stay numpy's (BLAS's FMA and numpy's exp differ
        # from Python's in the last bit)
        seen = np.any(fwd, axis=1).tolist()
        tau, lo, hi = cfg.axis_tau_s, -cfg.max_evidence_s, cfg.max_evidence_s
        evidence, decided, llr_out = self.facing_evidence_s, self.facing_decided, self.facing_vote_llr
        for i, (tid, f_seen, sp) in enumerate(zip(persons.track_ids.tolist(), seen, speed.tolist())):
            f = fwd[i]
            tr = self._facing_state.get(tid)
            if tr is None:
                if not f_seen:
                    continue
                tr = _FacingTrack(f.copy(), 0.0, t - 0.1, None)
            back_at = t if t - tr.t >= cfg.gap_s else tr.back_at
            # just after a gap (an occlusion) the track's speed lags: a walk then goes on down to walk_stop_mps
            after_gap = t - back_at <= cfg.after_gap_s and tr.fast_since is not None
            fast = sp >= (cfg.walk_stop_mps if after_gap else cfg.walk_speed_mps)
            since = (tr.fast_since if tr.fast_since is not None else t) if fast else None
            walking = fast and t - since >= cfg.walk_min_s - 1e-9
            dt = min(max(t - tr.t, 0.02), 0.5)
            h = tr.heading
            fh = 0.0  # f . h (f is zero when it is not computed)
            if walking or f_seen:
                # people walk forwards: while walking the axis is the walking direction (its sign still tested)
                a = vel[i] / sp if walking else f
                near = a if float(a @ h) >= 0.0 else -a
                h = h + (1.0 - np.exp(-dt / tau)) * (near - h)
                h = h / max(math.sqrt(float(h.dot(h))), 1e-9)  # np.linalg.norm of a vector, without its checks
                fh = float(f @ h)
                e = tr.evidence_s + cfg.model_weight * dt * _sign(fh)
            else:
                e = tr.evidence_s
            if walking:
                e += cfg.walk_weight * dt * _sign(float(vel[i] @ h))
            e = min(max(e, lo), hi)
            # step 4's counts, forgotten, then this sweep's vote (relative to h before any turn of h below)
            # over the real gap, not the clamped step: a track back from an occlusion (maybe another person by
            # then) keeps little of its old votes
            keep = math.exp(-max(t - tr.t, 0.0) / cfg.vote_memory_s)
            k_for, k_against, walked = tr.votes_for * keep, tr.votes_against * keep, tr.walked_s * keep
            if fh > 0.0:
                k_for += 1.0
            elif fh < 0.0:
                k_against += 1.0
            if walking and float(vel[i] @ h) > 0.0:
                walked += dt
            if e < -cfg.flip_evidence_s:
                h, e, fh = -h, -e, -fh
                k_for, k_against, walked = k_against, k_for, 0.0
            self._facing_state[tid] = _FacingTrack(h, e, t, since, back_at, k_for, k_against, walked)
            flip[i] = fh < cfg.flip_below and e >= cfg.turn_min_evidence_s
            # the evidence for the facing the estimate comes out with (turned: -f, which faces along h)
            along = flip[i] or fh > 0.0
            evidence[i] = e if flip[i] else _sign(fh) * e
            llr = vote_llr(k_for, k_against, cfg)
            llr_out[i] = llr if along else -llr if fh < 0.0 else 0.0
            given[i] = True
            decided[i] = along and evidence[i] >= cfg.flip_evidence_s and (llr >= cfg.decide_llr
                                                                           or walked >= cfg.walk_decides_s)
        self._undecided += int(np.count_nonzero(~decided))
        self._flips += int(flip.sum())
        out = turn_persons_round(persons, flip) if flip.any() else persons
        # the votes' evidence for each output's facing travels with it (LidarPersons.facing_llr, on the bus): the
        # cameras' front/back test downstream takes it as its prior (freecap_core.camera_facing)
        return replace(out, facing_llr=np.where(given, llr_out, np.nan))

    @property
    def stats(self) -> dict:
        return {**self.people.stats, "persons": self._persons, "facing_flips": self._flips,
                "facing_undecided": self._undecided}


__all__ = ["LidarPoseEstimator", "LidarPersonsStage", "FacingConfig", "body_facing_xy", "front_back_flip",
           "front_back_flip_body_pose", "turn_persons_round", "vote_llr", "DEFAULT_MODEL_PATH", "LidarPoseContract", "check_lidar_pose_contract",
           "rot6d_to_rotvec", "body_pose_to_world", "body_pose_facing_xy"]
