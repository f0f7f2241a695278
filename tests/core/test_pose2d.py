"""Top-down ONNX pose pipeline, checked end to end with generated models of known outputs.

The models (``services.offline.stand_in_models``): a detector whose boxes are the extents of the pixels
above a threshold in each input channel, and an RTMPose-like model whose SimCC peaks sit at the
brightest column / row of one channel, shifted by known bins per keypoint. So every expected
keypoint below is computed by hand from where a bright pixel is drawn.
"""

from __future__ import annotations

import numpy as np
import pytest

from freecap_core.errors import ModelError, ShapeError
from freecap_core.pose2d import (
    CameraPose2D,
    DetectorConfig,
    Pose2DConfig,
    PoseModelConfig,
    TopDownPose,
    boxes_to_center_scale,
    decode_simcc,
    nms,
)
from services.offline.stand_in_models import make_blob_pose_onnx, make_box_detector_onnx

SHIFTS = np.array([k % 5 - 2 for k in range(17)])           # bins; -2..2 -> -1..+1 crop px at split 2
WEIGHTS = np.linspace(0.2, 1.0, 17).astype(np.float32)     # keypoint k's score
WEIGHTS[3] = 0.0                                            # keypoint 3 "not found"
# Pose normalisation chosen so that 255 -> exactly 1.0 in every channel and 0 -> negative.
POSE_MEAN, POSE_STD = (100.0, 50.0, 20.0), (155.0, 205.0, 235.0)
# Detector normalisation: R or B = 200 -> >= 0.645, padding 114 -> <= 0.4, black -> negative, and
# G squashed (255 -> 0.2) so the green keypoint blobs never reach the detector's threshold of 0.5.
DET_MEAN, DET_STD = (100.0, 50.0, 20.0), (155.0, 1000.0, 235.0)


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    d = tmp_path_factory.mktemp("onnx")
    paths = {
        "det": d / "det.onnx",
        "pose": d / "pose.onnx",
        "pose_b1": d / "pose_b1.onnx",
    }
    make_box_detector_onnx(paths["det"], input_wh=(64, 64), threshold=0.5)
    make_blob_pose_onnx(paths["pose"], input_wh=(30, 40), split=2, channel=1, shifts=SHIFTS, weights=WEIGHTS)
    make_blob_pose_onnx(paths["pose_b1"], input_wh=(30, 40), split=2, channel=1, shifts=SHIFTS, weights=WEIGHTS, batch=1)
    return paths


def _pipeline(models, pose_key="pose", threads=1):
    cfg = Pose2DConfig(
        DetectorConfig(str(models["det"]), mean=DET_MEAN, std=DET_STD, to_rgb=True, score_threshold=0.5),
        PoseModelConfig(str(models[pose_key]), mean=POSE_MEAN, std=POSE_STD, to_rgb=True, split_ratio=2.0),
        intra_op_threads=threads,
    )
    return TopDownPose(cfg)


def _expected(blob_uv, box, k_scale_wh=(30, 40), padding=1.25):
    """Hand-computed keypoints for a blob at image ``blob_uv`` cropped from ``box``."""
    c, s = boxes_to_center_scale(np.array([box], float), padding=padding, aspect_wh=k_scale_wh[0] / k_scale_wh[1])
    W, H = k_scale_wh
    crop = (np.asarray(blob_uv, float) - c[0]) * np.array([W, H]) / s[0] + np.array([W, H]) / 2
    crop = np.round(crop)  # the model picks the crop pixel holding the blob
    kp = (crop[None] + SHIFTS[:, None] / 2.0) * s[0] / np.array([W, H]) + c[0] - s[0] / 2
    kp[WEIGHTS <= 0] = np.nan
    return kp


def test_center_scale_matches_mmpose_padding_and_aspect():
    # 24x32 box, padding 1.25 -> 30x40, already 3:4; a 40x20 box is widened in height to 50x66.67.
    c, s = boxes_to_center_scale(np.array([[100, 40, 124, 72], [0, 0, 40, 20]], float), padding=1.25, aspect_wh=0.75)
    np.testing.assert_allclose(c, [[112, 56], [20, 10]])
    np.testing.assert_allclose(s, [[30, 40], [50, 50 / 0.75]])


def test_decode_simcc_hand_computed():
    rng = np.random.default_rng(0)
    d, K, W, H, k = 3, 17, 30, 40, 2.0
    sx = rng.uniform(0, 0.1, (d, K, int(W * k))).astype(np.float32)
    sy = rng.uniform(0, 0.1, (d, K, int(H * k))).astype(np.float32)
    bx = rng.integers(0, W * k, (d, K))
    by = rng.integers(0, H * k, (d, K))
    vx = rng.uniform(0.3, 1.4, (d, K))
    vy = rng.uniform(0.3, 1.4, (d, K))
    np.put_along_axis(sx, bx[..., None], vx[..., None].astype(np.float32), axis=2)
    np.put_along_axis(sy, by[..., None], vy[..., None].astype(np.float32), axis=2)
    center = rng.uniform(100, 500, (d, 2))
    scale = rng.uniform(50, 300, (d, 1)) * np.array([[0.75, 1.0]])
    kp, sc = decode_simcc(sx, sy, split_ratio=k, center=center, scale=scale, input_wh=(W, H))
    want = np.stack([bx, by], -1) / k * scale[:, None] / np.array([W, H]) + center[:, None] - scale[:, None] / 2
    np.testing.assert_allclose(kp, want, atol=1e-9)  # pure arithmetic: exact up to float rounding
    np.testing.assert_allclose(sc, np.clip(np.minimum(vx, vy), 0, 1), atol=1e-6)  # float32 scores
    # all-zero SimCC -> not found: NaN, score 0
    kp0, sc0 = decode_simcc(np.zeros((1, K, 60)), np.zeros((1, K, 80)), split_ratio=k,
                            center=center[:1], scale=scale[:1], input_wh=(W, H))
    assert np.isnan(kp0).all() and (sc0 == 0).all()


def test_nms_drops_overlapping_weaker_box():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [50, 50, 60, 60]], float)
    keep = nms(boxes, np.array([0.6, 0.9, 0.7]), 0.5)
    assert keep.tolist() == [1, 2]  # box 0 overlaps box 1 with IoU 0.68 > 0.5


@pytest.mark.parametrize("pose_key", ["pose", "pose_b1"])
def test_crop_and_decode_exact_at_unit_and_half_scale(models, pose_key):
    pipe = _pipeline(models, pose_key)
    img = np.zeros((160, 240, 3), np.uint8)
    img[60, 110] = (0, 255, 0)   # green pixel: what the pose model looks for (channel G)
    # box A: 24x32 -> crop 30x40 at 1:1 (integer translation, no interpolation)
    # box B: 48x64 centred at (112, 72) -> crop 60x80, half scale, samples land on pixel centres
    boxes = np.array([[100, 40, 124, 72], [88, 40, 136, 104]], float)
    kp, sc = pipe.estimate(img, boxes)
    assert kp.shape == (2, 17, 2) and sc.shape == (2, 17)
    for i, box in enumerate(boxes):
        want = _expected((110, 60), box)
        # exact: the warps sample pixel centres, so the blob keeps value 1.0 in one crop pixel
        np.testing.assert_allclose(kp[i], want, atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(kp[0, 0], [109.0, 59.0])  # hand check: shift -2 bins = -1 px at 1:1
    np.testing.assert_allclose(kp[1, 0], [108.0, 58.0])  # and -2 px at half scale
    want_sc = np.where(WEIGHTS > 0, WEIGHTS, 0.0)
    np.testing.assert_allclose(sc, np.tile(want_sc, (2, 1)), atol=1e-6)


def test_end_to_end_detector_letterbox_and_rgb_order(models):
    pipe = _pipeline(models)
    assert pipe.detector_input_wh == (64, 64) and pipe.pose_input_wh == (30, 40)
    h, w = 96, 128                            # letter-box ratio 0.5, padded rows 48..63
    img = np.zeros((h, w, 3), np.uint8)
    img[10:70, 8:40] = (0, 0, 200)             # BGR red person -> detector channel R (after BGR->RGB)
    img[20:90, 70:110] = (200, 0, 0)           # BGR blue person -> detector channel B
    blobs = [(20, 30), (90, 50)]
    for u, v in blobs:
        img[v - 1:v + 2, u - 1:u + 2] = (0, 255, 0)   # 3x3 green blob inside each person
    res = pipe.process(img)
    assert res.num_detections == 2             # green channel has no pixel > 0.5 -> score 0, dropped
    order = np.argsort(res.boxes[:, 0])
    boxes = res.boxes[order]
    # resized by 0.5 with bilinear edges: box edges within one input pixel = 2 image px (+0.5 rounding)
    np.testing.assert_allclose(boxes, [[8, 10, 39, 69], [70, 20, 109, 89]], atol=2.5)
    for j, (u, v) in enumerate(blobs):
        want = _expected((u, v), boxes[j])
        got = res.keypoints[order][j]
        ok = WEIGHTS > 0
        # one crop pixel is s/W ~ 1.6 image px here, and the blob centre is sampled between pixels;
        # the peak lands within one crop pixel of the hand-computed one
        crop_px = boxes_to_center_scale(boxes[j:j + 1], padding=1.25, aspect_wh=0.75)[1][0, 1] / 40
        assert np.all(np.abs(got[ok] - want[ok]) <= crop_px + 1e-6)
        assert np.isnan(got[~ok]).all()
    assert set(res.timings_ms) >= {"detector_pre", "detector_run", "detector_post", "crop", "pose_run", "decode"}


def test_camera_pose2d_produces_tracked_camera_keypoints(models):
    pytest.importorskip("freecap_core.tracking2d", reason="the 2D tracker (issue: matching) is not in this build")
    producer = CameraPose2D("cam7", _pipeline(models))
    img = np.zeros((96, 128, 3), np.uint8)
    img[10:70, 8:40] = (0, 0, 200)
    img[20:90, 70:110] = (200, 0, 0)
    ids_seen = []
    for i, du in enumerate((0, 2, 4)):                      # people move 2 px per frame
        frame_img = np.roll(img, du, axis=1)
        frame_img[30 - 1:30 + 2, 20 + du - 1:20 + du + 2] = (0, 255, 0)
        frame_img[50 - 1:50 + 2, 90 + du - 1:90 + du + 2] = (0, 255, 0)
        f = producer.process(frame_img, t=i / 30)
        assert f.camera_id == "cam7" and f.seq == i and f.image_size == (128, 96)
        assert f.boxes.shape == (2, 4) and f.track_ids is not None
        ids_seen.append(dict(zip(np.round(f.boxes[:, 0] - du).astype(int) // 50, f.track_ids.tolist())))
    assert ids_seen[0] == ids_seen[1] == ids_seen[2]        # same person keeps the same track id
    assert "track" in producer.last_result.timings_ms


def test_empty_image_gives_no_detections(models):
    res = _pipeline(models).process(np.zeros((96, 128, 3), np.uint8))
    assert res.keypoints.shape == (0, 17, 2) and res.scores.shape == (0, 17) and res.boxes.shape == (0, 4)


def test_missing_and_corrupt_models_raise_model_error(tmp_path, models):
    pc = PoseModelConfig(str(models["pose"]))
    with pytest.raises(ModelError, match="not found.*freecap models download"):
        TopDownPose(Pose2DConfig(DetectorConfig(str(tmp_path / "nope.onnx")), pc))
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(np.random.default_rng(1).bytes(2000))
    with pytest.raises(ModelError, match="corrupt or not ONNX"):
        TopDownPose(Pose2DConfig(DetectorConfig(str(bad)), pc))
    # a detector file given as the pose model: wrong outputs -> says what RTMPose needs
    with pytest.raises(ModelError, match="simcc_x"):
        TopDownPose(Pose2DConfig(DetectorConfig(str(models["det"])), PoseModelConfig(str(models["det"]))))


def test_input_checks():
    y = DetectorConfig.preset("yolox", "y.onnx")
    assert y.mean is None and y.input_size == (640, 640)
    r = DetectorConfig.preset("rtmdet", "r.onnx", input_size=(320, 320), score_threshold=0.4)
    assert r.mean[0] == 103.53 and not r.to_rgb and r.input_size == (320, 320) and r.score_threshold == 0.4
    with pytest.raises(ShapeError, match="unknown family"):
        DetectorConfig.preset("ssd", "s.onnx")
    with pytest.raises(ShapeError):
        PoseModelConfig("x.onnx", padding=0.5)
    with pytest.raises(ShapeError):
        DetectorConfig("x.onnx", mean=(1, 2, 3), std=None)
    with pytest.raises(ShapeError):
        Pose2DConfig(DetectorConfig("a"), PoseModelConfig("b"), intra_op_threads=-1)


def test_bad_image_rejected(models):
    pipe = _pipeline(models)
    with pytest.raises(ShapeError, match="uint8"):
        pipe.process(np.zeros((10, 10, 3), np.float32))
    with pytest.raises(ShapeError, match="height, width, 3"):
        pipe.process(np.zeros((10, 10), np.uint8))


def test_one_pipeline_serves_several_camera_threads(models):
    import threading

    pipe = _pipeline(models)
    img = np.zeros((96, 128, 3), np.uint8)
    img[10:70, 8:40] = (0, 0, 200)
    img[20:90, 70:110] = (200, 0, 0)
    img[29:32, 19:22] = (0, 255, 0)
    want = pipe.process(img)
    results, errors = [], []

    def worker():
        try:
            for _ in range(10):
                results.append(pipe.process(img))
        except Exception as exc:  # surfaced by the assertion below
            errors.append(exc)

    threads = [threading.Thread(target=worker) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not errors and len(results) == 30
    for r in results:  # deterministic models, no shared per-call state: identical every time
        np.testing.assert_array_equal(r.boxes, want.boxes)
        np.testing.assert_array_equal(r.keypoints, want.keypoints)
