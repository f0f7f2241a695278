"""Ground truth of a synthetic scene, computed from the motion model (never from the noisy stand-ins).

Saved as one ``.npz`` (no pickle; ``allow_pickle=False`` on load). Keys (documented in
``docs/synthetic.md``): scene-wide arrays under their own names, camera arrays under
``cam::<camera_id>::<field>``, LiDAR point labels under ``points::<field>``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ShapeError


@dataclass
class CameraTruth:
    """True state of one camera over its emitted frames (frame index = ``CameraKeypoints.seq``).

    Needed for evaluation: t_lidar (Fc,) LiDAR clock s of each frame, and for pose errors
    R_cam_from_world (Fc, 3, 3), t_cam_from_world (Fc, 3) metres. Optional (None when an
    outside data set does not have them): det_frame / det_person (Dtot,) int64 flat: frame
    index and true person id (-1 = false positive) of every emitted detection, in emission
    order (matching accuracy needs them); clock_offset_s (``t_lidar = t_cam + clock_offset_s``,
    the clock error needs it); fps, reports_K, width, height px, trajectory, K (3, 3) true
    intrinsics px, t_cam (Fc,) camera clock s, dist (5,) OpenCV distortion (None = pinhole).
    """

    camera_id: str
    t_lidar: np.ndarray
    R_cam_from_world: np.ndarray | None = None
    t_cam_from_world: np.ndarray | None = None
    det_frame: np.ndarray | None = None
    det_person: np.ndarray | None = None
    clock_offset_s: float | None = None
    fps: float | None = None
    reports_K: bool | None = None
    width: int | None = None
    height: int | None = None
    trajectory: str | None = None
    K: np.ndarray | None = None
    t_cam: np.ndarray | None = None
    dist: np.ndarray | None = None
    _starts: np.ndarray | None = field(default=None, repr=False, compare=False)

    def __post_init__(self):
        self.t_lidar = np.asarray(self.t_lidar, float)
        if (self.R_cam_from_world is None) != (self.t_cam_from_world is None):
            raise ShapeError(f"camera {self.camera_id}: R_cam_from_world and t_cam_from_world go together")
        if (self.det_frame is None) != (self.det_person is None):
            raise ShapeError(f"camera {self.camera_id}: det_frame and det_person go together")
        if self.det_frame is None:
            return
        counts = np.bincount(self.det_frame, minlength=len(self.t_lidar)) if len(self.det_frame) else \
            np.zeros(len(self.t_lidar), np.int64)
        if len(self.det_frame) and np.any(np.diff(self.det_frame) < 0):
            raise ShapeError(f"camera {self.camera_id}: det_frame must be sorted by frame index")
        self._starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)

    @property
    def has_detections(self) -> bool:
        """Whether the truth says which person each detection is (matching accuracy can be scored)."""
        return self.det_frame is not None

    @property
    def num_frames(self) -> int:
        return len(self.t_lidar)

    def detection_persons(self, frame_index: int) -> np.ndarray:
        """(D,) int64 true person id of each detection of frame ``frame_index``, in frame order; -1 = false positive."""
        if self.det_frame is None:
            raise ShapeError(f"camera {self.camera_id}: the truth has no per-detection persons")
        if not 0 <= frame_index < self.num_frames:
            raise IndexError(f"camera {self.camera_id}: frame {frame_index} outside 0..{self.num_frames - 1}")
        return self.det_person[self._starts[frame_index]:self._starts[frame_index + 1]]

    def center_world(self) -> np.ndarray:
        """Camera centres (Fc, 3) world metres."""
        return -np.einsum("fji,fj->fi", self.R_cam_from_world, self.t_cam_from_world)


_CAM_ARRAYS = ("K", "t_cam", "t_lidar", "R_cam_from_world", "t_cam_from_world", "det_frame", "det_person")
_CAM_META = ("fps", "clock_offset_s", "reports_K", "width", "height", "trajectory")
_SCENE_ARRAYS = ("person_ids", "heights_m", "bone_scale", "offsets", "lidar_t", "joints", "theta", "trans", "present")
_REQUIRED = ("person_ids", "lidar_t", "joints")


@dataclass
class GroundTruth:
    """The truth of one capture (a synthetic scene's, or an outside data set's).

    Needed for evaluation: person_ids (P,) int64 (== the LiDAR track ids), lidar_t (F,) LiDAR
    clock s (sweep times), joints (F, P, 24, 3) m world (NaN where absent or not annotated).
    Optional (None when not known): theta (F, P, 24, 3) axis-angle (the angle errors need it),
    present (F, P) bool (default: the person has a finite joint), trans (F, P, 3) pelvis m
    world, heights_m (P,), bone_scale (P, 23), offsets (P, 24, 3) m rest-pose bone offsets,
    lidar_hz (default: from lidar_t), lidar_sensor_id. cameras: id -> :class:`CameraTruth`.
    Point labels (when point clouds were simulated): per sweep seq, the indices of the points
    that hit a person and that person's id (all other points: ground, -1).
    """

    person_ids: np.ndarray
    lidar_t: np.ndarray
    joints: np.ndarray
    theta: np.ndarray | None = None
    present: np.ndarray | None = None
    trans: np.ndarray | None = None
    heights_m: np.ndarray | None = None
    bone_scale: np.ndarray | None = None
    offsets: np.ndarray | None = None
    lidar_hz: float | None = None
    lidar_sensor_id: str = "lidar0"
    cameras: dict[str, CameraTruth] = field(default_factory=dict)
    motions: tuple[str, ...] = ()
    metadata: dict = field(default_factory=dict)
    #: sweep seq -> (indices (M,) int64 of person points in that sweep, person id (M,) int64, num points)
    point_labels_by_seq: dict[int, tuple[np.ndarray, np.ndarray, int]] = field(default_factory=dict)

    def __post_init__(self):
        self.person_ids = np.asarray(self.person_ids, np.int64)
        self.lidar_t = np.asarray(self.lidar_t, float)
        self.joints = np.asarray(self.joints, float)
        F, P = len(self.lidar_t), len(self.person_ids)
        if self.joints.shape != (F, P, 24, 3):
            raise ShapeError(f"GroundTruth.joints: expected ({F}, {P}, 24, 3), got {self.joints.shape}")
        if self.present is None:
            self.present = np.any(np.isfinite(self.joints).all(-1), axis=-1)
        if self.lidar_hz is None:
            self.lidar_hz = float(1.0 / np.median(np.diff(self.lidar_t))) if F >= 2 else 10.0

    @property
    def num_people(self) -> int:
        return len(self.person_ids)

    def joints_at(self, t_lidar: float) -> np.ndarray:
        """(P, 24, 3) world joints linearly interpolated at LiDAR time ``t_lidar``; NaN outside the sweeps or absent."""
        t = float(t_lidar)
        ts = self.lidar_t
        if len(ts) == 0 or t < ts[0] - 1e-9 or t > ts[-1] + 1e-9:
            return np.full(self.joints.shape[1:], np.nan)
        i = int(np.clip(np.searchsorted(ts, t) - 1, 0, max(len(ts) - 2, 0)))
        if len(ts) == 1:
            return self.joints[0].copy()
        w = np.clip((t - ts[i]) / (ts[i + 1] - ts[i]), 0.0, 1.0)
        out = self.joints[i] * (1 - w) + self.joints[i + 1] * w
        absent = ~(self.present[i] & self.present[i + 1])
        out[absent] = np.nan
        return out

    def point_labels(self, seq: int) -> np.ndarray:
        """(N,) int64 person id of every point of LiDAR sweep ``seq`` (-1 = not a person)."""
        if seq not in self.point_labels_by_seq:
            raise KeyError(f"sweep {seq}: no point labels (simulate the scene with points=True)")
        idx, pid, n = self.point_labels_by_seq[seq]
        out = np.full(n, -1, np.int64)
        out[idx] = pid
        return out

    # ------------------------------------------------------------------ I/O
    def save(self, path: str | os.PathLike) -> None:
        """Write the truth to one ``.npz`` atomically (temp file + rename)."""
        path = Path(path)
        arrays: dict[str, np.ndarray] = {k: np.asarray(getattr(self, k)) for k in _SCENE_ARRAYS
                                         if getattr(self, k) is not None}
        meta = {"lidar_sensor_id": self.lidar_sensor_id, "lidar_hz": self.lidar_hz, "motions": list(self.motions),
                "metadata": self.metadata, "cameras": {}}
        for cid, c in self.cameras.items():
            meta["cameras"][cid] = {k: getattr(c, k) for k in _CAM_META if getattr(c, k) is not None}
            for k in _CAM_ARRAYS:
                if getattr(c, k) is not None:
                    arrays[f"cam::{cid}::{k}"] = np.asarray(getattr(c, k))
            if c.dist is not None:
                arrays[f"cam::{cid}::dist"] = np.asarray(c.dist, float)
        if self.point_labels_by_seq:
            seqs = np.array(sorted(self.point_labels_by_seq), np.int64)
            arrays["points::seq"] = seqs
            arrays["points::count"] = np.array([self.point_labels_by_seq[s][2] for s in seqs], np.int64)
            arrays["points::num_labelled"] = np.array([len(self.point_labels_by_seq[s][0]) for s in seqs], np.int64)
            arrays["points::index"] = np.concatenate([self.point_labels_by_seq[s][0] for s in seqs]).astype(np.int32)
            arrays["points::person"] = np.concatenate([self.point_labels_by_seq[s][1] for s in seqs]).astype(np.int16)
        arrays["meta_json"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
        tmp = path.with_name(path.name + ".tmp")
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> GroundTruth:
        """Read a truth file written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta_json"]).decode()) if "meta_json" in z.files else {}
            missing = [k for k in _REQUIRED if k not in z.files]
            if missing:
                raise KeyError(f"ground truth: missing {missing} (needed: {list(_REQUIRED)})")
            kw = {k: z[k] for k in _SCENE_ARRAYS if k in z.files}
            cams = {}
            for cid, m in meta.get("cameras", {}).items():
                dist = z[f"cam::{cid}::dist"] if f"cam::{cid}::dist" in z.files else None
                arr = {k: z[f"cam::{cid}::{k}"] for k in _CAM_ARRAYS if f"cam::{cid}::{k}" in z.files}
                cams[cid] = CameraTruth(camera_id=cid, **{k: v for k, v in m.items() if k in _CAM_META}, **arr,
                                        dist=dist)
            labels = {}
            if "points::seq" in z.files:
                starts = np.concatenate([[0], np.cumsum(z["points::num_labelled"])])
                idx, per = z["points::index"].astype(np.int64), z["points::person"].astype(np.int64)
                for i, s in enumerate(z["points::seq"]):
                    labels[int(s)] = (idx[starts[i]:starts[i + 1]], per[starts[i]:starts[i + 1]],
                                      int(z["points::count"][i]))
        hz = meta.get("lidar_hz")
        return cls(lidar_sensor_id=meta.get("lidar_sensor_id", "lidar0"), lidar_hz=None if hz is None else float(hz),
                   cameras=cams, motions=tuple(meta.get("motions", ())), metadata=meta.get("metadata", {}),
                   point_labels_by_seq=labels, **kw)
