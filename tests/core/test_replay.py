"""Replay order independent of the cameras' unknown clock offsets (freecap_core.replay)."""

import heapq

import numpy as np
import pytest

from freecap_core.errors import FrameError
from freecap_core.frames import CameraKeypoints, LidarPersons
from freecap_core.matching import MatchingConfig
from freecap_core.pipeline import PipelineConfig, run_offline
from freecap_core.replay import delivery_time, lookahead_order
from freecap_core.synthetic import build_scene


def _streams(scene):
    frames = list(scene.iter_frames())
    out = {"lidar": [f for f in frames if isinstance(f, LidarPersons)]}
    for cid in scene.camera_tracks:
        out[cid] = [f for f in frames if isinstance(f, CameraKeypoints) and f.camera_id == cid]
    return out


def _match_accuracy(gt, estimates):
    ok = tot = 0
    for est in estimates:
        persons = gt.cameras[est.camera_id].detection_persons(est.seq)
        tot += int(np.sum(persons >= 0))
        ok += sum(1 for tid, det in est.matches if persons[det] == tid)
    return ok / tot


def test_every_camera_frame_comes_after_the_lidar_frames_it_belongs_with():
    scene = build_scene("ten_people_4cams", seed=0, seconds=2.0)
    streams = _streams(scene)
    order = list(lookahead_order(streams, 0.3))
    assert sorted(id(f) for _, f in order) == sorted(id(f) for s in streams.values() for f in s)
    seen_t = -np.inf
    for _, fr in order:
        if isinstance(fr, LidarPersons):
            seen_t = fr.t
        else:  # the frame's true LiDAR time (|offset| <= 0.3 s) is never ahead of the LiDAR delivered
            cam = scene.ground_truth.cameras[fr.camera_id]
            assert cam.t_lidar[fr.seq] <= seen_t + 0.1 + 1e-9
            assert delivery_time(fr, 0.3) - cam.t_lidar[fr.seq] <= 0.6 + 1e-9
    with pytest.raises(FrameError):
        next(lookahead_order(streams, -1.0))


def test_lookahead_replay_matches_like_capture_order_where_own_clock_order_does_not():
    """cam3 of ten_people_4cams runs 0.18 s ahead of the LiDAR clock. Merged by its own clock, its
    frames reach the matcher before the LiDAR frames they belong with (4 s, seed 0, cam3 alone: 81 %
    of its true pairs matched); the 0.3 s lookahead order gives 94 % (6 s, all four cameras: 85.1 ->
    95.9 %, as in capture order)."""
    scene = build_scene("ten_people_4cams", seed=0, seconds=4.0)
    streams = _streams(scene)
    streams = {"lidar": streams["lidar"], "cam3": streams["cam3"]}
    own = [f for _, _, f in heapq.merge(*[[(f.t, i, f) for f in v] for i, v in enumerate(streams.values())],
                                        key=lambda x: (x[0], x[1]))]
    look = [f for _, f in lookahead_order(streams, 0.3)]
    m = MatchingConfig(refit_steps_per_frame=0)
    # the forward matcher alone (two-way matching's backward pass sees the own-clock order reversed, a camera
    # frame after its LiDAR frames, and would hide what the order does to the live matcher)
    acc_own = _match_accuracy(scene.ground_truth, run_offline(own, config=PipelineConfig(
        matching=m, two_way_matching=False)).estimates["cam3"])
    out = run_offline(look, config=PipelineConfig(matching=m, camera_delay_s=0.6, two_way_matching=False))
    acc_look = _match_accuracy(scene.ground_truth, out.estimates["cam3"])
    print(f"own clock {acc_own:.3f}, lookahead {acc_look:.3f}")
    assert acc_look > acc_own + 0.05 and acc_look > 0.9
    # the fused frames still use the views: every LiDAR frame, and cam3 contributes to most people
    assert len(out.fused) == len(streams["lidar"])
    assert np.mean([("cam3" in s) for fr in out.fused[10:] for s in fr.sensors]) > 0.5
