"""``GET /cameras`` and ``GET /cameras/{camera_id}``: estimated pose, matching confidence, clock offset."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from .deps import StateDep
from .models import CameraInfo

router = APIRouter(tags=["cameras"])


@router.get("/cameras", response_model=list[CameraInfo], summary="Every camera seen on the bus")
def cameras(state: StateDep) -> list[CameraInfo]:
    return [CameraInfo(**c) for c in state.cameras_view()]


@router.get("/cameras/{camera_id}", response_model=CameraInfo, responses={404: {"description": "unknown camera"}})
def camera(camera_id: str, state: StateDep) -> CameraInfo:
    for c in state.cameras_view():
        if c["camera_id"] == camera_id:
            return CameraInfo(**c)
    raise HTTPException(status_code=404, detail=f"camera {camera_id!r} not seen on site {state.site!r}")
