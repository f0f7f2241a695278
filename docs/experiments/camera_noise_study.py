"""Camera (and LiDAR) noise: what the fuser assumes, what the fused joints' residuals estimate, what the truth says.

Runs the offline pipeline on a development scene (``bench accuracy``'s scene, seconds and seed) and records, per
fused frame, every used camera observation: its whitened residual at the fused joints over its redundancy (the
estimator's sample, :mod:`freecap_core.fusion_camera_noise`) and the same observation's error against the TRUE
joints (the synthetic truth, projected by the pose the fuser used), both as variance ratios against the modelled
std; and each LiDAR joint's error against the truth over its modelled std. Prints per camera and joint group the
truth's ratio (median-based, as the estimator; RMS), the estimator's final ratio and its samples' ratio.

Usage: python docs/experiments/camera_noise_study.py [--scene ten_people_4cams] [--seconds 3] [--oracle]
       [--variant base|coco17|drop20] [--memory 2000] [--leverage full|joint] [--prior 100]
       [--lidar-sigma M] [--lidar-memory 2000] [--lidar-frozen] [--no-cameras]

With the LiDAR's own variance component (``FusionConfig.lidar_noise_memory``) the "lidar" entry also gives the
estimator's final ratio per joint group against the truth's (median-based, chi2_3, and RMS).
"""

import argparse
import dataclasses
import json
import sys

import numpy as np

sys.path.insert(0, ".")
from freecap_core import fusion as F  # noqa: E402
from freecap_core.fusion_camera_noise import JOINT_GROUPS, NUM_JOINT_GROUPS  # noqa: E402
from freecap_core.fusion_lidar_noise import lidar_sigma  # noqa: E402
from freecap_core.pipeline import PipelineConfig, oracle_factory, run_offline  # noqa: E402
from freecap_core.skeleton import SMPL_JOINT_NAMES  # noqa: E402
from freecap_core.synthetic import build_scene  # noqa: E402
from services.offline.bench import accuracy as A  # noqa: E402

LN2 = np.log(2.0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default="ten_people_4cams")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--oracle", action="store_true")
    ap.add_argument("--variant", default="base")
    ap.add_argument("--memory", type=int, default=2000)
    ap.add_argument("--leverage", default="joint")
    ap.add_argument("--prior", type=float, default=100.0)
    ap.add_argument("--frozen", action="store_true", help="the samples are gathered, the ratio applied stays 1 (as off)")
    ap.add_argument("--lidar-sigma", type=float, default=None, help="FusionConfig.lidar_sigma_m (a diagnostic)")
    ap.add_argument("--lidar-memory", type=int, default=None, help="FusionConfig.lidar_noise_memory (0: off)")
    ap.add_argument("--lidar-frozen", action="store_true", help="the LiDAR samples are gathered, its ratio stays 1")
    ap.add_argument("--no-cameras", action="store_true", help="LiDAR only (bench's lidar_only)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    cfg = A._scene_config(a.scene, a.seconds)
    scene = build_scene(cfg, seed=A._scene_seed(a.scene, a.seed), seconds=a.seconds)
    frames = list(scene.iter_frames())
    if a.variant != "base":
        frames = A._partial_lidar(frames, a.variant, a.seed)
    gt = scene.ground_truth
    col = {int(p): k for k, p in enumerate(gt.person_ids)}
    rec = {"cam": [], "j": [], "v_est": [], "v_true": [], "lev": [], "qual": []}
    lid = {"v": [], "c": [], "j": []}
    orig = F.Fuser.process

    def process(self, lidar, views=()):
        out = orig(self, lidar, views)
        f = int(np.argmin(np.abs(gt.lidar_t - lidar.t)))
        cols = np.array([col.get(int(i), -1) for i in lidar.track_ids])
        G = gt.joints[f][np.maximum(cols, 0)]  # (P, 24, 3)
        G[cols < 0] = np.nan
        cfgf = self.config
        cL = np.where(np.all(np.isfinite(lidar.joints), -1), lidar.confidence, 0.0)
        sL = lidar_sigma(cL, cfgf.lidar_sigma_m, cfgf.lidar_noise_table, cfgf.lidar_conf_power,
                         cfgf.lidar_occlusion_factor, cfgf.lidar_low_confidence)
        seen = (cL > 0) & np.isfinite(G[..., 0])
        d = lidar.joints - G
        lid["v"].append(((d * d).sum(-1) / (3 * sL**2))[seen])
        lid["c"].append(cL[seen])
        lid["j"].append(np.nonzero(seen)[1])
        smp = getattr(self, "last_camera_noise_samples", None)
        if smp is not None and smp[1] is not None:
            c, ob, q, good, lev, e, used, ids, qual = smp[:9]
            rec["qual"].append(qual[c][good])
            self.last_camera_noise_samples = None
            Xt = G[ob.p, ob.j]
            pc = np.einsum("mij,mj->mi", ob.R, Xt) + ob.t
            z = pc[:, 2]
            sig = np.maximum(ob.sig0 / np.maximum(z, 0.1), ob.floor)
            et = (ob.f2 * pc[:, :2] / z[:, None] + ob.c2 - ob.uv0) / sig[:, None]
            vt = ob.w * (et * et).sum(-1) / 2.0 * used**2  # relative to the modelled std x quality
            keep = good & np.isfinite(vt)
            rec["cam"] += [ids[k] for k in c[keep]]
            rec["j"].append(ob.j[keep])
            rec["v_est"].append((q * used**2)[keep])
            rec["v_true"].append(vt[keep])
            rec["lev"].append(lev[keep])
        return out

    F.Fuser.process = process
    if a.frozen:
        from freecap_core.fusion_camera_noise import CameraNoiseEstimate
        CameraNoiseEstimate.ratio = lambda self, cid: np.ones(24)
    fc = dataclasses.replace(F.FusionConfig(), camera_noise_memory=a.memory, camera_noise_leverage=a.leverage,
                             camera_noise_prior=a.prior)
    if a.lidar_memory is not None:
        fc = dataclasses.replace(fc, lidar_noise_memory=a.lidar_memory)
    if a.lidar_frozen:
        F.LIDAR_NOISE_RATIO_RANGE = (1.0, 1.0)
    if a.lidar_sigma:
        fc = dataclasses.replace(fc, lidar_sigma_m=a.lidar_sigma)
    holder = {}
    orig_init = F.Fuser.__init__

    def init(self, config=None):
        orig_init(self, config)
        holder["fuser"] = self

    F.Fuser.__init__ = init
    from freecap_core.matching import MatchingConfig, refit_steps_for_ms
    res = run_offline(frames, config=PipelineConfig(fusion=fc, cameras=() if a.no_cameras else None, matching=MatchingConfig(refit_steps_per_frame=refit_steps_for_ms(0))),
                      matcher_factory=oracle_factory(gt) if a.oracle else None)
    row = A._score("study", a.scene, len(gt.cameras), gt, res, lidar_input=A._lidar_input(frames, gt))
    fu = holder["fuser"]
    cams = np.array(rec["cam"])
    j = np.concatenate(rec["j"]) if rec["j"] else np.zeros(0, int)
    ve, vt, lev, qual = (np.concatenate(rec[k]) if rec[k] else np.zeros(0) for k in ("v_est", "v_true", "lev", "qual"))
    out = {"scene": a.scene, "variant": a.variant, "oracle": a.oracle, "memory": a.memory, "leverage": a.leverage,
           "j_err_ps_mm": round(row["j_err_ps_mm"], 2), "max_joint_err_mm": round(row["max_joint_err_mm"], 0), "cameras": {}}
    kp = {cid: c.kp_noise_frac for cid, c in ((s.camera_id, s) for s in cfg.cameras)} if hasattr(cfg, "cameras") else {}
    for cid in sorted(set(cams.tolist())):
        s = cams == cid
        ratio = lambda v: float(np.sqrt(np.median(v) / LN2)) if len(v) else float("nan")  # noqa: E731
        g = {}
        for k in range(NUM_JOINT_GROUPS):
            sg = s & (JOINT_GROUPS[j] == k)
            if sg.sum() >= 30:
                name = SMPL_JOINT_NAMES[int(np.flatnonzero(JOINT_GROUPS == k)[0])].replace("left_", "")
                g[name] = dict(n=int(sg.sum()), truth=round(ratio(vt[sg]), 2), samples=round(ratio(ve[sg]), 2),
                               final=round(float(fu.camera_noise.ratio(cid)[JOINT_GROUPS == k][0]) if fu.camera_noise else 1.0, 2))
        out["cameras"][cid] = dict(kp_noise_frac=kp.get(cid), n=int(s.sum()), truth_median=round(ratio(vt[s]), 3),
                                   truth_rms=round(float(np.sqrt(np.mean(vt[s]))), 3), samples_median=round(ratio(ve[s]), 3),
                                   final=round(fu.camera_noise.camera_ratio(cid), 3) if fu.camera_noise else 1.0,
                                   mean_leverage=round(float(lev[s].mean()), 3), mean_quality=round(float(qual[s].mean()), 3),
                                   truth_median_vs_model=round(ratio(vt[s] * qual[s] ** 2), 3), groups=g)
    lv, lc = np.concatenate(lid["v"]), np.concatenate(lid["c"])
    m3 = 0.7887  # median of chi2_3 / 3 over its mean
    out["lidar"] = {"n": int(len(lv)), "truth_median_ratio": round(float(np.sqrt(np.median(lv) / m3)), 3),
                    "truth_rms_ratio": round(float(np.sqrt(np.mean(lv))), 3),
                    "by_conf": {f"{lo:.1f}-{hi:.1f}": round(float(np.sqrt(np.median(lv[(lc > lo) & (lc <= hi)]) / m3)), 3)
                                for lo, hi in ((0, 0.3), (0.3, 0.8), (0.8, 0.9), (0.9, 1.0)) if ((lc > lo) & (lc <= hi)).sum() > 30}}
    est = getattr(fu, "lidar_noise", None)
    if est is not None:
        lj = np.concatenate(lid["j"])
        sid = est.cameras()[0] if est.cameras() else None
        out["lidar"]["final"] = round(est.camera_ratio(sid), 3) if sid else 1.0
        groups = {}
        for k in range(NUM_JOINT_GROUPS):
            sg = JOINT_GROUPS[lj] == k
            if sg.sum() >= 30:
                name = SMPL_JOINT_NAMES[int(np.flatnonzero(JOINT_GROUPS == k)[0])].replace("left_", "")
                groups[name] = dict(n=int(sg.sum()), truth=round(float(np.sqrt(np.median(lv[sg]) / m3)), 3),
                                    truth_rms=round(float(np.sqrt(np.mean(lv[sg]))), 3),
                                    final=round(float(est.ratio(sid)[JOINT_GROUPS == k][0]) if sid else 1.0, 3))
        out["lidar"]["groups"] = groups
    if a.json:
        print(json.dumps(out))
    else:
        print(json.dumps({k: v for k, v in out.items() if k != "cameras"}))
        for cid, v in out["cameras"].items():
            gs = " ".join(f"{n}:{d['truth']}/{d['samples']}/{d['final']}" for n, d in v["groups"].items())
            print(f"{cid}: kp_frac {v['kp_noise_frac']} n {v['n']} truth {v['truth_median']} (rms {v['truth_rms']}) "
                  f"samples {v['samples_median']} final {v['final']} lev {v['mean_leverage']} quality {v['mean_quality']} "
                  f"truth/model {v['truth_median_vs_model']}\n   {gs}")


if __name__ == "__main__":
    main()
