"""Sensor and result frames: the data types that flow between FreeCap's stages.

Each frame validates itself on creation and raises :class:`~freecap_core.errors.FrameError`
with the field's name when something is wrong. They are plain containers of numpy arrays;
the wire encoding (msgpack) lives in ``services/bus/schema.py``.

Frames and units:
- LiDAR frames are in the world frame (= the LiDAR's own frame, z up), metres; their
  timestamps are on the LiDAR clock, which is FreeCap's reference clock, in seconds.
- Camera frames carry pixels and the camera's *own* clock (unknown offset to the LiDAR's).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .errors import FrameError, ShapeError
from .skeleton import NUM_COCO, NUM_JOINTS

#: Sanity limits: a frame beyond these is rejected as absurd, never processed.
MAX_PERSONS = 256
MAX_POINTS = 2_000_000
MAX_DETECTIONS = 256
#: A producer's 2D track ids (``CameraKeypoints.track_ids``) lie below this; the matcher numbers the tracks it splits
#: off (a track carried onto another body: ``freecap_core.matching.continuity``) from here up.
MAX_TRACK_ID = 1 << 40
#: |LidarPersons.facing_llr| above this many nats is refused: no source's evidence is that strong (the LiDAR stage's
#: votes give about 0.7 nats each and are forgotten over seconds; the cameras' prior saturates at 5.3 nats from
#: |llr| ~ 10), and the wire carries float32 (a finite float64 beyond 3.4e38 would arrive as inf and the
#: receiver would refuse the whole frame)
MAX_FACING_LLR = 1e6
#: |coordinate| above this is refused for LiDAR persons' joints and centroids (metres): the largest float32, the
#: wire's type (beyond it a finite float64 arrives as inf and the whole frame is refused on the other side)
MAX_WIRE_FLOAT = float(np.finfo(np.float32).max)


def _immutable(a: np.ndarray) -> bool:
    """Whether ``a`` can never change: read-only all the way down to an immutable ``bytes`` object (a wire
    array decoded without a copy, ``services/bus/schema.py``), so a frame may keep it instead of a copy."""
    base = a
    while type(base) is np.ndarray:
        if base.flags.writeable:
            return False
        base = base.base
    return type(base) is bytes


def _arr(name, value, shape, dtype=np.float64, finite=True, allow_nan=False, bound=None):
    """Check one field and return it read-only: ``shape`` a tuple of sizes (None: any), converted to ``dtype``
    (C order). Never aliases the caller's array (a copy), except an immutable one (:func:`_immutable`).
    ``finite``: floats must be finite; ``allow_nan`` lets missing keypoints be NaN (but never inf); ``bound``:
    a float value's magnitude must not exceed it (NaN, where allowed, passes)."""
    try:
        arr = np.ascontiguousarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise FrameError(f"{name}: cannot convert to {np.dtype(dtype).name} ({exc})") from None
    if arr is value or (type(value) is np.ndarray and np.may_share_memory(arr, value)):
        if not _immutable(arr):
            arr = arr.copy()  # never alias (and freeze) the caller's array
    got = arr.shape
    if len(got) != len(shape):
        _bad_shape(name, shape, got)
    for s, a in zip(shape, got):
        if s is not None and s != a:
            _bad_shape(name, shape, got)
    if (finite or bound is not None) and arr.dtype.kind == "f" and arr.size:
        # one BLAS call for the usual all-finite, in-bound case (a NaN or inf makes the sum of squares NaN or inf;
        # a sum within bound**2 has every value within bound); any other is checked element by element
        ss = np.vdot(arr, arr)
        if not (math.isfinite(ss) and (bound is None or ss <= bound * bound)):
            if finite:
                bad = np.isinf(arr) if allow_nan else ~np.isfinite(arr)
                if bad.any():
                    raise FrameError(f"{name}: contains {'inf' if allow_nan else 'NaN or inf'}")
            if bound is not None and np.any(np.abs(arr) > bound):
                raise FrameError(f"{name}: a value beyond +-{bound:g}")
    if arr.flags.writeable:
        arr.setflags(write=False)
    return arr


def _outside_unit_interval(a: np.ndarray) -> bool:
    """Whether any value of ``a`` (finite: checked by :func:`_arr` first) lies outside [0, 1] (two reductions)."""
    return bool(a.size) and bool(a.min() < 0 or a.max() > 1)


def _bad_shape(name, shape, got):
    want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
    raise FrameError(f"{name}: expected shape {want}, got {got}")


def _check_time(name, t):
    try:
        ok = isinstance(t, (int, float, np.floating, np.integer)) and math.isfinite(t)
    except OverflowError:  # an int beyond float's range
        ok = False
    if not ok:
        raise FrameError(f"{name}: timestamp must be a finite number of seconds, got {t!r}")
    return float(t)


def _check_image_size(value) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in value)
    except (TypeError, ValueError):
        raise FrameError(f"image_size: expected (width, height), got {value!r}") from None
    if not (0 < w <= 16384 and 0 < h <= 16384):
        raise FrameError(f"image_size: {w}x{h} is not a plausible image size")
    return w, h


def _check_id(name, value):
    if not isinstance(value, str) or not value or len(value) > 64 or not all(c.isalnum() or c in "-_." for c in value):
        raise FrameError(f"{name}: ids are 1-64 characters of [A-Za-z0-9._-], got {value!r}")
    return value


@dataclass(frozen=True)
class LidarSweep:
    """One LiDAR sweep: ``points`` (N, 4) float32 x, y, z metres (world/LiDAR frame) and intensity."""

    sensor_id: str
    t: float
    seq: int
    points: np.ndarray

    def __post_init__(self):
        _check_id("sensor_id", self.sensor_id)
        object.__setattr__(self, "t", _check_time("t", self.t))
        p = _arr("points", self.points, (None, 4), np.float32)
        if len(p) > MAX_POINTS:
            raise FrameError(f"points: {len(p)} points exceeds the limit of {MAX_POINTS}")
        object.__setattr__(self, "points", p)


@dataclass(frozen=True)
class LidarPersons:
    """People found in one LiDAR sweep, with 3D keypoints.

    track_ids (P,) int64 stable over time; joints (P, 24, 3) metres in the world frame
    (SMPL-24 order), NaN for a joint the source does not give (its confidence is then set to
    0); confidence (P, 24) in [0, 1]; centroids (P, 3) metres (of the person's points), or
    None / a NaN row where the source has none: then derived as the mean of the person's
    given joints; body_pose optional (P, 24, 3) local axis-angle (radians) from a 3D pose
    model, body_pose_sigma_rad optional (P, 24) its expected angular error per joint (radians,
    only with body_pose). facing_llr optional (P,) nats: the source's own evidence that each person faces the
    way its joints give rather than turned round (``log p(data | as given) - log p(data | turned round)``;
    the LiDAR stage's votes, :attr:`freecap_core.lidar_pose.LidarPersonsStage.facing_vote_llr`, untempered),
    NaN for a person without any, its magnitude at most :data:`MAX_FACING_LLR` (1e6 nats; joints and centroids
    within :data:`MAX_WIRE_FLOAT`, float32's range, the wire's type); :func:`freecap_core.lidar_pose.turn_persons_round` negates it with the
    person; the cameras' front/back test takes it as its prior (:mod:`freecap_core.camera_facing`). A source
    with fewer joints (COCO-17, a subset of SMPL-24) builds the frame with :meth:`from_joint_set`.
    """

    sensor_id: str
    t: float
    seq: int
    track_ids: np.ndarray
    joints: np.ndarray
    confidence: np.ndarray
    centroids: np.ndarray | None = None
    body_pose: np.ndarray | None = None
    body_pose_sigma_rad: np.ndarray | None = None
    facing_llr: np.ndarray | None = None

    def __post_init__(self):
        _check_id("sensor_id", self.sensor_id)
        object.__setattr__(self, "t", _check_time("t", self.t))
        ids = _arr("track_ids", self.track_ids, (None,), np.int64)
        n = len(ids)
        if n > MAX_PERSONS:
            raise FrameError(f"track_ids: {n} persons exceeds the limit of {MAX_PERSONS}")
        if len(np.unique(ids)) != n:
            raise FrameError("track_ids: duplicate track ids in one frame")
        object.__setattr__(self, "track_ids", ids)
        joints = _arr("joints", self.joints, (n, NUM_JOINTS, 3), allow_nan=True, bound=MAX_WIRE_FLOAT)
        object.__setattr__(self, "joints", joints)
        conf = _arr("confidence", self.confidence, (n, NUM_JOINTS))
        if _outside_unit_interval(conf):
            raise FrameError("confidence: values must lie in [0, 1]")
        given = np.all(np.isfinite(joints), axis=-1)
        if not np.all(given):  # a joint not given: all three coordinates NaN, confidence 0
            joints = np.where(given[..., None], joints, np.nan)
            joints.setflags(write=False)
            object.__setattr__(self, "joints", joints)
            conf = np.where(given, conf, 0.0)
            conf.setflags(write=False)
        object.__setattr__(self, "confidence", conf)
        if self.centroids is None:
            cen = np.full((n, 3), np.nan)
        else:
            cen = np.array(_arr("centroids", self.centroids, (n, 3), allow_nan=True, bound=MAX_WIRE_FLOAT))
        missing = ~np.all(np.isfinite(cen), axis=-1)
        if np.any(missing):
            if np.any(missing & ~np.any(given, axis=-1)):
                raise FrameError("centroids: a person has neither a centroid nor any joint to derive it from")
            cnt = given.sum(-1)
            mean = np.where(given[..., None], joints, 0.0).sum(1) / np.maximum(cnt, 1)[:, None]
            cen[missing] = mean[missing]
        cen.setflags(write=False)
        object.__setattr__(self, "centroids", cen)
        _check_body_pose(self, n)
        if self.facing_llr is not None:  # NaN: no evidence for that person; inf, or beyond MAX_FACING_LLR, is
            # refused (no evidence is certain, nor that strong; and the wire's float32 would make it inf)
            object.__setattr__(self, "facing_llr", _arr("facing_llr", self.facing_llr, (n,), allow_nan=True,
                                                        bound=MAX_FACING_LLR))

    @classmethod
    def from_joint_set(cls, sensor_id: str, t: float, seq: int, track_ids, joints, confidence, joint_set,
                       centroids=None, body_pose=None, body_pose_sigma_rad=None, facing_llr=None) -> LidarPersons:
        """A frame from a source with another joint set: joints (P, K, 3) metres world and confidence
        (P, K) of ``joint_set`` (``"coco17"``, ``"smpl24"`` or a list of SMPL-24 joint names; the
        mapping is :func:`freecap_core.joint_sets.to_smpl24`), missing joints NaN / confidence 0."""
        from .joint_sets import to_smpl24

        try:
            J = np.asarray(joints, float)
            c = np.asarray(confidence, float)
        except (TypeError, ValueError) as exc:
            raise FrameError(f"joints / confidence: cannot convert to float ({exc})") from None
        if np.any(np.isinf(J)):
            raise FrameError("joints: contains inf")
        J24, c24 = to_smpl24(J, c, joint_set)
        return cls(sensor_id, t, seq, track_ids, J24, c24, centroids, body_pose, body_pose_sigma_rad, facing_llr)

    @property
    def num_persons(self) -> int:
        return len(self.track_ids)


@dataclass(frozen=True)
class CameraKeypoints:
    """2D people seen by one camera in one frame.

    t is the capture time on the camera's own clock (s). image_size (width, height) px.
    K (3, 3) px when the camera knows it, else None. keypoints (D, 17, 2) px COCO-17
    (NaN where not detected); scores (D, 17) in [0, 1] (0 where not detected); boxes
    optional (D, 4) x0, y0, x1, y1 px; track_ids optional (D,) when the producer tracks (< 2^40; -1: untracked).
    t_sigma_s: the 1-sigma uncertainty (s) of ``t`` when the producer knows it (a phone stamped on the
    host clock through its clock sync: half the best round trip plus the drift since), else None
    (unknown: e.g. stamped on arrival, or a file's nominal frame times).
    t_lidar_base: True when the producer moved ``t`` onto the LiDAR's declared time base (``t_host - epoch_wall +
    t0``, ``services.bus.service.lidar_time_base``): the camera's clock offset to the LiDAR is then 0 within
    ``t_sigma_s``. False (the default): ``t`` is on the camera's own clock (a file, a synthetic camera, a host-clock
    source before the LiDAR declared its time base), and its offset is the matcher's to find.
    Detections come in no particular order and carry no identity otherwise.
    """

    camera_id: str
    t: float
    seq: int
    image_size: tuple[int, int]
    keypoints: np.ndarray
    scores: np.ndarray
    K: np.ndarray | None = None
    boxes: np.ndarray | None = None
    track_ids: np.ndarray | None = None
    t_sigma_s: float | None = None
    t_lidar_base: bool = False

    def __post_init__(self):
        _check_id("camera_id", self.camera_id)
        if not isinstance(self.t_lidar_base, (bool, np.bool_)):
            raise FrameError(f"t_lidar_base: expected a bool, got {type(self.t_lidar_base).__name__}")
        object.__setattr__(self, "t_lidar_base", bool(self.t_lidar_base))
        object.__setattr__(self, "t", _check_time("t", self.t))
        if self.t_sigma_s is not None:
            sig = _check_time("t_sigma_s", self.t_sigma_s)
            if not 0.0 <= sig <= 3600.0:
                raise FrameError(f"t_sigma_s: {sig!r} s is not a plausible time uncertainty (0 to 3600 s)")
            object.__setattr__(self, "t_sigma_s", sig)
        object.__setattr__(self, "image_size", _check_image_size(self.image_size))
        kp = _arr("keypoints", self.keypoints, (None, NUM_COCO, 2), allow_nan=True)
        d = len(kp)
        if d > MAX_DETECTIONS:
            raise FrameError(f"keypoints: {d} detections exceeds the limit of {MAX_DETECTIONS}")
        object.__setattr__(self, "keypoints", kp)
        sc = _arr("scores", self.scores, (d, NUM_COCO))
        if _outside_unit_interval(sc):
            raise FrameError("scores: values must lie in [0, 1]")
        object.__setattr__(self, "scores", sc)
        if self.K is not None:
            K = _arr("K", self.K, (3, 3))
            if K[0, 0] <= 0 or K[1, 1] <= 0:
                raise FrameError("K: focal lengths must be > 0")
            object.__setattr__(self, "K", K)
        if self.boxes is not None:
            object.__setattr__(self, "boxes", _arr("boxes", self.boxes, (d, 4)))
        if self.track_ids is not None:
            tids = _arr("track_ids", self.track_ids, (d,), np.int64)
            if len(tids) and int(tids.max()) >= MAX_TRACK_ID:
                raise FrameError(f"track_ids: ids must be < 2^40 (from there up they are the matcher's), got {int(tids.max())}")
            object.__setattr__(self, "track_ids", tids)

    @property
    def num_detections(self) -> int:
        return len(self.keypoints)


@dataclass(frozen=True)
class CameraEstimate:
    """What the matcher says about one camera frame.

    t is the camera frame's capture time on the camera clock; t_lidar the same instant on the
    LiDAR clock (t + clock_offset_s). matches (M, 2) int64 rows (LiDAR track id, camera
    detection index in the frame); match_confidence (M,) in [0, 1]; cam_track_ids (M,) the 2D
    track of each matched detection. R_cam_from_world (3, 3) and t_cam_from_world (3,) metres,
    or None when there is no solution; K (3, 3) px as estimated; reproj_err_px the median
    re-projection error of matched joints; inliers the number of PnP inlier joints.
    status: ``ok`` | ``ambiguous`` (a pose, but the data admit another: e.g. mirrored with one or two
    people, or a focal length the data cannot pin yet; not for fusion) | ``tracking`` | ``searching`` |
    ``lost`` | ``no_solution``. pose_cov (6, 6) or None: covariance of (rotation vector error rad, camera
    centre m, world frame) of the reported pose, from the fit's information inflated by its residuals;
    focal_sigma_px: the focal length's standard deviation, px (0 when K is given, NaN: unknown).
    clock_residual_s / clock_residual_sigma_s: the camera's clock offset to the LiDAR as observed (the declared
    offset where the matcher does not search it), and its 1-sigma spread, s (NaN: not known yet); clock_in_range: whether the matcher's offset search reaches it
    (False with status ``clock_out_of_range``: freecap_core/matching/clock_range.py; a pose found under such a
    clock, which matches LiDAR people of another instant, says ``clock_out_of_range`` too and is not fused).
    """

    camera_id: str
    t: float
    t_lidar: float
    seq: int
    matches: np.ndarray
    match_confidence: np.ndarray
    cam_track_ids: np.ndarray
    R_cam_from_world: np.ndarray | None
    t_cam_from_world: np.ndarray | None
    K: np.ndarray
    image_size: tuple[int, int]
    clock_offset_s: float = 0.0
    reproj_err_px: float = float("nan")
    inliers: int = 0
    status: str = "ok"  # ok | ambiguous | tracking | searching | lost | no_solution | clock_out_of_range
    pose_cov: np.ndarray | None = None
    focal_sigma_px: float = float("nan")
    clock_residual_s: float = float("nan")
    clock_residual_sigma_s: float = float("nan")
    clock_in_range: bool = True

    def __post_init__(self):
        _check_id("camera_id", self.camera_id)
        object.__setattr__(self, "t", _check_time("t", self.t))
        object.__setattr__(self, "t_lidar", _check_time("t_lidar", self.t_lidar))
        object.__setattr__(self, "image_size", _check_image_size(self.image_size))
        m = _arr("matches", self.matches, (None, 2), np.int64)
        object.__setattr__(self, "matches", m)
        object.__setattr__(self, "match_confidence", _arr("match_confidence", self.match_confidence, (len(m),)))
        object.__setattr__(self, "cam_track_ids", _arr("cam_track_ids", self.cam_track_ids, (len(m),), np.int64))
        if (self.R_cam_from_world is None) != (self.t_cam_from_world is None):
            raise FrameError("R_cam_from_world and t_cam_from_world must both be given or both be None")
        if self.R_cam_from_world is not None:
            object.__setattr__(self, "R_cam_from_world", _arr("R_cam_from_world", self.R_cam_from_world, (3, 3)))
            object.__setattr__(self, "t_cam_from_world", _arr("t_cam_from_world", self.t_cam_from_world, (3,)))
        object.__setattr__(self, "K", _arr("K", self.K, (3, 3)))
        if self.pose_cov is not None:
            object.__setattr__(self, "pose_cov", _arr("pose_cov", self.pose_cov, (6, 6)))

    @classmethod
    def from_own_arrays(cls, *, matches, match_confidence, cam_track_ids, R_cam_from_world, t_cam_from_world, K,
                        **scalars) -> CameraEstimate:
        """Build an estimate with a pose from arrays the caller made itself, skipping most of the checks.

        For the matcher's per-frame output (about 25 us less than the checked constructor): the
        scalar fields come from an already validated camera frame, the arrays are the caller's own
        (int64 matches (M, 2), float64 everything else). Shapes and finiteness are still checked in
        one pass; the pose and K are copied. Raises :class:`FrameError` like the constructor.
        """
        R = np.array(R_cam_from_world, np.float64)
        t = np.array(t_cam_from_world, np.float64)
        K = np.array(K, np.float64)
        m = len(matches)
        if (R.shape != (3, 3) or t.shape != (3,) or K.shape != (3, 3) or matches.shape != (m, 2)
                or matches.dtype != np.int64 or cam_track_ids.dtype != np.int64
                or match_confidence.shape != (m,) or cam_track_ids.shape != (m,)):
            return cls(matches=matches, match_confidence=match_confidence, cam_track_ids=cam_track_ids,
                       R_cam_from_world=R, t_cam_from_world=t, K=K, **scalars)  # the checked path says what is wrong
        if not np.isfinite(R.sum() + t.sum() + K.sum() + match_confidence.sum()):
            raise FrameError("R_cam_from_world, t_cam_from_world, K or match_confidence: not finite")
        obj = object.__new__(cls)
        fields = dict(scalars, matches=matches, match_confidence=match_confidence, cam_track_ids=cam_track_ids,
                      R_cam_from_world=R, t_cam_from_world=t, K=K)
        for f in _CAMERA_ESTIMATE_FIELDS:
            if f in fields:
                object.__setattr__(obj, f, fields.pop(f))
            elif _CAMERA_ESTIMATE_DEFAULTS[f] is dataclasses.MISSING:
                raise TypeError(f"CameraEstimate.from_own_arrays: missing field {f!r}")
            else:
                object.__setattr__(obj, f, _CAMERA_ESTIMATE_DEFAULTS[f])
        if fields:
            raise TypeError(f"CameraEstimate.from_own_arrays: unknown fields {sorted(fields)}")
        return obj

    @property
    def has_pose(self) -> bool:
        return self.R_cam_from_world is not None


_CAMERA_ESTIMATE_FIELDS = tuple(f.name for f in dataclasses.fields(CameraEstimate))
_CAMERA_ESTIMATE_DEFAULTS = {f.name: f.default for f in dataclasses.fields(CameraEstimate)}


@dataclass(frozen=True)
class FusedPersons:
    """Fused 3D joints of every person at one LiDAR time ``t`` (LiDAR clock, s).

    person_ids (P,) int64 (= LiDAR track ids); joints (P, 24, 3) metres world frame;
    confidence (P, 24) in [0, 1]; bone_lengths (P, 23) metres (the per-track estimate held
    steady by the fuser); sensors: per person, the ids of the sensors that contributed;
    body_pose optional (P, 24, 3) local axis-angle (radians) passed through from the LiDAR
    pose model (the SMPL solver's prior for twists that joints cannot show), body_pose_sigma_rad
    optional (P, 24) its expected angular error per joint (radians).
    """

    t: float
    seq: int
    person_ids: np.ndarray
    joints: np.ndarray
    confidence: np.ndarray
    bone_lengths: np.ndarray
    sensors: tuple[tuple[str, ...], ...] = ()
    body_pose: np.ndarray | None = None
    body_pose_sigma_rad: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "t", _check_time("t", self.t))
        ids = _arr("person_ids", self.person_ids, (None,), np.int64)
        n = len(ids)
        if n > MAX_PERSONS:
            raise FrameError(f"person_ids: {n} persons exceeds the limit of {MAX_PERSONS}")
        object.__setattr__(self, "person_ids", ids)
        object.__setattr__(self, "joints", _arr("joints", self.joints, (n, NUM_JOINTS, 3)))
        conf = _arr("confidence", self.confidence, (n, NUM_JOINTS))
        if _outside_unit_interval(conf):
            raise FrameError("confidence: values must lie in [0, 1]")
        object.__setattr__(self, "confidence", conf)
        object.__setattr__(self, "bone_lengths", _arr("bone_lengths", self.bone_lengths, (n, NUM_JOINTS - 1)))
        sensors = tuple(tuple(str(x) for x in s) for s in self.sensors) if self.sensors else tuple(() for _ in range(n))
        if len(sensors) != n:
            raise FrameError(f"sensors: {len(sensors)} entries for {n} persons")
        object.__setattr__(self, "sensors", sensors)
        _check_body_pose(self, n)


def _check_body_pose(frame, n: int) -> None:
    """Validate a frame's optional body_pose (n, 24, 3) and body_pose_sigma_rad (n, 24) (> 0, only with a pose)."""
    if frame.body_pose is not None:
        object.__setattr__(frame, "body_pose", _arr("body_pose", frame.body_pose, (n, NUM_JOINTS, 3)))
    if frame.body_pose_sigma_rad is not None:
        if frame.body_pose is None:
            raise FrameError("body_pose_sigma_rad: given without a body_pose")
        sig = _arr("body_pose_sigma_rad", frame.body_pose_sigma_rad, (n, NUM_JOINTS))
        if np.any(sig <= 0):
            raise FrameError("body_pose_sigma_rad: values must be > 0 (radians)")
        object.__setattr__(frame, "body_pose_sigma_rad", sig)


@dataclass(frozen=True)
class PersonResult:
    """Fused joints and SMPL parameters of one person at one LiDAR time.

    joints (24, 3) metres world frame; theta (24, 3) axis-angle radians (theta[0] global
    orientation in the world frame); trans (3,) metres world (pelvis position); betas (10,)
    when an SMPL model was used else None; bone_scale (23,) per-bone scale of the FreeCap
    template for ``height_m``; sensors: ids of the sensors that contributed; confidence
    optional (24,) in [0, 1], the fused joints' (0: no sensor saw the joint, its position is
    the template posed by the others).
    """

    person_id: int
    joints: np.ndarray
    theta: np.ndarray
    trans: np.ndarray
    height_m: float
    bone_scale: np.ndarray
    betas: np.ndarray | None = None
    sensors: tuple[str, ...] = ()
    fit_err_m: float = float("nan")
    confidence: np.ndarray | None = None

    def __post_init__(self):
        object.__setattr__(self, "joints", _arr("joints", self.joints, (NUM_JOINTS, 3)))
        if self.confidence is not None:
            conf = _arr("confidence", self.confidence, (NUM_JOINTS,))
            if _outside_unit_interval(conf):
                raise FrameError("confidence: values must lie in [0, 1]")
            object.__setattr__(self, "confidence", conf)
        object.__setattr__(self, "theta", _arr("theta", self.theta, (NUM_JOINTS, 3)))
        object.__setattr__(self, "trans", _arr("trans", self.trans, (3,)))
        object.__setattr__(self, "bone_scale", _arr("bone_scale", self.bone_scale, (NUM_JOINTS - 1,)))
        if self.betas is not None:
            object.__setattr__(self, "betas", _arr("betas", self.betas, (None,)))

    @classmethod
    def many(cls, *, person_ids, joints, theta, trans, height_m, bone_scale, sensors, fit_err_m, betas=None,
             confidence=None) -> tuple[PersonResult, ...]:
        """The P results of one frame from stacked arrays, checked once for all of them.

        person_ids (P,) int; joints (P, 24, 3) metres world; theta (P, 24, 3) radians; trans (P, 3) metres;
        height_m (P,) metres; bone_scale (P, 23); sensors: P tuples of sensor ids; fit_err_m (P,) metres;
        betas (P, B) or None; confidence (P, 24) in [0, 1] or None. The same checks as the constructor's
        (shapes, finite values, confidence range; :class:`FrameError` names the field), one per field instead
        of one per person; each result's arrays are read-only rows of one copy per field. Equal, field for
        field, to ``PersonResult(...)`` per person.
        """
        ids = _arr("person_id", person_ids, (None,), np.int64)
        n = len(ids)
        J = _arr("joints", joints, (n, NUM_JOINTS, 3))
        th = _arr("theta", theta, (n, NUM_JOINTS, 3))
        T = _arr("trans", trans, (n, 3))
        h = _arr("height_m", height_m, (n,), finite=False)
        bs = _arr("bone_scale", bone_scale, (n, NUM_JOINTS - 1))
        err = _arr("fit_err_m", fit_err_m, (n,), finite=False)
        B = None if betas is None else _arr("betas", betas, (n, None))
        conf = None
        if confidence is not None:
            conf = _arr("confidence", confidence, (n, NUM_JOINTS))
            if _outside_unit_interval(conf):
                raise FrameError("confidence: values must lie in [0, 1]")
        if len(sensors) != n:
            raise FrameError(f"sensors: {len(sensors)} entries for {n} persons")
        out = []
        for k in range(n):
            r = object.__new__(cls)
            for name, value in (("person_id", int(ids[k])), ("joints", J[k]), ("theta", th[k]), ("trans", T[k]),
                                ("height_m", float(h[k])), ("bone_scale", bs[k]),
                                ("betas", None if B is None else B[k]), ("sensors", tuple(sensors[k])),
                                ("fit_err_m", float(err[k])), ("confidence", None if conf is None else conf[k])):
                object.__setattr__(r, name, value)
            out.append(r)
        return tuple(out)


@dataclass(frozen=True)
class PoseResults:
    """All people's results at one LiDAR time ``t`` (LiDAR clock, s)."""

    t: float
    seq: int
    persons: tuple[PersonResult, ...] = field(default_factory=tuple)
    shape_model: str = "template"  # "template" (bone scales only) or "smpl" (betas + mesh)

    def __post_init__(self):
        object.__setattr__(self, "t", _check_time("t", self.t))
        if len(self.persons) > MAX_PERSONS:
            raise FrameError(f"persons: {len(self.persons)} exceeds the limit of {MAX_PERSONS}")


__all__ = [
    "LidarSweep", "LidarPersons", "CameraKeypoints", "CameraEstimate", "FusedPersons", "PersonResult", "PoseResults",
    "FrameError", "ShapeError", "MAX_PERSONS", "MAX_POINTS", "MAX_DETECTIONS", "MAX_FACING_LLR", "MAX_WIRE_FLOAT",
]
