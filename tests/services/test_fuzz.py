"""Fuzz every subscribed key over a real Zenoh session against the real service processes.

The matcher, fuser, solver (the real freecap_core stages) and the gateway run as processes; an
in-process publisher sends hypothesis-generated payloads on each key they subscribe: random bytes,
random msgpack, valid frames with one field broken (wrong dtype, shape, NaN/inf, absurd sizes,
unknown schema or major version, missing fields, wrong types) and valid frames of unknown sensors.
Afterwards every process must still be alive, have counted the bad frames per source, and a valid
LiDAR frame must still come out of the pipeline at the gateway with its person ids.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).resolve().parent))
import livekit as lk  # noqa: E402

from freecap_core.frames import (  # noqa: E402
    CameraEstimate,
    CameraKeypoints,
    FusedPersons,
    LidarPersons,
    PersonResult,
    PoseResults,
)
from services.bus import keys, schema  # noqa: E402
from services.bus.session import free_port  # noqa: E402

K = np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]])


def _valid(kind: str, rng, sensor: str):
    j = rng.normal([8.0, 0, 0], 0.5, size=(2, 24, 3))
    if kind == "lidar":
        return LidarPersons(sensor, 1.0, 1, np.array([1, 2]), j, np.ones((2, 24)), j.mean(1))
    if kind == "camera":
        return CameraKeypoints(sensor, 1.0, 1, (1280, 720), rng.uniform(0, 700, (2, 17, 2)), np.full((2, 17), 0.9), K)
    if kind == "estimate":
        return CameraEstimate(sensor, 1.0, 1.0, 1, np.array([[1, 0]]), np.array([0.9]), np.array([0]), np.eye(3),
                              np.zeros(3), K, (1280, 720))
    if kind == "fused":
        return FusedPersons(1.0, 1, np.array([1, 2]), j, np.ones((2, 24)), np.full((2, 23), 0.3))
    return PoseResults(1.0, 1, (PersonResult(1, j[0], np.zeros((24, 3)), j[0, 0], 1.7, np.ones(23)),))


KINDS = {  # kind -> (key of sensor, subscribers)
    "lidar": lambda sen: keys.lidar_persons("default", sen),
    "camera": lambda sen: keys.camera_keypoints("default", sen),
    "estimate": lambda sen: keys.camera_estimate("default", sen),
    "fused": lambda sen: keys.fused_joints("default"),
    "results": lambda sen: keys.smpl_results("default"),
}

_bad_arrays = st.sampled_from([
    {"nd": "<c16", "shape": [2], "data": b"\0" * 32},  # dtype not allowed
    {"nd": "|O", "shape": [1], "data": b"\0" * 8},
    {"nd": "<f4", "shape": [1 << 30, 1 << 30], "data": b""},  # absurd size
    {"nd": "<f4", "shape": [3, 5], "data": b"\0" * 60},  # wrong shape
    {"nd": "<f4", "shape": [2, 24, 3], "data": np.full((2, 24, 3), np.nan, "<f4").tobytes()},
    {"nd": "<f8", "shape": [2, 24, 3], "data": np.full((2, 24, 3), np.inf, "<f8").tobytes()},
    {"nd": "<f4", "shape": [2, 24, 3], "data": b"\0" * 5},  # bytes do not match
    [1, 2, 3], "not an array", None, 7,
])
#: msgpack encodes integers in [-2**63, 2**64 - 1]; a sender cannot put anything else on the wire
_wire_ints = st.integers(-(2**63), 2**64 - 1)
_bad_values = st.one_of(_bad_arrays, _wire_ints, st.floats(allow_nan=True), st.text(max_size=20),
                        st.binary(max_size=64), st.lists(_wire_ints, max_size=5))


@st.composite
def payloads(draw, kind):
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    choice = draw(st.integers(0, 5))
    sensor = "fz0"
    if choice == 0:
        return sensor, draw(st.binary(max_size=2048))
    if choice == 1:
        obj = draw(st.recursive(st.none() | _wire_ints | st.floats() | st.text(max_size=8) | st.binary(max_size=32),
                                lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c, max_size=4),
                                max_leaves=12))
        return sensor, msgpack.packb(obj)
    d = schema.frame_to_dict(_valid(kind, rng, sensor))
    if choice == 2:  # break one field
        field = draw(st.sampled_from(sorted(d)))
        d[field] = draw(_bad_values)
    elif choice == 3:  # drop one field
        d.pop(draw(st.sampled_from(sorted(d))))
    elif choice == 4:  # schema name or version
        d.update(draw(st.sampled_from([{"v": [2, 0]}, {"v": [0, 9]}, {"schema": "freecap.nope"}, {"v": "1.0"},
                                       {"schema": "freecap.pose_results"}, {"seq": "one"}, {"t": float("nan")}])))
    else:  # a valid frame of a sensor nobody announced
        sensor = draw(st.sampled_from(["ghost", "cam-unknown", "x.y_z"]))
        d = schema.frame_to_dict(_valid(kind, rng, sensor))
    return sensor, msgpack.packb(d, use_bin_type=True)


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    hub = lk.hub_endpoint()
    port = free_port()
    s = lk.open_hub_session(hub)
    b = ["--hub", hub]
    procs = {n: lk.Proc([n, *b], name=n, logdir=d) for n in ("matcher", "fuser", "solver")}
    procs["gateway"] = lk.Proc(["gateway", *b, "--port", str(port)], name="gateway", logdir=d)
    try:
        lk.wait_services(s, "default", ["matcher", "fuser", "solver", "gateway"], timeout=60)
        yield {"s": s, "procs": procs, "url": f"http://127.0.0.1:{port}", "sent": {}}
    finally:
        for p in procs.values():
            p.stop()
        s.close()


@pytest.mark.parametrize("kind", list(KINDS))
def test_fuzzed_frames_are_dropped_and_counted(system, kind):
    s = system["s"]
    sent = system["sent"].setdefault(kind, [0])

    @settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
    @given(payloads(kind))
    def fuzz(pair):
        sensor, payload = pair
        s.put(KINDS[kind](sensor), payload)
        sent[0] += 1
        time.sleep(0.002)

    fuzz()
    # malformed status maps never disturb the gateway either
    s.put(keys.status("default", "matcher", "1-fuzz"), b"\xc1\xc1")
    time.sleep(0.5)
    for name, p in system["procs"].items():
        assert p.alive(), f"{name} died on fuzzed {kind} frames:\n{p.output()[-3000:]}"


def test_pipeline_still_works_and_bad_frames_are_counted_per_source(system):
    s, url = system["s"], system["url"]
    if not system["sent"]:
        pytest.skip("fuzz tests did not run")
    time.sleep(1.5)  # let the 1-s status publications catch up
    st = httpx.get(url + "/status", timeout=10).json()
    bad = {sv["name"]: sv["counters"].get("bad", {}) for sv in st["services"] if sv["alive"]}
    assert bad["matcher"].get("lidar/fz0", 0) > 0 and bad["matcher"].get("camera/fz0", 0) > 0
    assert bad["fuser"].get("estimate", 0) + bad["fuser"].get("camera/fz0", 0) > 0
    assert bad["solver"].get("fused", 0) > 0
    assert st["gateway"]["counters"]["bad"].get("results", 0) > 0
    # a valid LiDAR frame still goes all the way through (LiDAR-only: no camera is alive)
    rng = np.random.default_rng(9)
    fr = _valid("lidar", rng, "lidar0")
    res = lk.Collector(s, keys.smpl_results("default"))
    for k in range(5):
        s.put(keys.lidar_persons("default", "lidar0"),
              schema.encode(LidarPersons("lidar0", 100.0 + 0.1 * k, 1000 + k, fr.track_ids, fr.joints, fr.confidence,
                                         fr.centroids)))
        time.sleep(0.1)
    lk.wait_for(lambda: any(f.t >= 100.0 for f in res.frames()), 20, what="a result after the fuzzing")
    lk.wait_for(lambda: (httpx.get(url + "/poses/latest", timeout=5).json()["t"] or 0) >= 100.0, 10,
                what="the gateway to serve it")
    latest = httpx.get(url + "/poses/latest", timeout=5).json()
    assert sorted(p["id"] for p in latest["persons"]) == [1, 2]
    for name, p in system["procs"].items():
        assert p.alive(), name
