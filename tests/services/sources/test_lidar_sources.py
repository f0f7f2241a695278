"""LiDAR sources: folder playback with timestamps and pacing, Velodyne UDP, the FreeCap point-frame format."""

import socket
import struct

import numpy as np
import pytest

from freecap_core.errors import FrameError
from freecap_core.pointcloud_io import encode_pcd, encode_ply
from services.sources.lidar import (
    POINT_HEADER_BYTES,
    FilePlayback,
    PointFrameAssembler,
    encode_point_frame,
    open_lidar_source,
)


def _cloud(rng, n):
    return rng.uniform(-10, 10, (n, 4)).astype(np.float32)


def _write_folder(tmp_path, rng):
    clouds = [_cloud(rng, 100 + 10 * k) for k in range(5)]
    (tmp_path / "000.pcd").write_bytes(encode_pcd(clouds[0]))
    (tmp_path / "001.ply").write_bytes(encode_ply(clouds[1]))
    (tmp_path / "002.bin").write_bytes(clouds[2].tobytes())
    (tmp_path / "003.pcd").write_bytes(encode_pcd(clouds[3])[:-5])  # truncated: dropped and counted
    np.save(tmp_path / "004.npy", clouds[4])
    (tmp_path / "005.bin").write_bytes(b"")  # empty sweep: dropped and counted
    (tmp_path / "notes.txt").write_text("ignored")
    (tmp_path / "times.txt").write_text("\n".join(f"{100 + 0.1 * k:.6f}" for k in range(6)) + "\n")
    return clouds


def test_folder_playback_timestamps_drops_and_pacing(tmp_path):
    rng = np.random.default_rng(0)
    clouds = _write_folder(tmp_path, rng)
    now = [0.0]
    slept = []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    src = open_lidar_source(f"pcd:{tmp_path}", sensor_id="os1")
    src._clock, src._sleep = (lambda: now[0]), sleep
    sweeps = list(src)
    assert [s.seq for s in sweeps] == [0, 1, 2, 3]
    np.testing.assert_allclose([s.t for s in sweeps], [100.0, 100.1, 100.2, 100.4])  # from times.txt
    for s, c in zip(sweeps, [clouds[0], clouds[1], clouds[2], clouds[4]]):
        np.testing.assert_array_equal(s.points, c)
        assert s.sensor_id == "os1"
    assert src.stats["dropped"] == 2
    assert src.stats["dropped_reasons"] == {"corrupt file": 1, "empty sweep": 1}
    # paced at the timestamps: the fake clock advanced exactly to the last sweep's offset
    np.testing.assert_allclose(now[0], 0.4, atol=1e-9)


def test_folder_rate_and_loop_without_timestamps(tmp_path):
    rng = np.random.default_rng(1)
    for k in range(3):
        (tmp_path / f"{k:06d}.bin").write_bytes(_cloud(rng, 50).tobytes())
    src = FilePlayback(tmp_path, rate_hz=20.0, realtime=False, loop=True)
    it = iter(src)
    ts = [next(it).t for _ in range(7)]
    src.close()
    # 20 Hz: 0.05 s apart, continuing across loops
    np.testing.assert_allclose(ts, 0.05 * np.arange(7), atol=1e-9)


def _vlp16_packet(az0, dist_units, ts_us):
    out = bytearray()
    for b in range(12):
        out += b"\xff\xee" + struct.pack("<H", (az0 + 20 * b) % 36000)
        for _ in range(32):
            out += struct.pack("<HB", dist_units, 9)
    return bytes(out + struct.pack("<I", ts_us) + bytes([0x37, 0x22]))


def _send_all(port, datagrams):
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for d in datagrams:
        tx.sendto(d, ("127.0.0.1", port))
    tx.close()


def test_velodyne_udp_receiver_assembles_sweeps():
    src = open_lidar_source("velodyne:0", sensor_id="vlp")  # port 0: the OS picks a free port
    try:
        # 2.2 rotations of 150 packets (0.2 deg per block), plus one truncated packet
        pkts = [_vlp16_packet((240 * k) % 36000, 2500, int(k * 1327.104)) for k in range(330)]
        pkts.insert(40, pkts[40][:600])
        sweeps = []
        for i in range(0, len(pkts), 30):  # in bursts well below the socket buffer
            _send_all(src.port, pkts[i:i + 30])
            while (sw := src.read(0.2)) is not None:
                sweeps.append(sw)
        # the first rotation starts exactly at 0 deg but is treated as partial (no wrap seen yet)
        assert len(sweeps) == 1
        sw = sweeps[0]
        assert len(sw.points) == 150 * 12 * 32
        np.testing.assert_allclose(np.linalg.norm(sw.points[:, :3], axis=1).max(), 5.0, atol=0.012)
        assert src.stats["dropped"] == 1
    finally:
        src.close()


def test_point_frame_udp_round_trip_and_golden_header():
    rng = np.random.default_rng(2)
    pts = _cloud(rng, 9000)
    grams = encode_point_frame(pts, 12.5, 7)
    assert len(grams) == 3 and POINT_HEADER_BYTES == 28
    # golden header: magic, version 1, flags 0, seq 7, t 12.5, chunk 0 of 3, 4000 points
    assert grams[0][:28].hex() == "46435031" "0100" "0000" "07000000" "0000000000002940" "0000" "0300" "a00f0000"
    src = open_lidar_source("udp:0", sensor_id="any")
    try:
        _send_all(src.port, [grams[2], b"junk", grams[0][:100], grams[0], grams[1]])
        sw = src.read(2.0)
        assert sw is not None and sw.t == 12.5
        np.testing.assert_array_equal(sw.points, pts)
        assert src.stats["dropped"] == 2
    finally:
        src.close()


def test_assembler_drops_incomplete_frames():
    a = PointFrameAssembler()
    f1 = encode_point_frame(np.ones((5000, 3)), 1.0, 1)
    f2 = encode_point_frame(np.ones((10, 3)), 2.0, 2)
    assert a.feed(f1[0]) == []
    out = a.feed(f2[0])
    assert len(out) == 1 and out[0].t == 2.0
    assert a.stats["dropped_reasons"] == {"incomplete frame": 1}


@pytest.mark.parametrize("spec", ["velodyne:notaport", "udp:70000", "laser:1", "pcd:/nonexistent/dir"])
def test_bad_specs(spec):
    with pytest.raises(FrameError):
        open_lidar_source(spec)


def test_pcd_folder_to_lidar_persons_end_to_end(tmp_path):
    """What `freecap up --lidar pcd:DIR` runs: folder playback -> LidarPersonsStage -> LidarPersons."""
    from freecap_core.lidar_pose import LidarPersonsStage
    from freecap_core.lidar_scan_sim import ScanConfig, body_spheres, posed_people, scan_spheres

    rng = np.random.default_rng(3)
    gts = []
    for k in range(30):  # 3 s at 10 Hz, two walkers at 6-9 m
        xy = np.array([[6.0, -2.0 + 1.1 * k / 10], [9.0, 2.0 - 1.0 * k / 10]])
        joints, _, h = posed_people(rng, 2, ground_z_m=-1.8, positions_xy=xy, heights_m=[1.7, 1.8],
                                    yaw_rad=[np.pi, 0.0], kinds=("walk",))
        c, r = body_spheres(joints, h)
        pts, _ = scan_spheres(c, r, ground_z_m=-1.8, config=ScanConfig(beams=32), rng=rng, full_ground=True)
        (tmp_path / f"{k:04d}.pcd").write_bytes(encode_pcd(pts))
        gts.append(joints)
    stage = LidarPersonsStage()
    ids = set()
    errs = []
    for sweep in open_lidar_source(f"pcd:{tmp_path}", realtime=False):
        persons = stage.process(sweep)
        if sweep.t <= 2.05:
            continue
        assert persons.num_persons == 2
        ids |= set(persons.track_ids.tolist())
        gt = gts[sweep.seq]
        d = np.linalg.norm(persons.joints[:, None, 0, :2] - gt[None, :, 0, :2], axis=-1)
        for i, j in enumerate(d.argmin(axis=1)):
            errs.append(np.linalg.norm(persons.joints[i] - gt[j], axis=1).mean())
    assert len(ids) == 2  # stable ids
    # world-frame joint error of our model on unseen walkers at 6-9 m with 32 beams; measured
    # 0.048-0.056 m over seeds 3-5 (0.055-0.070 with the previous model); 0.15 m leaves room
    assert np.mean(errs) < 0.15, np.mean(errs)
