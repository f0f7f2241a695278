"""Synthetic capture scenes: presets, :func:`build_scene` and the :class:`Scene` frame stream.

A scene is deterministic per (preset or config, seed, seconds): every random draw comes from a
``numpy.random.SeedSequence`` keyed by the seed, the scene name and the component (people,
LiDAR stand-in, each camera by its id, each point sweep by its index), so adding a camera
leaves the others' detections unchanged and ``points=True`` does not change the other streams.
"""

from __future__ import annotations

import heapq
import zlib
from collections.abc import Iterator
from dataclasses import replace

import numpy as np

from ..errors import ShapeError
from ..frames import CameraKeypoints, LidarPersons, LidarSweep
from .cameras import camera_poses
from .config import CameraSpec, PersonSpec, SceneConfig, make_intrinsics
from .detectors import CameraTrack, camera_detections, lidar_person_estimates
from .lidar import SpinningLidar
from .people import Crowd
from .truth import CameraTruth, GroundTruth

LIDAR_ID = "lidar0"


def _cam(cid, w, h, f, **kw) -> CameraSpec:
    return CameraSpec(camera_id=cid, intrinsics=make_intrinsics(w, h, f), **kw)


def _single_walker(seconds):
    return SceneConfig(name="single_walker", people=[PersonSpec("walk")], area_center_m=(8.0, 0.0),
                       area_size_m=(6.0, 6.0),
                       cameras=[_cam("cam0", 1920, 1080, 0.9, fps=30.0, azimuth_deg=30.0, distance_m=7.0)])


def _mixed5(seconds):
    return SceneConfig(
        name="mixed5",
        people=[PersonSpec("walk"), PersonSpec("wave"), PersonSpec("run"), PersonSpec("dance"), PersonSpec("squat")],
        area_center_m=(9.0, 0.0), area_size_m=(8.0, 8.0),
        cameras=[_cam("cam0", 1920, 1080, 0.8, fps=30.0, azimuth_deg=25.0, distance_m=8.0),
                 _cam("cam1", 1280, 720, 0.7, fps=25.0, trajectory="orbit", azimuth_deg=-70.0, distance_m=8.0,
                      clock_offset_s=0.06, orbit_deg_per_s=4.0)])


def _ten_people_4cams(seconds):
    return SceneConfig(
        name="ten_people_4cams", people=[PersonSpec("walk")], num_people=9, area_center_m=(10.0, 0.0),
        area_size_m=(10.0, 10.0),
        cameras=[
            _cam("cam0", 1920, 1080, 0.75, fps=30.0, trajectory="orbit", azimuth_deg=20.0, distance_m=9.0,
                 orbit_deg_per_s=5.0),
            _cam("cam1", 1280, 720, 0.7, fps=30.0, trajectory="follow", follow_person=0, azimuth_deg=-60.0,
                 distance_m=5.0, reports_K=False, height_m=1.7),
            _cam("phone0", 1080, 1920, 0.75, fps=30.0, trajectory="handheld", azimuth_deg=100.0, distance_m=8.0,
                 height_m=1.5, shake_deg=0.8, kp_noise_frac=0.022),
            _cam("cam3", 1280, 720, 0.65, fps=20.0, trajectory="orbit", azimuth_deg=-140.0, distance_m=9.0,
                 orbit_deg_per_s=-4.0, clock_offset_s=0.18, height_m=2.2),
        ])


def _crowd20(seconds):
    return SceneConfig(
        name="crowd20", num_people=20, area_center_m=(11.0, 0.0), area_size_m=(12.0, 12.0),
        cameras=[_cam("cam0", 1920, 1080, 0.7, fps=30.0, azimuth_deg=15.0, distance_m=10.0, height_m=2.5),
                 _cam("cam1", 1920, 1080, 0.7, fps=30.0, trajectory="orbit", azimuth_deg=-80.0, distance_m=10.0,
                      orbit_deg_per_s=3.0, clock_offset_s=-0.08),
                 _cam("phone0", 1080, 1920, 0.8, fps=30.0, trajectory="handheld", azimuth_deg=90.0, distance_m=9.0)])


def _sync_crowd(seconds):
    return SceneConfig(
        name="sync_crowd", people=[PersonSpec("dance")], num_people=11, synchronised=True,
        area_center_m=(9.0, 0.0), area_size_m=(8.0, 8.0), min_spacing_m=1.5,
        cameras=[_cam("cam0", 1920, 1080, 0.75, fps=30.0, azimuth_deg=20.0, distance_m=8.0),
                 _cam("cam1", 1280, 720, 0.7, fps=30.0, trajectory="orbit", azimuth_deg=-60.0, distance_m=8.0,
                      clock_offset_s=0.1)])


def _camera_joins(seconds):
    return SceneConfig(
        name="camera_joins", num_people=4, area_center_m=(8.0, 0.0), area_size_m=(7.0, 7.0),
        cameras=[_cam("cam0", 1920, 1080, 0.8, fps=30.0, azimuth_deg=20.0, distance_m=7.0),
                 _cam("late0", 1280, 720, 0.7, fps=30.0, trajectory="handheld", azimuth_deg=-50.0, distance_m=7.0,
                      start_s=0.5 * seconds, clock_offset_s=-0.12)])


def _far_walkers(seconds):
    return SceneConfig(
        name="far_walkers", people=[PersonSpec("walk") for _ in range(6)], area_center_m=(14.0, 0.0),
        area_size_m=(12.0, 10.0),
        cameras=[_cam("cam0", 1920, 1080, 1.1, fps=30.0, azimuth_deg=10.0, distance_m=10.0, height_m=2.0)])


def _come_and_go(seconds):
    s = float(seconds)
    return SceneConfig(
        name="come_and_go",
        people=[PersonSpec("walk"), PersonSpec("walk", enter_s=0.25 * s), PersonSpec("idle", leave_s=0.6 * s),
                PersonSpec("wave", enter_s=0.4 * s, leave_s=0.9 * s), PersonSpec("run", enter_s=0.5 * s),
                PersonSpec("dance")],
        area_center_m=(9.0, 0.0), area_size_m=(8.0, 8.0),
        cameras=[_cam("cam0", 1920, 1080, 0.8, fps=30.0, azimuth_deg=20.0, distance_m=8.0),
                 _cam("phone0", 1080, 1920, 0.75, fps=30.0, trajectory="handheld", azimuth_deg=-60.0,
                      distance_m=7.0, clock_offset_s=0.05)])


_PRESETS = {
    "single_walker": ("one person walking curved paths at 5-11 m, one static 1080p camera", _single_walker),
    "mixed5": ("5 people (walk, wave, run, dance, squat), a static and an orbiting camera", _mixed5),
    "ten_people_4cams": ("10 people, 4 moving cameras: orbit, follow (no K), handheld phone portrait, "
                         "orbit with 0.18 s clock offset", _ten_people_4cams),
    "crowd20": ("20 people with mixed motions at 5-17 m, 3 cameras (static, orbit, handheld phone)", _crowd20),
    "sync_crowd": ("12 people dancing in sync (same motion, same phase), 2 cameras", _sync_crowd),
    "camera_joins": ("4 people, a static camera plus a handheld one that joins halfway through", _camera_joins),
    "come_and_go": ("6 people, 4 of whom enter or leave during the capture (absent = NaN truth), 2 cameras",
                    _come_and_go),
    "far_walkers": ("6 walkers at 8-20 m from the LiDAR (range and sparsity), one long-lens camera", _far_walkers),
}


def list_presets() -> dict[str, str]:
    """Stable preset name -> one-line description."""
    return {k: v[0] for k, v in _PRESETS.items()}


def preset_config(name: str, seconds: float = 10.0) -> SceneConfig:
    """The :class:`SceneConfig` of preset ``name`` (for variants via ``dataclasses.replace``).

    ``seconds`` only matters for presets that schedule events (``camera_joins`` starts its
    second camera at ``seconds / 2``).
    """
    if name not in _PRESETS:
        raise ShapeError(f"unknown scene preset {name!r}; presets: {', '.join(_PRESETS)}")
    return _PRESETS[name][1](float(seconds))


def _rng(seed: int, name: str, *parts) -> np.random.Generator:
    key = [int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode())] + [
        zlib.crc32(p.encode()) if isinstance(p, str) else int(p) for p in parts]
    return np.random.default_rng(np.random.SeedSequence(key))


class Scene:
    """A built synthetic scene. Use :func:`build_scene`.

    Attributes: config (:class:`SceneConfig`), seed, seconds, lidar_sensor_id ("lidar0"),
    lidar_hz, cameras (list of :class:`CameraSpec`), crowd, ground_truth (:class:`GroundTruth`).
    """

    def __init__(self, config: SceneConfig, seed: int, seconds: float):
        if not 0.1 <= seconds <= 3600.0:
            raise ShapeError(f"seconds: {seconds} outside 0.1-3600 s")
        self.config = config
        self.seed = int(seed)
        self.seconds = float(seconds)
        self.lidar_sensor_id = LIDAR_ID
        self.lidar_hz = float(config.lidar_hz)
        self.cameras: list[CameraSpec] = list(config.cameras)
        name = config.name
        self.crowd = Crowd(config, _rng(seed, name, "people"), self.seconds)
        n_sweeps = max(1, int(np.floor(self.seconds * self.lidar_hz - 1e-9)) + 1)
        self.lidar_t = np.arange(n_sweeps) / self.lidar_hz
        pb = self.crowd.evaluate_chunked(self.lidar_t)
        self._lidar_joints = pb.joints
        self.lidar_estimates = lidar_person_estimates(config, self.crowd, pb, _rng(seed, name, "lidar_persons"))
        self.camera_tracks: dict[str, CameraTrack] = {}
        for spec in self.cameras:
            pose_rng = _rng(seed, name, "camera_pose", spec.camera_id)

            def poses(t, spec=spec, pose_rng=pose_rng):
                return camera_poses(spec, config, self.crowd, t, pose_rng)

            self.camera_tracks[spec.camera_id] = camera_detections(
                spec, config, self.crowd, self.seconds, _rng(seed, name, "camera", spec.camera_id), poses)
        self._lidar: SpinningLidar | None = None
        cams = {}
        for cid, tr in self.camera_tracks.items():
            s = tr.spec
            det_frame = np.concatenate([np.full(len(p), i, np.int64) for i, p in enumerate(tr.persons)]
                                       + [np.zeros(0, np.int64)])
            det_person = np.concatenate(list(tr.persons) + [np.zeros(0, np.int64)])
            cams[cid] = CameraTruth(cid, tr.t_lidar, tr.R, tr.t, det_frame, det_person, float(s.clock_offset_s),
                                    fps=float(s.fps), reports_K=bool(s.reports_K), width=int(s.intrinsics.width),
                                    height=int(s.intrinsics.height), trajectory=s.trajectory, K=s.intrinsics.K,
                                    t_cam=tr.t_cam, dist=None if s.intrinsics.dist is None else s.intrinsics.dist_array)
        cr = self.crowd
        self.ground_truth = GroundTruth(
            lidar_sensor_id=LIDAR_ID, lidar_hz=self.lidar_hz, person_ids=cr.person_ids.copy(),
            heights_m=cr.heights_m.copy(), bone_scale=cr.bone_scale.copy(), offsets=cr.offsets.copy(),
            lidar_t=self.lidar_t.copy(), joints=pb.joints, theta=pb.theta, trans=pb.trans,
            present=cr.present(self.lidar_t), cameras=cams, motions=cr.motions,
            metadata={"scene": name, "seed": self.seed, "seconds": self.seconds},
        )

    # ------------------------------------------------------------------ frames
    @property
    def lidar(self) -> SpinningLidar:
        if self._lidar is None:
            self._lidar = SpinningLidar(self.config, LIDAR_ID)
        return self._lidar

    def lidar_sweep(self, seq: int) -> tuple[LidarSweep, np.ndarray]:
        """The point cloud of sweep ``seq`` and its per-point person labels (N,) int64 (-1 = ground)."""
        if not 0 <= seq < len(self.lidar_t):
            raise IndexError(f"sweep {seq} outside 0..{len(self.lidar_t) - 1}")
        rng = _rng(self.seed, self.config.name, "points", seq)
        j = self._lidar_joints[seq]
        here = np.isfinite(j).all(axis=(1, 2))  # absent people are not in the sweep
        sweep, labels = self.lidar.cast(j[here], self.crowd.capsule_radii[here], self.crowd.person_ids[here],
                                        rng, t=float(self.lidar_t[seq]), seq=seq)
        return sweep, labels

    def lidar_persons(self, seq: int) -> LidarPersons:
        """The LiDAR person stand-in's output for sweep ``seq``."""
        e = self.lidar_estimates
        m = e.emitted[seq]
        return LidarPersons(
            sensor_id=LIDAR_ID, t=float(self.lidar_t[seq]), seq=int(seq), track_ids=self.crowd.person_ids[m],
            joints=e.joints[seq, m], confidence=e.confidence[seq, m], centroids=e.centroids[seq, m],
            body_pose=e.body_pose[seq, m])

    def camera_frame(self, camera_id: str, index: int) -> CameraKeypoints:
        """Frame ``index`` (= seq) of camera ``camera_id``."""
        tr = self.camera_tracks[camera_id]
        s = tr.spec
        return CameraKeypoints(
            camera_id=camera_id, t=float(tr.t_cam[index]), seq=int(index),
            image_size=(s.intrinsics.width, s.intrinsics.height), keypoints=tr.keypoints[index],
            scores=tr.scores[index], K=s.intrinsics.K if s.reports_K else None, boxes=tr.boxes[index])

    def iter_frames(self, points: bool = False) -> Iterator[LidarSweep | LidarPersons | CameraKeypoints]:
        """Every frame of the capture merged in LiDAR-clock capture-time order.

        Per sweep: the :class:`LidarSweep` (when ``points``) then the :class:`LidarPersons`;
        camera frames are placed by ``t_cam + clock_offset_s``. Frames with equal times come
        LiDAR first, then cameras in config order. Point labels of every emitted sweep are
        recorded into ``ground_truth.point_labels_by_seq``.
        """
        def stream(times, rank, src):
            return ((float(t), rank, k, src, k) for k, t in enumerate(times))

        streams = [stream(self.lidar_t, 0, "lidar")]
        for ci, (cid, tr) in enumerate(self.camera_tracks.items()):
            streams.append(stream(tr.t_lidar, 1 + ci, cid))
        for _, _, _, src, idx in heapq.merge(*streams):
            if src == "lidar":
                if points:
                    sweep, labels = self.lidar_sweep(idx)
                    li = np.flatnonzero(labels >= 0)
                    self.ground_truth.point_labels_by_seq[idx] = (li, labels[li], len(labels))
                    yield sweep
                yield self.lidar_persons(idx)
            else:
                yield self.camera_frame(src, idx)


def build_scene(preset_or_config: str | SceneConfig, seed: int = 0, seconds: float = 10.0) -> Scene:
    """Build a synthetic scene, deterministic per (preset or config, seed, seconds).

    >>> scene = build_scene("single_walker", seed=0, seconds=1.0)
    >>> scene.ground_truth.joints.shape  # 10 sweeps at 10 Hz, 1 person, SMPL-24
    (10, 1, 24, 3)
    """
    if isinstance(preset_or_config, str):
        config = preset_config(preset_or_config, seconds)
    elif isinstance(preset_or_config, SceneConfig):
        config = preset_or_config
    else:
        raise ShapeError(f"build_scene: expected a preset name or a SceneConfig, got {type(preset_or_config).__name__}")
    return Scene(config, seed, seconds)


__all__ = ["Scene", "build_scene", "list_presets", "preset_config", "replace"]
