"""``freecap bench stage-cost``: its inputs are the live fuser's and its shards split every person once."""

from __future__ import annotations

import pytest

from freecap_core.frames import CameraKeypoints
from freecap_core.synthetic import build_scene
from services.offline.bench.scale import scale_scene
from services.offline.bench.stagecost import fit_growth, fusion_inputs, measure, shard_ratios


def test_every_lidar_frame_is_fused_with_views_and_the_shards_split_its_persons():
    cfg = scale_scene(4, 2, 1.0)
    scene = build_scene(cfg, seed=0, seconds=1.0)
    frames = list(fusion_inputs(scene))
    assert len(frames) == len(scene.ground_truth.lidar_t)  # every LiDAR frame, once
    assert all(lid.t == pytest.approx(t) for (lid, _, _), t in zip(frames, scene.ground_truth.lidar_t))
    assert sum(len(views) for _, views, _ in frames) > 0  # the oracle-matched cameras are fused
    # every camera frame and its estimate counted once, with the LiDAR frame released after it: all but those
    # after the last release (at most the last frame's wait, 0.12 s, and one period: 5 frames per camera)
    sent = 2 * sum(1 for fr in scene.iter_frames(points=False) if isinstance(fr, CameraKeypoints))
    assert sent - 2 * 2 * 5 <= sum(len(m) for _, _, m in frames) <= sent
    row = measure(frames, (2, 3))
    assert row["lidar_frames"] == len(frames) and row["observations_per_frame"] > 0
    for count in ("2", "3"):
        shards = row["shards"][count]["shard"]
        assert len(shards) == int(count)
        assert sum(s["persons_per_frame"] for s in shards) == pytest.approx(row["persons_per_frame"], abs=0.02)
    again = measure(frames[:4], (2,), repeat=2)  # each part run twice in turn: the same work, counted once
    assert again["repeat"] == 2 and again["lidar_frames"] == 4
    assert sum(s["persons_per_frame"] for s in again["shards"]["2"]["shard"]) == pytest.approx(
        again["persons_per_frame"], abs=0.02)
    ratios = shard_ratios([{"persons": 4, "cameras": 2, **row}])
    assert set(ratios) == {"2", "3"} and all(r["total"] > 0 and r["largest"] > 0 for r in ratios["2"])


def test_growth_fit_recovers_linear_costs():
    rows = [{"persons": p, "cameras": c, "fuser_ms": 0.3 * p * c ** 0.5, "solver_ms": 0.5 * p, "decode_ms": 0.1 * p * c}
            for p in (10, 20, 30) for c in (4, 8, 16)]
    fit = fit_growth(rows)
    assert fit["fuser_ms"]["a"] == pytest.approx(1.0) and fit["fuser_ms"]["b"] == pytest.approx(0.5)
    assert fit["solver_ms"]["b"] == pytest.approx(0.0, abs=1e-9)
    assert fit["decode_ms"]["k"] == pytest.approx(0.1, rel=1e-3)
