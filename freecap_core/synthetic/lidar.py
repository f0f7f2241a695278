"""A spinning multi-beam LiDAR ray-cast against body capsules and the ground plane.

The sensor sits at the world origin (the world *is* the LiDAR frame, z up). ``beams`` lasers at
evenly spaced elevations over the vertical field of view (or the VLP-32C's table with
``lidar_beam_layout="vlp32c"``) fire every ``azimuth_res_deg`` over a
full turn; each ray returns the nearest hit among every person's capsules
(:data:`freecap_core.synthetic.people.CAPSULES`) and the ground ``z = -lidar_height_m``, so
people occlude each other and the ground behind them. Returns get Gaussian range noise
(``range_noise_m``), random dropouts (``dropout``) and nothing beyond ``max_range_m``. The
whole sweep is cast at the sweep's timestamp (no rolling-shutter skew; a person moving at 1.4
m/s moves 14 cm during a 10 Hz turn, which this model ignores).

Points come out in firing order (azimuth-major, then beam) as float32 (x, y, z, intensity),
intensity in [0, 1] (ground ~0.15, people ~0.45, falling slowly with range).
"""

from __future__ import annotations

import numpy as np

from ..frames import LidarSweep
from .config import VLP32C_ELEVATIONS_DEG, SceneConfig
from .people import capsule_endpoints


class SpinningLidar:
    """Beam geometry of one sensor; :meth:`cast` makes one sweep from the posed people."""

    def __init__(self, config: SceneConfig, sensor_id: str = "lidar0"):
        self.config = config
        self.sensor_id = sensor_id
        lo, hi = config.vfov_deg
        if config.lidar_beam_layout == "vlp32c":
            self.elevations = np.deg2rad(np.array(VLP32C_ELEVATIONS_DEG))  # (B,)
        else:
            self.elevations = np.deg2rad(np.linspace(lo, hi, config.lidar_beams))  # (B,)
        n_az = int(round(360.0 / config.lidar_azimuth_res_deg))
        self.azimuths = np.arange(n_az) * (2 * np.pi / n_az)  # (A,)
        ce, se = np.cos(self.elevations), np.sin(self.elevations)
        ca, sa = np.cos(self.azimuths), np.sin(self.azimuths)
        # ray directions (A, B, 3): firing order azimuth-major
        self.dirs = np.stack([ca[:, None] * ce[None, :], sa[:, None] * ce[None, :],
                              np.broadcast_to(se[None, :], (n_az, len(se)))], axis=-1)
        h = config.lidar_height_m
        with np.errstate(divide="ignore"):
            tg = np.where(self.dirs[..., 2] < -1e-6, -h / self.dirs[..., 2], np.inf)
        self.ground_t = np.where(tg <= config.lidar_max_range_m, tg, np.inf)  # (A, B)
        self.dirs32 = self.dirs.reshape(-1, 3).astype(np.float32)

    @property
    def num_rays(self) -> int:
        return self.dirs.shape[0] * self.dirs.shape[1]

    def _windows(self, a, b, r) -> list[np.ndarray]:
        """Flat ray indices (azimuth * beams + beam) that can hit each person, from capsule endpoints
        a, b (P, S, 3) and radii r (P, S): a conservative azimuth x elevation window per person."""
        pts = np.concatenate([a, b], axis=1)  # (P, 2S, 3)
        rr = np.concatenate([r, r], axis=1)
        c = pts[..., :2].mean(axis=1)  # (P, 2)
        d = np.linalg.norm(c, axis=-1)
        rb = (np.linalg.norm(pts[..., :2] - c[:, None], axis=-1) + rr).max(axis=1) + 0.05
        around = d <= rb + 0.05  # person around the sensor: every azimuth
        half = np.arcsin(np.clip(rb / np.maximum(d, 1e-9), 0.0, 1.0))
        phi = np.arctan2(c[:, 1], c[:, 0])
        n = len(self.azimuths)
        step = 2 * np.pi / n
        i0 = np.floor((phi - half) / step).astype(np.int64)
        i1 = np.ceil((phi + half) / step).astype(np.int64)
        near = np.where(around, 0.05, d - rb)
        far = d + rb
        zmin = (pts[..., 2] - rr).min(axis=1) - 0.05
        zmax = (pts[..., 2] + rr).max(axis=1) + 0.05
        cand = np.arctan2(np.stack([zmin, zmin, zmax, zmax], -1), np.stack([near, far, near, far], -1))
        lo, hi = cand.min(axis=1), cand.max(axis=1)
        beams_ok = (self.elevations[None, :] >= lo[:, None]) & (self.elevations[None, :] <= hi[:, None])
        nb = self.dirs.shape[1]
        out = []
        for p in range(len(pts)):
            beam_idx = np.flatnonzero(beams_ok[p])
            az_idx = np.arange(n) if around[p] else np.arange(i0[p], i1[p] + 1) % n
            out.append((az_idx[:, None] * nb + beam_idx[None, :]).reshape(-1))
        return out

    def cast(self, joints: np.ndarray, radii: np.ndarray, person_ids: np.ndarray, rng: np.random.Generator,
             *, t: float = 0.0, seq: int = 0) -> tuple[LidarSweep, np.ndarray]:
        """One sweep: ``joints`` (P, 24, 3) m world, ``radii`` (P, S) capsule radii m, ``person_ids`` (P,).

        Returns the :class:`LidarSweep` and per-point labels (N,) int64 (person id, -1 ground).
        """
        cfg = self.config
        A, Bn = self.ground_t.shape
        best = self.ground_t.reshape(-1).copy()
        label = np.full(best.shape, -1, np.int64)
        a_all, b_all = capsule_endpoints(joints)  # (P, S, 3)
        rays = self._windows(a_all, b_all, radii) if len(person_ids) else []
        owner = [np.full(len(w), p) for p, w in enumerate(rays)]
        if rays:
            ray = np.concatenate(rays)
            own = np.concatenate(owner)
            # every candidate ray against all capsules of its person: (R, S)
            # component-wise float32 maths (sums over a size-3 axis are slow in numpy)
            f32 = np.float32
            d = self.dirs32[ray]
            ux, uy, uz = d[:, 0, None], d[:, 1, None], d[:, 2, None]  # (R, 1)
            A32 = a_all.astype(f32)
            V32 = (b_all - a_all).astype(f32)
            ax, ay, az = A32[..., 0][own], A32[..., 1][own], A32[..., 2][own]  # (R, S)
            vx, vy, vz = V32[..., 0][own], V32[..., 1][own], V32[..., 2][own]
            r2 = (radii.astype(f32) ** 2)[own]
            C = np.maximum(vx * vx + vy * vy + vz * vz, f32(1e-12))
            B = vx * ux + vy * uy + vz * uz
            D = -(ax * ux + ay * uy + az * uz)
            E = -(vx * ax + vy * ay + vz * az)
            s_raw = (E - B * D) / np.maximum(C - B * B, f32(1e-12))
            s = np.clip(s_raw, f32(0.0), f32(1.0))
            qx, qy, qz = ax + s * vx, ay + s * vy, az + s * vz  # closest axis point
            tc = qx * ux + qy * uy + qz * uz  # ray parameter closest to q
            d2 = qx * qx + qy * qy + qz * qz - tc * tc
            inside = (d2 < r2) & (tc > 0)
            chord = np.sqrt(np.clip(r2 - d2, f32(0.0), None))
            sin_t = np.sqrt(np.clip(1.0 - B * B / C, f32(0.04), f32(1.0)))  # cylinder: chord / sin(angle)
            cyl = (s_raw > 0.0) & (s_raw < 1.0)
            th = tc - np.where(cyl, chord / sin_t, chord)
            th = np.where(inside & (th > 0.05), th, np.float32(np.inf))
            th = np.minimum.reduce(th.T)  # (R,) nearest capsule hit per ray
            hitp = np.isfinite(th)
            ray, own, th = ray[hitp], own[hitp], th[hitp]
            # z-buffer across people and the ground: nearest hit per ray wins
            order = np.lexsort((th, ray))
            ray, own, th = ray[order], own[order], th[order]
            first = np.ones(len(ray), bool)
            first[1:] = ray[1:] != ray[:-1]
            ray, own, th = ray[first], own[first], th[first]
            closer = th < best[ray]
            best[ray[closer]] = th[closer]
            label[ray[closer]] = person_ids[own[closer]]
        idx = np.flatnonzero(best <= cfg.lidar_max_range_m)
        idx = idx[rng.random(len(idx), dtype=np.float32) >= cfg.lidar_dropout]
        rng_t = best[idx].astype(np.float32) + cfg.lidar_range_noise_m * rng.standard_normal(len(idx), dtype=np.float32)
        lab = label[idx]
        pts = np.empty((len(idx), 4), np.float32)
        pts[:, :3] = self.dirs32[idx] * rng_t[:, None]
        inten = np.where(lab >= 0, np.float32(0.45), np.float32(0.15)) \
            * (1.0 - 0.3 * np.clip(rng_t / np.float32(cfg.lidar_max_range_m), 0, 1)) \
            + np.float32(0.03) * rng.standard_normal(len(idx), dtype=np.float32)
        pts[:, 3] = np.clip(inten, 0.0, 1.0)
        return LidarSweep(self.sensor_id, float(t), int(seq), pts), lab
