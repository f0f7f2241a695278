"""``GET /metrics``: the live system in the Prometheus text format (prometheus-client).

Mounted by the gateway's app factory. Each scrape reads the gateway's state (the same numbers
as ``GET /status``) through :class:`StatusCollector`; the end-to-end latency histogram is a
real cumulative Histogram fed by every result the gateway accepts (LiDAR capture time ->
arrival at the gateway, with the gateway's LiDAR time base).

Metrics (documented in ``docs/viewer.md``):

==============================================  =========  ====================================
``freecap_frames_in_total``                     counter    frames received, per service/instance/source
``freecap_frames_out_total``                    counter    frames published, same labels
``freecap_frames_dropped_total``                counter    frames dropped (queue full / superseded)
``freecap_frames_shed_total``                   counter    frames shed under overload (a newer frame of the same source was queued)
``freecap_frames_bad_total``                    counter    malformed frames dropped
``freecap_service_up``                          gauge      1 if the service is alive, per service/instance
``freecap_sensor_fps``                          gauge      frames per second seen at the gateway, per kind/sensor
``freecap_e2e_latency_seconds``                 histogram  LiDAR capture -> result at the gateway
``freecap_results_received_total``              counter    results received by the gateway
``freecap_people_tracked``                      gauge      people in the latest result
``freecap_cameras_alive``                       gauge      cameras with a live liveliness token
``freecap_camera_alive``                        gauge      per camera: 1 alive, 0 not
``freecap_camera_match_confidence``             gauge      per camera: mean matching confidence [0, 1]
``freecap_camera_matches``                      gauge      per camera: people matched in its last frame
``freecap_camera_reprojection_error_pixels``    gauge      per camera: median re-projection error
``freecap_camera_clock_offset_seconds``         gauge      per camera: t_lidar - t_camera
``freecap_camera_fps``                          gauge      per camera: keypoint frames per second
==============================================  =========  ====================================
"""

from __future__ import annotations

import contextlib
import math

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

#: Latency histogram buckets, seconds (targets: p99 <= 100 ms at 10 Hz, 150 ms at 20 Hz).
LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0)
_KINDS = ("in", "out", "dropped", "shed", "bad")


def _num(v) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def status_snapshot(state) -> dict:
    """What a scrape reads from the gateway state: the ``GET /status`` numbers as a plain dict.

    Keys: services (list of {name, instance, alive, counters}), sensors (list of {id, kind, fps}),
    cameras (list of camera dicts as ``GET /cameras``), persons_tracked, results_received,
    gateway_counters (the gateway's own counters snapshot).
    """
    import time

    rates = state.rates.rates(time.time())
    sensors = [{"id": i, "kind": k, "fps": rates.get(f"{k}/{i}", 0.0)}
               for k in ("lidar", "camera") for i in sorted(state.alive_ids(k))]
    with state.lock:
        tracked = len(state.latest.persons) if state.latest is not None else 0
        received = state.results_received
    return {"services": state.services(), "sensors": sensors, "cameras": state.cameras_view(),
            "persons_tracked": tracked, "results_received": received,
            "gateway_counters": state.counters.snapshot(), "gateway_instance": state.instance}


def metric_families(snap: dict):
    """Prometheus metric families (counters and gauges) from a :func:`status_snapshot` dict."""
    lab = ["service", "instance", "source"]
    fams = {k: CounterMetricFamily(f"freecap_frames_{k}", f"Frames {k} per service and source", labels=lab)
            for k in _KINDS}
    up = GaugeMetricFamily("freecap_service_up", "1 if the service is alive", labels=["service", "instance"])
    services = list(snap.get("services", []))
    if snap.get("gateway_counters") is not None:
        services.append({"name": "gateway", "instance": snap.get("gateway_instance", ""), "alive": True,
                         "counters": snap["gateway_counters"], "_own": True})
    seen_gateway = set()
    for s in services:
        name, inst = str(s.get("name", "")), str(s.get("instance", ""))
        if name == "gateway":
            if inst in seen_gateway:
                continue  # the gateway's own status also arrives over the bus: count it once
            seen_gateway.add(inst)
        if not s.get("_own"):
            up.add_metric([name, inst], 1.0 if s.get("alive") else 0.0)
        counters = s.get("counters") or {}
        for k in _KINDS:
            for src, n in sorted((counters.get(k) or {}).items()):
                v = _num(n)
                if v is not None:
                    fams[k].add_metric([name, inst, str(src)], v)
    yield from fams.values()
    yield up

    fps = GaugeMetricFamily("freecap_sensor_fps", "Frames per second seen at the gateway", labels=["kind", "sensor"])
    for s in snap.get("sensors", []):
        fps.add_metric([str(s.get("kind", "")), str(s.get("id", ""))], float(_num(s.get("fps")) or 0.0))
    yield fps
    yield CounterMetricFamily("freecap_results_received", "Results received by the gateway",
                              value=float(snap.get("results_received", 0)))
    yield GaugeMetricFamily("freecap_people_tracked", "People in the latest result",
                            value=float(snap.get("persons_tracked", 0)))
    cams = list(snap.get("cameras", []))
    yield GaugeMetricFamily("freecap_cameras_alive", "Cameras with a live liveliness token",
                            value=float(sum(1 for c in cams if c.get("alive"))))
    per_cam = {
        "alive": ("freecap_camera_alive", "1 if the camera is alive", lambda c: 1.0 if c.get("alive") else 0.0),
        "match_confidence": ("freecap_camera_match_confidence", "Mean matching confidence of the camera's last frame",
                             lambda c: _num(c.get("match_confidence"))),
        "matches": ("freecap_camera_matches", "People matched in the camera's last frame",
                    lambda c: _num(c.get("matches"))),
        "reproj": ("freecap_camera_reprojection_error_pixels", "Median re-projection error of matched joints",
                   lambda c: _num(c.get("reproj_err_px"))),
        "clock": ("freecap_camera_clock_offset_seconds", "Estimated clock offset t_lidar - t_camera",
                  lambda c: _num(c.get("clock_offset_s"))),
        "fps": ("freecap_camera_fps", "Camera keypoint frames per second", lambda c: _num(c.get("fps"))),
    }
    for name, help_, get in per_cam.values():
        g = GaugeMetricFamily(name, help_, labels=["camera"])
        for c in cams:
            v = get(c)
            if v is not None:
                g.add_metric([str(c.get("camera_id", ""))], v)
        yield g


class StatusCollector:
    """A prometheus-client collector that reads ``snapshot()`` at every scrape."""

    def __init__(self, snapshot):
        self._snapshot = snapshot

    def collect(self):
        yield from metric_families(self._snapshot())


class GatewayMetrics:
    """The registry of one gateway: the status collector plus the latency histogram."""

    def __init__(self, snapshot):
        self.registry = CollectorRegistry(auto_describe=False)
        self.registry.register(StatusCollector(snapshot))
        self.latency = Histogram("freecap_e2e_latency_seconds", "LiDAR capture time to result at the gateway",
                                 buckets=LATENCY_BUCKETS, registry=self.registry)

    def render(self) -> bytes:
        return generate_latest(self.registry)


def _latency_listener(state, metrics: GatewayMetrics):
    def on_result(res, t_recv):
        tb = state.time_base()  # None while the LiDAR clock's time base is still unknown
        if tb is None or t_recv is None:  # t_recv None: restored by a restarted gateway, no latency
            return
        lat = t_recv - (tb[0] + res.t - tb[1])
        if 0.0 <= lat < 30.0:  # as the gateway: outside, the LiDAR clock is not wall time
            metrics.latency.observe(lat)
    return on_result


@contextlib.asynccontextmanager
async def _lifespan(app):
    state = getattr(app.state, "gateway", None)
    if state is not None:
        metrics = GatewayMetrics(lambda: status_snapshot(state))
        state.add_results_listener(_latency_listener(state, metrics))
        app.state.metrics = metrics
    try:
        yield
    finally:
        app.state.metrics = None


router = APIRouter(tags=["metrics"], lifespan=_lifespan)


@router.get("/metrics", summary="Prometheus metrics (text exposition format)", response_class=Response,
            responses={200: {"content": {"text/plain": {}}}, 503: {"description": "gateway not started"}})
def metrics_route(request: Request) -> Response:
    m = getattr(request.app.state, "metrics", None)
    if m is None:
        raise HTTPException(status_code=503, detail="gateway is starting: metrics are not ready")
    return Response(content=m.render(), media_type=CONTENT_TYPE_LATEST)


__all__ = ["router", "GatewayMetrics", "metric_families", "status_snapshot", "LATENCY_BUCKETS"]
