"""The estimator's change decomposed on the same residuals (docs/experiments/camera-noise-exact-2026-12-21f.md).

Runs ``camera_noise_study.py`` (same arguments; the fuser as checked out) and, at every frame's samples, also forms
the older samples from the same residuals ("joint" leverage): (a) the trace's |r|^2 / (2 - tr H), H = w_eff B S B^T
(before), (b) the exact r^T (I - H)^-1 r / 2 with that H, (c) the trace's with the sandwich redundancy, (d) the exact
with the sandwich (after). Prints per camera the truth's ratio and each sample's sqrt(median / ln 2), and the
median and 10th percentile of the redundancy's eigenvalue ratio. Run from a worktree root.

Usage: python docs/experiments/camera_noise_exact_decomp.py --oracle [--scene mixed5 --seconds 10]
"""

import contextlib
import io
import json
import runpy
import sys

import numpy as np

sys.path.insert(0, ".")
from freecap_core import fusion as F  # noqa: E402
from freecap_core.fusion_camera_noise import variance_ratio_samples  # noqa: E402

REC = []
_orig = F.Fuser._learn_camera_noise


def _wrap(self, x, objective, cams, stats):
    _orig(self, x, objective, cams, stats)
    smp = self.last_camera_noise_samples
    if smp is None or len(smp) < 10:
        return
    c, ob, q, good, lev, e, used, ids, qual, red = smp
    cfg = self.config
    pc = np.einsum("mij,mj->mi", ob.R, x[ob.p, ob.j]) + ob.t
    zs = np.where(pc[:, 2] > 0.1, pc[:, 2], 1.0)
    ab = pc[:, :2] / zs[:, None]
    sig = np.maximum(ob.sig0 / np.maximum(zs, 0.1), ob.floor)
    w = ob.w
    w_eff = w / (1 + (e * e).sum(-1) / cfg.cauchy_k**2)
    B = (ob.f2 / (zs * sig)[:, None])[..., None] * (ob.R[:, :2] - ab[..., None] * ob.R[:, None, 2])
    BtB = np.einsum("mai,maj->mij", B, B)
    Hj = np.add.reduceat((BtB * w_eff[:, None, None]).reshape(-1, 9), ob.starts).reshape(-1, 3, 3)
    wl = objective.wL.reshape(-1)[ob.slot] + 1e-2 / cfg.lidar_sigma_m**2
    run = np.repeat(np.arange(len(ob.starts)), np.diff(np.r_[ob.starts, len(ob.p)]))
    Sj = np.linalg.inv(Hj + wl[:, None, None] * np.eye(3))[run]
    R_old = np.eye(2) - w_eff[:, None, None] * np.einsum("mai,mij,mbj->mab", B, Sj, B)
    r = e * np.sqrt(w)[:, None]
    qa = (r * r).sum(-1) / np.trace(R_old, axis1=1, axis2=2)
    qb, okb = variance_ratio_samples(r, R_old)
    qc = (r * r).sum(-1) / np.trace(red, axis1=1, axis2=2)
    ev = np.linalg.eigvalsh(red)
    u2 = used**2
    REC.append((np.array([ids[k] for k in c]), qa * u2, qb * u2, qc * u2, q * u2, good & okb, ev[:, 0] / ev[:, 1]))


def _ratio(v):
    return np.sqrt(np.median(v) / np.log(2))


def main():
    F.Fuser._learn_camera_noise = _wrap
    sys.argv = ["camera_noise_study.py"] + sys.argv[1:] + ["--json"]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        runpy.run_path("docs/experiments/camera_noise_study.py", run_name="__main__")
    out = json.loads(buf.getvalue())
    cams = np.concatenate([r[0] for r in REC])
    good = np.concatenate([r[5] for r in REC])
    names = ["trace,I-H(w_eff) (before)", "exact,I-H(w_eff)", "trace,sandwich", "exact,sandwich (after)"]
    print("J Err (PS)", out["j_err_ps_mm"])
    for cid in sorted(set(cams.tolist())):
        s = (cams == cid) & good
        vals = [_ratio(np.concatenate([r[k] for r in REC])[s]) for k in (1, 2, 3, 4)]
        er = np.concatenate([r[6] for r in REC])[s]
        print(cid, "truth", out["cameras"][cid]["truth_median"], " ".join(f"{n}={v:.3f}" for n, v in zip(names, vals)),
              f"eigenvalue ratio median {np.median(er):.2f} p10 {np.percentile(er, 10):.2f}")


if __name__ == "__main__":
    main()
