"""`freecap bench matching --seeds`: the full method over several seeds, per-seed overall and the mean."""

import argparse
import json

import numpy as np

from services.bench import matching


def _args(**kw):
    ns = dict(quick=True, json=True, methods="", scenes="people5", stride=0, seed=0, no_timing=True,
              refit_budget_ms=0.0, seeds="0,1")
    ns.update(kw)
    return argparse.Namespace(**ns)


def test_seeds_rows_sum_per_seed_and_average_over_seeds(capsys):
    # quick people5 (5 people, 2 cameras, 5 s) under seeds 0 and 1: the full method matches >= 97 % of the
    # detections on each (measured 99.4-99.8 %); each seed's "all" row is the sum over its scenes and the
    # last row the mean of the seeds' overall figures
    assert matching.run(_args()) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    overall = [r for r in rows if r["scene"] == "all"]
    assert [r["seed"] for r in overall] == [0, 1]
    for o in overall:
        scene_rows = [r for r in rows if r["seed"] == o["seed"] and r["scene"] not in ("all", "mean over seeds")]
        assert [r["scene"] for r in scene_rows] == ["people5"]
        assert o["correct"] == sum(r["correct"] for r in scene_rows) and o["truth"] == sum(r["truth"] for r in scene_rows)
        assert o["accuracy"] >= 97.0 and o["false_matches"] <= 1.0
    mean = rows[-1]
    assert mean["scene"] == "mean over seeds"
    assert np.isclose(mean["accuracy"], np.mean([o["accuracy"] for o in overall]), atol=0.006)


def test_seeds_must_be_integers(capsys):
    assert matching.run(_args(seeds="0,x")) == 2
    assert "--seeds" in capsys.readouterr().err
