"""``freecap bench matcher-cost``: every camera frame matched once, the output digest repeatable, the parts timed."""

from __future__ import annotations

from freecap_core.frames import CameraKeypoints
from services.offline.bench.matchercost import measure, scene_frames


def test_every_camera_frame_is_matched_and_the_digest_repeats():
    frames = scene_frames("mixed5", 1.5, 0)
    n_cam = sum(isinstance(f, CameraKeypoints) for f in frames)
    row = measure(frames)
    assert row["frames"] == n_cam > 0
    assert row["ms_per_frame"] > 0
    # fresh matchers on the same frames give the same estimates (the digest of their non-timing fields): the check
    # two builds' runs are compared by; the section timers wrap the calls without changing what they return
    timed = measure(frames, sections=True)
    assert timed["digest"] == row["digest"]
    assert "CameraMatcher.estimate" in timed["sections"]
    assert timed["sections"]["CameraMatcher.estimate"]["calls_per_frame"] == 1.0
    # and the wrappers are gone after the run
    import freecap_core.matching.matcher as matcher

    assert matcher.CameraMatcher.estimate.__qualname__ == "CameraMatcher.estimate"


def test_a_different_stream_gives_a_different_digest():
    a = measure(scene_frames("mixed5", 1.5, 0))
    b = measure(scene_frames("mixed5", 1.5, 1))
    assert a["digest"] != b["digest"]
