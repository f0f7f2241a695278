"""The wire schema: every FreeCap frame as versioned msgpack, on the bus and on disk alike.

A frame is a msgpack map with, at least::

    {"schema": "freecap.<kind>", "v": [MAJOR, MINOR], "t": <capture time s>, "seq": <int>, ...}

numpy arrays travel as maps ``{"nd": "<f4", "shape": [N, 3], "data": <bytes>}``: a
little-endian numpy dtype string, the shape, and the C-order raw bytes. No pickle, ever.

A decoder rejects an unknown schema name or an unknown MAJOR version with
:class:`WireError`; a newer MINOR version of a known schema is accepted (new fields are
ignored). Documented in ``docs/formats.md``; golden bytes in ``tests/services/bus/test_schema.py``
pin it.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from freecap_core.errors import FrameError
from freecap_core.frames import (
    CameraEstimate,
    CameraKeypoints,
    FusedPersons,
    LidarPersons,
    LidarSweep,
    PersonResult,
    PoseResults,
)

#: Largest frame a decoder accepts, bytes (a 2M-point sweep is 32 MB).
MAX_FRAME_BYTES = 64 * 1024 * 1024
#: Largest array (elements) inside a frame.
MAX_ARRAY_ELEMENTS = 16 * 1024 * 1024
_ALLOWED_DTYPES = {"<f4", "<f8", "<i4", "<i8", "<u1", "<u2", "<u4", "|u1", "|b1", "<i2"}
_DTYPES = {d: np.dtype(d) for d in _ALLOWED_DTYPES}


class WireError(FrameError):
    """A frame could not be decoded: not msgpack, unknown schema or version, bad field."""


# ------------------------------------------------------------------ arrays
def encode_array(a: np.ndarray) -> dict:
    """numpy array -> ``{"nd", "shape", "data"}`` (little-endian, C order)."""
    a = np.asarray(a)
    if a.dtype.kind == "f" and a.dtype.itemsize not in (4, 8):
        a = a.astype(np.float64)
    a = np.ascontiguousarray(a.astype(a.dtype.newbyteorder("<"), copy=False))
    return {"nd": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def decode_array(obj: Any, name: str = "array") -> np.ndarray:
    """``{"nd", "shape", "data"}`` -> numpy array: a read-only view of the frame's own ``data`` bytes (no copy;
    the bytes are immutable, so the frames built from it may keep the view: ``freecap_core.frames`` copies only
    where it converts the dtype). Every check (dtype allowed, shape, element limit, byte count) raises
    :class:`WireError`."""
    if type(obj) is not dict:
        raise WireError(f"{name}: expected an array map with nd, shape, data")
    try:
        dt, shape, data = obj["nd"], obj["shape"], obj["data"]
    except KeyError:
        raise WireError(f"{name}: expected an array map with nd, shape, data") from None
    dtype = _DTYPES.get(dt) if type(dt) is str else None
    if dtype is None:
        raise WireError(f"{name}: dtype {dt!r} not allowed (use one of {sorted(_ALLOWED_DTYPES)})")
    if type(shape) not in (list, tuple) or len(shape) > 6:
        raise WireError(f"{name}: bad shape {shape!r}")
    n = 1
    for s in shape:  # Python ints: no overflow on absurd shapes
        if type(s) is not int or s < 0:
            raise WireError(f"{name}: bad shape {shape!r}")
        n *= s
    if n > MAX_ARRAY_ELEMENTS:
        raise WireError(f"{name}: {n} elements exceeds the limit of {MAX_ARRAY_ELEMENTS}")
    if type(data) is not bytes:
        if not isinstance(data, (bytes, bytearray)):
            raise WireError(f"{name}: data must be bytes")
        data = bytes(data)  # a bytearray could change under the view
    if len(data) != n * dtype.itemsize:
        raise WireError(f"{name}: {len(data)} bytes do not match shape {list(shape)} of {dt}")
    return np.frombuffer(data, dtype=dtype).reshape(shape)


def _opt_array(obj, name):
    return None if obj is None else decode_array(obj, name)


def _opt_enc(a):
    return None if a is None else encode_array(a)


def _opt_float(obj, name) -> float | None:
    """An optional number of the wire (nil -> None); anything else is a WireError."""
    if obj is None:
        return None
    if isinstance(obj, bool) or not isinstance(obj, (int, float)):
        raise WireError(f"{name}: expected a number or nil, got {type(obj).__name__}")
    return float(obj)


def _opt_bool(obj, name: str) -> bool:
    """A bool field that may be absent (nil: False)."""
    if obj is None:
        return False
    if not isinstance(obj, bool):
        raise WireError(f"{name}: expected a bool or nil, got {type(obj).__name__}")
    return obj


# ------------------------------------------------------------------ schemas
SCHEMA_VERSIONS: dict[str, tuple[int, int]] = {
    "freecap.lidar_sweep": (1, 0),
    "freecap.lidar_persons": (1, 3),  # 1.1: NaN joints, nil centroids, joint_set; 1.2: body_pose_sigma_rad;
    # 1.3: facing_llr
    "freecap.camera_keypoints": (1, 2),  # 1.1: t_sigma_s; 1.2: t_lidar_base
    "freecap.camera_estimate": (1, 2),  # 1.1: pose_cov, focal_sigma_px, status "ambiguous"; 1.2: clock_residual_s,
    # clock_residual_sigma_s, clock_in_range, status "clock_out_of_range"
    "freecap.fused_persons": (1, 1),  # 1.1: body_pose_sigma_rad
    "freecap.pose_results": (1, 1),
}


def _header(schema: str, t: float, seq: int) -> dict:
    return {"schema": schema, "v": list(SCHEMA_VERSIONS[schema]), "t": float(t), "seq": int(seq)}


def _f32(a):
    """``a`` as float32 (the wire's dtype for measured values), or None."""
    return None if a is None else np.asarray(a, np.float32)


def frame_to_dict(frame) -> dict:
    """A core frame -> its wire map (before msgpack)."""
    if isinstance(frame, LidarSweep):
        d = _header("freecap.lidar_sweep", frame.t, frame.seq)
        d.update(sensor=frame.sensor_id, points=encode_array(frame.points.astype(np.float32)))
    elif isinstance(frame, LidarPersons):
        d = _header("freecap.lidar_persons", frame.t, frame.seq)
        d.update(
            sensor=frame.sensor_id, track_ids=encode_array(frame.track_ids),
            joints=encode_array(frame.joints.astype(np.float32)),
            confidence=encode_array(frame.confidence.astype(np.float32)),
            centroids=encode_array(frame.centroids.astype(np.float32)),
            body_pose=_opt_enc(_f32(frame.body_pose)),
            body_pose_sigma_rad=_opt_enc(_f32(frame.body_pose_sigma_rad)),
        )
        if frame.facing_llr is not None:  # 1.3; absent where the source gives none (a 1.2 frame's bytes)
            d["facing_llr"] = encode_array(frame.facing_llr.astype(np.float32))
    elif isinstance(frame, CameraKeypoints):
        d = _header("freecap.camera_keypoints", frame.t, frame.seq)
        d.update(
            sensor=frame.camera_id, image_size=list(frame.image_size),
            keypoints=encode_array(frame.keypoints.astype(np.float32)),
            scores=encode_array(frame.scores.astype(np.float32)),
            K=_opt_enc(frame.K), boxes=_opt_enc(_f32(frame.boxes)),
            track_ids=_opt_enc(frame.track_ids), t_sigma_s=frame.t_sigma_s,
        )
        if frame.t_lidar_base:  # 1.2; absent: the camera's own clock (a 1.1 frame's bytes)
            d["t_lidar_base"] = True
    elif isinstance(frame, CameraEstimate):
        d = _header("freecap.camera_estimate", frame.t, frame.seq)
        d.update(
            sensor=frame.camera_id, t_lidar=float(frame.t_lidar), matches=encode_array(frame.matches),
            match_confidence=encode_array(frame.match_confidence.astype(np.float32)),
            cam_track_ids=encode_array(frame.cam_track_ids),
            R_cam_from_world=_opt_enc(frame.R_cam_from_world), t_cam_from_world=_opt_enc(frame.t_cam_from_world),
            K=encode_array(frame.K), image_size=list(frame.image_size), clock_offset_s=float(frame.clock_offset_s),
            reproj_err_px=float(frame.reproj_err_px), inliers=int(frame.inliers), status=str(frame.status),
            pose_cov=_opt_enc(frame.pose_cov), focal_sigma_px=float(frame.focal_sigma_px),
            clock_residual_s=float(frame.clock_residual_s), clock_residual_sigma_s=float(frame.clock_residual_sigma_s),
            clock_in_range=bool(frame.clock_in_range),
        )
    elif isinstance(frame, FusedPersons):
        d = _header("freecap.fused_persons", frame.t, frame.seq)
        d.update(
            person_ids=encode_array(frame.person_ids), joints=encode_array(frame.joints.astype(np.float32)),
            confidence=encode_array(frame.confidence.astype(np.float32)),
            bone_lengths=encode_array(frame.bone_lengths.astype(np.float32)),
            sensors=[list(s) for s in frame.sensors],
            body_pose=_opt_enc(_f32(frame.body_pose)),
            body_pose_sigma_rad=_opt_enc(_f32(frame.body_pose_sigma_rad)),
        )
    elif isinstance(frame, PoseResults):
        d = _header("freecap.pose_results", frame.t, frame.seq)
        d.update(shape_model=frame.shape_model, persons=[
            {
                "id": int(p.person_id), "joints": encode_array(p.joints.astype(np.float32)),
                "theta": encode_array(p.theta.astype(np.float32)), "trans": encode_array(p.trans),
                "height_m": float(p.height_m), "bone_scale": encode_array(p.bone_scale.astype(np.float32)),
                "betas": _opt_enc(p.betas), "sensors": list(p.sensors), "fit_err_m": float(p.fit_err_m),
                "confidence": _opt_enc(None if p.confidence is None else p.confidence.astype(np.float32)),
            }
            for p in frame.persons
        ])
    else:
        raise TypeError(f"not a FreeCap frame: {type(frame).__name__}")
    return d


def encode(frame) -> bytes:
    """A core frame -> msgpack bytes, ready for the bus or a recording."""
    return msgpack.packb(frame_to_dict(frame), use_bin_type=True)


def peek_schema(d: dict) -> str:
    """Check a decoded map's schema name and version; return the name."""
    if not isinstance(d, dict):
        raise WireError("frame is not a msgpack map")
    name, v = d.get("schema"), d.get("v")
    if name not in SCHEMA_VERSIONS:
        raise WireError(f"unknown schema {name!r}")
    if not isinstance(v, (list, tuple)) or len(v) != 2 or not all(isinstance(x, int) for x in v):
        raise WireError(f"{name}: bad version field {v!r}")
    if v[0] != SCHEMA_VERSIONS[name][0]:
        raise WireError(f"{name}: unsupported major version {v[0]} (this build reads {SCHEMA_VERSIONS[name][0]}.x)")
    return name


def unpack(payload: bytes) -> dict:
    """msgpack bytes -> map, with size limits; raises :class:`WireError`."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise WireError("payload is not bytes")
    if len(payload) > MAX_FRAME_BYTES:
        raise WireError(f"frame of {len(payload)} bytes exceeds the limit of {MAX_FRAME_BYTES}")
    try:
        return msgpack.unpackb(bytes(payload), raw=False, strict_map_key=True,
                               max_bin_len=MAX_FRAME_BYTES, max_str_len=1 << 20,
                               max_array_len=1 << 20, max_map_len=1 << 16)
    except Exception as exc:  # msgpack raises several unrelated types
        raise WireError(f"not valid msgpack: {type(exc).__name__}: {exc}") from None


def dict_to_frame(d: dict):
    """A wire map -> a validated core frame. Raises :class:`WireError` / FrameError."""
    name = peek_schema(d)
    try:
        t, seq = d["t"], d["seq"]
        if not isinstance(seq, int):
            raise WireError(f"{name}: seq must be an integer")
        if name == "freecap.lidar_sweep":
            return LidarSweep(d["sensor"], t, seq, decode_array(d["points"], "points"))
        if name == "freecap.lidar_persons":
            args = (d["sensor"], t, seq, decode_array(d["track_ids"], "track_ids"),
                    decode_array(d["joints"], "joints"), decode_array(d["confidence"], "confidence"))
            rest = (_opt_array(d.get("centroids"), "centroids"), _opt_array(d.get("body_pose"), "body_pose"),
                    _opt_array(d.get("body_pose_sigma_rad"), "body_pose_sigma_rad"),
                    _opt_array(d.get("facing_llr"), "facing_llr"))
            joint_set = d.get("joint_set")
            if joint_set is None:
                return LidarPersons(*args, *rest)
            if not isinstance(joint_set, (str, list)):
                raise WireError(f"{name}: joint_set must be a name or a list of SMPL joint names")
            return LidarPersons.from_joint_set(*args, joint_set, *rest)
        if name == "freecap.camera_keypoints":
            return CameraKeypoints(
                d["sensor"], t, seq, tuple(d["image_size"]), decode_array(d["keypoints"], "keypoints"),
                decode_array(d["scores"], "scores"), _opt_array(d.get("K"), "K"),
                _opt_array(d.get("boxes"), "boxes"), _opt_array(d.get("track_ids"), "track_ids"),
                _opt_float(d.get("t_sigma_s"), "t_sigma_s"), _opt_bool(d.get("t_lidar_base"), "t_lidar_base"),
            )
        if name == "freecap.camera_estimate":
            return CameraEstimate(
                d["sensor"], t, d["t_lidar"], seq, decode_array(d["matches"], "matches"),
                decode_array(d["match_confidence"], "match_confidence"),
                decode_array(d["cam_track_ids"], "cam_track_ids"),
                _opt_array(d.get("R_cam_from_world"), "R_cam_from_world"),
                _opt_array(d.get("t_cam_from_world"), "t_cam_from_world"),
                decode_array(d["K"], "K"), tuple(d["image_size"]), float(d["clock_offset_s"]),
                float(d["reproj_err_px"]), int(d["inliers"]), str(d["status"]),
                _opt_array(d.get("pose_cov"), "pose_cov"), float(d.get("focal_sigma_px", float("nan"))),
                float(d.get("clock_residual_s", float("nan"))), float(d.get("clock_residual_sigma_s", float("nan"))),
                bool(d.get("clock_in_range", True)),
            )
        if name == "freecap.fused_persons":
            return FusedPersons(
                t, seq, decode_array(d["person_ids"], "person_ids"), decode_array(d["joints"], "joints"),
                decode_array(d["confidence"], "confidence"), decode_array(d["bone_lengths"], "bone_lengths"),
                tuple(tuple(str(x) for x in s) for s in d.get("sensors", ())),
                _opt_array(d.get("body_pose"), "body_pose"),
                _opt_array(d.get("body_pose_sigma_rad"), "body_pose_sigma_rad"),
            )
        if name == "freecap.pose_results":
            persons = tuple(
                PersonResult(
                    int(p["id"]), decode_array(p["joints"], "joints"), decode_array(p["theta"], "theta"),
                    decode_array(p["trans"], "trans"), float(p["height_m"]),
                    decode_array(p["bone_scale"], "bone_scale"), _opt_array(p.get("betas"), "betas"),
                    tuple(str(s) for s in p.get("sensors", ())), float(p.get("fit_err_m", float("nan"))),
                    _opt_array(p.get("confidence"), "confidence"),
                )
                for p in d["persons"]
            )
            return PoseResults(t, seq, persons, str(d.get("shape_model", "template")))
    except WireError:
        raise
    except FrameError as exc:
        raise WireError(f"{name}: {exc}") from None
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise WireError(f"{name}: missing or malformed field ({type(exc).__name__}: {exc})") from None
    raise WireError(f"no decoder for {name}")  # pragma: no cover


def decode(payload: bytes):
    """msgpack bytes -> a validated core frame; raises :class:`WireError` on anything wrong."""
    return dict_to_frame(unpack(payload))
