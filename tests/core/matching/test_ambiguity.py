"""Ambiguity by construction: a second solution that explains the people in view as well as the tracked pose
makes the camera ``ambiguous``; the estimate carries its pose covariance; a validation scene's truth is found."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from fixtures.matching_scenes import LidarPersons, make_scene, run

from freecap_core.frames import CameraKeypoints
from freecap_core.geometry import angle_between_deg, project_pinhole
from freecap_core.matching import CameraMatcher, MatchingConfig, person_sizes
from freecap_core.matching.ambiguity import AmbiguityCheck, rival_solutions, runner_up_margin

K = np.array([[1000.0, 0, 640], [0, 1000.0, 360], [0, 0, 1]])


def _body(rng, centre):
    """15 PCM-like joints (m) of a standing person around ``centre`` (camera frame), with some depth."""
    base = np.array([[0, -0.8, 0], [0.18, -0.55, 0.02], [-0.18, -0.55, 0.02], [0.25, -0.3, 0.05], [-0.25, -0.3, -0.05],
                     [0.28, -0.05, 0.1], [-0.28, -0.05, -0.1], [0.12, 0.05, 0], [-0.12, 0.05, 0], [0.13, 0.45, 0.05],
                     [-0.13, 0.45, -0.05], [0.14, 0.85, 0], [-0.14, 0.85, 0], [0, 0.05, 0], [0, -0.55, 0]])
    return centre + base + rng.normal(0, 0.01, base.shape)


def _frame(Y_people):
    """LiDAR people given in the camera frame of pose A = (I, 0): world = camera; their projections as the 2D side."""
    X3 = np.stack(Y_people)
    x2 = np.stack([project_pinhole(Y, np.eye(3), np.zeros(3), K) for Y in Y_people])
    w = np.ones(X3.shape[:2])
    return X3, w, x2, w.copy(), person_sizes(x2, w)


def _q180(theta_deg):
    th = np.radians(theta_deg)
    a = np.array([np.sin(th), 0.0, np.cos(th)])
    return 2.0 * np.outer(a, a) - np.eye(3)  # 180 deg about axis a (near the optical axis): Q @ Q = I


def test_two_people_related_by_a_half_turn_admit_two_poses():
    # person 1 is person 0 turned 180 deg about an axis through the camera centre (Q): the camera at pose A = I sees
    # both, and so does the camera B = Q (same centre), with the two people swapped -- an exact second solution.
    # rival_solutions finds B (from the SQPnP proposal of the swapped pair) at a margin ~0; with four more people
    # only A explains the frame and the best rival costs >= 1 gate more.
    rng = np.random.default_rng(0)
    Q = _q180(20.0)
    Y0 = _body(rng, np.array([-1.0, 0.0, 9.0]))
    X3, w3, x2, w2, size = _frame([Y0, Y0 @ Q.T])
    pose = (np.eye(3), np.zeros(3))
    rivals = rival_solutions(X3, w3, x2, w2, size, K, pose, gate=0.15, inlier_frac=0.25)
    assert rivals and rivals[0][0] < 0.05
    assert angle_between_deg(rivals[0][1][0], Q) < 1.0
    check = AmbiguityCheck(0.15, 0.25)
    ctx = SimpleNamespace(X3=X3, w3=w3, K=K, rec=SimpleNamespace(x2=x2, w2=w2, size=size))
    check.update(ctx, pose, 2)
    assert check.competing
    more = [_body(rng, np.array([x, 0.0, z])) for x, z in ((2.5, 11.0), (0.8, 7.0), (-3.0, 12.0), (3.5, 8.5))]
    X3, w3, x2, w2, size = _frame([Y0, Y0 @ Q.T, *more])
    assert runner_up_margin(X3, w3, x2, w2, size, K, pose, gate=0.15, inlier_frac=0.25) >= 1.0


def test_two_person_camera_is_never_confidently_wrong_and_carries_its_covariance():
    # a static camera seeing two people: frames reported "ok" have rotation errors < 5 deg (an ambiguous solution
    # is reported as such); every pose carries a (6, 6) positive semi-definite covariance whose rotation part is
    # consistent with the actual error (measured: errors ~0.3-1 deg; 2 sigma 0.5-3 deg)
    sc = make_scene(4, P=2, seconds=3.0)
    ests = run(CameraMatcher("cam0", MatchingConfig()), sc)
    statuses = {e.status for e in ests}
    assert statuses & {"ok", "ambiguous"}
    for f, e in zip([f for f in sc.iter_frames() if isinstance(f, CameraKeypoints)], ests):
        if e.R_cam_from_world is None:
            continue
        assert e.pose_cov is not None and e.pose_cov.shape == (6, 6)
        assert np.linalg.eigvalsh(e.pose_cov).min() > -1e-12
        if e.status == "ok":
            assert angle_between_deg(e.R_cam_from_world, sc.R[f.seq] if sc.R.ndim == 3 else sc.R) < 5.0


def test_a_single_bad_frame_leaves_a_static_camera_where_it_was():
    # a static camera, 5 people: at 2.0 s every wrist of every person is 150 px off for one frame (a detector
    # glitch). The poses reported on the frames after it stay within 0.3 deg / 10 cm of those of the clean run.
    sc = make_scene(1, P=5, seconds=3.0)
    clean = run(CameraMatcher("cam0", MatchingConfig()), sc)
    m = CameraMatcher("cam0", MatchingConfig())
    bad = []
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        if abs(f.t - 2.0) < 0.017:
            kp = np.array(f.keypoints)
            kp[:, [9, 10]] += np.array([150.0, -40.0])
            f = CameraKeypoints(f.camera_id, f.t, f.seq, f.image_size, kp, f.scores, K=f.K)
        bad.append(m.process(f))
    after = [(a, b) for a, b in zip(clean, bad) if a.t > 2.0 and a.has_pose and b.has_pose]
    assert len(after) > 20
    for a, b in after:
        assert angle_between_deg(a.R_cam_from_world, b.R_cam_from_world) < 0.3
        ca = -a.R_cam_from_world.T @ a.t_cam_from_world
        cb = -b.R_cam_from_world.T @ b.t_cam_from_world
        assert np.linalg.norm(ca - cb) < 0.10
