"""The shipped MoveNet models on real pixels, their decoders, and the load-time model contracts.

``services/offline/data/person_crop.jpg`` is one person cut from a frame of the pose2sim demo videos (BSD-3,
``Demo_MultiPerson/videos/cam01.mp4``), 198 x 303 px.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

import services.offline
from freecap_core.errors import ModelError
from freecap_core.model_contract import image_input, load_session, shipped_model, to_model_input
from freecap_core.movenet import (
    MULTIPOSE_SLOTS,
    MoveNetConfig,
    MoveNetPose,
    combine_refined,
    merge_people,
    tile_windows,
)
from freecap_core.pose2d import CameraPose2D
from services.commands.models import crowd_frame

CROP = Path(services.offline.__file__).resolve().parent / "data" / "person_crop.jpg"


def _crowd(n_cols=4, n_rows=3):
    person = cv2.imread(str(CROP))
    frame = np.full((1080, 1920, 3), 200, np.uint8)
    for r in range(n_rows):
        for c in range(n_cols):
            y, x = 40 + r * 350, 60 + c * 470
            frame[y:y + person.shape[0], x:x + person.shape[1]] = person
    return frame, n_rows * n_cols


@pytest.fixture(scope="module")
def movenet():
    return MoveNetPose(MoveNetConfig())


def test_shipped_models_are_there_and_small():
    sizes = {n: Path(shipped_model(n)).stat().st_size / 1e6 for n in
             ("movenet-multipose", "movenet-lightning", "movenet-thunder")}
    assert sum(sizes.values()) < 40, sizes


def test_one_real_person_is_found_with_a_plausible_skeleton(movenet):
    img = cv2.imread(str(CROP))
    canvas = np.full((480, 640, 3), 128, np.uint8)
    canvas[100:403, 200:398] = img
    res = movenet.process(canvas)
    assert res.num_detections == 1
    kp, sc = res.keypoints[0], res.scores[0]
    x0, y0, x1, y1 = res.boxes[0]
    assert 150 < x0 < 260 and 330 < x1 < 450 and 60 < y0 < 160 and 360 < y1 < 440
    seen = sc > 0.3
    assert seen.sum() >= 12
    assert np.all((kp[seen, 0] > 180) & (kp[seen, 0] < 420) & (kp[seen, 1] > 80) & (kp[seen, 1] < 420))
    # shoulders above hips above knees above ankles (image v grows downwards)
    v = lambda a, b: np.nanmean(kp[[a, b], 1])  # noqa: E731
    assert v(5, 6) < v(11, 12) < v(13, 14) < v(15, 16)


def test_more_than_six_people_through_tiles():
    frame, n = _crowd()
    one_pass = MoveNetPose(MoveNetConfig(long_side=384, tiles="never")).process(frame)
    assert one_pass.num_detections <= MULTIPOSE_SLOTS
    tiled = MoveNetPose(MoveNetConfig(long_side=384)).process(frame)  # "auto": the full frame pass is full
    assert tiled.timings_ms["tiles"] == 4
    assert tiled.num_detections >= 10
    assert merge_people(tiled.boxes, tiled.box_scores, 0.6).size == tiled.num_detections  # no duplicates left
    forced = MoveNetPose(MoveNetConfig(long_side=256, tiles="always")).process(frame)
    assert forced.num_detections >= 10 and n == 12


def test_a_stream_of_six_tiles_rarely_and_a_crowd_every_frame():
    """The tile schedule: 6 people fill the frame pass (tiles would run on every frame without it), but the
    first tile pass finds no one more, so tiles run again only every ``tile_recheck_frames`` frames; 12 people
    keep them on every frame once the next recheck has found them."""
    pose = MoveNetPose(MoveNetConfig(refine=None, tile_recheck_frames=5))
    six, crowd = crowd_frame(6), crowd_frame(10)  # 1920 x 1080, people 480 px tall (freecap models speed)
    sched = pose.tile_schedule()
    tiles = [pose.process(six, sched).timings_ms["tiles"] for _ in range(11)]
    assert tiles == [4, 0, 0, 0, 0, 4, 0, 0, 0, 0, 4]  # frames 0, 5, 10: counted, not timed
    assert pose.process(six, sched).num_detections == 6
    got = [pose.process(crowd, sched) for _ in range(4)]  # four more people walk in
    assert [r.timings_ms["tiles"] for r in got] == [0, 0, 0, 4] and got[-1].num_detections == 10
    assert [pose.process(crowd, sched).timings_ms["tiles"] for _ in range(3)] == [4, 4, 4]  # crowded: every frame
    assert [pose.process(six).timings_ms["tiles"] for _ in range(2)] == [4, 4]  # no schedule: every full frame


def test_refined_keypoints_average_with_the_multipose_ones():
    person = cv2.imread(str(CROP))
    frame = np.full((480, 640, 3), 128, np.uint8)
    frame[100:403, 200:398] = person
    got = {w: MoveNetPose(MoveNetConfig(refine_weight=w)).process(frame) for w in (0.0, 0.5, 1.0)}
    only_multipose = MoveNetPose(MoveNetConfig(refine=None)).process(frame)
    assert all(r.num_detections == 1 for r in (*got.values(), only_multipose))
    both = np.isfinite(got[1.0].keypoints).all(-1) & np.isfinite(only_multipose.keypoints).all(-1)
    assert both.sum() >= 12
    np.testing.assert_allclose(got[0.0].keypoints[both], only_multipose.keypoints[both], atol=1e-9)
    np.testing.assert_allclose(got[0.5].keypoints[both], 0.5 * (got[1.0].keypoints[both] + got[0.0].keypoints[both]),
                               atol=1e-9)
    assert np.abs(got[1.0].keypoints[both] - got[0.0].keypoints[both]).max() > 0.5  # the models do differ


def test_a_refined_keypoint_on_a_neighbour_keeps_the_multipose_one():
    """Two overlapping people: the crop model of person 0 puts its head and left arm on person 1, standing 0.5 of
    a body to the right (what MoveNet lightning does on pose2sim's Demo_MultiPerson, docs/real-video.md). Those
    keypoints keep the multipose ones; the others are averaged; a lost refinement keeps multipose's."""
    rng = np.random.default_rng(3)
    body = np.stack([rng.uniform(0, 200, 17), rng.uniform(0, 400, 17)], axis=1)  # a person ~450 px in size
    kp = np.stack([body, body + (220.0, 0.0)])                                    # (2, 17, 2), person 1 to the right
    sc = np.full((2, 17), 0.6)
    rk = kp + rng.normal(0, 3.0, kp.shape)                                        # the two models agree within px
    jumped = [0, 1, 2, 5, 7, 9]
    rk[0, jumped] = kp[1, jumped]                                                 # ... but these went to person 1
    rs = np.full((2, 17), 0.7)
    out, out_sc = combine_refined(kp, sc, rk, rs, weight=0.5, agreement=0.1)
    rest = np.setdiff1d(np.arange(17), jumped)
    np.testing.assert_allclose(out[0, jumped], kp[0, jumped])
    np.testing.assert_allclose(out_sc[0, jumped], sc[0, jumped])
    np.testing.assert_allclose(out[0, rest], 0.5 * (kp[0, rest] + rk[0, rest]))
    np.testing.assert_allclose(out[1], 0.5 * (kp[1] + rk[1]))
    np.testing.assert_allclose(out_sc[1], 0.65)
    no_check, _ = combine_refined(kp, sc, rk, rs, weight=0.5, agreement=0.0)     # the plain average
    np.testing.assert_allclose(no_check, 0.5 * (kp + rk))
    lost, _ = combine_refined(kp, sc, rk, np.full((2, 17), 0.2), weight=0.5, agreement=0.1)
    np.testing.assert_allclose(lost, kp)                                          # mean score < half multipose's
    assert combine_refined(kp[:0], sc[:0], rk[:0], rs[:0], weight=0.5, agreement=0.1)[0].shape == (0, 17, 2)


def test_a_keypoint_only_the_refinement_found_is_taken():
    kp = np.tile(np.stack([np.arange(17) * 10.0, np.zeros(17)], axis=1), (1, 1, 1))
    sc = np.full((1, 17), 0.5)
    kp[0, 4], sc[0, 4] = np.nan, 0.0
    rk, rs = kp + 1.0, np.full((1, 17), 0.5)
    rk[0, 4] = (500.0, 0.0)  # far from everything, but multipose has no keypoint 4 to compare with
    out, _ = combine_refined(kp, sc, rk, rs, weight=0.5, agreement=0.1)
    assert out[0, 4].tolist() == [500.0, 0.0]


def test_camera_pose2d_takes_movenet(movenet):
    person = cv2.imread(str(CROP))
    frame = np.full((480, 640, 3), 128, np.uint8)
    frame[100:403, 60:258] = person
    frame[100:403, 380:578] = person
    cam = CameraPose2D("c0", movenet)
    fr = cam.process(frame, t=0.5)
    assert fr.num_detections == 2 and fr.track_ids is not None and fr.boxes.shape == (2, 4)


def test_tiles_cover_the_frame():
    for w, h in ((1920, 1080), (1088, 1920)):
        wins = tile_windows(w, h, (2, 2), 0.25)
        assert len(wins) == 4 and min(x[0] for x in wins) == 0 and max(x[2] for x in wins) == w
        assert max(x[3] for x in wins) == h


# --------------------------------------------------------------------------- contracts
def _model(path, in_shape, in_type=TensorProto.FLOAT, out_shape=(1, 6, 56)):
    """A tiny ONNX model: input -> ReduceMean -> Expand to out_shape (float)."""
    inp = helper.make_tensor_value_info("image", in_type, list(in_shape))
    out = helper.make_tensor_value_info("out", TensorProto.FLOAT, list(out_shape))
    shape = helper.make_tensor("shape", TensorProto.INT64, [len(out_shape)], list(out_shape))
    nodes = [helper.make_node("Cast", ["image"], ["f"], to=TensorProto.FLOAT),
             helper.make_node("ReduceMean", ["f"], ["m"], keepdims=0),
             helper.make_node("Expand", ["m", "shape"], ["out"])]
    g = helper.make_graph(nodes, "g", [inp], [out], initializer=[shape])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    onnx.save(m, str(path))
    return str(path)


def test_input_contract_layouts_dtypes_sizes(tmp_path):
    nchw = _model(tmp_path / "a.onnx", (1, 3, 64, 48))
    spec = image_input("m", nchw, load_session("m", nchw))
    assert (spec.layout, spec.dtype, spec.batch, spec.height, spec.width) == ("NCHW", np.float32, 1, 64, 48)
    nhwc = _model(tmp_path / "b.onnx", ("N", "H", "W", 3), TensorProto.INT32)
    spec = image_input("m", nhwc, load_session("m", nhwc))
    assert (spec.layout, spec.dtype, spec.batch, spec.height, spec.width) == ("NHWC", np.int32, None, None, None)
    x = to_model_input(np.full((1, 3, 4, 5), 7.6, np.float32), spec)
    assert x.shape == (1, 4, 5, 3) and x.dtype == np.int32 and x[0, 0, 0, 0] == 8
    with pytest.raises(ModelError, match=r"expected one of"):
        bad = _model(tmp_path / "c.onnx", (1, 3, 8, 8), TensorProto.DOUBLE)
        image_input("m", bad, load_session("m", bad))
    with pytest.raises(ModelError, match=r"\(N, 3, H, W\) or \(N, H, W, 3\)"):
        bad = _model(tmp_path / "d.onnx", (1, 8, 8))
        image_input("m", bad, load_session("m", bad))


def test_movenet_refuses_what_it_cannot_run(tmp_path):
    nchw = _model(tmp_path / "nchw.onnx", (1, 3, 256, 256))
    with pytest.raises(ModelError, match=r"movenet multipose: .*nchw\.onnx.*expected \(N, H, W, 3\)"):
        MoveNetPose(MoveNetConfig(multipose=nchw))
    wrong_out = _model(tmp_path / "out.onnx", (1, "H", "W", 3), TensorProto.INT32, out_shape=(1, 1, 17, 3))
    with pytest.raises(ModelError, match=r"out\.onnx.*expected one \(1, N, 56\) tensor"):
        MoveNetPose(MoveNetConfig(multipose=wrong_out))
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(b"\x08\x01garbage")
    with pytest.raises(ModelError, match=r"cannot load .*corrupt\.onnx"):
        MoveNetPose(MoveNetConfig(multipose=str(corrupt)))
    with pytest.raises(ModelError, match=r"shipped model 'nope' not found"):
        MoveNetPose(MoveNetConfig(refine="nope"))
