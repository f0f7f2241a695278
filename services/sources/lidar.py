"""LiDAR sources: point-cloud files played back at the sensor rate, Velodyne UDP, a simple UDP point format.

Every source is an iterator of :class:`freecap_core.frames.LidarSweep` with ``stats`` (a dict of
counters) and ``close()``. A corrupt file, a truncated packet or an empty sweep is dropped and
counted (``stats["dropped"]``, reasons in ``stats["dropped_reasons"]``), never fatal.

Specs understood by :func:`open_lidar_source` (what ``freecap up --lidar SPEC`` passes):

| spec | source |
|---|---|
| ``pcd:DIR`` / ``files:DIR`` / ``DIR`` | :class:`FilePlayback` over the folder's ``.pcd .ply .bin .npy .npz`` files (sorted by name) |
| ``pcd:FILE`` | one file, one sweep |
| ``velodyne:PORT`` or ``velodyne:PORT:VLP-32C`` | :class:`VelodyneReceiver` (default model VLP-16) |
| ``udp:PORT`` | :class:`PointFrameReceiver` (the FreeCap point-frame format below) |

**Timestamps of file playback**: from ``timestamps.txt`` or KITTI's ``times.txt`` in the folder
(one number of seconds per line, in file order) when present, else ``k / rate_hz``. With
``realtime=True`` sweeps are released at their timestamps' pace (from the first one).

**FreeCap UDP point-frame format** (little-endian), for any sensor without a native decoder:
one frame is split into datagrams of at most ``max_points`` points, each
``header (28 B) + n x (x, y, z, intensity) float32``::

    offset  size  field
    0       4     magic b"FCP1"
    4       2     version (uint16) = 1
    6       2     flags (uint16) = 0
    8       4     frame sequence number (uint32)
    12      8     frame time, seconds on the sensor clock (float64)
    20      2     chunk index (uint16), 0-based
    22      2     chunk count (uint16), >= 1
    24      4     n points in this datagram (uint32)
    28      16n   points: x, y, z metres (LiDAR frame, z up), intensity

A frame is emitted when all its chunks have arrived; an incomplete frame is dropped (counted)
when a later frame completes.
"""

from __future__ import annotations

import socket
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from freecap_core.errors import FrameError
from freecap_core.frames import LidarSweep
from freecap_core.pointcloud_io import SUFFIX_FORMATS, decode_points, format_from_name
from freecap_core.velodyne import VelodyneDecoder

POINT_MAGIC = b"FCP1"
POINT_VERSION = 1
_POINT_HEADER = struct.Struct("<4sHHIdHHI")
POINT_HEADER_BYTES = _POINT_HEADER.size  # 28
DEFAULT_MAX_POINTS = 4000  # 28 + 16 * 4000 = 64028 B < the 65507 B UDP limit
VELODYNE_DATA_PORT = 2368


def _new_stats() -> dict:
    return {"sweeps": 0, "points": 0, "dropped": 0, "dropped_reasons": {}}


def _drop(stats: dict, reason: str) -> None:
    stats["dropped"] += 1
    stats["dropped_reasons"][reason] = stats["dropped_reasons"].get(reason, 0) + 1


# ------------------------------------------------------------------------ file playback
def list_point_files(directory: str | Path) -> list[Path]:
    """Point-cloud files in ``directory`` (supported suffixes), sorted by name."""
    d = Path(directory)
    if not d.is_dir():
        raise FrameError(f"{d}: not a folder of point clouds")
    return sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in SUFFIX_FORMATS)


def read_point_file(path: str | Path) -> np.ndarray:
    """Read and decode one point-cloud file -> (N, 4) float32 (FrameError when corrupt)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise FrameError(f"{p}: cannot read ({exc})") from None
    return decode_points(data, format_from_name(p.name))


def _read_timestamps(directory: Path, n: int) -> np.ndarray | None:
    for name in ("timestamps.txt", "times.txt"):
        f = directory / name
        if f.is_file():
            try:
                vals = np.array([float(x.split()[0]) for x in f.read_text().splitlines() if x.strip()])
            except (ValueError, IndexError):
                raise FrameError(f"{f}: every line must start with a number of seconds") from None
            if len(vals) < n:
                raise FrameError(f"{f}: {len(vals)} timestamps for {n} point files")
            return vals[:n]
    return None


class FilePlayback:
    """Play a folder of point clouds (or one file) as sweeps.

    rate_hz: sensor rate when the folder has no timestamps file. realtime: pace sweeps at their
    timestamps (``clock``/``sleep`` are injectable for tests). loop: start again at the end
    (timestamps keep increasing by one period per loop).
    """

    def __init__(self, path: str | Path, *, sensor_id: str = "lidar0", rate_hz: float = 10.0, realtime: bool = True,
                 loop: bool = False, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep):
        p = Path(path)
        if p.is_file():
            self.files, times = [p], None
        else:
            self.files = list_point_files(p)
            times = _read_timestamps(p, len(self.files))
        if not self.files:
            raise FrameError(f"{p}: no point-cloud files ({', '.join(SUFFIX_FORMATS)})")
        if not 0.1 <= rate_hz <= 100:
            raise FrameError(f"rate_hz: {rate_hz} outside 0.1-100 Hz")
        self.times = times if times is not None else np.arange(len(self.files)) / float(rate_hz)
        self.sensor_id, self.realtime, self.loop = sensor_id, realtime, loop
        self.period = float(np.median(np.diff(self.times))) if len(self.times) > 1 else 1.0 / rate_hz
        self._clock, self._sleep = clock, sleep
        self._closed = False
        self.stats = _new_stats()

    def close(self) -> None:
        self._closed = True

    def __iter__(self) -> Iterator[LidarSweep]:
        start_wall = None
        t_first = float(self.times[0])
        offset, seq = 0.0, 0
        while not self._closed:
            for path, t in zip(self.files, self.times):
                if self._closed:
                    return
                t = float(t) + offset
                try:
                    pts = read_point_file(path)
                except FrameError as exc:
                    _drop(self.stats, "corrupt file")
                    self.stats["last_error"] = str(exc)
                    continue
                if len(pts) == 0:
                    _drop(self.stats, "empty sweep")
                    continue
                try:
                    sweep = LidarSweep(self.sensor_id, t, seq, pts)
                except FrameError as exc:
                    _drop(self.stats, "invalid sweep")
                    self.stats["last_error"] = str(exc)
                    continue
                if self.realtime:
                    now = self._clock()
                    if start_wall is None:
                        start_wall = now
                    wait = start_wall + (t - t_first) - now
                    if wait > 0:
                        self._sleep(wait)
                seq += 1
                self.stats["sweeps"] += 1
                self.stats["points"] += len(pts)
                yield sweep
            if not self.loop:
                return
            offset += float(self.times[-1] - self.times[0]) + self.period


# ---------------------------------------------------------------------------- UDP base
class _UdpSource:
    def __init__(self, port: int, host: str = "0.0.0.0", *, recv_buffer: int = 8 << 20):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer)
        except OSError:
            pass
        self.sock.bind((host, int(port)))
        self.port = self.sock.getsockname()[1]
        self._closed = False
        self._pending: list[LidarSweep] = []
        self.stats = _new_stats()
        self.stats["datagrams"] = 0

    def close(self) -> None:
        self._closed = True
        self.sock.close()

    def _handle(self, datagram: bytes) -> list[LidarSweep]:
        raise NotImplementedError

    def read(self, timeout: float | None = 1.0) -> LidarSweep | None:
        """Next complete sweep, or None when none completes within ``timeout`` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._pending and not self._closed:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None
            self.sock.settimeout(left if left is not None else 0.5)
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            except OSError:
                if self._closed:
                    return None
                raise
            self.stats["datagrams"] += 1
            for sw in self._handle(data):
                self.stats["sweeps"] += 1
                self.stats["points"] += len(sw.points)
                self._pending.append(sw)
        return self._pending.pop(0) if self._pending else None

    def __iter__(self) -> Iterator[LidarSweep]:
        while not self._closed:
            sw = self.read(0.5)
            if sw is not None:
                yield sw


class VelodyneReceiver(_UdpSource):
    """Velodyne VLP-16/VLP-32C data packets on a UDP port (2368 by default) -> sweeps."""

    def __init__(self, port: int = VELODYNE_DATA_PORT, *, model: str = "VLP-16", sensor_id: str = "lidar0",
                 host: str = "0.0.0.0"):
        self.decoder = VelodyneDecoder(sensor_id, model)
        super().__init__(port, host)

    def _handle(self, datagram: bytes) -> list[LidarSweep]:
        out = self.decoder.feed(datagram)
        d = self.decoder.stats
        self.stats["dropped"] = d["dropped"]
        self.stats["dropped_reasons"] = dict(d["dropped_reasons"])
        self.stats["partial"] = d["partial"]
        return out


# ------------------------------------------------------------------ FreeCap point frames
def encode_point_frame(points: np.ndarray, t: float, seq: int, *, max_points: int = DEFAULT_MAX_POINTS) -> list[bytes]:
    """One sweep (N, 3|4) -> datagrams of the FreeCap point-frame format (module docstring)."""
    p = np.asarray(points, dtype="<f4")
    if p.ndim != 2 or p.shape[1] not in (3, 4):
        raise FrameError(f"points: expected (N, 3) or (N, 4), got {p.shape}")
    if p.shape[1] == 3:
        p = np.c_[p, np.zeros(len(p), "<f4")]
    if not 1 <= max_points <= DEFAULT_MAX_POINTS:
        raise FrameError(f"max_points: {max_points} outside 1..{DEFAULT_MAX_POINTS}")
    chunks = [p[i:i + max_points] for i in range(0, max(len(p), 1), max_points)] or [p]
    if len(chunks) > 0xFFFF:
        raise FrameError(f"points: {len(p)} points need {len(chunks)} datagrams, more than 65535")
    return [_POINT_HEADER.pack(POINT_MAGIC, POINT_VERSION, 0, seq & 0xFFFFFFFF, float(t), k, len(chunks), len(c))
            + c.tobytes() for k, c in enumerate(chunks)]


class PointFrameAssembler:
    """Datagrams of the point-frame format -> sweeps (stateful; drops and counts bad ones)."""

    def __init__(self, sensor_id: str = "lidar0"):
        self.sensor_id = sensor_id
        self._frames: dict[int, dict] = {}
        self._seq = 0
        self.stats = _new_stats()

    def feed(self, datagram: bytes) -> list[LidarSweep]:
        if len(datagram) < POINT_HEADER_BYTES:
            _drop(self.stats, "short datagram")
            return []
        magic, ver, _flags, seq, t, k, count, n = _POINT_HEADER.unpack_from(datagram)
        if magic != POINT_MAGIC:
            _drop(self.stats, "bad magic")
            return []
        if ver != POINT_VERSION:
            _drop(self.stats, f"unknown version {ver}")
            return []
        if count < 1 or k >= count or len(datagram) != POINT_HEADER_BYTES + 16 * n or not np.isfinite(t):
            _drop(self.stats, "truncated or inconsistent datagram")
            return []
        fr = self._frames.setdefault(seq, {"t": t, "count": count, "parts": {}})
        fr["parts"][k] = np.frombuffer(datagram, "<f4", count=4 * n, offset=POINT_HEADER_BYTES).reshape(n, 4)
        if len(fr["parts"]) < fr["count"]:
            return []
        del self._frames[seq]
        for old in [s for s in self._frames if s < seq or s - seq > 1 << 31]:  # older, incomplete frames
            del self._frames[old]
            _drop(self.stats, "incomplete frame")
        pts = np.concatenate([fr["parts"][i] for i in range(fr["count"])])
        pts = pts[np.all(np.isfinite(pts[:, :3]), axis=1)]
        if len(pts) == 0:
            _drop(self.stats, "empty sweep")
            return []
        try:
            sweep = LidarSweep(self.sensor_id, float(fr["t"]), self._seq, pts)
        except FrameError:
            _drop(self.stats, "invalid sweep")
            return []
        self._seq += 1
        return [sweep]


class PointFrameReceiver(_UdpSource):
    """FreeCap point frames on a UDP port -> sweeps."""

    def __init__(self, port: int, *, sensor_id: str = "lidar0", host: str = "0.0.0.0"):
        self.assembler = PointFrameAssembler(sensor_id)
        super().__init__(port, host)

    def _handle(self, datagram: bytes) -> list[LidarSweep]:
        out = self.assembler.feed(datagram)
        self.stats["dropped"] = self.assembler.stats["dropped"]
        self.stats["dropped_reasons"] = dict(self.assembler.stats["dropped_reasons"])
        return out


# ----------------------------------------------------------------------------- specs
def open_lidar_source(spec: str, *, sensor_id: str = "lidar0", rate_hz: float = 10.0, realtime: bool = True,
                      loop: bool = False, host: str = "0.0.0.0"):
    """Open a LiDAR source from a spec string (table in the module docstring)."""
    kind, _, rest = str(spec).partition(":")
    if not rest:
        kind, rest = "files", kind
    kind = kind.lower()
    if kind in ("pcd", "files", "dir", "ply", "bin", "kitti", "npy", "npz"):
        return FilePlayback(rest, sensor_id=sensor_id, rate_hz=rate_hz, realtime=realtime, loop=loop)
    if kind in ("velodyne", "vlp16", "vlp32c"):
        port_s, _, model = rest.partition(":")
        model = model or ("VLP-32C" if kind == "vlp32c" else "VLP-16")
        return VelodyneReceiver(_port(port_s, spec), model=model.upper(), sensor_id=sensor_id, host=host)
    if kind == "udp":
        return PointFrameReceiver(_port(rest, spec), sensor_id=sensor_id, host=host)
    raise FrameError(f"lidar source {spec!r}: use pcd:DIR, velodyne:PORT[:MODEL] or udp:PORT")


def _port(s: str, spec: str) -> int:
    try:
        port = int(s)
    except ValueError:
        raise FrameError(f"lidar source {spec!r}: {s!r} is not a UDP port number") from None
    if not 0 <= port <= 65535:
        raise FrameError(f"lidar source {spec!r}: port {port} outside 0-65535")
    return port


__all__ = ["open_lidar_source", "FilePlayback", "VelodyneReceiver", "PointFrameReceiver", "PointFrameAssembler",
           "encode_point_frame", "list_point_files", "read_point_file", "POINT_HEADER_BYTES", "VELODYNE_DATA_PORT"]
