"""Top-down 2D multi-person pose from ONNX models: person detector -> crops -> RTMPose (SimCC).

The pipeline (what the camera ingestor runs on every BGR image of a real camera):

1. **Detector** (YOLOX / RTMDet exported "end2end" with NMS, e.g. by mmdeploy): the image is
   letter-boxed into the model's input (resized by ``r = min(W_in / w, H_in / h)``, placed at the
   top-left, padded with ``pad_value``), normalised ``(pixel - mean) / std`` per channel, and run.
   Outputs ``dets`` (1, N, 5) ``x0, y0, x1, y1, score`` in model-input pixels and optionally
   ``labels`` (1, N) class ids; boxes are divided by ``r`` back to image pixels, filtered by class
   and score and de-duplicated by NMS.
2. **Crops**: each box becomes a centre ``c`` and a size ``s = 1.25 * (w, h)`` (mmpose's
   ``bbox_xyxy2cs`` padding), widened to the pose model's aspect ratio, and warped with one affine
   map ``u_crop = (u - c_x) * W / s_x + W / 2`` (same for v) into the model's input size
   (W, H), then normalised. All crops of a frame go through the pose model as **one batch**
   (one at a time only when the model's batch axis is fixed to 1).
3. **SimCC decoding**: ``simcc_x`` (D, 17, W * k) and ``simcc_y`` (D, 17, H * k), with the split
   ratio k (2.0 for RTMPose): a keypoint's crop coordinate is ``argmax / k``, its score the smaller
   of the two maxima (mmpose's ``get_simcc_maximum``), clipped to [0, 1]; the crop coordinate
   maps back with the inverse affine ``u = u_crop * s_x / W + c_x - s_x / 2``.

Result: COCO-17 keypoints (D, 17, 2) in image pixels (u right, v down, (0, 0) the centre of the
top-left pixel; NaN where not found), scores (D, 17) in [0, 1] (0 where not found), boxes
(D, 4) x0, y0, x1, y1 px and box scores (D,). See ``docs/cameras.md``.

Model files come from local paths; a missing, corrupt or wrongly shaped model raises
:class:`~freecap_core.errors.ModelError` naming the file and what to do.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from .errors import ModelError, ShapeError
from .model_contract import image_input, load_session, to_model_input
from .skeleton import NUM_COCO

#: ImageNet mean / std in RGB order (mmpose / mmdet defaults for RTMPose and RTMDet).
IMAGENET_MEAN_RGB = (123.675, 116.28, 103.53)
IMAGENET_STD_RGB = (58.395, 57.12, 57.375)


@dataclass(frozen=True)
class DetectorConfig:
    """Person detector ONNX model.

    path: local .onnx file. input_size (width, height) px, used when the model's input shape is
    dynamic (a static shape in the file wins). mean / std per channel in the model's channel order
    (after the optional BGR->RGB swap); ``None`` means raw 0..255 pixels (YOLOX from mmdeploy).
    pad_value: letter-box fill (114 as in YOLOX / RTMDet). person_class: the class id kept when the
    model outputs labels. score_threshold in [0, 1]; nms_iou: IoU above which the weaker of two
    boxes is dropped; max_persons caps the detections of one frame (highest scores kept).
    """

    path: str
    input_size: tuple[int, int] = (640, 640)
    mean: tuple[float, float, float] | None = (103.53, 116.28, 123.675)
    std: tuple[float, float, float] | None = (57.375, 57.12, 58.395)
    to_rgb: bool = False
    pad_value: float = 114.0
    person_class: int = 0
    score_threshold: float = 0.5
    nms_iou: float = 0.65
    max_persons: int = 32

    @classmethod
    def preset(cls, family: str, path: str, input_size: tuple[int, int] | None = None, **kw) -> DetectorConfig:
        """Normalisation of the published families: ``"rtmdet"`` (BGR mean/std, 640x640 or 320x320
        for nano) or ``"yolox"`` (raw 0..255 BGR pixels, 640x640). Other fields via ``kw``."""
        fam = family.lower()
        if fam == "rtmdet":
            base = dict(mean=(103.53, 116.28, 123.675), std=(57.375, 57.12, 58.395), to_rgb=False)
        elif fam == "yolox":
            base = dict(mean=None, std=None, to_rgb=False)
        else:
            raise ShapeError(f"detector: unknown family {family!r}; 'rtmdet' or 'yolox' (or set mean/std yourself)")
        if input_size is not None:
            base["input_size"] = tuple(input_size)
        return cls(path=path, **{**base, **kw})

    def __post_init__(self):
        _check_common("detector", self.input_size, self.mean, self.std)
        if not 0.0 <= self.score_threshold <= 1.0:
            raise ShapeError(f"detector: score_threshold must lie in [0, 1], got {self.score_threshold}")
        if not 0.0 < self.nms_iou <= 1.0:
            raise ShapeError(f"detector: nms_iou must lie in (0, 1], got {self.nms_iou}")
        if not 1 <= self.max_persons <= 256:
            raise ShapeError(f"detector: max_persons must be 1..256, got {self.max_persons}")


@dataclass(frozen=True)
class PoseModelConfig:
    """RTMPose-style top-down ONNX model with SimCC outputs ``simcc_x``, ``simcc_y``.

    input_size (width, height) px (RTMPose body: 192 x 256), used when the file's shape is
    dynamic. padding: box enlargement before cropping (1.25). split_ratio: SimCC bins per pixel
    (2.0). mean / std per channel after the optional BGR->RGB swap (RTMPose: ImageNet RGB).
    min_score: keypoints whose score is <= this are reported missing (NaN, score 0).
    """

    path: str
    input_size: tuple[int, int] = (192, 256)
    mean: tuple[float, float, float] | None = IMAGENET_MEAN_RGB
    std: tuple[float, float, float] | None = IMAGENET_STD_RGB
    to_rgb: bool = True
    padding: float = 1.25
    split_ratio: float = 2.0
    min_score: float = 0.0

    def __post_init__(self):
        _check_common("pose model", self.input_size, self.mean, self.std)
        if not (np.isfinite(self.padding) and 1.0 <= self.padding <= 4.0):
            raise ShapeError(f"pose model: padding must lie in [1, 4], got {self.padding}")
        if not (np.isfinite(self.split_ratio) and self.split_ratio > 0):
            raise ShapeError(f"pose model: split_ratio must be > 0, got {self.split_ratio}")
        if not 0.0 <= self.min_score < 1.0:
            raise ShapeError(f"pose model: min_score must lie in [0, 1), got {self.min_score}")


@dataclass(frozen=True)
class Pose2DConfig:
    """The whole top-down pipeline: both models and the onnxruntime session options.

    intra_op_threads / inter_op_threads: onnxruntime thread pools (0 = onnxruntime's default,
    all cores); providers: onnxruntime execution providers in order of preference.
    """

    detector: DetectorConfig
    pose: PoseModelConfig
    intra_op_threads: int = 1
    inter_op_threads: int = 1
    providers: tuple[str, ...] = ("CPUExecutionProvider",)

    def __post_init__(self):
        for name in ("intra_op_threads", "inter_op_threads"):
            v = getattr(self, name)
            if not isinstance(v, int) or not 0 <= v <= 256:
                raise ShapeError(f"{name}: must be an integer 0..256 (0 = onnxruntime default), got {v!r}")


@dataclass(frozen=True)
class Pose2DResult:
    """People in one image.

    keypoints (D, 17, 2) float64 px COCO-17 in image pixels (NaN where not found); scores (D, 17)
    in [0, 1]; boxes (D, 4) x0, y0, x1, y1 px; box_scores (D,) in [0, 1]; timings_ms: wall time
    of each stage of the call that made it (detector_pre, detector_run, detector_post, crop,
    pose_run, decode).
    """

    keypoints: np.ndarray
    scores: np.ndarray
    boxes: np.ndarray
    box_scores: np.ndarray
    timings_ms: dict = field(default_factory=dict)

    @property
    def num_detections(self) -> int:
        return len(self.keypoints)


def _check_common(what, input_size, mean, std):
    try:
        w, h = (int(v) for v in input_size)
    except (TypeError, ValueError):
        raise ShapeError(f"{what}: input_size must be (width, height), got {input_size!r}") from None
    if not (8 <= w <= 4096 and 8 <= h <= 4096):
        raise ShapeError(f"{what}: input_size {w}x{h} is not plausible")
    if (mean is None) != (std is None):
        raise ShapeError(f"{what}: give both mean and std, or neither")
    if mean is not None and (len(mean) != 3 or len(std) != 3 or min(std) <= 0):
        raise ShapeError(f"{what}: mean and std need 3 values each and std > 0, got {mean}, {std}")


# --------------------------------------------------------------------------- geometry helpers
def boxes_to_center_scale(boxes: np.ndarray, *, padding: float, aspect_wh: float) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (D, 4) x0, y0, x1, y1 px -> centres (D, 2) px and crop sizes (D, 2) px.

    The size is ``padding * (w, h)``, then widened on one axis so that ``width / height ==
    aspect_wh`` (the pose model's input aspect): the person is never squashed.

    >>> c, s = boxes_to_center_scale(np.array([[100., 40., 124., 72.]]), padding=1.25, aspect_wh=0.75)
    >>> c.tolist(), s.tolist()
    ([[112.0, 56.0]], [[30.0, 40.0]])
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    center = 0.5 * (b[:, :2] + b[:, 2:])
    size = padding * (b[:, 2:] - b[:, :2])
    w, h = size[:, 0], size[:, 1]
    wide = w > h * aspect_wh
    size = np.stack([np.where(wide, w, h * aspect_wh), np.where(wide, w / aspect_wh, h)], axis=1)
    return center, np.maximum(size, 1e-6)


def crop_affines(center: np.ndarray, scale: np.ndarray, input_wh: tuple[int, int]) -> np.ndarray:
    """Affine maps image px -> crop px, (D, 2, 3): ``u_crop = (u - c) * W / s + W / 2``."""
    W, H = input_wh
    k = np.array([W, H], dtype=np.float64) / scale  # (D, 2) crop px per image px
    A = np.zeros((len(center), 2, 3))
    A[:, 0, 0] = k[:, 0]
    A[:, 1, 1] = k[:, 1]
    A[:, :, 2] = 0.5 * np.array([W, H]) - center * k
    return A


def decode_simcc(
    simcc_x: np.ndarray,
    simcc_y: np.ndarray,
    *,
    split_ratio: float,
    center: np.ndarray,
    scale: np.ndarray,
    input_wh: tuple[int, int],
    min_score: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """SimCC outputs -> keypoints (D, K, 2) image px and scores (D, K) in [0, 1].

    simcc_x (D, K, Wk), simcc_y (D, K, Hk); a keypoint's crop coordinate is ``argmax / split_ratio``
    and its score ``min(max_x, max_y)`` clipped to [0, 1]; keypoints scoring <= ``min_score`` are
    NaN with score 0. ``center`` / ``scale`` (D, 2) px are the crops' (:func:`boxes_to_center_scale`).

    >>> sx = np.zeros((1, 1, 60)); sx[0, 0, 27] = 0.8       # bin 27 -> crop x 13.5
    >>> sy = np.zeros((1, 1, 80)); sy[0, 0, 40] = 0.9       # bin 40 -> crop y 20
    >>> kp, sc = decode_simcc(sx, sy, split_ratio=2.0, center=np.array([[112., 56.]]),
    ...                       scale=np.array([[30., 40.]]), input_wh=(30, 40))
    >>> kp.tolist(), np.round(sc, 6).tolist()
    ([[[110.5, 56.0]]], [[0.8]])
    """
    sx = np.asarray(simcc_x, dtype=np.float32)
    sy = np.asarray(simcc_y, dtype=np.float32)
    if sx.ndim != 3 or sy.ndim != 3 or sx.shape[:2] != sy.shape[:2]:
        raise ShapeError(f"simcc: expected (D, K, bins) x and y with equal D, K; got {sx.shape} and {sy.shape}")
    d = sx.shape[0]
    if center.shape != (d, 2) or scale.shape != (d, 2):
        raise ShapeError(f"simcc: {d} crops but center {center.shape}, scale {scale.shape}")
    ix = np.argmax(sx, axis=2)
    iy = np.argmax(sy, axis=2)
    vx = np.take_along_axis(sx, ix[..., None], axis=2)[..., 0]
    vy = np.take_along_axis(sy, iy[..., None], axis=2)[..., 0]
    vals = np.minimum(vx, vy).astype(np.float64)
    crop_xy = np.stack([ix, iy], axis=-1).astype(np.float64) / split_ratio  # (D, K, 2) crop px
    W, H = input_wh
    s = scale[:, None, :]
    kp = crop_xy * s / np.array([W, H], dtype=np.float64) + center[:, None, :] - 0.5 * s
    missing = ~(vals > min_score) | ~np.isfinite(vals)
    kp[missing] = np.nan
    scores = np.where(missing, 0.0, np.clip(vals, 0.0, 1.0))
    return kp, scores


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression; returns kept indices (highest score first).

    boxes (N, 4) x0, y0, x1, y1 px; scores (N,). The IoU matrix is computed once (N <= a few
    hundred after score filtering); the greedy pass is a loop over kept boxes only.
    """
    n = len(boxes)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-scores, kind="stable")
    b = boxes[order]
    area = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    lt = np.maximum(b[:, None, :2], b[None, :, :2])
    rb = np.minimum(b[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    iou = inter / np.maximum(area[:, None] + area[None, :] - inter, 1e-12)
    alive = np.ones(n, dtype=bool)
    keep = []
    for i in range(n):
        if not alive[i]:
            continue
        keep.append(i)
        alive &= iou[i] <= iou_threshold
        alive[i] = False
    return order[np.array(keep, dtype=np.int64)]


def _normalise(img: np.ndarray, mean, std, to_rgb: bool) -> np.ndarray:
    """(..., H, W, 3) BGR pixels -> (..., 3, H, W) float32 ``(pixel - mean) / std``.

    Channel order of the output is RGB when ``to_rgb`` else BGR; mean / std are in that order.
    One channel plane at a time (10x faster than a float copy + moveaxis on 640x640).
    """
    out = np.empty(img.shape[:-3] + (3,) + img.shape[-3:-1], dtype=np.float32)
    for c in range(3):
        plane = out[..., c, :, :]
        plane[...] = img[..., 2 - c if to_rgb else c]
        if mean is not None:
            plane -= np.float32(mean[c])
            plane *= np.float32(1.0 / std[c])
    return out


# --------------------------------------------------------------------------- sessions
def _open(what: str, path: str, cfg: Pose2DConfig, norm_mean):
    """Session + checked image-input contract; an integer input takes raw pixels only."""
    sess = load_session(what, path, intra_op_threads=cfg.intra_op_threads, inter_op_threads=cfg.inter_op_threads,
                        providers=cfg.providers)
    spec = image_input(what, path, sess)
    if spec.is_integer and norm_mean is not None:
        raise ModelError(f"{what}: {path!r} takes {spec.dtype.__name__} pixels, so it cannot take a mean / std "
                         "normalised input; set mean=None, std=None")
    return sess, spec


class TopDownPose:
    """Detector + RTMPose ONNX sessions and the pre/post-processing around them.

    >>> # pose = TopDownPose(Pose2DConfig(DetectorConfig("rtmdet-m.onnx"), PoseModelConfig("rtmpose-m.onnx")))
    >>> # res = pose.process(image_bgr)            # res.keypoints (D, 17, 2) px, res.scores (D, 17)

    Holds no per-call state, so one instance (one copy of the models) can serve several camera
    threads at once (onnxruntime sessions are thread-safe); :class:`CameraPose2D` is per camera.
    """

    def __init__(self, config: Pose2DConfig):
        self.config = config
        dc, pc = config.detector, config.pose
        self._det, self._det_spec = _open("detector", dc.path, config, dc.mean)
        self._pose, self._pose_spec = _open("pose model", pc.path, config, pc.mean)
        # detector signature
        self._det_in = self._det_spec.name
        h, w = self._det_spec.height, self._det_spec.width
        self.detector_input_wh = (w or int(dc.input_size[0]), h or int(dc.input_size[1]))
        douts = {o.name: o for o in self._det.get_outputs()}
        self._det_dets = "dets" if "dets" in douts else self._det.get_outputs()[0].name
        self._det_labels = "labels" if "labels" in douts else None
        if len(self._det.get_outputs()) > 1 and self._det_labels is None:
            self._det_labels = self._det.get_outputs()[1].name
        # pose signature
        self._pose_in = self._pose_spec.name
        batch, h, w = self._pose_spec.batch, self._pose_spec.height, self._pose_spec.width
        self.pose_input_wh = (w or int(pc.input_size[0]), h or int(pc.input_size[1]))
        self._pose_batch1 = batch == 1
        pouts = {o.name: o for o in self._pose.get_outputs()}
        if "simcc_x" in pouts and "simcc_y" in pouts:
            self._pose_outs = ["simcc_x", "simcc_y"]
        else:
            self._pose_outs = list(pouts)
        shapes = [list(pouts[n].shape) for n in self._pose_outs]
        if len(shapes) != 2 or any(
            len(s) != 3 or (isinstance(s[1], int) and s[1] != NUM_COCO) for s in shapes
        ):
            raise ModelError(
                f"pose model: {pc.path!r} outputs {[(n, pouts[n].shape) for n in pouts]}; expected the RTMPose "
                "SimCC outputs 'simcc_x' (N, 17, W*k) and 'simcc_y' (N, 17, H*k) of a COCO-17 model"
            )

    # ------------------------------------------------------------------ detector
    def detect(self, image_bgr: np.ndarray, timings: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        """People boxes (D, 4) x0, y0, x1, y1 image px and scores (D,) for one (h, w, 3) uint8 BGR image."""
        img = _check_image(image_bgr)
        dc = self.config.detector
        t0 = time.perf_counter()
        W, H = self.detector_input_wh
        h, w = img.shape[:2]
        r = min(W / w, H / h)
        nw, nh = max(1, min(W, int(round(w * r)))), max(1, min(H, int(round(h * r))))
        canvas = np.full((H, W, 3), np.clip(round(dc.pad_value), 0, 255), dtype=np.uint8)
        canvas[:nh, :nw] = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_LINEAR)
        x = to_model_input(_normalise(canvas, dc.mean, dc.std, dc.to_rgb)[None], self._det_spec)
        t1 = time.perf_counter()
        outs = self._det.run(None if self._det_labels else [self._det_dets], {self._det_in: x})
        t2 = time.perf_counter()
        names = [o.name for o in self._det.get_outputs()] if self._det_labels else [self._det_dets]
        out = dict(zip(names, outs))
        dets = np.asarray(out[self._det_dets], dtype=np.float64)
        if dets.ndim == 3:
            dets = dets[0]
        if dets.ndim != 2 or dets.shape[1] != 5:
            raise ModelError(
                f"detector: output {self._det_dets!r} has shape {dets.shape}; expected (1, N, 5) x0, y0, x1, y1, score "
                "of a detector exported with NMS (mmdeploy end2end, as the published YOLOX / RTMDet files); raw "
                "YOLOX grids without NMS are not supported"
            )
        keep = np.isfinite(dets[:, :5]).all(axis=1) & (dets[:, 4] >= dc.score_threshold)
        if self._det_labels is not None:
            labels = np.asarray(out[self._det_labels]).reshape(-1)
            if len(labels) == len(dets):
                keep &= labels.astype(np.int64) == dc.person_class
        boxes = dets[keep, :4] / r
        scores = np.clip(dets[keep, 4], 0.0, 1.0)
        boxes[:, 0::2] = np.clip(boxes[:, 0::2], 0, w - 1)
        boxes[:, 1::2] = np.clip(boxes[:, 1::2], 0, h - 1)
        good = (boxes[:, 2] - boxes[:, 0] >= 1) & (boxes[:, 3] - boxes[:, 1] >= 1)
        boxes, scores = boxes[good], scores[good]
        k = nms(boxes, scores, dc.nms_iou)[: dc.max_persons]
        t3 = time.perf_counter()
        if timings is not None:
            timings.update(detector_pre=1e3 * (t1 - t0), detector_run=1e3 * (t2 - t1), detector_post=1e3 * (t3 - t2))
        return boxes[k], scores[k]

    # ------------------------------------------------------------------ pose
    def estimate(self, image_bgr: np.ndarray, boxes: np.ndarray, timings: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints (D, 17, 2) image px and scores (D, 17) for given boxes (D, 4) x0, y0, x1, y1 px."""
        img = _check_image(image_bgr)
        pc = self.config.pose
        b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        if not np.all(np.isfinite(b)):
            raise ShapeError("boxes: contain NaN or inf")
        d = len(b)
        if d == 0:
            return np.zeros((0, NUM_COCO, 2)), np.zeros((0, NUM_COCO))
        t0 = time.perf_counter()
        W, H = self.pose_input_wh
        center, scale = boxes_to_center_scale(b, padding=pc.padding, aspect_wh=W / H)
        A = crop_affines(center, scale, (W, H))
        crops = np.stack([
            cv2.warpAffine(img, A[i], (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0))
            for i in range(d)
        ])
        x = to_model_input(_normalise(crops, pc.mean, pc.std, pc.to_rgb), self._pose_spec)
        t1 = time.perf_counter()
        if self._pose_batch1:
            parts = [self._pose.run(self._pose_outs, {self._pose_in: x[i : i + 1]}) for i in range(d)]
            sx = np.concatenate([p[0] for p in parts])
            sy = np.concatenate([p[1] for p in parts])
        else:
            sx, sy = self._pose.run(self._pose_outs, {self._pose_in: x})
        t2 = time.perf_counter()
        if sx.ndim != 3 or sx.shape[0] != d or sx.shape[1] != NUM_COCO or sy.shape[:2] != sx.shape[:2]:
            raise ModelError(
                f"pose model: outputs have shapes {sx.shape} and {sy.shape}; expected ({d}, 17, bins) (COCO-17 SimCC)"
            )
        kp, sc = decode_simcc(
            sx, sy, split_ratio=pc.split_ratio, center=center, scale=scale, input_wh=(W, H), min_score=pc.min_score
        )
        t3 = time.perf_counter()
        if timings is not None:
            timings.update(crop=1e3 * (t1 - t0), pose_run=1e3 * (t2 - t1), decode=1e3 * (t3 - t2))
        return kp, sc

    def process(self, image_bgr: np.ndarray) -> Pose2DResult:
        """Detector then pose on one (h, w, 3) uint8 BGR image -> :class:`Pose2DResult`."""
        timings: dict = {}
        boxes, box_scores = self.detect(image_bgr, timings)
        kp, sc = self.estimate(image_bgr, boxes, timings)
        if len(boxes) == 0:
            timings.update(crop=0.0, pose_run=0.0, decode=0.0)
        return Pose2DResult(keypoints=kp, scores=sc, boxes=boxes, box_scores=box_scores, timings_ms=timings)


class CameraPose2D:
    """One camera's keypoint producer: :class:`TopDownPose` + the 2D tracker -> CameraKeypoints.

    ``process(image_bgr, t)`` runs the models on one image captured at ``t`` (camera clock, s) and
    returns a :class:`~freecap_core.frames.CameraKeypoints` with boxes and 2D track ids
    (``freecap_core.tracking2d.Tracker2D``; ``track_ids`` is None if ``tracker`` is False).
    ``K`` (3, 3) px when the camera knows its intrinsics (e.g. a phone's focal length), else None.
    The :class:`Pose2DResult` of the last call (with its stage timings) is ``last_result``. A model
    with per-stream state (MoveNet's :class:`~freecap_core.movenet.TileSchedule`, from its
    ``tile_schedule()``) gets this camera's own.
    """

    def __init__(self, camera_id: str, pose: TopDownPose, *, tracker: bool = True, tracker_config=None, K=None):
        from .frames import CameraKeypoints  # noqa: F401 (validate early that frames import)

        self.camera_id = camera_id
        self.pose = pose
        self.K = None if K is None else np.asarray(K, dtype=np.float64)
        self._seq = 0
        self._tracker = None
        if tracker:
            from .tracking2d import Tracker2D

            self._tracker = Tracker2D(tracker_config) if tracker_config is not None else Tracker2D()
        self.last_result: Pose2DResult | None = None
        make_schedule = getattr(pose, "tile_schedule", None)
        self._schedule = make_schedule() if callable(make_schedule) else None

    def process(self, image_bgr: np.ndarray, t: float, t_sigma_s: float | None = None, t_lidar_base: bool = False):
        """One image (H, W, 3) BGR uint8 captured at ``t`` (s, the camera's clock, or the LiDAR's declared time base
        where ``t_lidar_base``; ``t_sigma_s`` its 1-sigma uncertainty when known) -> CameraKeypoints."""
        from .frames import CameraKeypoints

        res = self.pose.process(image_bgr) if self._schedule is None else self.pose.process(image_bgr, self._schedule)
        ids = None
        if self._tracker is not None:
            t0 = time.perf_counter()
            ids = self._tracker.update(res.keypoints, res.scores, t, boxes=res.boxes)
            res.timings_ms["track"] = 1e3 * (time.perf_counter() - t0)
        self.last_result = res
        h, w = image_bgr.shape[:2]
        frame = CameraKeypoints(
            camera_id=self.camera_id, t=t, seq=self._seq, image_size=(w, h), keypoints=res.keypoints,
            scores=res.scores, K=self.K, boxes=res.boxes, track_ids=ids, t_sigma_s=t_sigma_s,
            t_lidar_base=bool(t_lidar_base),
        )
        self._seq += 1
        return frame


def _check_image(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 2 or img.shape[1] < 2:
        raise ShapeError(f"image: expected (height, width, 3) BGR, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise ShapeError(f"image: expected uint8 BGR pixels, got {img.dtype}")
    return img


__all__ = [
    "DetectorConfig", "PoseModelConfig", "Pose2DConfig", "Pose2DResult", "TopDownPose", "CameraPose2D",
    "boxes_to_center_scale", "crop_affines", "decode_simcc", "nms", "IMAGENET_MEAN_RGB", "IMAGENET_STD_RGB",
]
