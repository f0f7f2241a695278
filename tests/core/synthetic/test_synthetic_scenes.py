"""Synthetic scenes: determinism per seed, frame ordering, GT consistency, stand-in calibration, I/O."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from freecap_core.errors import ShapeError
from freecap_core.frames import CameraKeypoints, LidarPersons, LidarSweep
from freecap_core.skeleton import smpl_to_coco
from freecap_core.synthetic import (
    CameraSpec,
    GroundTruth,
    PersonSpec,
    SceneConfig,
    build_scene,
    list_presets,
    make_intrinsics,
    preset_config,
)
from freecap_core.synthetic.calibration import camera_standin_error, lidar_standin_error

#: COCO keypoints that are SMPL joints themselves (shoulders..ankles), for projection checks
BODY = np.arange(5, 17)


@cache
def _scene(name="ten_people_4cams", seed=0, seconds=2.0):
    return build_scene(name, seed=seed, seconds=seconds)


def _frames(scene, points=False):
    return list(scene.iter_frames(points=points))


def _same(a, b):
    if type(a) is not type(b):
        return False
    for k in a.__dataclass_fields__:
        x, y = getattr(a, k), getattr(b, k)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if x is None or y is None or x.shape != y.shape or not np.array_equal(x, y, equal_nan=True):
                return False
        elif x != y:
            return False
    return True


def test_presets_are_listed_and_buildable():
    p = list_presets()
    for name in ("single_walker", "mixed5", "ten_people_4cams", "crowd20", "sync_crowd", "camera_joins"):
        assert name in p and len(p[name]) > 10
    with pytest.raises(ShapeError, match="unknown scene preset"):
        build_scene("nope")
    cfg = preset_config("ten_people_4cams")
    assert [c.camera_id for c in cfg.cameras] == ["cam0", "cam1", "phone0", "cam3"]
    assert {c.trajectory for c in cfg.cameras} >= {"orbit", "follow", "handheld"}
    assert any(not c.reports_K for c in cfg.cameras) and any(c.clock_offset_s != 0 for c in cfg.cameras)
    phone = cfg.cameras[2].intrinsics
    assert (phone.width, phone.height) == (1080, 1920)


def test_same_seed_same_frames_different_seed_different_frames():
    a = _frames(build_scene("mixed5", seed=3, seconds=1.0), points=True)
    b = _frames(build_scene("mixed5", seed=3, seconds=1.0), points=True)
    c = _frames(build_scene("mixed5", seed=4, seconds=1.0), points=True)
    assert len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    persons = [(x, y) for x, y in zip(a, c) if isinstance(x, LidarPersons) and isinstance(y, LidarPersons)]
    assert persons and not all(_same(x, y) for x, y in persons)
    # points=True leaves every other stream unchanged
    d = [f for f in _frames(build_scene("mixed5", seed=3, seconds=1.0)) if not isinstance(f, LidarSweep)]
    assert all(_same(x, y) for x, y in zip([f for f in a if not isinstance(f, LidarSweep)], d))


def test_frames_merge_in_lidar_clock_order_and_hold_no_leaks():
    sc = _scene()
    offs = {c.camera_id: c.clock_offset_s for c in sc.cameras}
    last = -np.inf
    kinds = set()
    for f in sc.iter_frames():
        t = f.t + offs[f.camera_id] if isinstance(f, CameraKeypoints) else f.t
        assert t >= last - 1e-12
        last = t
        kinds.add(type(f).__name__)
        if isinstance(f, CameraKeypoints):
            missing = np.isnan(f.keypoints).any(axis=-1)
            # NaN keypoints are exactly the ones with score 0, never inf
            assert np.array_equal(missing, f.scores == 0) and np.isnan(f.keypoints).all(-1)[missing].all()
            assert (f.K is None) == (not next(c for c in sc.cameras if c.camera_id == f.camera_id).reports_K)
            assert f.boxes is not None and np.isfinite(f.boxes).all()
        if isinstance(f, LidarPersons):
            assert np.isfinite(f.joints).all() and np.isfinite(f.centroids).all() and np.isfinite(f.body_pose).all()
    assert kinds == {"LidarPersons", "CameraKeypoints"}
    g = sc.ground_truth
    for k in ("offsets", "bone_scale", "heights_m"):
        assert np.isfinite(getattr(g, k)).all()
    for k in ("joints", "theta", "trans"):
        assert np.isfinite(getattr(g, k)[g.present]).all()


def test_people_who_come_and_go_are_absent_everywhere_outside_their_window():
    sc = build_scene("come_and_go", seed=1, seconds=4.0)
    g = sc.ground_truth
    pres = g.present
    # person 2 enters at 1 s, person 3 leaves at 2.4 s, person 4 is there 1.6-3.6 s (presets scale with seconds)
    assert not pres[g.lidar_t < 1.0, 1].any() and pres[g.lidar_t >= 1.0, 1].all()
    assert pres[g.lidar_t < 2.4, 2].all() and not pres[g.lidar_t >= 2.4, 2].any()
    # truth is NaN exactly where absent
    assert np.array_equal(np.isnan(g.joints).any(axis=(2, 3)), ~pres)
    assert np.isnan(g.joints_at(0.5)[1]).all() and np.isfinite(g.joints_at(0.5)[0]).all()
    for f in sc.iter_frames(points=True):
        if isinstance(f, LidarPersons):
            here = set(g.person_ids[pres[f.seq]].tolist())
            assert set(f.track_ids.tolist()) <= here
        elif isinstance(f, LidarSweep):
            labels = set(np.unique(g.point_labels(f.seq)).tolist()) - {-1}
            assert labels <= set(g.person_ids[pres[f.seq]].tolist())
        else:
            cam = g.cameras[f.camera_id]
            here = sc.crowd.present(np.array([cam.t_lidar[f.seq]]))[0]
            for pid in cam.detection_persons(f.seq):
                assert pid < 0 or here[pid - 1]


def test_gt_projects_onto_the_emitted_keypoints_and_association_is_true():
    sc = _scene()
    g = sc.ground_truth
    for cid, cam in g.cameras.items():
        assert np.allclose(cam.t_lidar, cam.t_cam + cam.clock_offset_s)
        n_ok = n_all = 0
        rel = []
        for k in range(0, cam.num_frames, 3):
            f = sc.camera_frame(cid, k)
            pids = cam.detection_persons(k)
            assert len(pids) == f.num_detections
            J = g.joints_at(cam.t_lidar[k])  # (P, 24, 3), interpolated between sweeps
            if np.isnan(J).any():  # camera frame after the last sweep
                continue
            coco = smpl_to_coco(J)[:, BODY]
            pc = coco @ cam.R_cam_from_world[k].T + cam.t_cam_from_world[k]
            uv = pc[..., :2] / pc[..., 2:] * np.diag(cam.K)[:2] + cam.K[:2, 2]
            for d, pid in enumerate(pids):
                kp = f.keypoints[d, BODY]
                ok = f.scores[d, BODY] >= 0.5
                if pid < 0 or ok.sum() < 4:
                    continue
                err = np.linalg.norm(kp[ok][None] - uv[:, ok], axis=-1)  # (P, n)
                h = np.ptp(uv[pid - 1, :, 1]) + 1e-9
                rel.append(np.median(err[pid - 1]) / h)
                n_all += 1
                n_ok += int(np.argmin(np.median(err, axis=1)) == pid - 1)
        # the stand-in noise is ~3% of the person's height; the median over a person's joints
        # plus the 0-50 ms interpolation of the truth between sweeps stays well below 10%
        assert n_all > 20 and np.median(rel) < 0.06 and np.percentile(rel, 95) < 0.15
        # the true person is the nearest projected one for nearly every detection (crowds overlap)
        assert n_ok / n_all > 0.95


def test_stand_in_noise_is_calibrated():
    sc = _scene("ten_people_4cams", seed=1, seconds=4.0)
    rows = {r["range_m"]: r for r in lidar_standin_error(sc)}
    # LiDAR joints at ~10 m: 60-85 mm MPJPE (LiveHPS ~58 mm, LiDARCap ~79 mm on real data); nearer is better
    assert 55 < rows["9-11"]["mpjpe_mm"] < 90
    assert rows["3-7"]["mpjpe_mm"] < rows["9-11"]["mpjpe_mm"] and rows["3-7"]["mpjpe_mm"] < rows["11-15"]["mpjpe_mm"]
    e = camera_standin_error(sc, "cam0")
    # 2D: 2-4 % of the person's pixel height overall, wrists and ankles worse than shoulders
    assert 2.0 < e["all"] < 4.0
    assert e["wrists"] > e["shoulders"] and e["ankles"] > e["shoulders"]


def _two_in_line(**kw):
    """Person 1 at 5 m, person 2 right behind at 9 m on the same LiDAR ray; a camera beside the LiDAR."""
    cam = CameraSpec("cam0", make_intrinsics(1280, 720, 0.8), azimuth_deg=0.0, distance_m=6.0, height_m=1.6,
                     miss_rate=0.0, fp_rate=0.0)
    return SceneConfig(people=[PersonSpec("idle", 1.8, (5.0, 0.0)), PersonSpec("idle", 1.7, (9.0, 0.0))],
                       cameras=[cam], area_center_m=(7.0, 0.0), **kw)


def test_occlusion_flags_lidar_and_camera():
    sc = build_scene(_two_in_line(), seed=0, seconds=1.0)
    e = sc.lidar_estimates
    # the front person is fully seen; most of the person behind is hidden
    assert e.observed[:, 0].mean() > 0.95 and e.observed[:, 1].mean() < 0.5
    conf = e.confidence
    assert conf[:, 1][~e.observed[:, 1]].max() <= 0.3 < conf[:, 0][e.observed[:, 0]].min()
    sweep, labels = sc.lidar_sweep(3)
    n_front, n_back = np.sum(labels == 1), np.sum(labels == 2)
    assert n_front > 100 and n_back < 0.3 * n_front
    # camera right behind the LiDAR: the back person's keypoints are (mostly) hidden
    cam = sc.ground_truth.cameras["cam0"]
    valid = {1: [], 2: []}
    for k in range(cam.num_frames):
        f = sc.camera_frame("cam0", k)
        for d, pid in enumerate(cam.detection_persons(k)):
            valid[int(pid)].append(int((f.scores[d] >= 0.5).sum()))
    assert np.mean(valid[1]) > 14 and (not valid[2] or np.mean(valid[2]) < 8)


def test_ground_truth_roundtrip(tmp_path):
    sc = build_scene("camera_joins", seed=2, seconds=2.0)
    list(sc.iter_frames(points=True))
    p = tmp_path / "gt.npz"
    sc.ground_truth.save(p)
    g2 = GroundTruth.load(p)
    g = sc.ground_truth
    for k in ("person_ids", "heights_m", "bone_scale", "offsets", "lidar_t", "joints", "theta", "trans", "present"):
        np.testing.assert_array_equal(getattr(g, k), getattr(g2, k))
    assert g2.lidar_sensor_id == "lidar0" and g2.lidar_hz == g.lidar_hz and g2.motions == g.motions
    for cid, c in g.cameras.items():
        c2 = g2.cameras[cid]
        np.testing.assert_array_equal(c.R_cam_from_world, c2.R_cam_from_world)
        for k in range(c.num_frames):
            np.testing.assert_array_equal(c.detection_persons(k), c2.detection_persons(k))
    np.testing.assert_array_equal(g.point_labels(5), g2.point_labels(5))
    # the joining camera starts halfway through, on the LiDAR clock
    late = g.cameras["late0"]
    assert late.t_lidar[0] >= 1.0 and g.cameras["cam0"].t_lidar[0] < 0.1
    # joints_at interpolates the sweeps and is NaN outside them
    np.testing.assert_allclose(g.joints_at(g.lidar_t[3]), g.joints[3])
    assert np.isnan(g.joints_at(g.lidar_t[-1] + 1.0)).all()


def test_synchronised_crowd_moves_identically():
    sc = _scene("sync_crowd", seed=0, seconds=2.0)
    th = sc.ground_truth.theta  # (F, P, 24, 3)
    # same local pose for everyone (up to the global orientation): identical motion and phase
    np.testing.assert_allclose(th[:, 1:, 1:], np.broadcast_to(th[:, :1, 1:], th[:, 1:, 1:].shape), atol=1e-9)
    assert len(set(sc.ground_truth.motions)) == 1


def test_variants_via_replace():
    cfg = replace(preset_config("single_walker"), lidar_beams=128, lidar_hz=20.0)
    sc = build_scene(cfg, seed=0, seconds=0.5)
    assert sc.lidar_hz == 20.0 and len(sc.ground_truth.lidar_t) == 10
    with pytest.raises(ShapeError):
        replace(cfg, lidar_beams=40)


def test_lens_distortion_matches_opencv(tmp_path):
    import cv2

    from freecap_core.camera import Intrinsics

    base = make_intrinsics(1280, 720, 0.7)
    intr = Intrinsics(base.fx, base.fy, base.cx, base.cy, 1280, 720, dist=(-0.12, 0.03, 0.001, -0.0005, 0.0))
    cam = CameraSpec("wide", intr, azimuth_deg=10.0, distance_m=6.0, miss_rate=0.0, fp_rate=0.0, kp_noise_frac=0.0)
    cfg = SceneConfig(people=[PersonSpec("idle", 1.75, (8.0, 0.5))], cameras=[cam], area_center_m=(8.0, 0.0))
    sc = build_scene(cfg, seed=0, seconds=0.5)
    ct = sc.ground_truth.cameras["wide"]
    k = 2
    f = sc.camera_frame("wide", k)
    pb = sc.crowd.evaluate(np.array([ct.t_lidar[k]]))
    coco = smpl_to_coco(pb.joints[0, 0], pb.head_rot[0, 0], sc.crowd.heights_m[0])
    rvec = cv2.Rodrigues(ct.R_cam_from_world[k])[0]
    uv, _ = cv2.projectPoints(coco, rvec, ct.t_cam_from_world[k], ct.K, np.asarray(ct.dist))
    ok = f.scores[0] > 0
    # zero keypoint noise: only the per-detection shift (also scaled by the noise, so 0) remains;
    # the stand-in's distortion agrees with OpenCV to float round-off
    np.testing.assert_allclose(f.keypoints[0][ok], uv[:, 0][ok], atol=1e-6)
    sc.ground_truth.save(tmp_path / "gt.npz")
    np.testing.assert_array_equal(GroundTruth.load(tmp_path / "gt.npz").cameras["wide"].dist, ct.dist)
