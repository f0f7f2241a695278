"""``freecap run camera-ingest``: publish camera keypoint frames on the bus, paced in real time.

Sources: the cameras of a synthetic scene (``--scene``) or of a recording (``--replay``); pick
some with ``--only cam0,cam2`` (so cameras can run as separate processes and join late). Every
camera is a sensor of its own: it declares ``alive/camera/<id>/<instance>`` with its first frame
and undeclares it after its last one (a scene camera's ``stop_s``), which is how the matcher and
fuser learn that a camera joined or left. Frames go to ``keys.camera_keypoints(site, id)`` at the
wall time of their LiDAR-clock instant (``epoch + t + clock_offset``, same epoch as the LiDAR).

Real cameras: ``--camera SPEC`` (repeatable; ``video:PATH``, ``images:DIR``, ``webcam:N``, ``rtsp://...``,
``phone``, ``ID=SPEC`` to name one; see :mod:`services.sources.camera`; ``--source`` is an alias) runs
:class:`LiveCameraIngest` (service ``camera-live``): the 2D pose pipeline (:func:`build_pose_pipeline`: the
shipped MoveNet by default, no flag and no download; RTMPose with ``--det-model`` and ``--pose-model``)
and the 2D tracker (:class:`freecap_core.pose2d.CameraPose2D`) on every image, keypoints published with
the capture time on the camera's own clock (a webcam's or a stream's: the host's, moved onto the LiDAR's, below). ``phone`` serves the phone page over HTTPS (a self-signed certificate made once in the user's config
directory, :mod:`services.sources.tls_cert`; ``--ssl-certfile``/``--ssl-keyfile`` override, ``--phone-http``
serves plain HTTP; ``--phone-port``) and
every phone that joins becomes a camera (docs/cameras.md), its frames stamped on the host clock through the
page's clock exchange and moved onto the time base the LiDAR ingestor declares (``lidar_time_base``), so that
phones join a replayed LiDAR as well as a live one. Webcams and streams, stamped on the host clock when a
frame is read, are moved onto it the same way (:class:`services.sources.camera.OnLidarTimeBase`); video
files and image folders keep their own clocks (the matcher's offset search).

Anything else that publishes the same frames and token is a camera too (a phone: ``docs/bus.md``).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import sys
import threading
import time

from freecap_core.frames import CameraKeypoints

from ..bus import keys, schema
from ..bus.service import Service
from ..bus.session import BusConfig, add_bus_arguments, bus_config_from_args, declare_alive
from ..sources.replay import SourceMixin, add_source_arguments, paced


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
                "published": dict(self.published), "waiting_for_start": self.waiting_for_start}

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
        if not self.await_start():
            return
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
            payload = schema.encode(fr)
            wall = time.time()
            self.publish(keys.camera_keypoints(self.site, cid), payload)
            if self.hops is not None:  # t: the frame's capture time on the LiDAR clock (the scene's true offset)
                self.hops.mark("publish", cid, fr.seq, fr.t + self.offsets.get(cid, 0.0), wall)
            self.published[cid] = self.published.get(cid, 0) + 1
            self.last_frame_wall[cid] = now
        self.log.info("camera-ingest: source finished (%s)", self.published)
        for cid in list(self.tokens):  # streams over: the cameras leave
            self.tokens.pop(cid).undeclare()
        while not self.stopping:
            time.sleep(0.1)


class LiveCameraIngest(Service):
    """Real cameras (``--camera SPEC``, repeatable; phones with ``--camera phone``) -> one shared 2D pose
    pipeline -> keypoint frames on the bus.

    One :class:`services.sources.camera.LiveCamera` per camera (own threads), all sharing one
    :class:`freecap_core.pose2d.TopDownPose`. A camera declares ``alive/camera/<id>/<instance>`` with its
    first frame and withdraws it when its stream ends (or its phone leaves). Nothing here is fatal:
    a missing or corrupt model file, a source that cannot be opened, a dropped stream are errors in the
    log and in ``/status`` (``status_extra``: ``cameras`` {id: state, frames, published, last_error, ...},
    ``errors``, ``model_error``, ``phone`` = the hub's counters) and the other cameras carry on.
    """

    name = "camera-live"

    def __init__(self, bus: BusConfig, args):
        super().__init__(bus)
        self.args = args
        self.specs = list(args.camera_specs or [])
        self.pose = None
        self.model_error: str | None = None
        self.errors: list[str] = []
        self.failed: dict[str, dict] = {}
        self.live: dict[str, object] = {}
        self.cam_tokens: dict[str, object] = {}
        self.hub = None
        self.server = None
        self.phone_ids: set[str] = set()
        self._lock = threading.Lock()
        self._lidar_tb: tuple[float, float] | None = None  # (epoch_wall, t0) the LiDAR ingestor declares
        self._watching_lidar_tb = False

    # -- helpers
    def _error(self, msg: str) -> None:
        self.errors.append(msg)
        del self.errors[:-20]
        self.log.error("camera-live: %s", msg)

    def _with_fx(self, fr):
        fx = getattr(self.args, "fx", None)
        if not fx or fr.K is not None:
            return fr
        import dataclasses

        import numpy as np

        w, h = fr.image_size  # principal point at the centre of the actual frame
        K = np.array([[fx, 0.0, w / 2.0 - 0.5], [0.0, fx, h / 2.0 - 0.5], [0.0, 0.0, 1.0]])
        return dataclasses.replace(fr, K=K)

    def _publish(self, fr) -> None:
        """LiveCamera callback (its thread): alive token on the first frame, then the frame."""
        fr = self._with_fx(fr)
        cid = fr.camera_id
        with self._lock:
            if cid not in self.cam_tokens:
                self.cam_tokens[cid] = declare_alive(self.session, self.site, "camera", cid, self.instance)
                self.log.info("camera %s joined", cid)
            self.publish(keys.camera_keypoints(self.site, cid), schema.encode(fr))

    def _withdraw(self, cid: str) -> None:
        with self._lock:
            tok = self.cam_tokens.pop(cid, None)
        if tok is not None:
            with contextlib.suppress(Exception):
                tok.undeclare()
            self.log.info("camera %s left", cid)

    # -- service
    def setup(self) -> None:
        from freecap_core.errors import FreeCapError
        from freecap_core.pose2d import CameraPose2D

        from ..sources.camera import CameraSource, LiveCamera, OnLidarTimeBase, SourceError, parse_camera_spec

        a = self.args
        try:
            self.pose = build_pose_pipeline(a)
            self.log.info("camera-live: 2D pose %s", describe_pose_pipeline(self.pose))
        except (FreeCapError, OSError, ValueError) as exc:
            self.model_error = f"2D pose models: {exc}"
        if self.model_error:
            self._error(self.model_error)
        self._CameraPose2D, self._LiveCamera = CameraPose2D, LiveCamera
        ids: set[str] = set()
        for text in self.specs:
            cid, spec_text = _split_camera_id(text)
            if len(self.specs) == 1 and a.camera_id and cid is None:
                cid = a.camera_id
            if spec_text.strip().lower() == "phone":
                self._start_phone()
                continue
            try:
                spec = parse_camera_spec(spec_text, camera_id=cid, realtime=True, loop=bool(a.loop))
                if spec.camera_id in ids:
                    raise SourceError(f"camera {spec.camera_id}: id used twice; name it with ID=SPEC")
                keys._check("camera", spec.camera_id)
                ids.add(spec.camera_id)
            except (FreeCapError, ValueError) as exc:
                self._fail(cid or spec_text, spec_text, f"{exc}")
                continue
            if self.pose is None:
                self._fail(spec.camera_id, spec_text, f"not started: {self.model_error}")
                continue
            try:
                src = CameraSource.open(spec)
            except (FreeCapError, OSError) as exc:
                self._fail(spec.camera_id, spec_text, str(exc))
                continue
            if src.host_clock:  # a webcam, a stream: stamped on the host clock, moved onto the LiDAR's time base
                self._watch_lidar_time_base()
                src = OnLidarTimeBase(src, lambda: self._lidar_tb)
            self.live[spec.camera_id] = LiveCamera(src, CameraPose2D(spec.camera_id, self.pose), self._publish).start()
            self.log.info("camera %s: %s opened", spec.camera_id, src.status().get("target"))

    def _fail(self, cid: str, spec_text: str, msg: str) -> None:
        self.failed[cid] = {"camera_id": cid, "spec": spec_text, "state": "failed", "last_error": msg}
        self._error(msg if msg.startswith(f"camera {cid}:") else f"camera {cid}: {msg}")

    def _start_phone(self) -> None:
        from ..sources.phone import PhoneHub
        from ..sources.phone_server import PhoneServer

        if self.hub is not None:
            return
        if self.pose is None:
            self._fail("phone", "phone", f"phones not served: {self.model_error}")
            return
        self._watch_lidar_time_base()
        a = self.args
        try:
            self.hub = PhoneHub(phone_token(self.bus), max_phones=getattr(a, "max_phones", None))
            certfile, keyfile = phone_tls_files(a)
            self.server = PhoneServer(self.hub, host=a.phone_host, port=int(a.phone_port), ssl_certfile=certfile,
                                      ssl_keyfile=keyfile).start()
            self.hub.announce(self.server.base_url, stream=sys.stderr)
            if certfile and not getattr(a, "ssl_certfile", None):
                print(SELF_SIGNED_HINT, file=sys.stderr, flush=True)
        except Exception as exc:  # a port in use, a bad certificate: phones are off, the rest carries on
            self.hub, self.server = None, None
            self._fail("phone", "phone", f"phone server on port {a.phone_port}: {type(exc).__name__}: {exc}")

    def _watch_lidar_time_base(self) -> None:
        """Keep the LiDAR ingestor's declared time base (its status' ``lidar_time_base``): phones, webcams and
        streams, stamped on the host clock, are moved onto it (:class:`services.sources.phone.PhoneSource`,
        :class:`services.sources.camera.OnLidarTimeBase`). Subscribes once."""
        from ..bus.service import decode_status, lidar_time_base

        if self._watching_lidar_tb:
            return
        self._watching_lidar_tb = True

        def cb(sample):
            with contextlib.suppress(Exception):
                tb = lidar_time_base(decode_status(sample.payload.to_bytes()) or {})
                if tb is not None:
                    self._lidar_tb = tb

        self._subs.append(self.session.declare_subscriber(keys.status(self.site, "lidar-ingest"), cb))

    def _sync_phones(self, version: int) -> int:
        from ..sources.phone import PhoneSource

        version = self.hub.wait_for_change(version, 0.2)
        now = set(self.hub.cameras())
        for cid in now - set(self.live):
            hub = self.hub

            def publish_and_report(fr, _hub=hub):
                self._publish(fr)
                _hub.report_people(fr.camera_id, fr.num_detections)

            if cid in self.live:  # a video camera already has this id
                continue
            src = PhoneSource(hub, cid, lidar_time_base=lambda: self._lidar_tb)
            self.live[cid] = self._LiveCamera(src, self._CameraPose2D(cid, self.pose), publish_and_report).start()
            self.phone_ids.add(cid)
            self.log.info("phone %s joined", cid)
        for cid in [c for c in self.phone_ids if c not in now]:
            self.phone_ids.discard(cid)
            self.live.pop(cid).stop(join_timeout=2.0)
            self._withdraw(cid)
        return version

    def status_extra(self) -> dict:
        cams = {cid: dict(v) for cid, v in self.failed.items()}
        for cid, live in list(self.live.items()):
            with contextlib.suppress(Exception):
                cams[cid] = {**live.status(), "alive": cid in self.cam_tokens}
        out = {"cameras": cams, "errors": list(self.errors), "model_error": self.model_error}
        if self.hub is not None:
            out["phone"] = {**self.hub.stats(), "url": self.server.base_url if self.server else None}
        return out

    def main_loop(self) -> None:
        version = 0
        try:
            while not self.stopping:
                if self.hub is not None:
                    version = self._sync_phones(version)
                else:
                    time.sleep(0.2)
                for cid, live in list(self.live.items()):  # ended or failed streams leave the bus
                    if not live.running and cid in self.cam_tokens:
                        st = live.status()
                        if st.get("state") == "failed" or st.get("last_error"):
                            self.log.error("camera %s: %s", cid, st.get("last_error"))
                        self._withdraw(cid)
        finally:
            for cid, live in list(self.live.items()):
                with contextlib.suppress(Exception):
                    live.stop(join_timeout=2.0)
                self._withdraw(cid)
            if self.server is not None:
                with contextlib.suppress(Exception):
                    self.server.stop(timeout_s=3.0)


#: ``--pose-model`` names of the shipped MoveNet pipelines: multipose + its single-person refinement.
SHIPPED_POSE = {"movenet": "movenet-lightning", "movenet-lightning": "movenet-lightning",
                "movenet-thunder": "movenet-thunder", "movenet-multipose": None}


def build_pose_pipeline(a):
    """The camera's 2D pose pipeline from the options: by default the shipped MoveNet (multipose +
    lightning on each person); ``--pose-model movenet-thunder | movenet-multipose`` the other shipped
    variants, or a MoveNet multipose .onnx file; an RTMPose SimCC file with ``--det-model`` the
    top-down RTMDet/YOLOX + RTMPose path. Raises ``ModelError`` naming the file and what was expected."""
    from freecap_core.errors import ModelError
    from freecap_core.movenet import MoveNetConfig, MoveNetPose
    from freecap_core.pose2d import DetectorConfig, Pose2DConfig, PoseModelConfig, TopDownPose

    pose_model = getattr(a, "pose_model", None) or "movenet"
    threads = int(getattr(a, "pose_threads", 1))
    long_side = int(getattr(a, "pose_long_side", None) or 256)
    if getattr(a, "det_model", None):
        if pose_model in SHIPPED_POSE:
            raise ModelError("--det-model is the detector of the top-down RTMPose path: give --pose-model RTMPOSE.onnx "
                             "too (the shipped MoveNet finds people itself)")
        return TopDownPose(Pose2DConfig(DetectorConfig.preset(a.det_family, a.det_model), PoseModelConfig(pose_model),
                                        intra_op_threads=threads))
    if pose_model in SHIPPED_POSE:
        return MoveNetPose(MoveNetConfig(refine=SHIPPED_POSE[pose_model], long_side=long_side,
                                         intra_op_threads=threads))
    if not str(pose_model).endswith(".onnx"):
        raise ModelError(f"--pose-model {pose_model!r}: neither a shipped model ({', '.join(SHIPPED_POSE)}) nor an "
                         ".onnx file")
    try:  # a MoveNet multipose file of one's own (the multipose contract is checked on load)
        return MoveNetPose(MoveNetConfig(multipose=pose_model, long_side=long_side, intra_op_threads=threads))
    except ModelError as exc:
        raise ModelError(f"{exc}. An RTMPose (SimCC) model needs a person detector: add --det-model DET.onnx") from None


def describe_pose_pipeline(pose) -> str:
    """One line for the log: which model files the pipeline runs."""
    if hasattr(pose, "multipose_path"):
        return f"MoveNet {pose.multipose_path} + refine {pose.refine_path}"
    return f"top-down {pose.config.detector.path} + {pose.config.pose.path}"


SELF_SIGNED_HINT = (
    "The phone page uses a self-signed certificate made for this machine, so each phone warns once that the\n"
    "connection is not private / the certificate is not trusted. That is expected here: choose 'Advanced' then\n"
    "'Proceed' (Chrome) or 'Show Details' then 'visit this website' (Safari). The same certificate is kept for\n"
    "later starts, so a phone asks only once per address.")


def phone_tls_files(a) -> tuple[str | None, str | None]:
    """The phone page's certificate and key: ``--ssl-certfile/--ssl-keyfile`` when given, none with
    ``--phone-http``, else the self-signed one kept in the user's config directory
    (:func:`services.sources.tls_cert.ensure_certificate`, made on the first start)."""
    if getattr(a, "ssl_certfile", None) or getattr(a, "ssl_keyfile", None):
        if not (a.ssl_certfile and a.ssl_keyfile):
            raise ValueError("--ssl-certfile and --ssl-keyfile go together")
        return a.ssl_certfile, a.ssl_keyfile
    if getattr(a, "phone_http", False):
        return None, None
    from ..sources.tls_cert import ensure_certificate, lan_addresses

    host = getattr(a, "phone_host", "0.0.0.0")
    return ensure_certificate(lan_addresses() if host in ("0.0.0.0", "", None) else sorted({host, "127.0.0.1"}))


def _split_camera_id(text: str) -> tuple[str | None, str]:
    """``ID=SPEC`` names a camera (``door=rtsp://...``); a plain spec keeps its default id."""
    head, sep, rest = str(text).partition("=")
    if sep and head and all(c.isalnum() or c in "-_." for c in head):
        return head, rest
    return None, str(text)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    add_source_arguments(p)
    p.add_argument("--only", default="", metavar="CAM,CAM", help="publish only these camera ids")
    add_camera_arguments(p)


def phone_token(bus: BusConfig) -> str:
    """The phone join token: ``$FREECAP_PHONE_TOKEN``, else the capture secret's (made once per site and
    kept in the user's config dir, :mod:`services.bus.secrets`): phones' URLs survive restarts."""
    import os

    from ..bus.secrets import ensure_secret

    token = os.environ.get("FREECAP_PHONE_TOKEN") or ensure_secret(bus.site, bus.secret).tokens.get("phone")
    if not token:
        import secrets

        logging.getLogger("freecap.camera-live").warning("no phone token in the capture secret (export the camera role with it): a random one, "
                    "valid until this process restarts")
        token = secrets.token_urlsafe(16)
    return token


def add_camera_arguments(p: argparse.ArgumentParser, *, with_id: bool = True) -> None:
    """Real-camera options (shared with ``freecap up``)."""
    g = p.add_argument_group("real cameras (instead of a scene or recording)")
    g.add_argument("--camera", "--source", dest="camera_specs", action="append", default=None, metavar="SPEC",
                   help="video:PATH, images:DIR, webcam:N, rtsp://..., phone; ID=SPEC names it (repeatable)")
    if with_id:
        g.add_argument("--camera-id", default=None, help="bus id of a single --camera (default: from the source)")
    g.add_argument("--det-model", "--detector", dest="det_model", default=None, metavar="DET.onnx",
                   help="person detector ONNX (RTMDet/YOLOX end2end) of the top-down RTMPose path (optional)")
    g.add_argument("--det-family", "--detector-family", dest="det_family", default="rtmdet",
                   choices=("rtmdet", "yolox"), help="detector normalisation (default rtmdet)")
    g.add_argument("--pose-model", default=None, metavar="NAME|POSE.onnx",
                   help="2D pose model: shipped movenet (default: multipose + lightning), movenet-thunder, "
                        "movenet-multipose; a MoveNet multipose .onnx; or an RTMPose SimCC .onnx with --det-model")
    g.add_argument("--pose-long-side", type=int, default=256,
                   help="MoveNet multipose input long side, px (multiple of 32; default 256)")
    g.add_argument("--pose-threads", type=int, default=1, help="onnxruntime intra-op threads (default 1)")
    g.add_argument("--fx", type=float, default=None, help="focal length, px, of the video cameras when known (K)")
    g.add_argument("--phone-port", type=int, default=8443, help="port of the phone page (default 8443)")
    g.add_argument("--phone-host", default="0.0.0.0", help="address the phone page listens on")
    g.add_argument("--ssl-certfile", default=None,
                   help="TLS certificate of the phone page (default: a self-signed one made once in the user's "
                        "config directory; phones need HTTPS)")
    g.add_argument("--ssl-keyfile", default=None, help="TLS key of the phone page")
    g.add_argument("--phone-http", action="store_true",
                   help="serve the phone page over plain HTTP (camera access then works from localhost only)")
    g.add_argument("--max-phones", type=int, default=None, help="phones connected at once (default: any)")


def main(args) -> int:
    if getattr(args, "camera_specs", None):
        return LiveCameraIngest(bus_config_from_args(args), args).run()
    return CameraIngest(bus_config_from_args(args), args).run()
