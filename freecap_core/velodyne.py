"""Velodyne VLP-16 / VLP-32C data packets -> points -> full sweeps (:class:`LidarSweep`).

Decoded from the published packet structure (VLP-16 and VLP-32C user manuals, "Data Packet
Structure"): every UDP data packet (port 2368) carries a **1206-byte payload**:

- 12 data blocks of 100 bytes: flag ``0xFF 0xEE``, azimuth ``uint16`` little-endian in
  hundredths of a degree (0..35999), then 32 channel records of 3 bytes: distance ``uint16``
  LE in **2 mm** units (0 = no return) and calibrated reflectivity ``uint8``;
- a 4-byte timestamp ``uint32`` LE: microseconds past the top of the hour, the time of the
  first firing in the packet;
- 2 factory bytes: return mode (``0x37`` strongest, ``0x38`` last, ``0x39`` dual) and product
  id (``0x22`` VLP-16, ``0x28`` VLP-32C).

A 1248-byte buffer (payload with its 42-byte Ethernet/IP/UDP headers, as stored in pcap files)
is accepted too. VLP-16: each block holds two firing sequences of 16 lasers (channels 0-15,
then 16-31 for the second sequence); a laser fires every 2.304 us and a sequence lasts 55.296
us, so the azimuth of each firing is interpolated between this block's and the next block's
azimuth. VLP-32C: each block holds one sequence of 32 lasers fired in pairs (laser ``i`` at
``(i // 2) * 2.304`` us) plus a per-laser azimuth offset. In dual-return mode the two blocks of a
pair share one azimuth and the next pair gives the step.

Coordinates: the manual's sensor frame has Y along azimuth 0 and X to the right,
``X = R cos(w) sin(a)``, ``Y = R cos(w) cos(a)``, ``Z = R sin(w)``. FreeCap's LiDAR frame is x
forward, y left, z up (docs/conventions.md), so ``x = Y``, ``y = -X``, ``z = Z`` (+ the
VLP-16's per-laser vertical offset). Metres.

Sweeps are cut where the azimuth wraps past ``cut_azimuth_deg`` (default 0). The first, partial
sweep after start-up is discarded; malformed packets (wrong size, bad block flag) are dropped
and counted in :attr:`VelodyneDecoder.stats`, never raised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import FrameError
from .frames import LidarSweep

PAYLOAD_BYTES = 1206
PCAP_HEADER_BYTES = 42
BLOCKS = 12
CHANNELS = 32
BLOCK_FLAG = 0xEEFF  # bytes 0xFF 0xEE read as uint16 little-endian
DISTANCE_UNIT_M = 0.002
FIRING_US = 2.304
SEQUENCE_US = 55.296
RETURN_MODES = {0x37: "strongest", 0x38: "last", 0x39: "dual"}
PRODUCT_IDS = {0x22: "VLP-16", 0x28: "VLP-32C"}

#: VLP-16 laser id -> vertical angle (deg) and vertical offset (mm), VLP-16 manual Table 9-1.
VLP16_VERTICAL_DEG = np.array([-15, 1, -13, 3, -11, 5, -9, 7, -7, 9, -5, 11, -3, 13, -1, 15], dtype=float)
VLP16_VERTICAL_OFFSET_MM = np.array(
    [11.2, -0.7, 9.7, -2.2, 8.1, -3.7, 6.6, -5.1, 5.1, -6.6, 3.7, -8.1, 2.2, -9.7, 0.7, -11.2])
#: VLP-32C laser id -> vertical angle (deg) and azimuth offset (deg), VLP-32C manual Table 9-2.
VLP32C_VERTICAL_DEG = np.array([
    -25, -1, -1.667, -15.639, -11.31, 0, -0.667, -8.843, -7.254, 0.333, -0.333, -6.148, -5.333, 1.333, 0.667, -4,
    -4.667, 1.667, 1, -3.667, -3.333, 3.333, 2.333, -2.667, -3, 7, 4.667, -2.333, -2, 15, 10.333, -1.333])
VLP32C_AZIMUTH_OFFSET_DEG = np.array([
    1.4, -4.2, 1.4, -1.4, 1.4, -1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2, -1.4, 4.2, -1.4,
    1.4, -4.2, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4, 1.4, -1.4, 1.4, -4.2, 4.2, -1.4, 1.4, -1.4])

_CH_DT = np.dtype([("dist", "<u2"), ("refl", "u1")])
_RAW_BLOCK = np.dtype([("flag", "<u2"), ("azimuth", "<u2"), ("ch", _CH_DT, (CHANNELS,))])
_PACKET_DT = np.dtype([("blocks", _RAW_BLOCK, (BLOCKS,)), ("timestamp", "<u4"), ("mode", "u1"), ("product", "u1")])


@dataclass(frozen=True)
class VelodyneModel:
    """Per-model geometry of the 32 channel slots of one block (slot = position in the block).

    vertical_deg, vertical_offset_m, azimuth_offset_deg: (32,) per slot; time_us (32,) firing
    time of each slot after the block's first firing; block_us the time between blocks;
    azimuth_frac (32,) the fraction of the azimuth step to the next block at each slot's firing.
    """

    name: str
    vertical_deg: np.ndarray
    vertical_offset_m: np.ndarray
    azimuth_offset_deg: np.ndarray
    time_us: np.ndarray
    block_us: float
    azimuth_frac: np.ndarray


def _vlp16() -> VelodyneModel:
    slot = np.arange(CHANNELS)
    laser = slot % 16
    seq = slot // 16
    t = seq * SEQUENCE_US + laser * FIRING_US
    return VelodyneModel("VLP-16", VLP16_VERTICAL_DEG[laser], VLP16_VERTICAL_OFFSET_MM[laser] / 1000.0,
                         np.zeros(CHANNELS), t, 2 * SEQUENCE_US, t / (2 * SEQUENCE_US))


def _vlp32c() -> VelodyneModel:
    slot = np.arange(CHANNELS)
    t = (slot // 2) * FIRING_US
    return VelodyneModel("VLP-32C", VLP32C_VERTICAL_DEG.copy(), np.zeros(CHANNELS), VLP32C_AZIMUTH_OFFSET_DEG.copy(),
                         t, SEQUENCE_US, t / SEQUENCE_US)


MODELS = {"VLP-16": _vlp16(), "VLP-32C": _vlp32c()}


@dataclass(frozen=True)
class DecodedPacket:
    """Points of one packet in firing order: xyz (M, 3) metres (FreeCap LiDAR frame),
    intensity (M,), azimuth_deg (M,) in [0, 360) of each return (with the laser's azimuth
    offset), firing_azimuth_deg (M,) the head's interpolated azimuth at the firing (monotonic;
    used to cut sweeps), t (M,) seconds since the top of the hour, laser (M,) laser id; plus
    the packet's return mode and product names."""

    xyz: np.ndarray
    intensity: np.ndarray
    azimuth_deg: np.ndarray
    firing_azimuth_deg: np.ndarray
    t: np.ndarray
    laser: np.ndarray
    return_mode: str
    product: str


def decode_packet(payload: bytes, model: str = "VLP-16") -> DecodedPacket:
    """Decode one data packet -> :class:`DecodedPacket`. Raises FrameError when it is malformed.

    Returns all returns with distance > 0 in firing order (block, then slot).
    """
    if model not in MODELS:
        raise FrameError(f"velodyne: unknown model {model!r}; use one of {', '.join(MODELS)}")
    buf = bytes(payload)
    if len(buf) == PAYLOAD_BYTES + PCAP_HEADER_BYTES:
        buf = buf[PCAP_HEADER_BYTES:]
    if len(buf) != PAYLOAD_BYTES:
        raise FrameError(f"velodyne: packet of {len(buf)} bytes, a data packet is {PAYLOAD_BYTES} "
                         "(truncated, or a 512-byte position packet on the wrong port)")
    pkt = np.frombuffer(buf, dtype=_PACKET_DT, count=1)[0]
    blocks = pkt["blocks"]
    if np.any(blocks["flag"] != BLOCK_FLAG):
        bad = int(np.flatnonzero(blocks["flag"] != BLOCK_FLAG)[0])
        raise FrameError(f"velodyne: block {bad} flag is 0x{int(blocks['flag'][bad]):04x}, expected bytes FF EE")
    az = blocks["azimuth"].astype(np.float64)
    if np.any(az >= 36000):
        raise FrameError(f"velodyne: azimuth {int(az.max())} >= 36000 (hundredths of a degree)")
    mode = RETURN_MODES.get(int(pkt["mode"]), "strongest")
    geo = MODELS[model]
    step = 2 if mode == "dual" else 1
    gap = np.empty(BLOCKS)
    gap[: BLOCKS - step] = np.mod(az[step:] - az[:-step], 36000.0)
    gap[BLOCKS - step:] = gap[BLOCKS - 2 * step] if BLOCKS > 2 * step else 0.0
    gap = np.where(gap > 1000, np.median(gap), gap)  # a lost packet inside a block pair: no wild steps
    block_index = np.arange(BLOCKS) // step
    t_block_us = block_index * geo.block_us
    firing = np.mod((az[:, None] + gap[:, None] * geo.azimuth_frac[None, :]) / 100.0, 360.0)
    azimuth = np.mod(firing + geo.azimuth_offset_deg[None, :], 360.0)
    dist = blocks["ch"]["dist"].astype(np.float64) * DISTANCE_UNIT_M
    refl = blocks["ch"]["refl"].astype(np.float32)
    if mode == "dual":  # the second block of a pair repeats identical returns: keep them once
        dup = np.zeros_like(dist, dtype=bool)
        dup[1::2] = dist[1::2] == dist[0::2]
        dist = np.where(dup, 0.0, dist)
    omega = np.deg2rad(geo.vertical_deg)[None, :]
    alpha = np.deg2rad(azimuth)
    xy = dist * np.cos(omega)
    x_v = xy * np.sin(alpha)
    y_v = xy * np.cos(alpha)
    z = dist * np.sin(omega) + geo.vertical_offset_m[None, :]
    keep = (dist > 0).reshape(-1)
    xyz = np.stack([y_v, -x_v, z], axis=-1).reshape(-1, 3)[keep]
    t = (float(pkt["timestamp"]) + t_block_us[:, None] + geo.time_us[None, :]).reshape(-1)[keep] * 1e-6
    laser = np.broadcast_to(np.arange(CHANNELS) % (16 if model == "VLP-16" else 32), dist.shape).reshape(-1)[keep]
    return DecodedPacket(xyz, refl.reshape(-1)[keep], azimuth.reshape(-1)[keep], firing.reshape(-1)[keep], t, laser.astype(np.int16), mode,
                         PRODUCT_IDS.get(int(pkt["product"]), f"0x{int(pkt['product']):02x}"))


class VelodyneDecoder:
    """Stateful packet stream -> full sweeps. One per sensor; not thread-safe.

    ``feed(payload)`` returns the list (usually empty, sometimes one) of sweeps completed by
    this packet. Sweep ``t`` is the time of its first point in seconds: the packet clock
    (microseconds past the hour) unwrapped across hours, so it is monotonic.

    ``stats``: packets, points, sweeps, dropped (malformed packets), dropped_reasons
    (reason -> count), partial (sweeps discarded because they started mid-rotation).
    """

    def __init__(self, sensor_id: str = "velodyne", model: str = "VLP-16", *, cut_azimuth_deg: float = 0.0,
                 min_points: int = 1):
        if model not in MODELS:
            raise FrameError(f"velodyne: unknown model {model!r}; use one of {', '.join(MODELS)}")
        self.sensor_id = sensor_id
        self.model = model
        self.cut = float(cut_azimuth_deg) % 360.0
        self.min_points = int(min_points)
        self._parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._last_rel = None  # last azimuth relative to the cut, degrees
        self._started = False  # True once a wrap has been seen (we are on a full sweep)
        self._hour_base = 0.0
        self._last_raw_t = None
        self._seq = 0
        self.stats = {"packets": 0, "points": 0, "sweeps": 0, "dropped": 0, "partial": 0, "dropped_reasons": {}}

    def _drop(self, reason: str) -> None:
        self.stats["dropped"] += 1
        r = self.stats["dropped_reasons"]
        r[reason] = r.get(reason, 0) + 1

    def feed(self, payload: bytes) -> list[LidarSweep]:
        """Add one UDP payload; return the sweeps it completed (malformed packets are counted, not raised)."""
        try:
            pk = decode_packet(payload, self.model)
        except FrameError as exc:
            msg = str(exc)
            self._drop("bad block flag" if "flag" in msg else "bad azimuth" if "azimuth" in msg else
                       "wrong size" if "bytes" in msg else "malformed")
            return []
        self.stats["packets"] += 1
        if len(pk.t) == 0:
            return []
        raw0 = float(pk.t[0])
        if self._last_raw_t is not None and raw0 < self._last_raw_t - 1800.0:
            self._hour_base += 3600.0
        self._last_raw_t = raw0
        t = pk.t + self._hour_base
        rel = np.mod(pk.firing_azimuth_deg - self.cut, 360.0)
        prev = np.concatenate([[rel[0] if self._last_rel is None else self._last_rel], rel[:-1]])
        wraps = np.flatnonzero(rel < prev - 180.0)  # azimuth jumped back across the cut
        self._last_rel = float(rel[-1])
        pts = np.concatenate([pk.xyz, pk.intensity[:, None]], axis=1).astype(np.float32)
        out: list[LidarSweep] = []
        start = 0
        for w in wraps:
            self._parts.append((pts[start:w], t[start:w], rel[start:w]))
            sweep = self._emit()
            if sweep is not None:
                out.append(sweep)
            start = int(w)
        self._parts.append((pts[start:], t[start:], rel[start:]))
        return out

    def _emit(self) -> LidarSweep | None:
        parts, self._parts = self._parts, []
        full = self._started
        self._started = True
        if not full:
            self.stats["partial"] += 1
            return None
        pts = np.concatenate([p[0] for p in parts]) if parts else np.zeros((0, 4), np.float32)
        if len(pts) < self.min_points:
            self._drop("empty sweep")
            return None
        t0 = float(min(p[1][0] for p in parts if len(p[1])))
        self.stats["points"] += len(pts)
        self.stats["sweeps"] += 1
        sweep = LidarSweep(self.sensor_id, t0, self._seq, pts)
        self._seq += 1
        return sweep


__all__ = ["VelodyneDecoder", "DecodedPacket", "decode_packet", "MODELS", "VelodyneModel", "PAYLOAD_BYTES",
           "VLP16_VERTICAL_DEG", "VLP32C_VERTICAL_DEG", "VLP32C_AZIMUTH_OFFSET_DEG", "VLP16_VERTICAL_OFFSET_MM"]
