"""A user-supplied SMPL body model: loading, linear blend skinning and shape fitting, in numpy.

FreeCap never ships or downloads SMPL (its licence forbids redistribution). When a user points
FreeCap at the model file they have licensed (``SolverConfig.smpl_model_path``), this module
loads it and the solver fits shape coefficients β to each person's bone lengths and produces
the mesh vertices by linear blend skinning (LBS).

File layout (SMPL's standard one, ``.npz`` or ``.pkl``): ``v_template`` (V, 3) metres,
``shapedirs`` (V, 3, B), ``posedirs`` (V, 3, 207), ``J_regressor`` (24, V) (dense or
scipy.sparse), ``weights`` (V, 24), ``kintree_table`` (2, 24) (row 0: parents, the root's
parent any value), optional ``f`` (faces, (F, 3)). SMPL's rest pose is FreeCap's template
convention (T-pose, +y up, facing +z), so the same θ drives both.

Safety: ``.pkl`` files are read with a restricted unpickler that resolves only numpy array
and dtype reconstruction, ``scipy.sparse`` matrices, and chumpy ``Ch`` objects (SMPL's
original pickles hold chumpy arrays; they are replaced by a data-only stand-in from which
the array is read; chumpy itself is never imported). Any other global (``os.system``,
``builtins.eval``, ...) raises :class:`~freecap_core.errors.ModelError` before anything runs.

World placement: vertices and joints are returned with the pelvis joint at ``trans``
(FreeCap's T, :mod:`freecap_core.kinematics`), i.e. ``v_world = LBS(β, θ) - J_0(β) + T``.
"""

from __future__ import annotations

import io
import os
import pickle
from dataclasses import dataclass

import numpy as np

from .errors import ModelError, ShapeError
from .geometry import rotvec_to_matrix_scipy
from .kinematics import forward_kinematics
from .skeleton import NUM_JOINTS, SMPL_PARENTS

NUM_POSE_FEATURES = 9 * (NUM_JOINTS - 1)


@dataclass(frozen=True)
class SmplModel:
    """SMPL arrays (see the module docstring for shapes); ``parents`` (24,) with -1 at the root."""

    v_template: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray
    J_regressor: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    faces: np.ndarray | None = None

    def __post_init__(self):
        v = _f("v_template", self.v_template, 2)
        V = len(v)
        if v.shape[1] != 3 or V < 1:
            raise ModelError(f"v_template: expected (V, 3), got {v.shape}")
        sd = _f("shapedirs", self.shapedirs, 3)
        if sd.shape[:2] != (V, 3):
            raise ModelError(f"shapedirs: expected ({V}, 3, B), got {sd.shape}")
        pd = _f("posedirs", self.posedirs, None)
        if pd.ndim == 2 and pd.shape == (V * 3, NUM_POSE_FEATURES):
            pd = pd.reshape(V, 3, NUM_POSE_FEATURES)
        if pd.shape != (V, 3, NUM_POSE_FEATURES):
            raise ModelError(f"posedirs: expected ({V}, 3, {NUM_POSE_FEATURES}), got {pd.shape}")
        jr = _f("J_regressor", self.J_regressor, 2)
        if jr.shape != (NUM_JOINTS, V):
            raise ModelError(f"J_regressor: expected ({NUM_JOINTS}, {V}), got {jr.shape} "
                             "(SMPL-H/SMPL-X models have more joints and are not supported)")
        w = _f("weights", self.weights, 2)
        if w.shape != (V, NUM_JOINTS):
            raise ModelError(f"weights: expected ({V}, {NUM_JOINTS}), got {w.shape}")
        par = np.asarray(self.parents, dtype=np.int64).copy()
        par[0] = -1
        if par.shape != (NUM_JOINTS,) or not np.array_equal(par, SMPL_PARENTS):
            raise ModelError(f"kintree_table: parents {par.tolist()} are not SMPL's 24-joint tree")
        for name, arr in (("v_template", v), ("shapedirs", sd), ("posedirs", pd), ("J_regressor", jr), ("weights", w), ("parents", par)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        if self.faces is not None:
            object.__setattr__(self, "faces", np.asarray(self.faces, dtype=np.int64))

    @property
    def num_vertices(self) -> int:
        return len(self.v_template)

    @property
    def num_betas(self) -> int:
        return int(self.shapedirs.shape[2])

    def _betas(self, betas) -> np.ndarray:
        b = np.asarray(betas, dtype=float)
        if b.shape[-1] > self.num_betas:
            raise ShapeError(f"betas: {b.shape[-1]} coefficients, the model has {self.num_betas}")
        if not np.all(np.isfinite(b)):
            raise ShapeError("betas: contains NaN or inf")
        return b

    def shaped_vertices(self, betas) -> np.ndarray:
        """Rest-pose vertices (..., V, 3) metres for shape coefficients ``betas`` (..., B')."""
        b = self._betas(betas)
        return self.v_template + np.einsum("vcb,...b->...vc", self.shapedirs[..., : b.shape[-1]], b)

    def rest_joints(self, betas) -> np.ndarray:
        """Rest-pose joints (..., 24, 3) metres (SMPL frame, y up) regressed from the shaped mesh."""
        b = self._betas(betas)
        jdirs = np.einsum("jv,vcb->jcb", self.J_regressor, self.shapedirs[..., : b.shape[-1]])
        return self.J_regressor @ self.v_template + np.einsum("jcb,...b->...jc", jdirs, b)

    def offsets(self, betas) -> np.ndarray:
        """Parent -> child rest offsets (..., 24, 3) metres (row 0 zero), for forward kinematics."""
        J = self.rest_joints(betas)
        off = J - J[..., np.maximum(SMPL_PARENTS, 0), :]
        off[..., 0, :] = 0.0
        return off

    def forward(self, theta, trans, betas) -> tuple[np.ndarray, np.ndarray]:
        """Linear blend skinning: vertices (..., V, 3) and joints (..., 24, 3) metres, world frame.

        theta (..., 24, 3) axis-angle radians (θ[0] global orientation); trans (..., 3) pelvis
        position in the world, metres; betas (..., B') shape coefficients.
        """
        theta = np.asarray(theta, dtype=float)
        if theta.shape[-2:] != (NUM_JOINTS, 3):
            raise ShapeError(f"theta: expected (..., 24, 3), got {theta.shape}")
        b = self._betas(betas)
        batch = np.broadcast_shapes(theta.shape[:-2], np.shape(trans)[:-1], b.shape[:-1])
        theta = np.array(np.broadcast_to(theta, batch + (NUM_JOINTS, 3)))
        b = np.array(np.broadcast_to(b, batch + b.shape[-1:]))
        v_shaped = self.shaped_vertices(b)
        J = np.einsum("jv,...vc->...jc", self.J_regressor, v_shaped)
        R = rotvec_to_matrix_scipy(theta)
        feat = (R[..., 1:, :, :] - np.eye(3)).reshape(batch + (NUM_POSE_FEATURES,))
        v_posed = v_shaped + np.einsum("vcp,...p->...vc", self.posedirs, feat)
        off = J - J[..., np.maximum(SMPL_PARENTS, 0), :]
        off[..., 0, :] = 0.0
        pos, G = forward_kinematics(theta, J[..., 0, :], off, return_rotations=True)
        bvec = pos - np.einsum("...jab,...jb->...ja", G, J)  # x -> G_j x + b_j per joint
        A = np.einsum("vj,...jab->...vab", self.weights, G)
        bv = np.einsum("vj,...ja->...va", self.weights, bvec)
        verts = np.einsum("...vab,...vb->...va", A, v_posed) + bv
        shift = np.asarray(trans, dtype=float)[..., None, :] - pos[..., :1, :]
        return verts + shift, pos + shift


def _f(name, value, ndim):
    try:
        if hasattr(value, "toarray"):  # scipy.sparse
            value = value.toarray()
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{name}: cannot read as a float array ({exc})") from None
    if ndim is not None and arr.ndim != ndim:
        raise ModelError(f"{name}: expected {ndim} dimensions, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ModelError(f"{name}: contains NaN or inf")
    return arr


# ---------------------------------------------------------------------------- loading
class _ChStub:
    """Data-only stand-in for chumpy's ``Ch`` objects in SMPL's original pickles."""

    def __init__(self, *args, **kwargs):
        self.state = None

    def __setstate__(self, state):
        self.state = state

    def array(self):
        st = self.state
        if isinstance(st, dict):
            for key in ("x", "_x", "a"):
                if key in st:
                    val = st[key]
                    return val.array() if isinstance(val, _ChStub) else np.asarray(val)
        raise ModelError("a chumpy object in the pickle holds no plain array; convert the model to .npz "
                         "(load it where chumpy is installed and np.savez its arrays)")


_ALLOWED = {
    ("numpy", "ndarray"), ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"), ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"), ("numpy._core.numeric", "_frombuffer"),
    ("_codecs", "encode"), ("copy_reg", "_reconstructor"), ("copyreg", "_reconstructor"),
    ("__builtin__", "object"), ("builtins", "object"),
}
_SPARSE = {"csc_matrix", "csr_matrix", "coo_matrix"}


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if (module, name) in _ALLOWED:
            if module in ("copy_reg", "__builtin__"):
                module = {"copy_reg": "copyreg", "__builtin__": "builtins"}[module]
            return super().find_class(module, name)
        if module.startswith("scipy.sparse") and name in _SPARSE:
            import scipy.sparse

            return getattr(scipy.sparse, name)
        if module.startswith("chumpy") and name in ("Ch", "Select", "Reorder", "Permute", "transpose"):
            return _ChStub
        raise ModelError(f"SMPL pickle refers to {module}.{name}, which FreeCap will not load "
                         "(only numpy arrays, scipy.sparse matrices and chumpy arrays are allowed)")


def _plain(value):
    if isinstance(value, _ChStub):
        return value.array()
    return value


def load_smpl_model(path: str | os.PathLike) -> SmplModel:
    """Load a user's licensed SMPL model file (.npz or .pkl, standard layout) -> :class:`SmplModel`.

    Raises :class:`~freecap_core.errors.ModelError` when the file is missing, unreadable,
    unsafe or lacks a field.
    """
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise ModelError(f"SMPL model {p!r} not found; FreeCap does not ship SMPL: download it from "
                         "https://smpl.is.tue.mpg.de under its licence and pass the file's path")
    if p.endswith(".npz"):
        try:
            with np.load(p, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (ValueError, OSError) as exc:
            raise ModelError(f"SMPL model {p!r}: cannot read as .npz ({exc})") from None
    elif p.endswith(".pkl"):
        with open(p, "rb") as fh:
            raw = fh.read()
        try:
            data = _RestrictedUnpickler(io.BytesIO(raw), encoding="latin1").load()
        except ModelError:
            raise
        except Exception as exc:  # noqa: BLE001 - any unpickling failure is a bad model file
            raise ModelError(f"SMPL model {p!r}: cannot unpickle ({type(exc).__name__}: {exc})") from None
        if not isinstance(data, dict):
            raise ModelError(f"SMPL model {p!r}: expected a dict of arrays, got {type(data).__name__}")
    else:
        raise ModelError(f"SMPL model {p!r}: expected a .npz or .pkl file")
    missing = [k for k in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "kintree_table") if k not in data]
    if missing:
        raise ModelError(f"SMPL model {p!r}: missing {', '.join(missing)}")
    kt = np.asarray(_plain(data["kintree_table"]))
    if kt.ndim != 2 or kt.shape[0] != 2:
        raise ModelError(f"kintree_table: expected (2, 24), got {kt.shape}")
    parents = kt[0].astype(np.int64)
    faces = data.get("f")
    return SmplModel(
        v_template=_plain(data["v_template"]), shapedirs=_plain(data["shapedirs"]), posedirs=_plain(data["posedirs"]),
        J_regressor=_plain(data["J_regressor"]), weights=_plain(data["weights"]), parents=parents,
        faces=None if faces is None else np.asarray(_plain(faces)),
    )


# ---------------------------------------------------------------------------- shape fitting
def fit_betas(model: SmplModel, bone_lengths_m, *, num_betas: int = 10, weights=None, reg: float = 1e-4,
              iterations: int = 15) -> np.ndarray:
    """Shape coefficients (..., num_betas) whose rest skeleton has the given bone lengths.

    bone_lengths_m (..., 23) metres (bone b ends at joint b+1); weights optional (..., 23)
    per-bone weights (0 ignores a bone); reg: Tikhonov weight on |β|² (in m² per unit β²,
    keeps unobservable directions at the mean shape). Gauss-Newton, vectorised over persons.
    """
    ell = np.asarray(bone_lengths_m, dtype=float)
    if ell.shape[-1] != NUM_JOINTS - 1 or not np.all(np.isfinite(ell)):
        raise ShapeError(f"bone_lengths_m: expected finite (..., 23), got shape {ell.shape}")
    nb = min(int(num_betas), model.num_betas)
    w = np.ones_like(ell) if weights is None else np.broadcast_to(np.asarray(weights, float), ell.shape)
    jdirs = np.einsum("jv,vcb->jcb", model.J_regressor, model.shapedirs[..., :nb])  # (24, 3, nb)
    J0 = model.J_regressor @ model.v_template
    d0 = J0[1:] - J0[SMPL_PARENTS[1:]]  # (23, 3)
    D = jdirs[1:] - jdirs[SMPL_PARENTS[1:]]  # (23, 3, nb)
    beta = np.zeros(ell.shape[:-1] + (nb,))
    sw = np.sqrt(w)
    for _ in range(iterations):
        d = d0 + np.einsum("bcn,...n->...bc", D, beta)
        n = np.linalg.norm(d, axis=-1)
        u = d / np.maximum(n, 1e-9)[..., None]
        r = sw * (n - ell)
        Jb = sw[..., None] * np.einsum("...bc,bcn->...bn", u, D)
        H = np.einsum("...bn,...bm->...nm", Jb, Jb) + reg * np.eye(nb)
        g = np.einsum("...bn,...b->...n", Jb, r) + reg * beta
        step = np.linalg.solve(H, g[..., None])[..., 0]
        beta = beta - step
        if np.max(np.abs(step)) < 1e-8:
            break
    return beta


__all__ = ["SmplModel", "load_smpl_model", "fit_betas", "NUM_POSE_FEATURES"]
