"""Velodyne decoding against packets built here from the manuals' packet layout (struct, not the decoder)."""

import struct

import numpy as np
import pytest

from freecap_core.velodyne import (
    VLP16_VERTICAL_DEG,
    VLP16_VERTICAL_OFFSET_MM,
    VLP32C_AZIMUTH_OFFSET_DEG,
    VLP32C_VERTICAL_DEG,
    VelodyneDecoder,
    decode_packet,
)


def build_packet(azimuths_cdeg, dist_units, refl, timestamp_us, *, mode=0x37, product=0x22):
    """12 blocks of [FF EE][azimuth u16 LE][32 x (distance u16 LE in 2 mm, reflectivity u8)] + ts u32 + 2 bytes."""
    out = bytearray()
    for b in range(12):
        out += b"\xff\xee" + struct.pack("<H", int(azimuths_cdeg[b]) % 36000)
        for c in range(32):
            out += struct.pack("<HB", int(dist_units[b][c]), int(refl[b][c]))
    out += struct.pack("<I", int(timestamp_us)) + bytes([mode, product])
    assert len(out) == 1206  # the published payload size; a test-construction check, not an input check
    return bytes(out)


def _expected_xyz(r, omega_deg, alpha_deg, voff_m=0.0):
    w, a = np.deg2rad(omega_deg), np.deg2rad(alpha_deg)
    X, Y, Z = r * np.cos(w) * np.sin(a), r * np.cos(w) * np.cos(a), r * np.sin(w) + voff_m
    return np.array([Y, -X, Z])  # FreeCap: x forward (Velodyne Y), y left (-X), z up


def test_vlp16_point_geometry_and_interpolation():
    # blocks 0.2 deg apart (600 rpm at 10 Hz), first at 90 deg; channel 0 of block 0 and
    # channel 16 (laser 0, 2nd firing sequence) of block 3 with known ranges
    az = 9000 + 20 * np.arange(12)
    dist = np.zeros((12, 32), int)
    refl = np.zeros((12, 32), int)
    dist[0, 0], refl[0, 0] = 5000, 77   # 10.000 m, laser 0 (-15 deg)
    dist[3, 16 + 5], refl[3, 16 + 5] = 2500, 12  # 5.000 m, laser 5 (+5 deg), 2nd sequence
    pk = decode_packet(build_packet(az, dist, refl, 1_000_000), "VLP-16")
    assert pk.xyz.shape == (2, 3) and pk.product == "VLP-16" and pk.return_mode == "strongest"
    np.testing.assert_allclose(pk.xyz[0], _expected_xyz(10.0, -15, 90.0, 0.0112), atol=1e-9)
    # 2nd sequence, laser 5: fires (55.296 + 5 * 2.304) us after the block start; the block's
    # azimuth step (0.2 deg) spans two sequences (110.592 us)
    frac = (55.296 + 5 * 2.304) / 110.592
    np.testing.assert_allclose(pk.azimuth_deg[1], 90.6 + 0.2 * frac, atol=1e-9)
    np.testing.assert_allclose(pk.xyz[1], _expected_xyz(5.0, VLP16_VERTICAL_DEG[5], 90.6 + 0.2 * frac,
                                                       VLP16_VERTICAL_OFFSET_MM[5] / 1000), atol=1e-9)
    np.testing.assert_allclose(pk.t, [1.0, 1.0 + (3 * 110.592 + 55.296 + 5 * 2.304) * 1e-6], atol=1e-12)
    np.testing.assert_array_equal(pk.intensity, [77, 12])


def test_vlp32c_azimuth_offsets_and_pair_timing():
    az = 100 * np.arange(12)  # 1 deg per block
    dist = np.full((12, 32), 1000)  # 2 m everywhere
    refl = np.ones((12, 32))
    pk = decode_packet(build_packet(az, dist, refl, 0, product=0x28), "VLP-32C")
    assert len(pk.xyz) == 384 and pk.product == "VLP-32C"
    slot = np.tile(np.arange(32), 12)
    block = np.repeat(np.arange(12), 32)
    firing = block * 1.0 + 1.0 * (slot // 2) * 2.304 / 55.296
    np.testing.assert_allclose(pk.azimuth_deg, np.mod(firing + VLP32C_AZIMUTH_OFFSET_DEG[slot], 360), atol=1e-9)
    exp = _expected_xyz(2.0, VLP32C_VERTICAL_DEG[slot], pk.azimuth_deg).T
    np.testing.assert_allclose(pk.xyz, exp, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(pk.xyz, axis=1), 2.0, atol=1e-9)


def _rotation_packets(rng, n_packets, start_cdeg, step_cdeg=20, t0_us=0, product=0x22):
    """A spinning head: consecutive packets with 12 blocks each, azimuth advancing step per block."""
    pkts, truth = [], []
    for k in range(n_packets):
        az = start_cdeg + step_cdeg * (12 * k + np.arange(12))
        dist = rng.integers(500, 20000, (12, 32))
        dist[rng.random((12, 32)) < 0.1] = 0  # missing returns
        refl = rng.integers(0, 256, (12, 32))
        pkts.append(build_packet(az % 36000, dist, refl, t0_us + k * 12 * 110.592, product=product))
        truth.append(int((dist > 0).sum()))
    return pkts, truth


def test_sweep_assembly_counts_and_drops():
    rng = np.random.default_rng(7)
    # 0.2 deg per block -> 150 packets per rotation; start mid-rotation at 180 deg and run 2.5 turns
    pkts, npts = _rotation_packets(rng, 375, 18000)
    dec = VelodyneDecoder("vlp", "VLP-16")
    sweeps = []
    for i, p in enumerate(pkts):
        sweeps += dec.feed(p)
        if i == 10:
            sweeps += dec.feed(p[:700])  # truncated
        if i == 20:
            bad = bytearray(p)
            bad[100] = 0x00  # block 1 flag broken
            sweeps += dec.feed(bytes(bad))
        if i == 30:
            sweeps += dec.feed(b"\x00" * 512)  # a position packet on the data port
    # first partial half turn discarded; then two full rotations (packets 75..224, 225..374 ends mid-stream)
    assert len(sweeps) == 1 and dec.stats["partial"] == 1
    assert dec.stats["dropped"] == 3 and dec.stats["packets"] == 375
    assert dec.stats["dropped_reasons"] == {"wrong size": 2, "bad block flag": 1}
    # packets 75..224 exactly form one rotation: 0 deg at packet 75 (18000 + 20*12*75 = 36000)
    assert len(sweeps[0].points) == sum(npts[75:225])
    assert sweeps[0].seq == 0 and sweeps[0].sensor_id == "vlp"
    # packet clocks are whole microseconds, and 10% of returns are missing, so the first point
    # may be a few 2.304 us firings after the packet start: 50 us is << one packet (1.3 ms)
    np.testing.assert_allclose(sweeps[0].t, 75 * 12 * 110.592e-6, atol=5e-5)
    az = np.degrees(np.arctan2(-sweeps[0].points[:, 1], sweeps[0].points[:, 0])) % 360
    assert az.min() < 0.5 and az.max() > 359.0


def test_hour_rollover_keeps_time_monotonic():
    rng = np.random.default_rng(8)
    t0 = 3600e6 - 0.35e6  # 0.35 s before the top of the hour; packet clocks wrap to 0 mid-stream
    pkts, _ = _rotation_packets(rng, 500, 0, t0_us=0)  # sweeps 150-299 and 300-449 are full
    dec = VelodyneDecoder("vlp", "VLP-16")
    sweeps = []
    for k, p in enumerate(pkts):
        ts = (t0 + k * 12 * 110.592) % 3600e6
        sweeps += dec.feed(p[:-6] + struct.pack("<I", int(ts)) + p[-2:])
    ts = [s.t for s in sweeps]
    assert len(ts) == 2 and np.all(np.diff(ts) > 0)
    # a rotation of 150 packets lasts 150 * 12 * 110.592 us = 0.199 s
    np.testing.assert_allclose(np.diff(ts), 150 * 12 * 110.592e-6, atol=1e-5)


@pytest.mark.parametrize("bad", [b"", b"\xff\xee" * 10, bytes(1206)])
def test_decode_packet_rejects(bad):
    from freecap_core.errors import FrameError
    with pytest.raises(FrameError):
        decode_packet(bad)


def test_vlp16_dual_return_pairs():
    # dual mode: blocks 2k and 2k+1 are the strongest and last returns of one firing cycle and
    # share its azimuth; consecutive pairs are one cycle (0.2 deg at 600 rpm) apart
    az = 4500 + 20 * (np.arange(12) // 2)
    dist = np.zeros((12, 32), int)
    refl = np.zeros((12, 32), int)
    dist[2, 3], dist[3, 3] = 4000, 4500  # two different returns of laser 3 in cycle 1
    dist[2, 4], dist[3, 4] = 3000, 3000  # identical returns are kept once
    pk = decode_packet(build_packet(az, dist, refl, 0, mode=0x39), "VLP-16")
    assert pk.return_mode == "dual" and len(pk.xyz) == 3
    np.testing.assert_allclose(np.linalg.norm(pk.xyz, axis=1), [8.0, 6.0, 9.0], atol=0.02)  # vertical offsets
    frac3 = 3 * 2.304 / 110.592
    np.testing.assert_allclose(pk.azimuth_deg[[0, 2]], 45.2 + 0.2 * frac3, atol=1e-9)
    np.testing.assert_allclose(pk.t[[0, 2]], (110.592 + 3 * 2.304) * 1e-6, atol=1e-12)
