"""One exception hierarchy for FreeCap's algorithms.

Every error says what was wrong and, where it can, what to do about it
("camera cam3: 4 points, PnP needs 6"). Input checks never use ``assert``.
"""

from __future__ import annotations


class FreeCapError(Exception):
    """Base class of every error raised by :mod:`freecap_core`."""


class ShapeError(FreeCapError, ValueError):
    """An array has the wrong shape, dtype or contains non-finite values."""


class FrameError(FreeCapError, ValueError):
    """A sensor frame is malformed (bad fields, inconsistent sizes, absurd values)."""


class ModelError(FreeCapError):
    """A model file (ONNX, SMPL) is missing, corrupt or has the wrong layout."""


class SolverError(FreeCapError):
    """A numerical solver could not produce a result (degenerate input)."""


def check_array(
    name: str,
    value,
    *,
    shape: tuple[int | None, ...],
    dtype=float,
    finite: bool = True,
):
    """Return ``value`` as a contiguous numpy array of ``dtype`` checked against ``shape``.

    ``None`` in ``shape`` matches any size on that axis. Raises :class:`ShapeError`
    with the array's name and the expected layout on any mismatch.

    >>> check_array("joints", [[0.0, 1.0, 2.0]], shape=(None, 3)).shape
    (1, 3)
    """
    import numpy as np

    try:
        arr = np.ascontiguousarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name}: cannot convert to {np.dtype(dtype).name} array ({exc})") from None
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {arr.shape}")
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ShapeError(f"{name}: contains NaN or inf")
    return arr
