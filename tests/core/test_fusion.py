"""Fusion of LiDAR joints with any number of cameras, on a small self-contained generator.

The generator: people from forward kinematics of the FreeCap template (walking, limbs
swinging), LiDAR joints = truth + N(0, 3.6 cm) per axis (the synthetic scenes' figure at
10 m), cameras that see COCO-17 keypoints with per-axis noise of 2% of the person's pixel
height (wrists/ankles x1.6), each frame's CameraEstimate built from the TRUE camera pose
(the calibration-based setting) unless a test perturbs it.
"""

import dataclasses
import time

import numpy as np
import pytest

from freecap_core.camera import CameraPose, Intrinsics, project_points
from freecap_core.errors import FrameError
from freecap_core.frames import CameraEstimate, CameraKeypoints, LidarPersons
from freecap_core.fusion import CameraView, Fuser, FusionConfig, clock_agrees, clock_provisional, fusable
from freecap_core.kinematics import forward_kinematics, heading_orientation
from freecap_core.skeleton import bone_lengths, smpl_to_coco, template_offsets

LEAVES = [10, 11, 15, 22, 23]


def make_people(rng, P, times):
    """Truth joints (F, P, 24, 3) metres of P people walking with swinging limbs."""
    h = rng.uniform(1.55, 1.9, P)
    O = template_offsets(h)
    base = rng.normal(0, 0.15, (P, 24, 3))
    amp = rng.normal(0, 0.35, (P, 24, 3))
    base[:, LEAVES] = amp[:, LEAVES] = 0.0
    phase = rng.uniform(0, 2 * np.pi, P)
    yaw = rng.uniform(-np.pi, np.pi, P)
    start = np.c_[rng.uniform(6, 12, P), rng.uniform(-3, 3, P), np.full(P, -0.85)]
    vel = 1.2 * np.c_[-np.sin(yaw), np.cos(yaw) * 0 - np.cos(yaw), np.zeros(P)] * 0.5
    t = np.asarray(times)[:, None, None, None]
    theta = base + amp * np.sin(2 * np.pi * 0.9 * t + phase[None, :, None, None])
    theta[..., 0, :] = heading_orientation(yaw)[None]
    T = start[None] + vel[None] * np.asarray(times)[:, None, None]
    return forward_kinematics(theta, T, O[None]), h


def make_cameras(n, f=1200.0, center=(9.0, 0.0), dist=8.0):
    intr = Intrinsics(f, f, 639.5, 359.5, 1280, 720)
    cams = []
    for k in range(n):
        az = np.deg2rad(-90 + 360.0 * k / max(n, 1) + 20)
        c = np.array([center[0] + dist * np.cos(az), center[1] + dist * np.sin(az), -0.2])
        cams.append((f"cam{k}", CameraPose.look_at(c, [center[0], center[1], -0.8]), intr))
    return cams


def lidar_frame(rng, t, seq, joints, ids, sigma=0.036, conf=None):
    L = joints + rng.normal(0, sigma, joints.shape)
    c = np.ones(joints.shape[:2]) if conf is None else conf
    return LidarPersons("lidar0", t, seq, ids, L, c, L.mean(1))


def camera_view(rng, cam, t, seq, joints, ids, *, noise_frac=0.02, est_pose=None, est_K=None, t_lidar=None):
    """A CameraView of truth joints (P, 24, 3) with the matches known; estimate pose = est_pose or the truth."""
    cid, pose, intr = cam
    coco = smpl_to_coco(joints)
    uv, depth = project_points(coco, pose, intr)
    pix_h = intr.fy * 1.7 / np.maximum(depth[:, :1], 0.1)
    sig = noise_frac * pix_h[..., None] * np.where(np.isin(np.arange(17), [9, 10, 15, 16]), 1.6, 1.0)[None, :, None]
    uv = uv + rng.normal(0, 1, uv.shape) * sig
    vis = (depth > 0.5) & (uv[..., 0] > 0) & (uv[..., 0] < 1280) & (uv[..., 1] > 0) & (uv[..., 1] < 720)
    keep = np.flatnonzero(vis.sum(1) >= 6)
    order = rng.permutation(keep)
    kp = np.where(vis[order, :, None], uv[order], np.nan)
    sc = np.where(vis[order], 0.9, 0.0)
    fr = CameraKeypoints(cid, t, seq, (1280, 720), kp, sc, intr.K)
    matches = np.c_[ids[order], np.arange(len(order))].astype(np.int64)
    p = est_pose or pose
    est = CameraEstimate(cid, t, t if t_lidar is None else t_lidar, seq, matches, np.ones(len(order)), ids[order],
                         p.R_cam_from_world, p.t_cam_from_world, intr.K if est_K is None else est_K, (1280, 720),
                         reproj_err_px=3.0, inliers=12 * len(order))
    return CameraView(fr, est)


def run(seed=0, P=4, F=40, n_cams=4, *, bad=None, config=None, dt=0.05, cam_offset_s=0.0, drop_pose=False,
        clock_error_s=0.0, observed_offset_s=None):
    """Fuse a sequence; returns (per-frame mean error of fused, of raw LiDAR) in metres, and the last fused frame.
    clock_error_s: the cameras see the people of ``t + clock_error_s`` but their views are dated ``t`` (a clock
    offset in use that is wrong by that much); observed_offset_s: the matcher's observed offset reported with
    them (``clock_residual_s``, sigma 5 ms; None: not reported)."""
    rng = np.random.default_rng(seed)
    times = np.arange(F) * dt
    truth, _ = make_people(rng, P, times)
    truth_cam, _ = make_people(np.random.default_rng(seed), P, times + cam_offset_s + clock_error_s)
    cams = make_cameras(n_cams)
    ids = np.arange(P, dtype=np.int64) * 3 + 1
    fuser = Fuser(config or FusionConfig())
    # separate noise streams: the LiDAR noise is the same whatever cameras a test adds
    rng_cam, rng_bad = np.random.default_rng(seed + 1000), np.random.default_rng(seed + 2000)
    e_f, e_l, sensors = [], [], []
    for f, t in enumerate(times):
        lid = lidar_frame(rng, t, f, truth[f], ids)
        views = [camera_view(rng_cam, c, t + cam_offset_s, f, truth_cam[f], ids) for c in cams]
        if bad is not None:
            views.append(bad(rng_bad, t, f, truth[f], ids))
        if observed_offset_s is not None:
            views = [CameraView(v.frame, dataclasses.replace(v.estimate, clock_residual_s=observed_offset_s,
                                                             clock_residual_sigma_s=0.005)) for v in views]
        if drop_pose:
            views = [CameraView(v.frame, CameraEstimate(
                v.estimate.camera_id, v.estimate.t, v.estimate.t_lidar, v.estimate.seq, v.estimate.matches,
                v.estimate.match_confidence, v.estimate.cam_track_ids, None, None, v.estimate.K, (1280, 720),
                status="searching")) for v in views]
        out = fuser.process(lid, views)
        e_f.append(np.linalg.norm(out.joints - truth[f], axis=-1).mean())
        e_l.append(np.linalg.norm(lid.joints - truth[f], axis=-1).mean())
        sensors.append(out.sensors)
    warm = F // 4  # skip the first frames (bone estimates and temporal prior warming up)
    return np.mean(e_f[warm:]), np.mean(e_l[warm:]), out, sensors


def test_lidar_only_fallback_beats_raw_lidar():
    ef, el, out, sensors = run(n_cams=0)
    # bones + temporal prior alone: per-joint noise of 3.6 cm/axis (mean 5.8 cm 3D) drops by > 25%
    assert ef < 0.75 * el
    assert all(s == ("lidar0",) for s in sensors[-1])


def test_four_true_cameras_cut_the_error_well_below_lidar_only():
    e4, el, out, sensors = run(n_cams=4)
    e0, _, _, _ = run(n_cams=0)
    # 4 views of ~3.4 cm (2% of 1.7 m) detector noise, 2 DOF each, on the 14 joints COCO sees
    # (the other 10 only through bones): measured -21% over seeds 0-4; require the issue's -15%
    assert e4 < 0.85 * e0
    assert any(len(s) > 1 for s in sensors[-1])


def test_more_cameras_are_better():
    e = [run(seed=3, n_cams=n)[0] for n in (0, 1, 2, 4)]
    # each added view adds independent 2D evidence: strictly decreasing errors
    assert e[0] > e[1] > e[2] > e[3]


def _bad_intrinsics(rng, t, f, joints, ids):
    cam = make_cameras(5)[4]
    # the estimate believes f = 1.6x the true focal length: every projection is off by tens of px
    K = cam[2].K.copy()
    K[0, 0] *= 1.6
    K[1, 1] *= 1.6
    return camera_view(rng, (cam[0].replace("cam", "bad"), cam[1], cam[2]), t, f, joints, ids, est_K=K)


def _bad_noise(rng, t, f, joints, ids):
    cam = make_cameras(5)[4]
    return camera_view(rng, ("noisy", cam[1], cam[2]), t, f, joints, ids, noise_frac=0.25)


def _bad_pose(rng, t, f, joints, ids):
    cid, pose, intr = make_cameras(5)[4]
    wrong = CameraPose.look_at(pose.center_world + np.array([1.5, -1.0, 0.4]), [9.5, 1.0, -0.8])
    return camera_view(rng, ("badpose", pose, intr), t, f, joints, ids, est_pose=wrong)


@pytest.mark.parametrize("bad", [_bad_intrinsics, _bad_noise, _bad_pose])
@pytest.mark.parametrize("n_cams", [0, 2])
def test_a_bad_camera_never_makes_things_worse(bad, n_cams):
    base, _, _, _ = run(seed=5, n_cams=n_cams)
    with_bad, _, _, _ = run(seed=5, n_cams=n_cams, bad=bad)
    # gate + Cauchy loss: the bad view is left out or down-weighted (same noise elsewhere);
    # 1% margin for the rare frames where it slips through the gate
    assert with_bad <= base * 1.01


def test_views_without_pose_are_ignored():
    ef, _, _, sensors = run(n_cams=3, drop_pose=True)
    e0, _, _, _ = run(n_cams=0)
    assert all(s == ("lidar0",) for s in sensors[-1])
    np.testing.assert_allclose(ef, e0, rtol=1e-9)


def test_views_under_a_provisional_clock_offset_are_not_fused():
    """Right after an acquisition the matcher's clock offset in use is provisional (0 until its first refit): a
    camera whose clock is 0.18 s off has its views dated 0.18 s wrong, so they show the people of another instant
    (0.1 m of walking here, more of the limbs). Fused, they make the result worse than LiDAR-only;
    with the matcher's observed offset (0.18 s +- 5 ms) contradicting the one in use, they are not fused: the
    result is exactly LiDAR-only's. Once the offset is adopted (in use = observed) they are fused again."""
    e_right, _, _, _ = run(seed=7, n_cams=4)
    e0, _, _, _ = run(seed=7, n_cams=0)
    e_wrong, _, _, _ = run(seed=7, n_cams=4, clock_error_s=0.18)
    assert e_wrong > e0 > e_right  # fused, the wrong-instant views do harm (42.1 > 35.4 > 29.1 mm)
    ef, _, _, sensors = run(seed=7, n_cams=4, clock_error_s=0.18, observed_offset_s=0.18)
    np.testing.assert_allclose(ef, e0, rtol=1e-9)
    assert all(s == ("lidar0",) for s in sensors[-1])
    e_adopted, _, _, _ = run(seed=7, n_cams=4, observed_offset_s=0.0)  # offset in use 0 = observed: settled
    np.testing.assert_allclose(e_adopted, e_right, rtol=1e-9)


def test_clock_agreement_needs_finite_offsets_and_a_finite_sigma():
    """``clock_agrees``: within 3 sigma + 1 ms; a NaN offset, a NaN, negative or infinite sigma agree with nothing.
    ``clock_provisional``: an offset in use that is not finite is provisional, even with nothing observed."""
    assert clock_agrees(0.10, 0.1005, 0.0) and not clock_agrees(0.10, 0.102, 0.0)
    assert clock_agrees(0.10, 0.13, 0.01) and not clock_agrees(0.10, 0.132, 0.01)
    for a, b, sigma in ((np.nan, 0.0, 0.01), (0.0, np.nan, 0.01), (0.0, 0.0, np.nan), (0.0, 0.0, -0.01),
                        (0.0, 5.0, np.inf)):
        assert not clock_agrees(a, b, sigma)
    rng = np.random.default_rng(0)
    truth, _ = make_people(rng, 1, np.zeros(1))
    view = camera_view(rng, make_cameras(1)[0], 0.0, 0, truth[0], np.array([1]))
    assert not clock_provisional(view.estimate)  # offset 0, nothing observed
    for observed in (np.nan, 0.0):
        est = dataclasses.replace(view.estimate, clock_offset_s=np.nan, clock_residual_s=observed)
        assert clock_provisional(est) and not fusable(est)


def test_half_period_time_offset_is_interpolated():
    # cameras sampled 25 ms (half a LiDAR period, people moving ~0.6 m/s + limbs) after the LiDAR
    e_sync, _, _, _ = run(seed=7, n_cams=4)
    e_off, _, _, _ = run(seed=7, n_cams=4, cam_offset_s=0.025)
    e0, _, _, _ = run(seed=7, n_cams=0)
    # interpolating between the previous and current view keeps most of the camera gain
    assert e_off < e0 * 0.85
    assert e_off < e_sync * 1.25


def test_bone_lengths_converge_to_truth():
    rng = np.random.default_rng(11)
    times = np.arange(60) * 0.05
    truth, _ = make_people(rng, 3, times)
    ids = np.array([5, 6, 7])
    fuser = Fuser()
    cams = make_cameras(2)
    for f, t in enumerate(times):
        out = fuser.process(lidar_frame(rng, t, f, truth[f], ids), [camera_view(rng, c, t, f, truth[f], ids) for c in cams])
    err = np.abs(out.bone_lengths - bone_lengths(truth[0]))
    # median of 60 de-biased samples of ~2-3 cm noisy lengths: within 1.5 cm median, 4 cm worst
    assert np.median(err) < 0.015 and err.max() < 0.04
    np.testing.assert_allclose(fuser.bone_lengths(5), out.bone_lengths[0])


def test_bad_input_one_frame_person_missing_joints_and_empty():
    rng = np.random.default_rng(12)
    truth, _ = make_people(rng, 2, [0.0, 0.05])
    fuser = Fuser()
    # a person seen for one frame only, with half the LiDAR joints missing (confidence 0)
    conf = np.ones((2, 24))
    conf[1, ::2] = 0.0
    out = fuser.process(lidar_frame(rng, 0.0, 0, truth[0], np.array([1, 2]), conf=conf), [])
    assert np.all(np.isfinite(out.joints)) and np.all(np.isfinite(out.bone_lengths))
    # missing joints fall back to the (LiDAR-initialised) estimate, never to NaN
    assert np.linalg.norm(out.joints - truth[0], axis=-1)[0].mean() < 0.1
    # 2D keypoints with NaN and zero scores, one camera without pose, next frame new ids
    cam = make_cameras(1)[0]
    v = camera_view(rng, cam, 0.05, 1, truth[1], np.array([3, 4]))
    kp = v.frame.keypoints.copy()
    kp[:, :5] = np.nan
    sc = v.frame.scores.copy()
    sc[:, :5] = 0.0
    fr = CameraKeypoints("cam0", 0.05, 1, (1280, 720), kp, sc, v.frame.K)
    out = fuser.process(lidar_frame(rng, 0.05, 1, truth[1], np.array([3, 4])), [CameraView(fr, v.estimate)])
    assert np.all(np.isfinite(out.joints))
    empty = LidarPersons("lidar0", 0.1, 2, np.zeros(0, np.int64), np.zeros((0, 24, 3)), np.zeros((0, 24)), np.zeros((0, 3)))
    assert fuser.process(empty, [v]).joints.shape == (0, 24, 3)
    with pytest.raises(FrameError):
        fuser.process(empty, ["not a view"])
    with pytest.raises(FrameError):
        CameraView(fr, CameraEstimate("cam9", 0.0, 0.0, 1, np.zeros((0, 2)), np.zeros(0), np.zeros(0), None, None,
                                      np.eye(3), (1280, 720)))
    with pytest.raises(FrameError):
        FusionConfig(lidar_sigma_m=-1.0)
    for bad in ({"bone_population_frac": 0.0}, {"torso_fit_sigmas": -1.0}, {"torso_fit_rms_m": float("nan")}):
        with pytest.raises(FrameError):
            FusionConfig(**bad)


def test_speed_is_linear_in_people_and_cameras():
    """Fusion CPU per person-frame at 10 people x 4 cameras against 5 x 4 and 10 x 2: linear means the same per
    person and per camera-person; ratios of CPU time (best of 3) hold on a slow or loaded machine, an absolute
    bound does not (reported; measured ~1 ms per person-frame at 10 x 4 on this machine)."""
    rng = np.random.default_rng(13)
    F = 12
    times = np.arange(F) * 0.05

    def per_person_frame(P, n_cams):
        truth, _ = make_people(rng, P, times)
        ids = np.arange(P)
        cams = make_cameras(n_cams)
        frames = [(lidar_frame(rng, t, f, truth[f], ids), [camera_view(rng, c, t, f, truth[f], ids) for c in cams])
                  for f, t in enumerate(times)]
        best = np.inf
        for _ in range(3):
            fuser = Fuser()
            t0 = time.process_time()
            for lid, views in frames:
                fuser.process(lid, views)
            best = min(best, (time.process_time() - t0) / (P * F))
        return best

    full, half_people, half_cams = per_person_frame(10, 4), per_person_frame(5, 4), per_person_frame(10, 2)
    print(f"fusion CPU per person-frame: 10x4 {full * 1e3:.2f} ms, 5x4 {half_people * 1e3:.2f} ms, "
          f"10x2 {half_cams * 1e3:.2f} ms")
    assert full < 1.6 * half_people, (full, half_people)  # twice the people: not more per person
    assert full < 2.4 * half_cams, (full, half_cams)  # twice the cameras: at most about twice per person
    assert full < 0.05  # a tenfold regression, whatever the machine


def test_vectorised_camera_terms_match_finite_differences_and_a_per_camera_reference():
    """The stacked (all cameras at once) data terms against an independent per-camera, per-joint
    reference: g = sum w_irls * J^T r of the normalised pixel residuals (pixel std held at the
    current depth), H = sum w_irls * J^T J, with J from central finite differences of the pinhole
    projection. Tolerance: FD error ~1e-7 relative (step 1e-6 m on ~10 m depths)."""
    from freecap_core.fusion import _EXTREMITY_SCALE, _CamObs

    rng = np.random.default_rng(21)
    P = 3
    truth, _ = make_people(rng, P, [0.0])
    x = truth[0] + rng.normal(0, 0.03, truth[0].shape)
    L = truth[0] + rng.normal(0, 0.036, truth[0].shape)
    wL = rng.uniform(0.2, 1.0, (P, 24)) / 0.045**2
    cfg = FusionConfig()
    fuser = Fuser(cfg)
    cams, raw = [], make_cameras(3)
    for cid, pose, intr in raw:
        uv, _ = project_points(truth[0], pose, intr)
        uv = uv + rng.normal(0, 4.0, uv.shape)
        w = rng.uniform(0.0, 1.0, (P, 24)) * (rng.random((P, 24)) > 0.2)
        cams.append(_CamObs(cid, pose.R_cam_from_world, pose.t_cam_from_world, intr.K, np.where(w[..., None] > 0, uv, np.nan), w,
                            float(rng.uniform(1.0, 2.0))))
    used = rng.random((P, 3)) > 0.2
    H, g = fuser._data_terms(x, L, wL, fuser._stack(cams, used))

    def proj(cam, X):
        pc = X @ cam.R.T + cam.t
        return np.stack([cam.K[0, 0] * pc[..., 0] / pc[..., 2] + cam.K[0, 2], cam.K[1, 1] * pc[..., 1] / pc[..., 2] + cam.K[1, 2]], -1)

    H_ref = wL[..., None, None] * np.eye(3)
    g_ref = wL[..., None] * (x - L)
    ext = _EXTREMITY_SCALE(cfg.extremity_factor)
    for c, cam in enumerate(cams):
        z = (x @ cam.R.T + cam.t)[..., 2]
        f = 0.5 * (cam.K[0, 0] + cam.K[1, 1])
        sig = np.maximum(f * cfg.camera_sigma_m / z, cfg.camera_floor_px) * ext * cam.quality
        J = np.zeros((P, 24, 2, 3))
        for k in range(3):
            e = np.zeros(3)
            e[k] = 1e-6
            J[..., k] = (proj(cam, x + e) - proj(cam, x - e)) / 2e-6
        for p in range(P):
            for j in range(24):
                if not (used[p, c] and cam.w[p, j] > 0):
                    continue
                r = (proj(cam, x[p, j]) - cam.uv[p, j]) / sig[p, j]
                Jn = J[p, j] / sig[p, j]
                wi = cam.w[p, j] / (1.0 + r @ r / cfg.cauchy_k**2)
                H_ref[p, j] += wi * Jn.T @ Jn
                g_ref[p, j] += wi * Jn.T @ r
    np.testing.assert_allclose(H, H_ref, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(g, g_ref, rtol=1e-5, atol=1e-3)


def test_nanmedian_and_view_slotting_match_numpy_reference():
    """The sort-based median equals np.nanmedian (all-NaN rows give NaN); the vectorised 2D slotting
    puts every matched detection's COCO points in the right person's SMPL slots (exact copies)."""
    from freecap_core.fusion import _IndexOf, _views_obs
    from freecap_core.fusion_bones import nanmedian as _nanmedian
    from freecap_core.skeleton import COCO_TO_SMPL_DIRECT

    rng = np.random.default_rng(5)
    a = rng.normal(size=(7, 31, 5))
    a[rng.random(a.shape) < 0.3] = np.nan
    a[2, :, 1] = np.nan
    with np.errstate(all="ignore"), pytest.warns(RuntimeWarning):
        ref = np.nanmedian(a, axis=1)
    np.testing.assert_allclose(_nanmedian(a, axis=1), ref, rtol=0, atol=1e-15, equal_nan=True)

    truth, _ = make_people(rng, 4, [0.0])
    ids = np.array([3, 8, 11, 20])
    cams = make_cameras(2)
    v = camera_view(rng, cams[0], 0.0, 0, truth[0], ids)
    index_of = _IndexOf(np.array([3, 8, 99, 20]))  # track 11 is not in this frame
    uv, w = _views_obs([v], index_of, 4, 0.2, True)[0]
    # several views in one pass give each view's own slotting, and None for a view that matched no one here
    other = camera_view(rng, cams[1], 0.0, 0, truth[0], ids)
    none = camera_view(rng, cams[1], 0.0, 1, truth[0][:1], np.array([11]))
    both = _views_obs([other, none, v], index_of, 4, 0.2, True)
    assert both[1] is None
    for got, alone in ((both[0], _views_obs([other], index_of, 4, 0.2, True)[0]), (both[2], (uv, w))):
        np.testing.assert_array_equal(got[0], alone[0])
        np.testing.assert_array_equal(got[1], alone[1])
    for (tid, det), mc in zip(v.estimate.matches, v.estimate.match_confidence):
        if tid not in (3, 8, 20):
            continue
        p = {3: 0, 8: 1, 20: 3}[int(tid)]
        kp, sc = v.frame.keypoints[det], v.frame.scores[det]
        for coco, smpl in COCO_TO_SMPL_DIRECT:
            if np.all(np.isfinite(kp[coco])) and sc[coco] >= 0.2:
                np.testing.assert_array_equal(uv[p, smpl], kp[coco])
                assert w[p, smpl] == sc[coco] * mc
            else:
                assert w[p, smpl] == 0.0 and np.all(np.isnan(uv[p, smpl]))
    assert np.all(w[2] == 0.0) and np.all(np.isnan(uv[2]))


def test_cameras_correct_a_bad_low_confidence_lidar_joint_even_at_low_match_confidence():
    """A LiDAR ankle 0.5 m off at confidence 0.2 for 0.4 s (an occluded joint), seen right by three cameras whose
    matcher reports a low match confidence (0.05: its 2D/3D cost includes that very LiDAR error): the
    fused ankle follows the cameras. (The old rule, weights x match confidence, passes on this clean
    scene too; on bench accuracy's +drop20 scene it left one such ankle 0.55 m off.)"""
    rng = np.random.default_rng(11)
    times = np.arange(12) / 10.0
    J, _ = make_people(rng, 1, times)
    cams = make_cameras(3)
    ids = np.array([1])
    fuser = Fuser(FusionConfig())
    r = np.random.default_rng(12)
    for f, t in enumerate(times):
        lid = lidar_frame(r, t, f, J[f], ids)
        conf = np.ones((1, 24))
        if f >= len(times) - 4:  # the last four frames: the left ankle (7) occluded and 0.5 m off
            L = np.array(lid.joints)
            L[0, 7] = J[f, 0, 7] + np.array([0.3, -0.3, 0.28])
            conf[0, 7] = 0.2
            lid = LidarPersons("lidar0", t, f, ids, L, conf, L.mean(1))
        views = []
        for cam in cams:
            v = camera_view(r, cam, t, f, J[f], ids)
            est = v.estimate
            views.append(CameraView(v.frame, CameraEstimate(
                est.camera_id, est.t, est.t_lidar, est.seq, est.matches, np.full(len(est.matches), 0.05),
                est.cam_track_ids, est.R_cam_from_world, est.t_cam_from_world, est.K, est.image_size,
                reproj_err_px=3.0, inliers=est.inliers)))
        out = fuser.process(lid, views)
    err = float(np.linalg.norm(out.joints[0, 7] - J[-1, 0, 7]))
    assert err < 0.12, err  # the cameras' 2 cm-at-the-person detector noise, an ankle x1.6, 3 views


def _run_with_pose_errors(rot_deg, cov_rot_deg, *, weighting, seed=11, F=30, P=4, n_cams=4, cov_centre_m=0.02,
                          camera_noise_memory=0, refine_cameras=True, fuser_out=None):
    """Fuse with each camera's estimated pose turned by ``rot_deg`` (a fixed error per camera, about a random axis
    through its centre) and reporting ``pose_cov`` = (cov_rot_deg)^2 per rotation axis, cov_centre_m^2 per centre axis
    (None: no covariance). Returns the mean fused joint error (m) after the first quarter of the frames. The cameras'
    measured noise ratio is off by default (``camera_noise_memory``): it reads the pose error in the residuals too.
    ``fuser_out``: a list the fuser is appended to."""
    from freecap_core.geometry import rotvec_to_matrix

    rng = np.random.default_rng(seed)
    times = np.arange(F) * 0.05
    truth, _ = make_people(rng, P, times)
    cams = make_cameras(n_cams)
    ids = np.arange(P, dtype=np.int64) * 3 + 1
    rng_err = np.random.default_rng(seed + 5)
    wrong = []
    for _, pose, _ in cams:
        axis = rng_err.normal(size=3)
        dR = rotvec_to_matrix(np.deg2rad(rot_deg) * axis / np.linalg.norm(axis))
        R = pose.R_cam_from_world @ dR.T  # the camera turned about its centre
        wrong.append(CameraPose(R, -R @ pose.center_world))
    cov = None if cov_rot_deg is None else np.diag([np.deg2rad(cov_rot_deg) ** 2] * 3 + [cov_centre_m**2] * 3)
    fuser = Fuser(FusionConfig(pose_cov_weighting=weighting, camera_noise_memory=camera_noise_memory,
                               refine_cameras=refine_cameras))
    if fuser_out is not None:
        fuser_out.append(fuser)
    rng_l, rng_c = np.random.default_rng(seed + 1), np.random.default_rng(seed + 2)
    errs = []
    for f, t in enumerate(times):
        lid = lidar_frame(rng_l, t, f, truth[f], ids)
        views = []
        for cam, est_pose in zip(cams, wrong):
            v = camera_view(rng_c, cam, t, f, truth[f], ids, est_pose=est_pose)
            views.append(CameraView(v.frame, dataclasses.replace(v.estimate, pose_cov=cov)))
        out = fuser.process(lid, views)
        errs.append(np.linalg.norm(out.joints - truth[f], axis=-1).mean())
    return float(np.mean(errs[F // 4:]))


@pytest.mark.parametrize("people", [1, 4])
def test_a_cameras_pose_covariance_weighs_its_views_down_by_what_it_does_at_the_people(people):
    """Four cameras whose poses are 1 deg off (8-14 cm at the people, 8 m away) and say so in their pose covariance
    are weighed by it (pixel variance plus the projected pose variance): closer to the truth than the same views
    weighed as if the poses were exact, with one person (too few joints for the fuser's camera refinement: measured
    43.1 -> 40.3 mm) and with four (refined, then weighed by their detector noise: 34.6 -> 29.9 mm). A tight
    covariance (0.01 deg, 0.1 mm) leaves the weights as they were. The mechanism alone (the cameras' measured noise
    ratio off); with it on too (``camera_noise_memory`` 2000), weighted: one person 40.2 mm, four 29.4 mm."""
    unweighted = _run_with_pose_errors(1.0, 1.0, weighting=False, P=people)
    weighted = _run_with_pose_errors(1.0, 1.0, weighting=True, P=people)
    assert weighted < 0.96 * unweighted
    # with the measured noise ratio on too, no more than 3 % above the mechanism alone (measured: below it)
    both = _run_with_pose_errors(1.0, 1.0, weighting=True, P=people, camera_noise_memory=2000)
    assert both < 1.03 * weighted
    tight = _run_with_pose_errors(0.0, 0.01, weighting=True, P=people, cov_centre_m=1e-4)
    exact = _run_with_pose_errors(0.0, None, weighting=True, P=people)
    np.testing.assert_allclose(tight, exact, rtol=0.01)
    print(f"1 deg off: {1000 * unweighted:.1f} mm unweighted, {1000 * weighted:.1f} weighted, "
          f"{1000 * both:.1f} with the noise ratio on; exact pose {1000 * exact:.1f}, tight covariance {1000 * tight:.1f}")


def test_cameras_turned_1_deg_are_refined_on_the_frames_data_only_joints_before_its_one_solve():
    """Each camera's pose is refined on the frame's data-only joint estimates (LiDAR and cameras per joint, each
    target weighed by its own covariance in the image), then the full objective is solved once: four cameras whose
    poses are 1 deg off (8-14 cm at the people, 8 m away), saying nothing of it, give fused joints closer to the
    truth refined than not (measured 34.6 against 45.7 mm; exact poses 29.0; refined on the fused joints of a first
    solve, the two solves before, 33.2), and a frame's solve is one solve (every person's
    iterations at most ``max_iterations``; two solves counted up to twice that)."""
    fusers = []
    refined = _run_with_pose_errors(1.0, None, weighting=False, fuser_out=fusers)
    unrefined = _run_with_pose_errors(1.0, None, weighting=False, refine_cameras=False)
    exact = _run_with_pose_errors(0.0, None, weighting=False)
    assert refined < 0.8 * unrefined
    assert refined < 1.25 * exact
    stats = fusers[0].last_solve
    assert stats.iterations.max() <= fusers[0].config.max_iterations and stats.converged.all()
    print(f"1 deg off: {1000 * refined:.1f} mm refined, {1000 * unrefined:.1f} unrefined, exact poses {1000 * exact:.1f}")


def _phone_joins(rot_deg, cov_rot_deg, *, shift_m, cov_centre_m, seed=3, F=40, join=10, P=3):
    """Three exact cameras from the first frame; a fourth (``phone-1``) joins at frame ``join`` with its estimated pose
    turned ``rot_deg`` about a fixed axis and its centre ``shift_m`` off, reporting ``pose_cov`` (cov_rot_deg)^2 per
    rotation axis and cov_centre_m^2 per centre axis (a just-joined phone's pose: a few degrees / cm off, and saying
    so). Returns (frames the phone contributed to, frames it was given, mean fused joint error m over those frames)."""
    from freecap_core.geometry import rotvec_to_matrix

    rng = np.random.default_rng(seed)
    times = np.arange(F) * 0.05
    truth, _ = make_people(rng, P, times)
    cams = make_cameras(3)
    phone = ("phone-1",) + make_cameras(4)[3][1:]
    ids = np.arange(P, dtype=np.int64) * 3 + 1
    axis = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
    pose = phone[1]
    R = pose.R_cam_from_world @ rotvec_to_matrix(np.deg2rad(rot_deg) * axis).T
    est_pose = CameraPose(R, -R @ (pose.center_world + shift_m * np.array([1.0, 0.5, 0.0])))
    cov = np.diag([np.deg2rad(cov_rot_deg) ** 2] * 3 + [cov_centre_m**2] * 3)
    fuser = Fuser(FusionConfig())
    rng_l, rng_c = np.random.default_rng(seed + 1), np.random.default_rng(seed + 2)
    used, given, errs = 0, 0, []
    for f, t in enumerate(times):
        lid = lidar_frame(rng_l, t, f, truth[f], ids)
        views = [camera_view(rng_c, c, t, f, truth[f], ids) for c in cams]
        if f >= join:
            v = camera_view(rng_c, phone, t, f, truth[f], ids, est_pose=est_pose)
            views.append(CameraView(v.frame, dataclasses.replace(v.estimate, pose_cov=cov)))
            given += 1
        out = fuser.process(lid, views)
        used += any("phone-1" in s for s in out.sensors)
        if f >= join:
            errs.append(np.linalg.norm(out.joints - truth[f], axis=-1).mean())
    return used, given, float(np.mean(errs))


def test_a_just_joined_phone_is_gated_by_its_pose_covariance_and_a_pose_wrong_beyond_it_stays_out():
    """The per-person gate and the camera's gate consistency read residuals normalised by the detector's and the
    LiDAR's pixel std and the pixel std the camera's pose covariance gives at the joint (what ``_pose_weighted``
    weighs the views by). Before, they left the pose share out: a phone 2-3 deg / 3 cm off that said so (2-3 deg,
    5 cm) was given 30 views and used in 0 (its consistency 6.0-9.2 tightened its own gate to 1.3-0.9); now in 30
    (gate consistency 1.07-1.08), the fused error 30.2 mm without it -> 29.8 / 30.1 mm (an exact phone: 29.2). A
    pose 3-10 deg off that claims 0.2-0.5 deg stays out of every frame."""
    exact_used, given, exact_err = _phone_joins(0.0, 0.1, shift_m=0.0, cov_centre_m=0.005)
    assert exact_used == given == 30
    out_errs = []
    for rot, cov in ((3.0, 0.2), (6.0, 0.2), (10.0, 0.5)):  # wrong beyond what it says: never used
        used, given, err = _phone_joins(rot, cov, shift_m=0.03, cov_centre_m=0.005)
        assert used == 0, (rot, cov, used)
        out_errs.append(err)
    no_phone_err = out_errs[0]  # the phone left out: the three exact cameras alone
    assert exact_err < no_phone_err
    for rot in (2.0, 3.0):
        used, given, err = _phone_joins(rot, rot, shift_m=0.03, cov_centre_m=0.05)
        assert used == given == 30, (rot, used, given)
        assert exact_err - 1e-4 < err < no_phone_err, (rot, err, exact_err, no_phone_err)
        print(f"{rot} deg off, saying so: {used}/{given} used, {1000 * err:.1f} mm (exact phone "
              f"{1000 * exact_err:.1f}, none {1000 * no_phone_err:.1f})")
