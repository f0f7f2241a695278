"""Point-cloud decoding: every format round-trips exactly; corrupt input raises FrameError."""

import io

import numpy as np
import pytest

from freecap_core.errors import FrameError
from freecap_core.pointcloud_io import (
    decode_points,
    encode_pcd,
    encode_ply,
    format_from_name,
)


def _cloud(seed, n=500):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-20, 20, (n, 4)).astype(np.float32)
    p[:, 3] = rng.uniform(0, 255, n)
    return p


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("fmt,enc", [("pcd", encode_pcd), ("ply", encode_ply)])
def test_pcd_ply_round_trip(fmt, enc, binary):
    p = _cloud(1)
    out = decode_points(enc(p, binary=binary), fmt)
    # both are bit-exact: binary copies float32, ascii writes 9 significant digits (float32 round-trips)
    np.testing.assert_array_equal(out, p)


def test_pcd_extra_fields_padding_and_nan_rows():
    # PCL layout with an rgb field before intensity, COUNT 1, plus NaN rows of an organised cloud
    rng = np.random.default_rng(2)
    n = 50
    rec = np.zeros(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4"), ("intensity", "<f4"), ("ring", "<u2")])
    rec["x"], rec["y"], rec["z"] = rng.normal(size=(3, n)).astype(np.float32)
    rec["intensity"] = np.arange(n)
    rec["x"][[3, 7]] = np.nan
    head = (f"VERSION 0.7\nFIELDS x y z rgb intensity ring\nSIZE 4 4 4 4 4 2\nTYPE F F F U F U\nCOUNT 1 1 1 1 1 1\n"
            f"WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary\n").encode()
    out = decode_points(head + rec.tobytes(), "pcd")
    keep = np.ones(n, bool)
    keep[[3, 7]] = False
    assert out.shape == (48, 4)
    np.testing.assert_array_equal(out[:, 0], rec["x"][keep])
    np.testing.assert_array_equal(out[:, 3], rec["intensity"][keep])


def test_ply_with_face_element_and_no_intensity():
    p = _cloud(3, 10)[:, :3]
    head = ("ply\nformat ascii 1.0\nelement vertex 10\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 1\nproperty list uchar int vertex_indices\nend_header\n")
    body = "".join(f"{x} {y} {z}\n" for x, y, z in p.tolist()) + "3 0 1 2\n"
    out = decode_points((head + body).encode(), "ply")
    np.testing.assert_allclose(out[:, :3], p, atol=1e-6)
    assert np.all(out[:, 3] == 0)


def test_kitti_and_numpy():
    p = _cloud(4)
    np.testing.assert_array_equal(decode_points(p.tobytes(), "kitti"), p)
    buf = io.BytesIO()
    np.save(buf, p[:, :3].astype(np.float64))
    out = decode_points(buf.getvalue(), "npy")
    np.testing.assert_array_equal(out[:, :3], p[:, :3])
    buf = io.BytesIO()
    np.savez(buf, points=p, other=np.zeros(3))
    np.testing.assert_array_equal(decode_points(buf.getvalue(), "npz"), p)


@pytest.mark.parametrize(
    "fmt,data",
    [
        ("pcd", encode_pcd(_cloud(5))[:-7]),  # truncated binary body
        ("pcd", b"VERSION 0.7\nFIELDS x y\nSIZE 4 4\nTYPE F F\nPOINTS 1\nDATA ascii\n1 2\n"),  # no z
        ("pcd", b"garbage with no header\n"),
        ("pcd", encode_pcd(_cloud(5)).replace(b"DATA binary", b"DATA binary_compressed")),
        ("ply", encode_ply(_cloud(5))[:-3]),
        ("ply", b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n"),
        ("kitti", b"\x00" * 17),
        ("npy", b"\x93NUMPY nonsense"),
        ("npz", b"PK not a zip"),
        ("xyz", b""),
    ],
)
def test_corrupt_inputs_raise_frame_error(fmt, data):
    with pytest.raises(FrameError):
        decode_points(data, fmt)


def test_pickled_npy_refused():
    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(FrameError):
        decode_points(buf.getvalue(), "npy")


def test_format_from_name():
    assert format_from_name("a/000001.BIN") == "kitti"
    assert format_from_name("x.pcd") == "pcd"
    with pytest.raises(FrameError):
        format_from_name("x.las")
