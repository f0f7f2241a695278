"""The replay start gate (services/sources/replay.py): ingestors come up, wait for the epoch file, and start
together; over a real Zenoh hub, two ingestor processes started seconds apart publish from LiDAR time 0."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import livekit as lk  # noqa: E402

from services.bus import keys  # noqa: E402
from services.sources.replay import open_start_gate, read_start_gate, wait_for_gate_waiters  # noqa: E402


def test_the_gate_file_is_read_once_written_and_garbage_is_waited_on(tmp_path):
    path = tmp_path / "epoch"
    assert read_start_gate(path, stop=lambda: True) is None  # told to stop before the gate opened
    path.write_text("soon\n")  # not a number: waited on (it may be rewritten), never taken
    got: list = []
    th = threading.Thread(target=lambda: got.append(read_start_gate(path, stop=lambda: False, poll_s=0.01)))
    th.start()
    time.sleep(0.1)
    assert got == []
    assert open_start_gate(path, 1234.5) == 1234.5
    th.join(5)
    assert got == [1234.5]
    assert [p.name for p in tmp_path.iterdir()] == ["epoch"]  # written through a temporary file, no leftovers
    with pytest.raises(ValueError, match="finite"):
        open_start_gate(path, float("nan"))


def test_waiting_for_waiters_names_the_missing_ones():
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    try:
        with pytest.raises(TimeoutError, match="lidar-ingest"):
            wait_for_gate_waiters(s, "default", "/nowhere/epoch", {"lidar-ingest": 1}, timeout_s=0.3)
    finally:
        s.close()


def test_ingestors_started_apart_start_together_from_the_first_frame(tmp_path):
    truth = lk.make_recording(tmp_path / "rec", seconds=2.0, persons=2, cameras=("cam0",), seed=6)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    lidar = lk.Collector(s, keys.lidar_persons("default"))
    cams = lk.Collector(s, keys.camera_keypoints("default"))
    gate = lk.StartGate(tmp_path)
    src = ["--hub", hub, "--replay", str(tmp_path / "rec"), *gate.argv]
    procs = [lk.Proc(["lidar-ingest", *src], name="lidar", logdir=tmp_path)]
    try:
        # the camera ingestor starts after the LiDAR one is already up and waiting: nothing is published yet
        wait_for_gate_waiters(s, "default", gate.path, {"lidar-ingest": 1}, timeout_s=120)
        st = lk.latest_status(s, "default", "lidar-ingest")  # waiting: its epoch is not known, so no time base
        assert st["waiting_for_start"] and st["lidar_time_base"] is None, st
        procs.append(lk.Proc(["camera-ingest", *src], name="cams", logdir=tmp_path))
        epoch = gate.open(s, instances={"lidar-ingest": 1, "camera-ingest": 1})
        assert len(lidar) == 0 and len(cams) == 0
        lk.wait_for(lambda: len(lidar) >= len(truth["t"]), 60, what="every LiDAR frame")
        st = lk.latest_status(s, "default", "lidar-ingest")
        assert st["lidar_time_base"]["epoch_wall"] == epoch and st["waiting_for_start"] is None
        assert [fr.seq for fr in lidar.frames()] == list(range(len(truth["t"])))  # from the first frame on
        lk.wait_for(lambda: len(cams) >= 55, 30, what="the camera's frames")
        assert min(fr.seq for fr in cams.frames()) == 0
    finally:
        for p in procs:
            p.stop()
        s.close()
