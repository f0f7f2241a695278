"""``freecap run lidar-ingest``: publish LiDAR frames on the bus, paced in real time.

Sources: a synthetic scene (``--scene NAME``, default) or a recording (``--replay DIR``). Each
LiDAR person frame goes to ``keys.lidar_persons(site, sensor)`` (and sweeps to
``keys.lidar_points`` with ``--points``) at wall time ``epoch + t`` where ``t`` is the frame's
LiDAR time (s) relative to the first LiDAR frame. ``epoch`` (wall-clock seconds, ``--epoch``;
default: now + 0.5 s; at a start gate, ``--epoch-file``, the gate's, and nothing until it opens) is declared in
the status (field ``lidar_time_base``: ``epoch_wall``, ``t0``) so
the gateway and the benchmark can turn a result's LiDAR time back into wall time and measure latency end
to end.
The sensor declares ``alive/lidar/<sensor>/<instance>`` while it streams.

A real LiDAR: ``--lidar SPEC`` (``pcd:DIR``, ``velodyne:PORT[:MODEL]``, ``udp:PORT``; see
:func:`services.sources.lidar.open_lidar_source`) runs :class:`LiveLidarIngest`: every sweep goes
through people segmentation + tracking + the pose model (:class:`freecap_core.lidar_pose.LidarPersonsStage`,
the committed default model unless ``--lidar-model PATH``) and its ``LidarPersons`` are published.
File sweeps are paced at ``epoch + (t - t_first)`` (so they line up with synthetic cameras on the same
epoch); live sensors publish as sweeps complete, with ``lidar_time_base`` taken from the first sweep. A corrupt
file, a truncated packet, an empty sweep or a sweep the stage cannot process is dropped and counted
(``/status``: ``source.dropped_reasons``, ``dropped``); a source or model that cannot be opened is an
error in the log and in ``/status`` (``errors``) while the process stays up.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import threading
import time

from freecap_core.frames import LidarPersons, LidarSweep

from ..bus import keys, schema
from ..bus.service import LIDAR_TIME_BASE, Service, time_base_map
from ..bus.session import BusConfig, add_bus_arguments, bus_config_from_args, declare_alive
from ..sources.replay import SourceMixin, add_source_arguments, paced

log = logging.getLogger(__name__)


class LidarIngest(SourceMixin, Service):
    """Publishes LiDAR persons frames (and sweeps with ``--points``) paced in real time."""

    name = "lidar-ingest"

    def __init__(self, bus: BusConfig, args):
        super().__init__(bus)
        self.args = args
        # at a start gate (--epoch-file) the epoch is unknown until the gate opens: no time base declared till then
        self.epoch = None if getattr(args, "epoch_file", None) else args.epoch if args.epoch is not None else \
            time.time() + 0.5
        self.published = 0
        self.last_t: float | None = None
        self.sensors: dict[str, object] = {}
        self.done = False

    def setup(self) -> None:
        self.frames, self.offsets, self.t0 = self.open_source(
            self.args, want=lambda fr: isinstance(fr, (LidarPersons, LidarSweep)))

    def status_extra(self) -> dict:
        tb = None if self.epoch is None else time_base_map((self.epoch, self.t0))
        return {LIDAR_TIME_BASE: tb, "published": self.published,
                "last_t": self.last_t, "sensors": sorted(self.sensors), "done": self.done,
                "source": self.args.replay or f"scene:{self.args.scene}", "waiting_for_start": self.waiting_for_start}

    def main_loop(self) -> None:
        if not self.await_start():
            return
        for fr in paced(self.frames, epoch=self.epoch, t0=self.t0, stop=lambda: self.stopping,
                        camera_offsets=self.offsets):
            if fr.sensor_id not in self.sensors:
                self.sensors[fr.sensor_id] = declare_alive(self.session, self.site, "lidar", fr.sensor_id, self.instance)
                self._tokens.append(self.sensors[fr.sensor_id])
            if isinstance(fr, LidarPersons):
                payload = schema.encode(fr)
                wall = time.time()  # the hand-off to the bus (a local subscriber may have it before put returns)
                self.publish(keys.lidar_persons(self.site, fr.sensor_id), payload)
                if self.hops is not None:
                    self.hops.mark("publish", fr.sensor_id, fr.seq, fr.t, wall)
                self.published += 1
                self.last_t = fr.t
            else:
                self.publish(keys.lidar_points(self.site, fr.sensor_id), schema.encode(fr))
        self.done = True
        self.log.info("lidar-ingest: source finished after %d frames", self.published)
        for tok in self.sensors.values():  # the sensor streams no more (the fuser stops shedding for it)
            with contextlib.suppress(Exception):
                tok.undeclare()
            self._tokens.remove(tok)
        self.sensors.clear()
        while not self.stopping:  # stay alive (status, token) until told to stop
            time.sleep(0.1)


_FILE_KINDS = ("pcd", "files", "dir", "ply", "bin", "kitti", "npy", "npz")


class LiveLidarIngest(Service):
    """A real LiDAR source -> segmentation + tracking + pose model -> ``LidarPersons`` on the bus.

    Never fatal on data: see the module docstring. ``status_extra``: ``source`` (the source's
    counters: sweeps, points, dropped, dropped_reasons, last_error), ``stage`` (per sensor: the
    segmenter's counters and persons), ``dropped`` (sweeps dropped here: late, processing error),
    ``errors`` (source / model that could not be opened), ``model``, ``lidar_time_base``.
    """

    name = "lidar-ingest"

    def __init__(self, bus: BusConfig, args):
        super().__init__(bus)
        self.args = args
        self.spec = str(args.lidar)
        kind = self.spec.partition(":")[0].lower() if ":" in self.spec else "files"
        self.is_file = kind in _FILE_KINDS
        self.epoch: float | None = args.epoch if self.is_file else None
        self.t0: float | None = None
        self.source = None
        self.estimator = None
        self.stages: dict[str, object] = {}
        self.sensors: dict[str, object] = {}
        self.errors: list[str] = []
        self.dropped: dict[str, int] = {}
        self.published = 0
        self.last_t: float | None = None
        self.done = False

    def _error(self, msg: str) -> None:
        self.errors.append(msg)
        self.log.error("lidar-ingest: %s", msg)

    def _drop(self, reason: str) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1

    def setup(self) -> None:
        from freecap_core.errors import FreeCapError
        from freecap_core.lidar_pose import LidarPoseEstimator

        from ..sources.lidar import open_lidar_source

        a = self.args
        try:
            self.estimator = LidarPoseEstimator(a.lidar_model, threads=a.lidar_threads)
        except FreeCapError as exc:
            self._error(f"pose model: {exc}")
        try:
            self.source = open_lidar_source(self.spec, sensor_id=a.sensor_id, rate_hz=a.lidar_rate, realtime=False,
                                            loop=bool(a.loop))
        except (FreeCapError, OSError) as exc:
            self._error(f"source {self.spec}: {exc} (check the path / that the port is free)")

    def status_extra(self) -> dict:
        src = self.source.stats if self.source is not None else None
        return {LIDAR_TIME_BASE: time_base_map((self.epoch or 0.0, self.t0 or 0.0)), "published": self.published,
                "last_t": self.last_t, "sensors": sorted(self.sensors), "done": self.done, "source": self.spec,
                "source_stats": dict(src) if src else None,
                "model": str(self.estimator.path) if self.estimator is not None else None,
                "stage": {sid: st.stats for sid, st in self.stages.items()}, "dropped": dict(self.dropped),
                "errors": list(self.errors)}

    def _stage(self, sensor_id: str):
        from freecap_core.lidar_pose import LidarPersonsStage

        st = self.stages.get(sensor_id)
        if st is None:
            st = self.stages[sensor_id] = LidarPersonsStage(self.estimator)
        return st

    def main_loop(self) -> None:
        if self.source is None or self.estimator is None:
            while not self.stopping:  # stay up: the error is in the log and in /status
                time.sleep(0.1)
            return
        closer = threading.Thread(target=lambda: (self._stop.wait(), self.source.close()), daemon=True)
        closer.start()
        try:
            self._stream()
        finally:
            self.source.close()
        self.done = True
        self.log.info("lidar-ingest: source %s finished after %d frames", self.spec, self.published)
        while not self.stopping:
            time.sleep(0.1)

    def _pace(self, t: float) -> bool:
        """Wait until a file sweep's wall time; False when it is already too late (dropped) or stopping."""
        if self.t0 is None:
            self.t0 = t
            if self.epoch is None:
                self.epoch = time.time() + 0.2
        due = self.epoch + (t - self.t0)
        if due < time.time() - 0.5:
            self._drop("late")
            return False
        while not self.stopping:
            wait = due - time.time()
            if wait <= 0:
                return True
            time.sleep(min(wait, 0.05))
        return False

    def _stream(self) -> None:
        from freecap_core.frames import LidarSweep as _Sweep

        for sweep in self.source:
            if self.stopping:
                return
            if self.is_file:
                if not self._pace(sweep.t):
                    continue
            elif self.t0 is None:  # a live sensor's clock: wall time of its first sweep
                self.t0, self.epoch = sweep.t, time.time()
            sid = sweep.sensor_id
            try:
                t_start = time.perf_counter()
                persons = self._stage(sid).process(sweep)
                payload = schema.encode(persons)
                self.latency.add(time.perf_counter() - t_start)  # segmentation + tracking + model + encode
            except Exception as exc:  # a sweep the stage cannot handle is dropped, never fatal
                self._drop("processing error")
                self.rlog.warning("stage", "lidar-ingest: sweep %d dropped: %s: %s", sweep.seq,
                                  type(exc).__name__, exc)
                continue
            if sid not in self.sensors:
                self.sensors[sid] = declare_alive(self.session, self.site, "lidar", sid, self.instance)
                self._tokens.append(self.sensors[sid])
                self.log.info("lidar %s: first sweep (%d points)", sid, len(sweep.points))
            if getattr(self.args, "points", False) and isinstance(sweep, _Sweep):
                self.publish(keys.lidar_points(self.site, sid), schema.encode(sweep))
            wall = time.time()
            self.publish(keys.lidar_persons(self.site, sid), payload)
            if self.hops is not None:
                self.hops.mark("publish", sid, persons.seq, persons.t, wall)
            self.published += 1
            self.last_t = sweep.t


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    add_source_arguments(p)
    p.add_argument("--points", action="store_true", help="also publish raw point sweeps (bandwidth heavy)")


    g = p.add_argument_group("real LiDAR (instead of the synthetic stand-in)")
    g.add_argument("--lidar", default=None, metavar="SPEC", help="pcd:DIR, velodyne:PORT[:MODEL], udp:PORT")
    g.add_argument("--lidar-model", default=None, metavar="MODEL.onnx",
                   help="point-cloud pose model (default: the committed freecap_core/models/lidar_pose.onnx)")
    g.add_argument("--lidar-rate", type=float, default=10.0, help="sweep rate of a folder without timestamps, Hz")
    g.add_argument("--lidar-threads", type=int, default=1, help="onnxruntime threads of the pose model")
    g.add_argument("--sensor-id", default="lidar0", help="sensor id on the bus (default lidar0)")


def main(args) -> int:
    if getattr(args, "lidar", None):
        return LiveLidarIngest(bus_config_from_args(args), args).run()
    return LidarIngest(bus_config_from_args(args), args).run()
