"""`freecap bench lidar`: the stage's throughput per part, in people per CPU-second."""

import argparse
import json

import numpy as np

from services.offline.bench import lidar


def test_throughput_per_stage_part_adds_up_to_the_stage(capsys):
    # a short mixed5 scene at 16 beams (5 people, 3 s: 2 s of background learning then 1 s tracked)
    args = argparse.Namespace(scenes="mixed5", beams="16", seconds=3.0, seed=0, model=None, split="presets",
                              pattern="spinning", json=True)
    assert lidar.run(args) == 0
    out = capsys.readouterr()
    (row,) = json.loads(out.out)["rows"]
    parts = [row[k] for k in ("seg_persons_per_s", "persons_per_s", "facing_persons_per_s")]
    assert all(p > 0 for p in parts)
    # the stage's CPU time is the sum of its parts' (segmentation + tracking, model, facing)
    assert np.isclose(1.0 / row["stage_persons_per_s"], sum(1.0 / p for p in parts), rtol=1e-6)
    assert row["stage_persons_per_s"] < min(parts)
    assert "people per CPU-second: segmentation+tracking" in out.err
