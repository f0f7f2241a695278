"""What an image model's ONNX file expects, checked when it is loaded (never onnxruntime's error later).

:func:`load_session` opens a file (a missing, corrupt or non-ONNX file raises
:class:`~freecap_core.errors.ModelError` naming it); :func:`image_input` reads the one image input's
contract -- layout ``"NCHW"`` (N, 3, H, W) or ``"NHWC"`` (N, H, W, 3), element type (``float32``,
``float16``, ``int32``, ``uint8``), and which of batch / height / width are static -- and refuses
what no decoder here can feed. :func:`to_model_input` turns a float32 NCHW batch into that layout
and type.

Shipped models (``freecap_core/models/``, see ``models/NOTICE``) are named by :func:`shipped_model`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import ModelError

MODELS_DIR = Path(__file__).resolve().parent / "models"

#: ONNX element type names -> numpy dtypes of the inputs a decoder here can feed.
INPUT_DTYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(int32)": np.int32,
                "tensor(uint8)": np.uint8}


def shipped_model(name: str) -> str:
    """Path of a model shipped with FreeCap (``"movenet-multipose"``, ``"movenet-lightning"``, ...)."""
    p = MODELS_DIR / (name if name.endswith(".onnx") else f"{name}.onnx")
    if not p.is_file():
        have = sorted(q.stem for q in MODELS_DIR.glob("*.onnx"))
        raise ModelError(f"shipped model {name!r} not found in freecap_core/models (have {have}); reinstall FreeCap")
    return str(p)


@dataclass(frozen=True)
class ImageInput:
    """The image input of a model: name, layout "NCHW" | "NHWC", numpy dtype, and the static
    batch / height / width (None where dynamic)."""

    name: str
    layout: str
    dtype: type
    batch: int | None
    height: int | None
    width: int | None

    @property
    def is_integer(self) -> bool:
        return np.issubdtype(self.dtype, np.integer)


def load_session(what: str, path, *, intra_op_threads: int = 1, inter_op_threads: int = 1,
                 providers=("CPUExecutionProvider",)):
    """An onnxruntime session of ``path``; :class:`ModelError` naming ``what`` and the file otherwise."""
    import onnxruntime as ort

    p = os.fspath(path)
    if not os.path.isfile(p):
        raise ModelError(
            f"{what}: model file {p!r} not found; set its path in the configuration "
            "(or fetch the published models with `freecap models download`)"
        )
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = intra_op_threads
    opts.inter_op_num_threads = inter_op_threads
    opts.log_severity_level = 3
    available = set(ort.get_available_providers())
    chosen = [pr for pr in providers if pr in available] or ["CPUExecutionProvider"]
    try:
        return ort.InferenceSession(p, sess_options=opts, providers=chosen)
    except Exception as exc:  # onnxruntime raises its own (InvalidProtobuf, Fail, ...) types
        raise ModelError(
            f"{what}: cannot load {p!r} as an ONNX model ({type(exc).__name__}: {str(exc).strip()[:300]}); "
            "the file is corrupt or not ONNX — download it again and check its checksum"
        ) from None


def image_input(what: str, path, session, *, layouts=("NCHW", "NHWC"), dtypes=None) -> ImageInput:
    """The contract of the session's single image input, or :class:`ModelError` saying what was expected.

    ``layouts`` / ``dtypes``: what the caller can feed. A 4-D input whose axis 1 is 3 is NCHW, whose
    last axis is 3 is NHWC (both 3, or neither static: NCHW if allowed)."""
    dtypes = tuple(INPUT_DTYPES.values()) if dtypes is None else tuple(dtypes)
    ins = session.get_inputs()
    if len(ins) != 1:
        raise ModelError(f"{what}: {os.fspath(path)!r} has {len(ins)} inputs {[i.name for i in ins]}; "
                         "expected one image tensor")
    inp = ins[0]
    shape = list(inp.shape)
    want = " or ".join({"NCHW": "(N, 3, H, W)", "NHWC": "(N, H, W, 3)"}[lay] for lay in layouts)
    dt = INPUT_DTYPES.get(inp.type)
    if dt is None or dt not in dtypes:
        names = [k for k, v in INPUT_DTYPES.items() if v in dtypes]
        raise ModelError(f"{what}: {os.fspath(path)!r} input {inp.name!r} is {inp.type}; expected one of {names}")
    if len(shape) != 4:
        raise ModelError(f"{what}: {os.fspath(path)!r} input {inp.name!r} has shape {shape}; expected {want}")
    static = [v if isinstance(v, int) and v > 0 else None for v in shape]
    layout = None
    if static[1] == 3 and "NCHW" in layouts:
        layout = "NCHW"
    elif static[3] == 3 and "NHWC" in layouts:
        layout = "NHWC"
    elif static[1] is None and static[3] is None:
        layout = layouts[0]
    if layout is None:
        raise ModelError(f"{what}: {os.fspath(path)!r} input {inp.name!r} has shape {shape}; expected {want}")
    h, w = (static[2], static[3]) if layout == "NCHW" else (static[1], static[2])
    return ImageInput(inp.name, layout, dt, static[0], h, w)


def to_model_input(x_nchw: np.ndarray, spec: ImageInput) -> np.ndarray:
    """A float32 (N, 3, H, W) batch -> the model's layout and element type (integers rounded, clipped)."""
    x = x_nchw if spec.layout == "NCHW" else np.ascontiguousarray(x_nchw.transpose(0, 2, 3, 1))
    if spec.is_integer:
        info = np.iinfo(spec.dtype)
        return np.clip(np.rint(x), info.min, info.max).astype(spec.dtype)
    return x.astype(spec.dtype, copy=False)


__all__ = ["ImageInput", "INPUT_DTYPES", "MODELS_DIR", "image_input", "load_session", "shipped_model", "to_model_input"]
