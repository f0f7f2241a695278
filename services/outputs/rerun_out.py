"""``freecap run rerun-out --sink spawn|'connect [URL]'|'save FILE.rrd'``: the live capture into Rerun.

Subscribes the results (``keys.smpl_results``), the LiDAR sweeps (``keys.lidar_points``) and the camera
estimates (``keys.camera_estimate``), each into a latest-wins lane per source (the viewer wants the
newest, a slow sink skips frames and counts them as dropped), and logs every decoded frame with
:class:`services.outputs.rerun_log.RerunLog` on the capture timeline (``docs/rerun.md``). ``--smpl-model``
(default ``$FREECAP_SMPL_MODEL``) adds each person's mesh. A bad frame is counted and logged, never
fatal. Status like every service, plus ``logged`` (results, sweeps, estimates) and ``sink``.
"""

from __future__ import annotations

import argparse
import os

from freecap_core.frames import CameraEstimate, LidarSweep, PoseResults

from ..bus import keys
from ..bus.inbox import Item
from ..bus.service import Service
from ..bus.session import BusConfig, add_bus_arguments, bus_config_from_args


class RerunOutService(Service):
    name = "rerun-out"

    def __init__(self, bus: BusConfig, *, sink: str, smpl_model: str | None = None, max_points: int | None = None):
        super().__init__(bus)
        from .rerun_log import DEFAULT_MAX_POINTS, RerunLog, open_stream, smpl_mesh_fn

        self.sink = sink
        self.stream = open_stream(sink)
        self.rerun = RerunLog(self.stream, mesh_fn=smpl_mesh_fn(smpl_model),
                                max_points=max_points or DEFAULT_MAX_POINTS)

    def setup(self) -> None:
        self.lane("results", policy="latest", maxlen=1, priority=0)
        self.lane("estimates", policy="latest", maxlen=64, priority=1)
        self.lane("points", policy="latest", maxlen=8, priority=2)
        self.subscribe(keys.smpl_results(self.site), "results")
        self.subscribe(keys.camera_estimate(self.site), "estimates")
        self.subscribe(keys.lidar_points(self.site), "points")

    def handle(self, item: Item) -> None:
        expect = {"results": PoseResults, "estimates": CameraEstimate, "points": LidarSweep}[item.lane]
        fr = self.decode(item, expect)
        if fr is not None:
            self.rerun.log(fr)

    def status_extra(self) -> dict:
        return {"sink": self.sink, "logged": dict(self.rerun.logged)}

    def run(self, **kwargs) -> int:
        try:
            return super().run(**kwargs)
        finally:
            self.stream.flush()
            self.stream.disconnect()


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--sink", required=True, help="spawn | 'connect [URL]' | 'save FILE.rrd' (docs/rerun.md)")
    p.add_argument("--smpl-model", default=os.environ.get("FREECAP_SMPL_MODEL") or None, metavar="PATH",
                   help="your licensed SMPL file, to log meshes (default $FREECAP_SMPL_MODEL)")
    p.add_argument("--max-points", type=int, default=None, help="LiDAR points logged per sweep (default 50000)")


def main(args) -> int:
    try:
        svc = RerunOutService(bus_config_from_args(args), sink=args.sink, smpl_model=args.smpl_model,
                              max_points=args.max_points)
    except (ValueError, RuntimeError) as exc:
        import logging

        logging.getLogger("freecap.rerun-out").error("rerun-out: %s", exc)
        return 2
    return svc.run()
