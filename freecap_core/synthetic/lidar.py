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
        best = self.ground_t.copy()
        label = np.full(best.shape, -1, np.int64)
        a_all, b_all = capsule_endpoints(joints)  # (P, S, 3)
        for p in range(len(person_ids)):  # per person (its rays only), vectorised over rays x capsules
            az_idx, beam_idx, far = self._person_window(a_all[p], b_all[p], radii[p])
            if len(beam_idx) == 0 or len(az_idx) == 0:
                continue
            u = self.dirs[az_idx[:, None], beam_idx[None, :]].reshape(-1, 1, 3)  # (R, 1, 3)
            a = a_all[p][None]  # (1, S, 3)
            v = b_all[p][None] - a
            r = radii[p][None]
            C = np.maximum(np.sum(v * v, -1), 1e-12)
            vn = v / np.sqrt(C)[..., None]
            B = np.sum(u * v, -1)
            D = -np.sum(u * a, -1)
            E = -np.sum(v * a, -1)
            den = np.maximum(C - B * B, 1e-12)
            s_raw = (E - B * D) / den
            s = np.clip(s_raw, 0.0, 1.0)
            q = a + s[..., None] * v  # closest axis point
            tc = np.sum(q * u, -1)  # ray parameter closest to q
            d2 = np.sum((q - tc[..., None] * u) ** 2, -1)
            inside = (d2 < r * r) & (tc > 0)
            chord = np.sqrt(np.clip(r * r - d2, 0.0, None))
            cos_t = np.sum(u * vn, -1)
            sin_t = np.sqrt(np.clip(1.0 - cos_t * cos_t, 0.04, 1.0))  # cylinder: chord / sin(angle)
            cyl = (s_raw > 0.0) & (s_raw < 1.0)
            th = tc - np.where(cyl, chord / sin_t, chord)
            th = np.where(inside & (th > 0.05), th, np.inf).min(axis=1)  # (R,)
            th = th.reshape(len(az_idx), len(beam_idx))
            ia, ib = az_idx[:, None], beam_idx[None, :]
            cur = best[ia, ib]
            closer = th < cur
            best[ia, ib] = np.where(closer, th, cur)
            label[ia, ib] = np.where(closer, person_ids[p], label[ia, ib])
        hit = np.isfinite(best) & (best <= cfg.lidar_max_range_m)
        hit &= rng.uniform(size=best.shape) >= cfg.lidar_dropout
        idx = np.flatnonzero(hit.reshape(-1))
        rng_t = best.reshape(-1)[idx] + rng.normal(0.0, cfg.lidar_range_noise_m, len(idx))
        dirs = self.dirs.reshape(-1, 3)[idx]
        xyz = dirs * rng_t[:, None]
        lab = label.reshape(-1)[idx]
        inten = np.where(lab >= 0, 0.45, 0.15) * (1.0 - 0.3 * np.clip(rng_t / cfg.lidar_max_range_m, 0, 1)) \
            + rng.normal(0.0, 0.03, len(idx))
        pts = np.concatenate([xyz, np.clip(inten, 0.0, 1.0)[:, None]], axis=1).astype(np.float32)
        return LidarSweep(self.sensor_id, float(t), int(seq), pts), lab
