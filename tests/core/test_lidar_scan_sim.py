"""The training scan simulator's solid-state rosette option (freecap_core.lidar_scan_sim.RosetteScanConfig)."""

from __future__ import annotations

import numpy as np

from freecap_core.lidar_scan_sim import (
    RosetteScanConfig,
    body_spheres,
    person_points,
    posed_people,
    random_rosette_config,
    scan_spheres,
)
from freecap_core.synthetic import SceneConfig
from freecap_core.synthetic.solid_state import RosetteLidar


def test_the_rosette_config_fires_the_benchmark_scanners_rays():
    # the Mid-70-like scanner of the benchmark, one 0.1 s frame at t = 0.7 s: the same rays to the bit
    lidar = RosetteLidar(SceneConfig(num_people=1))
    lidar._set_frame(0.7)
    az, el = RosetteScanConfig(points_per_s=100_000, integration_s=0.1, t0_s=0.7).rays_az_el_rad
    assert np.array_equal(az, lidar.ray_az) and np.array_equal(el, lidar.ray_el)


def test_a_rosette_scan_lies_on_the_sphere_inside_the_field_of_view():
    rng = np.random.default_rng(3)
    cfg = RosetteScanConfig(fov_deg=60.0, range_noise_m=0.0, dropout=0.0)
    centre = np.array([[[6.0, 1.0, -0.3]]])
    pts, lab = scan_spheres(centre, np.array([[0.4]]), ground_z_m=-1.5, config=cfg, rng=rng)
    body = pts[lab == 0, :3]
    assert len(body) > 50
    np.testing.assert_allclose(np.linalg.norm(body - centre[0, 0], axis=1), 0.4, atol=1e-4)
    # only the near side is seen (nearest hit wins), and every return is inside the 30 deg half-angle cone
    assert np.all(np.linalg.norm(body[:, :2], axis=1) < np.linalg.norm(centre[0, 0, :2]))
    ang = np.degrees(np.arccos(body[:, 0] / np.linalg.norm(body, axis=1)))
    assert ang.max() <= 30.0 + 1e-6
    ground = pts[lab == -1]
    assert len(ground) > 0 and np.allclose(ground[:, 2], -1.5, atol=1e-4)


def test_a_rosette_sees_nobody_behind_it_and_the_spinning_config_is_not_needed():
    rng = np.random.default_rng(4)
    joints, _, heights = posed_people(rng, 2, ground_z_m=-1.2, positions_xy=np.array([[-5.0, 0.0], [5.0, 0.0]]))
    c, r = body_spheres(joints, heights)
    pts, lab = scan_spheres(c, r, ground_z_m=-1.2, config=RosetteScanConfig(), rng=rng)
    assert len(person_points(pts, lab, 0, -1.2)) == 0  # behind the sensor (-x): outside a non-spinning view
    front = person_points(pts, lab, 1, -1.2)
    assert len(front) > 30 and np.all(front[:, 0] > 0)


def test_random_rosette_configs_are_drawn_in_their_ranges_and_differ():
    rng = np.random.default_rng(5)
    cfgs = [random_rosette_config(rng) for _ in range(50)]
    fov = np.array([c.fov_deg for c in cfgs])
    ratio = np.array([c.w2_hz / c.w1_hz for c in cfgs])
    rate = np.array([c.points_per_s for c in cfgs])
    integ = np.array([c.integration_s for c in cfgs])
    assert fov.min() >= 38.0 and fov.max() <= 85.0 and np.ptp(fov) > 20.0
    assert ratio.min() >= 0.45 and ratio.max() <= 0.9
    assert rate.min() >= 40_000 and rate.max() <= 240_000
    assert integ.min() >= 0.05 and integ.max() <= 0.3
    # a scene of people in an empty view gives an empty scan, not an error
    empty = scan_spheres(np.array([[[-6.0, 0.0, 0.0]]]), np.array([[0.3]]), ground_z_m=None, config=cfgs[0], rng=rng)
    assert empty[0].shape == (0, 4) and empty[1].shape == (0,)
