"""SMPL-layout model: loading (.npz, restricted .pkl), skinning and shape fitting on a tiny random model.

SMPL itself is never used in tests (it is licensed); a random model with the same layout
(V vertices, 24 joints, 207 pose features) exercises the same code paths.
"""

import pickle

import numpy as np
import pytest
import scipy.sparse

from freecap_core.errors import ModelError
from freecap_core.geometry import rotvec_to_matrix
from freecap_core.kinematics import forward_kinematics
from freecap_core.skeleton import NUM_JOINTS, SMPL_PARENTS, bone_lengths, template_joints
from freecap_core.smpl_model import NUM_POSE_FEATURES, SmplModel, fit_betas, load_smpl_model


def tiny_model_arrays(seed=0, V=60, B=10, one_hot=False):
    """A random model in SMPL's layout: vertices scattered around the FreeCap template joints."""
    rng = np.random.default_rng(seed)
    tj = template_joints(1.7)
    owner = np.concatenate([np.arange(NUM_JOINTS), rng.integers(0, NUM_JOINTS, V - NUM_JOINTS)])
    v_template = tj[owner] + rng.normal(0, 0.02, (V, 3))
    shapedirs = rng.normal(0, 0.01, (V, 3, B))
    posedirs = rng.normal(0, 0.002, (V, 3, NUM_POSE_FEATURES))
    # each joint regressed from its own vertices
    Jr = np.zeros((NUM_JOINTS, V))
    Jr[owner, np.arange(V)] = 1.0
    Jr /= Jr.sum(1, keepdims=True)
    if one_hot:
        W = np.zeros((V, NUM_JOINTS))
        W[np.arange(V), owner] = 1.0
    else:
        W = rng.random((V, NUM_JOINTS)) ** 8
        W[np.arange(V), owner] += 2.0
        W /= W.sum(1, keepdims=True)
    kintree = np.stack([np.where(SMPL_PARENTS < 0, 4294967295, SMPL_PARENTS), np.arange(NUM_JOINTS)])
    return dict(v_template=v_template, shapedirs=shapedirs, posedirs=posedirs, J_regressor=Jr, weights=W,
                kintree_table=kintree.astype(np.int64), f=rng.integers(0, V, (20, 3)))


def model_from(arrays):
    return SmplModel(arrays["v_template"], arrays["shapedirs"], arrays["posedirs"], arrays["J_regressor"],
                     arrays["weights"], arrays["kintree_table"][0], arrays["f"])


def random_theta(rng, n=None, scale=0.4):
    shape = (NUM_JOINTS, 3) if n is None else (n, NUM_JOINTS, 3)
    return rng.normal(0, scale, shape)


def test_zero_pose_is_shaped_template_at_trans():
    rng = np.random.default_rng(1)
    m = model_from(tiny_model_arrays(1))
    beta = rng.normal(0, 1, 10)
    T = np.array([3.0, -1.0, 0.2])
    v, j = m.forward(np.zeros((24, 3)), T, beta)
    vs = m.shaped_vertices(beta)
    J0 = m.rest_joints(beta)[0]
    # exact algebra: identity rotations, zero pose features -> a pure shift (float round-off only)
    np.testing.assert_allclose(v, vs - J0 + T, atol=1e-12)
    np.testing.assert_allclose(j[0], T, atol=1e-12)


def test_one_hot_skinning_moves_vertices_rigidly_with_their_joint():
    rng = np.random.default_rng(2)
    a = tiny_model_arrays(2, one_hot=True)
    a["posedirs"] = np.zeros_like(a["posedirs"])
    m = model_from(a)
    beta = rng.normal(0, 1, 10)
    theta = random_theta(rng)
    T = rng.normal(0, 1, 3)
    v, j = m.forward(theta, T, beta)
    # the joints are forward kinematics of the shaped skeleton
    jf, G = forward_kinematics(theta, T, m.offsets(beta), return_rotations=True)
    np.testing.assert_allclose(j, jf, atol=1e-10)
    owner = np.argmax(a["weights"], axis=1)
    rest = m.shaped_vertices(beta)
    Jr = m.rest_joints(beta)
    expect = np.einsum("vab,vb->va", G[owner], rest - Jr[owner]) + jf[owner]
    np.testing.assert_allclose(v, expect, atol=1e-10)


def test_root_rotation_rotates_the_whole_mesh_about_the_pelvis():
    rng = np.random.default_rng(3)
    m = model_from(tiny_model_arrays(3))
    beta = rng.normal(0, 1, 10)
    theta = random_theta(rng)
    T = np.array([5.0, 2.0, -0.8])
    v0, _ = m.forward(theta * np.r_[0, np.ones(23)][:, None], T, beta)
    theta_r = theta.copy()
    theta_r[0] = rng.normal(0, 1.0, 3)
    th0 = theta.copy()
    th0[0] = 0.0
    v1, _ = m.forward(theta_r, T, beta)
    R = rotvec_to_matrix(theta_r[0])
    # root rotation does not enter the pose features: the mesh turns rigidly about the pelvis
    np.testing.assert_allclose(v1, (v0 - T) @ R.T + T, atol=1e-10)


def test_batched_forward_matches_single():
    rng = np.random.default_rng(4)
    m = model_from(tiny_model_arrays(4))
    th = random_theta(rng, 3)
    T = rng.normal(0, 1, (3, 3))
    B = rng.normal(0, 1, (3, 10))
    vb, jb = m.forward(th, T, B)
    for i in range(3):
        v, j = m.forward(th[i], T[i], B[i])
        np.testing.assert_allclose(vb[i], v, atol=1e-12)
        np.testing.assert_allclose(jb[i], j, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit_betas_recovers_shape_from_bone_lengths(seed):
    rng = np.random.default_rng(seed)
    m = model_from(tiny_model_arrays(seed))
    beta = rng.normal(0, 1.0, (2, 10))
    ell = bone_lengths(m.rest_joints(beta))
    fit = fit_betas(m, ell, reg=1e-10)
    # 23 lengths determine 10 betas of a random model: exact data -> bone lengths to < 0.1 mm
    np.testing.assert_allclose(bone_lengths(m.rest_joints(fit)), ell, atol=1e-4)
    np.testing.assert_allclose(fit, beta, atol=0.05)


def test_npz_and_pkl_loading(tmp_path):
    a = tiny_model_arrays(5)
    np.savez(tmp_path / "m.npz", **a)
    m1 = load_smpl_model(tmp_path / "m.npz")
    b = dict(a)
    b["J_regressor"] = scipy.sparse.csc_matrix(a["J_regressor"])
    with open(tmp_path / "m.pkl", "wb") as fh:
        pickle.dump(b, fh, protocol=2)
    m2 = load_smpl_model(tmp_path / "m.pkl")
    for m in (m1, m2):
        np.testing.assert_array_equal(m.v_template, a["v_template"])
        np.testing.assert_allclose(m.J_regressor, a["J_regressor"])
        np.testing.assert_array_equal(m.parents, SMPL_PARENTS)


class _Evil:
    def __reduce__(self):
        import os

        return (os.system, ("echo pwned > /dev/null",))


def test_pkl_refuses_arbitrary_code(tmp_path):
    a = tiny_model_arrays(6)
    a["evil"] = _Evil()
    with open(tmp_path / "evil.pkl", "wb") as fh:
        pickle.dump(a, fh)
    with pytest.raises(ModelError, match="will not load"):
        load_smpl_model(tmp_path / "evil.pkl")


def test_bad_files(tmp_path):
    with pytest.raises(ModelError, match="not found"):
        load_smpl_model(tmp_path / "nope.npz")
    a = tiny_model_arrays(7)
    del a["weights"]
    np.savez(tmp_path / "m.npz", **a)
    with pytest.raises(ModelError, match="missing weights"):
        load_smpl_model(tmp_path / "m.npz")
    a = tiny_model_arrays(7)
    a["kintree_table"] = a["kintree_table"].copy()
    a["kintree_table"][0, 5] = 3
    np.savez(tmp_path / "m2.npz", **a)
    with pytest.raises(ModelError, match="tree"):
        load_smpl_model(tmp_path / "m2.npz")
