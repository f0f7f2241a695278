"""``freecap run camera-ingest``: publish camera keypoint frames on the bus, paced in real time.

Sources: the cameras of a synthetic scene (``--scene``) or of a recording (``--replay``); pick
some with ``--only cam0,cam2`` (so cameras can run as separate processes and join late). Every
camera is a sensor of its own: it declares ``alive/camera/<id>/<instance>`` with its first frame
and undeclares it after its last one (a scene camera's ``stop_s``), which is how the matcher and
fuser learn that a camera joined or left. Frames go to ``keys.camera_keypoints(site, id)`` at the
wall time of their LiDAR-clock instant (``epoch + t + clock_offset``, same epoch as the LiDAR).

Local cameras: ``--source SPEC`` (``video:PATH``, ``images:DIR``, ``webcam:N``, ``rtsp://...``; see
:mod:`services.camera_sources`) with ``--detector`` and ``--pose-model`` ONNX files runs the top-down
2D pose pipeline (:class:`freecap_core.pose2d.CameraPose2D`) on every image and publishes its keypoints
with the capture time on the camera's own clock (``freecap models download`` fetches the models).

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


class LiveCameraIngest(Service):
    """One local camera (OpenCV source) -> 2D pose ONNX pipeline -> keypoint frames on the bus."""

    name = "camera-ingest"

    def __init__(self, bus: BusConfig, args):
        super().__init__(bus)
        self.args = args
        self.source = None
        self.token = None

    def setup(self) -> None:
        import numpy as np

        from freecap_core.pose2d import CameraPose2D, DetectorConfig, Pose2DConfig, PoseModelConfig, TopDownPose

        from .camera_sources import CameraSource, parse_camera_spec

        a = self.args
        if not a.detector or not a.pose_model:
            raise SystemExit("camera-ingest --source needs --detector DET.onnx and --pose-model POSE.onnx "
                             "(`freecap models download` fetches rtmdet-nano and rtmpose-m)")
        spec = parse_camera_spec(a.source, camera_id=a.camera_id)
        self.camera_id = keys._check("camera", spec.camera_id)
        det = DetectorConfig.preset(a.detector_family, a.detector)
        pose = TopDownPose(Pose2DConfig(det, PoseModelConfig(a.pose_model)))
        self.K = None
        if a.fx:
            self.K = np.array([[a.fx, 0.0, 0.0], [0.0, a.fx, 0.0], [0.0, 0.0, 1.0]])
        self.pose = CameraPose2D(self.camera_id, pose, K=None)
        self.source = CameraSource.open(spec)

    def status_extra(self) -> dict:
        return {"camera": getattr(self, "camera_id", None), "source": self.source.status() if self.source else None}

    def main_loop(self) -> None:
        import dataclasses

        key = keys.camera_keypoints(self.site, self.camera_id)
        try:
            for t, image in self.source.frames():
                if self.stopping:
                    break
                t0 = time.perf_counter()
                fr = self.pose.process(image, t)
                if self.K is not None:  # principal point at the image centre of the actual frame size
                    h, w = image.shape[:2]
                    K = self.K.copy()
                    K[0, 2], K[1, 2] = w / 2.0 - 0.5, h / 2.0 - 0.5
                    fr = dataclasses.replace(fr, K=K)
                self.latency.add(time.perf_counter() - t0)
                if self.token is None:
                    self.token = declare_alive(self.session, self.site, "camera", self.camera_id, self.instance)
                    self._tokens.append(self.token)
                    self.log.info("camera %s joined (%s)", self.camera_id, self.args.source)
                self.publish(key, schema.encode(fr))
        finally:
            self.source.close()
        self.log.info("camera %s: source ended", self.camera_id)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    add_source_arguments(p)
    p.add_argument("--only", default="", metavar="CAM,CAM", help="publish only these camera ids")
    g = p.add_argument_group("local camera (instead of a scene or recording)")
    g.add_argument("--source", default=None, metavar="SPEC", help="video:PATH, images:DIR, webcam:N, rtsp://...")
    g.add_argument("--camera-id", default=None, help="camera id on the bus (default: from the source)")
    g.add_argument("--detector", default=None, metavar="DET.onnx", help="person detector ONNX (RTMDet/YOLOX end2end)")
    g.add_argument("--detector-family", default="rtmdet", choices=("rtmdet", "yolox"), help="detector normalisation")
    g.add_argument("--pose-model", default=None, metavar="POSE.onnx", help="RTMPose-style SimCC ONNX model")
    g.add_argument("--fx", type=float, default=None, help="focal length, px, when known (reported as K)")


def main(args) -> int:
    if args.source:
        return LiveCameraIngest(bus_config_from_args(args), args).run()
    return CameraIngest(bus_config_from_args(args), args).run()
