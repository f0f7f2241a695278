"""Every Zenoh key expression FreeCap uses, in one place. Documented in ``docs/bus.md``.

Layout: ``freecap/<site>/<domain>/<sensor>/<stream>``. ``site`` separates captures sharing
one Zenoh network (default ``default``); sensor ids are ``[A-Za-z0-9._-]{1,64}``.

| key | payload (``services.bus.schema``) |
|---|---|
| ``freecap/<site>/lidar/<id>/points`` | ``freecap.lidar_sweep`` |
| ``freecap/<site>/lidar/<id>/persons`` | ``freecap.lidar_persons`` |
| ``freecap/<site>/camera/<id>/keypoints`` | ``freecap.camera_keypoints`` |
| ``freecap/<site>/camera/<id>/estimate`` | ``freecap.camera_estimate`` |
| ``freecap/<site>/fused/joints`` | ``freecap.fused_persons`` |
| ``freecap/<site>/results/smpl`` | ``freecap.pose_results`` |
| ``freecap/<site>/outbox/results/<producer>`` | queryable: a producer's kept results (``services.bus.outbox``) |
| ``freecap/<site>/alive/<kind>/<id>/<instance>`` | liveliness tokens (no payload) |
| ``freecap/<site>/status/<service>/<instance>`` | JSON status of a service (msgpack map) |
"""

from __future__ import annotations

import re

_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
PREFIX = "freecap"


def _check(name: str, value: str) -> str:
    if not isinstance(value, str) or not _ID.match(value):
        raise ValueError(f"{name} {value!r}: use 1-64 characters of [A-Za-z0-9._-]")
    return value


def lidar_points(site: str, sensor: str = "*") -> str:
    return f"{PREFIX}/{_check('site', site)}/lidar/{sensor if sensor == '*' else _check('sensor', sensor)}/points"


def lidar_persons(site: str, sensor: str = "*") -> str:
    return f"{PREFIX}/{_check('site', site)}/lidar/{sensor if sensor == '*' else _check('sensor', sensor)}/persons"


def camera_keypoints(site: str, camera: str = "*") -> str:
    return f"{PREFIX}/{_check('site', site)}/camera/{camera if camera == '*' else _check('camera', camera)}/keypoints"


def camera_estimate(site: str, camera: str = "*") -> str:
    return f"{PREFIX}/{_check('site', site)}/camera/{camera if camera == '*' else _check('camera', camera)}/estimate"


def fused_joints(site: str) -> str:
    return f"{PREFIX}/{_check('site', site)}/fused/joints"


def smpl_results(site: str) -> str:
    return f"{PREFIX}/{_check('site', site)}/results/smpl"


def smpl_shard_results(site: str) -> str:
    """Partial results of one solver shard (some persons of a LiDAR frame), for the merger."""
    return f"{PREFIX}/{_check('site', site)}/shards/smpl"


def results_outbox(site: str, producer: str = "*") -> str:
    """The queryable of a results producer's kept results (``services.bus.outbox``), by its instance id."""
    p = producer if producer == "*" else _check("producer", producer)
    return f"{PREFIX}/{_check('site', site)}/outbox/results/{p}"


def alive(site: str, kind: str = "*", ident: str = "*", instance: str = "*") -> str:
    parts = [kind, ident, instance]
    parts = [p if p in ("*", "**") else _check("id", p) for p in parts]
    return f"{PREFIX}/{_check('site', site)}/alive/" + "/".join(parts)


def status(site: str, service: str = "*", instance: str = "*") -> str:
    s = service if service == "*" else _check("service", service)
    i = instance if instance == "*" else _check("instance", instance)
    return f"{PREFIX}/{_check('site', site)}/status/{s}/{i}"


def all_site(site: str) -> str:
    """Everything of one site (what ``freecap record`` subscribes to)."""
    return f"{PREFIX}/{_check('site', site)}/**"


def parse(key: str) -> dict[str, str]:
    """Split a concrete key into its parts: {"site", "domain", "sensor", "stream"} (missing parts empty).

    >>> parse("freecap/default/camera/phone-1/keypoints")["sensor"]
    'phone-1'
    """
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != PREFIX:
        raise ValueError(f"not a FreeCap key: {key!r}")
    out = {"site": parts[1], "domain": parts[2], "sensor": "", "stream": ""}
    if parts[2] in ("lidar", "camera") and len(parts) >= 5:
        out["sensor"], out["stream"] = parts[3], parts[4]
    elif len(parts) >= 4:
        out["stream"] = "/".join(parts[3:])
    return out
