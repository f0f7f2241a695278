"""Typed response models of the gateway (pydantic; they make the OpenAPI schema at ``/docs``).

Units: metres, radians, pixels, seconds; times ``t`` on the LiDAR clock; world = LiDAR frame.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, Field


class Health(BaseModel):
    ok: bool
    site: str
    uptime_s: float
    bus_open: bool


class ServiceStatus(BaseModel):
    name: str
    instance: str
    alive: bool
    status_age_s: float
    pid: int | None = None
    host: str | None = None
    counters: dict[str, Any] = Field(default_factory=dict, description="in/out/dropped/bad per source, last_error")
    latency: dict[str, Any] = Field(default_factory=dict, description="per-frame processing time p50/p99 ms")
    queues: dict[str, int] = Field(default_factory=dict)
    extra: dict[str, Any] = Field(default_factory=dict)


class SensorStatus(BaseModel):
    id: str
    kind: str
    alive: bool
    fps: float


class Latency(BaseModel):
    n: int
    p50_ms: float | None
    p99_ms: float | None


class CameraInfo(BaseModel):
    camera_id: str
    alive: bool
    fps: float
    status: str = Field(description="ok | ambiguous (a pose the data do not single out; not fused) | tracking | "
                                    "searching | lost | no_solution | clock_out_of_range (its clock is farther "
                                    "from the LiDAR's than the matcher's offset search: clock_residual_s) | "
                                    "waiting | starved (frames arrive but the matcher drops them all)")
    t: float | None = None
    t_lidar: float | None = None
    R_cam_from_world: list[list[float]] | None = None
    t_cam_from_world: list[float] | None = None
    centre_world_m: list[float] | None = None
    K: list[list[float]] | None = None
    image_size: list[int] | None = None
    matches: int = 0
    match_confidence: float = 0.0
    clock_offset_s: float | None = None
    reproj_err_px: float | None = None
    inliers: int = 0
    rotation_sigma_deg: float | None = Field(None, description="1 sigma of the rotation along its worst axis, deg")
    centre_sigma_m: float | None = Field(None, description="1 sigma of the camera centre along its worst axis, m")
    focal_sigma_px: float | None = Field(None, description="1 sigma of the focal length, px (0: K given)")
    all_frames_dropped: bool = Field(False, description="a matcher reports every recent frame of it dropped")
    clock_residual_s: float | None = Field(None, description="the camera's clock offset to the LiDAR as the matcher "
                                           "observes it (LiDAR time - camera time), s; null: not known yet")
    clock_residual_sigma_s: float | None = Field(None, description="1 sigma of clock_residual_s, s")
    clock_in_range: bool = Field(True, description="the matcher's clock-offset search (+-max_offset_s) reaches it")


class Status(BaseModel):
    site: str
    services: list[ServiceStatus]
    sensors: list[SensorStatus]
    cameras: list[CameraInfo]
    persons_tracked: int
    results_received: int
    latency: Latency = Field(description="LiDAR capture -> result at the gateway")
    gateway: dict[str, Any]
    degraded: list[str] = Field(default_factory=list, description=(
        "work shed under overload, per live service (e.g. 'fuser: camera refinement off', "
        "'matcher: camera frames shed: 12'); empty when nothing is shed. LiDAR frames are never shed"))


class PersonPose(BaseModel):
    id: int
    t: float = Field(description="LiDAR-clock time of the result, s")
    theta: list[list[float]] = Field(description="(24, 3) axis-angle, radians; theta[0] global orientation")
    trans: list[float] = Field(description="(3,) pelvis position, metres, world frame")
    joints: list[list[float]] = Field(description="(24, 3) SMPL-24 joints, metres, world frame")
    height_m: float
    bone_scale: list[float] = Field(description="(23,) per-bone scale of the template")
    betas: list[float] | None = Field(None, description="SMPL shape when an SMPL model was used")
    sensors: list[str]
    fit_err_m: float | None = None
    confidence: list[float] | None = Field(None, description=(
        "(24,) the fused joints' confidence, [0, 1]; 0 = no sensor saw the joint (its position is the template "
        "posed by the others); null when the result does not carry it"))


class Poses(BaseModel):
    t: float | None
    seq: int | None
    shape_model: str | None
    persons: list[PersonPose]


class PersonSummary(BaseModel):
    id: int
    first_seen_t: float
    last_seen_t: float
    frames: int
    active: bool
    sensors: list[str]
