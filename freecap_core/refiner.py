"""A pluggable learned refiner for fused joints, run through onnxruntime.

The paper's SPO is a learned transformer; FreeCap ships an optimisation in its place
(:mod:`freecap_core.fusion`). A user who has trained a model can plug it in with
``FusionConfig(refiner_path="model.onnx")``; it runs after the optimisation on a sliding
window of each person's fused joints.

ONNX contract (checked on load, :class:`~freecap_core.errors.ModelError` when violated):

- input ``joints``: float32 (N, T, 24, 3) -- N people, the last T fused frames of each (oldest
  first), SMPL-24 joints in metres, **pelvis-relative to the last frame's pelvis** (translation
  removed; orientation is the world's: z up).
- input ``confidence``: float32 (N, T, 24) in [0, 1] (optional: a model may omit it).
- output 0 (any name): float32 (N, 24, 3) refined joints of the last frame, same
  pelvis-relative frame; FreeCap adds the pelvis back.
- T is the model's fixed window (a static second dimension of ``joints``); N may be dynamic.
  A model whose window is dynamic gets ``default_window`` frames.
"""

from __future__ import annotations

import os

import numpy as np

from .errors import ModelError, ShapeError
from .model_contract import load_session
from .skeleton import NUM_JOINTS


class OnnxRefiner:
    """Load an ONNX refiner (see the module docstring) and run it on (N, T, 24, 3) joint windows."""

    def __init__(self, path: str | os.PathLike, *, default_window: int = 8, threads: int = 1):
        p = os.fspath(path)
        self._sess = load_session("refiner model", p, intra_op_threads=int(threads))
        inputs = {i.name: i for i in self._sess.get_inputs()}
        if "joints" not in inputs:
            raise ModelError(f"refiner model {p!r}: needs an input named 'joints' (N, T, 24, 3); has {sorted(inputs)}")
        extra = set(inputs) - {"joints", "confidence"}
        if extra:
            raise ModelError(f"refiner model {p!r}: unknown inputs {sorted(extra)} (allowed: joints, confidence)")
        shape = inputs["joints"].shape
        if len(shape) != 4 or any(isinstance(d, int) and d != want for d, want in zip(shape[2:], (NUM_JOINTS, 3))):
            raise ModelError(f"refiner model {p!r}: input 'joints' must be (N, T, 24, 3), declared {shape}")
        self.window = int(shape[1]) if isinstance(shape[1], int) and shape[1] > 0 else int(default_window)
        self._use_conf = "confidence" in inputs
        self.path = p

    def refine(self, joints_m: np.ndarray, confidence: np.ndarray | None = None) -> np.ndarray:
        """Refined last-frame joints (N, 24, 3) metres, world frame, from windows (N, T, 24, 3) metres.

        confidence: (N, T, 24) in [0, 1] (ones when None).
        """
        J = np.asarray(joints_m, dtype=float)
        if J.ndim != 4 or J.shape[1:] != (self.window, NUM_JOINTS, 3):
            raise ShapeError(f"joints_m: expected (N, {self.window}, 24, 3), got {J.shape}")
        if not np.all(np.isfinite(J)):
            raise ShapeError("joints_m: contains NaN or inf")
        C = np.ones(J.shape[:3]) if confidence is None else np.asarray(confidence, dtype=float)
        if C.shape != J.shape[:3]:
            raise ShapeError(f"confidence: expected {J.shape[:3]}, got {C.shape}")
        root = J[:, -1, 0, :].copy()  # (N, 3)
        feed = {"joints": (J - root[:, None, None, :]).astype(np.float32)}
        if self._use_conf:
            feed["confidence"] = C.astype(np.float32)
        try:
            out = self._sess.run(None, feed)[0]
        except Exception as exc:  # noqa: BLE001
            raise ModelError(f"refiner model {self.path!r} failed on input {J.shape}: {exc}") from None
        out = np.asarray(out, dtype=float)
        if out.shape != (len(J), NUM_JOINTS, 3) or not np.all(np.isfinite(out)):
            raise ModelError(f"refiner model {self.path!r}: output must be finite (N, 24, 3), got {out.shape}")
        return out + root[:, None, :]


__all__ = ["OnnxRefiner"]
