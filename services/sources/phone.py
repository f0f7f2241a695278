"""Phones as cameras: a join page, a JPEG-over-WebSocket stream, and the hub the ingestor drains.

A phone opens ``http(s)://HOST:PORT/phone?token=TOKEN`` (printed at start-up with a QR code,
:meth:`PhoneHub.announce`), grants camera access and streams JPEG frames to ``/phone/ws``. Each
connected phone becomes a new camera id (``phone-1``, ``phone-2``, ...; a phone that reconnects in
the same browser tab gets its id back). The page shows that it is connected and how many people
the server sees (the consumer reports it with :meth:`PhoneHub.report_people`).

Wire protocol (one WebSocket per phone; documented in docs/cameras.md):

- ``/phone/ws?token=TOKEN``. A wrong or missing token: the socket is closed with code 4403
  ("invalid join token") before any frame is read, and counted (``stats()['refused']``); five wrong
  tokens from one address within a minute block it for a minute (4429, logged once per 5 s).
  Beyond ``max_phones``: 4409. The page retries by itself (back-off up to 10 s; 30 s after 4403/4429).
- phone -> server, first: a text JSON ``{"type": "hello", "client_id", "width", "height",
  "fov_deg", "user_agent"}``.
- server -> phone: ``{"type": "welcome", "camera_id"}``.
- phone -> server, per frame: one binary message ``u32 little-endian header length | header JSON
  (utf-8) | JPEG bytes``; header ``{"seq", "t", "width", "height", "focal_px"}``: ``t`` the capture
  time on the phone's clock (s, epoch), width/height of the JPEG (px), ``focal_px`` the focal
  length in pixels of that JPEG when known (browsers expose no focal length today; the page
  derives it from a ``fov_deg=`` URL parameter when given) else null. The JPEG's own dimensions (its
  SOF marker, read before decoding) must equal width/height, at most :data:`MAX_SIDE_PX` a side and
  :data:`MAX_PIXELS` in all; otherwise the frame is dropped and counted (decompression bombs).
- server -> phone, per frame: ``{"type": "ack", "seq", "people", "dropped"}``. The page keeps at
  most two frames in flight, so a slow network or server slows the phone instead of queueing.

:class:`PhoneHub` keeps a bounded queue per phone (oldest frames dropped and counted); the camera
ingestor drains it (``hub.get(camera_id)`` or ``PhoneSource(hub, camera_id).frames()``, the same
``(t, image)`` iteration as :mod:`services.sources.camera`), runs ``freecap_core.pose2d`` + the 2D
tracker and publishes CameraKeypoints. The page and the WebSocket are served by
:class:`services.sources.phone_server.PhoneServer` in the ingestor's process.
"""

from __future__ import annotations

import hmac
import json
import logging
import secrets
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from ..bus.service import time_base_map
from .camera import lidar_time
from .clock_sync import ClockSync

log = logging.getLogger("freecap.phone")

#: Largest accepted frame message (header + JPEG), bytes.
MAX_FRAME_BYTES = 4 * 1024 * 1024
#: Largest JPEG accepted, by the dimensions in its own header (read before any decoding): a 4K frame.
MAX_SIDE_PX = 4096
MAX_PIXELS = 3840 * 2160
REFUSED_CODE = 4403
#: Close code for a phone beyond ``max_phones`` / a client throttled after wrong tokens.
FULL_CODE, THROTTLED_CODE = 4409, 4429
#: Oldest plausible capture time of a frame on arrival, s: the page keeps at most two frames in flight, so a
#: synced stamp this much before its arrival means the phone's clock jumped (or a bogus ``t``).
MAX_FRAME_AGE_S = 5.0
#: ``hello`` fields kept (longer strings are cut).
MAX_HELLO_STR = 256


def jpeg_dimensions(data: bytes) -> tuple[int, int]:
    """``(width, height)`` from a JPEG's SOF marker, without decoding it; ValueError if there is none.

    Walks the marker segments from SOI (``FFD8``) to the first start-of-frame (``FFC0``-``FFCF`` except
    ``C4``, ``C8``, ``CC``), whose payload is ``precision u8, height u16be, width u16be``."""
    if data[:2] != b"\xff\xd8":
        raise ValueError("payload is not a JPEG")
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise ValueError("corrupt JPEG marker stream")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (seglen,) = struct.unpack_from(">H", data, i + 2)
        if seglen < 2:
            raise ValueError("corrupt JPEG segment length")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 9 > n:
                break
            h, w = struct.unpack_from(">HH", data, i + 5)
            return int(w), int(h)
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            break
        i += 2 + seglen
    raise ValueError("JPEG without a frame header (SOF)")


@dataclass(frozen=True)
class PhoneFrame:
    """One JPEG frame from a phone.

    t: capture time on the phone's clock (s); received_t: host wall clock on arrival (s);
    width, height: of the JPEG (px); focal_px: focal length in pixels of this JPEG or None.
    """

    camera_id: str
    seq: int
    t: float
    width: int
    height: int
    jpeg: bytes
    received_t: float
    focal_px: float | None = None

    def decode(self) -> np.ndarray | None:
        """The (height, width, 3) uint8 BGR image, or None if the JPEG does not decode."""
        img = cv2.imdecode(np.frombuffer(self.jpeg, np.uint8), cv2.IMREAD_COLOR)
        return img

    @property
    def K(self) -> np.ndarray | None:
        """(3, 3) px intrinsics when the focal length is known: principal point at the image centre
        ((w - 1) / 2, (h - 1) / 2 with (0, 0) the centre of the top-left pixel)."""
        if self.focal_px is None:
            return None
        f = float(self.focal_px)
        return np.array([[f, 0, (self.width - 1) / 2], [0, f, (self.height - 1) / 2], [0, 0, 1.0]])


def parse_frame_message(camera_id: str, data: bytes, received_t: float | None = None) -> PhoneFrame:
    """Decode one binary frame message (see the module docstring); raises ValueError if malformed."""
    if len(data) > MAX_FRAME_BYTES:
        raise ValueError(f"frame of {len(data)} bytes exceeds {MAX_FRAME_BYTES}")
    if len(data) < 4:
        raise ValueError("frame shorter than its 4-byte header length")
    (n,) = struct.unpack_from("<I", data, 0)
    if n > 4096 or 4 + n > len(data):
        raise ValueError(f"header length {n} does not fit the {len(data)}-byte message")
    try:
        hdr = json.loads(data[4:4 + n].decode("utf-8"))
        seq, t = int(hdr["seq"]), float(hdr["t"])
        w, h = int(hdr["width"]), int(hdr["height"])
        f = hdr.get("focal_px")
        f = None if f is None else float(f)
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise ValueError(f"bad frame header ({exc})") from None
    if not (np.isfinite(t) and 0 < w <= MAX_SIDE_PX and 0 < h <= MAX_SIDE_PX and w * h <= MAX_PIXELS):
        raise ValueError(f"implausible frame header t={t} size={w}x{h} (at most {MAX_SIDE_PX} px a side, "
                         f"{MAX_PIXELS} px)")
    if f is not None and not (np.isfinite(f) and f > 0):
        f = None
    jpeg = bytes(data[4 + n:])
    jw, jh = jpeg_dimensions(jpeg)  # the JPEG's own size, before anything decodes it (decompression bombs)
    if (jw, jh) != (w, h):
        raise ValueError(f"the JPEG is {jw}x{jh} px, its header says {w}x{h}")
    return PhoneFrame(camera_id, seq, t, w, h, jpeg, time.time() if received_t is None else received_t, f)


def encode_frame_message(*, seq: int, t: float, jpeg: bytes, width: int, height: int,
                         focal_px: float | None = None) -> bytes:
    """The binary frame message a phone sends (for tests and non-browser clients)."""
    hdr = json.dumps({"seq": seq, "t": t, "width": width, "height": height, "focal_px": focal_px}).encode()
    return struct.pack("<I", len(hdr)) + hdr + jpeg


class PhoneHub:
    """Join token, connected phones and one bounded frame queue per phone. Thread-safe.

    token: the per-capture join token (random if None; ``camera-live`` keeps the capture secret's,
    so it survives restarts); queue_size: frames kept per phone (the oldest is dropped and counted when
    full); id_prefix: camera ids are ``<prefix>-<n>``; max_phones: phones connected at once (None: any).
    ``throttle`` (:class:`TokenThrottle`) refuses clients after repeated wrong tokens.
    """

    def __init__(self, token: str | None = None, *, queue_size: int = 2, id_prefix: str = "phone",
                 max_phones: int | None = None):
        if queue_size < 1:
            raise ValueError("PhoneHub: queue_size must be >= 1")
        self.token = token or secrets.token_urlsafe(16)
        self.max_phones = max_phones
        self.throttle = TokenThrottle()
        self.queue_size = queue_size
        self.id_prefix = id_prefix
        self._cond = threading.Condition()
        self._queues: dict[str, deque] = {}
        self._info: dict[str, dict] = {}
        self._by_client: dict[str, str] = {}
        self._people: dict[str, int] = {}
        self._clocks: dict[str, ClockSync] = {}
        self._next = 1
        self._version = 0
        self._counts = {"refused": 0, "bad_frames": 0, "bad_clock": 0, "joined": 0, "left": 0, "full": 0}

    # ------------------------------------------------------------------ access control
    def check_token(self, token: str | None) -> bool:
        """Constant-time comparison with the join token."""
        return bool(token) and hmac.compare_digest(str(token).encode(), self.token.encode())

    def count_refused(self) -> None:
        with self._cond:
            self._counts["refused"] += 1

    def count_bad_frame(self) -> None:
        with self._cond:
            self._counts["bad_frames"] += 1

    def count_bad_clock(self) -> None:
        """A clock message dropped: not JSON, a ``sync`` without a finite ``t0``, a ``sync_result`` without four
        finite times, or a sample :meth:`ClockSync.add_sample` refused (NaN, negative or > 1 s round trip)."""
        with self._cond:
            self._counts["bad_clock"] += 1

    # ------------------------------------------------------------------ membership
    def join(self, client_id: str | None = None, info: dict | None = None) -> str | None:
        """A phone connected: its camera id (the previous one again for a known, disconnected client), or
        None when ``max_phones`` are connected already."""
        client_id = str(client_id)[:64] if client_id else None
        with self._cond:
            if self.max_phones is not None and len(self._queues) >= self.max_phones:
                self._counts["full"] += 1
                return None
            cid = self._by_client.get(client_id) if client_id else None
            if cid is None or cid in self._queues:
                cid = f"{self.id_prefix}-{self._next}"
                self._next += 1
            if client_id:
                self._by_client.pop(client_id, None)
                self._by_client[client_id] = cid
                while len(self._by_client) > 4096:  # remembered reconnects: bounded, oldest forgotten
                    self._by_client.pop(next(iter(self._by_client)))
            self._queues[cid] = deque(maxlen=self.queue_size)
            self._info[cid] = {"joined_t": time.time(), "frames": 0, "dropped": 0, "last_t": None,
                               "width": None, "height": None, "focal_px": None, **(info or {})}
            self._counts["joined"] += 1
            self._version += 1
            self._cond.notify_all()
        log.info("phone %s joined", cid)
        return cid

    def leave(self, camera_id: str) -> None:
        """A phone disconnected: its queue is discarded and it no longer appears in :meth:`cameras`."""
        with self._cond:
            if self._queues.pop(camera_id, None) is not None:
                self._info.pop(camera_id, None)
                self._people.pop(camera_id, None)
                self._counts["left"] += 1
                self._version += 1
                self._cond.notify_all()
        log.info("phone %s left", camera_id)

    def cameras(self) -> list[str]:
        """Ids of the phones connected now."""
        with self._cond:
            return sorted(self._queues)

    def wait_for_change(self, version: int, timeout: float | None = None) -> int:
        """Block until the set of phones differs from ``version`` (or timeout); returns the new version.

        Start with ``v = hub.version`` and loop ``v = hub.wait_for_change(v, 1.0)``."""
        with self._cond:
            self._cond.wait_for(lambda: self._version != version, timeout)
            return self._version

    @property
    def version(self) -> int:
        with self._cond:
            return self._version

    # ------------------------------------------------------------------ frames
    def put(self, frame: PhoneFrame) -> bool:
        """Queue a frame of a connected phone; False if that phone is not connected."""
        with self._cond:
            q = self._queues.get(frame.camera_id)
            if q is None:
                return False
            info = self._info[frame.camera_id]
            if len(q) == q.maxlen:
                info["dropped"] += 1
            q.append(frame)
            info["frames"] += 1
            info.update(last_t=frame.t, width=frame.width, height=frame.height, focal_px=frame.focal_px)
            self._cond.notify_all()
            return True

    def get(self, camera_id: str, timeout: float | None = None) -> PhoneFrame | None:
        """The oldest queued frame of a phone, waiting up to ``timeout`` s; None if none came or the
        phone is gone."""
        with self._cond:
            self._cond.wait_for(lambda: camera_id not in self._queues or self._queues[camera_id], timeout)
            q = self._queues.get(camera_id)
            return q.popleft() if q else None

    def report_people(self, camera_id: str, count: int) -> None:
        """How many people the consumer found in the phone's latest frame (shown on the page)."""
        with self._cond:
            if camera_id in self._queues:
                self._people[camera_id] = int(count)

    def clock(self, camera_id: str) -> ClockSync:
        """The phone's clock against the host's (:mod:`services.sources.clock_sync`), kept per camera id."""
        with self._cond:
            return self._clocks.setdefault(camera_id, ClockSync())

    def people(self, camera_id: str) -> int | None:
        with self._cond:
            return self._people.get(camera_id)

    def dropped(self, camera_id: str) -> int:
        with self._cond:
            return int(self._info.get(camera_id, {}).get("dropped", 0))

    def stats(self) -> dict:
        """For ``/status``: counts (refused, bad_frames, bad_clock, joined, left, full) and each connected phone's
        frames, drops, last capture time, resolution, focal length and people count. No token."""
        with self._cond:
            phones = {cid: {**self._info[cid], "people": self._people.get(cid), "queued": len(q)}
                      for cid, q in self._queues.items()}
            return {**self._counts, "connected": len(phones), "phones": phones}

    # ------------------------------------------------------------------ start-up banner
    def join_url(self, base_url: str) -> str:
        """``base_url`` (e.g. ``https://192.168.1.20:8000``) -> the join URL with the token."""
        return f"{base_url.rstrip('/')}/phone?token={self.token}"

    def announce(self, base_url: str, stream=None, qr: bool = True) -> str:
        """Print the join URL (and a terminal QR code of it) to ``stream`` (stderr); returns the URL."""
        url = self.join_url(base_url)
        out = stream or sys.stderr
        text = f"\nPhones join at: {url}\n"
        if qr:
            try:
                text += qr_terminal(url) + "\n"
            except RuntimeError as exc:
                text += f"(no QR code: {exc})\n"
        out.write(text)
        out.flush()
        return url


def clean_hello(hello: dict) -> dict:
    """The ``hello`` fields kept for status: numbers as numbers (bounded), strings cut at :data:`MAX_HELLO_STR`."""
    out: dict = {}
    for k in ("width", "height"):
        v = hello.get(k)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v):
            out[k] = int(min(max(v, 0), 1 << 16))
    v = hello.get("fov_deg")
    if isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and 0 < v < 180:
        out["fov_deg"] = float(v)
    if isinstance(hello.get("user_agent"), str):
        out["user_agent"] = hello["user_agent"][:MAX_HELLO_STR]
    return out


class TokenThrottle:
    """Per-client (address) count of wrong join tokens: ``max_failures`` within ``window_s`` block that
    client for ``block_s``. Bounded: at most ``max_clients`` addresses remembered (oldest forgotten)."""

    def __init__(self, max_failures: int = 5, window_s: float = 60.0, block_s: float = 60.0, max_clients: int = 4096):
        self.max_failures, self.window_s, self.block_s, self.max_clients = max_failures, window_s, block_s, max_clients
        self._d: dict[str, list] = {}  # client -> [first failure t, failures, blocked until]
        self._lock = threading.Lock()
        self.refused_blocked = 0

    def blocked(self, client: str, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        with self._lock:
            e = self._d.get(client)
            hit = e is not None and e[2] > now
            if hit:
                self.refused_blocked += 1
            return hit

    def failure(self, client: str, now: float | None = None) -> bool:
        """Count a wrong token; True when the client is now blocked."""
        now = time.monotonic() if now is None else now
        with self._lock:
            e = self._d.pop(client, None)
            if e is None or now - e[0] > self.window_s:
                e = [now, 0, 0.0]
            e[1] += 1
            if e[1] >= self.max_failures:
                e[2] = now + self.block_s
            self._d[client] = e
            while len(self._d) > self.max_clients:
                self._d.pop(next(iter(self._d)))
            return e[2] > now

    def __len__(self) -> int:
        with self._lock:
            return len(self._d)


class PhoneSource:
    """One phone as a camera source: ``frames()`` yields ``(t, image, t_sigma_s, t_lidar_base)`` (like
    :class:`services.sources.camera.CameraSource`'s ``(t, image)``, with the stamp's uncertainty, s, None while
    stamped on arrival, and whether ``t`` is on the LiDAR's declared time base) until the phone leaves (or
    :meth:`stop`).

    t is the capture time on the **host's clock** (s): the phone's capture time moved by its clock offset
    and drift from the WebSocket sync exchange (:mod:`services.sources.clock_sync`; uncertainty in
    ``status()["clock"]``), or the frame's arrival time on the host until the first exchange has
    answered (``clock_source`` "arrival"). With ``lidar_time_base`` (a callable returning the LiDAR
    ingestor's declared ``(epoch_wall, t0)``, :func:`services.bus.service.lidar_time_base`, or None while
    unknown) t is moved onto the **LiDAR's time base** instead: ``t_lidar = t_host - epoch_wall + t0``, so a
    phone joins a LiDAR whose clock is not the host's (a replayed scene or recording, a folder of sweeps);
    a LiDAR stamped on the host clock declares ``(0, 0)`` and t stays host time. Undecodable JPEGs are
    skipped and counted.
    ``last_frame`` is the :class:`PhoneFrame` of the latest yielded image (for its K, size).
    """

    def __init__(self, hub: PhoneHub, camera_id: str, poll_s: float = 0.2, lidar_time_base=None):
        self.hub, self.camera_id, self.poll_s = hub, camera_id, poll_s
        self.lidar_time_base = lidar_time_base
        self._stop = threading.Event()
        self.frames_read = 0
        self.skipped = 0
        self.last_frame: PhoneFrame | None = None
        self.clock_source, self.uncertainty_s = "arrival", None
        self.time_base: tuple[float, float] | None = None  # (epoch_wall, t0) applied to the latest frame
        self.implausible_stamps = 0  # synced stamps after the arrival or > MAX_FRAME_AGE_S before it: on arrival

    def frames(self) -> Iterator[tuple[float, np.ndarray]]:
        while not self._stop.is_set():
            fr = self.hub.get(self.camera_id, timeout=self.poll_s)
            if fr is None:
                if self.camera_id not in self.hub.cameras():
                    return
                continue
            img = fr.decode()
            if img is None:
                self.skipped += 1
                self.hub.count_bad_frame()
                continue
            self.frames_read += 1
            self.last_frame = fr
            t = self.lidar_time(self.host_time(fr))
            yield t, img, self.uncertainty_s, self.time_base is not None

    def host_time(self, fr: PhoneFrame) -> float:
        """The frame's capture time on the host clock: its synced stamp, else its arrival time -- before the
        clock is synced, and for a stamp that cannot be its capture time (after its arrival + 50 ms, or more
        than :data:`MAX_FRAME_AGE_S` before it: the phone's clock jumped since the last exchange, or the frame
        says an absurd ``t``), counted in ``implausible_stamps``."""
        stamped = self.hub.clock(self.camera_id).to_host(fr.t)
        if stamped is not None and not fr.received_t - MAX_FRAME_AGE_S <= stamped[0] <= fr.received_t + 0.05:
            self.implausible_stamps += 1
            stamped = None
        if stamped is None:
            self.clock_source, self.uncertainty_s = "arrival", None
            return fr.received_t
        self.clock_source, self.uncertainty_s = "sync", stamped[1]
        return stamped[0]

    def lidar_time(self, t_host: float) -> float:
        """A host-clock time on the LiDAR's time base (``t_host`` itself while none is declared;
        :func:`services.sources.camera.lidar_time`)."""
        tb = self.lidar_time_base() if self.lidar_time_base is not None else None
        self.time_base = tb
        return lidar_time(t_host, tb)

    def status(self) -> dict:
        st = self.hub.stats()["phones"].get(self.camera_id)
        return {"camera_id": self.camera_id, "kind": "phone", "state": "ok" if st else "ended",
                "frames": self.frames_read, "skipped": self.skipped, "dropped": (st or {}).get("dropped", 0),
                "implausible_stamps": self.implausible_stamps,
                "clock": {**self.hub.clock(self.camera_id).status(), "source": self.clock_source,
                          "lidar_time_base": time_base_map(self.time_base)}}

    def stop(self) -> None:
        self._stop.set()

    close = stop


# --------------------------------------------------------------------------- terminal QR code
def qr_matrix(text: str) -> np.ndarray:
    """QR code modules of ``text`` as a (n, n) bool array (True = dark), quiet zone included.

    Uses OpenCV's QR encoder (already a dependency). Raises RuntimeError if this build lacks it."""
    enc = getattr(cv2, "QRCodeEncoder", None)
    if enc is None:
        raise RuntimeError("this OpenCV build has no QRCodeEncoder")
    img = enc.create().encode(text)
    if img is None or img.size == 0:
        raise RuntimeError("OpenCV could not encode the URL as a QR code")
    return np.asarray(img) < 128


def qr_terminal(text: str) -> str:
    """A QR code of ``text`` drawn with Unicode half blocks (two module rows per line), dark on light."""
    m = qr_matrix(text)
    if len(m) % 2:
        m = np.vstack([m, np.zeros((1, m.shape[1]), bool)])
    chars = {(False, False): "\u2588", (True, False): "\u2584", (False, True): "\u2580", (True, True): " "}
    return "\n".join("".join(chars[(bool(a), bool(b))] for a, b in zip(m[r], m[r + 1])) for r in range(0, len(m), 2))


def lan_base_url(port: int, scheme: str = "https") -> str:
    """``scheme://<this host's LAN address>:port`` (a UDP socket 'connect' picks the outgoing
    interface without sending anything); falls back to 127.0.0.1."""
    ip = "127.0.0.1"
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 1))
            ip = s.getsockname()[0]
    except OSError:
        pass
    return f"{scheme}://{ip}:{port}"


__all__ = ["MAX_FRAME_AGE_S", "PhoneHub", "PhoneFrame", "PhoneSource", "TokenThrottle", "parse_frame_message",
           "encode_frame_message", "jpeg_dimensions", "clean_hello", "qr_matrix", "qr_terminal", "lan_base_url", "MAX_FRAME_BYTES",
           "MAX_SIDE_PX", "MAX_PIXELS", "REFUSED_CODE", "FULL_CODE", "THROTTLED_CODE"]
