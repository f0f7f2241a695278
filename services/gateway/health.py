"""``GET /health`` and ``GET /status``."""

from __future__ import annotations

import time

from fastapi import APIRouter

from .deps import StateDep
from .models import Health, Status

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health, summary="Is the gateway up and on the bus?")
def health(state: StateDep) -> Health:
    return Health(ok=state.session is not None, site=state.site, uptime_s=time.time() - state.started_wall,
                  bus_open=state.session is not None)


@router.get("/status", response_model=Status,
            summary="Services and sensors alive, rates, latencies, drops and bad frames, cameras")
def status(state: StateDep) -> Status:
    now = time.time()
    rates = state.rates.rates(now)
    sensors = [{"id": i, "kind": k, "alive": True, "fps": rates.get(f"{k}/{i}", 0.0)}
               for k in ("lidar", "camera") for i in sorted(state.alive_ids(k))]
    with state.lock:
        tracked = len(state.latest.persons) if state.latest is not None else 0
        received = state.results_received
    services = state.services()
    degraded = sorted({f"{sv['name']}: {why}" for sv in services if sv["alive"]
                       for why in (sv["extra"].get("degraded") or []) if isinstance(why, str)})
    return Status(site=state.site, services=services, sensors=sensors, cameras=state.cameras_view(),
                  persons_tracked=tracked, results_received=received, latency=state.latency.summary(),
                  gateway=state.own_status(), degraded=degraded)
