"""Real multi-camera recordings for the real-video benchmark: the pose2sim demo trials.

The pose2sim wheel (BSD-3; ``pip download --no-deps pose2sim==0.10.49 -d DIR``) ships
``Pose2Sim/Demo_SinglePerson``, ``Demo_MultiPerson`` and ``Demo_Batch/Trial_*``: four synchronised
60 fps videos each (100 frames, 1088 x 1920 portrait; some 1080 wide) and ``calibration/Calib.qca.txt``,
a Qualisys calibration of the four cameras. :func:`find_trials` opens the wheel (or an unpacked
``Pose2Sim`` folder) under DIR and returns the trials with distinct videos.

Calibration (:func:`read_qca`, as pose2sim reads it): K from ``focalLengthU/V`` and
``centerPointU/V`` divided by 64 (Qualisys's sub-pixel units), distortion k1, k2, p1, p2; the
``transform`` gives the camera centre C (mm) and a rotation M with ``R_cam_from_world = Rx(pi) M``
(Qualisys's camera axes to OpenCV's: x right, y down, z forward) and ``t = -R C``. World: the lab's
Qualisys frame, metres, z up.

3D people from cameras (:func:`triangulate_people`): the LiDAR stand-in of the benchmark. The
detections of the chosen cameras are undistorted, grouped across cameras (every choice of one
detection or none per camera, the group with the most views whose re-projection error is below
``gate`` of the person's size first) and triangulated joint by joint (score-weighted DLT).
"""

from __future__ import annotations

import hashlib
import itertools
import xml.etree.ElementTree as ET
import zipfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

RX_PI = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class RefCamera:
    """One camera of a reference calibration: K (3, 3) px, dist (k1, k2, p1, p2), R (3, 3) and
    t (3,) metres world -> camera, image_size (width, height) px."""

    name: str
    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image_size: tuple[int, int]

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t


@dataclass(frozen=True)
class Trial:
    """A synchronised trial: name, videos {camera: path} (sorted), its calibration file."""

    name: str
    videos: dict
    calibration: Path


def read_qca(path) -> dict[str, RefCamera]:
    """A Qualisys ``.qca.txt`` calibration -> {camera serial: :class:`RefCamera`}."""
    root = ET.parse(str(path)).getroot()
    out = {}
    for cam in root.findall("cameras/camera"):
        fov = cam.find("fov_video").attrib
        w = int(fov["right"]) - int(fov["left"]) + 1
        h = int(fov["bottom"]) - int(fov["top"]) + 1
        a = cam.find("intrinsic").attrib
        K = np.array([[float(a["focalLengthU"]) / 64, 0, float(a["centerPointU"]) / 64 - int(fov["left"])],
                      [0, float(a["focalLengthV"]) / 64, float(a["centerPointV"]) / 64 - int(fov["top"])],
                      [0, 0, 1.0]])
        dist = np.array([float(a[k]) for k in ("radialDistortion1", "radialDistortion2", "tangentalDistortion1",
                                                "tangentalDistortion2")])
        tr = cam.find("transform").attrib
        M = np.array([[float(tr[f"r{i}{j}"]) for j in (1, 2, 3)] for i in (1, 2, 3)])
        C = np.array([float(tr[k]) for k in ("x", "y", "z")]) / 1000.0
        R = RX_PI @ M
        out[cam.attrib["serial"]] = RefCamera(cam.attrib["serial"], K, dist, R, -R @ C, (w, h))
    return out


def file_sha256(path, chunk=1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


def unpack_wheel(data_dir: Path) -> Path:
    """The folder holding ``Pose2Sim/`` under ``data_dir``: as it is, or unpacked from the wheel there."""
    data_dir = Path(data_dir).expanduser()
    if (data_dir / "Pose2Sim").is_dir():
        return data_dir
    wheels = sorted(data_dir.glob("pose2sim-*.whl"))
    if not wheels:
        raise FileNotFoundError(
            f"{data_dir}: no pose2sim wheel or Pose2Sim folder; fetch it with "
            f"`pip download --no-deps pose2sim==0.10.49 -d {data_dir}`")
    out = data_dir / "unpacked"
    if not (out / "Pose2Sim").is_dir():
        with zipfile.ZipFile(wheels[-1]) as zf:
            names = [n for n in zf.namelist() if n.startswith("Pose2Sim/Demo_")
                     and (n.endswith(".mp4") or n.endswith("Calib.qca.txt"))]
            zf.extractall(out, members=names)
    return out


def find_trials(data_dir) -> list[Trial]:
    """The demo trials under ``data_dir`` whose videos differ (Demo_Batch repeats the others')."""
    root = unpack_wheel(Path(data_dir)) / "Pose2Sim"
    trials, seen = [], set()
    order = {"Demo_SinglePerson": 0, "Demo_MultiPerson": 1}  # named trials first: Demo_Batch repeats them
    for vdir in sorted(root.glob("Demo_*/**/videos"), key=lambda p: (order.get(p.relative_to(root).parts[0], 2), p)):
        vids = {p.stem: p for p in sorted(vdir.glob("*.mp4"))}
        calib = next((d / "calibration" / "Calib.qca.txt" for d in (vdir.parent, vdir.parent.parent)
                      if (d / "calibration" / "Calib.qca.txt").is_file()), None)
        if len(vids) < 3 or calib is None:
            continue
        key = tuple(file_sha256(p) for p in vids.values())
        if key in seen:
            continue
        seen.add(key)
        trials.append(Trial(str(vdir.parent.relative_to(root)), vids, calib))
    return trials


# --------------------------------------------------------------------------- triangulation
def undistort_px(cam: RefCamera, uv: np.ndarray) -> np.ndarray:
    """Pixel points (..., 2) with the camera's lens distortion -> ideal pinhole pixels (NaN kept)."""
    p = np.asarray(uv, np.float64)
    flat = p.reshape(-1, 2)
    ok = np.isfinite(flat).all(axis=1)
    out = np.full_like(flat, np.nan)
    if ok.any():
        und = cv2.undistortPoints(flat[ok].reshape(-1, 1, 2), cam.K, cam.dist, P=cam.K)
        out[ok] = und.reshape(-1, 2)
    return out.reshape(p.shape)


def project(cam: RefCamera, X: np.ndarray) -> np.ndarray:
    """World points (..., 3) -> ideal pinhole pixels (..., 2) (NaN behind the camera)."""
    Xc = np.asarray(X, np.float64) @ cam.R.T + cam.t
    z = Xc[..., 2:3]
    uv = (Xc[..., :2] / np.where(z > 1e-6, z, np.nan)) * cam.K[[0, 1], [0, 1]] + cam.K[:2, 2]
    return uv


def triangulate(Ps: list[np.ndarray], uvs: np.ndarray, ws: np.ndarray) -> np.ndarray:
    """Score-weighted DLT of J joints seen by V cameras: Ps V x (3, 4), uvs (V, J, 2) px, ws (V, J)
    -> (J, 3) (NaN where fewer than two views have weight > 0)."""
    V, J = ws.shape
    out = np.full((J, 3), np.nan)
    for j in range(J):
        rows = []
        for v in range(V):
            if ws[v, j] > 0 and np.isfinite(uvs[v, j]).all():
                u, vv = uvs[v, j]
                rows += [ws[v, j] * (u * Ps[v][2] - Ps[v][0]), ws[v, j] * (vv * Ps[v][2] - Ps[v][1])]
        if len(rows) >= 4:
            _, _, Vt = np.linalg.svd(np.asarray(rows))
            X = Vt[-1]
            if abs(X[3]) > 1e-12:
                out[j] = X[:3] / X[3]
    return out


def _person_size(uv: np.ndarray) -> float:
    ok = np.isfinite(uv).all(axis=1)
    if ok.sum() < 2:
        return np.inf
    return float(np.linalg.norm(uv[ok].max(axis=0) - uv[ok].min(axis=0)))


def triangulate_people(cams: list[RefCamera], keypoints: list[np.ndarray], scores: list[np.ndarray], *,
                       min_score: float = 0.3, gate: float = 0.08, min_joints: int = 8):
    """People in 3D from several calibrated views of one instant.

    keypoints[v] (D_v, 17, 2) px as detected (distorted), scores[v] (D_v, 17). Returns joints
    (P, 17, 3) metres (NaN where not triangulated), scores (P, 17) (the mean of the views' scores),
    the views' detection index of each person (P, V) (-1 where not seen) and each person's median
    re-projection error, px (P,)."""
    V = len(cams)
    Ps = [c.K @ np.hstack([c.R, c.t[:, None]]) for c in cams]
    und = [undistort_px(c, k) if len(k) else np.zeros((0, 17, 2)) for c, k in zip(cams, keypoints)]
    used = [set() for _ in range(V)]
    people = []
    while True:
        best = None
        choices = [[-1] + [d for d in range(len(und[v])) if d not in used[v]] for v in range(V)]
        for combo in itertools.product(*choices):
            views = [v for v in range(V) if combo[v] >= 0]
            if len(views) < 2:
                continue
            uv = np.stack([und[v][combo[v]] for v in views])
            w = np.stack([np.where(scores[v][combo[v]] >= min_score, scores[v][combo[v]], 0.0) for v in views])
            X = triangulate([Ps[v] for v in views], uv, w)
            ok = np.isfinite(X).all(axis=1)
            if ok.sum() < min_joints:
                continue
            errs = []
            for i, v in enumerate(views):
                m = ok & (w[i] > 0)
                e = np.linalg.norm(project(cams[v], X[m]) - uv[i, m], axis=1)
                errs.append(np.nanmedian(e) / _person_size(uv[i]))
            err = float(max(errs))
            if err > gate:
                continue
            key = (-len(views), err)
            if best is None or key < best[0]:
                px = float(np.nanmedian(np.concatenate([np.linalg.norm(project(cams[v], X[ok]) - uv[i, ok], axis=1)
                                                        for i, v in enumerate(views)])))
                best = (key, combo, X, np.where(ok, w.sum(0) / np.maximum((w > 0).sum(0), 1), 0.0), px)
        if best is None:
            break
        _, combo, X, sc, px = best
        for v in range(V):
            if combo[v] >= 0:
                used[v].add(combo[v])
        people.append((X, sc, np.asarray(combo), px))
    if not people:
        return np.zeros((0, 17, 3)), np.zeros((0, 17)), np.zeros((0, V), np.int64), np.zeros(0)
    return (np.stack([p[0] for p in people]), np.stack([p[1] for p in people]),
            np.stack([p[2] for p in people]).astype(np.int64), np.array([p[3] for p in people]))


__all__ = ["RefCamera", "Trial", "find_trials", "file_sha256", "project", "read_qca", "triangulate",
           "triangulate_people", "undistort_px", "unpack_wheel"]
