"""Configuration of a synthetic capture scene: people, cameras, the LiDAR and the detector stand-ins.

Everything is a frozen dataclass; build variants with :func:`dataclasses.replace`, e.g.
``replace(preset_config("mixed5"), lidar_beams=128)``. Units: metres, seconds, degrees where a
name ends in ``_deg``. World = LiDAR frame (z up, ground plane ``z = -lidar_height_m``), see
``docs/conventions.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from ..camera import Intrinsics
from ..errors import ShapeError

#: Motions a synthetic person can perform (see :mod:`freecap_core.synthetic.motions`).
MOTIONS: tuple[str, ...] = ("walk", "run", "jump", "wave", "squat", "dance", "idle", "sit", "freestyle", "wander")
#: the procedural motions (a different generator: random smooth joint-angle signals, not the scripted curves),
#: used by the validation scenes only (``freecap_core.synthetic.wide``)
PROCEDURAL_MOTIONS = frozenset({"freestyle", "wander"})
#: Motions that move the person along a curved path across the area.
MOVING_MOTIONS = frozenset({"walk", "run", "wander"})
TRAJECTORIES: tuple[str, ...] = ("static", "orbit", "follow", "handheld")
#: Velodyne VLP-32C beam elevations (degrees): dense (0.33 deg) around the horizon, sparse at the edges.
VLP32C_ELEVATIONS_DEG = (
    -25.0, -15.639, -11.31, -8.843, -7.254, -6.148, -5.333, -4.667, -4.0, -3.667, -3.333, -3.0, -2.667, -2.333,
    -2.0, -1.667, -1.333, -1.0, -0.667, -0.333, 0.0, 0.333, 0.667, 1.0, 1.333, 1.667, 2.333, 3.333, 4.667, 7.0,
    10.333, 15.0,
)
#: Default vertical field of view (min, max) elevation in degrees for each beam count.
DEFAULT_VFOV_DEG = {16: (-15.0, 15.0), 32: (-25.0, 15.0), 64: (-24.9, 2.0), 128: (-22.5, 22.5)}


def make_intrinsics(width: int, height: int, f_over_diag: float = 0.9, *, principal_offset_px=(0.0, 0.0)) -> Intrinsics:
    """Pinhole intrinsics with ``fx = fy = f_over_diag * sqrt(w^2 + h^2)`` px, principal point near the centre.

    >>> make_intrinsics(1280, 720, 1.0).fx  # doctest: +ELLIPSIS
    1468.60...
    """
    if not 0.2 <= f_over_diag <= 5.0:
        raise ShapeError(f"f_over_diag: {f_over_diag} is not a plausible focal length (0.2-5 x image diagonal)")
    f = float(f_over_diag) * math.hypot(width, height)
    return Intrinsics(f, f, width / 2.0 - 0.5 + principal_offset_px[0], height / 2.0 - 0.5 + principal_offset_px[1],
                      int(width), int(height))


@dataclass(frozen=True)
class PersonSpec:
    """One synthetic person. ``None`` fields are drawn from the scene's seed.

    motion: one of :data:`MOTIONS`. height_m: standing height, metres (1.5-1.95 drawn).
    start_xy_m: initial pelvis position on the ground (world x, y metres); drawn inside the
    scene area when None. speed_mps: walking/running speed (walk 1.0-1.5, run 2.4-3.4 drawn).
    phase: motion phase in [0, 1) (drawn unless the scene is synchronised).
    """

    motion: str = "walk"
    height_m: float | None = None
    start_xy_m: tuple[float, float] | None = None
    speed_mps: float | None = None
    phase: float | None = None
    enter_s: float | None = None
    leave_s: float | None = None

    def __post_init__(self):
        if self.enter_s is not None and self.leave_s is not None and self.leave_s <= self.enter_s:
            raise ShapeError(f"PersonSpec: leave_s {self.leave_s} must be after enter_s {self.enter_s}")
        if self.motion not in MOTIONS:
            raise ShapeError(f"PersonSpec.motion: {self.motion!r} is not one of {MOTIONS}")
        if self.height_m is not None and not 1.2 <= self.height_m <= 2.2:
            raise ShapeError(f"PersonSpec.height_m: {self.height_m} m is outside 1.2-2.2 m")


@dataclass(frozen=True)
class CameraSpec:
    """One synthetic camera.

    camera_id: sensor id. intrinsics: the TRUE intrinsics (what a calibration would give).
    fps: frame rate on the camera clock. clock_offset_s: ``t_lidar = t_camera + clock_offset_s``
    (|offset| <= 0.3 s). reports_K: when False the emitted ``CameraKeypoints.K`` is None.
    trajectory: "static" | "orbit" | "follow" | "handheld". start_s / stop_s: LiDAR-clock
    window in which the camera emits frames (None = until the end).

    Placement (relative to the scene area centre): ``azimuth_deg`` (0 = on the LiDAR's side,
    i.e. towards the origin), ``distance_m`` horizontal distance from the area centre,
    ``height_m`` above the ground. orbit_deg_per_s: orbit angular speed. follow_person:
    index of the followed person. shake_deg: handheld rotation jitter (RMS, degrees).

    Detector noise: ``kp_noise_frac`` per-axis pixel noise as a fraction of the person's
    pixel height (wrists/ankles x1.6), ``miss_rate`` probability a visible person is not
    detected in a frame, ``fp_rate`` mean number of false-positive people per frame.
    """

    camera_id: str
    intrinsics: Intrinsics
    fps: float = 30.0
    clock_offset_s: float = 0.0
    reports_K: bool = True
    trajectory: str = "static"
    start_s: float = 0.0
    stop_s: float | None = None
    azimuth_deg: float = 0.0
    distance_m: float = 8.0
    height_m: float = 1.6
    orbit_deg_per_s: float = 6.0
    follow_person: int = 0
    shake_deg: float = 0.6
    kp_noise_frac: float = 0.02
    miss_rate: float = 0.03
    fp_rate: float = 0.1

    def __post_init__(self):
        if not 1.0 <= self.fps <= 240.0:
            raise ShapeError(f"camera {self.camera_id}: fps {self.fps} outside 1-240")
        if abs(self.clock_offset_s) > 0.3:
            raise ShapeError(f"camera {self.camera_id}: |clock_offset_s| = {abs(self.clock_offset_s)} s exceeds 0.3 s")
        if self.trajectory not in TRAJECTORIES:
            raise ShapeError(f"camera {self.camera_id}: trajectory {self.trajectory!r} is not one of {TRAJECTORIES}")
        if self.stop_s is not None and self.stop_s <= self.start_s:
            raise ShapeError(f"camera {self.camera_id}: stop_s {self.stop_s} must be after start_s {self.start_s}")
        if not (0.0 <= self.miss_rate < 1.0 and self.fp_rate >= 0.0 and 0.0 <= self.kp_noise_frac < 0.5):
            raise ShapeError(f"camera {self.camera_id}: detector noise settings out of range")


@dataclass(frozen=True)
class SceneConfig:
    """A synthetic capture scene.

    people: explicit :class:`PersonSpec` list; num_people more are drawn with motions from
    ``motion_mix`` (motion -> weight). synchronised: everyone performs ``people[0]``'s motion
    (or the mix's first motion) with the same parameters and phase.
    Area: people start inside the rectangle ``area_center_m`` +- ``area_size_m / 2`` (world
    x, y metres) and at least ``min_range_m`` from the LiDAR; walkers stay inside it.
    LiDAR (at the world origin, ``lidar_height_m`` above the ground): beams 16/32/64/128,
    ``lidar_hz`` 10-20, vertical FoV (deg) default per beam count, ``lidar_beam_layout``
    "uniform" (evenly spaced over the FoV) or "vlp32c" (the VLP-32C's table, 32 beams), azimuth resolution,
    range noise (m, 1 sigma), max range, dropout probability per return.
    LiDAR person stand-in: ``lidar_joint_sigma_m`` per-axis joint noise at 10 m (grows with
    range), people beyond ``persons_max_range_m`` are not emitted.
    """

    people: Sequence[PersonSpec] = ()
    num_people: int = 0
    motion_mix: Sequence[tuple[str, float]] = (("walk", 0.4), ("idle", 0.15), ("wave", 0.1), ("run", 0.1),
                                                ("dance", 0.1), ("squat", 0.05), ("jump", 0.05), ("sit", 0.05))
    cameras: Sequence[CameraSpec] = ()
    synchronised: bool = False
    area_center_m: tuple[float, float] = (9.0, 0.0)
    area_size_m: tuple[float, float] = (8.0, 8.0)
    min_range_m: float = 3.0
    min_spacing_m: float = 1.2
    lidar_beams: int = 32
    lidar_hz: float = 10.0
    lidar_height_m: float = 1.8
    lidar_vfov_deg: tuple[float, float] | None = None
    lidar_beam_layout: str = "uniform"
    lidar_azimuth_res_deg: float = 0.2
    lidar_range_noise_m: float = 0.02
    lidar_max_range_m: float = 100.0
    lidar_dropout: float = 0.03
    lidar_joint_sigma_m: float = 0.034
    persons_max_range_m: float = 30.0
    name: str = "custom"

    def __post_init__(self):
        object.__setattr__(self, "people", tuple(self.people))
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "motion_mix", tuple((str(m), float(w)) for m, w in self.motion_mix))
        n = len(self.people) + int(self.num_people)
        if not 1 <= n <= 30:
            raise ShapeError(f"scene {self.name}: {n} people; synthetic scenes hold 1-30")
        for m, w in self.motion_mix:
            if m not in MOTIONS or w < 0:
                raise ShapeError(f"motion_mix: {m!r} with weight {w} (motions: {MOTIONS}, weights >= 0)")
        if self.num_people and sum(w for _, w in self.motion_mix) <= 0:
            raise ShapeError("motion_mix: weights sum to 0; give at least one positive weight")
        if self.lidar_beams not in DEFAULT_VFOV_DEG:
            raise ShapeError(f"lidar_beams: {self.lidar_beams}; use one of {sorted(DEFAULT_VFOV_DEG)}")
        if self.lidar_beam_layout not in ("uniform", "vlp32c"):
            raise ShapeError(f"lidar_beam_layout: {self.lidar_beam_layout!r}; use 'uniform' or 'vlp32c'")
        if self.lidar_beam_layout == "vlp32c" and self.lidar_beams != 32:
            raise ShapeError(f"lidar_beam_layout 'vlp32c' has 32 beams, got lidar_beams={self.lidar_beams}")
        if not 5.0 <= self.lidar_hz <= 30.0:
            raise ShapeError(f"lidar_hz: {self.lidar_hz} Hz outside 5-30 Hz (real spinning LiDARs run 10-20 Hz)")
        if not 0.3 <= self.lidar_height_m <= 5.0:
            raise ShapeError(f"lidar_height_m: {self.lidar_height_m} m outside 0.3-5 m")
        ids = [c.camera_id for c in self.cameras]
        if len(set(ids)) != len(ids):
            raise ShapeError(f"cameras: duplicate camera ids {ids}")
        if self.cameras and any(not 0 <= c.follow_person < n for c in self.cameras if c.trajectory == "follow"):
            raise ShapeError(f"cameras: follow_person must index one of the {n} people")

    @property
    def total_people(self) -> int:
        return len(self.people) + int(self.num_people)

    @property
    def vfov_deg(self) -> tuple[float, float]:
        return self.lidar_vfov_deg if self.lidar_vfov_deg is not None else DEFAULT_VFOV_DEG[self.lidar_beams]

    @property
    def ground_z_m(self) -> float:
        """World z of the ground plane, metres."""
        return -float(self.lidar_height_m)

    def summary(self) -> dict:
        """A JSON-friendly summary (recording metadata)."""
        return {
            "name": self.name, "people": self.total_people, "synchronised": self.synchronised,
            "motions": sorted({p.motion for p in self.people} | ({m for m, w in self.motion_mix if w > 0}
                                                                  if self.num_people else set())),
            "cameras": [
                {"id": c.camera_id, "size": [c.intrinsics.width, c.intrinsics.height], "fps": c.fps,
                 "trajectory": c.trajectory, "reports_K": c.reports_K, "clock_offset_s": c.clock_offset_s,
                 "start_s": c.start_s, "stop_s": c.stop_s}
                for c in self.cameras
            ],
            "lidar": {"beams": self.lidar_beams, "hz": self.lidar_hz, "height_m": self.lidar_height_m,
                      "vfov_deg": list(self.vfov_deg), "azimuth_res_deg": self.lidar_azimuth_res_deg},
            "area_center_m": list(self.area_center_m), "area_size_m": list(self.area_size_m),
        }

