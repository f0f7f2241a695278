"""``freecap run SERVICE``: run one FreeCap service in this process (each has ``--help``)."""

from __future__ import annotations

import importlib

#: service name -> (module, one-line help)
SERVICES = {
    "lidar-ingest": ("services.stages.lidar_ingest", "publish LiDAR person frames (synthetic scene or recording)"),
    "camera-ingest": ("services.stages.camera_ingest", "publish camera keypoint frames (synthetic scene or recording)"),
    "matcher": ("services.stages.matcher", "match each camera's 2D people to the LiDAR tracks, estimate its pose"),
    "fuser": ("services.stages.fuser", "fuse LiDAR and camera views into 3D joints"),
    "solver": ("services.stages.solver", "fit SMPL pose and shape to the fused joints"),
    "merger": ("services.stages.merger", "merge the solver shards' partial results into one per LiDAR frame"),
    "gateway": ("services.gateway.app", "REST + WebSocket gateway (FastAPI), http://127.0.0.1:8000/docs"),
    "vmc-out": ("services.outputs.vmc_out", "send the results as VMC (OSC/UDP) to Unity, Unreal, Blender, VSeeFace"),
    "rerun-out": ("services.outputs.rerun_out", "log results, LiDAR points and cameras to Rerun (spawn, connect, save)"),
}


def register(sub) -> None:
    p = sub.add_parser("run", help="run one service of the live system")
    ssub = p.add_subparsers(dest="service", metavar="SERVICE")
    for name, (modname, help_) in SERVICES.items():
        mod = importlib.import_module(modname)
        sp = ssub.add_parser(name, help=help_, description=(mod.__doc__ or help_).strip().splitlines()[0])
        mod.add_arguments(sp)
        sp.set_defaults(func=mod.main)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
