"""PoseFilter: the centre state's covariance and its smoothing of a hand-held camera."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from freecap_core.matching import FilterConfig, PoseFilter


def test_pose_filter_centre_state():
    # the centre-state filter: its covariance is the (rvec, tvec) covariance propagated to (rvec, centre) (checked
    # against finite differences); a hand-held camera (centre fixed, 1 deg rotation shake at 5 Hz) measured with
    # 5 cm / 0.3 deg noise comes out with its centre averaged over frames -- far below the per-frame noise --
    # while the rotation still follows the shake
    from freecap_core.geometry import opencv_rvec_to_matrix

    f = PoseFilter(FilterConfig(accel_rot=2.0, accel_trans=0.5, adaptive_min=0.1))
    rng = np.random.default_rng(0)
    for _ in range(3):
        z = np.r_[rng.normal(0, 1, 3), rng.normal(0, 5, 3)]
        A = rng.normal(size=(6, 6))
        S = A @ A.T
        zs, Ss = f.to_state(z, S)
        r, t = z[:3], z[3:]
        c = -opencv_rvec_to_matrix(r).T @ t
        assert np.allclose(zs[3:], c)
        J = np.zeros((6, 6))
        J[:3, :3] = np.eye(3)
        J[3:, 3:] = -opencv_rvec_to_matrix(r).T
        for k in range(3):
            rp, rm = r.copy(), r.copy()
            rp[k] += 1e-6
            rm[k] -= 1e-6
            J[3:, k] = (opencv_rvec_to_matrix(rm).T @ t - opencv_rvec_to_matrix(rp).T @ t) / 2e-6
        assert np.allclose(Ss, J @ S @ J.T, rtol=1e-5, atol=1e-6)
        assert np.allclose(f.pose_vector(zs), z)
    centre = np.array([2.0, -8.0, 1.5])
    base = Rotation.from_euler("xyz", [95.0, 0.0, 10.0], degrees=True)
    S = np.diag([np.radians(0.3) ** 2] * 3 + [0.05 ** 2] * 3)

    def run_filter(filt, seed):
        g = np.random.default_rng(seed)
        c_err, r_err, r_shake = [], [], []
        for k, tt in enumerate(np.arange(120) / 30.0):
            shake = Rotation.from_rotvec(np.radians(1.0) * np.sin(2 * np.pi * 5 * tt) * np.array([1.0, 0.0, 0.0]))
            R = (shake * base).as_matrix()
            rv = Rotation.from_matrix(R).as_rotvec() + g.normal(0, np.radians(0.3), 3)
            Rm = opencv_rvec_to_matrix(rv)
            z = np.r_[rv, -Rm @ (centre + g.normal(0, 0.05, 3))]
            Jt = np.zeros((6, 6))  # the measurement covariance in (rvec, tvec) whose centre part is 5 cm per axis
            Jt[:3, :3] = np.eye(3)
            Jt[3:, 3:] = -Rm
            Sz = Jt @ S @ Jt.T
            if k == 0:
                filt.init(tt, z, Sz)
                continue
            out = filt.update(tt, z, Sz)
            Rf = opencv_rvec_to_matrix(out[:3])
            if k >= 30:
                c_err.append(np.linalg.norm(-Rf.T @ out[3:] - centre))
                r_err.append(np.degrees(Rotation.from_matrix(Rf @ R.T).magnitude()))
                r_shake.append(np.degrees(Rotation.from_matrix(R @ base.as_matrix().T).magnitude()))
        return np.median(c_err), np.median(r_err), np.median(r_shake)

    for seed in range(3):
        c_new, r_new, shake = run_filter(PoseFilter(FilterConfig(accel_rot=2.0, accel_trans=0.5, adaptive_min=0.1)),
                                         seed)
        # per-frame centre noise: 5 cm per axis (~8.7 cm in norm); an (rvec, tvec) state, which the shake
        # couples into tvec, averaged it to 6-7 cm (seeds 0-2), the centre state to < 5 cm
        assert c_new < 0.05
        assert r_new < 0.6 * shake  # the rotation still follows the 1 deg shake


def _moving_measurements(seed, n=150, fps=30.0, outliers=(), jerk_at=None):
    """A camera moving at 0.8 m/s with a 6 deg/s pan, measured with 5 cm / 0.3 deg noise per axis at ``fps``:
    -> list of (t, z (rvec, tvec), Sz (6, 6), true centre, true R). Frames in ``outliers`` are measured 1.5 m and
    15 deg off (a frame of bad wrists, a wrong match); from frame ``jerk_at`` on the camera sits 1 m further
    along x (a real jerk)."""
    from freecap_core.geometry import opencv_rvec_to_matrix

    g = np.random.default_rng(seed)
    base = Rotation.from_euler("xyz", [95.0, 0.0, 10.0], degrees=True)
    S = np.diag([np.radians(0.3) ** 2] * 3 + [0.05 ** 2] * 3)
    out = []
    for k in range(n):
        tt = k / fps
        R = (Rotation.from_euler("z", 6.0 * tt, degrees=True) * base).as_matrix()
        c = np.array([2.0 + 0.8 * tt, -8.0, 1.5]) + (np.array([1.0, 0, 0]) if jerk_at is not None and k >= jerk_at
                                                       else 0.0)
        rv = Rotation.from_matrix(R).as_rotvec() + g.normal(0, np.radians(0.3), 3)
        cm = c + g.normal(0, 0.05, 3)
        if k in outliers:
            rv = rv + np.radians(15.0) * np.array([0.0, 0.0, 1.0])
            cm = cm + np.array([1.5, 0.0, 0.0])
        Rm = opencv_rvec_to_matrix(rv)
        Jt = np.zeros((6, 6))
        Jt[:3, :3] = np.eye(3)
        Jt[3:, 3:] = -Rm
        out.append((tt, np.r_[rv, -Rm @ cm], Jt @ S @ Jt.T, c, R))
    return out


def _errors(filt, meas):
    from freecap_core.geometry import opencv_rvec_to_matrix

    c_err, r_err = [], []
    for k, (tt, z, Sz, c, R) in enumerate(meas):
        if k == 0:
            filt.init(tt, z, Sz)
            out = z
        else:
            out = filt.update(tt, z, Sz)
        Rf = opencv_rvec_to_matrix(out[:3])
        c_err.append(np.linalg.norm(-Rf.T @ out[3:] - c))
        r_err.append(np.degrees(Rotation.from_matrix(Rf @ R.T).magnitude()))
    return np.array(c_err), np.array(r_err)


def test_pose_filter_smooths_a_moving_camera_and_never_follows_a_bad_frame():
    # A moving camera (0.8 m/s, 6 deg/s pan) with a bad frame every 25 frames (1.5 m / 15 deg off): the constant-
    # velocity filter recovers the truth below the per-frame noise (8.7 cm, 0.5 deg in norm) and no bad frame moves
    # it. Measured, seeds 0-2: centre median 3.1-3.7 cm, worst frame after 1 s 7.4-9.2 cm, rotation median
    # 0.36-0.39 deg, worst 0.9-1.1 deg (the same without bad frames: 2.9-3.7 cm, 0.34-0.37 deg). The filter before
    # issue 18's step 5 jumped onto every bad frame: worst 1.55-1.65 m and 13.6-13.8 deg.
    bad = set(range(30, 150, 25))
    for seed in range(3):
        c_err, r_err = _errors(PoseFilter(FilterConfig()), _moving_measurements(seed, outliers=bad))
        assert np.median(c_err[30:]) < 0.05 and np.median(r_err[30:]) < 0.45
        assert c_err[30:].max() < 0.15 and r_err[30:].max() < 1.5  # the bad frames included
    # a real jerk (the camera sits 1 m further from frame 60 on) is followed once three frames agree on it (frames
    # 62-63, measured), by one restart on their constant-velocity fit
    for seed in range(3):
        f = PoseFilter(FilterConfig())
        c_err, _ = _errors(f, _moving_measurements(seed, jerk_at=60))
        assert f.resets == 1 and c_err[64:].max() < 0.2
        assert c_err[60] > 0.8  # the first frame of the jerk is not followed (it could be a bad frame)


def _two_people_trial(seed: int, frames: int = 60):
    """A static camera 7 m from two people (15 joints each), fitted every frame (LM from the truth, covariance
    2 x residual variance x (J^T J)^-1 as the tracker's) to keypoints whose error is mostly each person's own,
    drifting slowly over frames (AR(1), rho 0.98, 3 px) plus 1 px white noise; the fits feed a PoseFilter ->
    (the filter, the true R world->camera)."""
    from freecap_core.camera import CameraPose
    from freecap_core.geometry import opencv_matrix_to_rvec, project_pinhole
    from freecap_core.pnp import pose_jacobian, refine_lm

    rng = np.random.default_rng(seed)
    K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])
    cam = CameraPose.look_at([0.0, 0.0, 1.5], [7.0, 0.0, 1.0])
    R, t = cam.R_cam_from_world, cam.t_cam_from_world
    body = np.stack([rng.uniform(-0.25, 0.25, 15), rng.uniform(-0.25, 0.25, 15), np.linspace(0.1, 1.7, 15)], 1)
    X = np.concatenate([body + [7.0, -1.0, 0.0], body + [7.5, 1.2, 0.0]])
    person_err = rng.normal(0, 3.0, (2, 15, 2))
    f = PoseFilter(FilterConfig())
    for k in range(frames):
        person_err = 0.98 * person_err + np.sqrt(1 - 0.98 ** 2) * rng.normal(0, 3.0, (2, 15, 2))
        x = project_pinhole(X, R, t, K) + person_err.reshape(30, 2) + rng.normal(0, 1.0, (30, 2))
        Rf, tf = refine_lm(X, x, K, R, t, iterations=10)
        var = float(np.mean((project_pinhole(X, Rf, tf, K) - x) ** 2))
        J = pose_jacobian(X, Rf, tf, K)
        S = 2.0 * var * np.linalg.inv(J.T @ J)
        z = np.concatenate([opencv_matrix_to_rvec(Rf), tf])
        if k == 0:
            f.init(k / 30, z, S, Rf)
        else:
            f.update(k / 30, z, S, R=Rf)
    return f, R


def test_pose_covariance_honest_under_correlated_keypoint_errors():
    # two people whose keypoint errors persist over frames: the filter's own P counts every frame as independent
    # information and its 2 sigma covers the true rotation error in few trials; honest_cov (effective independent
    # frames from the measurements' scatter and autocorrelation, the unseen part common to all) covers it in ~95 %
    # of trials without being vacuous (its 2 sigma a few times the typical error, not tens of degrees)
    from freecap_core.geometry import angle_between_deg
    from freecap_core.matching import rotation_sigma_deg

    trials = 20
    err, two_sigma_raw, two_sigma = np.zeros(trials), np.zeros(trials), np.zeros(trials)
    for seed in range(trials):
        f, R_true = _two_people_trial(seed)
        err[seed] = angle_between_deg(f.pose()[0], R_true)
        two_sigma_raw[seed] = 2 * rotation_sigma_deg(f.P)
        two_sigma[seed] = 2 * rotation_sigma_deg(f.honest_cov())
    print(f"rotation error within 2 sigma: filter P {(err <= two_sigma_raw).sum()}/{trials}, "
          f"honest_cov {(err <= two_sigma).sum()}/{trials}")
    assert (err <= two_sigma).sum() >= 0.9 * trials
    assert (err <= two_sigma_raw).sum() <= 0.5 * trials
    assert np.median(two_sigma) < 4 * np.median(err)


def test_one_body_measurements_never_move_the_pose_far_alone_or_in_a_run():
    # The same real 1 m jerk at frame 60 measured twice: from many people's pairs the filter follows it from its
    # third frame (a run of consistent rejected measurements); measured from ONE body (``one_body``: a detection can
    # be wrong as a whole, e.g. two people merged into one), every surprising measurement is rejected and counted, no
    # run builds up, and the pose coasts on the prediction until its own covariance, grown while coasting, takes the
    # measurements in as ordinary Kalman updates (~20 frames here, 0.7 s): never on one frame's say.
    meas = _moving_measurements(0, n=90, jerk_at=60)
    for one_body in (False, True):
        filt = PoseFilter(FilterConfig())
        c_err = []
        for k, (tt, z, Sz, c, _) in enumerate(meas):
            if k == 0:
                filt.init(tt, z, Sz)
                continue
            out = filt.update(tt, z, Sz, one_body=one_body and k >= 60)
            c_err.append(np.linalg.norm(-Rotation.from_rotvec(out[:3]).as_matrix().T @ out[3:] - c))
        after = np.array(c_err[62:])  # from the jerk's third frame on (c_err[k - 1] is frame k)
        if one_body:
            assert filt.resets == 0 and filt.rejected >= 20  # 23 of the 30
            assert after[:12].min() > 0.8  # coasting: still at the old place, ~1 m from the truth
        else:
            assert filt.resets >= 1 and np.median(after) < 0.1


def test_a_coasting_velocity_decays_and_one_body_never_teaches_it():
    # The process model is an integrated Ornstein-Uhlenbeck velocity (FilterConfig.velocity_tau_s): over a frame
    # (dt << tau) it is the constant-velocity model; coasting, a velocity v carries the pose at most tau v and the
    # pose variance grows linearly. A one-body measurement updates the pose only: the velocity stays the prediction's.
    z0 = np.array([0.1, -0.2, 0.3, 0.5, 1.0, 8.0])
    S0 = np.diag([1e-4] * 3 + [1e-2] * 3)
    cv, ou = PoseFilter(FilterConfig(velocity_tau_s=0.0)), PoseFilter(FilterConfig(velocity_tau_s=1.0))
    for f in (cv, ou):
        f.init(0.0, z0, S0)
        f.x[6] = 0.5  # 0.5 rad/s about x, as if learnt
    # one 60 fps frame: the two models agree (the decay over 1/60 s is 1.7 %)
    (x_cv, P_cv), (x_ou, P_ou) = cv.predict(1 / 60), ou.predict(1 / 60)
    assert np.allclose(x_cv[:6], x_ou[:6], atol=1e-4) and abs(x_ou[6] / x_cv[6] - 1) < 0.02
    assert np.allclose(P_cv, P_ou, rtol=0.05)
    # coasting 3 s: constant velocity runs on 1.5 rad; the decaying one stops short of tau v = 0.5 rad
    (x_cv, P_cv), (x_ou, P_ou) = cv.predict(3.0), ou.predict(3.0)
    assert abs(x_cv[0] - z0[0] - 1.5) < 1e-9
    assert abs(x_ou[0] - z0[0] - 0.5 * (1 - np.exp(-3.0))) < 1e-9 and abs(x_ou[6] - 0.5 * np.exp(-3.0)) < 1e-9
    assert P_ou[0, 0] < 0.2 * P_cv[0, 0]
    # a one-body measurement 2 deg off in rotation, taken in: the pose moves towards it, the velocity does not
    for one_body in (False, True):
        f = PoseFilter(FilterConfig())
        f.init(0.0, z0, S0)
        v_pred = f.predict(1 / 30)[0][6:].copy()
        z = z0.copy()
        z[0] += np.radians(2.0)
        f.update(1 / 30, z, S0, one_body=one_body)
        assert f.x[0] - z0[0] > np.radians(0.5)
        if one_body:
            assert np.array_equal(f.x[6:], v_pred) and np.all(np.linalg.eigvalsh(f.P) > -1e-12)
        else:
            assert abs(f.x[6] - v_pred[0]) > 0.1  # a many-people measurement teaches the velocity (~0.7 rad/s)


def test_honest_cov_is_the_same_for_the_same_state_and_follows_every_update():
    # the reported covariance is asked twice per tracked frame (before its update, by the scale evidence, and after
    # it, by the estimate): for an unchanged state it must equal a fresh computation, be the caller's own copy, and
    # change with every measurement taken in, rejected, or a restart
    from freecap_core.geometry import opencv_rvec_to_matrix

    rng = np.random.default_rng(3)
    S = np.diag([np.radians(0.3) ** 2] * 3 + [0.05 ** 2] * 3)
    R0 = Rotation.from_euler("xyz", [95.0, 0.0, 10.0], degrees=True).as_matrix()
    z0 = np.r_[Rotation.from_matrix(R0).as_rotvec(), -R0 @ np.array([2.0, -8.0, 1.5])]

    def fresh(f):  # the same state, its covariance computed without any memo
        g = PoseFilter(FilterConfig())
        g.__dict__.update({k: v for k, v in f.__dict__.items() if k != "_honest_memo"})
        g._honest_memo = None
        return g._honest_cov()

    f = PoseFilter(FilterConfig())
    f.init(0.0, z0, S)
    last = None
    for k in range(1, 40):
        t = k / 30.0
        z = z0 + np.r_[rng.normal(0, np.radians(0.3), 3), rng.normal(0, 0.05, 3)]
        if k == 25:
            z = z + np.r_[0.0, 0.0, 0.0, 3.0, 0.0, 0.0]  # an implausible jump: rejected, the prediction stands
        f.update(t, z, S, R=opencv_rvec_to_matrix(z[:3]))
        a = f.honest_cov()
        a[0, 0] = -1.0  # the caller's copy: the next answer must not see it
        b = f.honest_cov()
        assert b[0, 0] > 0 and np.array_equal(b, fresh(f))
        assert last is None or not np.array_equal(b, last)  # every update (taken or rejected) moves P
        last = b
    f.reset()
    assert f.honest_cov() is None
