"""``freecap bench real --draw-frame PNG``: one real frame annotated with the shipped model's people.

Draws what ``freecap up --camera video:...`` finds on one frame of a pose2sim demo video (the default
:class:`~freecap_core.movenet.MoveNetPose` through :class:`~freecap_core.pose2d.CameraPose2D`, so the tracker's
ids too): each person's COCO-17 skeleton (keypoints scoring > ``MIN_SCORE``), box, track id and person score,
and, thin and white, the benchmark's LiDAR stand-in of that frame (triangulated from the other cameras and
projected with the camera's reference calibration by ``freecap bench real``, which calls :func:`draw_frame`). The image is
scaled to ``width`` px and its colours reduced to 5 bits per channel, which keeps the PNG small for the docs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MIN_SCORE = 0.3
EDGES = ((5, 7), (7, 9), (6, 8), (8, 10), (5, 6), (11, 12), (5, 11), (6, 12), (11, 13), (13, 15), (12, 14), (14, 16),
         (0, 1), (0, 2), (1, 3), (2, 4))
COLOURS_BGR = ((0, 190, 255), (255, 120, 30), (80, 200, 60), (200, 80, 220), (40, 40, 230), (200, 200, 0))


def draw_people(img: np.ndarray, keypoints, scores, boxes, labels, *, thickness: int = 5) -> np.ndarray:
    """A copy of ``img`` (h, w, 3) BGR with each person's skeleton (keypoints (D, 17, 2) px, scores (D, 17)), box
    (D, 4) x0, y0, x1, y1 px and label (D strings) drawn in its own colour."""
    import cv2

    out = img.copy()
    for d, (kp, sc, box) in enumerate(zip(keypoints, scores, boxes)):
        col = COLOURS_BGR[d % len(COLOURS_BGR)]
        cv2.rectangle(out, tuple(np.round(box[:2]).astype(int)), tuple(np.round(box[2:]).astype(int)), col, 3)
        seen = (sc > MIN_SCORE) & np.isfinite(kp).all(axis=1)
        for a, b in EDGES:
            if seen[a] and seen[b]:
                cv2.line(out, tuple(np.round(kp[a]).astype(int)), tuple(np.round(kp[b]).astype(int)), col, thickness,
                         cv2.LINE_AA)
        for j in np.flatnonzero(seen):
            cv2.circle(out, tuple(np.round(kp[j]).astype(int)), thickness + 3, col, -1, cv2.LINE_AA)
            cv2.circle(out, tuple(np.round(kp[j]).astype(int)), thickness + 3, (255, 255, 255), 2, cv2.LINE_AA)
        x0, y0 = np.round(box[:2]).astype(int)
        cv2.putText(out, labels[d], (int(x0) + 8, max(50, int(y0) + 50)), cv2.FONT_HERSHEY_SIMPLEX, 1.6, col, 4,
                    cv2.LINE_AA)
    return out


def draw_stand_in(img: np.ndarray, uv_people, *, thickness: int = 4) -> np.ndarray:
    """``img`` with the stand-in people (each (17, 2) px, NaN where not triangulated) as thin white skeletons."""
    import cv2

    out = img
    for uv in uv_people:
        ok = np.isfinite(uv).all(axis=1)
        for a, b in EDGES:
            if ok[a] and ok[b]:
                cv2.line(out, tuple(np.round(uv[a]).astype(int)), tuple(np.round(uv[b]).astype(int)), (255, 255, 255),
                         thickness, cv2.LINE_AA)
    return out


def small_png(img: np.ndarray, path: Path, width: int) -> int:
    """Write ``img`` scaled to ``width`` px, 5 bits per colour channel, as a PNG -> its size in bytes."""
    import cv2

    scale = width / img.shape[1]
    small = cv2.resize(img, (width, int(round(img.shape[0] * scale))), interpolation=cv2.INTER_AREA)
    small = (small & 0xF8) | 0x04  # 32 levels per channel: compresses ~2x better, invisible at this size
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), small, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise OSError(f"cannot write {path}")
    return path.stat().st_size


def draw_frame(video: Path, camera: str, index: int, out_png: Path, *, pose, stand_in_uv, width: int = 435) -> dict:
    """Annotate frame ``index`` of ``camera``'s ``video`` (module docstring) with the people ``pose`` finds there
    and the stand-in people ``stand_in_uv`` (each (17, 2) px in this camera) -> a summary dict."""
    import cv2

    from freecap_core.pose2d import CameraPose2D

    cam2d = CameraPose2D(camera, pose)
    cap = cv2.VideoCapture(str(video))
    try:
        for i in range(index + 1):  # the tracker sees the frames before, as in freecap up
            ok, img = cap.read()
            if not ok:
                raise ValueError(f"{video}: no frame {index}")
            frame = cam2d.process(img, t=i / 60.0)
    finally:
        cap.release()
    res = cam2d.last_result
    labels = [f"track {int(t)} ({s:.2f})" for t, s in zip(frame.track_ids, res.box_scores)]
    out = draw_stand_in(draw_people(img, res.keypoints, res.scores, res.boxes, labels), stand_in_uv)
    size = small_png(out, out_png, width)
    return {"png": str(out_png), "bytes": size, "people": int(res.num_detections), "stand_in_people": len(stand_in_uv)}


__all__ = ["draw_frame", "draw_people", "draw_stand_in", "small_png"]
