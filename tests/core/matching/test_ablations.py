"""The paper's ablations (P, P&T, KP, KPs, P&K) run and match on an easy scene."""

from __future__ import annotations

import pytest
from fixtures.matching_scenes import make_scene, run, score

from freecap_core.matching import CameraMatcher, MatchingConfig


@pytest.mark.parametrize("method", ["P", "P&T", "KP", "KPs", "P&K"])
def test_ablation_methods_run_and_match(method):
    # the paper's ablations on an easy 3-person static scene; they are per-frame methods without
    # clock or focal estimation. P and P&T use body pose only; KP one LiDAR person's proposals.
    sc = make_scene(7, P=3, seconds=1.5)
    ests = run(CameraMatcher("cam0", MatchingConfig(method=method)), sc)
    s = score(sc, ests, skip_s=0.5)
    floor = {"P": 0.6, "P&T": 0.7, "KP": 0.6, "KPs": 0.95, "P&K": 0.95}[method]
    assert s["acc"] >= floor, s
    assert s["false"] <= {"P": 0.4, "P&T": 0.3, "KP": 0.4, "KPs": 0.03, "P&K": 0.03}[method], s
