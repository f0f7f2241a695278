"""A non-spinning, non-repetitive LiDAR scan pattern (Livox-like rosette) for the synthetic scenes.

Solid-state LiDARs with two counter-rotating Risley prisms (Livox Mid-40/Mid-70, Avia) do not
sweep beams round a full turn: a single beam traces a rosette inside a circular field of view
in front of the sensor, and because the prisms' rates are not in an integer ratio the trace never
repeats -- each 0.1 s frame samples other directions, and the coverage fills in over time.

Direction of the beam at time ``t`` (angular offsets from the boresight, radians)::

    (u + i v)(t) = (fov / 4) * (exp(i w1 t) + exp(-i w2 t))

with ``fov`` the full field-of-view angle, ``w1 / w2`` irrational. The boresight is the world
+x axis (the presets' people stand in front of the sensor, ``area_center_m`` on +x), horizontal;
ray direction ``(cos v cos u, cos v sin u, sin v)``. :class:`RosetteLidar` keeps the capsule
ray-casting, occlusion, noise and dropout of :class:`~freecap_core.synthetic.lidar.SpinningLidar`
and only changes which rays a frame fires.
"""

from __future__ import annotations

import numpy as np

from .config import SceneConfig
from .lidar import SpinningLidar

#: Mid-70-like defaults: 70.4 deg circular field of view, 100 000 points per second
ROSETTE_FOV_DEG = 70.4
ROSETTE_POINTS_PER_S = 100_000
ROSETTE_W1_HZ = 97.31
ROSETTE_W2_HZ = 61.87


def rosette_directions(t0_s: float, n_rays: int, points_per_s: float, fov_rad: float, *,
                       w1_hz: float = ROSETTE_W1_HZ, w2_hz: float = ROSETTE_W2_HZ) -> tuple[np.ndarray, np.ndarray]:
    """The rosette's ``n_rays`` beam directions fired from ``t0_s`` (s) at ``points_per_s``:
    azimuth and elevation (radians, each (n_rays,)) from the boresight (+x, horizontal), inside
    the circular field of view ``fov_rad`` (full angle); prism rates ``w1_hz``, ``w2_hz`` (an
    irrational ratio: the trace never repeats). See the module docstring for the equation."""
    tt = t0_s + np.arange(int(n_rays)) / points_per_s
    w = 0.25 * fov_rad * (np.exp(2j * np.pi * w1_hz * tt) + np.exp(-2j * np.pi * w2_hz * tt))
    return w.real, w.imag


class RosetteLidar(SpinningLidar):
    """The rosette scanner: ``cast(..., t=...)`` fires the ``points_per_s / lidar_hz`` rays of the frame at ``t``."""

    def __init__(self, config: SceneConfig, sensor_id: str = "lidar0", *, fov_deg: float = ROSETTE_FOV_DEG,
                 points_per_s: int = ROSETTE_POINTS_PER_S):
        self.config = config
        self.sensor_id = sensor_id
        self.fov_rad = np.deg2rad(float(fov_deg))
        self.rays_per_frame = int(round(points_per_s / config.lidar_hz))
        self._frame_t = None
        self._set_frame(0.0)

    def _set_frame(self, t: float) -> None:
        if self._frame_t == t:
            return
        self._frame_t = t
        self.ray_az, self.ray_el = rosette_directions(t, self.rays_per_frame, self.rays_per_frame * self.config.lidar_hz,
                                                      self.fov_rad)
        ce = np.cos(self.ray_el)
        self.dirs = np.stack([ce * np.cos(self.ray_az), ce * np.sin(self.ray_az), np.sin(self.ray_el)], -1)[:, None]
        h = self.config.lidar_height_m
        with np.errstate(divide="ignore"):
            tg = np.where(self.dirs[..., 2] < -1e-6, -h / self.dirs[..., 2], np.inf)
        self.ground_t = np.where(tg <= self.config.lidar_max_range_m, tg, np.inf)  # (A, 1)
        self.dirs32 = self.dirs.reshape(-1, 3).astype(np.float32)

    def _windows(self, a, b, r) -> list[np.ndarray]:
        """Rays inside each person's azimuth x elevation box (from capsule endpoints a, b (P, S, 3), radii (P, S))."""
        pts = np.concatenate([a, b], axis=1)
        rr = np.concatenate([r, r], axis=1)
        c = pts[..., :2].mean(axis=1)
        d = np.linalg.norm(c, axis=-1)
        rb = (np.linalg.norm(pts[..., :2] - c[:, None], axis=-1) + rr).max(axis=1) + 0.05
        half = np.arcsin(np.clip(rb / np.maximum(d, 1e-9), 0.0, 1.0))
        phi = np.arctan2(c[:, 1], c[:, 0])
        near = np.maximum(d - rb, 0.05)
        zmin = (pts[..., 2] - rr).min(axis=1) - 0.05
        zmax = (pts[..., 2] + rr).max(axis=1) + 0.05
        cand = np.arctan2(np.stack([zmin, zmin, zmax, zmax], -1), np.stack([near, d + rb, near, d + rb], -1))
        lo, hi = cand.min(axis=1), cand.max(axis=1)
        out = []
        for p in range(len(pts)):
            daz = np.angle(np.exp(1j * (self.ray_az - phi[p])))
            sel = (np.abs(daz) <= half[p]) & (self.ray_el >= lo[p]) & (self.ray_el <= hi[p])
            out.append(np.flatnonzero(sel))
        return out

    def cast(self, joints, radii, person_ids, rng, *, t: float = 0.0, seq: int = 0):
        self._set_frame(float(t))
        return super().cast(joints, radii, person_ids, rng, t=t, seq=seq)


__all__ = ["RosetteLidar", "rosette_directions", "ROSETTE_FOV_DEG", "ROSETTE_POINTS_PER_S"]
