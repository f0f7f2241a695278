"""``freecap bench scale`` smoke test: its scenes and its growth fit (the live runs are the benchmark's)."""

from __future__ import annotations

import pytest

from services.offline.bench.scale import capacity, fit_growth, scale_scene, stage_of


def test_scale_scene_has_the_people_and_distinct_cameras_at_30_fps():
    cfg = scale_scene(12, 6, 2.0)
    ids = [c.camera_id for c in cfg.cameras]
    assert len(ids) == 6 and len(set(ids)) == 6
    assert all(c.fps == 30.0 for c in cfg.cameras) and cfg.lidar_hz == 10.0
    assert len(cfg.people) + cfg.num_people == 12


def test_growth_fit_recovers_the_exponents_and_the_capacity():
    rows = [{"persons": p, "cameras": c, "cpu_pct": {"fuser": 0.5 * p * c ** 0.5, "matcher-0": 1.0}}
            for p in (10, 20, 30) for c in (4, 8, 16)]
    for r in rows:
        r["cpu_pct"]["matcher"] = 0.2 * r["persons"] * r["cameras"]
    fit = fit_growth(rows)
    assert fit["fuser"]["a"] == pytest.approx(1.0) and fit["fuser"]["b"] == pytest.approx(0.5)
    assert fit["matcher"]["a"] == pytest.approx(1.0) and fit["matcher"]["b"] == pytest.approx(1.0)
    cap = capacity(fit)
    assert cap["cores_at_30p_16c"] == pytest.approx((0.5 * 30 * 4 + 0.2 * 30 * 16) / 100, rel=1e-2)
    assert 0 < cap["people_per_core_at_4c"] < 1000
    assert stage_of("fuser-1") == "fuser" and stage_of("lidar-ingest") == "lidar-ingest"


def test_hosts_needs_at_least_the_four_roles(capsys):
    from services.cli import main

    assert main(["bench", "scale", "--hosts", "2", "--persons", "10", "--cameras", "4"]) == 2
    assert "at least 4" in capsys.readouterr().err
