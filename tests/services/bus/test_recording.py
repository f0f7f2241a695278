"""Recordings (services/recording.py): append, read back, truncated tails, merged order."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from helpers import frames_equal, sample_frames

from freecap_core.frames import LidarSweep
from services.bus import keys, schema
from services.bus.recording import FORMAT, Recording, RecordingWriter, stream_name


def _sweep(t, seq, sensor="lidar0"):
    return LidarSweep(sensor, t, seq, np.full((3, 4), seq, np.float32))


def test_append_and_read_back(tmp_path):
    frames = sample_frames(np.random.default_rng(0))
    streams = ["lidar.lidar0.points", "lidar.lidar0.persons", "camera.cam-0.keypoints", "camera.cam-0.estimate",
               "fused.joints", "results.smpl"]
    with RecordingWriter(tmp_path / "rec", metadata={"scene": "unit", "seed": 3}) as w:
        for _ in range(2):
            for s, fr in zip(streams, frames):
                w.append(s, fr)
    rec = Recording(tmp_path / "rec")
    assert rec.streams == sorted(streams)
    assert rec.metadata == {"scene": "unit", "seed": 3}
    man = json.loads((tmp_path / "rec" / "manifest.json").read_text())
    assert man["format"] == FORMAT and man["version"] == [1, 0]
    assert man["streams"] == {s: {"frames": 2} for s in streams}
    for s, fr in zip(streams, frames):
        back = list(rec.iter_frames(s))
        assert len(back) == 2
        for b in back:
            frames_equal(fr, b)
    # raw bytes are exactly what schema.encode wrote, each behind a <u32 length
    raw = (tmp_path / "rec" / "streams" / "fused.joints.fcr").read_bytes()
    payload = schema.encode(frames[4])
    assert raw == (len(payload).to_bytes(4, "little") + payload) * 2
    assert rec.ground_truth_path() is None
    (tmp_path / "rec" / "ground_truth.npz").write_bytes(b"x")
    assert rec.ground_truth_path() == tmp_path / "rec" / "ground_truth.npz"


def test_frames_are_readable_while_the_writer_is_open(tmp_path):
    w = RecordingWriter(tmp_path)
    w.append("lidar.lidar0.points", _sweep(0.0, 0))
    w.flush()
    assert [f.seq for f in Recording(tmp_path).iter_frames("lidar.lidar0.points")] == [0]
    w.append("lidar.lidar0.points", _sweep(0.1, 1))
    w.close()
    assert [f.seq for f in Recording(tmp_path).iter_frames("lidar.lidar0.points")] == [0, 1]


@pytest.mark.parametrize("cut", [1, 3, 4, 10])
def test_truncated_tail_is_skipped_with_a_warning(tmp_path, caplog, cut):
    with RecordingWriter(tmp_path) as w:
        for i in range(3):
            w.append("lidar.lidar0.points", _sweep(0.1 * i, i))
    path = tmp_path / "streams" / "lidar.lidar0.points.fcr"
    data = path.read_bytes()
    one = len(data) // 3
    # cut=1..3: a partial length header; 4: a header with no payload; 10: a partial payload
    path.write_bytes(data[: 2 * one] + data[2 * one : 2 * one + cut])
    with caplog.at_level(logging.WARNING, logger="services.bus.recording"):
        seqs = [f.seq for f in Recording(tmp_path).iter_frames("lidar.lidar0.points")]
    assert seqs == [0, 1]
    assert "truncated" in caplog.text


def test_corrupt_frames_are_skipped_and_absurd_lengths_stop_the_stream(tmp_path, caplog):
    w = RecordingWriter(tmp_path)
    w.append("s", _sweep(0.0, 0))
    w.append_bytes("s", b"\x93garbage")  # not a frame: logged and skipped
    w.append("s", _sweep(0.2, 2))
    w.close()
    with caplog.at_level(logging.WARNING):
        assert [f.seq for f in Recording(tmp_path).iter_frames("s")] == [0, 2]
    assert "frame 1 skipped" in caplog.text
    with open(tmp_path / "streams" / "s.fcr", "ab") as f:
        f.write((schema.MAX_FRAME_BYTES + 1).to_bytes(4, "little") + b"\x00" * 16)
    with caplog.at_level(logging.WARNING):
        assert len(list(Recording(tmp_path).iter_bytes("s"))) == 3
    assert "exceeds the frame limit" in caplog.text


def test_merged_order(tmp_path):
    rng = np.random.default_rng(1)
    with RecordingWriter(tmp_path) as w:
        for name, t0, dt in [("lidar.a.points", 0.0, 0.1), ("lidar.b.points", 0.03, 0.05), ("lidar.c.points", 0.5, 0.3)]:
            ts = t0 + dt * np.arange(int(rng.integers(3, 9)))
            for i, t in enumerate(ts):
                w.append(name, _sweep(float(t), i, name.split(".")[1]))
    rec = Recording(tmp_path)
    merged = list(rec.iter_merged())
    t = [fr.t for _, fr in merged]
    assert t == sorted(t)
    assert len(merged) == sum(len(list(rec.iter_bytes(s))) for s in rec.streams)
    assert {s for s, _ in merged} == set(rec.streams)
    # per stream the order is the order written
    for s in rec.streams:
        assert [fr.seq for n, fr in merged if n == s] == sorted(fr.seq for n, fr in merged if n == s)
    only = list(rec.iter_merged(["lidar.c.points"]))
    assert {s for s, _ in only} == {"lidar.c.points"}


def test_overwrite_and_errors(tmp_path):
    with RecordingWriter(tmp_path) as w:
        w.append("x", _sweep(0.0, 0))
    with pytest.raises(FileExistsError, match="overwrite"):
        RecordingWriter(tmp_path)
    with RecordingWriter(tmp_path, overwrite=True) as w:
        w.append("y", _sweep(0.0, 0))
    rec = Recording(tmp_path)
    assert rec.streams == ["y"]
    with pytest.raises(KeyError, match="no stream 'x'"):
        list(rec.iter_bytes("x"))
    with RecordingWriter(tmp_path / "w") as w:
        for bad in ("", "a/b", ".hidden"):
            with pytest.raises(ValueError, match="bad stream name"):
                w.append_bytes(bad, b"")
    with pytest.raises(FileNotFoundError, match="no manifest"):
        Recording(tmp_path / "nothing")
    (tmp_path / "v2").mkdir()
    (tmp_path / "v2" / "manifest.json").write_text(json.dumps({"format": FORMAT, "version": [2, 0]}))
    with pytest.raises(ValueError, match="unsupported recording format"):
        Recording(tmp_path / "v2")


def test_stream_names_follow_the_bus_keys():
    assert stream_name(keys.camera_keypoints("default", "cam0")) == "camera.cam0.keypoints"
    assert stream_name(keys.lidar_points("site-2", "os1")) == "lidar.os1.points"
    assert stream_name(keys.smpl_results("default")) == "results.smpl"
    assert stream_name(keys.fused_joints("x")) == "fused.joints"
    assert stream_name(keys.camera_estimate("default", "phone.1")) == "camera.phone.1.estimate"


def test_append_mode_adds_after_existing_frames(tmp_path):
    from services.bus.recording import Recording, RecordingWriter
    with RecordingWriter(tmp_path, metadata={"scene": "x"}) as w:
        w.append_bytes("a", b"one")
    with RecordingWriter(tmp_path, metadata={"results": True}, append=True) as w:
        w.append_bytes("a", b"two")
        w.append_bytes("results.smpl", b"r")
    rec = Recording(tmp_path)
    assert list(rec.iter_bytes("a")) == [b"one", b"two"]
    assert rec.metadata == {"scene": "x", "results": True}
    assert rec.manifest["streams"]["a"]["frames"] == 2 and rec.manifest["streams"]["results.smpl"]["frames"] == 1
