"""The LiDAR's facing evidence as the cameras' prior (issue 24; docs/experiments/facing-prior-2026-12-22.md).

Records each row of ``freecap bench lidar --cameras truth`` once (the stage's output frames, facing_llr
included, the truth-matched views and each matched estimate's truth, as the benchmark's ``evaluate`` builds
them), then replays :class:`freecap_core.camera_facing.CameraFacing` over them with any config, giving the
benchmark's ``facing_wrong_cameras`` / ``mpjpe_cameras_mm`` to the digit, and the per-estimate table
(``facing_llr``, LiDAR wrong, decided, the views' LLR) that the prior's two constants are read from.

    python docs/experiments/facing_prior_study.py record --rows presets     # the 12 development rows
    python docs/experiments/facing_prior_study.py calibrate                 # fit c, e on the development rows
    python docs/experiments/facing_prior_study.py autocorr                  # the votes' within-track correlation
    python docs/experiments/facing_prior_study.py replay [--corr 1.4 --outlier 0.01] [--rows heldout] [--wire]

(run from the repository root with PYTHONPATH=. so that the tree's own freecap_core is imported.)

Cache: /tmp/facing/rec_<scene>_<pattern>_<beams>.pkl.
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

CACHE = Path("/tmp/facing")
PRESET_ROWS = [(s, "spinning", b) for s in ("crowd20", "mixed5", "far_walkers") for b in (16, 32, 64)] + \
    [(s, "rosette", 32) for s in ("crowd20", "mixed5", "far_walkers")]
HELDOUT_ROWS = [(s, "spinning", b) for s in ("heldout_near", "heldout_far") for b in (16, 32, 64, 128)] + \
    [(s, "rosette", 32) for s in ("heldout_near", "heldout_far")]


def _path(scene, pattern, beams):
    return CACHE / f"rec_{scene}_{pattern}_{beams}.pkl"


def record(scene_name, pattern, beams, seconds=6.0, seed=0):
    """One row's sweeps through the stage, as services/offline/bench/lidar.py's evaluate runs them."""
    from freecap_core.lidar_pose import LidarPersonsStage, LidarPoseEstimator, front_back_flip
    from freecap_core.synthetic import build_scene
    from services.offline.bench.lidar import _match, _views_at, facing_cameras, scene_config

    cfg = replace(scene_config(scene_name, seconds), lidar_beams=beams)
    if not cfg.cameras:
        cfg = replace(cfg, cameras=facing_cameras(float(max(cfg.area_size_m)) * 0.8))
    scene = build_scene(cfg, seed=seed, seconds=seconds)
    if pattern == "rosette":
        from freecap_core.synthetic.solid_state import RosetteLidar

        scene._lidar = RosetteLidar(cfg)
    gt = scene.ground_truth
    stage = LidarPersonsStage(LidarPoseEstimator())
    bg_s = stage.people.config.background_seconds
    pid_index = {int(p): i for i, p in enumerate(gt.person_ids)}
    t0 = float(gt.lidar_t[0])
    sweeps = []
    for seq in range(len(gt.lidar_t)):
        sweep, lab = scene.lidar_sweep(seq)
        frame = stage.people.process(sweep)
        persons = stage.resolve_facing(frame, stage.estimator.persons(frame))
        if sweep.t - t0 <= bg_s + 1e-6:
            continue
        m = _match(frame.labels, lab, frame.track_ids)
        views = _views_at(scene, float(sweep.t), m)
        pairs = []  # (row of the estimate, truth joints, truth turned round, person id)
        for gid in gt.person_ids.tolist():
            if gid not in m:
                continue
            gj = gt.joints[seq][pid_index[gid]]
            if not np.all(np.isfinite(gj)):
                continue
            k = int(np.flatnonzero(persons.track_ids == m[gid])[0])
            pairs.append((k, gj, front_back_flip(gj), gid, bool(stage.facing_decided[k]),
                          float(stage.facing_evidence_s[k])))
        sweeps.append((persons, views, pairs))
    return sweeps


def _err(a, b):
    return 1000 * np.linalg.norm((a - a[0]) - (b - b[0]), axis=1).mean()


def replay(sweeps, config, with_prior=True, wire=False):
    """The benchmark's camera columns for one recorded row, and the per-estimate table. ``wire``: each frame as the
    live fuser gets it, through the bus schema (float32 joints and evidence)."""
    from freecap_core.camera_facing import CameraFacing
    from services.bus import schema

    cf = CameraFacing(config)
    wrong, errs, table = [], [], []
    for persons, views, pairs in sweeps:
        if wire:
            persons = schema.decode(schema.encode(persons))
        p_in = persons if with_prior else replace(persons, facing_llr=None)
        faced = cf.process(p_in, views)
        dec = {d.track_id: d for d in cf.last_decisions}
        for k, gj, gf, gid, decided, ev in pairs:
            pj, cj = persons.joints[k], faced.joints[k]
            e = _err(cj, gj)
            errs.append(e)
            wrong.append(_err(cj, gf) < e)
            d = dec.get(int(persons.track_ids[k]))
            L = float(persons.facing_llr[k]) if persons.facing_llr is not None else float("nan")
            table.append(dict(t=float(persons.t), track=int(persons.track_ids[k]), gid=gid, L=L, decided=decided,
                              evidence_s=ev, lidar_wrong=bool(_err(pj, gf) < _err(pj, gj)),
                              view_llr=None if d is None else d.llr, ncams=0 if d is None else len(d.cameras),
                              verdict=None if d is None else d.verdict, cam_wrong=bool(wrong[-1])))
    return float(np.mean(wrong)), float(np.mean(errs)), dict(cf.stats), table


def vote_autocorrelation(rows):
    """Within-track autocorrelation of the model's raw front/back answers being wrong (before the stage's facing),
    each track's series centred on its own rate; prints lags 1-8 and the integrated autocorrelation time."""
    from freecap_core.lidar_pose import LidarPersonsStage, LidarPoseEstimator, body_facing_xy
    from freecap_core.synthetic import build_scene
    from services.offline.bench.lidar import _match, scene_config

    est = LidarPoseEstimator()
    series = []
    for scene_name, pattern, beams in rows:
        cfg = replace(scene_config(scene_name, 6.0), lidar_beams=beams)
        scene = build_scene(cfg, seed=0, seconds=6.0)
        if pattern == "rosette":
            from freecap_core.synthetic.solid_state import RosetteLidar

            scene._lidar = RosetteLidar(cfg)
        gt = scene.ground_truth
        stage = LidarPersonsStage(est)
        pid = {int(p): i for i, p in enumerate(gt.person_ids)}
        seqs = {}
        for seq in range(len(gt.lidar_t)):
            sweep, lab = scene.lidar_sweep(seq)
            frame = stage.people.process(sweep)
            persons = est.persons(frame)
            stage.resolve_facing(frame, persons)
            if sweep.t - float(gt.lidar_t[0]) <= stage.people.config.background_seconds + 1e-6:
                continue
            for gid, tid in _match(frame.labels, lab, frame.track_ids).items():
                gj = gt.joints[seq][pid[gid]]
                if not np.all(np.isfinite(gj)):
                    continue
                k = int(np.flatnonzero(persons.track_ids == tid)[0])
                d = float(body_facing_xy(persons.joints[k]) @ body_facing_xy(gj))
                if abs(d) > 0.3:  # a vote, not side-on
                    seqs.setdefault((gid, tid), []).append(d < 0)
        series += [np.array(v, float) for v in seqs.values() if len(v) >= 10]

    def acf(lag):
        num = den = 0.0
        for x in series:
            if x.std() > 0:
                y = x - x.mean()
                num += float(y[:-lag] @ y[lag:])
                den += float(y @ y) * (len(y) - lag) / len(y)
        return num / den

    rho = [acf(k) for k in range(1, 9)]
    print(f"{len(series)} tracks with >= 10 votes ({sum(x.std() > 0 for x in series)} with a wrong one); "
          f"autocorrelation, lags 1-8: {np.round(rho, 3).tolist()}; integrated time 1 + 2 sum(rho > 0) = "
          f"{1 + 2 * sum(r for r in rho if r > 0):.2f}; AR(1) (1 + r1) / (1 - r1) = {(1 + rho[0]) / (1 - rho[0]):.2f}")


def _rows(which):
    return PRESET_ROWS if which == "presets" else HELDOUT_ROWS


def _load(row):
    with open(_path(*row), "rb") as f:
        return pickle.load(f)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("cmd", choices=("record", "replay", "calibrate", "autocorr"))
    ap.add_argument("--rows", default="presets", choices=("presets", "heldout"))
    ap.add_argument("--only", default=None, help="scene,pattern,beams")
    ap.add_argument("--corr", type=float, default=None)
    ap.add_argument("--outlier", type=float, default=None)
    ap.add_argument("--no-prior", action="store_true")
    ap.add_argument("--wire", action="store_true", help="replay the frames through the bus schema (as the fuser)")
    a = ap.parse_args(argv)
    CACHE.mkdir(exist_ok=True)
    rows = _rows(a.rows)
    if a.only:
        s, p, b = a.only.split(",")
        rows = [(s, p, int(b))]
    if a.cmd == "autocorr":
        vote_autocorrelation(rows)
        return
    if a.cmd == "record":
        for row in rows:
            sw = record(*row)
            with open(_path(*row), "wb") as f:
                pickle.dump(sw, f)
            print(row, len(sw), "sweeps", file=sys.stderr, flush=True)
        return
    from freecap_core.camera_facing import CameraFacingConfig

    kw = {}
    if a.corr is not None:
        kw["lidar_vote_correlation"] = a.corr
    if a.outlier is not None:
        kw["lidar_outlier_share"] = a.outlier
    cfg = CameraFacingConfig(**kw)
    if a.cmd == "replay":
        out = []
        for row in rows:
            w, e, st, _ = replay(_load(row), cfg, with_prior=not a.no_prior, wire=a.wire)
            out.append(dict(scene=row[0], pattern=row[1], beams=row[2], facing_wrong_cameras=round(w, 4),
                            mpjpe_cameras_mm=round(e, 2), camera_facing=st))
            print(json.dumps(out[-1]), flush=True)
        return
    # calibrate: the LiDAR-only figures per estimate -> ML fit of P(as given right | L) = (1 - e) s(L / c) + e / 2
    L, wrong = [], []
    for row in rows:
        _, _, _, tab = replay(_load(row), cfg, with_prior=False)
        for r in tab:
            if np.isfinite(r["L"]):
                L.append(r["L"])
                wrong.append(r["lidar_wrong"])
    L, wrong = np.array(L), np.array(wrong)
    best = None
    for c in np.arange(1.0, 20.01, 0.25):
        for e in np.exp(np.linspace(np.log(1e-4), np.log(0.5), 60)):
            l = L / c
            p_right = (1 - e) / (1 + np.exp(-l)) + e / 2
            ll = np.sum(np.where(wrong, np.log1p(-p_right), np.log(p_right)))
            if best is None or ll > best[0]:
                best = (ll, c, e)
    print(f"{len(L)} estimates, wrong {wrong.mean():.4f}; ML fit: c {best[1]:.2f}, e {best[2]:.4f} "
          f"(log-lik {best[0]:.1f})")
    for lo, hi in ((-np.inf, -10), (-10, -3), (-3, 0), (0, 0), (0, 3), (3, 10), (10, 20), (20, 40), (40, np.inf)):
        sel = (L == 0) if lo == hi == 0 else (L > lo) & (L <= hi) & (L != 0)
        if sel.any():
            print(f"L in ({lo}, {hi}]: n {sel.sum():5d}, wrong {wrong[sel].mean():.4f}")


if __name__ == "__main__":
    main()
