"""Real camera sources through OpenCV: video files, image folders, webcams, RTSP/HTTP streams.

Every source yields ``(t, image)``: the capture time ``t`` in seconds on the **camera's own clock**
(see docs/conventions.md, "Clocks"; the matcher estimates the offset to the LiDAR clock) and a
``(height, width, 3)`` uint8 BGR image, at the source's own frame rate (a source that knows the
uncertainty of its stamps yields ``(t, image, t_sigma_s)``: the phone, stamped through its clock sync;
:class:`LiveCamera` puts it on the frame as ``CameraKeypoints.t_sigma_s``; one that moved ``t`` onto the LiDAR's
declared time base yields ``(t, image, t_sigma_s, True)``, put on the frame as ``CameraKeypoints.t_lidar_base``)::

    spec = parse_camera_spec("video:/data/hall.mp4", camera_id="cam0")
    with CameraSource.open(spec) as src:
        for t, image in src.frames():
            ...

Clocks: a video file's frames carry its presentation timestamps (0 at the first frame; variable
frame rates kept); an image folder's frame i is at ``i / fps``; webcams and network streams are
stamped with the host's wall clock (``time.time()``) when the frame is read (``host_clock``), and the
live camera ingestor moves those stamps onto the time base the LiDAR ingestor declares
(:class:`OnLidarTimeBase`, as it does a phone's): ``t_lidar = t_host - epoch_wall + t0``, so that a webcam
or an IP camera joins a replayed LiDAR (a scene, a recording, a folder of sweeps), whose clock starts near 0,
as well as a live one stamped on the host clock (which declares ``(0, 0)``: t stays host time).

Failures: an unreadable video, an empty folder or an unknown spec raises :class:`SourceError` at
``open`` with the path and what to check. A webcam or stream that drops (read fails, stream ends)
is re-opened with exponential back-off (``reconnect_initial_s`` doubling up to
``reconnect_max_s``); after ``max_reconnects`` consecutive failed attempts ``frames()`` raises
:class:`SourceError`. ``status()`` is a plain dict for the service's ``/status`` (state, frames,
reconnects, last error). Phones are not OpenCV sources: ``phone`` specs are served by
:class:`services.sources.phone.PhoneHub` (docs/cameras.md).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from freecap_core.errors import FreeCapError

from ..bus.service import time_base_map

log = logging.getLogger("freecap.camera")

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
STREAM_SCHEMES = ("rtsp://", "rtsps://", "rtmp://", "http://", "https://", "udp://", "tcp://")
KINDS = ("video", "images", "webcam", "stream", "phone")


class SourceError(FreeCapError):
    """A camera source cannot be opened or has failed for good (the message says which and why)."""


@dataclass(frozen=True)
class SourceSpec:
    """What to open. kind: video | images | webcam | stream | phone; target: path, index or URL.

    fps: frame rate of an image folder (default 10) or an override for a video without one;
    realtime: pace files at their frame rate (live replay) instead of as fast as they decode;
    loop: restart a file at its end (timestamps keep increasing); reconnect_*: stream back-off, s;
    max_reconnects: consecutive failed re-open attempts before giving up (None: never give up);
    timeout_s: open / read timeout of network streams.
    """

    kind: str
    target: str
    camera_id: str
    fps: float | None = None
    realtime: bool = False
    loop: bool = False
    reconnect_initial_s: float = 0.5
    reconnect_max_s: float = 10.0
    max_reconnects: int | None = None
    timeout_s: float = 5.0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise SourceError(f"camera {self.camera_id}: unknown source kind {self.kind!r}; one of {KINDS}")
        if self.fps is not None and not (0 < self.fps <= 1000):
            raise SourceError(f"camera {self.camera_id}: fps must be in (0, 1000], got {self.fps}")
        if not (0 < self.reconnect_initial_s <= self.reconnect_max_s):
            raise SourceError(f"camera {self.camera_id}: need 0 < reconnect_initial_s <= reconnect_max_s")


def parse_camera_spec(text: str, camera_id: str | None = None, **options) -> SourceSpec:
    """``--camera`` text -> :class:`SourceSpec`.

    Accepted: ``video:PATH``, ``images:DIR``, ``webcam:INDEX`` (or ``webcam``), ``rtsp://...``,
    ``http(s)://...`` (any OpenCV/FFmpeg URL), ``phone``; a bare existing folder is ``images``,
    a bare file ``video`` and a bare integer ``webcam``. ``options`` are :class:`SourceSpec` fields.

    >>> parse_camera_spec("rtsp://10.0.0.5/live", camera_id="door").kind
    'stream'
    >>> parse_camera_spec("webcam:1").target, parse_camera_spec("webcam:1").camera_id
    ('1', 'webcam1')
    """
    s = str(text).strip()
    low = s.lower()
    if low == "phone":
        kind, target = "phone", ""
    elif low.startswith(STREAM_SCHEMES):
        kind, target = "stream", s
    elif low.startswith(("video:", "images:", "webcam:", "stream:")):
        kind, _, target = s.partition(":")
        kind = kind.lower()
    elif low == "webcam":
        kind, target = "webcam", "0"
    elif s.isdigit():
        kind, target = "webcam", s
    elif os.path.isdir(s):
        kind, target = "images", s
    elif os.path.isfile(s):
        kind, target = "video", s
    else:
        raise SourceError(
            f"camera spec {s!r}: not understood; use video:PATH, images:DIR, webcam:INDEX, rtsp://..., "
            "http(s)://... or phone (a bare path must exist)"
        )
    if kind == "webcam" and not target.isdigit():
        raise SourceError(f"camera spec {s!r}: webcam needs a device index, e.g. webcam:0")
    if camera_id is None:
        if kind == "webcam":
            camera_id = f"webcam{target}"
        elif kind in ("video", "images"):
            camera_id = _safe_id(Path(target).stem or "cam")
        else:
            camera_id = kind
    return SourceSpec(kind=kind, target=target, camera_id=camera_id, **options)


def _safe_id(name: str) -> str:
    out = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)[:64]
    return out or "cam"


def lidar_time(t_host: float, time_base: tuple[float, float] | None) -> float:
    """A host-clock time (s, ``time.time()``) on the LiDAR's declared time base ``(epoch_wall, t0)``
    (:func:`services.bus.service.lidar_time_base`): ``t_host - epoch_wall + t0``; ``t_host`` itself while
    none is declared (None)."""
    return t_host if time_base is None else t_host - time_base[0] + time_base[1]


class CameraSource:
    """Base class: ``frames()`` iterator of ``(t, image)``, ``status()``, ``stop()``, ``close()``.
    ``host_clock``: whether its stamps are the host's wall clock (webcams, streams)."""

    host_clock = False

    def __init__(self, spec: SourceSpec):
        self.spec = spec
        self.camera_id = spec.camera_id
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._status = {
            "camera_id": spec.camera_id, "kind": spec.kind, "target": _redact(spec.target), "state": "opening",
            "frames": 0, "reconnects": 0, "skipped": 0, "last_error": None, "fps": None,
        }

    @staticmethod
    def open(spec: SourceSpec | str, **options) -> CameraSource:
        """Open the source a spec (or spec text) names; raises :class:`SourceError` if it cannot."""
        if isinstance(spec, str):
            spec = parse_camera_spec(spec, **options)
        elif options:
            spec = replace(spec, **options)
        if spec.kind == "video":
            return VideoFileSource(spec)
        if spec.kind == "images":
            return ImageFolderSource(spec)
        if spec.kind in ("webcam", "stream"):
            return StreamSource(spec)
        raise SourceError(
            f"camera {spec.camera_id}: 'phone' cameras join through the phone page, not OpenCV; "
            "use services.sources.phone.PhoneHub (see docs/cameras.md)"
        )

    def frames(self) -> Iterator[tuple[float, np.ndarray]]:
        raise NotImplementedError

    def status(self) -> dict:
        """A copy of the source's state for ``/status``: state (opening | ok | reconnecting | ended |
        failed | stopped), frames read, reconnects, skipped unreadable frames, last_error, fps."""
        with self._lock:
            return dict(self._status)

    def stop(self) -> None:
        """Ask ``frames()`` to end (thread-safe; interrupts a reconnect back-off)."""
        self._stop.set()

    def close(self) -> None:
        self.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _set(self, **kw):
        with self._lock:
            self._status.update(kw)

    def _count(self, key, n=1):
        with self._lock:
            self._status[key] += n


def _redact(target: str) -> str:
    """Hide a password in ``rtsp://user:pass@host`` for logs and /status."""
    if "://" in target and "@" in target:
        scheme, rest = target.split("://", 1)
        cred, _, host = rest.rpartition("@")
        if ":" in cred:
            return f"{scheme}://{cred.split(':', 1)[0]}:***@{host}"
    return target


class _Pacer:
    """Sleeps so that frame time ``t`` is emitted at wall time ``start + t`` (realtime replay)."""

    def __init__(self, stop: threading.Event):
        self._stop = stop
        self._t0: float | None = None

    def wait(self, t: float) -> None:
        now = time.monotonic()
        if self._t0 is None:
            self._t0 = now - t
        delay = self._t0 + t - now
        if delay > 0:
            self._stop.wait(delay)


class VideoFileSource(CameraSource):
    """A video file through OpenCV (FFmpeg). Timestamps: the file's presentation times, s."""

    def __init__(self, spec: SourceSpec):
        super().__init__(spec)
        path = Path(spec.target).expanduser()
        if not path.is_file():
            raise SourceError(f"camera {spec.camera_id}: video {str(path)!r}: no such file")
        self._path = path
        self._pending = None
        self._cap = self._open()
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        self._fps = spec.fps or (fps if fps and np.isfinite(fps) and 0 < fps <= 1000 else 30.0)
        self._set(fps=self._fps, state="ok")

    def _open(self):
        """Open the file and decode its first frame (kept for ``frames()``; no seeking back)."""
        cap = cv2.VideoCapture(str(self._path), cv2.CAP_FFMPEG)
        ok, first = cap.read() if cap.isOpened() else (False, None)
        if not ok or first is None or first.size == 0:
            cap.release()
            raise SourceError(
                f"camera {self.spec.camera_id}: video {str(self._path)!r}: cannot decode (not a video, corrupt, "
                "or a codec this OpenCV build lacks; try converting it with ffmpeg to H.264 .mp4)"
            )
        self._pending = (first, cap.get(cv2.CAP_PROP_POS_MSEC) / 1e3)
        return cap

    def frames(self) -> Iterator[tuple[float, np.ndarray]]:
        pacer = _Pacer(self._stop)
        offset, last_t, i_file = 0.0, -np.inf, 0
        while not self._stop.is_set():
            if self._pending is not None:
                (img, pos), self._pending = self._pending, None
                ok = True
            else:
                ok, img = self._cap.read()
                pos = self._cap.get(cv2.CAP_PROP_POS_MSEC) / 1e3
            if not ok or img is None:
                if self.spec.loop and i_file > 0:
                    offset = last_t + 1.0 / self._fps
                    self._cap.release()
                    self._cap = self._open()
                    i_file = 0
                    continue
                self._set(state="ended")
                return
            t_file = pos if np.isfinite(pos) and (i_file == 0 or pos + offset > last_t) else i_file / self._fps
            t = offset + t_file
            if t <= last_t:  # never let a bad timestamp run backwards
                t = last_t + 1.0 / self._fps
            last_t, i_file = t, i_file + 1
            if self.spec.realtime:
                pacer.wait(t)
            self._count("frames")
            yield t, img
        self._set(state="stopped")

    def close(self) -> None:
        super().close()
        self._cap.release()


class ImageFolderSource(CameraSource):
    """A folder of images in name order at ``spec.fps`` (default 10): frame i at ``i / fps`` s.

    An unreadable file is skipped, logged and counted (``status()['skipped']``)."""

    def __init__(self, spec: SourceSpec):
        super().__init__(spec)
        d = Path(spec.target).expanduser()
        if not d.is_dir():
            raise SourceError(f"camera {spec.camera_id}: image folder {str(d)!r}: no such folder")
        self._files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS)
        if not self._files:
            raise SourceError(
                f"camera {spec.camera_id}: image folder {str(d)!r} holds no images ({', '.join(IMAGE_EXTENSIONS)})"
            )
        self._fps = spec.fps or 10.0
        self._set(fps=self._fps, state="ok")

    def frames(self) -> Iterator[tuple[float, np.ndarray]]:
        pacer = _Pacer(self._stop)
        n, i = len(self._files), 0
        while not self._stop.is_set():
            if i >= n and not self.spec.loop:
                self._set(state="ended")
                return
            path = self._files[i % n]
            t = i / self._fps
            i += 1
            img = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if img is None:
                self._count("skipped")
                self._set(last_error=f"{path.name}: unreadable image")
                log.warning("camera %s: skipping unreadable image %s", self.camera_id, path)
                continue
            if self.spec.realtime:
                pacer.wait(t)
            self._count("frames")
            yield t, img
        self._set(state="stopped")


class StreamSource(CameraSource):
    """A webcam (device index) or a network stream (RTSP/HTTP/...), re-opened when it drops.

    Timestamps: host wall clock (``time.time()``) when each frame is read, s.
    """

    host_clock = True

    def __init__(self, spec: SourceSpec, capture_factory=None):
        super().__init__(spec)
        self._factory = capture_factory or self._default_factory
        self._cap = None

    def _default_factory(self):
        ms = int(self.spec.timeout_s * 1000)
        if self.spec.kind == "webcam":
            return cv2.VideoCapture(int(self.spec.target))
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, ms, cv2.CAP_PROP_READ_TIMEOUT_MSEC, ms]
        return cv2.VideoCapture(self.spec.target, cv2.CAP_FFMPEG, params)

    def _try_open(self) -> bool:
        try:
            cap = self._factory()
        except Exception as exc:  # a factory or backend error is one failed attempt, never a crash
            self._set(last_error=f"open failed: {exc}")
            return False
        if cap is None or not cap.isOpened():
            if cap is not None:
                cap.release()
            self._set(last_error="cannot open (unreachable, wrong URL or credentials, or no such device)")
            return False
        self._cap = cap
        fps = cap.get(cv2.CAP_PROP_FPS)
        self._set(state="ok", fps=float(fps) if fps and np.isfinite(fps) and 0 < fps <= 1000 else None)
        return True

    def _release(self):
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def frames(self) -> Iterator[tuple[float, np.ndarray]]:
        spec, name = self.spec, f"camera {self.spec.camera_id} ({_redact(self.spec.target)})"
        delay, failures, ever = spec.reconnect_initial_s, 0, False
        while not self._stop.is_set():
            if self._cap is None:
                if ever or failures:
                    self._set(state="reconnecting")
                if self._try_open():
                    if ever:
                        self._count("reconnects")
                        log.info("%s: reconnected", name)
                    delay, failures = spec.reconnect_initial_s, 0
                else:
                    failures += 1
                    err = self.status()["last_error"]
                    if spec.max_reconnects is not None and failures > spec.max_reconnects:
                        self._set(state="failed")
                        raise SourceError(
                            f"{name}: gave up after {failures} failed attempts to (re)open; last error: {err}. "
                            "Check that the camera is on and reachable and the URL is right"
                        )
                    log.warning("%s: %s; retrying in %.1f s", name, err, delay)
                    if self._stop.wait(delay):
                        break
                    delay = min(2 * delay, spec.reconnect_max_s)
                    continue
            ok, img = self._cap.read()
            t = time.time()
            if not ok or img is None or img.size == 0:
                self._release()
                ever = True
                self._set(state="reconnecting", last_error="stream dropped (read failed or stream ended)")
                log.warning("%s: stream dropped after %d frames; reconnecting", name, self.status()["frames"])
                continue
            ever = True
            self._count("frames")
            yield t, img
        self._release()
        self._set(state="stopped")

    def close(self) -> None:
        super().close()
        self._release()


class OnLidarTimeBase:
    """A host-clock source (``host_clock``: a webcam, a stream) with its stamps moved onto the LiDAR's declared
    time base (:func:`lidar_time`). ``time_base``: a callable returning the LiDAR ingestor's ``(epoch_wall,
    t0)`` or None while unknown, asked at each frame (a LiDAR that restarts declares a new one).
    ``status()`` is the source's plus ``clock`` {``source`` "host", ``lidar_time_base`` applied to the latest
    frame or None}; everything else is the source's. ``frames()`` yields ``(t, image, None, on_base)``: no known
    uncertainty (read on the host, its capture-to-read delay unknown), ``on_base`` whether a time base was applied
    (False: ``t`` is host time, none declared yet)."""

    def __init__(self, source: CameraSource, time_base):
        if not getattr(source, "host_clock", False):
            raise SourceError(f"camera {source.camera_id}: its stamps are not the host's clock (a {source.spec.kind} "
                              "source): they cannot be moved onto the LiDAR's time base")
        self.source, self.time_base = source, time_base
        self.camera_id = source.camera_id
        self.applied: tuple[float, float] | None = None  # the time base of the latest frame

    def frames(self) -> Iterator[tuple[float, np.ndarray]]:
        for t, img, *_ in self.source.frames():
            self.applied = self.time_base()
            yield lidar_time(t, self.applied), img, None, self.applied is not None

    def status(self) -> dict:
        return {**self.source.status(), "clock": {"source": "host", "lidar_time_base": time_base_map(self.applied)}}

    def stop(self) -> None:
        self.source.stop()

    def close(self) -> None:
        self.source.close()


class FrameGrabber:
    """Reads a source on its own thread and keeps only the newest ``maxlen`` frames.

    A live camera must not lag behind a slow pose model: older frames are dropped and counted
    (``dropped``). ``get(timeout)`` returns the oldest kept ``(t, image)`` or None on timeout;
    ``error`` holds the :class:`SourceError` that ended the thread, if any; ``done`` is set when
    the source has ended, failed or been stopped.
    """

    def __init__(self, source: CameraSource, maxlen: int = 2):
        if maxlen < 1:
            raise SourceError("FrameGrabber: maxlen must be >= 1")
        self.source = source
        self._q: deque = deque(maxlen=maxlen)
        self._cond = threading.Condition()
        self.dropped = 0
        self.error: Exception | None = None
        self.done = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"grab-{source.camera_id}", daemon=True)
        self._thread.start()

    def _run(self):
        try:
            for item in self.source.frames():
                with self._cond:
                    if len(self._q) == self._q.maxlen:
                        self.dropped += 1
                    self._q.append(item)
                    self._cond.notify()
        except SourceError as exc:
            self.error = exc
            log.error("%s", exc)
        finally:
            self.done.set()
            with self._cond:
                self._cond.notify_all()

    def get(self, timeout: float | None = None):
        with self._cond:
            if not self._q and not self.done.is_set():
                self._cond.wait(timeout)
            return self._q.popleft() if self._q else None

    def stop(self, join_timeout: float = 5.0) -> None:
        self.source.stop()
        self._thread.join(join_timeout)
        self.source.close()


class LiveCamera:
    """One live camera end to end on its own threads: source -> newest frame -> pose -> publish.

    ``source``: a :class:`CameraSource` or :class:`services.sources.phone.PhoneSource` (anything with
    ``camera_id``, ``frames()``, ``stop()``, ``close()``); ``producer``: a
    ``freecap_core.pose2d.CameraPose2D`` (``process(image, t, t_sigma_s, t_lidar_base) -> CameraKeypoints``; a
    source yields ``(t, image)``, ``(t, image, t_sigma_s)`` or ``(t, image, t_sigma_s, t_lidar_base)``); ``publish``:
    called with each CameraKeypoints (e.g. ``lambda f: bus.put(keys.camera_keypoints(site,
    f.camera_id), schema.encode(f))``). Frames the pose model is too slow for are dropped and
    counted (:class:`FrameGrabber`). A phone's focal length (``source.last_frame.K``) is passed on
    as the frame's K. A failing model call or publish is logged and counted, never fatal; a
    source that fails for good ends the camera with its error in ``status()``.
    """

    def __init__(self, source, producer, publish, *, maxlen: int = 1):
        self.source, self.producer, self.publish = source, producer, publish
        self.camera_id = source.camera_id
        self._grabber: FrameGrabber | None = None
        self._maxlen = maxlen
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.published = 0
        self.errors = 0
        self.last_error: str | None = None

    def start(self) -> LiveCamera:
        self._grabber = FrameGrabber(self.source, maxlen=self._maxlen)
        self._thread = threading.Thread(target=self._run, name=f"live-{self.camera_id}", daemon=True)
        self._thread.start()
        return self

    def _run(self):
        g = self._grabber
        while not self._stop.is_set():
            item = g.get(timeout=0.2)
            if item is None:
                if g.done.is_set():
                    break
                continue
            t, img, *extra = item
            t_sigma_s = extra[0] if extra else None
            t_lidar_base = bool(extra[1]) if len(extra) > 1 else False
            last = getattr(self.source, "last_frame", None)
            if last is not None and getattr(last, "K", None) is not None:
                self.producer.K = last.K
            try:
                frame = self.producer.process(img, t, t_sigma_s, t_lidar_base)
                self.publish(frame)
                self.published += 1
            except Exception as exc:  # a bad frame or a bus hiccup must not kill the camera
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                log.warning("camera %s: frame at t=%.3f failed: %s", self.camera_id, t, self.last_error)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def status(self) -> dict:
        """Source status plus published frames, pose/publish errors, dropped frames, source error."""
        st = dict(self.source.status()) if hasattr(self.source, "status") else {"camera_id": self.camera_id}
        g = self._grabber
        st.update(published=self.published, errors=self.errors, pose_error=self.last_error,
                  dropped=g.dropped if g else 0, running=self.running)
        if g is not None and g.error is not None:
            st.update(state="failed", last_error=str(g.error))
        return st

    def stop(self, join_timeout: float = 5.0) -> None:
        self._stop.set()
        if self._grabber is not None:
            self._grabber.stop(join_timeout)
        if self._thread is not None:
            self._thread.join(join_timeout)


__all__ = [
    "SourceError", "SourceSpec", "parse_camera_spec", "CameraSource", "VideoFileSource", "ImageFolderSource",
    "StreamSource", "OnLidarTimeBase", "lidar_time", "FrameGrabber", "LiveCamera", "KINDS",
]
