"""The fusion objective's camera terms, computed on the observed (person, joint, camera) entries only."""

from __future__ import annotations

import numpy as np

from freecap_core.fusion_solve import CamStack, data_terms

K_CAUCHY = 3.0


def make_stack(rng, P: int, C: int, seen: float = 0.4) -> tuple[np.ndarray, CamStack]:
    """Joints x (P, 24, 3) m about 8 m in front of C cameras on a circle, each (person, joint) seen by a camera
    with probability ``seen``, its pixels noisy by 3 px."""
    x = rng.normal(0.0, 0.5, (P, 24, 3)) + np.array([0.0, 0.0, 1.0])
    ang = np.linspace(0, 2 * np.pi, C, endpoint=False)
    centres = np.c_[8 * np.cos(ang), 8 * np.sin(ang), np.full(C, 1.0)]
    fwd = -centres * np.array([1.0, 1.0, 0.0]) / 8.0  # optical axis (camera z) towards the centre
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    R = np.stack([right, np.cross(fwd, right), fwd], 1)  # rows: the camera axes in world coordinates
    t = -np.einsum("cij,cj->ci", R, centres)
    f2 = np.tile([1200.0, 1180.0], (C, 1))
    c2 = np.tile([640.0, 360.0], (C, 1))
    pc = np.einsum("cij,pkj->cpki", R, x) + t[:, None, None]
    uv = f2[:, None, None] * pc[..., :2] / pc[..., 2:] + c2[:, None, None] + rng.normal(0, 3.0, (C, P, 24, 2))
    has = rng.random((C, P, 24)) < seen
    w = np.where(has, rng.uniform(0.3, 1.0, (C, P, 24)), 0.0)
    sig0 = rng.uniform(20.0, 30.0, (C, 24))
    return x, CamStack(R=R, t=t, f2=f2, c2=c2, uv0=np.where(has[..., None], uv, 0.0), w=w, has=has, sig0=sig0,
                       floor=np.full((C, 24), 1.0))


def dense_reference(x, L, wL, st: CamStack):
    """H (P, 24, 3, 3), g (P, 24, 3), cost (P,) written out camera by camera over every (person, joint)."""
    H = wL[..., None, None] * np.eye(3)
    g = wL[..., None] * (x - L)
    cost = 0.5 * np.sum(wL * np.sum((x - L) ** 2, -1), -1)
    for c in range(len(st.R)):
        pc = x @ st.R[c].T + st.t[c]
        z = pc[..., 2]
        ok = st.has[c] & (z > 0.1)
        zs = np.where(ok, z, 1.0)
        ab = pc[..., :2] / zs[..., None]
        sig = np.maximum(st.sig0[c] / np.maximum(zs, 0.1), st.floor[c])
        r = (st.f2[c] * ab + st.c2[c] - st.uv0[c]) * (ok / sig)[..., None]
        B = (st.f2[c] / (zs * sig)[..., None])[..., None] * (st.R[c][:2] - ab[..., None] * st.R[c][2])
        r2 = np.sum(r * r, -1)
        w = np.where(ok, st.w[c] / (1.0 + r2 / K_CAUCHY**2), 0.0)
        cost = cost + 0.5 * np.sum(np.where(ok, st.w[c] * K_CAUCHY**2 * np.log1p(r2 / K_CAUCHY**2), 0.0), -1)
        H = H + np.einsum("pjki,pjkl->pjil", B * w[..., None, None], B)
        g = g + np.einsum("pjki,pjk->pji", B, r * w[..., None])
    return H, g, cost


def test_camera_terms_equal_the_sum_over_every_camera():
    # only the order of the sums differs: equal to rounding (relative 1e-12 of the largest entry)
    for seed in range(3):
        rng = np.random.default_rng(seed)
        x, st = make_stack(rng, P=5, C=4)
        L = x + rng.normal(0, 0.04, x.shape)
        wL = rng.uniform(0.0, 500.0, (5, 24))
        H, g, cost = data_terms(x, L, wL, st, K_CAUCHY, with_cost=True)
        H_ref, g_ref, cost_ref = dense_reference(x, L, wL, st)
        assert np.allclose(H, H_ref, rtol=1e-12, atol=1e-12 * np.abs(H_ref).max())
        assert np.allclose(g, g_ref, rtol=1e-12, atol=1e-12 * np.abs(g_ref).max())
        assert np.allclose(cost, cost_ref, rtol=1e-12)
        assert len(st.observations.p) == int(st.has.sum()) > 0
        assert np.all(np.einsum("cij,pkj->cpki", st.R, x)[..., 2] + st.t[:, None, None, 2] > 6.0)  # all in front


def test_a_stack_with_nothing_observed_is_the_lidar_only_system():
    rng = np.random.default_rng(4)
    x, st = make_stack(rng, P=3, C=2, seen=0.0)
    L, wL = x + 0.01, np.full((3, 24), 400.0)
    for got, want in zip(data_terms(x, L, wL, st, K_CAUCHY, with_cost=True),
                         data_terms(x, L, wL, None, K_CAUCHY, with_cost=True)):
        assert np.array_equal(got, want)


def test_a_persons_terms_do_not_depend_on_who_else_is_in_the_stack():
    # the solve cuts the stack to the people still iterating, and shards fuse subsets: same bits per person
    rng = np.random.default_rng(5)
    x, st = make_stack(rng, P=6, C=3)
    L, wL = x + rng.normal(0, 0.03, x.shape), rng.uniform(0.0, 500.0, (6, 24))
    full = data_terms(x, L, wL, st, K_CAUCHY, with_cost=True)
    idx = np.array([4, 1, 5])
    part = data_terms(x[idx], L[idx], wL[idx], st.rows(idx), K_CAUCHY, with_cost=True)
    assert len(st.rows(idx).observations.p) == int(st.has[:, idx].sum())
    for a, b in zip(full, part):
        assert np.array_equal(a[idx], b)
