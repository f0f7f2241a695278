"""Tests of freecap_core.matching: PCM recovers matches, camera pose, focal length and clock offset.

The scenes are generated here (forward-kinematics people with sinusoidal articulation walking
in an 8 x 8 m area 6-14 m from the LiDAR; a pinhole camera ~12 m from them; COCO keypoints from
``smpl_to_coco`` with Gaussian pixel noise; LiDAR joints with Gaussian noise), so every test
knows the true identity of every detection and the true pose of every camera frame.
Tolerances were checked over seeds 0-4; each test says where its numbers come from.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from freecap_core.camera import CameraPose
from freecap_core.errors import ShapeError
from freecap_core.frames import CameraEstimate, CameraKeypoints, LidarPersons
from freecap_core.kinematics import TEMPLATE_TO_ZUP, forward_kinematics
from freecap_core.matching import CameraMatcher, MatchingConfig
from freecap_core.skeleton import COCO17_MIRROR, smpl_to_coco, template_offsets
from freecap_core.timesync import run_steps


# ----------------------------------------------------------------------------- scene generator
@dataclass
class MiniScene:
    lidar: list
    camera: list
    det_person: list  # per camera frame: (D,) true person id (= LiDAR track id) or -1
    R: np.ndarray     # (F, 3, 3) true R_cam_from_world per camera frame
    t: np.ndarray     # (F, 3)
    K: np.ndarray
    offset: float     # t_lidar = t_camera + offset

    def iter_frames(self):
        """LiDAR and camera frames in order of their true (LiDAR-clock) time."""
        ev = [(f.t, 0, f) for f in self.lidar] + [(c.t + self.offset, 1, c) for c in self.camera]
        ev.sort(key=lambda e: (e[0], e[1]))
        for _, _, f in ev:
            yield f


def people_joints(rng, P, times, *, sync=False, area=(10.0, 0.0), spread=4.0, speed=1.2, symmetric=False):
    """SMPL joints (T, P, 24, 3) of P people walking with sinusoidal joint angles, and heights (P,)."""
    T = len(times)
    h = rng.uniform(1.55, 1.9, P)
    off = template_offsets(h)
    yaw = rng.uniform(-np.pi, np.pi, P)
    start = np.c_[rng.uniform(area[0] - spread, area[0] + spread, P), rng.uniform(area[1] - spread, area[1] + spread, P)]
    vel = speed * np.c_[np.cos(yaw + np.pi / 2), np.sin(yaw + np.pi / 2)] * rng.uniform(0.3, 1.0, (P, 1))
    freq = rng.uniform(0.5, 1.2, (P, 24, 3))
    ph = rng.uniform(0, 2 * np.pi, (P, 24, 3))
    amp = rng.uniform(0.1, 0.6, (P, 24, 3))
    if sync:  # everyone does the same thing at the same time, in the same direction
        freq[:], ph[:], amp[:], vel[:], yaw[:] = freq[0], ph[0], amp[0], vel[0], yaw[0]
    if symmetric:  # everyone stands still in the (left/right symmetric) rest pose
        amp[:] = 0.0
        vel[:] = 0.0
    amp[:, 0] = 0.0
    amp[:, [3, 6, 9]] *= 0.3
    theta = amp[None] * np.sin(2 * np.pi * freq[None] * times[:, None, None, None] + ph[None])
    glob = Rotation.from_euler("z", yaw[:, None]) * Rotation.from_matrix(TEMPLATE_TO_ZUP)
    theta[:, :, 0] = np.broadcast_to(glob.as_rotvec(), (T, P, 3))
    xy = start[None] + vel[None] * times[:, None, None]
    root = np.concatenate([xy, np.broadcast_to(-1.8 + 0.53 * h[None, :, None], (T, P, 1))], -1)
    return forward_kinematics(theta, root, off[None]), h


def make_scene(seed=0, P=5, seconds=3.0, *, lidar_hz=10.0, fps=30.0, offset=0.0, cam_center=(0.0, -2.0, 0.0),
               moving=False, report_K=True, noise_px=1.5, lidar_sigma=0.02, miss=0.0, fp=0.0, visible=None,
               sync=False, symmetric=False, blackout=None, size=(1280, 720), flip_rate=0.0, lidar_drop=()):
    rng = np.random.default_rng(seed)
    W, H = size
    f = 0.9 * np.hypot(W, H)
    K = np.array([[f, 0, W / 2 - 0.5], [0, f, H / 2 - 0.5], [0, 0, 1.0]])
    t_l = np.arange(0, seconds, 1 / lidar_hz)
    t_c = np.arange(0.02, seconds - abs(offset) - 0.05, 1 / fps)  # camera clock
    t_true = t_c + offset
    J, h = people_joints(rng, P, np.concatenate([t_l, t_true]), sync=sync, symmetric=symmetric)
    JL, JC = J[: len(t_l)], J[len(t_l):]
    keep = np.setdiff1d(np.arange(P), lidar_drop)
    lidar = []
    for k, t in enumerate(t_l):
        jn = (JL[k] + rng.normal(0, lidar_sigma, JL[k].shape))[keep]
        lidar.append(LidarPersons("lidar0", float(t), k, keep.astype(np.int64), jn, np.ones((len(keep), 24)), jn.mean(1)))
    cams, dets, Rs, ts = [], [], [], []
    target = JC[0, :, 0].mean(0)
    for k, t in enumerate(t_c):
        c = np.array(cam_center, float)
        aim = target
        if moving:  # orbit at 0.25 rad/s, 10 m from the group, with a 7 Hz wobble and a nodding aim
            a = 0.25 * t_true[k] - np.pi / 2 - 0.2
            c = target + np.array([10 * np.cos(a), 10 * np.sin(a), -0.3]) + 0.05 * np.sin(7 * t_true[k])
            aim = target + [0, 0, 0.3 * np.sin(3 * t_true[k])]
        pose = CameraPose.look_at(c, aim)
        R, tv = pose.R_cam_from_world, pose.t_cam_from_world
        pc = smpl_to_coco(JC[k], height_m=h) @ R.T + tv
        uv = pc[..., :2] / pc[..., 2:3] * K[[0, 1], [0, 1]] + K[:2, 2]
        ids = np.arange(P)
        vis = (pc[..., 2] > 0.5).all(1) & (uv[..., 0].min(1) > -50) & (uv[..., 0].max(1) < W + 50) \
            & (uv[..., 1].min(1) > -50) & (uv[..., 1].max(1) < H + 50)
        if visible is not None:
            vis &= np.isin(ids, visible)
        if blackout is not None and blackout[0] <= t_true[k] < blackout[1]:
            vis[:] = False
        vis &= rng.random(P) >= miss
        kp = uv[vis] + rng.normal(0, noise_px, uv[vis].shape)
        sc = np.full(kp.shape[:2], 0.9)
        pid = ids[vis]
        if flip_rate:  # the detector swaps left and right of some people
            fl = rng.random(len(kp)) < flip_rate
            kp[fl] = kp[fl][:, COCO17_MIRROR]
        nfp = rng.poisson(fp)
        if nfp:  # false positives: random skeletons
            fk = rng.uniform([0, 0], [W, H], (nfp, 1, 2)) + rng.normal(0, 40, (nfp, 17, 2))
            kp = np.concatenate([kp, fk])
            sc = np.concatenate([sc, np.full((nfp, 17), 0.5)])
            pid = np.concatenate([pid, -np.ones(nfp, int)])
        perm = rng.permutation(len(kp))
        cams.append(CameraKeypoints("cam0", float(t), k, (W, H), kp[perm].reshape(-1, 17, 2),
                                    sc[perm].reshape(-1, 17), K=K if report_K else None))
        dets.append(pid[perm])
        Rs.append(R)
        ts.append(tv)
    return MiniScene(lidar, cams, dets, np.array(Rs), np.array(ts), K, offset)


def run(matcher, scene):
    ests = []
    for f in scene.iter_frames():
        if isinstance(f, LidarPersons):
            matcher.add_lidar(f)
        else:
            ests.append(matcher.process(f))
    return ests


def score(scene, ests, skip_s=1.0, lidar_ids=None):
    """Accuracy (correct / detections of LiDAR-tracked people), false-match rate, median pose errors."""
    correct = wrong = total = 0
    rot, cen = [], []
    for k, (e, pid) in enumerate(zip(ests, scene.det_person)):
        if e.t < skip_s:
            continue
        tracked = pid >= 0 if lidar_ids is None else np.isin(pid, lidar_ids)
        total += int(tracked.sum())
        for lid, d in e.matches:
            if pid[d] == lid:
                correct += 1
            else:
                wrong += 1
        if e.R_cam_from_world is not None:
            dR = e.R_cam_from_world @ scene.R[k].T
            rot.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
            cen.append(np.linalg.norm(-e.R_cam_from_world.T @ e.t_cam_from_world + scene.R[k].T @ scene.t[k]))
    return dict(acc=correct / max(total, 1), false=wrong / max(correct + wrong, 1),
                rot=float(np.median(rot)) if rot else np.nan, cen=float(np.median(cen)) if cen else np.nan,
                posed=len(rot))


# ----------------------------------------------------------------------------- tests
def test_static_camera_recovers_matches_and_pose():
    # 5 people, 1.5 px noise, 2 cm LiDAR noise at ~12 m: over seeds 0-4 accuracy was 100%,
    # median rotation error 0.22-0.30 deg and centre error 4-6 cm; tolerances leave >2x margin.
    sc = make_scene(0, P=5, seconds=3.0)
    m = CameraMatcher("cam0")
    ests = run(m, sc)
    s = score(sc, ests)
    assert s["acc"] >= 0.98 and s["false"] <= 0.005
    assert s["rot"] < 1.0 and s["cen"] < 0.15
    assert all(isinstance(e, CameraEstimate) for e in ests)
    # acquired within the first 10 frames (0.33 s)
    assert next(i for i, e in enumerate(ests) if e.status == "ok") < 10
    assert m.state.status == "ok" and m.state.acquisitions == 1


def test_clock_offset_estimated_within_one_frame():
    # true offset 180 ms; the estimate must be within one camera frame (33 ms). Seeds 0-4 gave
    # errors of 2-3 ms.
    sc = make_scene(1, P=5, seconds=3.5, offset=0.18)
    m = CameraMatcher("cam0")
    ests = run(m, sc)
    assert abs(m.clock_offset_s - 0.18) < 1 / 30
    assert abs(ests[-1].t_lidar - ests[-1].t - 0.18) < 1 / 30
    s = score(sc, ests)
    assert s["acc"] >= 0.98 and s["false"] <= 0.005


def test_focal_length_estimated_without_K():
    # no K reported: start at f = diag = 1469 px, truth 0.9 diag = 1322 px. Target: within 3%;
    # seeds 0-4 gave 0.2-0.5%.
    sc = make_scene(2, P=8, seconds=3.0, report_K=False)
    m = CameraMatcher("cam0")
    ests = run(m, sc)
    f_true = sc.K[0, 0]
    assert abs(m.state.focal_px - f_true) / f_true < 0.03
    assert abs(ests[-1].K[0, 0] - f_true) / f_true < 0.03
    s = score(sc, ests)
    assert s["acc"] >= 0.98 and s["false"] <= 0.005 and s["rot"] < 1.0


def test_moving_camera_is_tracked():
    # orbiting camera (0.25 rad/s, 10 m) with a 7 Hz wobble and nodding aim, offset -120 ms, no K.
    # Seeds 0-4: accuracy 100%, rotation 0.19-0.39 deg, centre 4-8 cm, offset error 2-4 ms,
    # focal error < 0.3%; bounds ~2x.
    sc = make_scene(3, P=8, seconds=3.5, moving=True, offset=-0.12, report_K=False)
    m = CameraMatcher("cam0")
    ests = run(m, sc)
    s = score(sc, ests)
    assert s["acc"] >= 0.98 and s["false"] <= 0.005
    assert s["rot"] < 1.0 and s["cen"] < 0.2
    assert abs(m.clock_offset_s + 0.12) < 1 / 30


def test_missing_and_extra_people():
    # 10% missed detections, ~0.5 false positives per frame, one person the LiDAR does not track
    # (id 4) and one the camera never sees (id 0). Accuracy over the LiDAR-tracked detections.
    # Seeds 0-4: accuracy 99.6-100%, false matches 0, 0, 0.8, 2.6 and 0%: in seed 3 the hidden person 0
    # projects onto the untracked person 4 for 4 frames, LiDAR person 5 for 2 more (this generator hides
    # person 0 from the detector even where it stands in view, so nothing tells the two apart; the pose
    # filter of 2026-12-14, on (rvec, tvec), gave 1.8%: one frame less of each). Bound: 4%.
    for seed in (3, 4):
        sc = make_scene(seed, P=7, seconds=3.0, miss=0.1, fp=0.5, lidar_drop=(4,), visible=[1, 2, 3, 4, 5, 6])
        ests = run(CameraMatcher("cam0"), sc)
        s = score(sc, ests, lidar_ids=[1, 2, 3, 5, 6])
        assert s["acc"] >= 0.97 and s["false"] <= 0.04
        # never matched to a false-positive detection
        assert not any(pid[d] < 0 for e, pid in zip(ests, sc.det_person) for _, d in e.matches)
    assert s["rot"] < 1.0


def test_camera_seeing_one_person_only():
    # the LiDAR tracks 5 people, the camera sees only person 2: the match must still be found
    # from body pose over time and key points; one person at ~12 m constrains the pose weakly
    # (seeds 0-4: accuracy 100%, rotation 2.5-4.4 deg, centre 0.4-0.9 m), so only the matching is
    # held tight.
    sc = make_scene(1, P=5, seconds=3.0, visible=[2])
    ests = run(CameraMatcher("cam0"), sc)
    s = score(sc, ests)
    assert s["acc"] >= 0.95 and s["false"] <= 0.005
    assert s["rot"] < 6.0


def test_symmetric_poses_and_left_right_flips():
    # everyone stands still in the symmetric rest pose (body pose is useless, the camera could be
    # mirrored front/back from any single person) and the detector swaps left/right of 10% of
    # detections: key points over all people must still give the right matches and pose. Seeds 0-4:
    # accuracy 93-95%, no false match, rotation 0.16-0.45 deg, centre 3-10 cm (before the
    # variance-check shortcut was verified by projection, seed 1 locked onto a mirrored solution).
    for seed in (1, 2):
        sc = make_scene(seed, P=6, seconds=3.0, symmetric=True, flip_rate=0.1)
        ests = run(CameraMatcher("cam0"), sc)
        s = score(sc, ests)
        assert s["false"] <= 0.005
        assert s["acc"] >= 0.85  # flipped detections (10%) may go unmatched: gated, not mismatched
        assert s["rot"] < 1.0 and s["cen"] < 0.2


def test_synchronised_crowd():
    # 10 people doing the same motion in the same direction: body pose alone is ambiguous, key
    # points decide. Seeds 0-4: 100%, rotation 0.16-0.21 deg.
    sc = make_scene(5, P=10, seconds=3.0, sync=True)
    ests = run(CameraMatcher("cam0"), sc)
    s = score(sc, ests)
    assert s["acc"] >= 0.97 and s["false"] <= 0.005


def test_lost_and_reacquired():
    # everyone leaves the view for 2 s (1.5-3.5 s): the camera is reported lost (no pose) and is
    # re-acquired within 1 s after people reappear (seen: ~0.1 s).
    sc = make_scene(6, P=5, seconds=5.0, blackout=(1.5, 3.5))
    ests = run(CameraMatcher("cam0"), sc)
    t_true = np.array([e.t for e in ests]) + sc.offset
    st = np.array([e.status for e in ests])
    assert "lost" in st[(t_true > 1.5) & (t_true < 3.5)]
    assert all(e.R_cam_from_world is None for e, s in zip(ests, st) if s in ("lost", "searching"))
    after = np.flatnonzero((t_true >= 3.5) & (st == "ok"))
    assert len(after) and t_true[after[0]] - 3.5 < 1.0
    late = [e for e, tt in zip(ests, t_true) if tt > 4.5]
    assert all(e.status == "ok" for e in late)
    s = score(sc, ests)
    assert s["false"] <= 0.005


def test_static_camera_relocks_on_the_first_frame_after_a_loss():
    # a static camera loses everyone for 2 s: the pose held before the loss explains the first frame
    # in which people reappear, so that frame is already "ok" and every detection is matched (5 people
    # at ~8 m: all 5 fit the tight gate), with no wrong match. A moving camera (orbit, 10 m, 0.25 rad/s:
    # ~0.5 rad in 2 s) fails the re-lock and searches from scratch -- still without wrong matches.
    # The static camera's pool of poses is kept through the loss and resumed by the re-lock
    # (pool_keep_relock): on the re-lock frame the reported pose is the pooled one already.
    sc = make_scene(6, P=5, seconds=5.0, blackout=(1.5, 3.5))
    for keep in (True, False):
        m = CameraMatcher("cam0", MatchingConfig(pool_keep_relock=keep))
        ests, static = [], []
        for f in sc.iter_frames():
            if isinstance(f, LidarPersons):
                m.add_lidar(f)
            else:
                ests.append(m.process(f))
                static.append(m._pool.static)
        t_true = np.array([e.t for e in ests]) + sc.offset
        k = int(np.flatnonzero(t_true >= 3.5)[0])
        assert ests[k].status == "ok"
        pid = sc.det_person[k]
        assert len(ests[k].matches) == len(pid) and all(pid[d] == lid for lid, d in ests[k].matches)
        assert static[int(np.flatnonzero(t_true < 1.5)[-1])]  # pooled before the loss
        assert static[k] == keep
    mv = make_scene(7, P=5, seconds=6.0, blackout=(1.5, 3.5), moving=True)
    m = CameraMatcher("cam0")
    ests = run(m, mv)
    t_true = np.array([e.t for e in ests]) + mv.offset
    k = int(np.flatnonzero(t_true >= 3.5)[0])
    assert ests[k].status == "searching" and len(ests[k].matches) == 0
    assert score(mv, ests)["false"] <= 0.005 and m.state.acquisitions >= 2


def test_bad_input_never_raises():
    m = CameraMatcher("cam0")
    W, H = 640, 480
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    empty = CameraKeypoints("cam0", 0.0, 0, (W, H), np.zeros((0, 17, 2)), np.zeros((0, 17)), K=K)
    # no LiDAR yet
    e = m.process(empty)
    assert e.status == "no_solution" and e.R_cam_from_world is None and len(e.matches) == 0
    sc = make_scene(0, P=3, seconds=1.0)
    for f in sc.lidar:
        m.add_lidar(f)
    # empty frame, all-NaN keypoints, 3 keypoints only (PnP needs 6)
    nan = CameraKeypoints("cam0", 0.1, 1, (W, H), np.full((2, 17, 2), np.nan), np.zeros((2, 17)), K=K)
    kp = np.full((1, 17, 2), np.nan)
    kp[0, :3] = [[100, 100], [120, 100], [110, 130]]
    sc3 = np.zeros((1, 17))
    sc3[0, :3] = 0.9
    few = CameraKeypoints("cam0", 0.2, 2, (W, H), kp, sc3, K=K)
    for fr in (empty, nan, few):
        e = m.process(fr)
        assert e.R_cam_from_world is None and len(e.matches) == 0
        assert e.status in ("no_solution", "searching")
    # an empty LiDAR frame and a LiDAR frame going back in time are ignored
    m.add_lidar(LidarPersons("lidar0", 0.05, 99, np.zeros(0, np.int64), np.zeros((0, 24, 3)), np.zeros((0, 24)),
                             np.zeros((0, 3))))
    # a camera seeing nobody the LiDAR knows (random far-away skeletons) never gets a pose
    rng = np.random.default_rng(0)
    junk = CameraKeypoints("cam0", 0.3, 3, (W, H), rng.uniform(0, 50, (2, 17, 2)), np.full((2, 17), 0.9), K=K)
    for _ in range(3):
        e = m.process(junk)
    assert e.status in ("no_solution", "searching")


@pytest.mark.parametrize("method", ["P", "P&T", "KP", "KPs", "P&K"])
def test_ablation_methods_run_and_match(method):
    # the paper's ablations on an easy 3-person static scene; they are per-frame methods without
    # clock or focal estimation. P and P&T use body pose only; KP one LiDAR person's proposals.
    sc = make_scene(7, P=3, seconds=1.5)
    ests = run(CameraMatcher("cam0", MatchingConfig(method=method)), sc)
    s = score(sc, ests, skip_s=0.5)
    floor = {"P": 0.6, "P&T": 0.7, "KP": 0.6, "KPs": 0.95, "P&K": 0.95}[method]
    assert s["acc"] >= floor, s
    assert s["false"] <= {"P": 0.4, "P&T": 0.3, "KP": 0.4, "KPs": 0.03, "P&K": 0.03}[method], s


def test_config_validation():
    from freecap_core.errors import ShapeError

    with pytest.raises(ShapeError):
        MatchingConfig(method="magic")
    with pytest.raises(ShapeError):
        MatchingConfig(gate=0.0)
    for bad in ({"acquire_focal_steps": 1}, {"acquire_focal_ratio": 0.0}, {"acquire_focal_ratio": 1.5},
                {"calib_frames": 2}, {"focal_prior_decay": 0.0}, {"focal_prior_decay": 1.5},
                {"focal_prior_settle": 0.0}, {"offset_jump_s": 0.0}, {"offset_jump_ratio": 0.0},
                {"offset_jump_ratio": 1.2}, {"reacquire_single_deg": 0.0}, {"reacquire_single_m": -1.0},
                {"acquire_retries": -1}, {"guard_near_m": -1.0}, {"guard_near_speed": -0.5},
                {"relock_motion_window_s": 0.5}, {"relock_motion_max_s": 0.0}, {"offset_prior_decay": 0.0},
                {"offset_prior_step_s": 0.0}):
        with pytest.raises(ShapeError):
            MatchingConfig(**bad)


def _pool_frames(rng, n, fps, sigma_rot, sigma_t, velocity=(0.0, 0.0, 0.0)):
    """n noisy per-frame pose measurements of a camera ~10 m from the origin: true (rvec, tvec) at each
    frame time (the centre moving at ``velocity`` m/s), measurements with independent Gaussian noise
    sigma_rot rad / sigma_t m per axis, their information H = diag(1 / sigma^2)."""
    from freecap_core.pnp import rodrigues

    R0 = CameraPose.look_at(np.array([0.0, -10.0, 1.5]), np.array([0.0, 0.0, 1.0])).R_cam_from_world
    rv0 = Rotation.from_matrix(R0).as_rotvec()
    H = np.diag([1 / sigma_rot ** 2] * 3 + [1 / sigma_t ** 2] * 3)
    out = []
    for k in range(n):
        t = k / fps
        c = np.array([0.0, -10.0, 1.5]) + np.asarray(velocity) * t
        z_true = np.concatenate([rv0, -R0 @ c])
        z = z_true + np.concatenate([rng.normal(0, sigma_rot, 3), rng.normal(0, sigma_t, 3)])
        out.append((t, z, H, rodrigues(z[:3]), z[3:], z_true))
    return out


def test_static_pool_averages_a_static_camera_and_rejects_a_moving_one():
    # 60 frames (2 s at 30 fps) of a static camera measured with 0.3 deg / 5 cm noise per axis: the pooled
    # pose is the mean of 60 independent measurements, so its error is ~1/sqrt(60) of one frame's; over
    # seeds 0-4 the pooled tvec error was 0.8-2.0 cm against a median 6.6-8.3 cm per frame, rotation
    # 0.02-0.13 deg (0.52 deg per frame). Bounds: 3 cm and a third of the per-frame median; 0.25 deg.
    from freecap_core.matching import StaticPool

    for seed in range(3):
        rng = np.random.default_rng(seed)
        pool = StaticPool(2.0, 15, 0.8, 0.12, np.radians(0.6))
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
    pool = StaticPool(2.0, 15, 0.8, 0.12, np.radians(0.6))
    res = [pool.push(t, z, H, R, tv) for t, z, H, R, tv, _ in _pool_frames(rng, 60, 30.0, np.radians(0.3), 0.05,
                                                                           velocity=(0.3, 0.0, 0.0))]
    assert all(r is None for r in res) and not pool.static
    # an outlier frame (1 m off) is down-weighted: the pooled pose moves by < 2 cm (unweighted: 1.7 cm
    # for 1 m / 60 frames, Huber-weighted ~0.2 cm)
    rng = np.random.default_rng(1)
    pool = StaticPool(2.0, 15, 0.8, 0.12, np.radians(0.6))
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
    from freecap_core.matching import StaticPool
    from freecap_core.pnp import pose_focal_jacobian, project, refine_lm, rvec_of

    rng = np.random.default_rng(seed)
    f_true, c = 1000.0, np.array([639.5, 359.5])
    pose = CameraPose.look_at(np.array([0.0, -10.0, 1.5]), np.array([0.0, 0.0, 1.0]))
    R, t = pose.R_cam_from_world, pose.t_cam_from_world
    K_true = np.array([[f_true, 0, c[0]], [0, f_true, c[1]], [0, 0, 1.0]])
    pool = StaticPool(5.0, 15, 0.8, 0.35, np.radians(2.0))
    zs = None
    for k in range(n):
        pc = rng.uniform([-4.0, -1.5, 6.0], [4.0, 1.5, 14.0], (60, 3))  # camera frame
        X = (pc - t) @ R  # world
        x = project(X, R, t, K_true) + rng.normal(0.0, 3.0, (60, 2))
        f0 = f_true * f_guesses[k % len(f_guesses)]
        K0 = np.array([[f0, 0, c[0]], [0, f0, c[1]], [0, 0, 1.0]])
        Rk, tk = refine_lm(X, x, K0, R, t)
        uv, J7 = pose_focal_jacobian(X, Rk, tk, K0)
        H7, g7 = J7.T @ J7 / 9.0, J7.T @ (uv - x).ravel() / 9.0
        z = np.concatenate([rvec_of(Rk), tk])
        zs = pool.push(k / 30.0, z, H7[:6, :6], Rk, tk, focal=(f0, H7, g7) if with_focal else None)
    return pool, zs, -R.T @ t


def test_static_pool_estimates_the_focal_length_of_a_camera_without_K():
    # Every frame's pose is fitted 3 % long in focal length, so its depth is 3 % long: ~30 cm at 10 m. The
    # plain pool averages that bias (seeds 0-2: 24 cm off); pooling each frame's (rvec, tvec, f) cost
    # recovers the focal length to 0.02-0.19 % (its own sigma 0.7 px) and the centre to 0.4-1.5 cm
    # (measured), also from frames fitted at different focal lengths (+3 % and -2 %: the frames' costs are
    # expanded about their own f0).
    from freecap_core.pnp import rodrigues

    for seed in range(3):
        for guesses in ((1.03,), (1.03, 0.98)):
            pool, zs, centre = _focal_pool_run(seed, guesses)
            assert pool.static and pool.focal is not None
            f, info = pool.focal
            assert abs(f / 1000.0 - 1) < 0.005
            assert 1.0 / math.sqrt(info) < 2.0  # its own 1-sigma, px
            err = np.linalg.norm(-rodrigues(zs[:3]).T @ zs[3:] - centre)
            assert err < 0.04
        pool, zs, centre = _focal_pool_run(seed, (1.03,), with_focal=False)
        assert pool.focal is None
        assert np.linalg.norm(-rodrigues(zs[:3]).T @ zs[3:] - centre) > 0.15


def test_static_pool_limits_widen_with_per_frame_noise():
    # A camera seeing two people: per-frame poses scatter by ~3 deg / 40 cm per axis. Over a 5 s window
    # (150 frames) the fitted drift of a static camera is then mostly noise (0.1-0.6 m), above the fixed
    # limits (0.35 m / 1 deg): with drift_sigmas=0 it counted as static in 5-62 % of its last 60 frames
    # (seeds 0-4), with the limits widened to 2 standard errors of the fitted drift in 100 % (pooled
    # centre error 2-9 cm against ~70 cm per frame). The same camera moving at 0.5 m/s (2.5 m over the
    # window; the drift's standard error is ~0.1 m per axis) is not static once it has moved 1.25 m (2.5 s).
    from freecap_core.matching import StaticPool

    for seed in range(5):
        rng = np.random.default_rng(seed)
        pool = StaticPool(5.0, 15, 0.8, 0.35, np.radians(1.0), drift_sigmas=2.0)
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
        pool = StaticPool(5.0, 15, 0.8, 0.35, np.radians(1.0), drift_sigmas=2.0)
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
    s_kf = score(sc, run(CameraMatcher("cam0", MatchingConfig(static_window_s=0.0)), sc), skip_s=2.0)
    assert s_pool["acc"] >= s_kf["acc"] - 1e-9 and s_pool["false"] <= s_kf["false"] + 1e-9
    assert s_pool["cen"] < 0.8 * s_kf["cen"] and s_pool["rot"] < s_kf["rot"] * 1.05
    assert s_pool["cen"] < 0.05


class _FakeClock:
    """A clock that advances ``step_s`` every time it is read: the refit budget then allows a fixed number of
    refit steps per call, whatever the machine's load (wall time on this shared machine is not repeatable)."""

    def __init__(self, step_s):
        self.t, self.step_s = 0.0, step_s

    def __call__(self):
        self.t += self.step_s
        return self.t


def test_refits_are_time_sliced_and_still_recover_offset_and_focal():
    # the orbiting no-K camera of test_moving_camera_is_tracked (offset -120 ms), 5 s. Each clock read costs
    # 0.3 ms (a refit step is ~0.2-0.6 ms of LM here), so a 2.9 ms budget allows 10 steps per process() call
    # (the clock is read once before and once after each step; the call stops at the first read past the
    # budget). The coarse refit at acquisition runs to
    # completion by design (tracking needs its answer): that frame is excluded; so would the early refits
    # within 40 tracked frames of it by default (refit_blocking_frames), here sliced too. Every later refit must be
    # spread over several frames with <= 10 steps per call, and the offset / focal length still recovered:
    # seeds 3/4/5 gave offset errors 1-4 ms and focal errors 0.1-0.4% sliced, the same as blocking refits
    # (budget 0); bounds: one camera frame (33 ms) and 3% (the targets), and sliced within 10 ms /
    # 1% of blocking.
    sc = make_scene(3, P=8, seconds=5.0, moving=True, offset=-0.12, report_K=False)
    m = CameraMatcher("cam0", MatchingConfig(refit_budget_ms=2.9, refit_early_frames=0))
    m._clock = _FakeClock(3e-4)
    steps, running, acq = [], [], []
    ests = []
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        a0 = m.state.acquisitions
        ests.append(m.process(f))
        st = m.state
        steps.append(st.refit_steps_last)
        running.append(st.refit_running)
        acq.append(st.acquisitions != a0)
    steps, running, acq = np.array(steps), np.array(running), np.array(acq)
    assert m.state.refits >= 4  # acquisition + tracked refits at 10, 20, 40 (coarse), ... tracked frames
    assert steps[~acq].max() <= 10 and steps[~acq].sum() > 200
    # refits span frames: the longest run of frames with a refit in progress is well over one frame
    longest = max(len(r) for r in "".join("1" if v else "0" for v in running).split("0"))
    assert longest >= 10
    f_true = sc.K[0, 0]
    assert abs(m.clock_offset_s + 0.12) < 1 / 30
    assert abs(m.state.focal_px - f_true) / f_true < 0.03
    s = score(sc, ests)
    assert s["acc"] >= 0.98 and s["false"] <= 0.005 and s["rot"] < 1.0
    # blocking refits on the same scene: the same answers within 10 ms / 1%
    mb = CameraMatcher("cam0", MatchingConfig(refit_budget_ms=0))
    run(mb, sc)
    assert abs(mb.clock_offset_s - m.clock_offset_s) < 0.01
    assert abs(mb.state.focal_px - m.state.focal_px) / f_true < 0.01
    # the default: the refits of the first 40 tracked frames (1.3 s) after an acquisition block, the later
    # ones (at 80 and 160 tracked frames here) are sliced
    md = CameraMatcher("cam0", MatchingConfig(refit_budget_ms=2.9))
    md._clock = _FakeClock(3e-4)
    t_ok, late = None, []
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            md.add_lidar(f)
            continue
        e = md.process(f)
        if t_ok is None and e.status == "ok":
            t_ok = f.t
        if t_ok is not None and f.t > t_ok + 1.6:
            late.append(md.state.refit_steps_last)
    assert max(late) <= 10 and sum(late) > 100


def test_blocking_refits_and_cancelled_refits():
    # budget 0: every refit runs in the frame that starts it (nothing left running after any call); a
    # refit in progress is dropped by reset() and when the camera is lost (the blackout of
    # test_lost_and_reacquired, 1.5-3.5 s), and tracking after re-acquisition refits again.
    sc = make_scene(6, P=5, seconds=5.0, blackout=(1.5, 3.5))
    mb = CameraMatcher("cam0", MatchingConfig(refit_budget_ms=0))
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            mb.add_lidar(f)
        else:
            mb.process(f)
            assert not mb.state.refit_running
    assert mb.state.refits >= 4
    m = CameraMatcher("cam0", MatchingConfig(refit_budget_ms=3.0, refit_early_frames=0))
    m._clock = _FakeClock(1.5e-3)  # 2 steps per call: refits run for many frames
    seen_running = lost_running = False
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        e = m.process(f)
        seen_running |= m.state.refit_running
        if e.status == "lost":
            lost_running |= m.state.refit_running
    assert seen_running and not lost_running
    assert m.state.status == "ok" and m.state.acquisitions >= 2
    # reset() while a refit runs: dropped; the matcher then acquires again from scratch
    m = CameraMatcher("cam0", MatchingConfig(refit_budget_ms=3.0, refit_early_frames=0))
    m._clock = _FakeClock(1.5e-3)
    was_reset = False
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        m.process(f)
        if m.state.refit_running and not was_reset:
            m.reset()
            was_reset = True
            assert not m.state.refit_running and m.state.refit_steps == 0 and m.state.acquisitions == 0
    assert was_reset and m.state.status == "ok" and m.state.acquisitions >= 1


def test_refit_budget_validation():
    from freecap_core.errors import ShapeError

    with pytest.raises(ShapeError):
        MatchingConfig(refit_budget_ms=-1.0)
    with pytest.raises(ShapeError):
        MatchingConfig(refit_budget_ms=float("nan"))
    assert MatchingConfig(refit_budget_ms=None).refit_budget_ms is None


def test_keep_gate_reports_established_pairs_just_above_the_gate():
    # 5 people at ~12 m, static camera; after 1.5 s, 30% of detections get their four leg keypoints (knees,
    # ankles) pushed sideways by 0.8 x the person's keypoint-box diagonal: a cost of ~0.2 (4 of the 15 PCM
    # joints at min(d / size, 1) ~ 0.8), above the 0.15 gate, below keep_gate x gate = 0.225. Measured
    # (scene seeds 1-3): keep_gate 1.5 kept 78-95% of these detections on the right person, keep_gate 1 (off)
    # 3-5%, no wrong match either way; tolerances leave ~0.1 of margin.
    rng = np.random.default_rng(3)
    sc = make_scene(1, P=5, seconds=3.0)
    hit = []
    for i, f in enumerate(sc.camera):
        bad = np.zeros(len(f.keypoints), bool)
        if f.t > 1.5:
            bad = rng.random(len(f.keypoints)) < 0.3
            kp = np.array(f.keypoints)
            box = np.linalg.norm(kp.max(1) - kp.min(1), axis=-1)
            kp[bad, 13:17, 0] += 0.8 * box[bad, None]
            sc.camera[i] = CameraKeypoints(f.camera_id, f.t, f.seq, f.image_size, kp, f.scores, K=f.K)
        hit.append(bad)
    out = {}
    for kg in (1.0, 1.5):
        ests = run(CameraMatcher("cam0", MatchingConfig(keep_gate=kg)), sc)
        kept = tot = wrong = 0
        for e, pid, bad in zip(ests, sc.det_person, hit):
            got = {d: lid for lid, d in e.matches}
            wrong += sum(pid[d] != lid for d, lid in got.items())
            tot += int(bad.sum())
            kept += sum(got.get(d) == pid[d] for d in np.flatnonzero(bad))
        out[kg] = (kept / max(tot, 1), wrong)
    assert tot > 50
    assert out[1.5][0] >= 0.65 and out[1.5][1] == 0
    assert out[1.0][0] <= 0.15  # without it the tight gate drops them
    with pytest.raises(ShapeError):
        MatchingConfig(keep_gate=0.5)


def test_guard_recovers_a_pose_locked_onto_a_wrong_solution():
    # orbiting camera, 5 people; at t = 2 s the pose filter is turned 30 deg about the camera's vertical axis
    # (centre kept, velocity zeroed): the state of a hand-held camera whose LM locked onto a wrong pose. Under
    # it nobody fits, so the guard fires on that frame, re-fits from the last pose that explained most people
    # and switches back. Measured on scene seeds 0-2 (also with a 10 deg turn): with the guard every frame
    # after the turn has all 5 people right and the guard fired exactly once (never on the normal frames
    # before); without it (guard_interval_s = 0) the first two frames after the turn match nobody correctly
    # (the degraded-tracking search needs degrade_frames bad frames).
    from freecap_core.pnp import rodrigues, rvec_of

    for seed in (0, 1):
        sc = make_scene(seed, P=5, seconds=3.0, moving=True)
        after = {}
        for interval in (0.2, 0.0):
            m = CameraMatcher("cam0", MatchingConfig(guard_interval_s=interval))
            ests, k_turn = [], None
            for f in sc.iter_frames():
                if isinstance(f, LidarPersons):
                    m.add_lidar(f)
                    continue
                if k_turn is None and f.t >= 2.0:
                    assert m._guard_counts["fired"] == 0  # steady state: the guard costs no search
                    x = m._filter.x
                    R = rodrigues(x[:3])
                    R2 = Rotation.from_euler("y", 30, degrees=True).as_matrix() @ R
                    m._filter.x = np.concatenate([rvec_of(R2), R2 @ (R.T @ x[3:6]), np.zeros(6)])
                    k_turn = len(ests)
                ests.append(m.process(f))
            after[interval] = [sum(int(pid[d] == lid) for lid, d in e.matches)
                               for e, pid in zip(ests[k_turn:k_turn + 8], sc.det_person[k_turn:k_turn + 8])]
            if interval:
                assert m._guard_counts["fired"] == 1 and m._guard_counts["switched"] == 1
                assert score(sc, ests)["false"] == 0.0
        assert all(c >= 4 for c in after[0.2]), after
        assert max(after[0.0][:2]) == 0, after  # the failure the guard removes


def test_guard_config_validation():
    MatchingConfig(guard_interval_s=0.0)  # 0 = off
    for bad in ({"guard_interval_s": -1.0}, {"guard_min_usable": 1}, {"guard_min_gain": 0}, {"guard_max_cost": 0.0},
                {"guard_gate": 1.5}, {"guard_good_s": -1.0}, {"guard_near_deg": -1.0}, {"guard_same_deg": -1.0}):
        with pytest.raises(ShapeError):
            MatchingConfig(**bad)


@functools.lru_cache(maxsize=1)
def _no_k_scene_seed1():
    """The benchmark's no_K scene (seed 1, 8 s): a static and an orbiting camera, neither reporting K."""
    from freecap_core.synthetic import CameraSpec, SceneConfig, build_scene, make_intrinsics

    cfg = SceneConfig(name="no_K", num_people=6, area_center_m=(9.0, 0.0), area_size_m=(8.0, 8.0),
                      cameras=[CameraSpec(camera_id="static_noK", intrinsics=make_intrinsics(1280, 720, 0.6),
                                          reports_K=False, azimuth_deg=10.0),
                               CameraSpec(camera_id="orbit_noK", intrinsics=make_intrinsics(1920, 1080, 1.1),
                                          reports_K=False, trajectory="orbit", azimuth_deg=-70.0)])
    return build_scene(cfg, seed=1, seconds=8.0)


def test_focal_refit_walks_past_its_local_window():
    # The benchmark's no_K scene, seed 1: the static camera (no K, true f = 0.6 x 1280 px, the guess
    # sqrt(w^2 + h^2) 1.67x that) is acquired 60-69 % off. Each later refit searches +-16 % around the
    # estimate, so without walking on (focal_walk_steps=0) the estimate only creeps down: 40 % off at 3 s,
    # 20.7 % at the end of the 8 s. Walking on downhill from a bound of the window (the refits from 80
    # tracked frames on) gives 18 % at 3 s and 0.5 % from 5.5 s on. Bound: 3 % (the focal target).
    sc = _no_k_scene_seed1()
    f_true = sc.ground_truth.cameras["static_noK"].K[0, 0]
    # (the acquisition's own focal search, acquire_focal_search, would fix this camera at once: off here; so is
    # the focal prior: the refits up to 80 frames agree on +58-69 % -- the wrong pair holds them there -- and
    # their fused information, sigma 1.4 %, then keeps the walk from leaving: 53 % off at the end)
    m = _stream_camera(sc, "static_noK", MatchingConfig(refit_budget_ms=0, acquire_focal_search=False, focal_prior=False))
    assert m.state.focal_estimated and abs(m.state.focal_px / f_true - 1) < 0.03


def test_acquisition_searches_the_focal_length_of_a_camera_without_K():
    # The same camera as above: acquired under the guess sqrt(w^2 + h^2) (1.67x the truth), it committed
    # one wrong pair (a LiDAR person it does not see, projected onto a neighbour) that pulled every refit
    # to +58-60 % (without the search: +60 % at 0.6 s and at 3 s, 32 wrong matches in 0.5-3 s). OptMatch on
    # the acquisition frame under 9 focal lengths over focal_range takes one whose best assignment costs
    # less than 0.8x the guess's: +1.4 % at 0.6 s, -2.6 % at 3 s, no wrong match.
    sc = _no_k_scene_seed1()
    ct = sc.ground_truth.cameras["static_noK"]
    m = CameraMatcher("static_noK", MatchingConfig(refit_budget_ms=0))
    wrong, early = 0, None
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        if f.camera_id != "static_noK":
            continue
        if f.t > 3.0:
            break
        est = m.process(f)
        pid = ct.detection_persons(f.seq)
        if f.t >= 0.5:
            wrong += sum(1 for lid, d in est.matches if pid[d] != lid)
        if early is None and f.t >= 0.6:
            early = m.state.focal_px / ct.K[0, 0] - 1
    assert abs(early) < 0.03 and abs(m.state.focal_px / ct.K[0, 0] - 1) < 0.05
    assert wrong == 0


def test_pose_filter_centre_state():
    # the centre-state filter: its covariance is the (rvec, tvec) covariance propagated to (rvec, centre) (checked
    # against finite differences); a hand-held camera (centre fixed, 1 deg rotation shake at 5 Hz) measured with
    # 5 cm / 0.3 deg noise comes out with its centre averaged over frames -- far below the per-frame noise --
    # while the rotation still follows the shake
    from freecap_core.matching import PoseFilter
    from freecap_core.pnp import rodrigues

    f = PoseFilter(2.0, 0.5, 0.1, centre=True)
    rng = np.random.default_rng(0)
    for _ in range(3):
        z = np.r_[rng.normal(0, 1, 3), rng.normal(0, 5, 3)]
        A = rng.normal(size=(6, 6))
        S = A @ A.T
        zs, Ss = f._to_state(z, S)
        r, t = z[:3], z[3:]
        c = -rodrigues(r).T @ t
        assert np.allclose(zs[3:], c)
        J = np.zeros((6, 6))
        J[:3, :3] = np.eye(3)
        J[3:, 3:] = -rodrigues(r).T
        for k in range(3):
            rp, rm = r.copy(), r.copy()
            rp[k] += 1e-6
            rm[k] -= 1e-6
            J[3:, k] = (rodrigues(rm).T @ t - rodrigues(rp).T @ t) / 2e-6
        assert np.allclose(Ss, J @ S @ J.T, rtol=1e-5, atol=1e-6)
        assert np.allclose(f._to_pose_vec(zs), z)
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
            Rm = rodrigues(rv)
            z = np.r_[rv, -Rm @ (centre + g.normal(0, 0.05, 3))]
            Jt = np.zeros((6, 6))  # the measurement covariance in (rvec, tvec) whose centre part is 5 cm per axis
            Jt[:3, :3] = np.eye(3)
            Jt[3:, 3:] = -Rm
            Sz = Jt @ S @ Jt.T
            if k == 0:
                filt.init(tt, z, Sz)
                continue
            out = filt.update(tt, z, Sz)
            Rf = rodrigues(out[:3])
            if k >= 30:
                c_err.append(np.linalg.norm(-Rf.T @ out[3:] - centre))
                r_err.append(np.degrees(Rotation.from_matrix(Rf @ R.T).magnitude()))
                r_shake.append(np.degrees(Rotation.from_matrix(R @ base.as_matrix().T).magnitude()))
        return np.median(c_err), np.median(r_err), np.median(r_shake)

    for seed in range(3):
        c_new, r_new, shake = run_filter(PoseFilter(2.0, 0.5, 0.1, centre=True), seed)
        c_old, _, _ = run_filter(PoseFilter(2.0, 2.0, 0.1), seed)
        # per-frame centre noise: 5 cm per axis (~8 cm in norm)
        assert c_new < 0.05 and c_new < 0.7 * c_old
        assert r_new < 0.6 * shake  # the rotation still follows the 1 deg shake


def test_focal_prior_holds_a_poorly_observed_focal_length():
    # ten_people_4cams seed 9, "cam1": a camera without K following one person at 5 m, seeing 2-3 people. Its
    # per-window focal objective is nearly flat (even with the true matches and clock: 1-2 % of cost between the
    # truth and +20 %), and at 2.8 s the walking refit followed it from +13.5 % to +106 %. Fusing the refits'
    # focal lengths (each weighted by its window's curvature) keeps it within the earlier windows' evidence.
    # (Acquisition retries off: with them this seed acquires later, on a path where the prior is not tested;
    # the extrapolation weighting too: with it the walk without the prior stops at +40 %.)
    from freecap_core.synthetic import build_scene, preset_config

    sc = build_scene(preset_config("ten_people_4cams", 8.0), seed=9, seconds=8.0)
    ct = sc.ground_truth.cameras["cam1"]
    assert not ct.reports_K
    out = {}
    for prior in (False, True):
        m = _stream_camera(sc, "cam1", MatchingConfig(refit_budget_ms=0, focal_prior=prior, acquire_retries=0,
                                                      extrapolation_tau_s=0.0), 3.2)
        out[prior] = m.state.focal_px / ct.K[0, 0] - 1
        if prior:
            g, info = m._f_prior
            assert abs(math.exp(g) - m.state.focal_px) < 1e-6 * m.state.focal_px and 20.0 < info < 1e4
    assert out[False] > 0.8  # without the prior: +106 %
    assert abs(out[True]) < 0.3  # with it: +23.5 %


def test_focal_prior_penalty_and_information():
    # the refit's focal search minimises its window's objective plus the prior; a strong prior at a wrong focal
    # length keeps the answer there, no prior lets it reach the truth; the returned information adds the
    # window's (chi^2 curvature) to the prior's, and a refit moving by more than the prior's reach keeps none
    sc = _no_k_scene_seed1()
    ct = sc.ground_truth.cameras["static_noK"]
    last = []
    m = _stream_camera(sc, "static_noK", MatchingConfig(refit_budget_ms=0), 3.0, lambda f, est: last.append(f))
    frame = last[-1]
    K = m._K_for(frame)
    f_true = float(ct.K[0, 0])
    recs = m._calib_records(m._offset + 0.05)
    lidar = m._lidar.snapshot()
    f0 = math.hypot(*frame.image_size)

    def refit(prior):
        steps = m._calibrate_steps(recs, lidar, K, m._offset, f0, True, False, False, focal_prior=prior)
        return run_steps(steps)

    _, f_free, _, info_free, _ = refit((math.log(f_true * 1.08), 0.0))
    assert abs(f_free / f_true - 1) < 0.05
    # no prior information: the 8 % move is beyond focal_prior_settle, so nothing is kept
    assert info_free[1] == 0.0
    _, f_held, _, info_held, _ = refit((math.log(f_true * 1.08), 1e6))
    assert abs(f_held / (f_true * 1.08) - 1) < 0.01
    assert info_held[1] > 1e6


def test_offset_prior_penalty_and_information():
    # the local offset search minimises its window's objective plus the fused offset; a strong prior 25 ms off
    # holds the answer there, a weak one lets the window reach the truth (a static camera with K, true offset
    # +250 ms); the returned information adds the window's chi^2 curvature, and a far move keeps none
    from services.offline.bench.matching import benchmark_scene

    sc = benchmark_scene("offset", 0)[0]
    ct = sc.ground_truth.cameras["static_p250"]
    assert ct.reports_K and ct.clock_offset_s == 0.25
    last = []
    m = _stream_camera(sc, "static_p250", MatchingConfig(refit_budget_ms=0), 3.0, lambda f, est: last.append(f))
    frame = last[-1]
    K = m._K_for(frame)
    recs = m._calib_records(m._offset + 0.05)
    lidar = m._lidar.snapshot()
    f0 = math.hypot(*frame.image_size)
    joint = m._pool_pose if m._pool.static else None

    def refit(prior, start):
        steps = m._calibrate_steps(recs, lidar, K, start, f0, False, True, False, joint=joint, offset_prior=prior)
        return run_steps(steps)

    off_free, _, _, _, info_free = refit((0.25, 1e-9), 0.25)
    assert abs(off_free - 0.25) < 0.015  # 10 ms here: the window's noise is correlated over frames
    assert info_free[1] > 1e3  # the window's information: a standard deviation of a few ms (1 / sqrt(info))
    off_held, _, _, _, info_held = refit((0.275, 1e9), 0.275)
    assert abs(off_held - 0.275) < 0.002 and info_held[1] > 1e9
    # a prior whose reach (2 sigma, at least 20 ms) the window's minimum falls outside of (the local search spans
    # +-40 ms around the current offset): no information is kept
    off_far, _, _, _, info_far = refit((0.35, 1e4), 0.25)
    assert abs(off_far - 0.35) > 0.05 and info_far == (off_far, 0.0)


def _stream_camera(sc, camera_id, config, t_max=None, each=None, blank=None):
    """Feed scene ``sc``'s LiDAR frames and camera ``camera_id``'s frames (camera clock up to ``t_max`` s) to a
    fresh matcher -> the matcher. ``each(frame, estimate)`` is called per camera frame; ``blank`` (t0, t1):
    frames whose true LiDAR time falls in it arrive with no detections (a blackout)."""
    m = CameraMatcher(camera_id, config)
    ct = sc.ground_truth.cameras[camera_id]
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        if f.camera_id != camera_id:
            continue
        if t_max is not None and f.t > t_max:
            break
        if blank is not None and blank[0] <= float(ct.t_lidar[f.seq]) < blank[1]:
            f = CameraKeypoints(f.camera_id, f.t, f.seq, f.image_size, np.zeros((0, 17, 2)), np.zeros((0, 17)), K=f.K)
        est = m.process(f)
        if each is not None:
            each(f, est)
    return m


def _people2_scene(seed):
    """The benchmark's 2-person scene: a static and an orbiting camera."""
    from services.offline.bench.matching import benchmark_scene

    return benchmark_scene("people2", seed)[0]


def test_a_coarse_re_search_keeps_a_calibrated_offset_against_a_barely_better_alias():
    # people2 seed 11, the static camera (clock offset 0): the re-search of the whole offset range 40 tracked
    # frames after the acquisition found +267 ms, 0.1 % cheaper than the best offset near the current +15 ms
    # (the true offset's cost is 0.8 % higher than both: two walking people's gait makes near-equal aliases).
    # The far minimum now has to be 10 % cheaper; it is not, and the offset stays near the truth.
    sc = _people2_scene(11)
    ct = sc.ground_truth.cameras["static0"]
    out = {}
    for check in (False, True):
        m = _stream_camera(sc, "static0", MatchingConfig(refit_budget_ms=0, offset_jump_check=check), 2.0)
        out[check] = m.state.clock_offset_s - ct.clock_offset_s
    assert out[False] > 0.2
    assert abs(out[True]) < 0.05


def test_a_static_camera_does_not_flip_to_a_mirrored_pose_that_fits_one_of_two_people():
    # people2 seed 5, the static camera: at 1.1 s the two people cross and neither matches for two frames; the
    # degrade search then found the mirrored camera (176 deg off, 14.6 m away) fitting one person with the other's
    # LiDAR track, and kept it for 0.6 s. A camera the pool holds static now takes a far pose from that search
    # only when it explains more than half of the people in view; otherwise it coasts on its pooled pose.
    sc = _people2_scene(5)
    ct = sc.ground_truth.cameras["static0"]
    centres = ct.center_world()
    out = {}
    for keep in (False, True):
        count = {"wrong": 0, "far": 0}

        def check(f, est, count=count):
            if f.t >= 1.0:
                pid = ct.detection_persons(f.seq)
                count["wrong"] += sum(1 for lid, d in est.matches if pid[d] != lid)
                if est.has_pose:
                    c = -est.R_cam_from_world.T @ est.t_cam_from_world
                    count["far"] += bool(np.linalg.norm(c - centres[f.seq]) > 2.0)

        # (offset prior off: with it this seed's offset is 6 instead of 31 ms at 0.8 s, and the crossing then
        # takes another path -- a degrade search pose 11 deg / 1.9 m off that explains both people; the
        # extrapolation weighting too: with it the crossing passes without a wrong match even without the rule)
        _stream_camera(sc, "static0", MatchingConfig(refit_budget_ms=0, degrade_static_near=keep, offset_prior=False,
                                                     extrapolation_tau_s=0.0), 2.0, check)
        out[keep] = (count["wrong"], count["far"])
    assert out[False][0] >= 10 and out[False][1] >= 10
    assert out[True] == (0, 0)


def _after_blackout(ct, t1):
    """A per-frame check for :func:`_stream_camera` -> (count, check): from true LiDAR time ``t1`` (the end of a
    blackout) on, camera ``ct``'s wrong matches, the delay of its first "ok" frame (s) and that frame's camera
    centre error (m)."""
    count = {"wrong": 0, "first_ok": None, "err": None}

    def check(f, est):
        tl = float(ct.t_lidar[f.seq])
        if tl < t1:
            return
        pid = ct.detection_persons(f.seq)
        count["wrong"] += sum(1 for lid, d in est.matches if pid[d] != lid)
        if count["first_ok"] is None and est.status == "ok":
            count["first_ok"] = tl - t1
            R, t = ct.R_cam_from_world[f.seq], ct.t_cam_from_world[f.seq]
            c = -est.R_cam_from_world.T @ est.t_cam_from_world
            count["err"] = float(np.linalg.norm(c + R.T @ t))

    return count, check


def test_a_re_acquisition_from_one_person_stays_near_the_pose_held_before_the_loss():
    # blackout seed 17, the orbiting camera: after the 2 s blackout it saw one of the 5 people, and the search
    # committed another LiDAR person under the mirrored camera (162 deg off, 12 m away) for 1.3 s (34 wrong
    # matches). A one-pair acquisition now has to be within 45 deg and 4 m of the pose held before the loss; the
    # camera waits for a second person instead (re-acquired 0.96 s after the blackout, no wrong match).
    from services.offline.bench.matching import benchmark_scene

    sc, opts = benchmark_scene("blackout", 17)
    t0, t1 = opts["blackout"]
    ct = sc.ground_truth.cameras["orbit0"]
    out = {}
    for near in (False, True):
        count, check = _after_blackout(ct, t1)
        # the camera clock equals the LiDAR's here (offset 0): stop at 6.5 s
        assert ct.clock_offset_s == 0.0
        # (re-locking on the camera's motion off: it now re-locks this camera before any one-pair search)
        _stream_camera(sc, "orbit0", MatchingConfig(refit_budget_ms=0, reacquire_single_near=near, relock_motion=False),
                       6.5, check, blank=(t0, t1))
        out[near] = (count["wrong"], count["first_ok"])
    assert out[False][0] >= 20
    assert out[True][0] == 0 and out[True][1] is not None and out[True][1] < 1.0


def test_an_acquisition_under_a_guessed_focal_length_that_explains_under_half_the_people_searches_again():
    # people10 seed 2, the follow camera without K (guessed focal length 43 % long): the search committed at
    # 0.11 s on a pose under which the tight gate matched 1 of the 3 usable people (a wrong pair). Such a
    # commit now drops its evidence and searches again (at most ``acquire_retries`` times). This seed's later
    # commit is still wrong (2 of 3 people, both misassigned): the check is about the mechanism; the gain was
    # measured over 20 benchmark seeds (docs/matching.md).
    from services.offline.bench.matching import benchmark_scene

    sc = benchmark_scene("people10", 2)[0]
    assert not sc.ground_truth.cameras["cam1"].reports_K
    first, retried = {}, {}
    for retries in (0, 2):
        seen = first[retries] = []

        def check(f, est, seen=seen):
            if est.status == "ok" and not seen:
                seen.append((f.t, len(est.matches)))

        m = _stream_camera(sc, "cam1", MatchingConfig(refit_budget_ms=0, acquire_retries=retries), 0.5, check)
        retried[retries] = m._acquire_retries
    (t0, n0), (t2, n2) = first[0][0], first[2][0]
    assert retried[0] == 0 and n0 == 1  # the commit without retries: one matched person of three
    assert retried[2] >= 1 and t2 > t0 and n2 >= 2  # searched again; its commit explains two or more


def test_the_guard_does_not_take_a_pose_metres_from_the_good_one_as_near_it():
    # people10 seed 18, the hand-held phone (K known): at 2.08 s two of its five people were missed, one of the
    # rest was not in the LiDAR's list and one detection was a false positive, so the tracked pose matched 2 of
    # 4 usable people and the guard searched. The search's pose was 3 deg but 2.2 m from the good pose of 0.03 s
    # before, paired 2 people wrongly, and was taken as "near" (angle only) for 1 s. Near now also means within
    # 1 m + 2 m/s x the good pose's age.
    from services.offline.bench.matching import benchmark_scene

    sc = benchmark_scene("people10", 18)[0]
    ct = sc.ground_truth.cameras["phone0"]
    assert ct.reports_K
    out = {}
    for near_m in (0.0, 1.0):
        count = {"wrong": 0, "right": 0}

        def check(f, est, count=count):
            if 2.0 <= float(ct.t_lidar[f.seq]) <= 3.0:
                pid = ct.detection_persons(f.seq)
                for lid, d in est.matches:
                    count["right" if pid[d] == lid else "wrong"] += 1

        # (offset prior off: with it this phone's clock offset differs by a few ms and the frame at 2.08 s goes
        # another way even without the centre check)
        _stream_camera(sc, "phone0", MatchingConfig(refit_budget_ms=0, guard_near_m=near_m, offset_prior=False), 3.1,
                       check)
        out[near_m] = count
    assert out[0.0]["wrong"] >= 30
    assert out[1.0]["wrong"] <= 3 and out[1.0]["right"] > out[0.0]["right"] + 30


def test_a_moving_camera_re_locks_on_its_motion_carried_through_a_blackout():
    # blackout seed 0, the orbiting camera: after the 2 s blackout the pose held before it is 13 deg and 1.8 m
    # off, so the camera used to search afresh (first "ok" 0.12 s after the blackout, 14 people missed). Its
    # straight-line motion over the 1.5 s before the loss, carried on to the frame and refined on the people it
    # matches, explains the first frame after the blackout.
    from services.offline.bench.matching import benchmark_scene

    sc, opts = benchmark_scene("blackout", 0)
    t0, t1 = opts["blackout"]
    ct = sc.ground_truth.cameras["orbit0"]
    assert ct.clock_offset_s == 0.0 and ct.trajectory == "orbit"
    out = {}
    for motion in (False, True):
        count, check = _after_blackout(ct, t1)
        _stream_camera(sc, "orbit0", MatchingConfig(refit_budget_ms=0, relock_motion=motion), 5.6, check,
                       blank=(t0, t1))
        out[motion] = count
    assert out[False]["first_ok"] >= 0.09
    assert out[True]["first_ok"] < 0.04 and out[True]["err"] < 0.3
    assert out[False]["wrong"] == 0 and out[True]["wrong"] == 0


def test_fit_motion_recovers_a_constant_velocity_and_ignores_a_short_history():
    # the filter states of tracked frames (rvec, camera centre): a camera turning 6 deg/s about z while its
    # centre moves 1 m/s along x, 30 fps for 1.5 s, with 5 mm / 0.05 deg noise
    rng = np.random.default_rng(3)
    m = CameraMatcher("c", MatchingConfig())
    w = np.array([0.0, 0.0, np.radians(6.0)])
    v = np.array([1.0, 0.0, 0.0])
    r0, c0 = np.array([0.1, 0.2, 0.3]), np.array([5.0, 2.0, 1.5])
    for k in range(46):
        t = k / 30.0
        z = np.concatenate([r0 + w * t + rng.normal(0, np.radians(0.05), 3), c0 + v * t + rng.normal(0, 0.005, 3)])
        m._state_hist.append((t, z))
    x, t_last = m._fit_motion()
    assert t_last == 45 / 30.0
    assert np.allclose(x[6:9], w, atol=np.radians(0.2)) and np.allclose(x[9:12], v, atol=0.02)
    assert np.allclose(x[3:6], c0 + v * t_last, atol=0.005)
    m._state_hist.clear()
    for k in range(8):
        m._state_hist.append((k / 30.0, np.zeros(6)))
    assert m._fit_motion() is None


def test_frames_past_the_newest_lidar_sweep_count_less():
    # LiDAR sweeps at 0.0 and 0.1 s: a camera frame between them is interpolated (factor 1); one 50 ms past
    # the newest sweep (camera clock + the estimated offset) has its pose variance doubled at tau = 50 ms
    m = CameraMatcher("cam0", MatchingConfig(extrapolation_tau_s=0.05))
    assert m._extrapolation_inflation(0.2) == 1.0  # no LiDAR yet
    J = np.zeros((1, 24, 3)) + np.array([5.0, 0.0, 1.0])
    for k, t in enumerate((0.0, 0.1)):
        m.add_lidar(LidarPersons("lidar0", t, k, np.array([1], np.int64), J, np.ones((1, 24)), J.mean(1)))
    assert m._extrapolation_inflation(0.05) == 1.0
    assert m._extrapolation_inflation(0.15) == pytest.approx(2.0)
    m._offset = 0.03  # the camera clock runs 30 ms behind the LiDAR's
    assert m._extrapolation_inflation(0.12) == pytest.approx(2.0)
    assert CameraMatcher("cam1", MatchingConfig(extrapolation_tau_s=0.0)).config.extrapolation_tau_s == 0.0
