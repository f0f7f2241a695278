"""The fixed-lag smoother over fused joints (freecap_core.fusion_smoother) and the fuser's per-frame evidence.

Ground truth is recovered, not just changed: a joint whose evidence is 0.5 m off for two frames
(an occluded limb in a swing) comes back near its true path from the frames on both sides, a
well-observed joint is left where its evidence puts it, and a knee that the LiDAR drops for
20 frames of a walk stays near the truth through the whole offline pipeline.
"""

from dataclasses import replace

import numpy as np
import pytest

from freecap_core.errors import FrameError
from freecap_core.frames import FusedPersons, LidarPersons
from freecap_core.fusion import Fuser, FusionConfig
from freecap_core.fusion_smoother import FixedLagSmoother, FrameEvidence, smooth_window
from freecap_core.pipeline import PipelineConfig, run_offline
from freecap_core.skeleton import SMPL_JOINT_INDEX
from freecap_core.synthetic import PersonSpec, SceneConfig, build_scene

HZ = 10.0


def swing(t):
    """A foot-like path (m): 0.4 m amplitude swing at 1.5 Hz on top of a 1.2 m/s walk."""
    t = np.asarray(t, float)
    return np.stack([1.2 * t, 0.4 * np.sin(2 * np.pi * 1.5 * t), 0.1 + 0.05 * np.cos(2 * np.pi * 1.5 * t)], -1)


def fused_frame(f, x, conf=1.0):
    X = np.tile(np.asarray(x, float), (1, 24, 1))
    return FusedPersons(f / HZ, f, np.array([3]), X, np.full((1, 24), conf), np.full((1, 23), 0.3))


def test_two_occluded_frames_are_recovered_from_both_sides():
    rng = np.random.default_rng(0)
    F = 20
    truth = swing(np.arange(F) / HZ)
    sig = np.full(F, 0.03)
    sig[[8, 9]] = 0.25  # occluded: weak evidence, and it is off
    z = truth + rng.normal(0, 0.03, truth.shape)
    z[8] += [0.0, 0.45, 0.2]
    z[9] += [0.0, 0.35, -0.2]
    sm = FixedLagSmoother(lag_frames=2, history_frames=2)
    out = []
    for f in range(F):
        cov = np.tile(np.eye(3) * sig[f] ** 2, (1, 24, 1, 1))
        ev = FrameEvidence(np.tile(z[f], (1, 24, 1)), cov)
        released = sm.push(fused_frame(f, z[f]), ev)
        assert len(released) == (1 if f >= 2 else 0)  # lag 2: frame f - 2 comes out
        out += released
    out += sm.flush()
    assert [fr.seq for fr in out] == list(range(F))
    y = np.array([fr.joints[0, 0] for fr in out])
    err = np.linalg.norm(y - truth, axis=-1)
    raw = np.linalg.norm(z - truth, axis=-1)
    assert raw[8] > 0.45 and raw[9] > 0.35
    assert err[8] < 0.2 and err[9] < 0.2, err[[8, 9]]  # measured 0.07, 0.06
    well = np.setdiff1d(np.arange(F), [7, 8, 9, 10])
    assert np.max(np.linalg.norm(y[well] - z[well], axis=-1)) < 0.02  # well observed: left nearly where it was


def walk(t):
    """A hand-like path (m): a 1.2 m/s walk with a 0.15 m sway at 0.8 Hz (about 4 m/s^2 at most)."""
    t = np.asarray(t, float)
    return np.stack([1.2 * t, 0.15 * np.sin(2 * np.pi * 0.8 * t), 1.0 + 0.05 * np.cos(2 * np.pi * 0.8 * t)], -1)


def smooth_one_person(sm, z, sig, present):
    """Push one person's readings ``z`` (F, 3) m with isotropic sigma ``sig`` (F,) m through ``sm``, frames
    where ``present`` is False holding nobody; returns {seq: the smoothed first joint} of the frames with the
    person."""
    out = []
    for f in range(len(z)):
        if present[f]:
            fr = fused_frame(f, z[f])
            ev = FrameEvidence(fr.joints, np.tile(np.eye(3) * sig[f] ** 2, (1, 24, 1, 1)))
        else:  # nobody in this frame
            fr = FusedPersons(f / HZ, f, np.zeros(0, np.int64), np.zeros((0, 24, 3)), np.zeros((0, 24)),
                              np.zeros((0, 23)), ())
            ev = FrameEvidence(np.zeros((0, 24, 3)), np.zeros((0, 24, 3, 3)))
        out += sm.push(fr, ev)
    out += sm.flush()
    return {fr.seq: fr.joints[0, 0] for fr in out if len(fr.person_ids)}


def test_a_track_missing_every_other_frame_still_gets_a_window():
    """A LiDAR model that loses an occluded person every other frame: the person's frames are 0.2 s apart, well
    within the gap a track survives (0.5 s), so the window steps over the frames it is missing from. An occluded
    frame read 0.5 m off comes back from the frames on both sides (with the window stopping at the first missing
    frame it had no window at all and stayed 0.5 m off)."""
    rng = np.random.default_rng(2)
    F = 21
    truth = walk(np.arange(F) / HZ)
    present = np.arange(F) % 2 == 0
    sig = np.full(F, 0.03)
    sig[10] = 0.25
    z = truth + rng.normal(0, 0.03, truth.shape)
    z[10] += [0.0, 0.4, 0.25]
    sm = FixedLagSmoother(lag_frames=2, history_frames=2)
    y = smooth_one_person(sm, z, sig, present)
    assert sorted(y) == list(range(0, F, 2))
    assert np.linalg.norm(z[10] - truth[10]) > 0.4
    # 0.04-0.09 m over seeds 0-9 (raw 0.42-0.49 m); 0.49 m here when the window stopped at a missing frame
    assert np.linalg.norm(y[10] - truth[10]) < 0.2, y[10] - truth[10]
    assert sm.frames_smoothed == F // 2  # every frame of the person but its first (a window of 2)


def test_a_track_back_after_a_short_gap_keeps_its_history():
    """A walking person missing for 0.3 s (a gap the track survives) whose first two frames back are occluded
    and read 0.4 m off the same way (the LiDAR model's errors are correlated): the window reaches back to the
    person's own frames before the gap (the last released frames, in which it is missing, are not its
    history), so those frames are carried from both sides, not extrapolated back from the one after them."""
    rng = np.random.default_rng(4)
    F = 24
    truth = walk(np.arange(F) / HZ)
    present = np.ones(F, bool)
    present[[9, 10, 11]] = False
    sig = np.full(F, 0.03)
    sig[[12, 13]] = 0.25
    z = truth + rng.normal(0, 0.03, truth.shape)
    z[[12, 13]] += [0.0, 0.3, 0.25]
    sm = FixedLagSmoother(lag_frames=2, history_frames=2)
    y = smooth_one_person(sm, z, sig, present)
    for f in (12, 13):  # 0.04-0.10 m over seeds 0-9 (raw 0.33-0.43 m); 0.32 m at frame 12 with no history
        assert np.linalg.norm(z[f] - truth[f]) > 0.3
        assert np.linalg.norm(y[f] - truth[f]) < 0.2, (f, y[f] - truth[f])


def test_smooth_window_bridges_a_frame_with_no_evidence_on_uneven_times():
    t = np.array([0.0, 0.1, 0.25, 0.3, 0.4])  # uneven spacing (a late frame)
    x = np.array([0.3, -1.0, 0.2]) + t[:, None] * np.array([1.5, -0.5, 0.2])  # constant velocity: no acceleration
    cov = np.tile(np.eye(3) * 1e-4, (5, 1, 1, 1))
    cov[2] = np.eye(3) * 1e6  # no evidence at all in the middle: the motion prior alone places it
    z = x[:, None, :].copy()
    z[2] += 3.0
    y = smooth_window(t, z, cov, 30.0)
    assert np.abs(y[2, 0] - x[2]).max() < 1e-3
    assert np.abs(y[[0, 1, 3, 4], 0] - x[[0, 1, 3, 4]]).max() < 1e-3


def test_tracks_are_windowed_separately_and_bad_input_is_refused():
    sm = FixedLagSmoother(lag_frames=1, history_frames=1)
    with pytest.raises(FrameError):
        sm.push(fused_frame(0, [0, 0, 0]), FrameEvidence(np.zeros((2, 24, 3)), np.zeros((2, 24, 3, 3))))
    with pytest.raises(FrameError):
        FixedLagSmoother(lag_frames=0)
    # person 3 then person 4 alone: nobody has a window of 3, so nothing moves
    a = fused_frame(0, [0, 0, 0])
    b = replace(fused_frame(1, [5, 0, 0]), person_ids=np.array([4]))
    cov = np.tile(np.eye(3) * 1e-2, (1, 24, 1, 1))
    out = sm.push(a, FrameEvidence(a.joints, cov)) + sm.push(b, FrameEvidence(b.joints, cov)) + sm.flush()
    assert [fr.seq for fr in out] == [0, 1]
    assert np.array_equal(out[1].joints, b.joints) and sm.frames_smoothed == 0


def test_fuser_evidence_without_temporal_prior_is_the_fused_frame():
    """First frame of a track (no temporal term): the evidence is the fused skeleton, and a well-observed
    joint's covariance is about the LiDAR's own variance at its confidence (links only tighten it)."""
    rng = np.random.default_rng(1)
    from freecap_core.skeleton import template_joints
    X = template_joints(1.7)[None] + [4.0, 0.0, 0.0]
    L = X + rng.normal(0, 0.02, X.shape)
    fuser = Fuser(FusionConfig(report_evidence=True))
    fused = fuser.process(LidarPersons("lidar0", 0.0, 0, [1], L, np.full((1, 24), 0.96), L.mean(1)), [])
    ev = fuser.last_evidence
    assert ev.joints.shape == (1, 24, 3) and ev.cov.shape == (1, 24, 3, 3)
    assert np.abs(ev.joints - fused.joints).max() < 0.02
    var = np.trace(ev.cov[0], axis1=-2, axis2=-1) / 3
    assert np.all(var > 0) and np.all(var <= 0.045**2 * 1.05)


def test_a_knee_dropped_for_20_frames_stays_near_the_truth():
    """A walk, LiDAR only, the left knee NaN for 2 s (20 frames) and the left ankle occluded (confidence
    0.15) in two of them: through the offline pipeline (fuser + smoother + solver) the knee stays within
    0.15 m of the truth (measured 0.14 m) and the ankle within 0.25 m (measured 0.11 m)."""
    cfg = SceneConfig(name="walk1", people=[PersonSpec("walk", height_m=1.75, start_xy_m=(5.0, 0.0))],
                      area_center_m=(6.0, 0.0), area_size_m=(4.0, 4.0), cameras=[])
    scene = build_scene(cfg, seed=3, seconds=4.0)
    gt = scene.ground_truth
    knee, ankle = SMPL_JOINT_INDEX["left_knee"], SMPL_JOINT_INDEX["left_ankle"]
    dropped = range(10, 30)
    frames = []
    for fr in scene.iter_frames():
        if isinstance(fr, LidarPersons) and fr.seq in dropped and fr.num_persons:
            J, c = fr.joints.copy(), fr.confidence.copy()
            J[:, knee] = np.nan
            if fr.seq in (18, 19):
                c[:, ankle] = 0.15
            fr = replace(fr, joints=J, confidence=c)
        frames.append(fr)
    res = run_offline(frames, config=PipelineConfig(cameras=()))
    assert len(res.fused) == len(gt.lidar_t)
    err_knee, err_ankle = [], []
    for fr in res.fused:
        if fr.seq in dropped and len(fr.person_ids):
            err_knee.append(np.linalg.norm(fr.joints[0, knee] - gt.joints[fr.seq, 0, knee]))
            err_ankle.append(np.linalg.norm(fr.joints[0, ankle] - gt.joints[fr.seq, 0, ankle]))
    assert len(err_knee) == len(dropped)
    assert max(err_knee) < 0.15, max(err_knee)
    assert max(err_ankle) < 0.25, max(err_ankle)


def _smooth_track(z, sig, **smoother_kw):
    """Push one person's joint-0 track z (F, 3) m with per-frame evidence std sig (F,) m through a
    FixedLagSmoother (lag 2; world-frame priors: every joint carries the same track) and return the released
    left-wrist positions (F, 3)."""
    sm = FixedLagSmoother(lag_frames=2, history_frames=2, **{"parent_relative": False, **smoother_kw})
    out = []
    for f in range(len(z)):
        cov = np.tile(np.eye(3) * sig[f] ** 2, (1, 24, 1, 1))
        out += sm.push(fused_frame(f, z[f]), FrameEvidence(np.tile(z[f], (1, 24, 1)), cov))
    out += sm.flush()
    return np.array([fr.joints[0, SMPL_JOINT_INDEX["left_wrist"]] for fr in out])


def test_robust_accel_prior_holds_an_occluded_drift_and_follows_a_seen_fast_swing():
    """An idle wrist read 0.5 m off for three occluded frames (the stand-in's correlated error: a drift
    and back) is held near its slow true path; a wrist that the evidence sees moving 1 m in a frame
    (a punch: 100 m/s^2) is followed. Over 10 seeded draws of the seen frames' noise."""
    F = 24
    t = np.arange(F) / HZ
    slow = np.stack([0.3 + 0.05 * np.sin(np.pi * t), 0.2 + 0.0 * t, 1.0 + 0.03 * np.cos(np.pi * t)], -1)
    punch = slow.copy()
    punch[12:, 0] += 1.0  # a 1 m step between frames 11 and 12, seen
    sig = np.full(F, 0.045)
    sig[[10, 11, 12]] = 0.2  # occluded frames of the drifting track
    drift = np.zeros((F, 3))
    drift[[10, 11, 12]] = [[0.25, 0.25, 0.0], [0.4, 0.3, 0.0], [0.3, 0.2, -0.1]]  # 0.35-0.5 m off, together
    held, held_old, fast, fast_old = [], [], [], []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        z = slow + drift + rng.normal(0, 0.045, (F, 3))
        for kw, acc in (({}, held), ({"joint_accel_scale_mps2": None}, held_old)):
            acc.append(np.linalg.norm(_smooth_track(z, sig, **kw) - slow, axis=-1)[[10, 11, 12]].max())
        zp = punch + rng.normal(0, 0.045, (F, 3))
        for kw, acc in (({}, fast), ({"joint_accel_scale_mps2": None}, fast_old)):
            acc.append(np.linalg.norm(_smooth_track(zp, np.full(F, 0.045), **kw) - punch, axis=-1)[[11, 12]].max())
    raw = np.linalg.norm(drift, axis=-1).max()
    assert raw > 0.49
    # the robust per-joint prior (the wrist's 8.4 m/s^2 scale): measured 0.12-0.20 m at worst over the
    # draws, against 0.35-0.46 with the 30 m/s^2 Gaussian alone (the old smoother)
    assert max(held) < 0.25, held
    assert np.mean(held) < np.mean(held_old) - 0.15, (held, held_old)
    # the seen 1 m step passes (its acceleration is 20 of the wrist's scales): at the step's two frames as
    # close as the old smoother (measured within +6 mm of it; the seen noise, 4.5 cm per axis, sets both:
    # 0.05-0.15 m)
    assert np.mean(fast) < 0.15 and max(np.subtract(fast, fast_old)) < 0.02, (fast, fast_old)


def test_fit_joint_accel_scale_recovers_known_accelerations_and_refuses_bad_input():
    """Joints moving at a constant 3 m/s^2 along one axis, the left side twice as fast as the right:
    each side's RMS per axis is pooled with its mirror; NaN person-frames are left out."""
    from freecap_core.fusion_smoother import fit_joint_accel_scale
    from freecap_core.skeleton import SMPL_MIRROR

    t = np.arange(30) * 0.1
    J = np.zeros((30, 2, 24, 3))
    acc = np.where(np.arange(24) == SMPL_JOINT_INDEX["left_wrist"], 6.0, 3.0)
    J[..., 1] = 0.5 * acc[None, None, :] * t[:, None, None] ** 2
    J[5, 1] = np.nan  # a missing person-frame
    scale = np.array(fit_joint_accel_scale(J, 0.1))
    lw, rw = SMPL_JOINT_INDEX["left_wrist"], SMPL_JOINT_INDEX["right_wrist"]
    assert SMPL_MIRROR[lw] == rw
    expect = np.sqrt((36.0 + 9.0) / 2 / 3)  # pooled mean square of 6 and 3 m/s^2 on one of 3 axes
    assert abs(scale[lw] - expect) < 0.01 and abs(scale[rw] - expect) < 0.01
    assert abs(scale[0] - 3.0 / np.sqrt(3)) < 0.01
    with pytest.raises(FrameError):
        fit_joint_accel_scale(J[:2], 0.1)
    with pytest.raises(FrameError):
        FixedLagSmoother(joint_accel_scale_mps2=(1.0,) * 23)


def _rotate(v, axis, angle):
    """v (3,) turned by ``angle`` rad about the unit vector along ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return v * np.cos(angle) + np.cross(axis, v) * np.sin(angle) + axis * (axis @ v) * (1.0 - np.cos(angle))


def test_a_weakly_seen_foot_in_a_kick_stays_on_its_bone_from_the_well_seen_ankle():
    """A walking skeleton (template, 1.2 m/s) whose left foot whips 2.2 rad about the ankle in frames 7-11
    (up to 1.5 m/s^2 ... 60 m/s^2 at the foot); in frames 8-10 the foot is seen weakly (0.2 m std) and its
    readings drift 0.3-0.5 m off, every other joint seen at 3 cm. The per-joint smoother holds the foot near
    its smooth path, away from the ankle it hangs on; with the bone-length limit (the fused skeleton's lengths)
    the foot is pulled onto its bone's sphere about the well-seen ankle and comes back nearer the truth, and no
    other joint gets worse."""
    from freecap_core.skeleton import bone_lengths, template_joints

    ankle, foot = SMPL_JOINT_INDEX["left_ankle"], SMPL_JOINT_INDEX["left_foot"]
    F = 20
    t = np.arange(F) / HZ
    base = template_joints(1.7)
    ell = bone_lengths(base)
    truth = np.tile(base, (F, 1, 1)) + np.array([1.2, 0.0, 0.0]) * t[:, None, None]
    turn = np.zeros(F)
    turn[7:12] = [0.6, 1.6, 2.2, 1.2, 0.4]
    off = base[foot] - base[ankle]
    truth[:, foot] = truth[:, ankle] + np.array([_rotate(off, np.cross(off, [1.0, 0, 0]), a) for a in turn])
    sig = np.full((F, 24), 0.03)
    sig[8:11, foot] = 0.2
    foot_err, foot_err_old, other, other_old, stretch = [], [], [], [], []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        z = truth + rng.normal(0, 0.03, truth.shape)
        way = rng.normal(size=3)
        z[8:11, foot] += np.array([0.3, 0.5, 0.3])[:, None] * way / np.linalg.norm(way)
        z[8:11, foot] += rng.normal(0, 0.15, (3, 3))
        for kw, fe, oe in (({}, foot_err, other), ({"bone_sigma_m": None}, foot_err_old, other_old)):
            # the per-joint (world-frame) smoother, whose independent joints the limit is for
            sm = FixedLagSmoother(lag_frames=2, history_frames=2, parent_relative=False, **kw)
            out = []
            for f in range(F):
                fr = FusedPersons(t[f], f, np.array([1]), z[f][None], np.ones((1, 24)), ell[None])
                out += sm.push(fr, FrameEvidence(z[f][None], (np.eye(3) * sig[f][:, None, None] ** 2)[None]))
            y = np.array([fr.joints[0] for fr in out + sm.flush()])
            err = np.linalg.norm(y - truth, axis=-1)
            fe.append(err[:, foot].max())
            oe.append(np.median(np.delete(err, foot, axis=1)))
            if not kw:
                stretch.append(np.max(np.linalg.norm(y[:, foot] - y[:, ankle], axis=-1) - ell[foot - 1]))
        assert np.linalg.norm(z[8:11, foot] - truth[8:11, foot], axis=-1).max() > 0.35
    # measured: the foot's worst error 0.07-0.29 m with the limit (mean 0.20), 0.17-0.45 m without (mean 0.27),
    # never worse in a draw; the foot ends within its bone length from the ankle (the length's own 5 mm std
    # leaves under 1 mm here); the other joints' median error 27 mm against 35 mm without the limit
    assert max(foot_err) < 0.32 and np.mean(foot_err) < np.mean(foot_err_old) - 0.05, (foot_err, foot_err_old)
    assert np.all(np.subtract(foot_err, foot_err_old) < 1e-6), (foot_err, foot_err_old)
    assert max(stretch) < 0.01, stretch
    assert np.mean(other) <= np.mean(other_old) + 1e-3, (other, other_old)
    with pytest.raises(FrameError):
        FixedLagSmoother(bone_sigma_m=-0.01)
    from freecap_core.fusion_smoother import limit_bone_stretch
    with pytest.raises(FrameError):
        limit_bone_stretch(truth[:1], np.zeros((1, 24, 3, 3)), ell[None, :22], 0.005)


def test_fit_joint_accel_scale_by_speed_bins_by_the_pelvis_speed():
    """Two people, one standing with a 3 m/s^2 wobble, one running at 3 m/s whose joints accelerate at 12 m/s^2:
    each speed bin gets its own people's RMS per axis and mean speed; a bin too small is left out."""
    from freecap_core.fusion_smoother import fit_joint_accel_scale_by_speed, joint_accel_scale_at_speed

    t = np.arange(40) * 0.1
    J = np.zeros((40, 2, 24, 3))
    J[:, 0, :, 2] = 3.0 / (2 * np.pi * 2.0) ** 2 * np.sin(2 * np.pi * 2.0 * t)[:, None]  # a wobble, 3 m/s^2 peak
    J[:, 1, :, 0] = 3.0 * t[:, None]
    J[:, 1, :, 1] = 12.0 / (2 * np.pi * 1.0) ** 2 * np.sin(2 * np.pi * 1.0 * t)[:, None]  # side sway, 12 m/s^2 peak
    speeds, scales = fit_joint_accel_scale_by_speed(J, 0.1, edges=(0.0, 1.0, 2.5, 9.0), min_samples=20)
    assert len(speeds) == 2 and speeds[0] < 0.5 and 2.9 < speeds[1] < 3.4, speeds
    assert scales[0][0] < 1.5 and 4.0 < scales[1][0] < 6.0, scales  # RMS of a sine / sqrt(3 axes), discretised
    at = joint_accel_scale_at_speed((speeds, scales), np.array([0.0, 3.1, 10.0, np.nan]))
    assert at.shape == (4, 24) and at[0, 0] == scales[0][0] and at[2, 0] == scales[1][0] == at[3, 0]
    with pytest.raises(FrameError):
        fit_joint_accel_scale_by_speed(J, 0.1, min_samples=10_000)
    with pytest.raises(FrameError):
        FixedLagSmoother(joint_accel_scale_by_speed=((1.0, 0.5), ((1.0,) * 24, (1.0,) * 24)))


def test_a_runners_weakly_seen_feet_follow_their_swing_with_the_speed_scaled_prior():
    """A person running (2.5 m/s), LiDAR only, whose legs are read weakly (confidence 0.2, readings 8 cm off
    per axis) in every other frame for 2 s: through the fuser and the smoother the feet and ankles of those frames
    stay nearer the truth with the acceleration scale at the runner's speed than with the scale pooled over every
    motion, which holds them to a smooth path that a running foot (20-60 m/s^2) does not take."""
    cfg = SceneConfig(name="run1", people=[PersonSpec("run", height_m=1.75, start_xy_m=(3.0, -3.0))],
                      area_center_m=(6.0, 0.0), area_size_m=(8.0, 8.0), cameras=[])
    scene = build_scene(cfg, seed=5, seconds=4.0)
    gt = scene.ground_truth
    legs = [SMPL_JOINT_INDEX[n] for n in ("left_knee", "right_knee", "left_ankle", "right_ankle", "left_foot",
                                          "right_foot")]
    weak = range(10, 30, 2)
    rng = np.random.default_rng(5)
    frames = []
    for fr in scene.iter_frames():
        if isinstance(fr, LidarPersons) and fr.seq in weak and fr.num_persons:
            J, c = fr.joints.copy(), fr.confidence.copy()
            J[:, legs] += rng.normal(0, 0.08, (fr.num_persons, len(legs), 3))
            c[:, legs] = 0.2
            fr = replace(fr, joints=J, confidence=c)
        frames.append(fr)
    lidar = [fr for fr in frames if isinstance(fr, LidarPersons)]
    worst = {}
    for name, kw in (("speed", {"parent_relative": False}),
                     ("pooled", {"parent_relative": False, "joint_accel_scale_by_speed": None}),
                     ("relative", {}), ("relative_pooled", {"relative_accel_scale_by_speed": None})):
        fuser = Fuser(FusionConfig(report_evidence=True))
        sm = FixedLagSmoother(lag_frames=2, **kw)
        out = []
        for lid in lidar:
            out += sm.push(fuser.process(lid, []), fuser.last_evidence)
        out += sm.flush()
        err = [np.linalg.norm(fr.joints[0, legs[2:]] - gt.joints[fr.seq, 0, legs[2:]], axis=-1)
               for fr in out if fr.seq in weak and len(fr.person_ids)]
        worst[name] = (float(np.max(err)), float(np.mean(err)))
    speed = np.linalg.norm(np.diff(gt.joints[:, 0, 0, :2], axis=0), axis=-1).mean() * gt.lidar_hz
    assert speed > 2.4, speed  # a runner: the speed table's fastest bins
    # measured (seed 5): the weak frames' ankles and feet at most 0.23 m off (mean 0.100 m) with the speed-scaled
    # prior, 0.30 m (mean 0.123 m) with the pooled one (seeds 6, 7: 0.22 / 0.117 against 0.23 / 0.129, 0.25 / 0.112
    # against 0.28 / 0.139)
    assert worst["speed"][0] < worst["pooled"][0] - 0.03 and worst["speed"][1] < worst["pooled"][1] - 0.015, worst
    # the default, with each joint's offset from its parent under a prior too (the offsets' own speed table): at most
    # 0.22 m (mean 0.107 m), 0.24 m (0.122 m) with the offsets' pooled scale: the speed table matters as much, and the
    # runner's weak feet end about where the world-frame prior alone puts them
    rel, rel_pooled = worst["relative"], worst["relative_pooled"]
    assert rel[0] < rel_pooled[0] - 0.015 and rel[1] < rel_pooled[1] - 0.01, worst
    assert rel[0] <= worst["speed"][0] + 0.01 and rel[1] <= worst["speed"][1] + 0.01, worst


def test_a_weakly_seen_hand_on_a_fast_swinging_arm_follows_its_wrist_as_an_offset():
    """A walking skeleton (template, 1.2 m/s) whose left arm swings about the shoulder (0.8 rad at 1.2 Hz: the
    wrist accelerates up to about 25 m/s^2, the hand rides rigidly on the forearm); in frames 9-11 the hand is
    seen weakly (0.2 m std) and its readings drift 0.3-0.45 m off together, every other joint seen at 3 cm. Smoothed
    as a point in the world, the hand's path is a fast arc whose acceleration the drift hides in; smoothed as its
    offset from the wrist's smoothed path (the default: the offset turns slowly, 1.7 m/s^2 on the train motions
    against the hand's own 9.9) it comes back near the truth, and the other joints are no worse."""
    from freecap_core.skeleton import bone_lengths, template_joints

    sh, hand = SMPL_JOINT_INDEX["left_shoulder"], SMPL_JOINT_INDEX["left_hand"]
    arm = [SMPL_JOINT_INDEX[n] for n in ("left_elbow", "left_wrist", "left_hand")]
    F = 24
    t = np.arange(F) / HZ
    base = template_joints(1.7)
    ell = bone_lengths(base)
    truth = np.tile(base, (F, 1, 1)) + np.array([1.2, 0.0, 0.0]) * t[:, None, None]
    for f in range(F):
        a = 0.8 * np.sin(2 * np.pi * 1.2 * t[f])
        for j in arm:
            truth[f, j] = truth[f, sh] + _rotate(base[j] - base[sh], [0.0, 0.0, 1.0], a)
    sig = np.full((F, 24), 0.03)
    sig[9:12, hand] = 0.2
    hand_err, other = {}, {}
    for name, kw in (("relative", {}), ("world", {"parent_relative": False})):
        hand_err[name], other[name] = [], []
        for seed in range(10):
            rng = np.random.default_rng(seed)
            z = truth + rng.normal(0, 0.03, truth.shape)
            way = rng.normal(size=3)
            z[9:12, hand] += np.array([0.3, 0.45, 0.35])[:, None] * way / np.linalg.norm(way)
            sm = FixedLagSmoother(lag_frames=2, history_frames=2, **kw)
            out = []
            for f in range(F):
                fr = FusedPersons(t[f], f, np.array([1]), z[f][None], np.ones((1, 24)), ell[None])
                out += sm.push(fr, FrameEvidence(z[f][None], (np.eye(3) * sig[f][:, None, None] ** 2)[None]))
            y = np.array([fr.joints[0] for fr in out + sm.flush()])
            err = np.linalg.norm(y - truth, axis=-1)
            hand_err[name].append(err[9:12, hand].max())
            other[name].append(np.median(np.delete(err, hand, axis=1)))
    # measured over the draws: the hand's worst error in the weak frames 0.08-0.17 m (mean 0.121) with the offset
    # prior, 0.08-0.19 m (mean 0.141) with the world-frame one; the other joints' median error 23.0 against 27.5 mm
    assert max(hand_err["relative"]) < 0.2, hand_err
    assert np.mean(hand_err["relative"]) < np.mean(hand_err["world"]) - 0.015, hand_err
    assert np.mean(other["relative"]) < np.mean(other["world"]) - 0.003, other


def test_parent_relative_offsets_of_a_rigid_translating_body_do_not_accelerate():
    """A skeleton translating with 2 m/s^2 along x: the world scales are the acceleration's per-axis RMS at every
    joint, its parent-relative offsets' are 0 but the pelvis's (which stays a point)."""
    from freecap_core.fusion_smoother import fit_joint_accel_scale, parent_relative
    from freecap_core.skeleton import SMPL_PARENTS, template_joints

    t = np.arange(30) * 0.1
    J = np.tile(template_joints(1.7), (30, 1, 1, 1)) + (np.array([1.0, 0.0, 0.0]) * t[:, None] ** 2)[:, None, None]
    R = parent_relative(J)
    np.testing.assert_allclose(R[:, :, 0], J[:, :, 0])
    np.testing.assert_allclose(R[:, :, 5], J[:, :, 5] - J[:, :, SMPL_PARENTS[5]])
    world, rel = fit_joint_accel_scale(J, 0.1), fit_joint_accel_scale(R, 0.1)
    assert all(abs(s - 1.15) < 0.01 for s in world), world
    assert abs(rel[0] - 1.15) < 0.01 and max(rel[1:]) < 0.01, rel


def test_smooth_skeleton_window_is_the_exact_minimiser_of_its_coupled_objective():
    """The tree elimination solves the whole (24 * 3n) system exactly: the same joints and per-joint covariances as
    a dense solve of the coupled Gaussian problem (two people, uneven times, correlated evidence)."""
    from freecap_core.fusion_smoother import second_difference_matrix, smooth_skeleton_window, sqrt_cov
    from freecap_core.skeleton import SMPL_PARENTS

    rng = np.random.default_rng(0)
    n, G, tau, sa = 5, 2, 0.194, 30.0
    t = np.array([0.0, 0.1, 0.2, 0.35, 0.45])
    z = rng.normal(size=(n, G, 24, 3)) * 0.1
    A = rng.normal(size=(n, G, 24, 3, 3)) * 0.05
    cov = A @ np.swapaxes(A, -1, -2) + np.eye(3) * 1e-3
    y, P = smooth_skeleton_window(t, z, cov, sa, tau, robust_iterations=0, posterior_at=2)
    N = 3 * n
    D = np.kron(second_difference_matrix(t), np.eye(3))
    Q = D.T @ D / sa**2
    corr = np.kron(np.exp(-np.abs(t[:, None] - t[None, :]) / tau), np.ones((3, 3)))
    for g in range(G):
        H, b = np.zeros((24 * N, 24 * N)), np.zeros(24 * N)
        for j in range(24):
            V = sqrt_cov(cov[:, g, j]).reshape(N, 3)
            Si = np.linalg.inv(V @ V.T * corr)
            sj = slice(j * N, (j + 1) * N)
            H[sj, sj] += Si + Q  # the joint's evidence and its world prior
            b[sj] += Si @ z[:, g, j].reshape(-1)
            if j:  # its offset's prior
                sp = slice(SMPL_PARENTS[j] * N, (SMPL_PARENTS[j] + 1) * N)
                H[sj, sj] += Q
                H[sp, sp] += Q
                H[sj, sp] -= Q
                H[sp, sj] -= Q
        dense = np.linalg.solve(H, b).reshape(24, n, 3)[:, 2]
        Hi = np.linalg.inv(H)
        np.testing.assert_allclose(y[g], dense, atol=1e-12)
        for j in range(24):
            np.testing.assert_allclose(P[g, j], Hi[j * N + 6:j * N + 9, j * N + 6:j * N + 9], atol=1e-14)
    # the offset prior does couple the joints: the per-joint smoother (world prior alone) gives other joints
    y1 = smooth_window(t, z.reshape(n, G * 24, 3), cov.reshape(n, G * 24, 3, 3), sa, tau)[2].reshape(G, 24, 3)
    assert np.abs(y1 - y).max() > 1e-3


def test_a_singular_skeleton_window_falls_back_to_the_per_joint_prior_for_that_person_only():
    # two samples at one time, or a joint pinned on one axis (a rank-deficient covariance), make the skeleton solve
    # singular: the smoother must not raise (it did: LinAlgError from push), the singular person is smoothed by the
    # per-joint prior, the other people of the batch by the skeleton solve as before
    from freecap_core.skeleton import bone_lengths, template_joints

    ell = bone_lengths(template_joints(1.7))
    sm = FixedLagSmoother(parent_relative=True)
    out = []
    for f, t in enumerate([0.0, 0.1, 0.1, 0.2, 0.3, 0.4]):
        fr = FusedPersons(t, f, np.arange(1), template_joints(1.7)[None], np.ones((1, 24)), ell[None])
        out += sm.push(fr, FrameEvidence(fr.joints.copy(), np.tile(np.eye(3) * 1e-4, (1, 24, 1, 1))))
    out += sm.flush()
    assert len(out) == 6 and all(np.isfinite(o.joints).all() for o in out)
    sm = FixedLagSmoother(parent_relative=True)
    alone = FixedLagSmoother(parent_relative=True)
    out, ref = [], []
    rng = np.random.default_rng(0)
    for f in range(6):
        J = np.tile(template_joints(1.7), (2, 1, 1)) + rng.normal(0, 0.01, (2, 24, 3))
        fr = FusedPersons(f * 0.1, f, np.arange(2), J, np.ones((2, 24)), np.tile(ell, (2, 1)))
        c = np.tile(np.eye(3) * 1e-4, (2, 24, 1, 1))
        c[1, 23] = np.diag([1e-4, 1e-4, 0.0])  # person 1's hand pinned on z
        out += sm.push(fr, FrameEvidence(fr.joints.copy(), c))
        fr0 = FusedPersons(f * 0.1, f, np.arange(1), J[:1], np.ones((1, 24)), ell[None])
        ref += alone.push(fr0, FrameEvidence(fr0.joints.copy(), c[:1]))
    out += sm.flush()
    ref += alone.flush()
    assert sm.skeleton_solve_fallbacks >= 1 and sm.frames_smoothed == 12
    for o, r in zip(out, ref):  # person 0 as if alone (the skeleton solve)
        np.testing.assert_allclose(o.joints[0], r.joints[0], atol=1e-9)
        assert np.isfinite(o.joints).all()
