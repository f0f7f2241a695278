"""StaticPool: pooled pose and focal length of a static camera, drift limits, and the matcher's use of it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fixtures.matching_scenes import LidarPersons, make_scene, run, score
from scipy.spatial.transform import Rotation

from freecap_core.camera import CameraPose
from freecap_core.matching import CameraMatcher, MatchingConfig, StaticPool, StaticPoolConfig


def _pool_frames(rng, n, fps, sigma_rot, sigma_t, velocity=(0.0, 0.0, 0.0)):
    """n noisy per-frame pose measurements of a camera ~10 m from the origin: true (rvec, tvec) at each
    frame time (the centre moving at ``velocity`` m/s), measurements with independent Gaussian noise
    sigma_rot rad / sigma_t m per axis, their information H = diag(1 / sigma^2)."""
    from freecap_core.geometry import opencv_rvec_to_matrix

    R0 = CameraPose.look_at(np.array([0.0, -10.0, 1.5]), np.array([0.0, 0.0, 1.0])).R_cam_from_world
    rv0 = Rotation.from_matrix(R0).as_rotvec()
    H = np.diag([1 / sigma_rot ** 2] * 3 + [1 / sigma_t ** 2] * 3)
    out = []
    for k in range(n):
        t = k / fps
        c = np.array([0.0, -10.0, 1.5]) + np.asarray(velocity) * t
        z_true = np.concatenate([rv0, -R0 @ c])
        z = z_true + np.concatenate([rng.normal(0, sigma_rot, 3), rng.normal(0, sigma_t, 3)])
        out.append((t, z, H, opencv_rvec_to_matrix(z[:3]), z[3:], z_true))
    return out


def test_static_pool_averages_a_static_camera_and_rejects_a_moving_one():
    # 60 frames (2 s at 30 fps) of a static camera measured with 0.3 deg / 5 cm noise per axis: the pooled
    # pose is the mean of 60 independent measurements, so its error is ~1/sqrt(60) of one frame's; over
    # seeds 0-4 the pooled tvec error was 0.8-2.0 cm against a median 6.6-8.3 cm per frame, rotation
    # 0.02-0.13 deg (0.52 deg per frame). Bounds: 3 cm and a third of the per-frame median; 0.25 deg.
    for seed in range(3):
        rng = np.random.default_rng(seed)
        pool = StaticPool(StaticPoolConfig(window_s=2.0, drift_m=0.12, drift_deg=0.6, drift_sigmas=0.0))
        frames = _pool_frames(rng, 60, 30.0, np.radians(0.3), 0.05)
        for t, z, H, R, tv, _zt in frames:
            zs = pool.push(t, z, H, R, tv)
        assert zs is not None and pool.static
        per_frame = np.median([np.linalg.norm(f[1][3:] - f[5][3:]) for f in frames])
        err = np.linalg.norm(zs[3:] - frames[-1][5][3:])
        assert err < 0.03 and err < per_frame / 3
        assert np.degrees(np.linalg.norm(zs[:3] - frames[-1][5][:3])) < 0.25
    # the same camera moving at 0.3 m/s (0.6 m over the window; the fitted drift's noise is ~3 cm): not
    # static, no pooled pose (the caller keeps its filtered one)
    rng = np.random.default_rng(0)
    pool = StaticPool(StaticPoolConfig(window_s=2.0, drift_m=0.12, drift_deg=0.6, drift_sigmas=0.0))
    res = [pool.push(t, z, H, R, tv) for t, z, H, R, tv, _ in _pool_frames(rng, 60, 30.0, np.radians(0.3), 0.05,
                                                                           velocity=(0.3, 0.0, 0.0))]
    assert all(r is None for r in res) and not pool.static
    # an outlier frame (1 m off) is down-weighted: the pooled pose moves by < 2 cm (unweighted: 1.7 cm
    # for 1 m / 60 frames, Huber-weighted ~0.2 cm)
    rng = np.random.default_rng(1)
    pool = StaticPool(StaticPoolConfig(window_s=2.0, drift_m=0.12, drift_deg=0.6, drift_sigmas=0.0))
    frames = _pool_frames(rng, 60, 30.0, np.radians(0.3), 0.05)
    for k, (t, z, H, R, tv, _zt) in enumerate(frames):
        if k == 40:
            z = z + np.array([0, 0, 0, 1.0, 0, 0])
        zs = pool.push(t, z, H, R, tv)
    assert np.linalg.norm(zs[3:] - frames[-1][5][3:]) < 0.02


def _focal_pool_run(seed, f_guesses, with_focal=True, n=90):
    """A static camera (f = 1000 px, 1280 x 720) seeing 60 points 6-14 m away per frame with 3 px noise;
    each frame's pose is fitted by LM under a wrong focal length (cycling through ``f_guesses``) and pushed
    to a StaticPool with (or without) its (rvec, tvec, f) information -> (pool, pooled z, true centre)."""
    from freecap_core.geometry import opencv_matrix_to_rvec, project_pinhole
    from freecap_core.pnp import pose_jacobian, refine_lm

    rng = np.random.default_rng(seed)
    f_true, c = 1000.0, np.array([639.5, 359.5])
    pose = CameraPose.look_at(np.array([0.0, -10.0, 1.5]), np.array([0.0, 0.0, 1.0]))
    R, t = pose.R_cam_from_world, pose.t_cam_from_world
    K_true = np.array([[f_true, 0, c[0]], [0, f_true, c[1]], [0, 0, 1.0]])
    pool = StaticPool(StaticPoolConfig(window_s=5.0, drift_sigmas=0.0))
    zs = None
    for k in range(n):
        pc = rng.uniform([-4.0, -1.5, 6.0], [4.0, 1.5, 14.0], (60, 3))  # camera frame
        X = (pc - t) @ R  # world
        x = project_pinhole(X, R, t, K_true) + rng.normal(0.0, 3.0, (60, 2))
        f0 = f_true * f_guesses[k % len(f_guesses)]
        K0 = np.array([[f0, 0, c[0]], [0, f0, c[1]], [0, 0, 1.0]])
        Rk, tk = refine_lm(X, x, K0, R, t)
        J = pose_jacobian(X, Rk, tk, K0)
        z = np.concatenate([opencv_matrix_to_rvec(Rk), tk])
        zs = pool.push(k / 30.0, z, J.T @ J / 9.0, Rk, tk, pairs=(X, x, 1.0), K=K0, fit_focal=with_focal)
    return pool, zs, -R.T @ t


def test_static_pool_estimates_the_focal_length_of_a_camera_without_K():
    # Every frame's pose is fitted 3 % long in focal length, so its depth is 3 % long: ~30 cm at 10 m. The
    # plain pool averages that bias (seeds 0-2: 24 cm off); pooling each frame's (rvec, tvec, f) cost
    # recovers the focal length to 0.02-0.19 % (its own sigma 0.7 px) and the centre to 0.4-1.5 cm
    # (measured), also from frames fitted at different focal lengths (+3 % and -2 %: the frames' costs are
    # expanded about their own f0).
    from freecap_core.geometry import opencv_rvec_to_matrix

    for seed in range(3):
        for guesses in ((1.03,), (1.03, 0.98)):
            pool, zs, centre = _focal_pool_run(seed, guesses)
            assert pool.static and pool.focal is not None
            f, info = pool.focal
            assert abs(f / 1000.0 - 1) < 0.005
            assert 1.0 / math.sqrt(info) < 2.0  # its own 1-sigma, px
            err = np.linalg.norm(-opencv_rvec_to_matrix(zs[:3]).T @ zs[3:] - centre)
            assert err < 0.04
        pool, zs, centre = _focal_pool_run(seed, (1.03,), with_focal=False)
        assert pool.focal is None
        assert np.linalg.norm(-opencv_rvec_to_matrix(zs[:3]).T @ zs[3:] - centre) > 0.15


def _biased_people_pool(seed, people=4, n=90, bias_px=6.0, noise_px=2.0):
    """A static camera with K known to the test (f = 1000 px) sees ``people`` bodies of 15 joints standing 6-14 m away;
    each joint of each person carries a persistent offset (N(0, ``bias_px``) px per axis, the LiDAR's and the
    detector's skeletons differ) plus fresh noise every frame. The frames are pushed with their pairs' person ids and
    the focal length free -> (focal error, model sigma, honest sigma), relative."""
    from freecap_core.geometry import opencv_matrix_to_rvec, project_pinhole
    from freecap_core.pnp import pose_jacobian, refine_lm

    rng = np.random.default_rng(seed)
    f_true, c = 1000.0, np.array([639.5, 359.5])
    pose = CameraPose.look_at(np.array([0.0, -10.0, 1.5]), np.array([0.0, 0.0, 1.0]))
    R, t = pose.R_cam_from_world, pose.t_cam_from_world
    K = np.array([[f_true, 0, c[0]], [0, f_true, c[1]], [0, 0, 1.0]])
    centres = rng.uniform([-4.0, -0.5, 6.0], [4.0, 0.5, 14.0], (people, 3))  # camera frame
    pc = np.concatenate([centres[p] + rng.uniform([-0.3, -0.9, -0.2], [0.3, 0.9, 0.2], (15, 3)) for p in range(people)])
    X = (pc - t) @ R  # world
    bias = rng.normal(0.0, bias_px, (len(pc), 2))
    person = np.repeat(np.arange(people), 15)
    pool = StaticPool(StaticPoolConfig(window_s=5.0, drift_sigmas=0.0))
    for k in range(n):
        x = project_pinhole(X, R, t, K) + bias + rng.normal(0.0, noise_px, (len(pc), 2))
        Rk, tk = refine_lm(X, x, K, R, t)
        J = pose_jacobian(X, Rk, tk, K)
        pool.push(k / 30.0, np.concatenate([opencv_matrix_to_rvec(Rk), tk]), J.T @ J / noise_px ** 2, Rk, tk,
                  pairs=(X, x, 1.0, person), K=K, fit_focal=True)
    f, info = pool.focal
    return f / f_true - 1, 1.0 / (f * math.sqrt(info)), 1.0 / (f * math.sqrt(pool.focal_info_honest))


def test_static_pools_honest_focal_sigma_counts_each_persons_persistent_error_once():
    # 4 people whose joints keep their offsets for the whole window: the pooled fit's information counts 60 pairs x
    # 90 frames as independent, and its sigma is too narrow (seeds 0-11: median |error| / sigma 4.2, 2 sigma held
    # the error on 4 of 12); the honest one (the pairs' scores clustered by frame, blocks of frames and person) is
    # never narrower and fits the errors (median |error| / sigma 1.04, 2 sigma held 8 of 12: a 4-cluster
    # sandwich is itself noisy), measured
    res = np.array([_biased_people_pool(seed) for seed in range(12)])
    err, model, honest = np.abs(res[:, 0]), res[:, 1], res[:, 2]
    assert np.all(honest >= model)
    assert np.median(err / model) > 3.0
    assert 0.5 < np.median(err / honest) < 1.6
    assert np.mean(err <= 2 * honest) >= 0.6


def test_static_pool_limits_widen_with_per_frame_noise():
    # A camera seeing two people: per-frame poses scatter by ~3 deg / 40 cm per axis. Over a 5 s window
    # (150 frames) the fitted drift of a static camera is then mostly noise (0.1-0.6 m), above the fixed
    # limits (0.35 m / 1 deg): with drift_sigmas=0 it counted as static in 5-62 % of its last 60 frames
    # (seeds 0-4), with the limits widened to 2 standard errors of the fitted drift in 100 % (pooled
    # centre error 2-9 cm against ~70 cm per frame). The same camera moving at 0.5 m/s (2.5 m over the
    # window; the drift's standard error is ~0.1 m per axis) is not static once it has moved 1.25 m (2.5 s).
    for seed in range(5):
        rng = np.random.default_rng(seed)
        pool = StaticPool(StaticPoolConfig(window_s=5.0, drift_deg=1.0, drift_sigmas=2.0))
        frames = _pool_frames(rng, 150, 30.0, np.radians(3.0), 0.4)
        static = []
        for t, z, H, R, tv, _zt in frames:
            zs = pool.push(t, z, H, R, tv)
            static.append(pool.static)
        assert all(static[-60:]) and np.linalg.norm(zs[3:] - frames[-1][5][3:]) < 0.15
        # a frame near the pooled pose is consistent with it (kept through a filter reset); one 4 m off (10
        # sigma of one frame) is not
        S = np.linalg.inv(frames[-1][2])
        assert pool.consistent(zs + np.r_[0, 0, 0, 0.3, 0, 0], S)
        assert not pool.consistent(zs + np.r_[0, 0, 0, 4.0, 0, 0], S)
        rng = np.random.default_rng(seed)
        pool = StaticPool(StaticPoolConfig(window_s=5.0, drift_deg=1.0, drift_sigmas=2.0))
        for t, z, H, R, tv, _zt in _pool_frames(rng, 150, 30.0, np.radians(3.0), 0.4, velocity=(0.5, 0.0, 0.0)):
            zs = pool.push(t, z, H, R, tv)
            if t >= 2.5:  # 1.25 m moved; up to 1.5-2.1 s (seeds 0-4) the motion is within the noise
                assert zs is None
        assert not pool.consistent(z, S)  # not static: nothing to be consistent with


def test_static_camera_pose_pooled_over_the_window():
    # 10 people, 2 cm LiDAR noise, a static camera 12 m away, 4 s, scored after 2 s: pooling every matched
    # person over the 3 s window must beat the pose filter alone (static_window_s=0) with the same matches.
    # Seeds 8/9/10: centre error 1.2/1.0/3.0 cm pooled against 3.9/4.3/3.7 cm filtered, rotation
    # 0.06/0.04/0.11 deg against 0.17-0.20 deg; seed 8 is used, bounds 0.8x the filter's and 5 cm.
    sc = make_scene(8, P=10, seconds=4.0)
    s_pool = score(sc, run(CameraMatcher("cam0"), sc), skip_s=2.0)
    s_kf = score(sc, run(CameraMatcher("cam0", MatchingConfig(static_pool=StaticPoolConfig(window_s=0.0))), sc), skip_s=2.0)
    assert s_pool["acc"] >= s_kf["acc"] - 1e-9 and s_pool["false"] <= s_kf["false"] + 1e-9
    assert s_pool["cen"] < 0.8 * s_kf["cen"] and s_pool["rot"] < s_kf["rot"] * 1.05
    assert s_pool["cen"] < 0.05


def test_static_camera_relocks_on_the_first_frame_after_a_loss():
    # a static camera loses everyone for 2 s: the pose held before the loss explains the first frame
    # in which people reappear, so that frame is already "ok" and every detection is matched (5 people
    # at ~8 m: all 5 fit the tight gate), with no wrong match. A moving camera (orbit, 10 m, 0.25 rad/s:
    # ~0.5 rad in 2 s) fails the re-lock and searches from scratch -- still without wrong matches.
    # The static camera's pool of poses is kept through the loss and resumed by the re-lock: on the re-lock
    # frame the reported pose is the pooled one already (a pool cleared at the loss needs min_frames again).
    sc = make_scene(6, P=5, seconds=5.0, blackout=(1.5, 3.5))
    m = CameraMatcher("cam0")
    ests, static = [], []
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
        else:
            ests.append(m.process(f))
            static.append(m.is_static)
    t_true = np.array([e.t for e in ests]) + sc.offset
    k = int(np.flatnonzero(t_true >= 3.5)[0])
    assert ests[k].status == "ok"
    pid = sc.det_person[k]
    assert len(ests[k].matches) == len(pid) and all(pid[d] == lid for lid, d in ests[k].matches)
    assert static[int(np.flatnonzero(t_true < 1.5)[-1])]  # pooled before the loss
    assert static[k]
    mv = make_scene(7, P=5, seconds=6.0, blackout=(1.5, 3.5), moving=True)
    m = CameraMatcher("cam0")
    ests = run(m, mv)
    t_true = np.array([e.t for e in ests]) + mv.offset
    k = int(np.flatnonzero(t_true >= 3.5)[0])
    assert ests[k].status == "searching" and len(ests[k].matches) == 0
    assert score(mv, ests)["false"] <= 0.005 and m.state.acquisitions >= 2


def _pose_after_a_bad_frame(seed, P, kind, k_bad=100):
    """A static camera (fixture scene, 5 s) whose frame ``k_bad`` (3.3 s, the camera pooled static) is bad: every
    person's wrists 150 px off (``kind`` "wrists") or every keypoint 60 / 30 px off ("shift") -> (largest rotation
    change deg, largest centre change m of the reported pose over that frame and the 11 after it, against the
    frame before; whether the camera stayed static throughout)."""
    from freecap_core.frames import CameraKeypoints
    from freecap_core.geometry import angle_between_deg

    sc = make_scene(seed, P=P, seconds=5.0)
    m = CameraMatcher("cam0")
    out, k = [], -1
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        k += 1
        if k == k_bad:
            kp = f.keypoints.copy()
            if kind == "wrists":
                kp[:, [9, 10]] += np.array([150.0, 0.0])
            else:
                kp += np.array([60.0, 30.0])
            f = CameraKeypoints(f.camera_id, f.t, f.seq, f.image_size, kp, f.scores, K=f.K, track_ids=f.track_ids)
        out.append((m.process(f), m.is_static))
    e0 = out[k_bad - 1][0]
    c0 = -e0.R_cam_from_world.T @ e0.t_cam_from_world
    dr, dc = [], []
    for e, _ in out[k_bad:k_bad + 12]:
        assert e.R_cam_from_world is not None
        dr.append(angle_between_deg(e.R_cam_from_world, e0.R_cam_from_world))
        dc.append(float(np.linalg.norm(-e.R_cam_from_world.T @ e.t_cam_from_world - c0)))
    return max(dr), max(dc), all(s for _, s in out[k_bad - 1:k_bad + 12])


def test_a_single_bad_frame_leaves_a_static_cameras_pose_unchanged():
    # One bad frame on a static camera: its reported pose does not move beyond the pooled fit's own slow drift.
    # Measured (seeds 0-2, 2 and 5 people, wrists 150 px off or every keypoint 60/30 px off): at most 0.18 deg and
    # 4.5 cm over the 12 frames from the bad one (2 people), 0.05 deg / 1 cm (5 people), static throughout. Before
    # the pooled fit and its hysteresis, the shifted frame reset the filter, cleared the pool and the camera left
    # static mode: 2-48 deg and 0.09-6.5 m (seed 2, 2 people: 48 deg / 6.5 m, the real video's runaway).
    for seed in range(3):
        for P in (2, 5):
            for kind in ("wrists", "shift"):
                dr, dc, static = _pose_after_a_bad_frame(seed, P, kind)
                assert static
                assert dr < (0.3 if P == 2 else 0.1) and dc < (0.06 if P == 2 else 0.02)


def _static_camera_errors(scene, camera_id, after_s=5.0, faults=None, fault_seed=0):
    """Run one camera of a synthetic scene (freecap_core.synthetic) through a matcher -> (median rotation error deg,
    median centre error cm over its frames from ``after_s`` s of LiDAR time, focal length error % at the end)."""
    from freecap_core.frames import CameraKeypoints
    from freecap_core.geometry import angle_between_deg

    ct = scene.ground_truth.cameras[camera_id]
    m = CameraMatcher(camera_id)
    rot, cen = [], []
    for f in scene.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        if not isinstance(f, CameraKeypoints) or f.camera_id != camera_id:
            continue
        if faults is not None:
            from freecap_core.synthetic.wide import apply_faults

            f, _ = apply_faults(f, ct.detection_persons(f.seq), faults, fault_seed)
            if f is None:
                continue
        e = m.process(f)
        if ct.t_lidar[f.seq] < ct.t_lidar[0] + after_s or e.R_cam_from_world is None:
            continue
        R, t = ct.R_cam_from_world[f.seq], ct.t_cam_from_world[f.seq]
        rot.append(angle_between_deg(e.R_cam_from_world, R))
        cen.append(100 * float(np.linalg.norm(-e.R_cam_from_world.T @ e.t_cam_from_world + R.T @ t)))
    return float(np.median(rot)), float(np.median(cen)), abs(m.state.focal_px / ct.K[0, 0] - 1) * 100


@pytest.mark.slow
def test_static_camera_without_K_within_its_floor_after_5_s():
    # The benchmark's no_K scene (train split, seed 0, 8 s): its static camera without K, scored from 5 s on. Its
    # floor (services.offline.bench.matching.pose_floor: one Huber fit of pose and focal length to every frame
    # with the true pairs and clock) is 0.101 deg / 6.59 cm / focal 0.81 %; the pooled robust fit gave 0.062 deg /
    # 3.3 cm / 0.55 % on the estimators' branch (the floor's Huber fit trims less than the matcher's inlier gate and
    # Cauchy weights do). Merged with the sliced searches: 0.065 deg / 11.3 cm / 1.27 % (pairs pooled at a stale
    # early clock offset), with the static pool's stale-offset rule 0.120 deg / 1.9 cm / 0.11 % (blocking search:
    # 0.112 deg / 1.3 cm / 0.13 %): centre and focal length well within 1.1x, rotation 1.19x. The 1.1x
    # target is not met on rotation (docs/matching.md, Known limits); this test pins what holds: centre and focal
    # within 1.1x, rotation within 1.25x (the bound of the pose / floor target for every scene).
    from services.offline.bench.matching import benchmark_scene

    scene, _ = benchmark_scene("no_K", 0)
    rot, cen, focal = _static_camera_errors(scene, "static_noK")
    assert cen < 1.1 * 6.59 and focal < 1.1 * 0.81
    assert rot < 1.25 * 0.101


@pytest.mark.slow
def test_focal_length_without_K_recovered_on_a_validation_scene():
    # Validation scene wide2 (the wide distribution's validation seed 2: 6 people, procedural motions, detector
    # faults), its static camera without K. Its floor's focal length (pose_floor, fault-free keypoints) is 0.47 %
    # off; the matcher's 2.42 % at the end (measured; before the pooled robust fit: 4.53 %); the bound is
    # 3 % wherever the floor is within 1.5 %. Never tuned on, but looked at once: why this camera left static
    # mode led to "a camera without K leaves static mode by disagreement only" (docs/experiments/).
    from freecap_core.synthetic import build_scene
    from freecap_core.synthetic.wide import DetectorFaults, wide_scene_config

    scene = build_scene(wide_scene_config(2, "validation"), seed=2, seconds=6.0)
    _, _, focal = _static_camera_errors(scene, "static1", faults=DetectorFaults(), fault_seed=2)
    assert focal < 3.0


def test_pool_survives_small_offset_moves_only_of_a_fused_offset():
    from freecap_core.matching.static_camera import KEEP_OFFSET_S, KEEP_UNFUSED_OFFSET_S, pool_survives

    # a fused offset (the refit kept offset information): a move under KEEP_OFFSET_S keeps the pooled frames, a
    # larger one does not; the focal length never decides it (the pool re-estimates it from raw pairs)
    assert pool_survives(0.0, 0.5 * KEEP_OFFSET_S, 900.0, 1500.0)
    assert not pool_survives(0.0, 1.5 * KEEP_OFFSET_S, 900.0, 900.0)
    # a refit that started its offset estimate over (a jump, a focal length still converging): its pairs were
    # interpolated at an offset not known yet -- the no_K scene's 22 ms move back clears the pool, a small move
    # (under KEEP_UNFUSED_OFFSET_S) keeps it
    assert KEEP_UNFUSED_OFFSET_S < 0.022 < KEEP_OFFSET_S
    assert not pool_survives(0.0, -0.022, 900.0, 900.0, offset_fused=False)
    assert pool_survives(0.0, 0.5 * KEEP_UNFUSED_OFFSET_S, 900.0, 1500.0, offset_fused=False)


def _extrapolated_pool(seed, n=60, people=3, swell=0.02):
    """A static camera with K (f = 1000 px) sees ``people`` bodies of 15 joints 8-12 m away (3 x 15 pairs: the pool
    keeps every one of them); every frame's LiDAR
    joints are pushed ``swell`` larger about each body's centre (constant-velocity extrapolation of swinging limbs
    overshoots outwards) and tagged as extrapolated at LiDAR time k / 30 s -> (pool, true joints (n, P, 15, 3),
    ids (P,), true pose (R, t), K)."""
    from freecap_core.geometry import opencv_matrix_to_rvec, project_pinhole
    from freecap_core.pnp import pose_jacobian, refine_lm

    rng = np.random.default_rng(seed)
    K = np.array([[1000.0, 0, 639.5], [0, 1000.0, 359.5], [0, 0, 1.0]])
    pose = CameraPose.look_at(np.array([0.0, -10.0, 1.5]), np.array([0.0, 0.0, 1.0]))
    R, t = pose.R_cam_from_world, pose.t_cam_from_world
    ids = np.arange(10, 10 + people)
    base = np.stack([np.concatenate([rng.uniform([-3, -2, 0.9], [3, 2, 1.1]), [0.0]])[:3] for _ in range(people)])
    shape = rng.normal(0.0, 0.35, (people, 15, 3)) * np.array([0.6, 0.6, 1.5])
    pool = StaticPool(StaticPoolConfig(window_s=5.0, drift_sigmas=0.0))
    truth = []
    for k in range(n):
        J = base[:, None] + shape + rng.normal(0.0, 0.05, shape.shape)  # the bodies move a little
        truth.append(J)
        Jx = base[:, None] + (1 + swell) * (J - base[:, None])  # extrapolated: every body a little larger
        X, Xt = Jx.reshape(-1, 3), J.reshape(-1, 3)
        x = project_pinhole(Xt, R, t, K) + rng.normal(0.0, 1.0, (len(Xt), 2))
        person = np.repeat(ids, 15)
        joint = np.tile(np.arange(15), people)
        Rk, tk = refine_lm(X, x, K, R, t)
        Jac = pose_jacobian(X, Rk, tk, K)
        z = np.concatenate([opencv_matrix_to_rvec(Rk), tk])
        pool.push(k / 30.0, z, Jac.T @ Jac, Rk, tk, pairs=(X, x, 0.5, person, joint), K=K,
                  extrapolated=(k / 30.0, 1.0))
    return pool, np.array(truth), ids, (R, t), K


def _pooled_centre_error(pool, idx, z, centre, solves=4):
    """The pooled fit over frames ``idx`` from ``z``, re-solved ``solves`` times (the pool solves from its last answer,
    2 IRLS steps at a time) -> (z, centre error m)."""
    from freecap_core.geometry import opencv_rvec_to_matrix

    for _ in range(solves):
        z = pool._fit_pairs(idx, z, check_agreement=False)
    return z, float(np.linalg.norm(-opencv_rvec_to_matrix(z[:3]).T @ z[3:] - centre))


def test_static_pool_reinterpolates_extrapolated_lidar_joints():
    # Extrapolated bodies look 2 % larger, so the pooled fit puts the camera farther back: 6-18 cm (seeds 0-2).
    # Once a later sweep brackets a frame's LiDAR time, StaticPool.reinterpolate replaces its joints by the
    # interpolated (here: true) ones and restores its weight; frames not yet bracketed keep theirs, and so does a
    # person the buffer's answer lacks. All frames re-interpolated: the centre within 1.5 cm (measured 0.3-0.6 cm).
    from freecap_core.geometry import opencv_matrix_to_rvec

    for seed in range(3):
        pool, truth, ids, (R, t), K = _extrapolated_pool(seed)
        idx = np.flatnonzero(np.isfinite(pool.t))
        z0, before = _pooled_centre_error(pool, idx, np.concatenate([opencv_matrix_to_rvec(R), t]), -R.T @ t)
        order = np.argsort(ids)[::-1]  # the buffer's answer in any order; at 0 s one person missing from it

        def joints_at(t_l, truth=truth, ids=ids, order=order):
            k = int(round(t_l * 30))
            keep = order[1:] if k == 0 else order
            return ids[keep], truth[k][keep], np.ones((len(keep), 15))

        n_half = len(idx) // 2
        assert pool.reinterpolate((n_half - 1) / 30.0, joints_at) == n_half
        k_done = int(np.flatnonzero(pool.t == 0.0)[0])
        X = pool.pairs[k_done][0].reshape(len(ids), 15, 3)
        missing = order[0]
        assert np.allclose(np.delete(X, missing, axis=0), np.delete(truth[0], missing, axis=0))
        assert not np.allclose(X[missing], truth[0][missing])  # the person the answer lacks keeps its joints
        assert pool.pairs[k_done][2] == 1.0
        k_left = int(np.flatnonzero(pool.t == (len(idx) - 1) / 30.0)[0])
        assert pool.pairs[k_left][2] == 0.5 and len(pool.extrapolated) == len(idx) - n_half
        assert pool.reinterpolate(10.0, joints_at) == len(idx) - n_half and not pool.extrapolated
        _, after = _pooled_centre_error(pool, idx, z0, -R.T @ t)
        assert before > 0.05 and after < 0.015, (before, after)
