"""The cameras' front/back test of a LiDAR person's facing (freecap_core/camera_facing.py)."""

import numpy as np
import pytest

from freecap_core.camera_facing import (
    CameraFacing,
    CameraFacingConfig,
    camera_facing_llr,
    decide_facing,
    lidar_prior_llr,
)
from freecap_core.errors import FrameError
from freecap_core.frames import CameraEstimate, CameraKeypoints, LidarPersons
from freecap_core.fusion import CameraView
from freecap_core.kinematics import forward_kinematics, heading_orientation
from freecap_core.lidar_pose import FacingConfig, body_facing_xy, front_back_flip, turn_persons_round, vote_llr
from freecap_core.lidar_scan_sim import posed_people
from freecap_core.skeleton import smpl_to_coco, template_offsets
from freecap_core.synthetic.cameras import look_at_batch

K = np.array([[1000.0, 0.0, 960.0], [0.0, 1000.0, 540.0], [0.0, 0.0, 1.0]])


def _person(seed, kind="stand"):
    """One person 8 m out (seeded pose, yaw, height): joints (24, 3) world, its facing (2,), height m."""
    rng = np.random.default_rng(seed)
    j, _, h = posed_people(rng, 1, ground_z_m=-1.6, positions_xy=np.array([[8.0, 1.0]]), kinds=(kind,))
    return j[0], body_facing_xy(j[0]), float(h[0])


def _view(joints, facing, height_m, azimuth_deg, seed, *, seq=0, distance_m=6.0, camera_id="cam0"):
    """A camera ``distance_m`` from the person, ``azimuth_deg`` off their facing (0: in front, 90: at their
    left side), 1.5 m up, looking at the pelvis; its detection of the person: COCO-17 projected with
    1 % of the person's pixel height as noise, the face (nose, eyes) hidden when it faces away (as the
    synthetic detector does). The matcher's estimate: the true pose, one match (track 7, detection 0)."""
    rng = np.random.default_rng(seed)
    a = np.deg2rad(azimuth_deg)
    f3 = np.r_[facing, 0.0]
    left = np.r_[-facing[1], facing[0], 0.0]
    centre = joints[0] + distance_m * (np.cos(a) * f3 + np.sin(a) * left)
    centre[2] = joints[0, 2] + 0.5
    R = look_at_batch(centre[None], joints[0][None])[0]
    t = -R @ centre
    head_rot = np.stack([left, [0.0, 0.0, 1.0], f3], axis=1)  # head frame (left, up, forward) -> world
    coco = smpl_to_coco(joints, head_rot, height_m)
    pc = coco @ R.T + t
    uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    h_px = K[0, 0] * height_m / np.linalg.norm(centre - joints[0])
    uv = uv + rng.normal(0.0, 0.01 * h_px, uv.shape)
    scores = np.full(17, 0.9)
    to_cam = (centre - joints[15]) / np.linalg.norm(centre - joints[15])
    if float(f3 @ to_cam) < -0.25:  # the face turned away from the camera
        uv[0:3], scores[0:3] = np.nan, 0.0
    frame = CameraKeypoints(camera_id, 0.0, seq, (1920, 1080), uv[None], scores[None])
    est = CameraEstimate(camera_id, 0.0, 0.0, seq, np.array([[7, 0]]), np.ones(1), np.zeros(1, np.int64), R, t, K,
                         (1920, 1080))
    return CameraView(frame, est)


def _lidar(joints, seed, *, turned):
    """The LiDAR person (track 7): the truth, turned round when ``turned`` (the model's wrong answer),
    with 4 cm of noise per joint and axis (the model's joint error)."""
    rng = np.random.default_rng(1000 + seed)
    j = front_back_flip(joints) if turned else joints
    j = j + rng.normal(0.0, 0.04, j.shape)
    return LidarPersons("lidar0", 0.0, 0, [7], j[None], np.full((1, 24), 0.8), j[None].mean(1))


def _root_rel_mm(a, b):
    return 1000.0 * float(np.linalg.norm((a - a[0]) - (b - b[0]), axis=-1).mean())


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("azimuth_deg", [30.0, 150.0])  # a camera in front (face seen) or behind (not)
def test_a_lidar_person_facing_backwards_is_refaced_by_a_camera(seed, azimuth_deg):
    # over 4 pose kinds x 7 azimuths x 10 seeds no view gave the wrong sign; from 30 and 150 deg every
    # person was decided, the weakest at |LLR| 7.4 (stand, 30 deg, facing backwards; threshold 4.6)
    joints, facing, h = _person(seed, kind=("stand", "gesture", "crouch")[seed % 3])
    view = _view(joints, facing, h, azimuth_deg, seed)
    wrong = _lidar(joints, seed, turned=True)
    assert float(body_facing_xy(wrong.joints[0]) @ facing) < 0  # the LiDAR faces backwards
    out = CameraFacing().process(wrong, [view])
    (d,) = decide_facing(wrong, [view])
    assert d.verdict == "turned" and d.llr <= -CameraFacingConfig().decide_llr and d.cameras == ("cam0",), d
    assert float(body_facing_xy(out.joints[0]) @ facing) > 0.8
    assert _root_rel_mm(out.joints[0], joints) < 0.5 * _root_rel_mm(wrong.joints[0], joints)
    # the same person faced the right way is kept as it is
    right = _lidar(joints, seed, turned=False)
    (d,) = decide_facing(right, [view])
    assert d.verdict == "kept" and d.llr >= CameraFacingConfig().decide_llr, d
    np.testing.assert_array_equal(CameraFacing().process(right, [view]).joints, right.joints)


def _symmetric_person(seed):
    """Standing straight, arms down in the frontal plane (front/back symmetric), seeded height and yaw."""
    rng = np.random.default_rng(seed)
    theta = np.zeros((1, 24, 3))
    theta[0, 0] = heading_orientation(rng.uniform(-np.pi, np.pi))
    theta[0, 16, 2], theta[0, 17, 2] = -1.3, 1.3  # shoulders: the arms down at the sides
    h = rng.uniform(1.55, 1.9)
    j = forward_kinematics(theta, np.array([[8.0, 1.0, -0.6]]), template_offsets(np.array([h])))[0]
    return j, body_facing_xy(j), h


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("azimuth_deg", [90.0, -90.0])
def test_a_camera_that_sees_only_the_persons_side_says_undecided(seed, azimuth_deg):
    # standing straight, arms down: front and back are alike; from the side both hypotheses project onto
    # nearly the same pixels (the left and right joints one behind the other), the face cosine is 0.
    # Over seeds 0-99 such a view decides 0-3 % of people (always rightly: the perspective of the near and
    # far joints is a weak real cue); seeds 0-5 are all undecided (a failure is a finding)
    joints, facing, h = _symmetric_person(seed)
    view = _view(joints, facing, h, azimuth_deg, seed)
    for turned in (False, True):
        lidar = _lidar(joints, seed, turned=turned)
        (d,) = decide_facing(lidar, [view])
        assert d.verdict == "undecided", d
        out = CameraFacing().process(lidar, [view])
        np.testing.assert_array_equal(out.joints, lidar.joints)  # left as it is


@pytest.mark.parametrize("seed", range(4))
def test_a_side_view_of_bent_knees_does_tell(seed):
    # knees bend forwards: seen from the side, the turned-round body's knees bend the wrong way
    joints, facing, h = _person(seed, kind="crouch")
    view = _view(joints, facing, h, 90.0, seed)
    (d,) = decide_facing(_lidar(joints, seed, turned=True), [view])
    assert d.verdict == "turned" and d.body_llr <= -CameraFacingConfig().decide_llr, d  # the body alone decides


def test_two_cameras_add_their_evidence_and_a_far_view_is_not_used():
    joints, facing, h = _person(3)
    wrong = _lidar(joints, 3, turned=True)
    a = _view(joints, facing, h, 30.0, 3, camera_id="cam0")
    b = _view(joints, facing, h, -140.0, 4, camera_id="cam1")
    (da,), (db,), (both,) = decide_facing(wrong, [a]), decide_facing(wrong, [b]), decide_facing(wrong, [a, b])
    assert both.llr == pytest.approx(da.llr + db.llr) and both.cameras == ("cam0", "cam1")
    late = CameraView(a.frame, CameraEstimate.from_own_arrays(**{**a.estimate.__dict__, "t_lidar": 0.5}))
    (d,) = decide_facing(wrong, [late])
    assert d.verdict == "undecided" and d.llr == 0.0 and d.cameras == ()


def _seen_by(joints, facing, height_m, R, t):
    """The COCO-17 keypoints (17, 2) px of a person (joints (24, 3) world) in the camera R, t (K), without noise."""
    f3 = np.r_[facing, 0.0]
    head_rot = np.stack([np.r_[-facing[1], facing[0], 0.0], [0.0, 0.0, 1.0], f3], axis=1)
    pc = smpl_to_coco(joints, head_rot, height_m) @ R.T + t
    return pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]


def test_one_frames_test_of_many_cameras_and_persons_is_each_cameras_own_summed():
    # three persons (tracks 7, 8, 9), three cameras each matching some of them (one detection unmatched, one
    # person seen by none): each person's evidence is exactly the sum, in camera order, of camera_facing_llr's
    people = [_person(s) for s in (3, 4, 5)]
    joints = np.stack([j + [0.0, 1.8 * k, 0.0] for k, (j, _, _) in enumerate(people)])
    lidar = _lidar(joints[0], 3, turned=True)
    lidar = LidarPersons("lidar0", 0.0, 0, [7, 8, 9, 10], np.concatenate([lidar.joints, joints[1:], joints[1:2] + 5.0]),
                         np.full((4, 24), 0.8), np.zeros((4, 3)))
    views, per_camera = [], []
    for cam, (az, seen) in enumerate(((30.0, (0, 1)), (-140.0, (0, 1, 2)), (170.0, (2,)))):
        base = _view(*people[0], az, cam, camera_id=f"cam{cam}")
        e = base.estimate
        det = np.stack([_seen_by(joints[k], people[k][1], people[k][2], e.R_cam_from_world, e.t_cam_from_world)
                        for k in seen])
        sc = np.full((len(seen), 17), 0.9)
        matches = np.array([[7 + k, i] for i, k in enumerate(seen)][:len(seen) - (cam == 1)])  # cam1: one unmatched
        frame = CameraKeypoints(f"cam{cam}", 0.0, 0, (1920, 1080), det, sc)
        est = CameraEstimate(f"cam{cam}", 0.0, 0.0, 0, matches, np.ones(len(matches)),
                             np.zeros(len(matches), np.int64), e.R_cam_from_world, e.t_cam_from_world, K, (1920, 1080))
        views.append(CameraView(frame, est))
        kp, s = np.full((4, 17, 2), np.nan), np.zeros((4, 17))
        for tid, d in matches:
            kp[tid - 7], s[tid - 7] = det[d], sc[d]
        per_camera.append(camera_facing_llr(lidar.joints, kp, s, e.R_cam_from_world, e.t_cam_from_world, K))
    decisions = decide_facing(lidar, views[::-1])
    for k, d in enumerate(decisions):
        body, face = 0.0, 0.0
        for b, f, _ in per_camera:
            body, face = body + b[k], face + f[k]
        assert (d.body_llr, d.face_llr, d.llr) == (body, face, body + face), (k, d)
    assert decisions[0].verdict == "turned" and decisions[1].cameras == ("cam0", "cam1")
    assert decisions[3].cameras == () and decisions[3].llr == 0.0


def test_a_decided_heading_is_remembered_through_undecided_frames():
    # a camera decides at t = 0; the next frames have no view: the LiDAR's backward answer is still
    # turned round (memory_s), and no longer once the memory has run out
    joints, facing, h = _person(2)
    cf = CameraFacing(CameraFacingConfig(memory_s=1.0))
    wrong = _lidar(joints, 2, turned=True)
    cf.process(wrong, [_view(joints, facing, h, 20.0, 2)])
    later = [LidarPersons("lidar0", t, k + 1, [7], wrong.joints, wrong.confidence, wrong.centroids)
             for k, t in enumerate((0.1, 0.5, 0.9, 1.5))]
    faced = [float(body_facing_xy(cf.process(fr, []).joints[0]) @ facing) > 0 for fr in later]
    assert faced == [True, True, True, False]
    assert cf.stats["turned"] == 1 and cf.stats["turned_by_memory"] == 3


def test_bad_input_gives_a_clear_error():
    with pytest.raises(FrameError, match="keypoints"):
        camera_facing_llr(np.zeros((1, 24, 3)), np.zeros((2, 17, 2)), np.zeros((1, 17)), np.eye(3), np.zeros(3), K)
    with pytest.raises(FrameError, match="label_swap_prob"):
        CameraFacingConfig(label_swap_prob=0.7)


def test_a_detection_of_someone_else_gives_no_evidence():
    # a wrong match: the matched detection is another person's, 1.5 m to the side
    joints, facing, h = _person(4)
    other = joints + np.array([0.0, 1.5, 0.0])
    view = _view(other, facing, h, 30.0, 4)
    (d,) = decide_facing(_lidar(joints, 4, turned=True), [view])
    assert d.body_llr == 0.0 and d.face_llr == 0.0 and d.verdict == "undecided", d


def test_a_person_without_hips_or_shoulders_is_never_turned():
    # a LiDAR source that does not give a hip (NaN) cannot be turned round: no evidence, no memory
    joints, facing, h = _person(5)
    view = _view(joints, facing, h, 30.0, 5)
    cf = CameraFacing()
    cf.process(_lidar(joints, 5, turned=True), [view])  # decided: turned
    j = _lidar(joints, 5, turned=True).joints.copy()
    j[0, 1] = np.nan
    lidar = LidarPersons("lidar0", 0.1, 1, [7], j, np.where(np.isfinite(j[..., 0]), 0.8, 0.0), None)
    out = cf.process(lidar, [view])
    (d,) = cf.last_decisions
    assert d.verdict == "undecided" and d.llr == 0.0
    np.testing.assert_array_equal(out.joints, lidar.joints)


def test_the_fuser_fuses_the_refaced_person():
    from freecap_core.fusion import Fuser

    joints, facing, h = _person(1)
    wrong = _lidar(joints, 1, turned=True)
    fused = Fuser().process(wrong, [_view(joints, facing, h, 30.0, 1)])
    assert float(body_facing_xy(fused.joints[0]) @ facing) > 0.8
    assert _root_rel_mm(fused.joints[0], joints) < 0.5 * _root_rel_mm(wrong.joints[0], joints)


def _matched_at(view, t, match_confidence):
    """The view as seen at LiDAR time t, its one match at ``match_confidence``."""
    e = view.estimate
    est = CameraEstimate.from_own_arrays(**{**e.__dict__, "t_lidar": t, "match_confidence": np.array([match_confidence])})
    return CameraView(view.frame, est)


@pytest.mark.parametrize("seed", range(4))
def test_a_doubtful_view_cannot_turn_a_person_round_nor_a_verdict_later_views_contradict_be_carried(seed):
    # the wrong turn of a fresh development scene (wide train seed 22, track 11, frames 53-62): one far,
    # crowded view of a rightly facing walker, its match at confidence 0.24, gave -4.8 nats; the 1 s memory then
    # turned the next nine frames round although the views since mostly said "as given". Here a view that reads
    # the person turned round (a detection of the body the other way: a wrong match, a wrong left/right read)
    joints, facing, h = _person(seed, kind="gesture")
    lidar = _lidar(joints, seed, turned=False)  # the LiDAR faces the right way
    turned_j = front_back_flip(joints)
    misread = _view(turned_j, body_facing_xy(turned_j), h, 30.0, seed)
    sure = decide_facing(lidar, [_matched_at(misread, 0.0, 1.0)])[0]
    assert sure.verdict == "turned", sure  # believed outright, it would turn the person round
    # a match the matcher doubts weighs by its confidence (a tempered likelihood): it cannot decide alone
    doubtful = decide_facing(lidar, [_matched_at(misread, 0.0, 0.24)])[0]
    assert doubtful.verdict == "undecided" and doubtful.llr == pytest.approx(0.24 * sure.llr), doubtful
    cf = CameraFacing()
    out = cf.process(lidar, [_matched_at(misread, 0.0, 0.24)])
    np.testing.assert_array_equal(out.joints, lidar.joints)
    # a confident wrong verdict is remembered and bridges frames without a view; the views after it (each too
    # weak to decide: a good camera, matched at 0.2) favour the estimate as given, so those frames are left as
    # given, and once their evidence outweighs the verdict the memory is forgotten: the next frame without a
    # view is no longer turned round
    good = _view(joints, facing, h, -60.0, seed + 10, camera_id="cam1")
    cf = CameraFacing()
    assert float(body_facing_xy(cf.process(lidar, [_matched_at(misread, 0.0, 1.0)]).joints[0]) @ facing) < 0
    seen = [False, False] + [True] * 6 + [False]  # a view at LiDAR times 0.2 ... 0.8 s; all within memory_s (1 s)
    evidence, faced = [], []
    for k, with_view in enumerate(seen):
        t = 0.1 * (k + 1)
        fr = LidarPersons("lidar0", t, k + 1, [7], lidar.joints, lidar.confidence, lidar.centroids)
        out = cf.process(fr, [_matched_at(good, t, 0.2)] if with_view else [])
        (d,) = cf.last_decisions
        assert d.verdict == "undecided" and (d.llr > 0) == with_view, d
        evidence.append(d.llr)
        faced.append(float(body_facing_xy(out.joints[0]) @ facing) > 0)
    assert -sure.llr < sum(evidence)  # the views since outweigh the verdict
    assert faced == [False, False] + [True] * 6 + [True]
    assert cf.stats["turned_by_memory"] == 2


def test_a_camera_whose_residuals_exceed_the_models_weighs_less():
    # the matcher's measured re-projection error of a camera says how far its keypoints really lie from the LiDAR
    # joints: no larger than this model predicts, nothing changes; three times larger, its evidence shrinks
    joints, facing, h = _person(1)
    view = _view(joints, facing, h, 30.0, 1)
    wrong = _lidar(joints, 1, turned=True)
    e, fr = view.estimate, view.frame
    args = (wrong.joints, fr.keypoints, fr.scores, e.R_cam_from_world, e.t_cam_from_world, K)
    unknown = camera_facing_llr(*args)[0][0]
    small = camera_facing_llr(*args, reproj_err_px=1.0)[0][0]
    large = camera_facing_llr(*args, reproj_err_px=60.0)[0][0]
    assert unknown == small < -CameraFacingConfig().decide_llr
    assert unknown < large < 0.0


def _turned_by(joints, deg):
    """The body turned by ``deg`` about the vertical through its pelvis (same bone lengths)."""
    a = np.deg2rad(deg)
    d = joints - joints[0]
    out = joints.copy()
    out[:, 0] = joints[0, 0] + np.cos(a) * d[:, 0] - np.sin(a) * d[:, 1]
    out[:, 1] = joints[0, 1] + np.sin(a) * d[:, 0] + np.cos(a) * d[:, 1]
    return out


def test_an_estimate_facing_some_80_deg_off_is_not_turned_round():
    # a LiDAR estimate whose facing is 80 deg off the person's (read side-on; some 4 % of the development rows'
    # estimates are 52-90 deg off): turned round it would be 100 deg off, worse. The normal turn prior (+-3 std =
    # +-52 deg) reaches neither hypothesis' body there, and a view then picks the one whose reach lies nearer,
    # sometimes the turned one; with the facing outliers' share both are weighed where they meet (+-90 deg)
    cams = [(seed, az) for seed in range(8) for az in (0.0, 30.0, 150.0, -60.0)]
    verdicts = {}
    for rho in (0.0, CameraFacingConfig().facing_outlier_share):
        cfg = CameraFacingConfig(facing_outlier_share=rho)
        out = []
        for seed, az in cams:
            joints, facing, h = _person(seed, kind=("stand", "gesture", "crouch")[seed % 3])
            est = _turned_by(joints, 80.0) + np.random.default_rng(1000 + seed).normal(0.0, 0.04, joints.shape)
            lidar = LidarPersons("lidar0", 0.0, 0, [7], est[None], np.full((1, 24), 0.8), est[None].mean(1))
            out.append(decide_facing(lidar, [_view(joints, facing, h, az, seed)], cfg)[0].verdict)
        verdicts[rho] = out
    assert verdicts[0.0].count("turned") >= 3  # the normal prior alone turns some (5 of 32 at 80 deg)
    assert verdicts[CameraFacingConfig().facing_outlier_share].count("turned") == 0
    # the same people's views still decide an estimate facing as given or turned round (180 deg) as before
    for seed, az in cams[::5]:
        joints, facing, h = _person(seed, kind=("stand", "gesture", "crouch")[seed % 3])
        view = _view(joints, facing, h, az, seed)
        for turned in (False, True):
            lidar = _lidar(joints, seed, turned=turned)
            d0, d1 = (decide_facing(lidar, [view], CameraFacingConfig(facing_outlier_share=r))[0]
                      for r in (0.0, CameraFacingConfig().facing_outlier_share))
            assert d1.verdict == d0.verdict == ("turned" if turned else "kept"), (seed, az, turned, d0, d1)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("off_deg", [80.0, -60.0, 100.0])
def test_an_estimate_facing_some_way_off_is_turned_to_the_views(seed, off_deg):
    # the estimate is the person's body turned off_deg about the pelvis (its body pose's global orientation turned):
    # the views' most likely turn of the decided body brings it back (a front/back flip alone cannot: 80 deg off
    # would be 100 deg off turned round); its joints stay its body pose's forward kinematics
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    kind = ("stand", "gesture", "crouch")[seed % 3]
    j, theta, hgt = posed_people(rng, 1, ground_z_m=-1.6, positions_xy=np.array([[8.0, 1.0]]), kinds=(kind,))
    truth, facing, h = j[0], body_facing_xy(j[0]), float(hgt[0])
    off = template_offsets(np.array([h]))
    est_theta = theta.copy()
    est_theta[0, 0] = (Rotation.from_euler("z", [np.deg2rad(off_deg)]) * Rotation.from_rotvec(theta[0, :1])).as_rotvec()
    est = forward_kinematics(est_theta, truth[None, 0], off)[0]
    np.testing.assert_allclose(est[0], truth[0], atol=1e-9)
    lidar = LidarPersons("lidar0", 0.0, 0, [7], est[None], np.full((1, 24), 0.8), est[None].mean(1), est_theta)
    views = [_view(truth, facing, h, az, seed, camera_id=f"cam{k}") for k, az in enumerate((20.0, -110.0))]
    cos_before = float(body_facing_xy(est) @ facing)
    for turn_to_views in (False, True):
        cf = CameraFacing(CameraFacingConfig(turn_to_views=turn_to_views))
        out = cf.process(lidar, views)
        cos_after = float(body_facing_xy(out.joints[0]) @ facing)
        if not turn_to_views:  # a front/back test at most turns it round: the facing as far off as before, or more
            assert cos_after <= cos_before + 1e-9
            continue
        (d,) = cf.last_decisions
        assert d.turn_rad != 0.0 and cf.stats["turned_by_views"] == 1, d
        assert cos_after > np.cos(np.deg2rad(25.0)), (cos_before, cos_after, d)
        assert _root_rel_mm(out.joints[0], truth) < 0.5 * _root_rel_mm(est, truth)
        fk = forward_kinematics(out.body_pose, out.joints[None, 0, 0], off)[0]
        np.testing.assert_allclose(fk, out.joints[0], atol=1e-6)  # joints and body pose turned alike
    # one camera never turns a body by an angle (a turn absorbs part of that camera's pose error)
    (one,) = decide_facing(lidar, views[:1])
    assert one.turn_rad == 0.0, one


def test_a_view_under_a_provisional_clock_offset_faces_no_one():
    # a camera whose clock offset in use (0) contradicts the observed one (0.18 s): its views show another instant,
    # the fusion does not fuse them, and the facing test does not use them either
    import dataclasses

    joints, facing, h = _person(0)
    view = _view(joints, facing, h, 30.0, 0)
    wrong = _lidar(joints, 0, turned=True)
    assert decide_facing(wrong, [view])[0].verdict == "turned"
    late = CameraView(view.frame, dataclasses.replace(view.estimate, clock_offset_s=0.0, clock_residual_s=0.18))
    (d,) = decide_facing(wrong, [late])
    assert d.verdict == "undecided" and d.cameras == () and d.llr == 0.0, d
    np.testing.assert_array_equal(CameraFacing().process(wrong, [late]).joints, wrong.joints)


def _reference_body_llr(J, kp, sc, R, t, Kc, cfg):
    """The body evidence of one (camera, person) pair as the module docstring states it, one hypothesis, label
    order, turn and scale at a time (np.nanmedian, a per-point pinhole projection): the vectorised test's ground
    truth."""
    from freecap_core.skeleton import COCO17_MIRROR, COCO_TO_SMPL_DIRECT

    coco, smpl = COCO_TO_SMPL_DIRECT[:, 0], COCO_TO_SMPL_DIRECT[:, 1]
    yaws = np.linspace(-3.0, 3.0, 13) * cfg.facing_sigma_rad
    log_prior = -0.5 * (yaws / cfg.facing_sigma_rad) ** 2
    log_prior -= np.logaddexp.reduce(log_prior)
    # the facing outliers' share rho, uniform over +-90 deg (9 turns, the two ends at half weight)
    rho = cfg.facing_outlier_share
    w_wide = np.array([0.5] + [1.0] * 7 + [0.5]) / 8.0
    yaws = np.r_[yaws, np.linspace(-0.5 * np.pi, 0.5 * np.pi, 9)]
    log_prior = np.r_[np.log1p(-rho) + log_prior, np.log(rho) + np.log(w_wide)]

    def project(X):
        pc = np.array([R @ x + t for x in X])
        return np.array([[Kc[0, 0] * p[0] / p[2] + Kc[0, 2], Kc[1, 1] * p[1] / p[2] + Kc[1, 2]] for p in pc]), pc[:, 2]

    def turned(X, pelvis, y):
        c, s = np.cos(y), np.sin(y)
        d = X - pelvis
        return np.stack([pelvis[0] + c * d[:, 0] - s * d[:, 1], pelvis[1] + s * d[:, 0] + c * d[:, 1], X[:, 2]], 1)

    hyps = [J, front_back_flip(J)]
    uv0, z0 = project(hyps[0][smpl])
    uv1, _ = project(hyps[1][smpl])
    base = np.isfinite(uv0).all(1) & np.isfinite(uv1).all(1)
    f = 0.5 * (Kc[0, 0] + Kc[1, 1])
    sigma = np.maximum(f / z0 * np.hypot(cfg.joint_sigma_m, cfg.keypoint_sigma_m), cfg.keypoint_floor_px)
    ok = np.isfinite(kp).all(1) & (sc >= cfg.min_score)
    valid0 = ok[coco] & base
    off_m = np.linalg.norm(np.nanmedian(np.where(valid0[:, None], kp[coco] - uv0, np.nan), 0)) * np.median(z0[valid0]) / f
    if valid0.sum() < cfg.min_keypoints or off_m > cfg.max_offset_m:
        return 0.0
    w = np.asarray(cfg.error_scale_weights) / np.sum(cfg.error_scale_weights)
    q = cfg.label_swap_prob
    lp = []
    for X in hyps:
        per_label = []
        for perm, lw in ((np.arange(17), np.log1p(-q)), (COCO17_MIRROR, np.log(q))):
            valid = ok[perm][coco] & base
            obs = kp[perm][coco]
            per_yaw = []
            for y in yaws:
                uv, _ = project(turned(X[smpl], X[0], y))
                res = np.where(valid[:, None], obs - uv, np.nan)
                res = res - np.nanmedian(res, 0)
                d2 = np.where(valid, np.sum(res**2, 1) / sigma**2, 0.0)
                per_yaw.append(np.logaddexp.reduce([
                    (-0.5 * np.minimum(d2 / s**2, cfg.clip_sigmas**2).sum() - 2.0 * valid.sum() * np.log(s))
                    / cfg.keypoint_correlation + np.log(ws) for s, ws in zip(cfg.error_scales, w)]))
            per_label.append(lw + np.logaddexp.reduce(np.array(per_yaw) + log_prior))
        lp.append(np.logaddexp(*per_label))
    return float(lp[0] - lp[1])


@pytest.mark.parametrize("seed", range(4))
def test_the_body_evidence_is_the_documented_likelihood_ratio(seed):
    # the vectorised test (both hypotheses' 13 turns projected at once, all residual sets' medians in one sort)
    # recovers the per-hypothesis, per-turn likelihood of the docstring for people with different sets of
    # keypoints missing (a different median count per person and per label order)
    rng = np.random.default_rng(seed)
    people = [_person(10 * seed + k) for k in range(3)]
    truth = np.stack([j + [0.0, 1.8 * k, 0.0] for k, (j, _, _) in enumerate(people)])
    joints = truth + rng.normal(0.0, 0.04, truth.shape)
    e = _view(*people[0], [30.0, 150.0, -80.0, 100.0][seed], seed).estimate
    kp = np.stack([_seen_by(j, fc, h, e.R_cam_from_world, e.t_cam_from_world)
                   for j, (_, fc, h) in zip(truth, people)])
    kp = kp + rng.normal(0.0, 3.0, kp.shape)
    sc = np.full((3, 17), 0.9)
    sc[1, rng.choice(17, 5, replace=False)] = 0.1  # person 1: five keypoints too weak to use
    kp[2, [5, 11]] = np.nan  # person 2: a shoulder and a hip not detected
    cfg = CameraFacingConfig()
    body, _, _ = camera_facing_llr(joints, kp, sc, e.R_cam_from_world, e.t_cam_from_world, K, cfg)
    ref = [_reference_body_llr(joints[k], kp[k], sc[k], e.R_cam_from_world, e.t_cam_from_world, K, cfg)
           for k in range(3)]
    assert np.any(np.abs(ref) > 0.1)
    np.testing.assert_allclose(body, ref, rtol=1e-9, atol=1e-9)


def _with_evidence(lidar, facing_llr):
    """The LiDAR person with the stage's facing evidence (nats, for the facing as given)."""
    return LidarPersons("lidar0", lidar.t, lidar.seq, lidar.track_ids, lidar.joints, lidar.confidence,
                        lidar.centroids, facing_llr=[facing_llr])


def test_the_lidar_prior_is_the_votes_tempered_and_bounded():
    cfg = CameraFacingConfig()
    L = np.array([-1e4, -30.0, -3.0, 0.0, 3.0, 30.0, 1e4, np.nan])
    prior = lidar_prior_llr(L, cfg)
    np.testing.assert_allclose(prior, -prior[[6, 5, 4, 3, 2, 1, 0, 7]], atol=1e-12)  # odd; NaN: none (0)
    assert prior[3] == 0.0 and prior[7] == 0.0 and np.all(np.diff(prior[:7]) > 0)
    bound = np.log((2.0 - cfg.lidar_outlier_share) / cfg.lidar_outlier_share)
    assert np.all(np.abs(prior) <= bound + 1e-12) and prior[6] == pytest.approx(bound)
    # small evidence: the votes' LLR divided by their correlation (a tempered likelihood)
    assert float(lidar_prior_llr(0.1, cfg)) == pytest.approx(0.1 / cfg.lidar_vote_correlation * (1 - cfg.lidar_outlier_share),
                                                             rel=1e-2)
    with pytest.raises(FrameError, match="lidar_vote_correlation"):
        CameraFacingConfig(lidar_vote_correlation=0.5)
    with pytest.raises(FrameError, match="lidar_outlier_share"):
        CameraFacingConfig(lidar_outlier_share=0.0)


@pytest.mark.parametrize("seed", range(4))
def test_a_decided_lidar_facing_is_kept_against_one_weak_wrong_view_and_a_strong_view_overturns_a_wrong_one(seed):
    # the LiDAR's evidence is the prior: ten agreeing votes of the stage (a decided facing, 7.3 nats; FacingConfig
    # step 4), tempered and bounded, weigh about one weak view
    cfg = CameraFacingConfig()
    L = vote_llr(10, 0, FacingConfig())
    assert L >= FacingConfig().decide_llr
    prior = float(lidar_prior_llr(L, cfg))
    assert 0.0 < prior < cfg.decide_llr  # the prior alone decides nothing
    joints, facing, h = _person(seed, kind="gesture")
    right = _lidar(joints, seed, turned=False)  # the LiDAR faces the right way
    turned_j = front_back_flip(joints)
    misread = _view(turned_j, body_facing_xy(turned_j), h, 30.0, seed)  # a view that reads the person turned round
    sure = decide_facing(right, [_matched_at(misread, 0.0, 1.0)])[0]
    # one weak wrong view: its match doubted so that alone it would just turn the person round
    conf = (cfg.decide_llr + 0.5 * prior) / -sure.llr
    assert 0.0 < conf < 1.0, sure
    weak = _matched_at(misread, 0.0, conf)
    (alone,) = decide_facing(right, [weak])
    assert alone.verdict == "turned" and alone.prior_llr == 0.0, alone
    out = CameraFacing().process(right, [weak])
    assert float(body_facing_xy(out.joints[0]) @ facing) < 0  # without the LiDAR's evidence: turned, wrongly
    with_prior = _with_evidence(right, L)
    (d,) = decide_facing(with_prior, [weak])
    assert d.verdict == "undecided" and d.llr == pytest.approx(alone.llr) and d.prior_llr == pytest.approx(prior), d
    out = CameraFacing().process(with_prior, [weak])
    np.testing.assert_array_equal(out.joints, right.joints)  # kept as the LiDAR decided
    # a wrong decided LiDAR facing and a strong view (matched for sure, seen from 30 deg): overturned
    wrong = _with_evidence(_lidar(joints, seed, turned=True), L)
    good = _view(joints, facing, h, 30.0, seed)
    (d,) = decide_facing(wrong, [good])
    assert d.verdict == "turned" and d.prior_llr == pytest.approx(prior) and d.log_odds <= -cfg.decide_llr, d
    cf = CameraFacing()
    out = cf.process(wrong, [good])
    assert float(body_facing_xy(out.joints[0]) @ facing) > 0.8 and cf.stats["turned"] == 1
    assert out.facing_llr[0] == pytest.approx(-L)  # turned round: the evidence given was for the other facing
    # and the prior alone, with no view, decides nothing, even one past the threshold: the LiDAR stage's own
    # decision stands
    (d,) = decide_facing(_with_evidence(right, -1e3), [], CameraFacingConfig(lidar_outlier_share=1e-3))
    assert d.verdict == "undecided" and d.cameras == () and d.prior_llr < -cfg.decide_llr


def test_turning_a_person_round_negates_its_facing_evidence():
    joints, _, _ = _person(2)
    two = LidarPersons("lidar0", 0.0, 0, [7, 8], np.stack([joints, joints + [0.0, 2.0, 0.0]]), np.full((2, 24), 0.8),
                       None, facing_llr=[3.0, np.nan])
    out = turn_persons_round(two, np.array([True, True]))
    np.testing.assert_array_equal(out.facing_llr, [-3.0, np.nan])
    assert turn_persons_round(_lidar(joints, 2, turned=False), np.array([True])).facing_llr is None


def _at(lidar, t, seq, facing_llr):
    """The same LiDAR person at time ``t`` s, frame ``seq``, with the stage's facing evidence (nats; None: none)."""
    return LidarPersons("lidar0", t, seq, lidar.track_ids, lidar.joints, lidar.confidence, lidar.centroids,
                        facing_llr=None if facing_llr is None else [facing_llr])


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("facing_llr", [None, 40.0])
def test_a_turned_person_stays_turned_through_a_frame_without_a_view(seed, facing_llr):
    # the LiDAR faces backwards and (facing_llr 40) is sure of it: the prior at its bound, 5.29 nats for the wrong
    # facing. A view matched so that its evidence is -10 nats turns the person round (posterior -4.71 with that
    # prior, threshold 4.6); the next frame, the same LiDAR answer and no view, is turned round by the memory:
    # the memory holds the views' 10 nats, which outweigh the frame's prior (5.29), not the posterior's 4.71
    # (which would hold the prior once and be weighed against it again)
    cfg = CameraFacingConfig()
    joints, facing, h = _person(seed, kind="gesture")
    wrong = _at(_lidar(joints, seed, turned=True), 0.0, 0, facing_llr)
    good = _view(joints, facing, h, 30.0, seed)
    sure = decide_facing(wrong, [_matched_at(good, 0.0, 1.0)])[0]
    assert sure.llr < -10.0, sure
    view = _matched_at(good, 0.0, 10.0 / -sure.llr)
    cf = CameraFacing()
    out = cf.process(wrong, [view])
    (d,) = cf.last_decisions
    prior = 0.0 if facing_llr is None else float(lidar_prior_llr(facing_llr, cfg))
    assert d.llr == pytest.approx(-10.0) and d.prior_llr == pytest.approx(prior) and d.verdict == "turned", d
    if facing_llr is not None:
        assert prior == pytest.approx(5.29, abs=0.01) and d.log_odds == pytest.approx(-4.71, abs=0.01)
    assert float(body_facing_xy(out.joints[0]) @ facing) > 0.8
    out = cf.process(_at(wrong, 0.1, 1, facing_llr), [])
    (d,) = cf.last_decisions
    assert d.verdict == "undecided" and d.cameras == (), d
    assert float(body_facing_xy(out.joints[0]) @ facing) > 0.8  # still turned round: by the memory
    assert cf.stats["turned"] == 1 and cf.stats["turned_by_memory"] == 1


def test_the_memory_is_forgotten_once_the_lidars_evidence_outweighs_the_views():
    # the views' -3 nats and the stage's doubt (facing_llr -4: prior -2.77) turn the person round; the memory holds
    # the views' 3 nats. The next frame a weak view agrees with the LiDAR's answer (+1 nats) and so does the stage
    # (facing_llr +4: prior +2.77): undecided (3.77 < 4.6), and the front's posterior, 3 - 1 - 2.77, is below 0:
    # not turned, and forgotten, so the frame after, with no evidence at all, is left as given too
    cfg = CameraFacingConfig()
    joints, facing, h = _person(3, kind="gesture")
    wrong = _lidar(joints, 3, turned=True)
    good = _view(joints, facing, h, 30.0, 3)
    sure = decide_facing(wrong, [_matched_at(good, 0.0, 1.0)])[0]
    cf = CameraFacing()
    out = cf.process(_at(wrong, 0.0, 0, -4.0), [_matched_at(good, 0.0, 3.0 / -sure.llr)])
    (d,) = cf.last_decisions
    assert d.verdict == "turned" and d.llr == pytest.approx(-3.0) and d.prior_llr == pytest.approx(-2.77, abs=0.01), d
    faced = [float(body_facing_xy(out.joints[0]) @ facing) > 0]
    # a view that reads the estimate as given (the turned-round person seen as it is), weighed to +1 nats
    misread = _view(front_back_flip(joints), body_facing_xy(front_back_flip(joints)), h, 30.0, 3)
    as_given = decide_facing(_at(wrong, 0.1, 1, None), [_matched_at(misread, 0.1, 1.0)])[0]
    assert as_given.llr > 1.0, as_given
    out = cf.process(_at(wrong, 0.1, 1, 4.0), [_matched_at(misread, 0.1, 1.0 / as_given.llr)])
    (d,) = cf.last_decisions
    assert d.verdict == "undecided" and d.llr == pytest.approx(1.0) and d.log_odds < cfg.decide_llr, d
    faced.append(float(body_facing_xy(out.joints[0]) @ facing) > 0)
    faced.append(float(body_facing_xy(cf.process(_at(wrong, 0.2, 2, None), []).joints[0]) @ facing) > 0)
    assert faced == [True, False, False]
    assert cf.stats["turned"] == 1 and cf.stats["turned_by_memory"] == 0


def _turned_estimate_scene(seed: int, off_deg: float):
    """One person 8 m out, the LiDAR's estimate turned ``off_deg`` about the vertical from the truth, two cameras
    (azimuths 20 and -110 deg) that see the truth. -> (truth (24, 3), truth's facing (2,), LidarPersons, views)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    j, theta, hgt = posed_people(rng, 1, ground_z_m=-1.6, positions_xy=np.array([[8.0, 1.0]]),
                                 kinds=(("stand", "gesture", "crouch")[seed % 3],))
    truth, facing, h = j[0], body_facing_xy(j[0]), float(hgt[0])
    et = theta.copy()
    et[0, 0] = (Rotation.from_euler("z", [np.deg2rad(off_deg)]) * Rotation.from_rotvec(theta[0, :1])).as_rotvec()
    est = forward_kinematics(et, truth[None, 0], template_offsets(np.array([h])))[0]
    lidar = LidarPersons("lidar0", 0.0, 0, [7], est[None], np.full((1, 24), 0.8), est[None].mean(1), et)
    views = [_view(truth, facing, h, az, seed, camera_id=f"cam{k}") for k, az in enumerate((20.0, -110.0))]
    return truth, facing, lidar, views


def test_the_memory_keeps_the_heading_of_the_body_as_turned_by_the_views_and_re_faces_from_it():
    # an estimate 80 deg off, kept and turned by the views: the memory must hold the output's heading, so a later
    # frame the LiDAR turned round (no camera) is re-faced; before (the pre-turn heading, 90 deg from the output)
    # the memory saw it side-on and left it facing away
    truth, facing, lidar, views = _turned_estimate_scene(0, 80.0)
    cf = CameraFacing()
    out = cf.process(lidar, views)
    assert cf.last_decisions[0].turn_rad != 0.0 and body_facing_xy(out.joints[0]) @ facing > 0.9
    back = turn_persons_round(LidarPersons("lidar0", 0.1, 1, [7], truth[None], np.full((1, 24), 0.8),
                                           truth[None].mean(1)), np.array([True]))
    o2 = cf.process(back, [])
    assert cf.stats["turned_by_memory"] == 1 and body_facing_xy(o2.joints[0]) @ facing > 0.9


def test_a_camera_with_face_evidence_only_is_not_the_second_camera_a_views_turn_needs():
    import dataclasses

    for seed in range(3):
        for off in (80.0, -60.0, 100.0):
            _, _, lidar, views = _turned_estimate_scene(seed, off)
            v = views[1]
            sc = np.array(v.frame.scores, float)
            sc[:, 7:] = 0.0  # head and shoulders only: face evidence, too few body keypoints
            face_only = CameraView(dataclasses.replace(v.frame, scores=sc), v.estimate)
            (one,) = decide_facing(lidar, [views[0]])
            (two,) = decide_facing(lidar, [views[0], face_only])
            assert one.turn_rad == 0.0 and two.turn_rad == 0.0, (seed, off, two.cameras, two.turn_rad)
            (both,) = decide_facing(lidar, views)  # both cameras' bodies: the turn is allowed (and found)
            assert both.cameras == ("cam0", "cam1")
