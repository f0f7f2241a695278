"""Named value types of the matcher: poses, LiDAR people at a camera frame, window records, results.

They replace the anonymous tuples the parts pass each other. The tuple types are ``NamedTuple`` so
that they unpack like the tuples they name (``R, t = pose``; ``rows, cols, *_ = result``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..frames import CameraKeypoints


class Pose(NamedTuple):
    """A camera pose: R world->camera (3, 3) and t (3,) metres (x_cam = R x_world + t)."""

    R: np.ndarray
    t: np.ndarray


class HeldPose(NamedTuple):
    """A pose with the camera time (s) it was last right at (the pose before a loss, the last good pose)."""

    pose: Pose
    t: float


class MotionState(NamedTuple):
    """A camera's motion before a loss: x (12,) = (rvec, camera centre m, their velocities per s) at time t (s)."""

    x: np.ndarray
    t: float


class LidarPeople(NamedTuple):
    """LiDAR people at one instant in the matcher's 15 PCM joints: ids (P,), joints (P, 15, 3) m (LiDAR
    world frame), weights (P, 15) (0 = missing)."""

    ids: np.ndarray
    joints: np.ndarray
    weights: np.ndarray


@dataclass
class WindowRecord:
    """One camera frame kept in the matcher's window (camera clock t s).

    tids (D,) 2D track ids (-1 untracked); x2 (D, 15, 2) px and w2 (D, 15) the PCM keypoints and weights;
    size (D,) px the person sizes. Filled in later: pose (the frame's tracked or acquired pose); match
    (2D track id -> LiDAR id matched in this frame, what the refits fit); opt (the pairs OptMatch chose while
    searching); sim (P, D) the body-pose similarity against the LiDAR people ``sim_lids`` (P,).
    """

    t: float
    tids: np.ndarray
    x2: np.ndarray
    w2: np.ndarray
    size: np.ndarray
    pose: Pose | None = None
    match: dict | None = None
    opt: dict | None = None
    sim: np.ndarray | None = None
    sim_lids: np.ndarray | None = None

    @property
    def has_evidence(self) -> bool:
        """Whether the frame was searched or matched (its evidence can be re-read at a commit)."""
        return self.sim is not None or self.match is not None


class CalibRecord(NamedTuple):
    """A window frame frozen for a refit: camera time t (s), tids, x2, w2, its pose (or None) and its match."""

    t: float
    tids: np.ndarray
    x2: np.ndarray
    w2: np.ndarray
    pose: Pose | None
    match: dict


@dataclass
class FrameContext:
    """What every part needs about the camera frame in hand: the frame, the intrinsics K (3, 3) in use, its
    window record and the LiDAR people at its LiDAR time."""

    frame: CameraKeypoints
    K: np.ndarray
    rec: WindowRecord
    lidar: LidarPeople

    @property
    def t(self) -> float:
        return self.frame.t

    @property
    def lids(self) -> np.ndarray:
        return self.lidar.ids

    @property
    def X3(self) -> np.ndarray:
        return self.lidar.joints

    @property
    def w3(self) -> np.ndarray:
        return self.lidar.weights


class Proposal(NamedTuple):
    """OptMatch's answer for one frame: LiDAR rows (M,) and camera columns (M,) matched, the pose, the total
    gated cost and the per-pair costs (M,)."""

    rows: np.ndarray
    cols: np.ndarray
    pose: Pose
    total: float
    costs: np.ndarray


class TrackedAssignment(NamedTuple):
    """All LiDAR people assigned under one pose: rows, cols (M,), costs (M,), normalised joint distances (M, J)."""

    rows: np.ndarray
    cols: np.ndarray
    costs: np.ndarray
    dist: np.ndarray


class Refined(NamedTuple):
    """A tracked frame's fit: rows, cols (M,), costs (M,), the pose reported, the median error (px), inliers, and each
    match's margin (M,): the cost of the second-best choice for either of its two people minus its own (None: not
    known)."""

    rows: np.ndarray
    cols: np.ndarray
    costs: np.ndarray
    pose: Pose
    err: float
    inliers: int
    margins: np.ndarray | None = None


class RefitResult(NamedTuple):
    """A finished refit: clock offset (s), focal length (px), whether the focal length was estimated, the
    fused (log focal, information) or None, the fused (offset s, information 1 / s^2) or None, and the joints of the
    objective per (record, person) unit at the focal minimum (the information counts joints as independent; a
    person's joints in a frame share its skeleton offset between the sensors: see ``Calibration.focal_information``)."""

    offset_s: float
    focal_px: float
    est_f: bool
    focal_info: tuple[float, float] | None
    offset_info: tuple[float, float] | None
    focal_joints_per_unit: float = 1.0
