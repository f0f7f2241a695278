"""IK from fused joints to SMPL θ, T and shape; temporal behaviour; SMPL-layout model path."""

import numpy as np
import pytest

from freecap_core.errors import FrameError
from freecap_core.frames import FusedPersons
from freecap_core.geometry import rotvec_to_matrix
from freecap_core.kinematics import forward_kinematics, heading_orientation
from freecap_core.skeleton import bone_lengths, template_offsets
from freecap_core.smpl_solver import (
    FREE_JOINTS,
    JOINT_LIMITS_RAD,
    LEAF_JOINTS,
    SmplSolver,
    SolverConfig,
    shape_from_bone_lengths,
    solve_ik,
    swing_init,
)


def random_people(rng, P, scale=0.35):
    th = rng.normal(0, scale, (P, 24, 3))
    th[:, LEAF_JOINTS] = 0.0
    th[:, 0] = heading_orientation(rng.uniform(-np.pi, np.pi, P))
    h = rng.uniform(1.5, 1.95, P)
    s = rng.uniform(0.9, 1.1, (P, 23))
    O = template_offsets(h, s)
    T = np.c_[rng.uniform(3, 12, P), rng.uniform(-4, 4, P), np.full(P, -0.8)]
    return th, T, O, h, s


def within_limits(theta):
    """Scale each local rotation into 90% of the solver's joint limits (a plausible pose)."""
    ang = np.linalg.norm(theta, axis=-1)
    f = np.minimum(1.0, 0.9 * JOINT_LIMITS_RAD / np.maximum(ang, 1e-12))
    f[..., 0] = 1.0
    return theta * f[..., None]


def geodesic(a, b):
    Ra, Rb = rotvec_to_matrix(a), rotvec_to_matrix(b)
    c = (np.trace(np.swapaxes(Ra, -1, -2) @ Rb, axis1=-2, axis2=-1) - 1) / 2
    return np.arccos(np.clip(c, -1, 1))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ik_reproduces_exact_joints_and_recovers_twist_free_theta(seed):
    rng = np.random.default_rng(seed)
    th, T, O, _, _ = random_people(rng, 8)
    # a twist-free ground truth (twist is unobservable from joints): the swing solution of any pose
    X0 = forward_kinematics(th, T, O)
    th_gt = within_limits(swing_init(X0, O))
    X = forward_kinematics(th_gt, T, O)
    theta, trans, fk = solve_ik(X, O)
    # exact joints and matching bones: recovery to float precision (1e-6 m / rad margins)
    assert np.max(np.abs(fk - X)) < 1e-6
    np.testing.assert_allclose(trans, T, atol=1e-6)
    assert np.max(geodesic(theta[:, FREE_JOINTS], th_gt[:, FREE_JOINTS])) < 1e-5
    # and the global orientation of the arbitrary (twisted) pose is recovered: the pelvis has 3 children
    assert np.max(geodesic(theta[:, 0], th[:, 0])) < 1e-6


def test_ik_on_noisy_joints_within_10mm_median_when_bones_match():
    rng = np.random.default_rng(3)
    th, T, O, _, _ = random_people(rng, 10)
    X = forward_kinematics(th, T, O)
    # noise along the bones' own geometry: perturb θ slightly and T -> joints keep the bone lengths
    Xn = forward_kinematics(th + rng.normal(0, 0.03, th.shape), T + rng.normal(0, 0.01, T.shape), O)
    theta, trans, fk = solve_ik(Xn, O)
    err = np.linalg.norm(fk - Xn, axis=-1)
    # consistent bone lengths: FK(θ) must reach the targets (issue target 10 mm median; observed < 1 mm)
    assert np.median(err) < 0.010
    # and stays close to the truth the noisy joints came from (|joint noise| is ~2-4 cm at the leaves)
    assert np.median(np.linalg.norm(fk - X, axis=-1)) < 0.05


def test_shape_from_bone_lengths_recovers_height_and_scale():
    rng = np.random.default_rng(4)
    h = rng.uniform(1.5, 1.95, 5)
    s = np.ones((5, 23))
    ell = bone_lengths(forward_kinematics(np.zeros((5, 24, 3)), np.zeros((5, 3)), template_offsets(h, s)))
    hh, ss = shape_from_bone_lengths(ell)
    np.testing.assert_allclose(hh, h, atol=1e-9)
    np.testing.assert_allclose(ss, 1.0, atol=1e-9)


def make_fused(t, seq, ids, X, O):
    return FusedPersons(t, seq, np.asarray(ids), X, np.ones(X.shape[:2]), bone_lengths(
        forward_kinematics(np.zeros(X.shape[:1] + (24, 3)), np.zeros((len(X), 3)), O)))


def test_solver_sequence_is_smooth_without_flips_and_tracks_truth():
    rng = np.random.default_rng(5)
    P, F, dt = 3, 60, 0.05
    th0, T0, O, h, s = random_people(rng, P, 0.2)
    solver = SmplSolver(SolverConfig())
    prev = None
    errs, steps = [], []
    for f in range(F):
        yaw = np.pi - 0.3 + 0.6 * f / F  # turns through yaw = pi, where axis-angle could flip
        th = th0 * (1 + 0.3 * np.sin(f * 0.2))
        th[:, 0] = heading_orientation(np.full(P, yaw))
        X = forward_kinematics(th, T0, O) + rng.normal(0, 0.003, (P, 24, 3))
        res = solver.process(make_fused(f * dt, f, [4, 9, 11], X, O))
        assert res.shape_model == "template"
        theta = np.stack([p.theta for p in res.persons])
        errs.append(np.stack([p.fit_err_m for p in res.persons]))
        if prev is not None:
            steps.append(np.max(np.linalg.norm(theta - prev, axis=-1)))
        prev = theta
        # height and per-bone scale together reproduce every bone length (height alone is
        # ambiguous with the scales, so compare the skeleton they define)
        O_out = template_offsets(np.array([p.height_m for p in res.persons]), np.stack([p.bone_scale for p in res.persons]))
        np.testing.assert_allclose(np.linalg.norm(O_out[:, 1:], axis=-1), np.linalg.norm(O[:, 1:], axis=-1), atol=1e-9)
    # 3 mm joint noise: FK residual well under the 10 mm target
    assert np.median(errs) < 0.010
    # the root passes rotation angle pi at yaw = pi, where a naive axis-angle jumps by ~2 pi;
    # the true pose changes by < 0.4 rad per frame (swing of a twisting pose included)
    assert max(steps) < 1.0


def test_solver_handles_empty_and_bad_input():
    solver = SmplSolver()
    empty = FusedPersons(0.0, 0, np.zeros(0, np.int64), np.zeros((0, 24, 3)), np.zeros((0, 24)), np.zeros((0, 23)))
    assert solver.process(empty).persons == ()
    with pytest.raises(FrameError):
        solver.process("not a frame")


def _tiny(tmp_path, seed=0):
    import importlib.util
    import pathlib

    spec = importlib.util.spec_from_file_location("tsm", pathlib.Path(__file__).with_name("test_smpl_model.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    a = mod.tiny_model_arrays(seed)
    np.savez(tmp_path / "tiny.npz", **a)
    return tmp_path / "tiny.npz", mod.model_from(a)


def test_solver_with_smpl_layout_model(tmp_path):
    path, model = _tiny(tmp_path)
    rng = np.random.default_rng(6)
    beta = rng.normal(0, 1, (2, 10))
    O = model.offsets(beta)
    th, T, _, _, _ = random_people(rng, 2)
    th_gt = within_limits(swing_init(forward_kinematics(th, T, O), O))
    X = forward_kinematics(th_gt, T, O)
    fused = FusedPersons(0.0, 0, np.array([1, 2]), X, np.ones((2, 24)), bone_lengths(model.rest_joints(beta)))
    solver = SmplSolver(SolverConfig(smpl_model_path=str(path)))
    res = solver.process(fused)
    assert res.shape_model == "smpl"
    for k, p in enumerate(res.persons):
        # bone lengths come from the model itself: the fitted β reproduces them (weak β prior: 2 mm)
        ell_fit = bone_lengths(model.rest_joints(p.betas))
        np.testing.assert_allclose(ell_fit, bone_lengths(model.rest_joints(beta[k])), atol=0.002)
        assert p.fit_err_m < 0.005
        v = solver.vertices(p)
        v_gt, _ = model.forward(th_gt[k], T[k], beta[k])
        # same pose on a skeleton within 2 mm per bone: mesh within 2 cm everywhere, 1 cm median
        d = np.linalg.norm(v - v_gt, axis=-1)
        assert np.max(d) < 0.02 and np.median(d) < 0.01


def test_body_pose_prior_supplies_the_unobservable_twists():
    rng = np.random.default_rng(7)
    th, T, O, _, _ = random_people(rng, 4, 0.3)
    th = within_limits(th)
    X = forward_kinematics(th, T, O)
    ell = bone_lengths(X)
    fused = FusedPersons(0.0, 0, np.arange(4), X, np.ones((4, 24)), ell)
    # a LiDAR pose model's estimate: the truth perturbed by ~3 deg per axis
    noisy = th + rng.normal(0, np.deg2rad(3.0), th.shape)
    res = SmplSolver().process(fused, body_pose=noisy)
    theta = np.stack([p.theta for p in res.persons])
    fk = forward_kinematics(theta, np.stack([p.trans for p in res.persons]), O)
    # joints still fitted exactly (the prior only fixes what the joints leave free)
    assert np.median(np.linalg.norm(fk - X, axis=-1)) < 0.003
    # and the twisted truth is recovered to about the prior's noise (without it: tens of degrees)
    err = np.degrees(geodesic(theta[:, FREE_JOINTS], th[:, FREE_JOINTS]))
    assert np.median(err) < 6.0
    base = SmplSolver().process(fused)
    err0 = np.degrees(geodesic(np.stack([p.theta for p in base.persons])[:, FREE_JOINTS], th[:, FREE_JOINTS]))
    assert np.median(err) < 0.5 * np.median(err0)
    with pytest.raises(FrameError):
        SmplSolver().process(fused, body_pose=np.zeros((3, 24, 3)))


def test_body_pose_sigma_weighs_the_prior_per_joint():
    # noisy joints (3 cm per axis) and a prior that is the truth: the joints whose prior the
    # estimate says it knows (sigma 0.05 rad) stay near the truth, those it says it does not
    # (sigma 1.5 rad) follow the noisy joints
    rng = np.random.default_rng(3)
    th, T, O, _, _ = random_people(rng, 6, 0.3)
    th = within_limits(th)
    X = forward_kinematics(th, T, O) + rng.normal(0, 0.03, (6, 24, 3))
    sure = np.zeros(24, bool)
    sure[[1, 2, 4, 5, 16, 17, 18, 19]] = True  # hips, knees, shoulders, elbows
    sigma = np.where(sure, 0.05, 1.5)[None].repeat(6, 0)
    fused = FusedPersons(0.0, 0, np.arange(6), X, np.ones((6, 24)), bone_lengths(X), (), th, sigma)
    theta = np.stack([p.theta for p in SmplSolver().process(fused).persons])
    err = np.degrees(geodesic(theta, th))
    loose = ~sure & np.isin(np.arange(24), FREE_JOINTS)
    loose[0] = False
    assert np.median(err[:, sure]) < 4.0 < np.median(err[:, loose])
    with pytest.raises(FrameError, match="without a body_pose"):
        FusedPersons(0.0, 0, np.arange(6), X, np.ones((6, 24)), bone_lengths(X), (), None, sigma)
    with pytest.raises(FrameError, match="> 0"):
        FusedPersons(0.0, 0, np.arange(6), X, np.ones((6, 24)), bone_lengths(X), (), th, -sigma)
