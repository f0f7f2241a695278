"""Recordings: one capture on disk, the sensor streams exactly as they travel the bus.

Layout of a recording directory (documented in ``docs/formats.md``)::

    DIR/manifest.json          {"format": "freecap.recording", "version": [1, 0], "streams": {...}, ...}
    DIR/streams/<name>.fcr     frames of one stream: repeated  <u32 little-endian length><msgpack frame>
    DIR/ground_truth.npz       synthetic scenes only (see freecap_core.synthetic)

``<name>`` is the bus key below ``freecap/<site>/`` with ``/`` replaced by ``.``
(``camera.cam0.keypoints``). Frames are appended as they arrive (a crash loses at most
the frame being written: a truncated last record is skipped with a warning); reading
streams one record at a time, never loading a whole stream.
"""

from __future__ import annotations

import heapq
import itertools
import json
import logging
import os
import struct
from collections.abc import Iterator
from pathlib import Path

from . import schema

log = logging.getLogger(__name__)
FORMAT = "freecap.recording"
VERSION = (1, 0)
_LEN = struct.Struct("<I")


def stream_name(key: str) -> str:
    """Bus key -> stream file name (``freecap/default/camera/cam0/keypoints`` -> ``camera.cam0.keypoints``)."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == "freecap":
        parts = parts[2:]
    return ".".join(parts)


def _atomic_write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class RecordingWriter:
    """Append frames to a recording. Use as a context manager; flushes on close."""

    def __init__(self, directory: str | os.PathLike, *, metadata: dict | None = None, overwrite: bool = False,
                 append: bool = False):
        """Start a recording in ``directory``.

        An existing recording there is an error unless ``overwrite`` (its streams are deleted)
        or ``append`` (new frames go after the existing ones; e.g. results written beside the
        sensor streams they came from).
        """
        self.dir = Path(directory)
        if overwrite and append:
            raise ValueError("overwrite and append exclude each other")
        exists = (self.dir / "manifest.json").exists()
        if exists and not (overwrite or append):
            raise FileExistsError(f"{self.dir} already holds a recording (pass overwrite=True to replace it, "
                                  "or append=True to add to it)")
        (self.dir / "streams").mkdir(parents=True, exist_ok=True)
        if overwrite:
            for p in (self.dir / "streams").glob("*.fcr"):
                p.unlink()
        self.metadata = {}
        self._counts: dict[str, int] = {}
        if exists and append:
            old = Recording(self.dir)
            self.metadata = dict(old.metadata)
            self._counts = {k: int(v.get("frames", 0)) for k, v in old.manifest.get("streams", {}).items()}
        self.metadata.update(metadata or {})
        self._files: dict[str, object] = {}
        self._write_manifest()

    def _write_manifest(self) -> None:
        _atomic_write_json(self.dir / "manifest.json", {
            "format": FORMAT, "version": list(VERSION), "metadata": self.metadata,
            "streams": {k: {"frames": n} for k, n in sorted(self._counts.items())},
        })

    def append_bytes(self, stream: str, payload: bytes) -> None:
        """Append one already-encoded frame (msgpack bytes) to ``stream``."""
        f = self._files.get(stream)
        if f is None:
            if not stream or "/" in stream or stream.startswith("."):
                raise ValueError(f"bad stream name {stream!r}")
            f = open(self.dir / "streams" / f"{stream}.fcr", "ab")
            self._files[stream] = f
            self._counts.setdefault(stream, 0)
        f.write(_LEN.pack(len(payload)) + payload)
        self._counts[stream] += 1

    def append(self, stream: str, frame) -> None:
        """Encode a core frame and append it."""
        self.append_bytes(stream, schema.encode(frame))

    def flush_streams(self) -> None:
        """Hand buffered frames to the OS (they survive a killed process) without rewriting the manifest."""
        for f in self._files.values():
            f.flush()

    def flush(self) -> None:
        self.flush_streams()
        self._write_manifest()

    def close(self) -> None:
        self.flush()
        for f in self._files.values():
            f.close()
        self._files.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class Recording:
    """Read a recording lazily."""

    def __init__(self, directory: str | os.PathLike):
        self.dir = Path(directory)
        mpath = self.dir / "manifest.json"
        if not mpath.exists():
            raise FileNotFoundError(f"{self.dir}: not a FreeCap recording (no manifest.json)")
        self.manifest = json.loads(mpath.read_text())
        if self.manifest.get("format") != FORMAT or self.manifest.get("version", [0])[0] != VERSION[0]:
            raise ValueError(f"{self.dir}: unsupported recording format {self.manifest.get('format')} "
                             f"{self.manifest.get('version')}")

    @property
    def metadata(self) -> dict:
        return self.manifest.get("metadata", {})

    @property
    def streams(self) -> list[str]:
        return sorted(p.stem for p in (self.dir / "streams").glob("*.fcr"))

    def iter_bytes(self, stream: str) -> Iterator[bytes]:
        """The raw frames of one stream, in the order written."""
        path = self.dir / "streams" / f"{stream}.fcr"
        if not path.exists():
            raise KeyError(f"{self.dir}: no stream {stream!r} (has {self.streams})")
        with open(path, "rb") as f:
            while True:
                head = f.read(4)
                if not head:
                    return
                if len(head) < 4:
                    log.warning("%s: truncated record header at the end, skipped", path)
                    return
                (n,) = _LEN.unpack(head)
                if n > schema.MAX_FRAME_BYTES:
                    log.warning("%s: record of %d bytes exceeds the frame limit; stream is corrupt from here", path, n)
                    return
                payload = f.read(n)
                if len(payload) < n:
                    log.warning("%s: truncated last record (%d of %d bytes), skipped", path, len(payload), n)
                    return
                yield payload

    def tail_bytes(self, stream: str, n: int) -> list[bytes]:
        """The last ``n`` raw frames of one stream, in order; the others are skipped by seeking, never read."""
        import collections

        path = self.dir / "streams" / f"{stream}.fcr"
        if not path.exists():
            raise KeyError(f"{self.dir}: no stream {stream!r} (has {self.streams})")
        spans: collections.deque = collections.deque(maxlen=max(0, n))
        size = path.stat().st_size
        with open(path, "rb") as f:
            pos = 0
            while pos + 4 <= size:
                f.seek(pos)
                (m,) = _LEN.unpack(f.read(4))
                if m > schema.MAX_FRAME_BYTES or pos + 4 + m > size:
                    break  # corrupt or truncated from here (iter_bytes logs it)
                spans.append((pos + 4, m))
                pos += 4 + m
            out = []
            for off, m in spans:
                f.seek(off)
                out.append(f.read(m))
        return out

    def iter_frames(self, stream: str) -> Iterator:
        """Decoded frames of one stream; undecodable frames are logged and skipped."""
        for i, payload in enumerate(self.iter_bytes(stream)):
            try:
                yield schema.decode(payload)
            except schema.WireError as exc:
                log.warning("%s/%s frame %d skipped: %s", self.dir, stream, i, exc)

    def iter_merged(self, streams: list[str] | None = None) -> Iterator[tuple[str, object]]:
        """(stream, frame) of several streams merged by capture time ``t`` (each stream sorted in t)."""
        names = self.streams if streams is None else list(streams)
        tagged = [zip(itertools.repeat(s), self.iter_frames(s)) for s in names]
        yield from heapq.merge(*tagged, key=lambda item: item[1].t)  # ties keep the streams' order

    def ground_truth_path(self) -> Path | None:
        p = self.dir / "ground_truth.npz"
        return p if p.exists() else None
