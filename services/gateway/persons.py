"""``GET /persons``, ``GET /poses/latest``, ``GET /persons/{id}/pose``."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path

from .deps import StateDep
from .models import PersonPose, PersonSummary, Poses

router = APIRouter(tags=["persons"])

#: A person not in a result for this long (wall s) is listed as inactive.
ACTIVE_S = 2.0


@router.get("/persons", response_model=list[PersonSummary], summary="People tracked (recently or now)")
def persons(state: StateDep) -> list[PersonSummary]:
    now = time.time()
    with state.lock:
        recs = [(pid, dict(r)) for pid, r in state.persons.items()]
    return [PersonSummary(id=pid, first_seen_t=r["first_seen_t"], last_seen_t=r["last_seen_t"], frames=r["frames"],
                          active=now - r["last_seen_wall"] < ACTIVE_S, sensors=r["pose"]["sensors"])
            for pid, r in sorted(recs)]


@router.get("/poses/latest", response_model=Poses, summary="The latest result: every person's SMPL pose")
def poses_latest(state: StateDep) -> Poses:
    with state.lock:
        msg = getattr(state, "latest_json", None)
    if msg is None:
        return Poses(t=None, seq=None, shape_model=None, persons=[])
    return Poses(**msg)


@router.get("/persons/{person_id}/pose", response_model=PersonPose,
            responses={404: {"description": "person never seen (or forgotten)"}})
def person_pose(person_id: Annotated[int, Path(ge=0, description="LiDAR track id")],
                state: StateDep) -> PersonPose:
    with state.lock:
        rec = state.persons.get(person_id)
    if rec is None:
        raise HTTPException(status_code=404, detail=f"person {person_id} is not tracked on site {state.site!r} "
                                                    "(GET /persons lists the ids)")
    return PersonPose(**rec["pose"])
