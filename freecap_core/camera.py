"""Pinhole cameras: intrinsics, world->camera extrinsics, projection and visibility.

Conventions (OpenCV): camera frame x right, y down, z forward (optical axis); pixel
coordinates (u right, v down) with (0, 0) at the centre of the top-left pixel.
Extrinsics map world (LiDAR) points into the camera: ``X_cam = R_cam_from_world @ X_world +
t_cam_from_world`` (metres). Distortion follows OpenCV's (k1, k2, p1, p2, k3) model.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ShapeError, check_array
from .geometry import opencv_matrix_to_rvec, opencv_rvec_to_matrix


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels, with image size (width, height) and optional distortion."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] | None = None

    def __post_init__(self):
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in vals) or self.fx <= 0 or self.fy <= 0:
            raise ShapeError(f"intrinsics: focal lengths must be finite and > 0, got fx={self.fx}, fy={self.fy}")
        if not (0 < int(self.width) <= 16384 and 0 < int(self.height) <= 16384):
            raise ShapeError(f"intrinsics: image size {self.width}x{self.height} is not plausible")
        if self.dist is not None:
            d = tuple(float(x) for x in self.dist)
            if len(d) not in (4, 5) or not all(np.isfinite(d)):
                raise ShapeError(f"intrinsics: distortion must be 4 or 5 finite values (k1,k2,p1,p2[,k3]), got {self.dist}")
            object.__setattr__(self, "dist", d)

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> np.ndarray:
        """Distortion as a (5,) array (zeros when none)."""
        d = np.zeros(5)
        if self.dist is not None:
            d[: len(self.dist)] = self.dist
        return d

    @classmethod
    def from_K(cls, K, width: int, height: int, dist=None) -> Intrinsics:
        K = check_array("K", K, shape=(3, 3))
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height),
                   None if dist is None else tuple(np.asarray(dist, float).ravel()))

    @classmethod
    def default_guess(cls, width: int, height: int) -> Intrinsics:
        """The usual guess without calibration: f = sqrt(w^2 + h^2) px at the image centre."""
        f = float(np.hypot(width, height))
        return cls(f, f, width / 2.0, height / 2.0, int(width), int(height))

    def with_focal(self, f: float) -> Intrinsics:
        """The same camera with fx = fy = f."""
        return Intrinsics(float(f), float(f), self.cx, self.cy, self.width, self.height, self.dist)


@dataclass(frozen=True)
class CameraPose:
    """World -> camera rigid transform. ``R_cam_from_world`` (3, 3), ``t_cam_from_world`` (3,) metres."""

    R_cam_from_world: np.ndarray
    t_cam_from_world: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        # copies: freezing below must not make the caller's arrays read-only
        R = check_array("R_cam_from_world", self.R_cam_from_world, shape=(3, 3)).copy()
        t = check_array("t_cam_from_world", self.t_cam_from_world, shape=(3,)).copy()
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
            raise ShapeError("R_cam_from_world: not a rotation matrix (R R^T != I or det < 0)")
        R.setflags(write=False)
        t.setflags(write=False)
        object.__setattr__(self, "R_cam_from_world", R)
        object.__setattr__(self, "t_cam_from_world", t)

    @property
    def center_world(self) -> np.ndarray:
        """Camera centre in the world frame, metres: ``-R^T t``."""
        return -self.R_cam_from_world.T @ self.t_cam_from_world

    @property
    def rvec(self) -> np.ndarray:
        """OpenCV rvec (axis-angle of R_cam_from_world)."""
        return opencv_matrix_to_rvec(self.R_cam_from_world)

    @classmethod
    def from_rvec_tvec(cls, rvec, tvec) -> CameraPose:
        r = np.asarray(rvec, float).reshape(3)
        return cls(opencv_rvec_to_matrix(r), np.asarray(tvec, float).reshape(3))

    @classmethod
    def look_at(cls, center_world, target_world, up_world=(0.0, 0.0, 1.0)) -> CameraPose:
        """A camera at ``center_world`` looking at ``target_world`` with image-up along ``up_world``."""
        c = np.asarray(center_world, float)
        z = np.asarray(target_world, float) - c
        n = np.linalg.norm(z)
        if n < 1e-9:
            raise ShapeError("look_at: camera centre and target coincide")
        z = z / n
        up = np.asarray(up_world, float)
        x = np.cross(z, up)
        if np.linalg.norm(x) < 1e-9:
            x = np.cross(z, np.array([0.0, 1.0, 0.0]))
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])  # rows: camera axes in world coordinates
        return cls(R, -R @ c)

    def transform(self, points_world: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> camera-frame points (..., 3), metres."""
        p = np.asarray(points_world, float)
        return p @ self.R_cam_from_world.T + self.t_cam_from_world


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply OpenCV's (k1, k2, p1, p2, k3) distortion to normalised image points (..., 2)."""
    k1, k2, p1, p2, k3 = dist
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def project_points(points_world: np.ndarray, pose: CameraPose, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (..., 3) metres -> pixels (..., 2) and depth along the optical axis (...,) metres.

    Points behind the camera get NaN pixels (depth <= 1 mm); check with :func:`visible_mask`.
    """
    pc = pose.transform(points_world)
    depth = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = pc[..., :2] / np.where(depth > 1e-3, depth, np.nan)[..., None]
    if intrinsics.dist is not None:
        xy = distort_normalized(xy, intrinsics.dist_array)
    uv = np.empty_like(xy)
    uv[..., 0] = intrinsics.fx * xy[..., 0] + intrinsics.cx
    uv[..., 1] = intrinsics.fy * xy[..., 1] + intrinsics.cy
    return uv, depth




def visible_mask(uv: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, *, margin_px: float = 0.0) -> np.ndarray:
    """True where a projected point is in front of the camera and inside the image (± margin)."""
    u, v = uv[..., 0], uv[..., 1]
    with np.errstate(invalid="ignore"):
        return (
            (depth > 1e-3)
            & np.isfinite(u) & np.isfinite(v)
            & (u >= -0.5 - margin_px) & (u <= intrinsics.width - 0.5 + margin_px)
            & (v >= -0.5 - margin_px) & (v <= intrinsics.height - 0.5 + margin_px)
        )
