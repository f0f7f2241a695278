"""Simulate a synthetic scene into a recording (what ``freecap simulate`` runs).

The streams are written exactly as they travel the bus (``services.bus.schema`` msgpack frames via
:class:`services.bus.recording.RecordingWriter`): ``lidar.lidar0.persons``, ``lidar.lidar0.points``
(unless ``points=False``) and ``camera.<id>.keypoints``; the ground truth goes to
``DIR/ground_truth.npz`` (:class:`freecap_core.synthetic.GroundTruth`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from freecap_core.frames import CameraKeypoints, LidarPersons, LidarSweep
from freecap_core.synthetic import SceneConfig, build_scene

from ..bus import keys
from ..bus.recording import RecordingWriter, stream_name
from ..progress import ProgressBar


@dataclass(frozen=True)
class SimulationStats:
    """What one simulation wrote and how fast: frames per stream, wall time s, speed x real time."""

    seconds: float
    wall_s: float
    cpu_s: float
    frames: dict
    points: int

    @property
    def speed(self) -> float:
        return self.seconds / max(self.wall_s, 1e-9)


def simulate_recording(scene: str | SceneConfig, out_dir, *, seed: int = 0, seconds: float = 10.0,
                       points: bool = True, site: str = "default", overwrite: bool = False,
                       progress: bool = True) -> SimulationStats:
    """Build scene ``scene`` and write its streams and ground truth into the recording ``out_dir``."""
    t0 = time.perf_counter()
    c0 = time.process_time()
    bar = ProgressBar(seconds, "simulating", unit=" s") if progress else None
    if bar:
        bar.update(0.0, force=True)
    sc = build_scene(scene, seed=seed, seconds=seconds)
    out = Path(out_dir)
    meta = {"scene": sc.config.name, "seed": int(seed), "seconds": float(seconds), "points": bool(points),
            "site": site, "source": "freecap simulate", "config": sc.config.summary(),
            "lidar_sensor_id": sc.lidar_sensor_id, "lidar_hz": sc.lidar_hz}
    s_persons = stream_name(keys.lidar_persons(site, sc.lidar_sensor_id))
    s_points = stream_name(keys.lidar_points(site, sc.lidar_sensor_id))
    s_cam = {c.camera_id: stream_name(keys.camera_keypoints(site, c.camera_id)) for c in sc.cameras}
    n_points = 0
    with RecordingWriter(out, metadata=meta, overwrite=overwrite) as w:
        for fr in sc.iter_frames(points=points):
            if isinstance(fr, LidarPersons):
                w.append(s_persons, fr)
                if bar:
                    bar.update(fr.t)
            elif isinstance(fr, LidarSweep):
                w.append(s_points, fr)
                n_points += len(fr.points)
            elif isinstance(fr, CameraKeypoints):
                w.append(s_cam[fr.camera_id], fr)
        sc.ground_truth.save(out / "ground_truth.npz")
        frames = dict(w._counts)
    if bar:
        bar.update(seconds, force=True)
        bar.close()
    return SimulationStats(float(seconds), time.perf_counter() - t0, time.process_time() - c0, frames, n_points)
