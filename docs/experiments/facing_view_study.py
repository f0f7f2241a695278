"""Are the cameras' per-view front/back LLRs calibrated, and which views are wrong? (issue 24;
docs/experiments/facing-view-2026-12-22.md).

Reads the rows recorded by ``facing_prior_study.py record`` (/tmp/facing/rec_*.pkl: the stage's output frames, the
truth-matched views, each estimate's truth) and, per (camera view, person, frame) pair, the view's evidence
(:func:`freecap_core.camera_facing.decide_facing` with that one view, no LiDAR prior) with the truth (is the
estimate as given the right way round?) and the pair's diagnostics: the face cosine, the keypoints used, the depth,
and the fit of the better hypothesis (the mean per-keypoint ``d^2`` at the best turn, scale 1).

    PYTHONPATH=. python docs/experiments/facing_view_study.py collect [--rows presets|heldout]   # -> /tmp/fv/pairs_*.npz
    PYTHONPATH=. python docs/experiments/facing_view_study.py report  [--rows presets|heldout]
    PYTHONPATH=. python docs/experiments/facing_view_study.py percam  [--seed 1]   # summed views by camera count
    PYTHONPATH=. python docs/experiments/facing_view_study.py yawmap  [--seed 1] [--rows heldout]
    PYTHONPATH=. python docs/experiments/facing_view_study.py residual [--seed 1]  # what stays wrong, by facing

``--seed 1``: rows recorded with seed 1 (development data: ``facing_prior_study.record(*row, seed=1)`` pickled to
/tmp/fv/rec1_<scene>_<pattern>_<beams>.pkl). ``yawmap`` needs the tree of the commit that had
``CameraFacingConfig.facing_outlier_share`` (the wide +-90 deg turns; reverted after it).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from facing_prior_study import _load, _rows  # noqa: E402

OUT = Path("/tmp/fv")


def _config(rho):
    """The default config with ``facing_outlier_share = rho`` (the field of commit d892a23, reverted after it; on a
    tree without it only rho 0, the default, can be had)."""
    from freecap_core.camera_facing import CameraFacingConfig

    if hasattr(CameraFacingConfig(), "facing_outlier_share"):
        return CameraFacingConfig(facing_outlier_share=rho)
    if rho:
        raise SystemExit("facing_outlier_share: run at commit d892a23 (git worktree add ... d892a23)")
    return CameraFacingConfig()


def _load_rec(row, seed):
    if seed == 0:
        return _load(row)
    import pickle

    scene, pattern, beams = row
    with open(OUT / f"rec{seed}_{scene}_{pattern}_{beams}.pkl", "rb") as f:
        return pickle.load(f)


def collect(rows, config=None, seed=0):
    import freecap_core.camera_facing as cfm
    from freecap_core.lidar_pose import body_facing_xy

    cfg = config or cfm.CameraFacingConfig()
    orig = cfm._facing_evidence
    box = {}

    def wrapped(*a, **k):
        d = {}
        out = orig(*a, **k, diag=d)
        box.update(d, body=out[0], face=out[1], person=a[3])
        return out

    cfm._facing_evidence = wrapped
    recs = []
    try:
        for ri, row in enumerate(rows):
            for persons, views, pairs in _load_rec(row, seed):
                p = replace(persons, facing_llr=None)
                fz = {k: float(body_facing_xy(persons.joints[k]) @ body_facing_xy(gj)) for k, gj, _, _, _, _ in pairs}
                truth = {k: (gid, bool(np.linalg.norm((persons.joints[k] - persons.joints[k][0]) - (gf - gf[0]), axis=1).mean()
                              < np.linalg.norm((persons.joints[k] - persons.joints[k][0]) - (gj - gj[0]), axis=1).mean()))
                         for k, gj, gf, gid, _, _ in pairs}
                for v in cfm._nearest_views(views, float(persons.t), cfg.max_view_dt_s):
                    box.clear()
                    dec = cfm.decide_facing(p, [v], cfg)
                    if "lp" not in box:
                        continue
                    d2 = box["d2"][:, 0]  # (H, G, N, K): the labels as given
                    n = np.maximum(box["n"], 1)
                    fit = (d2.sum(-1) / n).min(axis=(0, 1))  # the better hypothesis at its best turn, mean d^2
                    for i, k in enumerate(box["person"].tolist()):
                        if k not in truth or box["n"][i] < cfg.min_keypoints:
                            continue
                        w = dec[k].llr / (box["body"][i] + box["face"][i]) if (box["body"][i] + box["face"][i]) else 0.0
                        recs.append((ri, float(persons.t), int(persons.track_ids[k]), truth[k][0], truth[k][1],
                                     box["body"][i], box["face"][i], w, box["cos"][i], box["n"][i],
                                     float(np.nanmedian(box["z"][i])), fit[i],
                                     box["lp"][0, i], box["lp"][1, i], sum(map(ord, v.estimate.camera_id)), fz[k]))
    finally:
        cfm._facing_evidence = orig
    names = "row t track gid wrong body face w cos n z fit lp0 lp1 cam facing_cos".split()
    arr = np.array(recs, float)
    return {nm: arr[:, j] for j, nm in enumerate(names)}


def _bins(llr, right, edges):
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        s = (llr > lo) & (llr <= hi)
        if s.sum():
            out.append(f"({lo:g},{hi:g}] n {s.sum():5d} pred {np.mean(1 / (1 + np.exp(-llr[s]))):.3f} "
                       f"obs {right[s].mean():.3f}")
    return out


def report(d, rows):
    llr = (d["body"] + d["face"]) * d["w"]
    right = d["wrong"] == 0
    edges = [-np.inf, -10, -4.6, -2, 0, 2, 4.6, 10, np.inf]
    print(f"{len(llr)} pairs; reliability, all:")
    print("\n".join(_bins(llr, right, edges)))
    turned = llr <= -4.6
    print(f"views saying turned (<= -4.6): {turned.sum()}, wrong {np.mean(right[turned]):.3f}; saying kept (>= 4.6) "
          f"{(llr >= 4.6).sum()}, wrong {np.mean(~right[llr >= 4.6]):.3f}")
    ros = np.array([rows[int(r)][1] == "rosette" for r in d["row"]])
    for name, sel in (("rosette", ros), ("spinning", ~ros), ("side |c|<0.4", np.abs(d["cos"]) < 0.4),
                      ("z > 8 m", d["z"] > 8), ("fit (mean d2) > 2", d["fit"] > 2), ("fit <= 1", d["fit"] <= 1)):
        t = sel & turned
        k = sel & (llr >= 4.6)
        print(f"{name:18s} n {sel.sum():5d} turned {t.sum():4d} wrong {np.mean(right[t]) if t.any() else 0:.3f} | "
              f"kept {k.sum():5d} wrong {np.mean(~right[k]) if k.any() else 0:.4f}")
    # the wrong "turned" views by the estimate's own facing error: its facing . the truth's
    fc = d["facing_cos"]
    for lo, hi in ((-1.01, -0.5), (-0.5, 0.0), (0.0, 0.6), (0.6, 1.01)):
        s = (fc > lo) & (fc <= hi)
        t = s & turned
        print(f"estimate facing . truth in ({lo:g},{hi:g}]: pairs {s.sum():5d}, as given right {right[s].mean():.3f}; "
              f"views turned {t.sum():4d}, of them on a right estimate {(t & right).sum()}")
    # the wrong "turned" verdicts by fit quality
    for lo, hi in ((0, 0.5), (0.5, 1), (1, 2), (2, 4), (4, 100)):
        s = (d["fit"] > lo) & (d["fit"] <= hi)
        t = s & turned
        print(f"fit ({lo},{hi}] n {s.sum():5d}; turned {t.sum():4d} wrong {np.mean(right[t]) if t.any() else 0:.3f}; "
              f"|llr|>4.6 wrong {np.mean((llr[s] > 0) != right[s]) if s.any() else 0:.3f}; "
              + " ".join(_bins(llr[s], right[s], [-np.inf, -4.6, 0, 4.6, np.inf])))


def residual(rows, seed, rho):
    """The estimates still wrong after :class:`CameraFacing` (memory and LiDAR prior, as the bench): their facing
    . the truth's (a side-on estimate, |cos| < 0.5, is one neither front/back hypothesis describes)."""
    from facing_prior_study import _err

    from freecap_core.camera_facing import CameraFacing
    from freecap_core.lidar_pose import body_facing_xy

    cos_wrong, n = [], 0
    for row in rows:
        cf = CameraFacing(_config(rho))
        for persons, views, pairs in _load_rec(row, seed):
            faced = cf.process(persons, views)
            for k, gj, gf, _, _, _ in pairs:
                cj = faced.joints[k]
                n += 1
                if _err(cj, gf) < _err(cj, gj):
                    cos_wrong.append(float(body_facing_xy(cj) @ body_facing_xy(gj)))
    c = np.array(cos_wrong)
    print(f"seed {seed}, facing_outlier_share {rho}: {len(c)} of {n} wrong after the cameras; facing . truth < -0.5 "
          f"(turned round): {np.sum(c < -0.5)}, in [-0.5, 0.5] (side-on): {np.sum(np.abs(c) <= 0.5)}, > 0.5 "
          f"(facing right, limbs wrong): {np.sum(c > 0.5)}")


def per_camera_count(d):
    """Per estimate, the views' summed LLR: the maximum-likelihood scale ``a`` of P(as given right) =
    sigmoid(a * sum + logit(base rate)), by the number of cameras that gave evidence (are views of one estimate
    independent?)."""
    llr = (d["body"] + d["face"]) * d["w"]
    key = np.stack([d["row"], d["t"], d["track"]], 1)
    u, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    total = np.zeros(len(u))
    np.add.at(total, inv, llr)
    ncams = np.bincount(inv, weights=(llr != 0).astype(float))
    right = np.zeros(len(u), bool)
    right[inv] = d["wrong"] == 0
    logit = np.log(right.mean() / (1 - right.mean()))

    def loglik(a, sel):
        p = np.clip(1 / (1 + np.exp(-(a * total[sel] + logit))), 1e-12, 1 - 1e-12)
        return float(np.sum(np.where(right[sel], np.log(p), np.log1p(-p))))

    print(f"{len(u)} estimates with a view, right {right.mean():.3f}")
    for lo, hi in ((1, 1), (2, 2), (3, 4), (5, 9)):
        sel = (ncams >= lo) & (ncams <= hi)
        if sel.sum() < 10:
            continue
        grid = np.linspace(0.05, 1.5, 59)
        a = grid[int(np.argmax([loglik(x, sel) for x in grid]))]
        t = sel & (total <= -4.6)
        print(f"  cameras {lo}-{hi}: n {sel.sum():5d}, ML scale {a:.2f} (log-lik {loglik(a, sel):.1f}, at 1: "
              f"{loglik(1.0, sel):.1f}); summed <= -4.6: {t.sum()}, of them right {(t & right).sum()}")


def yaw_map(rows, seed):
    """Would turning an estimate to the views' most likely turn (either hypothesis, the circle in 18 turns) fix
    the side-on ones? Views only, per frame, no memory and no LiDAR prior: the wrong estimates (the bench's test:
    nearer the truth turned round) as given, after the front/back verdict (views' LLR at +-4.6), and after the
    views' MAP (hypothesis, turn), applied where it beats the estimate as given (turn 0) by 4.6 nats (body only)."""
    from facing_prior_study import _err

    import freecap_core.camera_facing as cfm
    from freecap_core.lidar_pose import front_back_flip

    q = 0.002
    cfg = replace(_config(0.999999), label_swap_prob=q)  # the 9 turns over +-90 deg
    orig = cfm._facing_evidence
    box = {}

    def wrapped(*a, **k):
        d = {}
        out = orig(*a, **k, diag=d)
        box.update(d, person=a[3], body=out[0], face=out[1])
        return out

    def turn(j, y):
        c, s = np.cos(y), np.sin(y)
        d = j - j[0]
        o = j.copy()
        o[:, 0] = j[0, 0] + c * d[:, 0] - s * d[:, 1]
        o[:, 1] = j[0, 1] + s * d[:, 0] + c * d[:, 1]
        return o

    unturned = 2 * cfm._HALF_GRID + 1 + cfm._OUTLIER_TURNS // 2  # the wide grid's turn 0
    tot = dict(n=0, given=0, front_back=0, yaw_map=0, yaw_map_applied=0)
    cfm._facing_evidence = wrapped
    try:
        for row in rows:
            for persons, views, pairs in _load_rec(row, seed):
                p = replace(persons, facing_llr=None)
                S, llr, seen = None, np.zeros(p.num_persons), np.zeros(p.num_persons, bool)
                for v in cfm._nearest_views(views, float(p.t), cfg.max_view_dt_s):
                    box.clear()
                    dec = cfm.decide_facing(p, [v], cfg)
                    if "ll" not in box:
                        continue
                    ll = np.logaddexp(box["ll"][:, 0] + np.log1p(-q), box["ll"][:, 1] + np.log(q))  # (H, G, N)
                    if S is None:
                        S, yaw = np.zeros(ll.shape[:2] + (p.num_persons,)), box["yaw"]
                    for i, k in enumerate(box["person"].tolist()):
                        ev = box["body"][i] + box["face"][i]
                        if box["n"][i] < cfg.min_keypoints or not ev:
                            continue
                        w = dec[k].llr / ev
                        S[:, :, k] += w * ll[:, :, i]
                        seen[k] |= w > 0
                        llr[k] += dec[k].llr
                for k, gj, gf, _, _, _ in pairs:
                    if not seen[k]:
                        continue
                    pj = persons.joints[k]

                    def wrong(j, gj=gj, gf=gf):
                        return int(_err(j, gf) < _err(j, gj))

                    tot["n"] += 1
                    tot["given"] += wrong(pj)
                    tot["front_back"] += wrong(front_back_flip(pj) if llr[k] <= -4.6 else pj)
                    s = S[:, :, k]
                    h, g = np.unravel_index(int(np.argmax(s)), s.shape)
                    if s[h, g] - s[0, unturned] > 4.6:
                        tot["yaw_map"] += wrong(turn(front_back_flip(pj) if h else pj, yaw[g]))
                        tot["yaw_map_applied"] += 1
                    else:
                        tot["yaw_map"] += wrong(pj)
    finally:
        cfm._facing_evidence = orig
    print(f"seed {seed}: wrong estimates of {tot['n']} seen: as given {tot['given']}, front/back verdict "
          f"{tot['front_back']}, views' MAP turn {tot['yaw_map']} (applied to {tot['yaw_map_applied']})")


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("cmd", choices=("collect", "report", "percam", "yawmap", "residual"))
    ap.add_argument("--rows", default="presets", choices=("presets", "heldout"))
    ap.add_argument("--seed", type=int, default=0, help="1: the rows recorded with seed 1 (/tmp/fv/rec1_*.pkl)")
    a = ap.parse_args(argv)
    OUT.mkdir(exist_ok=True)
    rows = _rows(a.rows)
    path = OUT / f"pairs_{a.rows}_seed{a.seed}.npz"
    if a.cmd == "residual":
        for rho in (0.0, 0.07) if hasattr(_config(0.0), "facing_outlier_share") else (0.0,):
            residual(rows, a.seed, rho)
        return
    if a.cmd == "yawmap":
        yaw_map(rows, a.seed)
        return
    if a.cmd == "collect":
        np.savez(path, **collect(rows, _config(0.0), seed=a.seed))
    d = dict(np.load(path))
    if a.cmd == "percam":
        per_camera_count(d)
        return
    report(d, rows)


if __name__ == "__main__":
    main()
