"""Ambiguity by construction: a second solution that explains the people in view as well as the tracked pose
makes the camera ``ambiguous``; the estimate carries its pose covariance; a validation scene's truth is found."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from fixtures.matching_scenes import LidarPersons, make_scene, people_joints, run

from freecap_core.camera import CameraPose
from freecap_core.frames import CameraKeypoints
from freecap_core.geometry import angle_between_deg, project_pinhole
from freecap_core.matching import CameraMatcher, MatchingConfig, person_sizes
from freecap_core.matching.ambiguity import (
    CHECK_EVERY,
    EVIDENCE_CHECKS,
    FLIP_Z,
    RIVAL_CALLS,
    AmbiguityCheck,
    FlipEvidence,
    flip_check_frames,
    flip_hypotheses,
    rival_search_units,
    rival_solutions,
    runner_up_margin,
)
from freecap_core.matching.optmatch import FIT_STEP_UNITS
from freecap_core.skeleton import SMPL_JOINT_INDEX, smpl_to_coco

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


def test_a_rival_search_sliced_by_counted_work_finds_the_rivals_of_the_unsliced_one():
    # the half-turn pair of the test above among 6 more LiDAR people the camera does not see (8 x 2 pairs propose):
    # the rival search spread over the calls to the next check spans them (the flip check's call left out), never
    # does more than its share (its bound over RIVAL_CALLS calls) plus its last step (an LM fit, FIT_STEP_UNITS),
    # ends before the next check, and with the rivals of the search run in one call (the same poses, bit for bit)
    rng = np.random.default_rng(0)
    Q = _q180(20.0)
    Y0 = _body(rng, np.array([-1.0, 0.0, 9.0]))
    X3, w3, x2, w2, size = _frame([Y0, Y0 @ Q.T])
    unseen = np.stack([_body(rng, np.array([x, 0.0, z])) for x, z in ((4.0, 12.0), (-5.0, 10.0), (6.0, 14.0),
                                                                     (-6.5, 13.0), (5.0, 8.0), (-4.5, 15.0))])
    X3, w3 = np.concatenate([X3, unseen]), np.ones((8, 15))
    ctx = SimpleNamespace(X3=X3, w3=w3, K=K, rec=SimpleNamespace(x2=x2, w2=w2, size=size))
    pose = (np.eye(3), np.zeros(3))
    whole = AmbiguityCheck(0.15, 0.25)
    whole.update(ctx, pose, 2)  # unsliced: the check's search ends in its call
    assert not whole.searching and whole.rivals
    sliced = AmbiguityCheck(0.15, 0.25)
    share = -(-rival_search_units(w3, w2) // RIVAL_CALLS)
    spent = []
    for _ in range(RIVAL_CALLS + 1):  # the check's call, the calls to the next check
        sliced.update(ctx, pose, 2, units=100)
        spent.append(sliced.spent)
        if not sliced.searching:
            break
    assert not sliced.searching and len(spent) > 3  # it spanned calls and ended before the next check
    assert 0 in spent  # the flip check's call
    assert max(spent) <= share + FIT_STEP_UNITS - 1
    assert sum(spent) <= rival_search_units(w3, w2)
    assert len(sliced.rivals) == len(whole.rivals)
    for (a, age_a), (b, age_b) in zip(sliced.rivals, whole.rivals):
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and age_a == age_b
    assert sliced.competing


def test_no_call_s_counted_search_work_passes_the_budget_while_a_rival_search_runs():
    # a moving camera sees 3 of 12 LiDAR people: every check searches rivals over 12 x 3 pairs (~60 units). The
    # search is spread over the calls between checks: each call's counted search work (search_units_last: the
    # rival search's with any other search's) stays within search.steps_per_frame plus one step, and the rival
    # search takes its share of a call (~22 units here), not a whole search; counts only, no clock
    from freecap_core.matching.optmatch import SCORE_CHUNK, score_step_units

    cfg = MatchingConfig()
    budget = cfg.search.steps_per_frame
    sc = make_scene(3, P=12, seconds=1.5, moving=True, visible=[0, 1, 2])
    # the search's bound with every joint seen (~66 units: 36 proposals, 37 poses scored, 8 fits), a third a call
    share = -(-rival_search_units(np.ones((12, 15)), np.ones((3, 15))) // RIVAL_CALLS)
    m = CameraMatcher("cam0", cfg)
    rival_calls = spanning = 0
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        m.process(f)
        units = m.state.search_units_last
        assert units <= budget + score_step_units(SCORE_CHUNK, 12, 3)
        if m.ambiguity.spent:
            rival_calls += 1
            spanning += m.ambiguity.searching
            assert m.ambiguity.spent <= units  # counted with the call's search work
            assert m.ambiguity.spent <= share + FIT_STEP_UNITS - 1  # its share of the calls to the next check
    assert rival_calls >= 10 and spanning >= 5  # searches ran, and spanned calls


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


def test_a_static_camera_whose_two_people_admit_a_mirrored_pose_reports_ambiguous_never_ok():
    # two people standing still, the second the first turned 180 deg about an axis through the camera centre (20 deg
    # off the optical axis): the true camera and the camera turned by that half-turn (~150 deg away) see the same
    # picture with the two people swapped, in every frame. The matcher cannot know which camera it is: once it holds
    # a pose, every frame carries status "ambiguous" (never "ok"), whichever of the two poses it holds, and the
    # match confidences stay below 0.5.
    rng = np.random.default_rng(3)
    c = np.array([0.0, -9.0, 0.2])
    J, h = people_joints(rng, 1, np.zeros(1), area=(0.0, 0.0), spread=0.5, symmetric=True)
    A = J[0, 0] + np.array([-1.2, 0.0, 0.0])  # (24, 3) world, standing 9 m in front of the camera
    pose = CameraPose.look_at(c, A.mean(0) + np.array([1.2, 0.0, 0.0]))
    R, t = pose.R_cam_from_world, pose.t_cam_from_world
    Qw = R.T @ _q180(20.0) @ R  # the half-turn in the world, about an axis through the camera centre
    B = c + (A - c) @ Qw.T
    people = np.stack([A, B])
    W, H = 1280, 720
    Kc = np.array([[1100.0, 0, W / 2], [0, 1100.0, H / 2], [0, 0, 1]])
    m = CameraMatcher("cam0", MatchingConfig())
    statuses, conf = [], []
    for k in range(90):  # 3 s at 30 fps, the LiDAR at 10 Hz
        tk = k / 30.0
        if k % 3 == 0:
            jn = people + rng.normal(0, 0.01, people.shape)
            m.add_lidar(LidarPersons("lidar0", tk, k // 3, np.array([0, 1]), jn, np.ones((2, 24)), jn.mean(1)))
        pc = smpl_to_coco(people, height_m=np.repeat(h, 2)) @ R.T + t
        uv = pc[..., :2] / pc[..., 2:3] * 1100.0 + Kc[:2, 2] + rng.normal(0, 1.0, pc.shape[:2] + (2,))
        est = m.process(CameraKeypoints("cam0", tk + 0.01, k, (W, H), uv, np.full((2, 17), 0.9), K=Kc))
        if est.R_cam_from_world is not None and tk > 0.5:
            statuses.append(est.status)
            conf.extend(est.match_confidence.tolist())
    assert len(statuses) > 30  # it holds a pose
    assert "ok" not in statuses and statuses.count("ambiguous") >= 0.9 * len(statuses)
    assert max(conf, default=0.0) < 0.5


# --------------------------------------------------------------------------- the flip hypotheses
def _pcm_person(x, y, *, flat=True):
    """15 PCM joints (m, world, z up) of a person standing at (x, y) facing -y (their left at +x): left-right
    symmetric; ``flat``: every joint in the plane y = const (arms down), else one leg forward and the arms out."""
    lat = np.array([0.1, -0.1, 0.1, -0.1, 0.1, -0.1, 0.2, -0.2, 0.25, -0.25, 0.27, -0.27, 0.0, 0.0, 0.0])
    up = np.array([0.9, 0.9, 0.5, 0.5, 0.08, 0.08, 1.45, 1.45, 1.15, 1.15, 0.9, 0.9, 0.9, 1.45, 1.65])
    dep = np.zeros(15) if flat else np.array([0, 0, -0.3, 0.2, -0.45, 0.35, 0, 0, -0.3, 0.25, -0.45, 0.35, 0, 0, 0])
    return np.stack([x + lat, y + dep, up], axis=1)


def _camera_frames(people, pose, rng, n, noise_px=1.0):
    """``n`` frames of the people seen by ``pose`` with K: (X3, w3, x2, w2, size) each, keypoints with Gaussian noise."""
    X3 = np.stack(people)
    w = np.ones(X3.shape[:2])
    out = []
    for _ in range(n):
        x2 = np.stack([project_pinhole(X, *pose, K) for X in X3]) + rng.normal(0, noise_px, X3.shape[:2] + (2,))
        out.append((X3 + rng.normal(0, 0.005, X3.shape), w, x2, w.copy(), person_sizes(x2, w)))
    return out


def _look_at(centre, target):
    p = CameraPose.look_at(np.asarray(centre, float), np.asarray(target, float))
    return p.R_cam_from_world, p.t_cam_from_world


def test_two_people_in_a_plane_leave_the_turned_camera_undecided_until_a_third_tells_them_apart():
    # two flat, left-right symmetric people side by side, the camera 8 m in front on their axis of symmetry: the
    # camera turned 180 deg about their vertical (behind them, every body seen left-right swapped, the two swapped)
    # sees exactly the same picture. The paired test stays within +-FLIP_Z (99 %): undecided (the matcher says
    # "ambiguous"), and the reason is the "turned" hypothesis. A third person 2 m nearer and off to one side breaks
    # the symmetry: the test passes FLIP_Z for the tracked (true) pose and nothing is taken.
    rng = np.random.default_rng(7)
    truth = _look_at([0.0, -8.0, 1.2], [0.0, 0.0, 1.0])
    two = [_pcm_person(-0.8, 0.0), _pcm_person(0.8, 0.0)]
    ev = FlipEvidence(inlier_frac=0.25)
    for X3, w3, x2, w2, size in _camera_frames(two, truth, rng, EVIDENCE_CHECKS):
        ev.check(X3, w3, x2, w2, size, K, truth)
        assert ev.take is None
    assert ev.undecided
    assert abs(ev.z("turned")) <= FLIP_Z
    three = [*two, _pcm_person(2.0, -2.0, flat=False)]
    for X3, w3, x2, w2, size in _camera_frames(three, truth, rng, EVIDENCE_CHECKS):
        ev.check(X3, w3, x2, w2, size, K, truth)
        assert ev.take is None
    assert not ev.undecided
    assert ev.z("turned") > FLIP_Z


def test_a_camera_locked_on_the_turned_pose_takes_the_better_explained_flip():
    # the tracked pose is the true camera turned 180 deg about the people's vertical (what a real two-person video
    # locked onto): three people at different depths explain the true pose clearly better, so within a few checks the
    # paired test passes -FLIP_Z and ``take`` holds the flip, refitted to within 1 deg / 10 cm of the truth.
    rng = np.random.default_rng(8)
    truth = _look_at([1.0, -8.0, 1.2], [0.0, 0.0, 1.0])
    people = [_pcm_person(-0.8, 0.0, flat=False), _pcm_person(0.8, 1.0, flat=False), _pcm_person(2.0, -2.0)]
    X3 = np.stack(people)
    turned = dict(flip_hypotheses(truth, X3, np.ones(X3.shape[:2])))["turned"]
    assert angle_between_deg(turned.R, truth[0]) > 170.0
    ev = FlipEvidence(inlier_frac=0.25)
    taken = None
    for X3, w3, x2, w2, size in _camera_frames(people, truth, rng, EVIDENCE_CHECKS):
        ev.check(X3, w3, x2, w2, size, K, turned)
        if ev.take is not None:
            taken = ev.take
            break
    assert taken is not None and taken[0] == "turned"
    R, t = taken[1]
    assert angle_between_deg(R, truth[0]) < 1.0
    assert np.linalg.norm(-R.T @ t + truth[0].T @ truth[1]) < 0.10


def _facing_minus_y(J):
    """A rest-pose person J (24, 3) turned about the vertical through its pelvis so that its left hip is at +x (facing
    -y), its pelvis moved to x = y = 0."""
    lat = J[SMPL_JOINT_INDEX["left_hip"]] - J[SMPL_JOINT_INDEX["right_hip"]]
    a = -np.arctan2(lat[1], lat[0])
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return (J - J[0]) @ Rz.T + J[0] * np.array([0.0, 0.0, 1.0])


def test_a_mirror_symmetric_pair_is_ambiguous_until_a_third_person_tells_the_poses_apart():
    # two copies of one flat (cardboard), left-right symmetric person side by side, the camera 8 m in front on their
    # axis of symmetry, K given: the camera turned 180 deg about their vertical sees the same picture (both people
    # swapped and seen from behind). For the first 3 s every posed frame says "ambiguous" -- never "ok" -- and the
    # reason is the flip: the "turned" hypothesis is undecided. At 3 s a third person steps in 2.5 m nearer and to
    # the side: within about a second the paired test tells the poses apart, the camera says "ok" on the true pose
    # (< 1 deg) and stays so. Measured: undecided |Z| <= 1.1 in phase one, "ok" from 0.7 s after the third person.
    rng = np.random.default_rng(5)
    J, h = people_joints(rng, 2, np.zeros(1), area=(0.0, 0.0), spread=0.0, symmetric=True)
    flat = _facing_minus_y(J[0, 0])
    flat[:, 1] = 0.0
    third = _facing_minus_y(J[0, 1]) + np.array([2.2, -2.5, 0.0])
    pair = [flat + np.array([-0.8, 0.0, 0.0]), flat + np.array([0.8, 0.0, 0.0])]
    heights = np.array([h[0], h[0], h[1]])
    cam = CameraPose.look_at(np.array([0.0, -8.0, flat[0, 2] + 0.3]), (pair[0].mean(0) + pair[1].mean(0)) / 2)
    R, t = cam.R_cam_from_world, cam.t_cam_from_world
    W, H = 1280, 720
    Kc = np.array([[1100.0, 0, W / 2], [0, 1100.0, H / 2], [0, 0, 1]])
    m = CameraMatcher("cam0", MatchingConfig())
    phase1, phase2 = [], []
    for k in range(165):  # 5.5 s at 30 fps, the LiDAR at 10 Hz
        tk = k / 30.0
        people = np.stack(pair + ([third] if tk >= 3.0 else []))
        if k % 3 == 0:
            jn = people + rng.normal(0, 0.005, people.shape)
            m.add_lidar(LidarPersons("lidar0", tk, k // 3, np.arange(len(people)), jn, np.ones(people.shape[:2]),
                                     jn.mean(1)))
        pc = smpl_to_coco(people, height_m=heights[:len(people)]) @ R.T + t
        uv = pc[..., :2] / pc[..., 2:3] * 1100.0 + Kc[:2, 2] + rng.normal(0, 1.0, pc.shape[:2] + (2,))
        est = m.process(CameraKeypoints("cam0", tk + 0.01, k, (W, H), uv, np.full((len(people), 17), 0.9), K=Kc))
        if est.R_cam_from_world is None:
            continue
        (phase1 if tk < 3.0 else phase2).append((tk, est.status, angle_between_deg(est.R_cam_from_world, R)))
        if 2.5 < tk < 3.0:  # the reason, just before the third person comes
            assert m.ambiguity.flips.undecided and "turned" in m.ambiguity.flips.evidence
    assert len(phase1) > 60
    assert all(status == "ambiguous" for _, status, _ in phase1)
    late = [(status, err) for tk, status, err in phase2 if tk >= 4.5]
    assert late and all(status == "ok" and err < 1.0 for status, err in late)
    assert m.ambiguity.flips.z("turned") > FLIP_Z


def test_a_pose_moved_onto_a_flip_without_evidence_is_undecided_not_ok():
    # a track decided by three people at different depths; the matcher then moves its pose onto a flip that no check
    # has evidence for (e.g. one the last check dismissed): nothing is known about the new pose's own flips, so it is
    # undecided (the matcher says "ambiguous") until a check scores it, never "ok" on no evidence
    rng = np.random.default_rng(9)
    truth = _look_at([0.0, -8.0, 1.2], [0.0, 0.0, 1.0])
    three = [_pcm_person(-0.8, 0.0), _pcm_person(0.8, 0.0), _pcm_person(2.0, -2.0, flat=False)]
    ev = FlipEvidence(inlier_frac=0.25)
    for X3, w3, x2, w2, size in _camera_frames(three, truth, rng, EVIDENCE_CHECKS):
        ev.check(X3, w3, x2, w2, size, K, truth)
    assert not ev.undecided
    ev.taken("a flip without evidence", count=False)
    assert ev.undecided and not ev.evidence
    for X3, w3, x2, w2, size in _camera_frames(three, truth, rng, EVIDENCE_CHECKS):
        ev.check(X3, w3, x2, w2, size, K, truth)
    assert not ev.undecided


def test_a_flip_frame_scores_a_pose_at_any_sigma_from_its_errors_computed_once():
    # a check scores the same pose at two noise sigmas (its own noise, then the refit's): the joint errors are the
    # pose's and the frame's only -- kept per pose, read-only, and a fit at any sigma equals that of a fresh frame
    from freecap_core.matching.ambiguity import FlipFrame, RobustFit

    rng = np.random.default_rng(5)
    pose = _look_at([0.0, 8.0, 1.5], [0.0, 0.0, 1.0])
    people = [_pcm_person(-0.8, 0.0, flat=False), _pcm_person(0.9, 0.3, flat=False)]
    X3, w3, x2, w2, size = _camera_frames(people, pose, rng, 1)[0]
    fr = FlipFrame(X3, w3, x2, w2, size, K)
    e = fr.joint_errors(*pose)
    assert e is fr.joint_errors(*pose) and not e.flags.writeable and e.shape == (2, 2, 2, 15)
    assert np.all(e[0][np.arange(2), np.arange(2)] < 5.0)  # each person as detected within a few px of its own
    for sigma in (1.0, 2.5):
        a, b = RobustFit(fr, pose, sigma), RobustFit(FlipFrame(X3, w3, x2, w2, size, K), pose, sigma)
        assert a.E == b.E and np.array_equal(a.det_cost, b.det_cost) and a.median_px == b.median_px
        assert np.array_equal(a.rows, [0, 1]) and np.array_equal(a.cols, [0, 1]) and not a.swapped.any()
    moved = (pose[0].copy(), pose[1] + np.array([0.3, 0.0, 0.0]))  # another pose: its own errors
    assert not np.array_equal(fr.joint_errors(*moved), e)


def test_flip_checks_are_spaced_in_camera_time():
    # CHECK_EVERY frames of a 30 fps camera; a slower camera checks its flips every frame its rate allows
    assert flip_check_frames(None) == CHECK_EVERY and flip_check_frames(1 / 30) == CHECK_EVERY
    assert flip_check_frames(1 / 60) == CHECK_EVERY  # a faster camera keeps the frame cadence
    assert flip_check_frames(1 / 25) == 4 and flip_check_frames(0.1) == 2
    assert flip_check_frames(0.2) == 1 and flip_check_frames(1.0) == 1


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_5_fps_camera_with_a_clock_offset_is_ok_within_8_frames_and_matches_the_truth(seed):
    # 5 people, a camera at 5 fps whose clock is 0.15 s behind the 10 Hz LiDAR's, K given: its first "ok" estimate
    # (acquired, flips told apart) within its first 8 frames. The flip evidence counted per 30 fps frames made it
    # wait 3 checks x 5 frames: first ok at frame 16 / 7 / 12 / 8 (seeds 0-3); per camera time 7 / 6 / 7 / 8
    sc = make_scene(seed, P=5, seconds=4.0, fps=5.0, offset=0.15)
    first_ok, wrong, right, people, n = None, 0, 0, 0, 0
    ests = run(CameraMatcher("cam0", MatchingConfig()), sc)
    again = run(CameraMatcher("cam0", MatchingConfig()), sc)  # deterministic: counted work, the frames' own stamps
    assert [(e.status, e.matches.tolist()) for e in ests] == [(e.status, e.matches.tolist()) for e in again]
    for f, est in zip(sc.camera, ests):
        n += 1
        if first_ok is None and est.status == "ok":
            first_ok = n
            assert angle_between_deg(est.R_cam_from_world, sc.R[f.seq]) < 5.0  # not a wrong pose (the bench: > 5 deg)
        if first_ok is not None:
            pid = sc.det_person[f.seq]
            wrong += sum(int(pid[d] != lid) for lid, d in est.matches)
            right += sum(int(pid[d] == lid) for lid, d in est.matches)
            people += int((pid >= 0).sum())
    assert first_ok is not None and first_ok <= 8, first_ok
    assert wrong == 0 and right >= 0.9 * people, (wrong, right, people)  # from its first ok on
