"""Point-cloud file decoding: bytes in, ``(N, 4) float32`` x, y, z (metres), intensity out.

Pure byte/array decoding (no file I/O; the services read the bytes). Supported layouts:

- **PCD** (Point Cloud Library) v0.7 ``DATA ascii`` and ``DATA binary`` with any fields; ``x y z``
  are required, the intensity comes from ``intensity``, ``i``, ``reflectivity`` or ``remission``
  (else 0). ``binary_compressed`` is rejected with a conversion hint.
- **PLY** ``ascii 1.0`` and ``binary_little_endian 1.0``; the ``vertex`` element's ``x y z``
  (+ ``intensity``/``scalar_intensity``/``reflectivity``). Elements before ``vertex`` are
  skipped when their size is fixed (ascii always).
- **KITTI** ``.bin``: flat little-endian float32 records ``x, y, z, reflectance``.
- **NumPy** ``.npy`` (array ``(N, 3)`` or ``(N, >=4)``) and ``.npz`` (key ``points``, or its only
  array). ``allow_pickle`` is always off.

Rows with a non-finite coordinate (organised clouds mark missing returns with NaN) are dropped;
a non-finite intensity becomes 0. Every malformed input raises
:class:`~freecap_core.errors.FrameError` saying what was wrong, so a caller can drop and count it.

>>> import numpy as np
>>> pts = np.array([[1.0, 2.0, 3.0, 0.5]], dtype=np.float32)
>>> decode_points(encode_pcd(pts, binary=True), "pcd").tolist()
[[1.0, 2.0, 3.0, 0.5]]
"""

from __future__ import annotations

import io
import zipfile

import numpy as np

from .errors import FrameError

#: File suffix -> format name understood by :func:`decode_points`.
SUFFIX_FORMATS = {".pcd": "pcd", ".ply": "ply", ".bin": "kitti", ".npy": "npy", ".npz": "npz"}
FORMATS = ("pcd", "ply", "kitti", "npy", "npz")
_INTENSITY_NAMES = ("intensity", "i", "reflectivity", "remission", "scalar_intensity", "reflectance")
#: Refuse absurd headers before allocating (matches freecap_core.frames.MAX_POINTS).
_MAX_POINTS = 2_000_000


def format_from_name(name: str) -> str:
    """Format name (``pcd``, ``ply``, ``kitti``, ``npy``, ``npz``) from a file name's suffix."""
    low = str(name).lower()
    for suffix, fmt in SUFFIX_FORMATS.items():
        if low.endswith(suffix):
            return fmt
    raise FrameError(f"{name}: unknown point-cloud suffix; use one of {', '.join(SUFFIX_FORMATS)}")


def _finish(xyz: np.ndarray, intensity: np.ndarray | None, what: str) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise FrameError(f"{what}: expected (N, 3) coordinates, got shape {xyz.shape}")
    out = np.zeros((len(xyz), 4), dtype=np.float32)
    out[:, :3] = xyz
    if intensity is not None:
        inten = np.asarray(intensity, dtype=np.float64).reshape(-1)
        out[:, 3] = np.where(np.isfinite(inten), inten, 0.0)
    keep = np.all(np.isfinite(out[:, :3]), axis=1)
    if np.any(np.abs(xyz[keep]) > 1e6):
        raise FrameError(f"{what}: coordinates beyond 1e6 m; the file is corrupt or not in metres")
    return np.ascontiguousarray(out[keep])


def _pick_intensity(names):
    for cand in _INTENSITY_NAMES:
        if cand in names:
            return cand
    return None


# ----------------------------------------------------------------------------- PCD
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8",
              ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}


def decode_pcd(data: bytes) -> np.ndarray:
    """Decode a PCD file's bytes -> (N, 4) float32. Raises FrameError on a malformed file."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise FrameError("pcd: expected bytes")
    data = bytes(data)
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise FrameError("pcd: header ended before its DATA line (truncated file?)")
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
        if len(header) > 32:
            raise FrameError("pcd: no DATA line in the first 32 header entries; not a PCD file")
    for need in ("FIELDS", "SIZE", "TYPE", "POINTS"):
        if need not in header:
            raise FrameError(f"pcd: header lacks {need}")
    fields = header["FIELDS"]
    sizes, types = header["SIZE"], header["TYPE"]
    counts = header.get("COUNT", ["1"] * len(fields))
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise FrameError(f"pcd: FIELDS/SIZE/TYPE/COUNT lengths differ ({len(fields)}/{len(sizes)}/{len(types)}/{len(counts)})")
    try:
        n = int(header["POINTS"][0])
        counts_i = [int(c) for c in counts]
        dtypes = [_PCD_TYPES[(t.upper(), int(s))] for t, s in zip(types, sizes)]
    except (ValueError, KeyError, IndexError):
        raise FrameError(f"pcd: bad POINTS/SIZE/TYPE/COUNT values {header.get('POINTS')} {sizes} {types} {counts}") from None
    if not 0 <= n <= _MAX_POINTS:
        raise FrameError(f"pcd: POINTS {n} outside 0..{_MAX_POINTS}")
    lower = [f.lower() for f in fields]
    for axis in ("x", "y", "z"):
        if axis not in lower:
            raise FrameError(f"pcd: no '{axis}' field (fields: {' '.join(fields)})")
    mode = (header["DATA"] or ["?"])[0].lower()
    # one column per scalar (fields with COUNT > 1 expand to several columns)
    cols: dict[str, int] = {}
    col = 0
    for name, c in zip(lower, counts_i):
        cols.setdefault(name, col)
        col += c
    inten = _pick_intensity(cols)
    if mode == "ascii":
        text = data[pos:].decode("ascii", errors="replace").split()
        if len(text) < n * col:
            raise FrameError(f"pcd: ascii data has {len(text)} values, POINTS {n} x {col} columns needs {n * col}")
        try:
            table = np.array(text[: n * col], dtype=np.float64).reshape(n, col)
        except ValueError:
            raise FrameError("pcd: ascii data contains a non-numeric value") from None
        xyz = table[:, [cols["x"], cols["y"], cols["z"]]]
        return _finish(xyz, table[:, cols[inten]] if inten else None, "pcd")
    if mode == "binary":
        dt = np.dtype([(f"f{i}", d, (c,)) if c > 1 else (f"f{i}", d) for i, (d, c) in enumerate(zip(dtypes, counts_i))])
        need = n * dt.itemsize
        if len(data) - pos < need:
            raise FrameError(f"pcd: binary data has {len(data) - pos} bytes, POINTS {n} x {dt.itemsize} B needs {need} (truncated?)")
        rec = np.frombuffer(data, dtype=dt, count=n, offset=pos)
        idx = {name: i for i, name in reversed(list(enumerate(lower)))}
        xyz = np.stack([rec[f"f{idx[a]}"].astype(np.float64).reshape(n, -1)[:, 0] for a in "xyz"], axis=1)
        it = rec[f"f{idx[inten]}"].astype(np.float64).reshape(n, -1)[:, 0] if inten else None
        return _finish(xyz, it, "pcd")
    if mode == "binary_compressed":
        raise FrameError("pcd: DATA binary_compressed is not supported; convert it with "
                         "`pcl_convert_pcd_ascii_binary in.pcd out.pcd 1` (binary) first")
    raise FrameError(f"pcd: unknown DATA mode {mode!r}")


def encode_pcd(points: np.ndarray, *, binary: bool = True) -> bytes:
    """Encode (N, 4) x, y, z, intensity as a PCD v0.7 file (``binary`` or ``ascii``)."""
    p = _as_points(points)
    head = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
            "SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
            f"WIDTH {len(p)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(p)}\n"
            f"DATA {'binary' if binary else 'ascii'}\n").encode("ascii")
    if binary:
        return head + p.astype("<f4").tobytes()
    body = "".join(f"{x:.9g} {y:.9g} {z:.9g} {i:.9g}\n" for x, y, z, i in p.tolist())
    return head + body.encode("ascii")


# ----------------------------------------------------------------------------- PLY
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "<i2", "int16": "<i2",
              "ushort": "<u2", "uint16": "<u2", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
              "float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8"}


def decode_ply(data: bytes) -> np.ndarray:
    """Decode a PLY file's bytes (ascii or binary_little_endian) -> (N, 4) float32."""
    data = bytes(data)
    if not data.startswith(b"ply"):
        raise FrameError("ply: file does not start with 'ply'")
    end = data.find(b"end_header")
    if end < 0:
        raise FrameError("ply: no end_header (truncated header?)")
    body_start = data.find(b"\n", end) + 1
    if body_start == 0:
        raise FrameError("ply: nothing after end_header")
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str, bool]]]] = []
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                elements.append((tok[1], int(tok[2]), []))
            elif tok[0] == "property":
                if not elements:
                    raise FrameError("ply: property before any element")
                if tok[1] == "list":
                    elements[-1][2].append((tok[4], tok[3], True))
                else:
                    elements[-1][2].append((tok[2], tok[1], False))
        except (IndexError, ValueError):
            raise FrameError(f"ply: malformed header line {line!r}") from None
    if fmt not in ("ascii", "binary_little_endian"):
        raise FrameError(f"ply: format {fmt!r} not supported (ascii or binary_little_endian)")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise FrameError("ply: no vertex element")
    vi = names.index("vertex")
    _, n, props = elements[vi]
    if not 0 <= n <= _MAX_POINTS:
        raise FrameError(f"ply: vertex count {n} outside 0..{_MAX_POINTS}")
    pnames = [p[0].lower() for p in props]
    for axis in "xyz":
        if axis not in pnames:
            raise FrameError(f"ply: vertex has no '{axis}' property")
    inten = _pick_intensity(pnames)
    if fmt == "ascii":
        rows = data[body_start:].decode("ascii", errors="replace").splitlines()
        skip = sum(e[1] for e in elements[:vi])
        rows = rows[skip: skip + n]
        if len(rows) < n or any(p[2] for p in props):
            raise FrameError(f"ply: ascii body has {len(rows)} vertex rows of {n} (truncated?) or list vertex properties")
        try:
            table = np.array([r.split()[: len(props)] for r in rows], dtype=np.float64).reshape(n, len(props))
        except ValueError:
            raise FrameError("ply: ascii vertex rows are ragged or non-numeric") from None
        xyz = table[:, [pnames.index(a) for a in "xyz"]]
        return _finish(xyz, table[:, pnames.index(inten)] if inten else None, "ply")
    offset = body_start
    for ename, count, eprops in elements[:vi]:
        if any(p[2] for p in eprops):
            raise FrameError(f"ply: element {ename!r} with list properties precedes vertex; not supported")
        offset += count * sum(np.dtype(_PLY_TYPES[p[1]]).itemsize for p in eprops)
    try:
        if any(p[2] for p in props):
            raise FrameError("ply: list properties on vertex are not supported")
        dt = np.dtype([(f"p{i}", _PLY_TYPES[p[1]]) for i, p in enumerate(props)])
    except KeyError as exc:
        raise FrameError(f"ply: unknown property type {exc}") from None
    if len(data) - offset < n * dt.itemsize:
        raise FrameError(f"ply: binary body has {len(data) - offset} bytes, {n} vertices need {n * dt.itemsize} (truncated?)")
    rec = np.frombuffer(data, dtype=dt, count=n, offset=offset)
    xyz = np.stack([rec[f"p{pnames.index(a)}"].astype(np.float64) for a in "xyz"], axis=1)
    it = rec[f"p{pnames.index(inten)}"].astype(np.float64) if inten else None
    return _finish(xyz, it, "ply")


def encode_ply(points: np.ndarray, *, binary: bool = True) -> bytes:
    """Encode (N, 4) as a PLY vertex file with ``x y z intensity`` float properties."""
    p = _as_points(points)
    head = (f"ply\nformat {'binary_little_endian' if binary else 'ascii'} 1.0\ncomment freecap\n"
            f"element vertex {len(p)}\nproperty float x\nproperty float y\nproperty float z\n"
            "property float intensity\nend_header\n").encode("ascii")
    if binary:
        return head + p.astype("<f4").tobytes()
    return head + "".join(f"{x:.9g} {y:.9g} {z:.9g} {i:.9g}\n" for x, y, z, i in p.tolist()).encode("ascii")


# ------------------------------------------------------------------ KITTI and NumPy
def decode_kitti(data: bytes) -> np.ndarray:
    """Decode a KITTI velodyne ``.bin`` (float32 x, y, z, reflectance records) -> (N, 4)."""
    data = bytes(data)
    if len(data) % 16:
        raise FrameError(f"kitti: {len(data)} bytes is not a whole number of 16-byte records (truncated?)")
    if len(data) // 16 > _MAX_POINTS:
        raise FrameError(f"kitti: {len(data) // 16} points exceeds {_MAX_POINTS}")
    a = np.frombuffer(data, dtype="<f4").reshape(-1, 4)
    return _finish(a[:, :3], a[:, 3], "kitti")


def _from_array(a, what: str) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype.kind not in "fiu" or a.ndim != 2 or a.shape[1] < 3:
        raise FrameError(f"{what}: expected a numeric (N, 3) or (N, >=4) array, got {a.dtype} {a.shape}")
    if len(a) > _MAX_POINTS:
        raise FrameError(f"{what}: {len(a)} points exceeds {_MAX_POINTS}")
    return _finish(a[:, :3], a[:, 3] if a.shape[1] >= 4 else None, what)


def decode_npy(data: bytes) -> np.ndarray:
    """Decode a ``.npy`` array (N, 3) or (N, >=4) -> (N, 4) float32 (pickles refused)."""
    try:
        a = np.load(io.BytesIO(bytes(data)), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise FrameError(f"npy: cannot read ({exc})") from None
    return _from_array(a, "npy")


def decode_npz(data: bytes) -> np.ndarray:
    """Decode a ``.npz``: array ``points`` or the archive's only array -> (N, 4) float32."""
    try:
        with np.load(io.BytesIO(bytes(data)), allow_pickle=False) as z:
            keys = list(z.keys())
            if "points" in keys:
                a = z["points"]
            elif len(keys) == 1:
                a = z[keys[0]]
            else:
                raise FrameError(f"npz: no 'points' array among {keys}")
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
        raise FrameError(f"npz: cannot read ({exc})") from None
    return _from_array(a, "npz")


_DECODERS = {"pcd": decode_pcd, "ply": decode_ply, "kitti": decode_kitti, "npy": decode_npy, "npz": decode_npz}


def decode_points(data: bytes, fmt: str) -> np.ndarray:
    """Decode ``data`` in format ``fmt`` (one of :data:`FORMATS`) -> (N, 4) float32 x, y, z, intensity."""
    dec = _DECODERS.get(str(fmt).lower())
    if dec is None:
        raise FrameError(f"unknown point-cloud format {fmt!r}; use one of {', '.join(FORMATS)}")
    return dec(data)


def _as_points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float32)
    if p.ndim != 2 or p.shape[1] not in (3, 4):
        raise FrameError(f"points: expected (N, 3) or (N, 4), got {p.shape}")
    if p.shape[1] == 3:
        p = np.concatenate([p, np.zeros((len(p), 1), np.float32)], axis=1)
    return p


__all__ = ["FORMATS", "SUFFIX_FORMATS", "decode_points", "decode_pcd", "decode_ply", "decode_kitti", "decode_npy",
           "decode_npz", "encode_pcd", "encode_ply", "format_from_name"]
