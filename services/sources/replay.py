"""Scene and recording replay for the ingest stages, paced in real time on a shared epoch.

A source is a synthetic scene (``--scene NAME``, :func:`build_synthetic`) or a recording
(``--replay DIR``). :class:`SourceMixin` opens either as one time-ordered frame iterator (a
recording's streams merged in LiDAR time; ``--loop`` starts over with times shifted by the length)
and :func:`paced` yields each frame at wall time ``epoch + (t_lidar - t0)``: camera frames carry
their own clock, so they are paced by ``t + clock offset`` (:func:`recording_clock_offsets`).
Used by ``lidar-ingest`` and ``camera-ingest`` (``services.stages``).

Start gate: ``--epoch`` fixes the epoch before a process starts, so an ingestor that takes longer than
that to import and connect (seconds on a slow machine) misses the recording's first frames. With
``--epoch-file PATH`` each ingestor instead comes up (status published, ``waiting_for_start``: PATH), then
waits for PATH to appear and reads the epoch from it; whoever starts the replays (a test, ``freecap bench
live``) writes it with :func:`open_start_gate` once every ingestor says it is waiting, so they all start
together from the first frame. A process restarted later reads the same file and joins the stream now
(:func:`paced` skips what is past).
"""

from __future__ import annotations

import argparse
import heapq
import math
import os
import time
from collections.abc import Iterator
from pathlib import Path

from freecap_core.frames import CameraKeypoints

from ..bus.recording import Recording


def add_source_arguments(p: argparse.ArgumentParser) -> None:
    """Source options shared by the LiDAR and camera ingestors (and ``freecap up``)."""
    g = p.add_argument_group("source")
    g.add_argument("--scene", default="mixed5", help="synthetic scene preset (default: mixed5)")
    g.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    g.add_argument("--seconds", type=float, default=60.0, help="scene length, s (default 60)")
    g.add_argument("--replay", default=None, metavar="DIR", help="replay this recording instead of a scene")
    g.add_argument("--epoch", type=float, default=None,
                   help="wall-clock time (s since 1970) of LiDAR time 0; default now + 0.5 s")
    g.add_argument("--epoch-file", default=None, metavar="PATH",
                   help="start gate: once up, wait for PATH and read the epoch from it (written by whoever starts "
                        "the replays of several processes together; overrides --epoch)")
    g.add_argument("--loop", action="store_true", help="start over at the end (times keep increasing)")
    g.add_argument("--lidar-hz", type=float, default=None, help="override the scene's LiDAR rate (Hz)")
    g.add_argument("--camera-fps", type=float, default=None, help="override every scene camera's frame rate")
    g.add_argument("--persons", type=int, default=None, help="override the scene's number of people")
    g.add_argument("--cameras", type=int, default=None, help="override the scene's number of cameras")


def build_synthetic(args):
    """The synthetic scene the source options describe (a preset, optionally with overrides)."""
    from dataclasses import replace

    from freecap_core.synthetic import build_scene, preset_config

    cfg = preset_config(args.scene, args.seconds)
    if getattr(args, "lidar_hz", None):
        cfg = replace(cfg, lidar_hz=float(args.lidar_hz))
    if getattr(args, "persons", None):
        cfg = replace(cfg, people=(), num_people=int(args.persons))
    if getattr(args, "cameras", None) is not None:
        cfg = replace(cfg, cameras=tuple(cfg.cameras)[: int(args.cameras)])
    if getattr(args, "camera_fps", None):
        cfg = replace(cfg, cameras=tuple(replace(c, fps=float(args.camera_fps)) for c in cfg.cameras))
    return build_scene(cfg, seed=args.seed, seconds=args.seconds)


def recording_clock_offsets(rec: Recording) -> dict[str, float]:
    """Camera id -> clock offset (s, ``t_lidar = t_camera + offset``) a recording's metadata knows: its
    ``camera_clock_offsets_s`` map or a synthetic scene's ``config.cameras`` (``freecap simulate``)."""
    md = rec.metadata
    out = {str(k): float(v) for k, v in (md.get("camera_clock_offsets_s") or {}).items()}
    cfg = md.get("config")
    for c in (cfg.get("cameras") or []) if isinstance(cfg, dict) else []:
        cid = isinstance(c, dict) and (c.get("id") or c.get("camera_id"))
        if cid and cid not in out:
            out[str(cid)] = float(c.get("clock_offset_s") or 0.0)
    return out


def frame_lidar_time(frame, camera_offsets: dict[str, float]) -> float:
    """A frame's time on the LiDAR clock: LiDAR frames as is, camera frames ``t + offset`` (when known)."""
    if isinstance(frame, CameraKeypoints):
        return frame.t + camera_offsets.get(frame.camera_id, 0.0)
    return frame.t


def paced(frames: Iterator, *, epoch: float, t0: float, stop, camera_offsets: dict[str, float],
          skip_late_s: float = 0.5) -> Iterator:
    """Yield ``frames`` each at wall time ``epoch + (t_lidar - t0)``; stops early when ``stop()``.

    Frames already more than ``skip_late_s`` overdue are skipped, so a process that starts (or
    restarts) late against a shared epoch joins the stream *now* instead of bursting the past.
    """
    for fr in frames:
        due = epoch + frame_lidar_time(fr, camera_offsets) - t0
        if due < time.time() - skip_late_s:
            continue
        while True:
            if stop():
                return
            wait = due - time.time()
            if wait <= 0:
                break
            time.sleep(min(wait, 0.05))
        yield fr


def shift_time(frame, dt: float):
    """The same frame ``dt`` seconds later (used by ``--loop``)."""
    if dt == 0:
        return frame
    import dataclasses

    return dataclasses.replace(frame, t=frame.t + dt)


def open_start_gate(path, epoch: float) -> float:
    """Open the start gate of ingestors waiting on ``path`` (``--epoch-file``): write ``epoch`` (wall s of
    LiDAR time 0) atomically (a reader never sees half a number). Returns ``epoch``."""
    if not math.isfinite(epoch):
        raise ValueError(f"epoch {epoch!r}: a finite wall-clock time (s) is needed")
    path = Path(path)
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(repr(float(epoch)) + "\n")
    os.replace(tmp, path)
    return float(epoch)


class GateWaiters:
    """The ingestor processes whose status says they wait at the start gate ``path`` (``waiting_for_start``),
    as (service, instance); :meth:`see` takes status maps (from Zenoh's thread)."""

    def __init__(self, path):
        self.path = str(path)
        self._seen: set[tuple[str, str]] = set()

    def see(self, status: dict | None) -> None:
        if isinstance(status, dict) and status.get("waiting_for_start") == self.path:
            self._seen.add((str(status.get("service")), str(status.get("instance"))))

    def __len__(self) -> int:
        return len(self._seen)

    def missing(self, instances: dict[str, int]) -> dict[str, int]:
        """Service name -> how many more of its processes must wait, of ``instances`` (name -> count)."""
        have = [svc for svc, _ in list(self._seen)]
        return {name: n - have.count(name) for name, n in instances.items() if have.count(name) < n}


def wait_for_gate_waiters(session, site: str, path, instances: dict[str, int], *, timeout_s: float = 120.0,
                          stop=None) -> None:
    """Block until the ingestors waiting on the start gate ``path`` say so in their status: ``instances``
    maps a service name to how many of its processes must wait (``{"lidar-ingest": 1, "camera-ingest": 2}``).
    Raises TimeoutError naming the missing ones after ``timeout_s`` (s), or if ``stop()`` turns true."""
    from ..bus import keys
    from ..bus.service import decode_status

    waiters = GateWaiters(path)
    sub = session.declare_subscriber(keys.status(site), lambda s: waiters.see(decode_status(s.payload.to_bytes())))
    try:
        deadline = time.monotonic() + timeout_s
        while waiters.missing(instances):
            if time.monotonic() > deadline or (stop is not None and stop()):
                raise TimeoutError(f"start gate {path}: still waiting for {waiters.missing(instances)} after "
                                   f"{timeout_s:.0f} s")
            time.sleep(0.05)
    finally:
        sub.undeclare()


def read_start_gate(path, *, stop, poll_s: float = 0.05, log=None, log_every_s: float = 10.0) -> float | None:
    """Wait until the start gate file ``path`` exists and holds an epoch (wall s); None if ``stop()`` first.

    A file that does not hold a finite number is reported through ``log`` and waited on (it may be rewritten).
    """
    path = Path(path)
    next_log = time.monotonic() + log_every_s
    while not stop():
        try:
            epoch = float(path.read_text().strip())
            if math.isfinite(epoch):
                return epoch
            raise ValueError("not finite")
        except FileNotFoundError:
            pass
        except (OSError, ValueError) as exc:
            if log is not None and time.monotonic() >= next_log:
                log.warning("start gate %s: unreadable epoch (%s); waiting", path, exc)
        if log is not None and time.monotonic() >= next_log:
            log.info("waiting for the start gate %s", path)
            next_log = time.monotonic() + log_every_s
        time.sleep(poll_s)
    return None


class SourceMixin:
    """Frame iteration for the ingestors: scene or recording, optionally looped; the start gate."""

    #: the ``--epoch-file`` this ingestor waits on (in its status while it waits), else None
    waiting_for_start: str | None = None

    def await_start(self) -> bool:
        """With ``--epoch-file``: wait for the gate and take its epoch (``self.epoch``). False if told to
        stop while waiting (nothing to replay), True otherwise."""
        path = getattr(self.args, "epoch_file", None)
        if not path:
            return True
        self.waiting_for_start = str(path)
        epoch = read_start_gate(path, stop=lambda: self.stopping, log=self.log)
        if epoch is None:
            return False
        self.epoch = epoch
        self.waiting_for_start = None
        self.log.info("start gate open: epoch %.3f (%+.2f s from now)", epoch, epoch - time.time())
        return True

    def open_source(self, args, *, want) -> tuple[Iterator, dict[str, float], float]:
        """(frames, camera clock offsets, t0); ``want(frame)`` filters the frames to publish."""
        if args.replay:
            rec = Recording(args.replay)
            offsets = recording_clock_offsets(rec)
            streams = [s for s in rec.streams if s.startswith(("lidar.", "camera.")) and not s.endswith(".estimate")]

            def frames():  # merged in LiDAR time (a camera's own clock is offset): pacing stays in order
                def keyed(s):
                    for fr in rec.iter_frames(s):
                        if want(fr):
                            yield frame_lidar_time(fr, offsets), s, fr

                return (fr for _, _, fr in heapq.merge(*(keyed(s) for s in streams), key=lambda x: (x[0], x[1])))

            first = [fr.t for s in streams if s.startswith("lidar.") for fr in _first(rec.iter_frames(s))]
            t0 = min(first) if first else 0.0
            length = float(rec.metadata.get("seconds", 0.0)) or None
        else:
            scene = build_synthetic(args)
            self.scene = scene
            offsets = {c.camera_id: float(getattr(c, "clock_offset_s", 0.0)) for c in scene.cameras}

            def frames():
                return (fr for fr in scene.iter_frames(points=getattr(args, "points", False)) if want(fr))

            t0 = 0.0
            length = float(args.seconds)

        def looped():
            # a (re)start long after the shared epoch seeks to the loop that is playing now, instead of
            # walking (and skipping) every past loop frame by frame
            epoch = getattr(self, "epoch", None)
            k = 0
            if args.loop and length and epoch is not None:
                k = max(0, int((time.time() - epoch) // length))
            while True:
                dt = k * (length or 0.0)
                for fr in frames():
                    yield shift_time(fr, dt)
                if not args.loop or not length:
                    return
                k += 1

        return looped(), offsets, t0


def _first(it):
    for x in it:
        return [x]
    return []
