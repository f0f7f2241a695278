"""Rerun output: FreeCap's frames as Rerun log calls on the capture's timeline (``docs/rerun.md``).

No bus and no web stack here: :class:`RerunLog` takes the frames of :mod:`freecap_core.frames`
(decoded results, LiDAR sweeps, camera estimates) and logs them to a ``rerun.RecordingStream``;
``freecap export --format rrd`` feeds it a recording, ``freecap up --rerun`` the live bus. Needs the
optional extra ``pip install 'freecap[rerun]'`` (``rerun-sdk``), imported only when used.

Entities (world = the LiDAR frame, z up, metres; declared ``ViewCoordinates.FLU``)::

    world                               ViewCoordinates FLU (static)
    world/lidar/<sensor>                Points3D: the sweep's points (at most ``max_points``, evenly thinned)
    world/persons/<id>/joints           Points3D (24): PersonResult.joints
    world/persons/<id>/bones            LineStrips3D (23): parent joint -> joint
    world/persons/<id>/mesh             Mesh3D: the SMPL mesh, when a ``mesh_fn`` (an SMPL model) is given
    world/cameras/<camera>              Transform3D (camera -> world: R^T, centre) + Pinhole (K, image size, RDF)
    world/cameras/<camera>/status       TextLog: the estimate's status (ok, tracking, searching, lost, no_solution)
    health/<camera>/<metric>            Scalars: reproj_err_px, inliers, matches, clock_offset_ms

Timeline ``capture``: the LiDAR clock (FreeCap's reference clock), seconds, as a Rerun duration;
a camera estimate is logged at its ``t_lidar``. A person who is no longer in the results is cleared
(``Clear`` on ``world/persons/<id>/{joints,bones,mesh}``) so the viewer shows no frozen skeleton.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from freecap_core.frames import CameraEstimate, LidarSweep, PersonResult, PoseResults
from freecap_core.skeleton import SMPL_PARENTS

#: The timeline every FreeCap entity is logged on (LiDAR-clock seconds).
TIMELINE = "capture"
#: Rerun application id of FreeCap recordings.
APPLICATION_ID = "freecap"
#: Largest LiDAR sweep logged as is; bigger ones are thinned evenly to this many points.
DEFAULT_MAX_POINTS = 50_000


def _rr():
    try:
        import rerun as rr
    except ImportError:  # pragma: no cover - depends on the install
        raise RuntimeError("the Rerun output needs rerun-sdk: pip install 'freecap[rerun]'") from None
    return rr


def open_stream(sink: str, *, recording_id: str | None = None):
    """A ``rerun.RecordingStream`` writing to ``sink``: ``spawn`` (start a viewer), ``connect[ URL]``
    (a running viewer, default its local gRPC address) or ``save FILE.rrd``; a bare ``*.rrd`` path is ``save``."""
    rr = _rr()
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id)
    kind, _, arg = sink.strip().partition(" ")
    arg = arg.strip()
    if kind.endswith(".rrd") and not arg:
        kind, arg = "save", kind
    if kind == "spawn":
        rec.spawn()
    elif kind == "connect":
        rec.connect_grpc(arg) if arg else rec.connect_grpc()
    elif kind == "save" and arg:
        rec.save(arg)
    else:
        raise ValueError(f"rerun sink {sink!r}: use spawn, 'connect [URL]' or 'save FILE.rrd'")
    return rec


class RerunLog:
    """Log FreeCap frames to one Rerun recording stream (see the module docstring for the entities).

    stream: a ``rerun.RecordingStream`` (:func:`open_stream`); mesh_fn: ``PersonResult -> (vertices
    (V, 3) m world, faces (F, 3))`` or None (no meshes); max_points: LiDAR points per sweep kept.
    """

    def __init__(self, stream, *, mesh_fn: Callable[[PersonResult], tuple[np.ndarray, np.ndarray]] | None = None,
                 max_points: int = DEFAULT_MAX_POINTS):
        self.rr = _rr()
        self.stream = stream
        self.mesh_fn = mesh_fn
        self.max_points = int(max_points)
        self._persons: set[int] = set()
        self.logged = {"results": 0, "sweeps": 0, "estimates": 0}
        stream.log("world", self.rr.ViewCoordinates.FLU, static=True)

    def _at(self, t: float) -> None:
        self.stream.set_time(TIMELINE, duration=float(t))

    def log(self, frame) -> bool:
        """Log any supported frame (PoseResults, LidarSweep, CameraEstimate); False for other types."""
        if isinstance(frame, PoseResults):
            self.log_results(frame)
        elif isinstance(frame, LidarSweep):
            self.log_sweep(frame)
        elif isinstance(frame, CameraEstimate):
            self.log_estimate(frame)
        else:
            return False
        return True

    def log_results(self, results: PoseResults) -> None:
        rr = self.rr
        self._at(results.t)
        now = set()
        for p in results.persons:
            base = f"world/persons/{p.person_id}"
            now.add(p.person_id)
            j = np.asarray(p.joints, dtype=np.float32)
            self.stream.log(f"{base}/joints", rr.Points3D(j, radii=0.03, class_ids=p.person_id))
            strips = np.stack([j[SMPL_PARENTS[1:]], j[1:]], axis=1)  # (23, 2, 3)
            self.stream.log(f"{base}/bones", rr.LineStrips3D(strips, radii=0.015, class_ids=p.person_id))
            if self.mesh_fn is not None and p.betas is not None:
                verts, faces = self.mesh_fn(p)
                self.stream.log(f"{base}/mesh", rr.Mesh3D(vertex_positions=np.asarray(verts, np.float32),
                                                          triangle_indices=np.asarray(faces, np.uint32)))
        for pid in sorted(self._persons - now):
            for part in ("joints", "bones", "mesh"):
                self.stream.log(f"world/persons/{pid}/{part}", rr.Clear(recursive=False))
        self._persons = now
        self.logged["results"] += 1

    def log_sweep(self, sweep: LidarSweep) -> None:
        self._at(sweep.t)
        pts = sweep.points[:, :3]
        if len(pts) > self.max_points:
            pts = pts[np.linspace(0, len(pts) - 1, self.max_points).astype(np.int64)]
        self.stream.log(f"world/lidar/{sweep.sensor_id}", self.rr.Points3D(pts, radii=0.01))
        self.logged["sweeps"] += 1

    def log_estimate(self, est: CameraEstimate) -> None:
        rr = self.rr
        self._at(est.t_lidar)
        base = f"world/cameras/{est.camera_id}"
        if est.has_pose:
            R = np.asarray(est.R_cam_from_world)
            centre = -R.T @ np.asarray(est.t_cam_from_world)
            self.stream.log(base, rr.Transform3D(translation=centre, mat3x3=R.T))
            self.stream.log(base, rr.Pinhole(image_from_camera=np.asarray(est.K), resolution=list(est.image_size),
                                             camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.3))
        self.stream.log(f"{base}/status", rr.TextLog(est.status))
        for name, value in camera_health(est).items():
            if np.isfinite(value):
                self.stream.log(f"health/{est.camera_id}/{name}", rr.Scalars(value))
        self.logged["estimates"] += 1


def smpl_mesh_fn(path: str | None):
    """``PersonResult -> (vertices (V, 3) m world, faces (F, 3))`` with the user's SMPL model file at
    ``path``; None without a path or when the file has no faces."""
    if not path:
        return None
    from freecap_core.smpl_model import load_smpl_model

    model = load_smpl_model(path)
    if model.faces is None:
        return None
    return lambda p: (model.forward(p.theta, p.trans, p.betas)[0], model.faces)


def camera_health(est: CameraEstimate) -> dict[str, float]:
    """The per-camera health scalars logged under ``health/<camera>/``: re-projection error (px), PnP
    inliers, matched people, clock offset (ms)."""
    return {"reproj_err_px": float(est.reproj_err_px), "inliers": float(est.inliers),
            "matches": float(len(est.matches)), "clock_offset_ms": float(est.clock_offset_s) * 1e3}


__all__ = ["TIMELINE", "APPLICATION_ID", "DEFAULT_MAX_POINTS", "open_stream", "RerunLog", "camera_health",
           "smpl_mesh_fn"]
