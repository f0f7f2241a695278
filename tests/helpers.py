"""Shared test metrics and builders, written independently of the code under test.

Rotation error in degrees and camera-centre error in metres, computed the plain way
(``arccos`` of the trace, ``-R^T t``), so that tests of the library's own metric code
do not check it against itself.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def rotation_error_deg(R_a, R_b) -> np.ndarray:
    """Angle (...,) degrees of ``R_a^T R_b`` by ``arccos((tr - 1) / 2)``."""
    R = np.swapaxes(np.asarray(R_a, float), -1, -2) @ np.asarray(R_b, float)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def center_error_m(R_a, t_a, R_b, t_b) -> np.ndarray:
    """Distance (...,) metres between the camera centres ``-R^T t`` of two world->camera poses."""
    ca = -np.einsum("...ji,...j->...i", np.asarray(R_a, float), np.asarray(t_a, float))
    cb = -np.einsum("...ji,...j->...i", np.asarray(R_b, float), np.asarray(t_b, float))
    return np.linalg.norm(ca - cb, axis=-1)


def rot(axis: str, deg: float) -> np.ndarray:
    """A 3x3 rotation about a named axis ("x", "y", "z" or a sequence like "zx"), degrees."""
    return Rotation.from_euler(axis, np.atleast_1d(deg) if len(axis) > 1 else deg, degrees=True).as_matrix()


def rotvec(axis: str, deg: float) -> np.ndarray:
    """Axis-angle (3,) radians of a rotation about a coordinate axis by ``deg`` degrees."""
    v = np.zeros(3)
    v["xyz".index(axis)] = np.radians(deg)
    return v


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` uniformly random rotation matrices (n, 3, 3) from a seeded generator."""
    return Rotation.random(n, random_state=rng).as_matrix()


# ----------------------------------------------------------------------- sample frames
def sample_frames(rng: np.random.Generator, *, optional: bool = True) -> list:
    """One valid frame of every type (LidarSweep ... PoseResults), with the optional fields set
    (``optional=True``) or left None. Values are random but plausible."""
    from freecap_core.frames import (
        CameraEstimate,
        CameraKeypoints,
        FusedPersons,
        LidarPersons,
        LidarSweep,
        PersonResult,
        PoseResults,
    )

    P, D = 3, 4
    sweep = LidarSweep("lidar0", 10.05, 101, rng.normal(size=(50, 4)).astype(np.float32))
    persons = LidarPersons(
        "lidar0", 10.05, 101, np.array([3, 7, 11]), rng.normal(size=(P, 24, 3)), rng.uniform(size=(P, 24)),
        rng.normal(size=(P, 3)), rng.normal(scale=0.2, size=(P, 24, 3)) if optional else None,
        rng.uniform(0.05, 0.8, size=(P, 24)) if optional else None,
        np.array([2.5, np.nan, -7.25]) if optional else None,  # facing_llr: the second person has none
    )
    kp = rng.uniform(0, 640, size=(D, 17, 2))
    kp[1, 3] = np.nan  # a missing keypoint
    sc = rng.uniform(size=(D, 17))
    sc[1, 3] = 0.0
    K = np.array([[900.0, 0, 320], [0, 900, 240], [0, 0, 1]])
    cam = CameraKeypoints(
        "cam-0", 3.25, 42, (640, 480), kp, sc, K if optional else None,
        rng.uniform(0, 400, size=(D, 4)) if optional else None, np.arange(D) + 100 if optional else None,
        0.0042 if optional else None,
    )
    R = random_rotations(rng, 1)[0]
    est = CameraEstimate(
        "cam-0", 3.25, 10.05, 42, np.array([[3, 0], [7, 2]]), np.array([0.9, 0.6]), np.array([100, 102]),
        R if optional else None, rng.normal(size=3) if optional else None, K, (640, 480), 6.8, 2.5, 17, "ok",
    )
    fused = FusedPersons(10.05, 101, np.array([3, 7, 11]), rng.normal(size=(P, 24, 3)), rng.uniform(size=(P, 24)),
                         rng.uniform(0.05, 0.5, size=(P, 23)), (("lidar0",), ("lidar0", "cam-0"), ()),
                         rng.normal(scale=0.2, size=(P, 24, 3)) if optional else None,
                         rng.uniform(0.05, 0.8, size=(P, 24)) if optional else None)
    res = PoseResults(10.05, 101, tuple(
        PersonResult(int(i), rng.normal(size=(24, 3)), rng.normal(scale=0.3, size=(24, 3)), rng.normal(size=3),
                     1.6 + 0.1 * k, rng.uniform(0.9, 1.1, size=23), rng.normal(size=10) if optional else None,
                     ("lidar0", "cam-0"), 0.012)
        for k, i in enumerate((3, 7))
    ), "smpl" if optional else "template")
    return [sweep, persons, cam, est, fused, res]


def frames_equal(a, b, *, float32: bool = True) -> None:
    """Assert two frames are equal field by field (floats to float32 precision when ``float32``)."""
    import dataclasses

    assert type(a) is type(b), (type(a), type(b))
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, tuple) and va and dataclasses.is_dataclass(va[0]):
            assert len(va) == len(vb)
            for x, y in zip(va, vb):
                frames_equal(x, y, float32=float32)
        elif isinstance(va, np.ndarray) or isinstance(vb, np.ndarray):
            assert va is not None and vb is not None, f.name
            np.testing.assert_allclose(vb, va, rtol=1e-6 if float32 else 0, atol=1e-6 if float32 else 0,
                                       equal_nan=True, err_msg=f.name)
            assert va.shape == vb.shape, f.name
        elif isinstance(va, float):
            assert (np.isnan(va) and np.isnan(vb)) or va == pytest_approx(vb), f.name
        else:
            assert va == vb, (f.name, va, vb)


def pytest_approx(v):
    import pytest

    return pytest.approx(v, rel=1e-12)


def coco17_recording(src, dst, *, drop: float = 0.1, seed: int = 0):
    """Copy recording ``src`` to ``dst`` with every LiDAR persons frame re-sent as an outside COCO-17
    LiDAR model would: ``joint_set`` "coco17" (the 12 body joints that are SMPL joints), a share
    ``drop`` of them NaN at random, no centroids (wire schema lidar_persons 1.1). Ground truth copied."""
    import shutil

    import msgpack

    from freecap_core.skeleton import COCO_TO_SMPL_DIRECT
    from services.bus import schema
    from services.bus.recording import Recording, RecordingWriter

    rec = Recording(src)
    rng = np.random.default_rng(seed)
    with RecordingWriter(dst, metadata=rec.metadata) as w:
        for s in rec.streams:
            for payload in rec.iter_bytes(s):
                if s.endswith(".persons"):
                    d = schema.unpack(payload)
                    fr = schema.decode(payload)
                    coco = np.full((fr.num_persons, 17, 3), np.nan, np.float32)
                    conf = np.zeros((fr.num_persons, 17), np.float32)
                    coco[:, COCO_TO_SMPL_DIRECT[:, 0]] = fr.joints[:, COCO_TO_SMPL_DIRECT[:, 1]]
                    conf[:, COCO_TO_SMPL_DIRECT[:, 0]] = fr.confidence[:, COCO_TO_SMPL_DIRECT[:, 1]]
                    coco[rng.random(coco.shape[:2]) < drop] = np.nan
                    d.update(joints=schema.encode_array(coco), confidence=schema.encode_array(conf),
                             joint_set="coco17", centroids=None)
                    payload = msgpack.packb(d, use_bin_type=True)
                w.append_bytes(s, payload)
    if (rec.dir / "ground_truth.npz").exists():
        shutil.copy(rec.dir / "ground_truth.npz", dst / "ground_truth.npz")


def wait_for(pred, timeout: float, every: float = 0.05, what: str = "condition"):
    """``pred()``'s first truthy value within ``timeout`` s (polled every ``every`` s), else TimeoutError naming ``what``."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(every)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
