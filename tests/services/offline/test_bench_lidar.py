"""`freecap bench lidar`: the stage's throughput per part, in people per CPU-second."""

import argparse
import json

import numpy as np
import pytest

from services.offline.bench import lidar


def test_throughput_per_stage_part_adds_up_to_the_stage(capsys):
    # a short mixed5 scene at 16 beams (5 people, 3 s: 2 s of background learning then 1 s tracked);
    # two timing rounds: each part's fastest round, so the identity below holds for the kept parts
    args = argparse.Namespace(scenes="mixed5", beams="16", seconds=3.0, seed=0, model=None, split="presets",
                              pattern="spinning", json=True, timing_rounds=2)
    assert lidar.run(args) == 0
    out = capsys.readouterr()
    (row,) = json.loads(out.out)["rows"]
    assert row["timing_rounds"] == 2
    parts = [row[k] for k in ("seg_persons_per_s", "persons_per_s", "facing_persons_per_s")]
    assert all(p > 0 for p in parts)
    # the stage's CPU time is the sum of its parts' (segmentation + tracking, model, facing)
    assert np.isclose(1.0 / row["stage_persons_per_s"], sum(1.0 / p for p in parts), rtol=1e-6)
    assert row["stage_persons_per_s"] < min(parts)
    assert "people per CPU-second: segmentation+tracking" in out.err
    # facing_wrong splits into the decided estimates' and the others' (a part with none counts 0)
    d = row["facing_decided"]
    assert 0.5 < d <= 1.0  # after 2 s of background learning the tracks have had time to decide
    parts = d * (row["facing_wrong_decided"] or 0.0) + (1.0 - d) * (row["facing_wrong_undecided"] or 0.0)
    assert np.isclose(row["facing_wrong"], parts)


def test_the_cameras_facing_test_gives_its_own_columns(capsys):
    # the same short scene with --cameras truth: mixed5's two cameras decide most people; the LiDAR
    # stage's own columns do not change (the test runs on its output)
    base = dict(scenes="mixed5", beams="16", seconds=3.0, seed=0, model=None, split="presets", pattern="spinning",
                json=True)
    rows = {}
    for cameras in ("none", "truth"):
        assert lidar.run(argparse.Namespace(**base, cameras=cameras)) == 0
        (rows[cameras],) = json.loads(capsys.readouterr().out)["rows"]
    assert rows["none"]["facing_wrong_cameras"] is None and rows["none"]["camera_facing"] is None
    with_cams = rows["truth"]
    assert with_cams["camera_facing"]["decided"] > with_cams["camera_facing"]["undecided"]
    assert 0.0 <= with_cams["facing_wrong_cameras"] <= with_cams["facing_wrong"]
    for key in ("mpjpe_mm", "facing_wrong", "id_switches", "det_recall"):
        assert rows["none"][key] == with_cams[key]


def test_the_bench_hands_the_cameras_test_the_stages_evidence_as_the_live_fuser_gets_it(monkeypatch):
    # the bench runs the cameras' test on the stage's output frame, facing_llr included; the live fuser gets the
    # same frame from the bus (services/bus/schema.py: float32 joints and evidence): the same verdicts
    from freecap_core import camera_facing
    from freecap_core.camera_facing import decide_facing
    from services.bus import schema

    seen = []
    real = camera_facing.CameraFacing.process

    def recording(self, lidar_persons, views=()):
        seen.append((lidar_persons, views))
        return real(self, lidar_persons, views)

    monkeypatch.setattr(camera_facing.CameraFacing, "process", recording)
    row = lidar.evaluate("mixed5", 16, seconds=3.0, seed=0, estimator=None, cameras="truth")
    assert seen and row["camera_facing"]["lidar_prior"] == sum(int(np.isfinite(p.facing_llr).sum()) for p, _ in seen)
    assert row["camera_facing"]["lidar_prior"] >= 0.9 * sum(p.num_persons for p, _ in seen)
    for persons, views in seen:
        wire = schema.decode(schema.encode(persons))
        np.testing.assert_allclose(wire.facing_llr, persons.facing_llr, rtol=1e-6)
        here, there = decide_facing(persons, views), decide_facing(wire, views)
        assert [d.verdict for d in here] == [d.verdict for d in there]
        np.testing.assert_allclose([d.prior_llr for d in there], [d.prior_llr for d in here], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose([d.llr for d in there], [d.llr for d in here], rtol=1e-3, atol=1e-3)


def test_timing_rounds_below_one_are_refused():
    with pytest.raises(ValueError, match="timing_rounds"):
        lidar.evaluate("mixed5", 16, seconds=3.0, seed=0, estimator=None, timing_rounds=0)
