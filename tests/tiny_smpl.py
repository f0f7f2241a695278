"""A tiny random model in SMPL's layout for tests (SMPL itself is licensed and never used in tests).

``write_tiny_model`` writes V vertices around the FreeCap template joints, 24 joints, 207 pose
features, SMPL's kintree_table and faces 'f' to an ``.npz`` that :func:`freecap_core.smpl_model.load_smpl_model`
reads. Importable as ``tiny_smpl`` from any test (``tests/conftest.py`` puts ``tests/`` on the path).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from freecap_core.skeleton import NUM_JOINTS, SMPL_PARENTS, template_joints
from freecap_core.smpl_model import NUM_POSE_FEATURES


def tiny_model_arrays(seed=0, per_joint=8, B=10):
    """A random model in SMPL's layout: ``per_joint`` vertices around each FreeCap template joint
    (SMPL frame, y up), skinned mostly to it; triangles between a bone's two ends' vertices."""
    rng = np.random.default_rng(seed)
    tj = template_joints(1.7)
    owner = np.repeat(np.arange(NUM_JOINTS), per_joint)
    V = len(owner)
    v_template = tj[owner] + rng.normal(0, 0.05, (V, 3))
    shapedirs = rng.normal(0, 0.01, (V, 3, B))
    posedirs = rng.normal(0, 0.002, (V, 3, NUM_POSE_FEATURES))
    Jr = np.zeros((NUM_JOINTS, V))
    Jr[owner, np.arange(V)] = 1.0
    Jr /= Jr.sum(1, keepdims=True)
    W = rng.random((V, NUM_JOINTS)) ** 8
    W[np.arange(V), owner] += 2.0
    W /= W.sum(1, keepdims=True)
    kintree = np.stack([np.where(SMPL_PARENTS < 0, 4294967295, SMPL_PARENTS), np.arange(NUM_JOINTS)])
    faces = []
    for j in range(1, NUM_JOINTS):  # a fan of triangles along each bone (both windings: some always face us)
        a, b = np.flatnonzero(owner == SMPL_PARENTS[j]), np.flatnonzero(owner == j)
        for k in range(per_joint - 1):
            faces += [[a[k], b[k], a[k + 1]], [b[k], b[k + 1], a[k + 1]], [a[k], a[k + 1], b[k]], [b[k], a[k + 1], b[k + 1]]]
    return dict(v_template=v_template, shapedirs=shapedirs, posedirs=posedirs, J_regressor=Jr, weights=W,
                kintree_table=kintree.astype(np.int64), f=np.array(faces, dtype=np.uint32))


def write_tiny_model(path: Path, seed=0) -> Path:
    np.savez(path, **tiny_model_arrays(seed))
    return path
