"""The offline pipeline on seeded synthetic scenes: LiDAR only, calibration-based (true poses), calibration-free."""

import numpy as np
import pytest

from freecap_core import metrics as M
from freecap_core.kinematics import forward_kinematics
from freecap_core.pipeline import PipelineConfig, oracle_factory, results_to_arrays, run_offline
from freecap_core.skeleton import template_offsets
from freecap_core.synthetic import build_scene


@pytest.fixture(scope="module")
def scene():
    sc = build_scene("mixed5", seed=1, seconds=3.0)
    return sc, list(sc.iter_frames())


@pytest.fixture(scope="module")
def lidar_only(scene):
    sc, frames = scene
    return run_offline(frames, config=PipelineConfig(cameras=()))


def _ps(res, gt):
    J, TH, _ = results_to_arrays(res.results, gt.lidar_t, gt.person_ids)
    return M.j_err_ps_mm(J, gt.joints), J, TH


def test_lidar_only_pipeline_recovers_joints_and_theta(scene, lidar_only):
    sc, frames = scene
    gt = sc.ground_truth
    res = lidar_only
    # one result per LiDAR frame, in time order, LiDAR as the only sensor
    assert len(res.results) == len(gt.lidar_t)
    assert np.all(np.diff([r.t for r in res.results]) > 0)
    assert all(p.sensors == ("lidar0",) for r in res.results for p in r.persons)
    assert all(r.shape_model == "template" for r in res.results)
    ps, J, TH = _ps(res, gt)
    raw = np.full(gt.joints.shape, np.nan)
    col = {int(p): k for k, p in enumerate(gt.person_ids)}
    for fr in frames:
        if type(fr).__name__ == "LidarPersons":
            for k, i in enumerate(fr.track_ids):
                raw[fr.seq, col[int(i)]] = fr.joints[k]
    # bones + temporal prior beat the raw LiDAR stand-in (3.6 cm/axis correlated noise) by > 15%
    assert ps < 0.85 * M.j_err_ps_mm(raw, gt.joints)
    # θ: global joint rotations within 18 deg mean with the LiDAR model's body pose as the IK
    # prior (measured 12.6 / 14.5 / 14.6 deg on seeds 1-3; 19.7-21.8 when the joints are fitted
    # at 1 cm, ref_ik_sigma_m=0.01; 28.8 without the prior: twists are unobservable from joints)
    assert M.ang_err_global_deg(TH, gt.theta) < 18.0
    # IK: FK(θ) stays within the joints' own error of the fused joints (late frames): with a body
    # pose the joints are weighed at their real error scale (4 cm), so the fit is 21.5-23.8 mm on
    # seeds 1-3 (6.5-7.1 mm at 1 cm) -- the skeleton no longer follows the joint noise
    late = res.results[len(res.results) // 2:]
    fit = [p.fit_err_m for r in late for p in r.persons]
    assert np.median(fit) < 0.032
    p = late[-1].persons[0]
    fk = forward_kinematics(np.array(p.theta), np.array(p.trans), template_offsets(p.height_m, np.array(p.bone_scale)))
    assert np.median(np.linalg.norm(fk - p.joints, axis=-1)) == pytest.approx(p.fit_err_m, abs=1e-9)


def test_calibration_based_cameras_improve_on_lidar_only(scene, lidar_only):
    sc, frames = scene
    gt = sc.ground_truth
    res = run_offline(frames, matcher_factory=oracle_factory(gt))
    ps, _, _ = _ps(res, gt)
    ps0, _, _ = _ps(lidar_only, gt)
    # two true-pose cameras on 5 people: measured -15 to -25% over seeds 0-2; require -8%
    assert ps < 0.92 * ps0
    assert any(len(p.sensors) > 1 for r in res.results for p in r.persons)
    assert res.person_frames > 0 and np.isfinite(res.person_frames_per_s)


def test_calibration_free_pipeline_is_never_worse_than_lidar_only(scene, lidar_only):
    sc, frames = scene
    gt = sc.ground_truth
    res = run_offline(frames)
    assert set(res.estimates) == set(gt.cameras)
    ps, _, _ = _ps(res, gt)
    ps0, _, _ = _ps(lidar_only, gt)
    # the matcher needs a few frames to acquire; after that its cameras only help (2% margin)
    assert ps <= 1.02 * ps0


def test_pipeline_skips_other_frames_and_handles_empty_input():
    res = run_offline([])
    assert res.results == () and res.person_frames == 0
    res = run_offline(["not a frame", 3])
    assert res.results == ()


def test_two_way_matching_fills_the_cameras_warm_up_with_true_geometry(scene):
    """Offline, a camera frame the forward matcher cannot make fusable (before its acquisition) takes the backward
    matcher's estimate: its clock (t_lidar, on the forward axis) and pose recover the truth."""
    from freecap_core.fusion import fusable
    from freecap_core.geometry import matrix_to_rotvec

    sc, frames = scene
    gt = sc.ground_truth
    one = run_offline(frames, config=PipelineConfig(two_way_matching=False))
    two = run_offline(frames)  # the default: two-way
    for cid, tr in gt.cameras.items():
        f1 = np.array([fusable(e) for e in one.estimates[cid]])
        f2 = np.array([fusable(e) for e in two.estimates[cid]])
        assert not f1[0] and f1.any()  # a warm-up, then an acquisition
        first = int(np.argmax(f1))
        assert f2[:first].mean() >= 0.8  # the warm-up filled
        assert np.array_equal(f2[first:] | ~f1[first:], np.ones(len(f1) - first, bool))  # fusable stays fusable
        for e in two.estimates[cid][:first]:
            if not fusable(e):
                continue
            k = e.seq
            assert abs(e.t_lidar - tr.t_lidar[k]) < 0.02  # s: the backward clock, on the forward axis
            assert e.t == pytest.approx(tr.t_lidar[k] - tr.clock_offset_s, abs=1e-6)
            rot = np.degrees(np.linalg.norm(matrix_to_rotvec(e.R_cam_from_world @ tr.R_cam_from_world[k].T)))
            centre = -e.R_cam_from_world.T @ e.t_cam_from_world + tr.R_cam_from_world[k].T @ tr.t_cam_from_world[k]
            assert rot < 3.0 and np.linalg.norm(centre) < 0.4
    # the filled frames carry the cameras into fusion: closer to the truth than one-way
    assert _ps(two, gt)[0] < _ps(one, gt)[0]
