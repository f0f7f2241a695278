"""The spinning LiDAR model: geometry of the returns, point counts vs range and beams, labels."""

from __future__ import annotations

import numpy as np

from freecap_core.synthetic import PersonSpec, SceneConfig, build_scene
from freecap_core.synthetic.calibration import points_vs_range
from freecap_core.synthetic.lidar import SpinningLidar


def test_points_per_person_fall_with_range_and_grow_with_beams():
    ranges = (4.0, 8.0, 16.0)
    p32 = points_vs_range(32, ranges, n_yaw=2)
    p128 = points_vs_range(128, ranges, n_yaw=2)
    # returns on a body fall roughly as 1/r^2 (angular area): strictly decreasing, and at least
    # 2x fewer for each doubling of range
    assert np.all(np.diff(p32) < 0) and np.all(np.diff(p128) < 0)
    assert np.all(p32[1:] < 0.5 * p32[:-1]) and np.all(p128[1:] < 0.5 * p128[:-1])
    # 4x the beams over a similar field of view: 2.5-5x the points
    assert np.all((p128 > 2.5 * p32) & (p128 < 5 * p32))
    # a person at 8 m with 32 beams still gets tens of points (measured ~95, docs/synthetic.md)
    assert 40 < p32[1] < 250


def test_sweep_geometry_ground_and_labels():
    cfg = SceneConfig(people=[PersonSpec("idle", 1.75, (6.0, 0.0))], lidar_beams=32, lidar_dropout=0.0)
    sc = build_scene(cfg, seed=0, seconds=0.3)
    sweep, lab = sc.lidar_sweep(0)
    pts = sweep.points
    assert pts.dtype == np.float32 and len(pts) == len(lab)
    ground = pts[lab < 0]
    # ground returns lie on z = -1.8 m within the range noise (2 cm sigma, times |sin(elevation)| <= 1)
    assert np.abs(ground[:, 2] + 1.8).max() < 0.12 and np.abs(ground[:, 2] + 1.8).mean() < 0.02
    person = pts[lab == 1]
    j = sc.ground_truth.joints[0, 0]
    # the person's returns lie on the body: within 25 cm of the pelvis axis in xy, between feet and head
    d_xy = np.linalg.norm(person[:, :2] - j[0, :2], axis=1)
    assert len(person) > 100 and d_xy.max() < 0.45
    assert person[:, 2].min() > -1.85 and person[:, 2].max() < j[15, 2] + 0.2
    # the near side is hit: returns are nearer to the LiDAR than the skeleton (body surface)
    assert np.median(np.linalg.norm(person[:, :2], axis=1)) < np.linalg.norm(j[0, :2])
    # the torso casts a shadow on the ground behind: rays that pass 0.9-1.4 m above the ground at
    # 6 m (where the torso is) would land at 12-27 m; none does right behind the person
    az = np.arctan2(ground[:, 1], ground[:, 0])
    r = np.linalg.norm(ground[:, :2], axis=1)
    assert not np.any((np.abs(az) < 0.01) & (r > 12.0) & (r < 27.0))
    assert np.any((np.abs(az) > 0.2) & (r > 12.0) & (r < 27.0))  # but there is ground elsewhere
    # intensities in [0, 1], people brighter than the ground
    assert 0 <= pts[:, 3].min() and pts[:, 3].max() <= 1 and person[:, 3].mean() > ground[:, 3].mean()


def test_ray_count_and_azimuth_resolution():
    cfg = SceneConfig(people=[PersonSpec("idle")], lidar_beams=64, lidar_azimuth_res_deg=0.4)
    lid = SpinningLidar(cfg)
    assert lid.num_rays == 64 * 900
    el = np.rad2deg(lid.elevations)
    assert np.isclose(el.min(), -24.9) and np.isclose(el.max(), 2.0)


def test_vlp32c_layout_is_denser_near_the_horizon():
    cfg = SceneConfig(people=[PersonSpec("idle")], lidar_beam_layout="vlp32c")
    el = np.rad2deg(SpinningLidar(cfg).elevations)
    assert len(el) == 32 and np.isclose(el.min(), -25.0) and np.isclose(el.max(), 15.0)  # deg<->rad round-off
    assert np.min(np.diff(el)) < 0.34 and np.max(np.diff(el)) > 4.0  # 0.33 deg at the horizon, sparse edges
    # a person at 10 m spans -10..0 deg elevation, where the VLP-32C has ~19 beams against ~8 evenly
    # spaced ones: ~2.4x the points (measured 154 vs 64, docs/synthetic.md); 1.8x leaves headroom
    p_vlp = points_vs_range(32, (10.0,), n_yaw=2, lidar_beam_layout="vlp32c")
    p_uni = points_vs_range(32, (10.0,), n_yaw=2)
    assert p_vlp[0] > 1.8 * p_uni[0]
