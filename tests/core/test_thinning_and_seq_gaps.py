"""LiDAR frame thinning and seq gaps (``freecap_core.shedding``): decisions from the seq and counted backlog only."""

from __future__ import annotations

import numpy as np
import pytest

from freecap_core.shedding import THIN_MAX_LEVEL, FrameThinner, SeqGaps, keeps_seq


def test_two_thinners_fed_the_same_backlog_shed_the_same_seqs():
    rng = np.random.default_rng(0)
    backlog = rng.integers(0, 16, size=300)
    a, b = FrameThinner(recover_frames=5), FrameThinner(recover_frames=5)
    kept_a = [s for s, q in enumerate(backlog) if a.observe(s, int(q))]
    kept_b = [s for s, q in enumerate(backlog) if b.observe(s, int(q))]
    assert kept_a == kept_b and a.shed > 0 and a.kept + a.shed == 300


def test_the_most_thinned_shards_frames_are_kept_by_every_shard():
    """Shards at different levels (different backlogs): what the most thinned keeps, all keep."""
    for level in range(THIN_MAX_LEVEL + 1):
        kept = {s for s in range(64) if keeps_seq(s, level)}
        assert len(kept) == 64 >> level
        assert all(keeps_seq(s, lower) for s in kept for lower in range(level))


def test_levels_step_up_under_backlog_and_recover_after_calm_frames():
    t = FrameThinner(high=8, step_frames=2, recover_frames=3)
    assert [t.observe(s, 0) for s in range(4)] == [True] * 4 and t.describe() == []
    for s in range(4, 20):
        t.observe(s, 10)
    assert t.level == THIN_MAX_LEVEL and t.describe() == [f"1 LiDAR frame in {1 << THIN_MAX_LEVEL} processed"]
    for s in range(20, 20 + 3 * THIN_MAX_LEVEL):
        t.observe(s, 0)
    assert t.level == 0 and t.status()["lidar_frames_shed"] == t.shed > 0
    for s in range(40, 60):
        t.observe(s, 10)
    t.stream_ended()  # no frame will step it down: the end of the LiDAR stream does
    assert t.level == 0 and t.describe() == [] and t.observe(60, 0)


def test_bad_thinner_settings_are_refused():
    with pytest.raises(ValueError, match="high"):
        FrameThinner(high=0)


def test_seq_gaps_count_missing_frames_per_source_and_survive_a_restart():
    g = SeqGaps()
    for s in (0, 1, 2, 6, 7):
        g.see("lidar0", s)
    for s in (10, 11, 13):
        g.see("lidar1", s)
    assert g.missing == {"lidar0": 3, "lidar1": 1}
    assert g.see("lidar0", 0) == 0 and g.see("lidar0", 2) == 1  # a replay started over: counted from its start
    g.forget("lidar1")
    assert g.missing == {"lidar0": 4}
