"""services.bus.hoptrace: per-hop marks are off by default, bounded, and round-trip through their files."""

from __future__ import annotations

from services.bus.hoptrace import HOP_TRACE_ENV, HopTrace, hop_trace_from_env, load_marks


def test_marks_are_off_unless_the_environment_names_a_directory(monkeypatch, tmp_path):
    monkeypatch.delenv(HOP_TRACE_ENV, raising=False)
    assert hop_trace_from_env("fuser", "1-a") is None
    monkeypatch.setenv(HOP_TRACE_ENV, "")
    assert hop_trace_from_env("fuser", "1-a") is None
    monkeypatch.setenv(HOP_TRACE_ENV, str(tmp_path))
    tr = hop_trace_from_env("fuser", "1-a")
    assert tr is not None and tr.path == tmp_path / "fuser-1-a.json"


def test_marks_round_trip_by_service_and_overflow_is_counted(tmp_path):
    a = HopTrace(tmp_path / "hops", "fuser", "1-a", max_marks=2)
    a.mark("recv", "lidar0", 3, 0.3, 100.0)
    a.mark("start", "lidar0", 3, 0.3, 100.5)
    a.mark("publish", "lidar0", 3, 0.3, 101.0)  # beyond max_marks: counted, not kept
    assert a.overflow == 1
    a.dump()
    b = HopTrace(tmp_path / "hops", "fuser", "2-b")  # a second shard of the same stage
    b.mark("recv", "lidar0", 4, 0.4)
    b.dump()
    c = HopTrace(tmp_path / "hops", "solver", "3-c")
    c.dump()
    marks = load_marks(tmp_path / "hops")
    assert sorted(marks) == ["fuser", "solver"] and marks["solver"] == []
    assert marks["fuser"][:2] == [("recv", "lidar0", 3, 0.3, 100.0), ("start", "lidar0", 3, 0.3, 100.5)]
    assert len(marks["fuser"]) == 3 and marks["fuser"][2][:4] == ("recv", "lidar0", 4, 0.4)
