"""Which redundancy, which sample (docs/experiments/camera-noise-exact-2026-12-21f.md): a Monte Carlo of one joint.

One 3-D joint, a LiDAR term (information wl I, its error of that variance) and C cameras (random whitened Jacobians
B_k (2, 3), weights w_k), Gaussian errors of the model's variance (true ratio s = 1); the Cauchy (k = 3) IRLS solve
run to convergence; residuals whitened by the model's weight w. For three samples, the mean of q and sqrt(median(q)
/ ln 2) (both should read 1): the trace's sample with I - H(w_eff) (before), the exact 2x2 sample with I - H(w_eff),
and the exact sample with the sandwich redundancy (after, :meth:`freecap_core.fusion.Fuser._learn_camera_noise`).

Usage: python docs/experiments/camera_noise_exact_toy.py
"""

import numpy as np

K2 = 9.0  # cauchy_k^2


def trial(rng, C, wl, N=20000):
    B = rng.normal(size=(C, 2, 3)) * np.array([1.0, 0.6])[None, :, None] * 2.0
    w = rng.uniform(0.5, 1.0, C)
    n = rng.normal(size=(N, C, 2)) / np.sqrt(w)[None, :, None]
    nL = rng.normal(size=(N, 3)) / np.sqrt(wl)
    x = np.zeros((N, 3))  # the estimate's error
    for _ in range(30):
        e = n - np.einsum("kai,ni->nka", B, x)  # residual: the error less what x took up
        we = w[None] / (1 + (e * e).sum(-1) / K2)
        Hm = wl * np.eye(3) + np.einsum("nk,kai,kaj->nij", we, B, B)
        g = wl * nL + np.einsum("nk,kai,nka->ni", we, B, n)
        x = np.linalg.solve(Hm, g[..., None])[..., 0]
    e = n - np.einsum("kai,ni->nka", B, x)
    we = w[None] / (1 + (e * e).sum(-1) / K2)
    S = np.linalg.inv(wl * np.eye(3) + np.einsum("nk,kai,kaj->nij", we, B, B))
    BSB = np.einsum("kai,nij,kbj->nkab", B, S, B)
    D = np.einsum("nk,kai,kaj->nij", we - we**2 / w[None], B, B)
    SMS = S - S @ D @ S
    R_old = np.eye(2) - we[..., None, None] * BSB
    R_new = np.eye(2) - 2 * we[..., None, None] * BSB + w[None, :, None, None] * np.einsum("kai,nij,kbj->nkab", B, SMS, B)
    r = e * np.sqrt(w)[None, :, None]

    def exact(R):
        return np.einsum("nka,nkab,nkb->nk", r, np.linalg.inv(R), r) / 2

    samples = ((r * r).sum(-1) / np.trace(R_old, axis1=-2, axis2=-1), exact(R_old), exact(R_new))
    ev = np.linalg.eigvalsh(R_new.mean(0))
    emp = np.einsum("nka,nkb->kab", r, r) / N
    return [(np.mean(q), np.sqrt(np.median(q) / np.log(2))) for q in samples], ev[:, 0] / ev[:, 1], emp, R_old.mean(0), R_new.mean(0)


def main():
    rng = np.random.default_rng(0)
    for C, wl in ((1, 0.3), (2, 0.3), (2, 3.0), (4, 0.3)):
        out, er, emp, Ro, Rn = trial(rng, C, wl)
        print(f"C={C} wl={wl}: eigenvalue ratio of each camera's mean redundancy {np.round(er, 2)}")
        for name, (m, md) in zip(("trace, I-H(w_eff)", "exact, I-H(w_eff)", "exact, sandwich"), out):
            print(f"   {name:18s} mean q {m:.3f}  sqrt(median/ln2) {md:.3f}")
        print("   camera 0: empirical E[r r^T]", np.round(emp[0], 3).tolist(), " I-H(w_eff)", np.round(Ro[0], 3).tolist(),
              " sandwich", np.round(Rn[0], 3).tolist())


if __name__ == "__main__":
    main()
