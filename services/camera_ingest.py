"""``freecap run camera-ingest``: publish camera keypoint frames on the bus, paced in real time.

Sources: the cameras of a synthetic scene (``--scene``) or of a recording (``--replay``); pick
some with ``--only cam0,cam2`` (so cameras can run as separate processes and join late). Every
camera is a sensor of its own: it declares ``alive/camera/<id>/<instance>`` with its first frame
and undeclares it after its last one (a scene camera's ``stop_s``), which is how the matcher and
fuser learn that a camera joined or left. Frames go to ``keys.camera_keypoints(site, id)`` at the
wall time of their LiDAR-clock instant (``epoch + t + clock_offset``, same epoch as the LiDAR).

Anything else that publishes the same frames and token is a camera too (a phone: ``docs/bus.md``).
"""

from __future__ import annotations

import argparse
import time

from freecap_core.frames import CameraKeypoints

from . import keys, schema
from .bus import BusConfig, Service, add_bus_arguments, bus_config_from_args, declare_alive
from .lidar_ingest import SourceMixin, add_source_arguments, paced


class CameraIngest(SourceMixin, Service):
    """Publishes each selected camera's keypoint frames; one liveliness token per camera."""

    name = "camera-ingest"

    def __init__(self, bus: BusConfig, args):
        super().__init__(bus)
        self.args = args
        self.only = {c for c in (args.only or "").split(",") if c}
        self.epoch = args.epoch if args.epoch is not None else time.time() + 0.5
        self.tokens: dict[str, object] = {}
        self.last_frame_wall: dict[str, float] = {}
        self.stop_s: dict[str, float] = {}
        self.published: dict[str, int] = {}

    def want(self, fr) -> bool:
        return isinstance(fr, CameraKeypoints) and (not self.only or fr.camera_id in self.only)

    def setup(self) -> None:
        self.frames, self.offsets, self.t0 = self.open_source(self.args, want=self.want)
        scene = getattr(self, "scene", None)
        if scene is not None:
            self.stop_s = {c.camera_id: float(c.stop_s) for c in scene.cameras
                           if getattr(c, "stop_s", None) is not None and not self.args.loop}

    def status_extra(self) -> dict:
        return {"time_base": {"epoch_wall": self.epoch, "t0": self.t0}, "cameras": sorted(self.tokens),
                "published": dict(self.published)}

    def _retire(self, now_wall: float, *, grace_s: float = 0.3, silent_s: float = 1.0) -> None:
        """Undeclare the token of a camera whose stream ended: past its stop time, or silent for
        ``silent_s`` while other cameras go on (a replayed camera that stops mid-recording)."""
        for cid in list(self.tokens):
            t_stop = self.stop_s.get(cid)
            ended = t_stop is not None and now_wall > self.epoch + t_stop - self.t0 + grace_s
            ended = ended or now_wall - self.last_frame_wall.get(cid, now_wall) > silent_s
            if ended:
                self.tokens.pop(cid).undeclare()
                self.log.info("camera %s left (stream ended)", cid)

    def main_loop(self) -> None:
        try:
            self._stream()
        finally:  # undeclare while the session is still open
            for cid in list(self.tokens):
                try:
                    self.tokens.pop(cid).undeclare()
                except Exception:
                    pass

    def _stream(self) -> None:
        for fr in paced(self.frames, epoch=self.epoch, t0=self.t0, stop=lambda: self.stopping,
                        camera_offsets=self.offsets):
            cid = fr.camera_id
            now = time.time()
            self._retire(now)
            if cid in self.stop_s and now > self.epoch + self.stop_s[cid] - self.t0:
                continue
            if cid not in self.tokens:
                self.tokens[cid] = declare_alive(self.session, self.site, "camera", cid, self.instance)
                self.log.info("camera %s joined", cid)
            self.publish(keys.camera_keypoints(self.site, cid), schema.encode(fr))
            self.published[cid] = self.published.get(cid, 0) + 1
            self.last_frame_wall[cid] = now
        self.log.info("camera-ingest: source finished (%s)", self.published)
        for cid in list(self.tokens):  # streams over: the cameras leave
            self.tokens.pop(cid).undeclare()
        while not self.stopping:
            time.sleep(0.1)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    add_source_arguments(p)
    p.add_argument("--only", default="", metavar="CAM,CAM", help="publish only these camera ids")


def main(args) -> int:
    return CameraIngest(bus_config_from_args(args), args).run()
