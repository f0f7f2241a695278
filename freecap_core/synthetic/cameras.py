"""Camera trajectories: static, orbiting the area, following a person, handheld shake.

All poses are world -> camera (``R_cam_from_world``, ``t_cam_from_world``, OpenCV camera frame:
x right, y down, z forward), evaluated at LiDAR-clock times. The pipeline never sees them;
they go to the ground truth only.
"""

from __future__ import annotations

import numpy as np

from ..geometry import rotvec_to_matrix_scipy
from .config import CameraSpec, SceneConfig
from .people import Crowd


def look_at_batch(centers: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Rotations (T, 3, 3) world -> camera for cameras at ``centers`` (T, 3) looking at ``targets`` (T, 3), z up."""
    z = targets - centers
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    x = np.cross(z, up)
    x /= np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-9)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=-2)  # rows = camera axes in world coordinates


def camera_poses(spec: CameraSpec, config: SceneConfig, crowd: Crowd, t_lidar: np.ndarray,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """World -> camera poses of one camera at LiDAR-clock times (T,): ``(R (T, 3, 3), t (T, 3) metres)``.

    Placement is relative to the area centre: ``spec.azimuth_deg`` around it (0 = towards the
    LiDAR at the origin), ``spec.distance_m`` away, ``spec.height_m`` above the ground. The
    camera looks at the mean position of the people (static/orbit/handheld) or at its person
    (follow), at 1 m above the ground.
    """
    t = np.asarray(t_lidar, float)
    T = len(t)
    c = np.asarray(config.area_center_m, float)
    gz = config.ground_z_m
    az0 = np.deg2rad(spec.azimuth_deg) + np.arctan2(-c[1], -c[0])  # 0 deg = on the LiDAR side
    if spec.trajectory == "orbit":
        az = az0 + np.deg2rad(spec.orbit_deg_per_s) * t
    else:
        az = np.full(T, az0)
    xy_people = crowd.ground_xy(t)  # (T, P, 2)
    target_xy = np.broadcast_to(np.mean(crowd.ground_xy(np.array([0.0]))[0], axis=0), (T, 2)).copy()
    if spec.trajectory == "follow":
        # follow one person from spec.distance_m, lagging 0.6 s (a smoothed camera operator)
        k = spec.follow_person
        lag = crowd.ground_xy(t - 0.6)[:, k]
        now = xy_people[:, k]
        center_xy = lag + spec.distance_m * np.stack([np.cos(az), np.sin(az)], -1)
        target_xy = now
    else:
        center_xy = c + spec.distance_m * np.stack([np.cos(az), np.sin(az)], -1)
    centers = np.concatenate([center_xy, np.full((T, 1), gz + spec.height_m)], -1)
    targets = np.concatenate([target_xy, np.full((T, 1), gz + 1.0)], -1)
    if spec.trajectory == "handheld":
        # slow drift of the holder (+-0.3 m) and a small fast position jitter
        f = rng.uniform(0.03, 0.1, (2, 3))
        p = rng.uniform(0, 2 * np.pi, (2, 3))
        centers = centers + 0.3 * np.sin(2 * np.pi * f[0] * t[:, None] + p[0]) \
            + 0.01 * np.sin(2 * np.pi * f[1] * 40 * t[:, None] + p[1])
    R = look_at_batch(centers, targets)
    if spec.trajectory == "handheld":
        # rotation jitter: three sinusoids per axis at 1.5-7 Hz (hand tremor / walking shake) plus a
        # slow 0.05-0.2 Hz drift of a few degrees; RMS of the fast part ~ spec.shake_deg
        fr = rng.uniform(1.5, 7.0, (3, 3))
        ph = rng.uniform(0, 2 * np.pi, (3, 3))
        fast = np.sin(2 * np.pi * fr[None] * t[:, None, None] + ph[None]).sum(axis=1)  # (T, 3), RMS ~1.22
        fs = rng.uniform(0.05, 0.2, 3)
        slow = np.sin(2 * np.pi * fs * t[:, None] + rng.uniform(0, 2 * np.pi, 3))
        jitter = np.deg2rad(spec.shake_deg / 1.22 * fast + 2.5 * slow)
        R = rotvec_to_matrix_scipy(jitter) @ R
    tvec = -np.einsum("tij,tj->ti", R, centers)
    return R, tvec
