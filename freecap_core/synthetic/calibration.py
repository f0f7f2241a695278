"""Measurements of the simulator's realism (the figures quoted in ``docs/synthetic.md``).

- :func:`points_vs_range`: LiDAR points on one standing person vs range for a beam count.
- :func:`lidar_standin_error`: MPJPE of the LiDAR person stand-in by range band.
- :func:`camera_standin_error`: 2D keypoint error of the camera stand-in as a share of the
  person's pixel height, by keypoint group.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..skeleton import smpl_to_coco
from .config import PersonSpec, SceneConfig
from .lidar import SpinningLidar
from .people import Crowd


def points_vs_range(beams: int, ranges_m=(3.0, 5.0, 7.5, 10.0, 15.0, 20.0, 25.0), *, seed: int = 0,
                    height_m: float = 1.75, n_yaw: int = 8, **config_kw) -> np.ndarray:
    """Mean number of LiDAR returns on one idle person (``height_m``) at each range, averaged over
    ``n_yaw`` headings and azimuths -> (len(ranges),) float. Other config fields via ``config_kw``."""
    out = []
    for r in ranges_m:
        cnt = []
        for k in range(n_yaw):
            phi = 2 * np.pi * k / n_yaw * 0.37  # spread over azimuth (beam phase) and heading
            cfg = SceneConfig(people=[PersonSpec("idle", height_m=height_m,
                                                 start_xy_m=(r * np.cos(phi), r * np.sin(phi)))],
                              lidar_beams=beams, min_range_m=0.5, area_center_m=(r, 0.0),
                              area_size_m=(2 * r + 2, 2 * r + 2), **config_kw)
            rng = np.random.default_rng([seed, k, int(r * 100)])
            crowd = Crowd(cfg, rng, 1.0)
            pb = crowd.evaluate(np.array([0.5]))
            sweep, lab = SpinningLidar(cfg).cast(pb.joints[0], crowd.capsule_radii, crowd.person_ids, rng)
            cnt.append(np.sum(lab == crowd.person_ids[0]))
        out.append(float(np.mean(cnt)))
    return np.array(out)


def lidar_standin_error(scene, bands_m=((3, 7), (7, 9), (9, 11), (11, 15), (15, 20), (20, 30))) -> list[dict]:
    """MPJPE (mm) of the emitted LiDAR joints vs the truth per range band: all joints, and observed ones."""
    e = scene.lidar_estimates
    gt = scene.ground_truth.joints
    err = np.linalg.norm(e.joints - gt, axis=-1)  # (F, P, 24)
    rows = []
    for lo, hi in bands_m:
        m = e.emitted & (e.range_m >= lo) & (e.range_m < hi)
        if not m.any():
            continue
        obs = e.observed[m]
        rows.append({"range_m": f"{lo}-{hi}", "n": int(m.sum()), "mpjpe_mm": float(1000 * err[m].mean()),
                     "mpjpe_observed_mm": float(1000 * err[m][obs].mean()) if obs.any() else float("nan"),
                     "observed_share": float(obs.mean())})
    return rows


_GROUPS = {"face": [0, 1, 2, 3, 4], "shoulders": [5, 6], "elbows": [7, 8], "wrists": [9, 10], "hips": [11, 12],
           "knees": [13, 14], "ankles": [15, 16]}


def camera_standin_error(scene, camera_id: str) -> dict:
    """Mean 2D error of true (non-FP) detections, as % of the person's pixel height, per keypoint group.

    The error is measured against the exact projection; only keypoints the detector reports
    with score >= 0.5 (visible ones) count.
    """
    tr = scene.camera_tracks[camera_id]
    K = tr.spec.intrinsics.K
    crowd = scene.crowd
    pb = crowd.evaluate(tr.t_lidar, need_theta=False)
    coco = smpl_to_coco(pb.joints, pb.head_rot, crowd.heights_m[None, :])
    pc = np.einsum("fij,fpkj->fpki", tr.R, coco) + tr.t[:, None, None, :]
    uv = pc[..., :2] / pc[..., 2:3] * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    top = pb.joints[:, :, 15] + np.array([0, 0, 0.1]) * crowd.heights_m[None, :, None]
    tc = np.einsum("fij,fpj->fpi", tr.R, top) + tr.t[:, None, :]
    v_top = tc[..., 1] / tc[..., 2] * K[1, 1] + K[1, 2]
    h_px = np.abs(uv[..., 1].max(axis=-1) - v_top)
    errs = {g: [] for g in _GROUPS}
    for f, pers in enumerate(tr.persons):
        for d, pid in enumerate(pers):
            if pid < 0:
                continue
            p = int(np.flatnonzero(crowd.person_ids == pid)[0])
            e = np.linalg.norm(tr.keypoints[f][d] - uv[f, p], axis=-1) / h_px[f, p]
            ok = tr.scores[f][d] >= 0.5
            for g, idx in _GROUPS.items():
                sel = np.array(idx)[ok[idx]]
                errs[g].extend(e[sel].tolist())
    out = {g: 100 * float(np.mean(v)) if v else float("nan") for g, v in errs.items()}
    allv = [x for v in errs.values() for x in v]
    out["all"] = 100 * float(np.mean(allv)) if allv else float("nan")
    return out


__all__ = ["points_vs_range", "lidar_standin_error", "camera_standin_error", "replace"]


def main() -> int:  # pragma: no cover - prints the tables of docs/synthetic.md
    """``python -m freecap_core.synthetic.calibration``: print the realism figures (takes ~1 min)."""
    from .scenes import build_scene

    ranges = (3.0, 5.0, 7.5, 10.0, 15.0, 20.0, 25.0)
    print("points on one 1.75 m person vs range (m):", ranges)
    for b in (16, 32, 64, 128):
        print(f"  {b:3d} beams:", np.round(points_vs_range(b, ranges)).astype(int).tolist())
    agg: dict[str, list[float]] = {}
    for name, seeds in (("crowd20", (0, 1)), ("ten_people_4cams", (0, 1)), ("far_walkers", (0,))):
        for sd in seeds:
            sc = build_scene(name, seed=sd, seconds=10.0)
            for r in lidar_standin_error(sc):
                a = agg.setdefault(r["range_m"], [0, 0.0, 0.0, 0.0])
                a[0] += r["n"]
                a[1] += r["mpjpe_mm"] * r["n"]
                a[2] += r["mpjpe_observed_mm"] * r["n"]
                a[3] += r["observed_share"] * r["n"]
            if sd == 0:
                for cid, tr in sc.camera_tracks.items():
                    e = camera_standin_error(sc, cid)
                    nt = np.mean([np.sum(p >= 0) for p in tr.persons])
                    nf = np.mean([np.sum(p < 0) for p in tr.persons])
                    print(f"2D {name}/{cid}: " + ", ".join(f"{k} {v:.2f}%" for k, v in e.items())
                          + f"; true detections/frame {nt:.2f}, false positives/frame {nf:.2f}")
    print("LiDAR stand-in MPJPE by range: band, person-sweeps, all joints mm, observed joints mm, observed share")
    for k in sorted(agg, key=lambda x: float(x.split("-")[0])):
        n, a, b, c = agg[k]
        print(f"  {k:>6} m  {int(n):5d}  {a / n:6.1f}  {b / n:6.1f}  {c / n:.3f}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
