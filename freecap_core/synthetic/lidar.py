"""A spinning multi-beam LiDAR ray-cast against body capsules and the ground plane.

The sensor sits at the world origin (the world *is* the LiDAR frame, z up). ``beams`` lasers at
evenly spaced elevations over the vertical field of view fire every ``azimuth_res_deg`` over a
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
from .config import SceneConfig
from .people import capsule_endpoints


class SpinningLidar:
    """Beam geometry of one sensor; :meth:`cast` makes one sweep from the posed people."""

    def __init__(self, config: SceneConfig, sensor_id: str = "lidar0"):
        self.config = config
        self.sensor_id = sensor_id
        lo, hi = config.vfov_deg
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

    def _person_window(self, a, b, r):
        """Beam and azimuth index ranges that can hit a person with capsule endpoints a, b (S, 3), radii r (S,)."""
        pts = np.concatenate([a, b])
        rr = np.concatenate([r, r])
        c = pts[:, :2].mean(axis=0)
        d = np.linalg.norm(c)
        rb = float(np.max(np.linalg.norm(pts[:, :2] - c, axis=1) + rr)) + 0.05
        if d <= rb + 0.05:  # person around the sensor: test every azimuth
            az_idx = np.arange(len(self.azimuths))
            near = 0.05
        else:
            half = np.arcsin(min(1.0, rb / d))
            phi = np.arctan2(c[1], c[0])
            n = len(self.azimuths)
            step = 2 * np.pi / n
            i0 = int(np.floor((phi - half) / step))
            i1 = int(np.ceil((phi + half) / step))
            az_idx = np.arange(i0, i1 + 1) % n
            near = d - rb
        far = d + rb
        zmin = float(np.min(pts[:, 2] - rr)) - 0.05
        zmax = float(np.max(pts[:, 2] + rr)) + 0.05
        cand = [np.arctan2(z, x) for z in (zmin, zmax) for x in (near, far)]
        lo, hi = min(cand), max(cand)
        beam_idx = np.flatnonzero((self.elevations >= lo) & (self.elevations <= hi))
        return az_idx, beam_idx, far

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
        rays, owner = [], []
        for p in range(len(person_ids)):  # candidate rays of each person (a small window of the turn)
            az_idx, beam_idx, _ = self._person_window(a_all[p], b_all[p], radii[p])
            if len(beam_idx) and len(az_idx):
                flat = (az_idx[:, None] * Bn + beam_idx[None, :]).reshape(-1)
                rays.append(flat)
                owner.append(np.full(len(flat), p))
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
