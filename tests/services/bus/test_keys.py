"""Bus keys (services/keys.py): layout, wildcards, id checks, parsing."""

from __future__ import annotations

import pytest

from services.bus import keys


def test_layout():
    assert keys.lidar_points("default", "os1") == "freecap/default/lidar/os1/points"
    assert keys.lidar_persons("default", "os1") == "freecap/default/lidar/os1/persons"
    assert keys.camera_keypoints("lab", "phone-1") == "freecap/lab/camera/phone-1/keypoints"
    assert keys.camera_estimate("lab", "phone-1") == "freecap/lab/camera/phone-1/estimate"
    assert keys.fused_joints("lab") == "freecap/lab/fused/joints"
    assert keys.smpl_results("lab") == "freecap/lab/results/smpl"
    assert keys.alive("lab", "camera", "cam0", "abc") == "freecap/lab/alive/camera/cam0/abc"
    assert keys.status("lab", "matcher", "i1") == "freecap/lab/status/matcher/i1"
    assert keys.all_site("lab") == "freecap/lab/**"


def test_wildcards():
    assert keys.camera_keypoints("default") == "freecap/default/camera/*/keypoints"
    assert keys.lidar_persons("default") == "freecap/default/lidar/*/persons"
    assert keys.alive("default") == "freecap/default/alive/*/*/*"
    assert keys.alive("default", "**", "*", "*") == "freecap/default/alive/**/*/*"
    assert keys.status("default") == "freecap/default/status/*/*"


@pytest.mark.parametrize("bad", ["", "a/b", "a b", "x" * 65, "*x", "é", None])
def test_ids_are_checked(bad):
    with pytest.raises(ValueError, match="1-64 characters"):
        keys.camera_keypoints("default", bad)
    with pytest.raises(ValueError, match="1-64 characters"):
        keys.fused_joints(bad)
    with pytest.raises(ValueError):
        keys.alive("default", "camera", bad if bad not in ("*",) else "a b")


def test_parse_round_trip():
    for key, want in [
        (keys.camera_keypoints("s1", "cam.0"), {"site": "s1", "domain": "camera", "sensor": "cam.0", "stream": "keypoints"}),
        (keys.lidar_points("s1", "os1"), {"site": "s1", "domain": "lidar", "sensor": "os1", "stream": "points"}),
        (keys.smpl_results("s1"), {"site": "s1", "domain": "results", "sensor": "", "stream": "smpl"}),
        (keys.status("s1", "fuser", "a"), {"site": "s1", "domain": "status", "sensor": "", "stream": "fuser/a"}),
    ]:
        assert keys.parse(key) == want
    for bad in ("zenoh/x/y", "freecap/x", ""):
        with pytest.raises(ValueError, match="not a FreeCap key"):
            keys.parse(bad)
