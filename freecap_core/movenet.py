"""MoveNet (Google, Apache-2.0) 2D pose: native decoders of its multi-person and single-person models.

The shipped default 2D model (``freecap_core/models/``, converted by ``training/convert_movenet.py``;
credits in ``models/NOTICE``). Two families, both NHWC int32 RGB 0..255 inputs:

- **multipose** (single-stage, people with boxes): input (1, H, W, 3), H and W dynamic multiples of 32;
  output (1, 6, 56): per person 17 x (y, x, score) then ymin, xmin, ymax, xmax, score, all
  normalised to the input. The image is letter-boxed (resized by ``r = min(W_in / w, H_in / h)``
  with its long side at ``long_side`` px, placed top-left, zero padded to multiples of 32), so an
  input coordinate maps back as ``u = x * W_in / r``.
- **single-person** (top-down on a crop: lightning 192 x 192, thunder 256 x 256): output (1, 1, 17, 3)
  y, x, score normalised to the crop. Each person box becomes a square crop of side
  ``padding * max(w, h)`` about its centre, warped into the model input; back to the image with
  ``u = x * side + c_x - side / 2``.

More than 6 people (the multipose output's limit): when the whole-frame pass returns 6 confident
people (or always with ``tiles="always"``), the frame is also run as ``tile_grid`` overlapping tiles
(``tile_overlap`` of a tile's size shared with each neighbour) and all people are merged by
suppressing a box that overlaps a stronger one by more than ``merge_overlap`` of the smaller box
(a person cut by a tile edge is a part of its whole-frame box). A full frame pass does not tell 6
people from more, so a camera stream keeps a :class:`TileSchedule`: once a tile pass found no one the
frame pass had not, full frames run the tiles again only every ``tile_recheck_frames`` frames (counted,
never timed) until a tile pass finds more; 6 people then cost one frame pass per frame, and a 7th
entering is found within ``tile_recheck_frames`` frames. Then each box is refined top-down
with the single-person model when one is configured (``refine``), its keypoints averaged with the
multipose ones where both found them (``refine_weight``: the two models' frame-to-frame errors are
partly independent, so the average jitters less than either; docs/real-video.md). Where the two disagree by
more than ``refine_agreement`` of the person's size, the crop model has found another body part or a
neighbour in its crop (two people overlapping): the multipose keypoint is kept (:func:`combine_refined`).

Result: :class:`~freecap_core.pose2d.Pose2DResult`, COCO-17 keypoints in image px (pixel centres,
NaN where the score is <= ``min_score``), boxes x0, y0, x1, y1 px.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ModelError, ShapeError
from .model_contract import image_input, load_session, shipped_model
from .pose2d import Pose2DResult, _check_image
from .skeleton import NUM_COCO

MULTIPOSE_SLOTS = 6


@dataclass(frozen=True)
class MoveNetConfig:
    """The MoveNet pipeline. multipose / refine: model paths (None refine = multipose keypoints
    only); long_side: multipose input long side, px (a multiple of 32; 256 documented, larger finds
    smaller people at more cost); person_score: people below are dropped; min_score: keypoints at
    or below are missing; tiles: "auto" (when the frame pass is full), "always" or "never";
    tile_trigger: "auto" tiles when all 6 slots of the frame pass score at least this;
    tile_grid (columns, rows) for the frame's orientation (a portrait frame swaps them);
    tile_overlap: fraction of a tile shared with a neighbour; merge_overlap: intersection over the
    smaller box above which the weaker box is a duplicate; padding: refine crop side / box side;
    max_persons caps the people of one frame; refine_weight: a refined keypoint is
    ``refine_weight * refined + (1 - refine_weight) * multipose`` where both models found it (1: the refined
    one alone; the two models' frame-to-frame errors are partly independent, so their average jitters less
    than either); refine_agreement: a refined keypoint farther than this fraction of the person's size (the
    diagonal of its multipose keypoints' box) from the multipose one is taken for another body part or person
    and the multipose keypoint is kept (0.1: on one person alone 99 % of the two models' keypoints agree within
    0.08-0.09, median 0.02; two overlapping people push 2-7 % of them past it, where the crop model is the
    worse of the two 65-82 % of the time; lower: more keypoints fall back to multipose; 0 or below: no check);
    tile_recheck_frames: with a :class:`TileSchedule`, the frames
    between tile passes while they find no one more (1: every full frame; raise: cheaper for crowds of exactly
    6, slower to notice a 7th); threads / providers: onnxruntime's."""

    multipose: str | None = None
    refine: str | None = "movenet-lightning"
    long_side: int = 256
    person_score: float = 0.2
    min_score: float = 0.1
    tiles: str = "auto"
    tile_trigger: float = 0.1
    tile_grid: tuple[int, int] = (2, 2)
    tile_overlap: float = 0.25
    merge_overlap: float = 0.6
    padding: float = 1.25
    max_persons: int = 32
    tile_recheck_frames: int = 30
    refine_weight: float = 0.5
    refine_agreement: float = 0.1
    intra_op_threads: int = 1
    inter_op_threads: int = 1
    providers: tuple[str, ...] = ("CPUExecutionProvider",)

    def __post_init__(self):
        if self.long_side % 32 or not 64 <= self.long_side <= 2048:
            raise ShapeError(f"movenet: long_side must be a multiple of 32 in 64..2048, got {self.long_side}")
        if self.tiles not in ("auto", "always", "never"):
            raise ShapeError(f"movenet: tiles must be 'auto', 'always' or 'never', got {self.tiles!r}")
        if not (0 <= self.person_score < 1 and 0 <= self.min_score < 1 and 0 <= self.tile_overlap < 0.9):
            raise ShapeError("movenet: person_score, min_score in [0, 1), tile_overlap in [0, 0.9)")
        if not 0.0 <= self.refine_weight <= 1.0:
            raise ShapeError(f"movenet: refine_weight must lie in [0, 1], got {self.refine_weight}")
        if self.tile_recheck_frames < 1:
            raise ShapeError(f"movenet: tile_recheck_frames must be >= 1, got {self.tile_recheck_frames}")
        if not 1.0 <= self.padding <= 3.0:
            raise ShapeError(f"movenet: padding must lie in [1, 3], got {self.padding}")


def _resolve(path_or_name: str) -> str:
    return shipped_model(path_or_name) if not str(path_or_name).endswith(".onnx") else str(path_or_name)


def letterbox_size(w: int, h: int, long_side: int) -> tuple[float, int, int]:
    """Scale ``r`` and the padded input (W_in, H_in), multiples of 32, of a w x h image.

    >>> letterbox_size(1088, 1920, 256)
    (0.13333333333333333, 160, 256)
    """
    r = long_side / max(w, h)
    return r, int(np.ceil(w * r / 32) * 32), int(np.ceil(h * r / 32) * 32)


def decode_multipose(out: np.ndarray, *, scale: float, input_wh: tuple[int, int], offset=(0.0, 0.0),
                     person_score: float = 0.0, min_score: float = 0.0):
    """(1, N, 56) multipose output -> keypoints (D, 17, 2) px, scores (D, 17), boxes (D, 4) px, box scores (D,).

    Coordinates normalised to the input (W_in, H_in) -> image px ``u = x * W_in / scale_u - 0.5 + offset_u``
    (pixel centres); ``scale`` is r or (r_u, r_v). People scoring below ``person_score`` are dropped.

    >>> o = np.zeros((1, 1, 56), np.float32); o[0, 0, 0:3] = (0.5, 0.25, 0.9); o[0, 0, 51:56] = (0.1, 0.2, 0.9, 0.3, 0.8)
    >>> kp, sc, bx, bs = decode_multipose(o, scale=0.5, input_wh=(64, 32))
    >>> kp[0, 0].tolist(), bx[0].round(1).tolist(), float(bs[0])
    ([31.5, 31.5], [25.1, 5.9, 37.9, 57.1], 0.800000011920929)
    """
    o = np.asarray(out, np.float64)
    if o.ndim != 3 or o.shape[0] != 1 or o.shape[2] != 56:
        raise ModelError(f"movenet multipose: output shape {o.shape}; expected (1, N, 56)")
    o = o[0]
    o = o[np.isfinite(o).all(axis=1) & (o[:, 55] >= person_score)]
    W, H = input_wh
    ru, rv = (scale, scale) if np.isscalar(scale) else scale
    fu, fv = W / ru, H / rv
    kyx = o[:, :51].reshape(-1, NUM_COCO, 3)
    kp = np.stack([kyx[..., 1] * fu - 0.5, kyx[..., 0] * fv - 0.5], axis=-1) + np.asarray(offset)
    sc = np.clip(kyx[..., 2], 0.0, 1.0)
    miss = sc <= min_score
    kp[miss] = np.nan
    sc = np.where(miss, 0.0, sc)
    b = o[:, 51:55]
    boxes = np.stack([b[:, 1] * fu, b[:, 0] * fv, b[:, 3] * fu, b[:, 2] * fv], axis=1) - 0.5
    boxes = boxes + np.tile(np.asarray(offset, np.float64), 2)
    return kp, sc, boxes, np.clip(o[:, 55], 0.0, 1.0)


def decode_single(out: np.ndarray, *, center: np.ndarray, side: np.ndarray, min_score: float = 0.0):
    """(D, 1, 17, 3) single-person outputs on square crops (centre (D, 2) px, side (D,) px) ->
    keypoints (D, 17, 2) px and scores (D, 17).

    >>> o = np.zeros((1, 1, 17, 3)); o[0, 0, :, :] = (0.25, 0.75, 0.5)
    >>> kp, sc = decode_single(o, center=np.array([[100., 50.]]), side=np.array([40.]))
    >>> kp[0, 0].tolist(), float(sc[0, 0])
    ([110.0, 40.0], 0.5)
    """
    o = np.asarray(out, np.float64)
    if o.ndim != 4 or o.shape[1:] != (1, NUM_COCO, 3):
        raise ModelError(f"movenet single-person: output shape {o.shape}; expected (N, 1, 17, 3)")
    o = o[:, 0]
    s = np.asarray(side, np.float64)[:, None]
    c = np.asarray(center, np.float64)
    kp = np.stack([o[..., 1] * s + (c[:, :1] - s / 2), o[..., 0] * s + (c[:, 1:] - s / 2)], axis=-1)
    sc = np.clip(o[..., 2], 0.0, 1.0)
    miss = ~(sc > min_score)
    kp[miss] = np.nan
    return kp, np.where(miss, 0.0, sc)


def combine_refined(kp: np.ndarray, sc: np.ndarray, rk: np.ndarray, rs: np.ndarray, *, weight: float,
                    agreement: float) -> tuple[np.ndarray, np.ndarray]:
    """The multipose keypoints ``kp`` (D, 17, 2) px, scores ``sc`` (D, 17) and the single-person refinement of each
    person ``rk``, ``rs`` (same shapes) -> the keypoints and scores kept (new arrays).

    A refinement whose mean score is below half the multipose one lost the person: its multipose keypoints are
    kept. Otherwise each keypoint is ``weight * refined + (1 - weight) * multipose`` where both models found it
    (the refined one where only it did), except where the two are farther apart than ``agreement`` x the
    person's size (the diagonal of the box of its multipose keypoints): there the crop model found another body
    part or a neighbour caught in its crop, and the multipose keypoint (and score) is kept.

    >>> kp = np.zeros((1, 17, 2)); kp[0, :, 0] = np.arange(17) * 10.0   # a person 160 px wide
    >>> rk = kp + 4.0; rk[0, 3] = (300.0, 0.0)                           # joint 3 jumps 270 px away
    >>> out, _ = combine_refined(kp, np.ones((1, 17)), rk, np.ones((1, 17)), weight=0.5, agreement=0.1)
    >>> out[0, 2].tolist(), out[0, 3].tolist()
    ([22.0, 2.0], [30.0, 0.0])
    """
    kp, sc = np.array(kp, np.float64), np.array(sc, np.float64)
    rk, rs = np.array(rk, np.float64), np.array(rs, np.float64)
    if len(kp) == 0:
        return kp, sc
    better = rs.mean(axis=1) >= 0.5 * sc.mean(axis=1)  # a refinement that lost the person keeps multipose's
    found = np.isfinite(kp).all(axis=2)
    both = np.isfinite(rk).all(axis=2) & found
    if agreement > 0:
        lo = np.where(found[..., None], kp, np.inf).min(axis=1)
        hi = np.where(found[..., None], kp, -np.inf).max(axis=1)
        size = np.where(found.sum(axis=1) >= 2, np.linalg.norm(hi - lo, axis=1), np.inf)  # (D,) px
        gap = np.linalg.norm(np.where(both[..., None], rk - kp, 0.0), axis=2)
        far = both & (gap > agreement * size[:, None])
        rk[far], rs[far] = kp[far], sc[far]
    rk = np.where(both[..., None], weight * rk + (1 - weight) * kp, rk)
    rs = np.where(both, weight * rs + (1 - weight) * sc, rs)
    kp[better], sc[better] = rk[better], rs[better]
    return kp, sc


def merge_people(boxes: np.ndarray, scores: np.ndarray, overlap: float) -> np.ndarray:
    """Indices kept (strongest first): a box whose intersection with a stronger kept box exceeds
    ``overlap`` of the smaller of the two areas is a duplicate (or a tile-cut part) and is dropped.

    The pairwise intersections come as one (D, D) array; the greedy pass over it is the one of
    :func:`~freecap_core.pose2d.nms` (a box is dropped only by a stronger box that is itself kept).

    >>> merge_people(np.array([[0, 0, 10, 10], [1, 1, 9, 9], [20, 0, 30, 10.]]), np.array([0.5, 0.9, 0.4]), 0.6).tolist()
    [1, 2]
    """
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    order = np.argsort(-np.asarray(scores), kind="stable")
    b = b[order]
    area = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    iw = np.minimum(b[:, None, 2], b[None, :, 2]) - np.maximum(b[:, None, 0], b[None, :, 0])
    ih = np.minimum(b[:, None, 3], b[None, :, 3]) - np.maximum(b[:, None, 1], b[None, :, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    dup = inter > overlap * np.maximum(np.minimum(area[:, None], area[None, :]), 1e-9)
    alive = np.ones(len(b), bool)
    for i in range(len(b)):  # greedy: i (if still alive) removes the weaker boxes it covers
        if alive[i]:
            alive[i + 1:] &= ~dup[i, i + 1:]
    return order[alive].astype(np.int64)


class TileSchedule:
    """One camera stream's tiling state for ``tiles="auto"``: whether a full frame pass runs the tiles.

    Tiles run on a full frame when no tile pass has run yet, when the last one found people the frame pass
    had not (``crowded``: more than 6 in view), or when ``recheck_frames`` frames have passed since it. Counts
    frames, never time, so a stream's results are repeatable.
    """

    def __init__(self, recheck_frames: int = 30):
        self.recheck_frames = int(recheck_frames)
        self.frames_since: int | None = None  # frames since the last tile pass (None: none yet)
        self.crowded = False

    def wants_tiles(self, full: bool) -> bool:
        """Called once per frame with whether its frame pass is full -> run the tiles on it?"""
        if self.frames_since is not None:
            self.frames_since += 1
        if not full:
            return False
        return self.crowded or self.frames_since is None or self.frames_since >= self.recheck_frames

    def tiled(self, found_more: bool) -> None:
        """A tile pass ran; ``found_more``: it found people the frame pass had not."""
        self.frames_since = 0
        self.crowded = bool(found_more)


def tile_windows(w: int, h: int, grid: tuple[int, int], overlap: float) -> list[tuple[int, int, int, int]]:
    """Overlapping tiles x0, y0, x1, y1 px covering a w x h frame; ``grid`` (columns, rows) for a
    landscape frame, swapped for a portrait one.

    >>> tile_windows(100, 60, (2, 1), 0.2)
    [(0, 0, 56, 60), (44, 0, 100, 60)]
    """
    cols, rows = grid if w >= h else grid[::-1]
    out = []
    for gy in range(rows):
        for gx in range(cols):
            tw = w / (cols - (cols - 1) * overlap) if cols > 1 else w
            th = h / (rows - (rows - 1) * overlap) if rows > 1 else h
            x0 = gx * tw * (1 - overlap)
            y0 = gy * th * (1 - overlap)
            out.append((int(round(x0)), int(round(y0)), int(round(min(w, x0 + tw))), int(round(min(h, y0 + th)))))
    return out


class MoveNetPose:
    """MoveNet multipose (+ optional single-person refinement) -> :class:`Pose2DResult` per image.

    ``process(image_bgr, schedule=None)`` like :class:`~freecap_core.pose2d.TopDownPose` (so
    :class:`~freecap_core.pose2d.CameraPose2D` takes either); holds no per-call state: a camera stream's
    tiling state is its :class:`TileSchedule` (``tile_schedule()``; without one a full frame always tiles).
    """

    def __init__(self, config: MoveNetConfig | None = None):
        self.config = cfg = config or MoveNetConfig()
        kw = dict(intra_op_threads=cfg.intra_op_threads, inter_op_threads=cfg.inter_op_threads, providers=cfg.providers)
        self.multipose_path = _resolve(cfg.multipose or "movenet-multipose")
        self._mp = load_session("movenet multipose", self.multipose_path, **kw)
        self._mp_in = image_input("movenet multipose", self.multipose_path, self._mp, layouts=("NHWC",),
                                  dtypes=(np.int32, np.float32))
        outs = self._mp.get_outputs()
        if len(outs) != 1 or len(outs[0].shape) != 3 or outs[0].shape[-1] != 56:
            raise ModelError(f"movenet multipose: {self.multipose_path!r} outputs "
                             f"{[(o.name, o.shape) for o in outs]}; expected one (1, N, 56) tensor (MoveNet multipose)")
        self.refine_path = None if cfg.refine is None else _resolve(cfg.refine)
        self._sp = self._sp_in = None
        if self.refine_path is not None:
            self._sp = load_session("movenet single-person", self.refine_path, **kw)
            self._sp_in = image_input("movenet single-person", self.refine_path, self._sp, layouts=("NHWC",),
                                      dtypes=(np.int32, np.float32))
            so = self._sp.get_outputs()
            if (len(so) != 1 or len(so[0].shape) != 4 or list(so[0].shape[1:]) != [1, NUM_COCO, 3]
                    or self._sp_in.height is None or self._sp_in.width is None):
                raise ModelError(f"movenet single-person: {self.refine_path!r} input {self._sp.get_inputs()[0].shape}, "
                                 f"outputs {[(o.name, o.shape) for o in so]}; expected a static (1, S, S, 3) input and "
                                 "one (1, 1, 17, 3) output (MoveNet lightning / thunder)")

    # ------------------------------------------------------------------ multipose
    def _multipose(self, img: np.ndarray, offset=(0, 0), person_score: float | None = None):
        h, w = img.shape[:2]
        r, W, H = letterbox_size(w, h, self.config.long_side)
        nw, nh = max(1, min(W, int(round(w * r)))), max(1, min(H, int(round(h * r))))
        x = np.zeros((1, H, W, 3), dtype=self._mp_in.dtype)
        x[0, :nh, :nw] = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)[:, :, ::-1]
        (out,) = self._mp.run(None, {self._mp_in.name: x})
        return decode_multipose(out, scale=(nw / w, nh / h), input_wh=(W, H), offset=offset,
                                person_score=self.config.person_score if person_score is None else person_score,
                                min_score=self.config.min_score)

    def tile_schedule(self) -> TileSchedule:
        """A new camera stream's tiling state (one per camera: the model itself is shared)."""
        return TileSchedule(self.config.tile_recheck_frames)

    def detect(self, image_bgr: np.ndarray, timings: dict | None = None, schedule: TileSchedule | None = None):
        """People (keypoints (D, 17, 2) px, scores (D, 17), boxes (D, 4) px, box scores (D,)) of the
        multipose model on the frame and, when it is full (or ``tiles="always"``), on tiles (with a
        ``schedule``: when it says so)."""
        img = _check_image(image_bgr)
        cfg = self.config
        t0 = time.perf_counter()
        first = self._multipose(img, person_score=min(cfg.tile_trigger, cfg.person_score))
        full = int(np.sum(first[3] >= cfg.tile_trigger)) >= MULTIPOSE_SLOTS
        keep = first[3] >= cfg.person_score
        parts = [tuple(a[keep] for a in first)]
        n_tiles = 0
        auto = full if schedule is None else schedule.wants_tiles(full)
        if cfg.tiles == "always" or (cfg.tiles == "auto" and auto):
            h, w = img.shape[:2]
            for x0, y0, x1, y1 in tile_windows(w, h, cfg.tile_grid, cfg.tile_overlap):
                parts.append(self._multipose(img[y0:y1, x0:x1], offset=(x0, y0)))
                n_tiles += 1
        kp, sc, bx, bs = (np.concatenate([p[i] for p in parts]) for i in range(4))
        if n_tiles:
            k = merge_people(bx, bs, cfg.merge_overlap)
            if schedule is not None:
                schedule.tiled(found_more=len(k) > int(keep.sum()))  # more people than the frame pass
            kp, sc, bx, bs = kp[k], sc[k], bx[k], bs[k]
        k = np.argsort(-bs, kind="stable")[: cfg.max_persons]
        if timings is not None:
            timings.update(detector_run=1e3 * (time.perf_counter() - t0), tiles=n_tiles)
        return kp[k], sc[k], bx[k], bs[k]

    # ------------------------------------------------------------------ refinement
    def refine(self, image_bgr: np.ndarray, boxes: np.ndarray, timings: dict | None = None):
        """Single-person keypoints (D, 17, 2) px and scores (D, 17) on square crops of the boxes (D, 4) px."""
        img = _check_image(image_bgr)
        b = np.asarray(boxes, np.float64).reshape(-1, 4)
        t0 = time.perf_counter()
        if len(b) == 0 or self._sp is None:
            return np.zeros((0, NUM_COCO, 2)), np.zeros((0, NUM_COCO))
        S = self._sp_in.width
        center = 0.5 * (b[:, :2] + b[:, 2:])
        side = np.maximum(self.config.padding * np.max(b[:, 2:] - b[:, :2], axis=1), 8.0)
        outs = []
        for c, s in zip(center, side):
            k = S / s  # crop px per image px; u_crop = (u - c + s / 2) * k - 0.5 (pixel centres)
            A = np.array([[k, 0.0, (s / 2 - c[0]) * k - 0.5], [0.0, k, (s / 2 - c[1]) * k - 0.5]])
            crop = cv2.warpAffine(img, A, (S, S), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            x = crop[None, :, :, ::-1].astype(self._sp_in.dtype)
            outs.append(self._sp.run(None, {self._sp_in.name: x})[0])
        kp, sc = decode_single(np.concatenate(outs), center=center, side=side, min_score=self.config.min_score)
        if timings is not None:
            timings.update(pose_run=1e3 * (time.perf_counter() - t0))
        return kp, sc

    def process(self, image_bgr: np.ndarray, schedule: TileSchedule | None = None) -> Pose2DResult:
        """People of one (h, w, 3) uint8 BGR image (``schedule``: its camera stream's tiling state)."""
        timings: dict = {}
        kp, sc, boxes, bs = self.detect(image_bgr, timings, schedule)
        if self._sp is not None and len(boxes):
            rk, rs = self.refine(image_bgr, _keypoint_boxes(kp, boxes), timings)
            kp, sc = combine_refined(kp, sc, rk, rs, weight=self.config.refine_weight,
                                     agreement=self.config.refine_agreement)
        else:
            timings.update(pose_run=0.0)
        return Pose2DResult(keypoints=kp, scores=sc, boxes=boxes, box_scores=bs, timings_ms=timings)


def _keypoint_boxes(kp: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """The union of each person's box and its found keypoints' extent, px."""
    out = boxes.copy()
    for i, k in enumerate(kp):
        ok = np.isfinite(k).all(axis=1)
        if ok.sum() >= 2:
            out[i, :2] = np.minimum(out[i, :2], k[ok].min(axis=0))
            out[i, 2:] = np.maximum(out[i, 2:], k[ok].max(axis=0))
    return out


__all__ = ["MULTIPOSE_SLOTS", "MoveNetConfig", "MoveNetPose", "TileSchedule", "combine_refined", "decode_multipose", "decode_single", "letterbox_size",
           "merge_people", "tile_windows"]
