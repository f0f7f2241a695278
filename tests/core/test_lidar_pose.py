"""The LiDAR pose model contract, the default model's accuracy on unseen scans, and the scan simulator."""

import json

import numpy as np
import pytest

from freecap_core.errors import ModelError, ShapeError
from freecap_core.lidar_people import PeopleFrame, normalise_points
from freecap_core.lidar_pose import (
    FacingConfig,
    LidarPersonsStage,
    LidarPoseEstimator,
    body_facing_xy,
    body_pose_facing_xy,
    body_pose_to_world,
    front_back_flip,
    front_back_flip_body_pose,
    point_count_groups,
    rot6d_to_rotvec,
    turn_persons_round,
)
from freecap_core.lidar_scan_sim import (
    RosetteScanConfig,
    ScanConfig,
    body_spheres,
    person_points,
    posed_people,
    scan_spheres,
)
from freecap_core.model_contract import shipped_model
from freecap_core.skeleton import template_joints


def _mean_plus_offsets_model(path, offsets, num_points=16):
    """A user model in the contract: joints = mean of the input points + fixed offsets (24, 3)."""
    import onnx
    from onnx import TensorProto, helper

    off = helper.make_tensor("off", TensorProto.FLOAT, [1, 24, 3], offsets.astype(np.float32).ravel().tolist())
    nodes = [
        helper.make_node("ReduceMean", ["points"], ["m"], axes=[1], keepdims=1),  # (B, 1, 3)
        helper.make_node("Add", ["m", "off"], ["joints"]),  # (B, 24, 3)
    ]
    graph = helper.make_graph(nodes, "mean_plus", [helper.make_tensor_value_info("points", TensorProto.FLOAT,
                                                                                 ["B", num_points, 3])],
                              [helper.make_tensor_value_info("joints", TensorProto.FLOAT, ["B", 24, 3])], [off])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    path.with_suffix(".json").write_text(json.dumps({"num_points": num_points}))


def test_user_model_drops_in_and_joints_come_back_to_the_world(tmp_path):
    rng = np.random.default_rng(0)
    offsets = template_joints(1.7)[:, [0, 2, 1]] - template_joints(1.7)[0, [0, 2, 1]]  # z-up-ish constant body
    _mean_plus_offsets_model(tmp_path / "user.onnx", offsets)
    est = LidarPoseEstimator(tmp_path / "user.onnx")
    assert est.num_points == 16
    people = [rng.normal(0, 0.2, (40, 3)) + [6.0, 4.0, -1.0], rng.normal(0, 0.2, (25, 3)) + [-3.0, -7.0, -0.8]]
    pts, cent, yaw = normalise_points(people, 16)
    frame = PeopleFrame("l0", 1.0, 3, np.array([5, 9]), cent, pts, yaw, np.array([40, 25]),
                        np.full(1, -1), np.array([0, 0, 1, 1.8]))
    out = est.persons(frame)
    # world joints = centroid + R(yaw) (mean of the sampled local points + offsets)
    for i in range(2):
        c, s = np.cos(yaw[i]), np.sin(yaw[i])
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
        want = cent[i] + (pts[i].mean(0) + offsets) @ R.T
        np.testing.assert_allclose(out.joints[i], want, atol=1e-5)  # float32 model arithmetic
    assert out.track_ids.tolist() == [5, 9] and out.t == 1.0 and out.seq == 3
    assert np.all((out.confidence > 0) & (out.confidence < 1))
    with pytest.raises(ShapeError):
        est.predict(np.zeros((2, 8, 3)))


def test_bad_model_files(tmp_path):
    with pytest.raises(ModelError):
        LidarPoseEstimator(tmp_path / "missing.onnx")
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ModelError):
        LidarPoseEstimator(tmp_path / "junk.onnx")


def test_scan_simulator_hits_surfaces():
    rng = np.random.default_rng(1)
    centre = np.array([[[5.0, 1.0, -1.0]]])
    cfg = ScanConfig(beams=64, range_noise_m=0.0, dropout=0.0, vfov_deg=(-25.0, 15.0))
    pts, lab = scan_spheres(centre, np.array([[0.3]]), ground_z_m=-1.8, config=cfg, rng=rng, full_ground=True)
    ball = pts[lab == 0, :3]
    assert len(ball) > 50
    np.testing.assert_allclose(np.linalg.norm(ball - centre[0, 0], axis=1), 0.3, atol=1e-6)
    # only the sensor-facing half is seen
    assert np.all((ball - centre[0, 0]) @ (-centre[0, 0] / np.linalg.norm(centre[0, 0])) > -1e-6)
    np.testing.assert_allclose(pts[lab == -1, 2], -1.8, atol=1e-5)
    # the ball shadows the ground behind it: rays through it (z -1.3..-0.7 m at 5.1 m) would
    # meet the ground 7.1-13 m out, so no ground returns there in the ball's azimuth
    g = pts[lab == -1, :3]
    az = np.arctan2(g[:, 1], g[:, 0]) - np.arctan2(1.0, 5.0)
    rg = np.linalg.norm(g[:, :2], axis=1)
    assert not np.any((np.abs(az) < 0.02) & (rg > 7.5) & (rg < 12.0))
    assert np.any((np.abs(az) < 0.02) & (rg < 6.5))  # in front of the shadow there is ground


def _heldout_scans(seed, n_scenes, beams, ranges):
    """Scans of people the model never saw (seed stream disjoint from training's)."""
    rng = np.random.default_rng(seed)
    sets, gts = [], []
    for _ in range(n_scenes):
        r = rng.uniform(*ranges, 2)
        b = rng.uniform(-np.pi, np.pi, 2)
        pos = np.c_[r * np.cos(b), r * np.sin(b)]
        ground = -rng.uniform(1.0, 2.5)
        joints, _, h = posed_people(rng, 2, ground_z_m=ground, positions_xy=pos)
        c, rad = body_spheres(joints, h, rng.uniform(0.9, 1.15, 2))
        pts, lab = scan_spheres(c, rad, ground_z_m=ground, config=ScanConfig(beams=beams), rng=rng)
        for p in range(2):
            pp = person_points(pts, lab, p, ground)
            if len(pp) >= 8:
                sets.append(pp)
                gts.append(joints[p])
    return sets, np.array(gts)


# Tolerances: the default model's root-relative MPJPE measured over 3 seeds each (seeds 424242+b,
# 1000+b, 2000+b; poses from the broadened sampler: 32 beams 56-61 mm, 64 beams 48-50 mm; the
# synthetic capsule walker at 6-10 m, seeds 3-5: 33-41 mm; v3 on the same scans: 57-62, 52-53,
# 35-44 mm; the 64-point model: 71-93, 72-81, 45-53 mm) plus a margin of ~18 mm for a retrained model.
TOL_32, TOL_64, TOL_SYN = 80.0, 70.0, 60.0


def _root_rel_mm(pred, gt):
    return 1000 * np.linalg.norm((pred - pred[:, :1]) - (gt - gt[:, :1]), axis=-1).mean(axis=1)


@pytest.mark.parametrize("beams,ranges,tol_mm", [(32, (3.0, 15.0), TOL_32), (64, (3.0, 15.0), TOL_64)])
def test_default_model_on_unseen_scans(beams, ranges, tol_mm):
    est = LidarPoseEstimator()
    sets, gts = _heldout_scans(424242 + beams, 40, beams, ranges)
    pts, cent, yaw = normalise_points(sets, est.num_points)
    local, _ = est.predict(pts)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    world = np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1], local[..., 2]],
                     -1) + cent[:, None]
    err = _root_rel_mm(world, gts)
    assert len(err) > 50 and err.mean() < tol_mm, err.mean()


def _rosette_scans(seed, n_scenes):
    """Scans of two people 3-15 m out inside a Mid-70-like rosette's view (the benchmark's scanner)."""
    rng = np.random.default_rng(seed)
    sets, gts = [], []
    for k in range(n_scenes):
        r, b = rng.uniform(3.0, 15.0, 2), rng.uniform(-0.5, 0.5, 2)
        ground = -rng.uniform(1.0, 2.5)
        joints, _, h = posed_people(rng, 2, ground_z_m=ground, positions_xy=np.c_[r * np.cos(b), r * np.sin(b)])
        c, rad = body_spheres(joints, h, rng.uniform(0.9, 1.15, 2))
        pts, lab = scan_spheres(c, rad, ground_z_m=ground, config=RosetteScanConfig(t0_s=0.1 * k), rng=rng)
        for p in range(2):
            pp = person_points(pts, lab, p, ground)
            if len(pp) >= 8:
                sets.append(pp)
                gts.append(joints[p])
    return sets, np.array(gts)


def _world_joints(est, sets):
    pts, cent, yaw = normalise_points(sets, est.num_points)
    local, _ = est.predict(pts)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    return np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1], local[..., 2]],
                    -1) + cent[:, None]


@pytest.mark.parametrize("seed", [515151, 616161])
def test_the_rosette_trained_v6_reads_unseen_rosette_scans_better_than_the_default(seed):
    # v6 saw drawn rosette scanners in training, v5 (v4's joints) spinning scans only; on the benchmark's
    # own Mid-70-like pattern (never drawn as such) v6 measured 145 / 158 mm, v5 151 / 168 (seeds 515151 / 616161)
    v6 = LidarPoseEstimator(shipped_model("lidar_pose_v6"))
    assert v6.metadata["version"] == 6 and v6.metadata["training"]["rosette_mix"] > 0
    sets, gts = _rosette_scans(seed, 40)
    e5 = _root_rel_mm(_world_joints(LidarPoseEstimator(), sets), gts).mean()
    e6 = _root_rel_mm(_world_joints(v6, sets), gts).mean()
    assert len(gts) > 60 and e6 < e5 - 3.0, (e5, e6)


def test_stage_on_a_synthetic_capsule_scene():
    """Bodies, motions and placement of freecap_core.synthetic, never seen in training."""
    from dataclasses import replace

    from freecap_core.synthetic import build_scene, preset_config

    scene = build_scene(replace(preset_config("single_walker", 4.0), lidar_beams=32), seed=3, seconds=4.0)
    gt = scene.ground_truth
    stage = LidarPersonsStage()
    ids, errs = set(), []
    for seq in range(len(gt.lidar_t)):
        sweep, _ = scene.lidar_sweep(seq)
        persons = stage.process(sweep)
        if sweep.t - gt.lidar_t[0] <= 2.05:
            continue
        assert persons.num_persons == 1
        ids.add(int(persons.track_ids[0]))
        errs.append(_root_rel_mm(persons.joints, gt.joints[seq][:1])[0])
    assert len(ids) == 1 and np.mean(errs) < TOL_SYN, np.mean(errs)


# ----------------------------------------------------------------- facing, mirror averaging, pose sampler
def test_facing_and_front_back_flip_of_posed_people():
    rng = np.random.default_rng(5)
    yaw = rng.uniform(-np.pi, np.pi, 12)
    joints, theta, h = posed_people(rng, 12, ground_z_m=-1.5, positions_xy=rng.uniform(-9, 9, (12, 2)),
                                    heights_m=np.full(12, 1.75), yaw_rad=yaw)
    f = body_facing_xy(joints)
    # heading_orientation: yaw 0 faces world -y, counter-clockwise; the hips/shoulders of varied
    # poses (gestures, twists, steps) turn the measured facing by up to ~35 deg (max seen 31)
    cos = np.sum(f * np.c_[np.sin(yaw), -np.cos(yaw)], axis=1)
    assert np.all(cos > np.cos(np.deg2rad(40))), cos
    flipped = front_back_flip(joints)
    np.testing.assert_allclose(body_facing_xy(flipped), -f, atol=1e-9)
    np.testing.assert_allclose(front_back_flip(flipped), joints, atol=1e-9)  # an involution
    np.testing.assert_allclose(flipped[:, 0], joints[:, 0], atol=1e-12)  # turned about the pelvis
    # a real body, not a mirror image: the same bone lengths (template bodies are symmetric)
    from freecap_core.skeleton import bone_lengths

    np.testing.assert_allclose(bone_lengths(flipped), bone_lengths(joints), atol=1e-9)
    # the local pose: forward kinematics of the flipped body_pose gives the flipped joints, exactly
    # when the hips and shoulders face the pelvis's way (upright pelvis, no spine or collar turn)
    from freecap_core.kinematics import forward_kinematics, heading_orientation
    from freecap_core.lidar_scan_sim import random_body_pose
    from freecap_core.skeleton import template_offsets

    th = random_body_pose(rng, 12)
    th[:, [3, 6, 9, 13, 14]] = 0.0
    th[:, 0] = heading_orientation(yaw)
    off = template_offsets(np.full(12, 1.75))
    j = forward_kinematics(th, joints[:, 0], off)
    fk = forward_kinematics(front_back_flip_body_pose(th), joints[:, 0], off)
    np.testing.assert_allclose(fk, front_back_flip(j), atol=1e-9)


def _asymmetric_body_facing_sensor():
    """Joints (24, 3) in the model frame: a template body facing -x (the sensor), left arm raised."""
    from freecap_core.kinematics import forward_kinematics, heading_orientation
    from freecap_core.skeleton import template_offsets

    th = np.zeros((1, 24, 3))
    th[0, 0] = heading_orientation(-np.pi / 2)  # yaw 0 faces -y; -pi/2 turns it to face -x
    th[0, 16, 2] = 1.0  # left shoulder up
    return forward_kinematics(th, np.zeros((1, 3)), template_offsets(1.7))[0]


def test_mirror_average_mirrors_back_and_averages(tmp_path):
    from freecap_core.skeleton import SMPL_MIRROR

    off = _asymmetric_body_facing_sensor()
    assert body_facing_xy(off) @ [-1.0, 0.0] > 0.99
    _mean_plus_offsets_model(tmp_path / "user.onnx", off)
    rng = np.random.default_rng(2)
    pts = rng.normal(0, 0.2, (3, 16, 3)).astype(np.float32)
    direct, _ = LidarPoseEstimator(tmp_path / "user.onnx").predict(pts)
    est = LidarPoseEstimator(tmp_path / "user.onnx", mirror_average=True)
    assert est.mirror_average and not LidarPoseEstimator(tmp_path / "user.onnx").mirror_average
    avg, _ = est.predict(pts)
    # the mirrored pass sees mirror(points): mean(mirror) + off; mirrored back: mean + mirror(off),
    # facing the sensor as well (a y-mirror keeps a body facing -x facing -x): no flip involved
    mirrored_off = off[SMPL_MIRROR] * [1.0, -1.0, 1.0]
    want = pts.mean(1)[:, None] + 0.5 * (off + mirrored_off)
    np.testing.assert_allclose(avg, want, atol=1e-5)  # float32 model arithmetic
    np.testing.assert_allclose(direct, pts.mean(1)[:, None] + off, atol=1e-5)
    # the averaged body is left/right symmetric: both arms half raised
    np.testing.assert_allclose(avg[:, 20, 2], avg[:, 21, 2], atol=1e-5)


class _FixedBodyEstimator:
    """A stand-in pose model: every person gets ``body`` (24, 3, world offsets from the centroid),
    turned round (front_back_flip) in the sweeps listed in ``flip_seq``."""

    def __init__(self, body, flip_seq=()):
        self.num_points = 64
        self.body = body
        self.flip_seq = set(flip_seq)

    def persons(self, frame):
        from freecap_core.frames import LidarPersons

        b = front_back_flip(self.body) if frame.seq in self.flip_seq else self.body
        joints = frame.centroids[:, None, :] + b[None]
        n = frame.num_persons
        return LidarPersons(frame.sensor_id, frame.t, frame.seq, frame.track_ids, joints, np.full((n, 24), 0.5),
                            frame.centroids)


def _one_person_sweeps(seed, xy_of_t, yaw, seconds=6.0, hz=10.0):
    from freecap_core.frames import LidarSweep

    rng = np.random.default_rng(seed)
    for k in range(int(seconds * hz)):
        t = k / hz
        j, _, h = posed_people(rng, 1, ground_z_m=-1.6, positions_xy=np.array([xy_of_t(t)]), heights_m=[1.75],
                               yaw_rad=[yaw], kinds=("walk",))
        c, r = body_spheres(j, h)
        pts, _ = scan_spheres(c, r, ground_z_m=-1.6, config=ScanConfig(beams=32), rng=rng, full_ground=True)
        yield LidarSweep("l0", t, k, pts)


def test_stage_turns_round_a_walker_seen_backwards():
    # the walker heads +y (yaw pi/2 faces +x ... so yaw = pi faces +y); the stand-in model always
    # answers a body facing -y: once the track's speed (alpha-beta) passes 0.6 m/s, every answer
    # is turned to face the walking direction
    body = _asymmetric_body_facing_sensor()
    body = body @ np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]).T  # now facing -y
    assert body_facing_xy(body) @ [0.0, -1.0] > 0.99
    stage = LidarPersonsStage(_FixedBodyEstimator(body))
    facing = []
    for sweep in _one_person_sweeps(1, lambda t: (7.0, -3.0 + 1.2 * t), np.pi):
        out = stage.process(sweep)
        if sweep.t > 3.0:  # background learnt (2 s), track velocity settled
            assert out.num_persons == 1
            facing.append(body_facing_xy(out.joints[0]))
    assert np.all(np.asarray(facing) @ [0.0, 1.0] > 0.99)
    assert stage.stats["facing_flips"] >= len(facing)
    # disabled: the answers stay as the model gave them
    from freecap_core.lidar_pose import FacingConfig

    stage = LidarPersonsStage(_FixedBodyEstimator(body), facing=FacingConfig(enabled=False))
    outs = [stage.process(s) for s in _one_person_sweeps(1, lambda t: (7.0, -3.0 + 1.2 * t), np.pi)]
    assert all(body_facing_xy(o.joints[0]) @ [0.0, -1.0] > 0.99 for o in outs[30:])
    assert stage.stats["facing_flips"] == 0


def test_stage_keeps_a_standing_persons_majority_facing():
    # standing still (no walking cue); the stand-in model turns round in 30 % of the sweeps: once
    # the model's own votes (0.5 per s) reach the evidence threshold (0.5) the minority answers
    # are turned back, so after 3 s every answer faces the majority way
    rng = np.random.default_rng(4)
    flip_seq = np.flatnonzero(rng.random(60) < 0.3)
    body = _asymmetric_body_facing_sensor()  # faces -x, towards the sensor at the origin
    stage = LidarPersonsStage(_FixedBodyEstimator(body, flip_seq))
    ok = []
    for sweep in _one_person_sweeps(2, lambda t: (8.0, 0.5), -np.pi / 2):
        out = stage.process(sweep)
        if sweep.t > 3.0 and out.num_persons:
            ok.append(body_facing_xy(out.joints[0]) @ [-1.0, 0.0] > 0.99)
    assert len(ok) >= 25 and all(ok), ok
    assert stage.stats["facing_flips"] > 0


def test_random_arms_cover_the_reachable_cone():
    from freecap_core.kinematics import forward_kinematics
    from freecap_core.lidar_scan_sim import random_arms
    from freecap_core.skeleton import template_offsets

    rng = np.random.default_rng(8)
    n = 4000
    th = np.zeros((n, 24, 3))
    th[:, [16, 17, 18, 19]] = random_arms(rng, n)
    j = forward_kinematics(th, np.zeros((n, 3)), template_offsets(1.7))
    # template axes: x left, y up, z forward
    for s, side in ((16, 1.0), (17, -1.0)):
        d = j[:, s + 2] - j[:, s]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        elev = np.degrees(np.arccos(-d[:, 1]))  # from hanging straight down: sampled 2.9-171.9 deg,
        assert elev.min() > 0.5 and elev.max() < 174.5 and np.percentile(elev, 90) > 140  # +-2.5 rest tilt
        psi = np.degrees(np.arctan2(d[:, 2], side * d[:, 0]))  # 0 lateral, 90 forward
        # sampled -28.6..131.8 deg; measured away from straight down/up (where the horizontal
        # direction is ill-defined), with 3 deg for the template's upper arm being ~2 deg off +x
        side_on = (elev > 40) & (elev < 140)
        assert -31.6 < psi[side_on].min() < -20 and 120 < psi[side_on].max() < 134.8, (psi[side_on].min(),
                                                                                        psi[side_on].max())
        # elbows bend 0-138 deg (+ the template's rest forearm, ~4 deg off the upper arm's line)
        u, f = j[:, s + 2] - j[:, s], j[:, s + 4] - j[:, s + 2]
        bend = np.degrees(np.arccos(np.sum(u * f, 1) / np.linalg.norm(u, axis=1) / np.linalg.norm(f, axis=1)))
        assert bend.max() < 142.5 and np.percentile(bend, 90) > 100
    # about 30 % mirror each other (within the sampler's float noise)
    sym = np.linalg.norm(j[:, 20] * [-1, 1, 1] - j[:, 21], axis=1) < 1e-9
    assert 0.26 < sym.mean() < 0.34


def test_pose_sampler_options():
    from freecap_core.kinematics import forward_kinematics
    from freecap_core.lidar_scan_sim import random_body_pose, random_bone_scale, random_build
    from freecap_core.skeleton import bone_lengths, template_offsets

    rng = np.random.default_rng(9)
    with pytest.raises(ShapeError):
        random_body_pose(rng, 3, kinds=("moonwalk",))
    scale = random_bone_scale(rng, 5)
    assert scale.shape == (5, 23) and np.all((scale > 0.7) & (scale < 1.4))
    np.testing.assert_allclose(scale[:, 3], scale[:, 4])  # left and right knees alike
    th = random_body_pose(rng, 5, kinds=("run", "step"))
    L = bone_lengths(forward_kinematics(th, np.zeros((5, 3)), template_offsets(np.full(5, 1.7), scale)))
    L0 = bone_lengths(forward_kinematics(th, np.zeros((5, 3)), template_offsets(np.full(5, 1.7))))
    np.testing.assert_allclose(L / L0, scale, rtol=1e-9)
    j, _, h = posed_people(rng, 5, ground_z_m=-1.0, positions_xy=np.zeros((5, 2)))
    shape = random_build(rng, 5)
    c0, r0 = body_spheres(j, h)
    c1, r1 = body_spheres(j, h, shape=shape)
    assert shape.shape == r0.shape and np.all((shape > 0.5) & (shape < 2.0))
    np.testing.assert_allclose(r1, r0 * shape)
    np.testing.assert_allclose(c1, c0)


def _walk_stop_turn_sweeps(seed, hz=10.0):
    """A person walks +y at 1.2 m/s for 4 s, stops, turns round on the spot over 1 s (t 4.5-5.5 s) and
    stands until 8 s; yields (sweep, true facing (2,)). Scans of the scan simulator, 32 beams, 8 m out."""
    from freecap_core.frames import LidarSweep

    rng = np.random.default_rng(seed)
    for k in range(int(8.0 * hz)):
        t = k / hz
        y = -3.0 + 1.2 * min(t, 4.0)
        yaw = np.pi + np.pi * np.clip((t - 4.5) / 1.0, 0.0, 1.0)  # yaw pi faces +y; 2 pi faces -y
        j, _, h = posed_people(rng, 1, ground_z_m=-1.6, positions_xy=np.array([[8.0, y]]), heights_m=[1.75],
                               yaw_rad=[yaw], kinds=("walk",) if t < 4.0 else ("stand",))
        c, r = body_spheres(j, h)
        pts, _ = scan_spheres(c, r, ground_z_m=-1.6, config=ScanConfig(beams=32), rng=rng, full_ground=True)
        yield LidarSweep("l0", t, k, pts), body_facing_xy(j[0])


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_a_turn_on_the_spot_is_refaced_within_a_second(seed):
    # the walked heading (+y) is kept when the person stops; the tracked heading follows the
    # turn, so from 1 s after the turn ends (t >= 6.5 s) every estimate faces the true way (-y).
    # The old walking memory kept +y for up to 18 s here (it fails this test). Seeds 11-13: every
    # sweep faces the right way through the turn and after it (measured); 1 s is the requirement.
    stage = LidarPersonsStage(LidarPoseEstimator())
    right = {}
    for sweep, facing in _walk_stop_turn_sweeps(seed):
        out = stage.process(sweep)
        if out.num_persons == 1:
            right[round(sweep.t, 1)] = float(body_facing_xy(out.joints[0]) @ facing) > 0.0
    after = [ok for t, ok in right.items() if t >= 6.5]
    assert len(after) >= 12 and all(after), right
    walking = [ok for t, ok in right.items() if 2.5 <= t < 4.5]  # walked heading, then standing still
    assert all(walking), right


def _contract_model(path, *, in_shape=("B", 16, 3), outputs=(("joints", ("B", 24, 3)),), sidecar=None):
    """An ONNX file with one float input and float outputs of the given declared shapes (values: zeros)."""
    import onnx
    from onnx import TensorProto, helper

    nodes, outs = [], []
    for name, shape in outputs:
        nodes.append(helper.make_node("ConstantOfShape", ["shape_" + name], [name]))
        outs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, list(shape)))
    inits = [helper.make_tensor("shape_" + name, TensorProto.INT64, [len(shape)],
                                [1 if isinstance(d, str) else d for d in shape]) for name, shape in outputs]
    # the input must be used for onnxruntime to keep it: points -> ReduceSum -> a dummy output
    nodes.append(helper.make_node("ReduceSum", ["points"], ["unused"], keepdims=0))
    outs.append(helper.make_tensor_value_info("unused", TensorProto.FLOAT, []))
    graph = helper.make_graph(nodes, "contract", [helper.make_tensor_value_info("points", TensorProto.FLOAT,
                                                                                list(in_shape))], outs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    if sidecar is not None:
        path.with_suffix(".json").write_text(json.dumps(sidecar))
    return path


@pytest.mark.parametrize("kind, kwargs, message", [
    ("4 channels", dict(in_shape=("B", 16, 4)), "the contract is float32 \\(B, N, 3\\)"),
    ("17 joints", dict(outputs=(("joints", ("B", 17, 3)),)), "joints"),
    ("body pose of 5", dict(outputs=(("joints", ("B", 24, 3)), ("body_pose", ("B", 24, 5)))), "body pose"),
    ("sigma alone", dict(outputs=(("joints", ("B", 24, 3)), ("body_pose_sigma", ("B", 24)))), "without a body pose"),
    ("sidecar names a missing output", dict(sidecar={"body_pose_output": "theta"}), "'theta'"),
    ("sidecar disagrees on points", dict(sidecar={"num_points": 32}), "num_points 32"),
    ("set input on a fixed point axis", dict(sidecar={"set_input": {"multiple_of": 2}}), "fixed at 16"),
    ("set input not dividing num_points", dict(in_shape=("B", "N", 3), sidecar={"num_points": 16,
                                                                              "set_input": {"multiple_of": 5}}),
     "dividing num_points 16"),
    ("set input chunks too large", dict(in_shape=("B", "N", 3), sidecar={"num_points": 256,
                                                                       "set_input": {"multiple_of": 2}}),
     "chunks of 128 points"),
])
def test_a_wrong_model_file_gives_a_clear_model_error(tmp_path, kind, kwargs, message):
    path = _contract_model(tmp_path / "m.onnx", **kwargs)
    with pytest.raises(ModelError, match=message):
        LidarPoseEstimator(path)


def test_the_contract_reads_body_pose_outputs(tmp_path):
    est = LidarPoseEstimator(_contract_model(tmp_path / "a.onnx", outputs=(
        ("joints", ("B", 24, 3)), ("body_pose_6d", ("B", 24, 6)), ("body_pose_sigma", ("B", 24)))))
    c = est.contract
    assert (c.body_pose_output, c.body_pose_format, c.body_pose_sigma_output) == ("body_pose_6d", "rot6d",
                                                                                 "body_pose_sigma")
    est = LidarPoseEstimator(_contract_model(tmp_path / "b.onnx", outputs=(
        ("joints", ("B", 24, 3)), ("body_pose", ("B", 24, 3)))))
    assert (est.contract.body_pose_format, est.contract.body_pose_sigma_output) == ("rotvec", None)
    # the committed default keeps the contract
    default = LidarPoseEstimator()
    assert default.contract.joints_output == "joints" and default.num_points == 96


def test_people_of_few_points_run_on_their_distinct_points_with_the_same_answers():
    # the committed model is a set model (per-point layers, maxima over the points): a person with fewer points
    # than its 96 runs on those alone, in groups of sizes 32 / 64 / 96 -- and gets the bits it gets on all 96
    est = LidarPoseEstimator()
    assert est.set_input_multiple == 2
    rng = np.random.default_rng(3)
    sizes = [9, 20, 31, 33, 60, 64, 65, 95, 96, 150, 12, 25, 18, 14]  # every size group, and its edges
    people = [rng.uniform(-1, 1, (n, 3)) * [0.25, 0.25, 0.85] + [5.0 + i, 2.0, -0.9] for i, n in enumerate(sizes)]
    pts, _, _ = normalise_points(people, est.num_points)
    distinct = np.array(sizes)
    assert len(point_count_groups(np.r_[distinct, distinct], est.num_points)) > 1  # it does split this batch
    fast = est.predict_with_sigma(pts, distinct=distinct)
    full = est.predict_with_sigma(pts)
    for a, b in zip(fast, full):
        np.testing.assert_array_equal(a, b)
    one_by_one = [est.predict_with_sigma(pts[i:i + 1], distinct=distinct[i:i + 1])[0][0] for i in range(len(sizes))]
    np.testing.assert_array_equal(np.array(one_by_one), full[0])  # each person's answer is its own alone
    with pytest.raises(ShapeError):
        est.predict(pts, distinct=distinct[:3])


def test_point_count_groups_split_only_where_the_saved_points_pay_for_the_call():
    assert point_count_groups(np.array([96, 96, 10]), 96, call_cost=64) == [(96, None)]  # 64 < 64 + 64 saved
    groups = point_count_groups(np.array([10, 96, 10, 10, 70]), 96, call_cost=64)
    assert [(n, r.tolist()) for n, r in groups] == [(96, [1, 4]), (32, [0, 2, 3])]
    assert point_count_groups(np.array([10, 20]), 96, call_cost=64) == [(32, None)]  # one call, fewer points
    assert point_count_groups(np.array([0, 500]), 96)[0][0] == 96  # no points / more than the model's: all 96


def _twist_deg(theta, joint, child):
    """Twist (..., ) degrees of local rotations theta (..., 24, 3) about the template bone joint -> child."""
    from scipy.spatial.transform import Rotation

    from freecap_core.skeleton import template_offsets

    axis = template_offsets(1.7)[child] / np.linalg.norm(template_offsets(1.7)[child])
    q = Rotation.from_rotvec(theta[:, joint]).as_quat()  # x, y, z, w
    return np.degrees(2 * np.arctan2(q[:, :3] @ axis, q[:, 3]))


def test_the_body_pose_prior_recovers_joint_angles_on_a_seeded_scene():
    # 40 scenes of 2 people (gesture / walk / step poses) at 4-12 m, 32 beams, seed 5 (a stream
    # the model never saw): the solver on the model's joints (true bone lengths), with and
    # without the model's body pose as its prior. Measured (seeds 5, 6): LiveHPS Ang Err 13.1 /
    # 13.5 deg with the prior, 15.8 / 15.7 without; median twist error about the bone: hips 0.8-1.2
    # deg (0.8-1.9 without), elbows 1.1-1.5 (0.5-0.6 without), shoulders 7.6-9.1 (2.2-2.8 without:
    # with the elbow bent the joints show the upper arm's twist better than v5's head does).
    from freecap_core import metrics as M
    from freecap_core.frames import FusedPersons
    from freecap_core.skeleton import bone_lengths
    from freecap_core.smpl_solver import SmplSolver

    rng = np.random.default_rng(5)
    est = LidarPoseEstimator()
    assert est.contract.body_pose_output is not None, "the default model gives a body pose"
    truth, with_prior, without = [], [], []
    for s in range(40):
        r, b = rng.uniform(4, 12, 2), rng.uniform(-np.pi, np.pi, 2)
        ground = -rng.uniform(1.0, 2.5)
        joints, theta, h = posed_people(rng, 2, ground_z_m=ground, positions_xy=np.c_[r * np.cos(b), r * np.sin(b)],
                                        kinds=("gesture", "walk", "step"))
        c, rad = body_spheres(joints, h, rng.uniform(0.9, 1.15, 2))
        pts, lab = scan_spheres(c, rad, ground_z_m=ground, config=ScanConfig(beams=32), rng=rng)
        sets = [person_points(pts, lab, p, ground) for p in range(2)]
        keep = [p for p in range(2) if len(sets[p]) >= 8]
        if not keep:
            continue
        norm, cent, yaw = normalise_points([sets[p] for p in keep], est.num_points)
        frame = PeopleFrame("l0", 0.0, s, np.arange(len(keep)), cent, norm, yaw,
                            np.array([len(sets[p]) for p in keep]), np.full(1, -1), np.array([0, 0, 1, -ground]))
        out = est.persons(frame)
        ell = bone_lengths(joints[keep])
        ids = np.arange(len(keep))
        fused = FusedPersons(0.0, s, ids, out.joints, out.confidence, ell, (), out.body_pose, out.body_pose_sigma_rad)
        with_prior.append(np.stack([p.theta for p in SmplSolver().process(fused).persons]))
        fused0 = FusedPersons(0.0, s, ids, out.joints, out.confidence, ell)
        without.append(np.stack([p.theta for p in SmplSolver().process(fused0).persons]))
        truth.append(theta[keep])
    T, W, W0 = (np.concatenate(a) for a in (truth, with_prior, without))
    assert len(T) >= 70
    ang, ang0 = M.ang_err_livehps_deg(W, T), M.ang_err_livehps_deg(W0, T)
    assert ang < 14.5 and ang < ang0 - 1.5, (ang, ang0)

    def twist_err(th, j, child):
        return float(np.median(np.abs((_twist_deg(th, j, child) - _twist_deg(T, j, child) + 180) % 360 - 180)))

    for j, child in ((1, 4), (2, 5), (18, 20), (19, 21)):  # hips, elbows
        assert twist_err(W, j, child) < 2.5
    for j, child in ((16, 18), (17, 19)):  # shoulders
        assert twist_err(W, j, child) < 12.0


def _rot6d_to_rotvec_reference(a6):
    """Reference: 6-D -> axis-angle the direct way (np.cross, np.linalg.norm, the four Shepperd candidates
    stacked and the chosen one taken): the post-processing as it was before it was written with fewer calls."""
    a1, a2 = a6[..., 0:3], a6[..., 3:6]
    b1 = a1 / np.maximum(np.linalg.norm(a1, axis=-1, keepdims=True), 1e-9)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), 1e-9)
    R = np.stack([b1, b2, np.cross(b1, b2)], axis=-1)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    cands = np.stack([
        np.stack([1 + 2 * r00 - tr, R[..., 1, 0] + R[..., 0, 1], R[..., 2, 0] + R[..., 0, 2],
                  R[..., 2, 1] - R[..., 1, 2]], axis=-1),
        np.stack([R[..., 1, 0] + R[..., 0, 1], 1 + 2 * r11 - tr, R[..., 2, 1] + R[..., 1, 2],
                  R[..., 0, 2] - R[..., 2, 0]], axis=-1),
        np.stack([R[..., 2, 0] + R[..., 0, 2], R[..., 2, 1] + R[..., 1, 2], 1 + 2 * r22 - tr,
                  R[..., 1, 0] - R[..., 0, 1]], axis=-1),
        np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1],
                  1 + tr], axis=-1),
    ], axis=-2)
    choice = np.argmax(np.stack([r00, r11, r22, tr], axis=-1), axis=-1)
    q = np.take_along_axis(cands, choice[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[..., 3:] < 0, -q, q)
    angle = 2.0 * np.arctan2(np.linalg.norm(q[..., :3], axis=-1), q[..., 3])
    small = angle < 1e-3
    a = np.where(small, 1.0, angle)
    scale = np.where(small, 2.0 + angle ** 2 / 12.0 + 7.0 * angle ** 4 / 2880.0, a / np.sin(a / 2.0))
    return scale[..., None] * q[..., :3]


def test_rot6d_to_rotvec_is_the_direct_computation_to_the_bit():
    # the post-processing's fewer-call rewrite (shared quaternion terms, the cross product and norms written
    # out) does the same float operations as the direct way: equal to the bit, on random and edge rotations,
    # unnormalised 6-D input and a (B, 24, 6) batch as the model gives it
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(12)
    rv = rng.normal(size=(480, 3))
    rv *= (rng.uniform(0.0, np.pi, 480) / np.linalg.norm(rv, axis=1))[:, None]
    rv[:40] *= 1e-6
    rv[40:80] *= (np.pi - 1e-9) / np.linalg.norm(rv[40:80], axis=1)[:, None]
    R = Rotation.from_rotvec(rv).as_matrix()
    a6 = np.concatenate([R[..., 0], R[..., 1]], axis=-1) * rng.uniform(0.5, 2.0, (480, 1))
    a6[80:] += rng.normal(0.0, 0.05, (400, 6))  # not orthonormal, as a network's output is not
    a6 = a6.reshape(20, 24, 6)
    np.testing.assert_array_equal(rot6d_to_rotvec(a6), _rot6d_to_rotvec_reference(a6))


def test_rotation_conversions_agree_with_scipy_to_the_last_bits():
    # the numpy conversions of the pose post-processing against scipy.spatial.transform, on random
    # rotations and the edge cases: near 0 (series), near and at 180 deg (axis from the diagonal)
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    rv = rng.normal(size=(600, 3))
    rv *= (rng.uniform(0.0, np.pi, 600) / np.linalg.norm(rv, axis=1))[:, None]
    rv[:50] *= 1e-7
    rv[50:100] *= (np.pi - 1e-9) / np.linalg.norm(rv[50:100], axis=1)[:, None]
    rv[100:103] = [[np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi]]
    R = Rotation.from_rotvec(rv).as_matrix()
    a6 = np.concatenate([R[..., 0], R[..., 1]], axis=-1) * rng.uniform(0.5, 2.0, (600, 1))  # unnormalised 6-D
    back = Rotation.from_rotvec(rot6d_to_rotvec(a6)).as_matrix()
    np.testing.assert_allclose(back, R, atol=1e-12)
    bp = rv[:576].reshape(24, 24, 3)
    yaw = rng.uniform(-np.pi, np.pi, 24)
    world = body_pose_to_world(bp, yaw)
    want = (Rotation.from_rotvec(np.c_[np.zeros((24, 2)), yaw]) * Rotation.from_rotvec(bp[:, 0])).as_matrix()
    np.testing.assert_allclose(Rotation.from_rotvec(world[:, 0]).as_matrix(), want, atol=1e-12)
    np.testing.assert_array_equal(world[:, 1:], bp[:, 1:])
    f = body_pose_facing_xy(bp)
    g = Rotation.from_rotvec(bp[:, 0]).apply([0.0, 0.0, 1.0])[:, :2]
    np.testing.assert_allclose(f, g / np.linalg.norm(g, axis=1, keepdims=True), atol=1e-12)
    twice = front_back_flip_body_pose(front_back_flip_body_pose(bp))
    np.testing.assert_allclose(Rotation.from_rotvec(twice.reshape(-1, 3)).as_matrix(),
                               Rotation.from_rotvec(bp.reshape(-1, 3)).as_matrix(), atol=1e-12)


def test_a_walker_back_from_an_occlusion_is_not_turned_round_by_drifting_estimates():
    # a walker heads +y at 1.2 m/s, is unseen for 0.5 s (an occlusion), and comes back with the
    # track's speed lagging at 0.45 m/s (under the 0.6 m/s that starts a walk) while the model's
    # answers drift 60 -> 100 -> 140 deg off and come back. For FacingConfig.after_gap_s after a
    # gap a walk goes on down to walk_stop_mps (0.3 m/s), so the axis stays the walking direction
    # and no answer comes out facing backwards; before, the heading followed the drift like a turn
    # on the spot and then faced -y (crowd20 at 64 beams, a walker out of a crowd)
    from freecap_core.frames import LidarPersons

    base = _asymmetric_body_facing_sensor()  # faces -x (angle pi)

    def facing(angle):
        a = angle - np.pi
        rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        return base @ rz.T

    drift = {25: 60, 26: 100, 27: 140}
    stage = LidarPersonsStage(_FixedBodyEstimator(base))
    out_facing = []
    for k in [*range(20), *range(25, 45)]:  # sweeps 20-24 unseen
        speed = 1.2 if k < 20 else 0.45
        c = np.array([[7.0, -3.0 + 0.12 * k, 0.0]])
        frame = PeopleFrame("l0", 0.1 * k, k, np.array([1]), c, np.zeros((1, 64, 3), np.float32), np.zeros(1),
                            np.array([100]), np.zeros(0, np.int64), np.array([0.0, 0.0, 1.0, 1.6]),
                            np.array([[0.0, speed]]))
        joints = c[:, None] + facing(np.pi / 2 + np.deg2rad(drift.get(k, 0)))[None]
        persons = LidarPersons("l0", 0.1 * k, k, np.array([1]), joints, np.full((1, 24), 0.5), c)
        out_facing.append(body_facing_xy(stage.resolve_facing(frame, persons).joints[0]) @ [0.0, 1.0])
    assert min(out_facing) > -0.2 and all(f > 0.99 for f in out_facing[23:]), np.round(out_facing, 2)


def _facing_flips_reference(cfg, state, t, track_ids, fwd, vel):
    """Reference: the per-track facing rule of FacingConfig, numpy throughout (as the stage was written before its
    loop moved to Python scalars). ``state`` maps track id -> [heading, evidence, t, fast_since, back_at]."""
    speed = np.linalg.norm(vel, axis=1)
    flip = np.zeros(len(track_ids), bool)
    for k in [k for k, v in state.items() if t - v[2] > cfg.forget_after_s]:
        del state[k]
    for i, tid in enumerate(track_ids):
        f = fwd[i]
        if tid not in state:
            if not np.any(f):
                continue
            state[tid] = [f.copy(), 0.0, t - 0.1, None, -np.inf]
        h, ev, t_last, fast_since, back_at = state[tid]
        back_at = t if t - t_last >= cfg.gap_s else back_at
        after_gap = t - back_at <= cfg.after_gap_s and fast_since is not None
        fast = speed[i] >= (cfg.walk_stop_mps if after_gap else cfg.walk_speed_mps)
        since = (fast_since if fast_since is not None else t) if fast else None
        walking = fast and t - since >= cfg.walk_min_s - 1e-9
        dt = float(np.clip(t - t_last, 0.02, 0.5))
        e = ev
        if walking or np.any(f):
            a = vel[i] / speed[i] if walking else f
            near = a if float(a @ h) >= 0.0 else -a
            h = h + (1.0 - np.exp(-dt / cfg.axis_tau_s)) * (near - h)
            h = h / max(float(np.linalg.norm(h)), 1e-9)
            e = ev + cfg.model_weight * dt * np.sign(float(f @ h))
        if walking:
            e += cfg.walk_weight * dt * np.sign(float(vel[i] @ h))
        e = float(np.clip(e, -cfg.max_evidence_s, cfg.max_evidence_s))
        if e < -cfg.flip_evidence_s:
            h, e = -h, -e
        state[tid] = [h, e, t, since, back_at]
        flip[i] = float(f @ h) < cfg.flip_below and e >= cfg.turn_min_evidence_s
    return flip


def test_the_facing_loop_gives_the_reference_rules_answers():
    # six tracks over 12 s: walkers, standers, turners, a track unseen for a while and one that comes and goes,
    # the model's facing noisy and now and then turned round or side-on; the stage's per-track facing (Python
    # scalars where they are numpy's exactly) turns round exactly the estimates the rule written with numpy does
    from freecap_core.frames import LidarPersons

    rng = np.random.default_rng(21)
    base = _asymmetric_body_facing_sensor()
    stage = LidarPersonsStage(_FixedBodyEstimator(base))
    cfg, state, flips = stage.facing, {}, 0
    heading = rng.uniform(-np.pi, np.pi, 6)
    for k in range(120):
        t = 0.1 * k
        seen = [i for i in range(6) if not (i == 4 and 30 <= k < 45) and not (i == 5 and k % 7 == 3)]
        speed = np.array([1.2, 0.0, 0.45, 0.8 * (k > 40), 0.7, 0.2])[seen]
        heading[3] += 0.15  # turning on the spot
        ang = heading[seen] + rng.normal(0.0, 0.3, len(seen))
        ang[rng.uniform(size=len(seen)) < 0.15] += np.pi  # the model turned round
        ang[rng.uniform(size=len(seen)) < 0.1] += np.pi / 2  # side-on
        c = np.c_[rng.uniform(3, 12, (len(seen), 2)), np.zeros(len(seen))]
        vel = speed[:, None] * np.c_[np.cos(heading[seen]), np.sin(heading[seen])]
        joints = np.stack([ci + base @ np.array([[np.cos(a - np.pi), -np.sin(a - np.pi), 0.0],
                                                 [np.sin(a - np.pi), np.cos(a - np.pi), 0.0], [0.0, 0.0, 1.0]]).T
                           for ci, a in zip(c, ang)])
        ids = np.array(seen)
        frame = PeopleFrame("l0", t, k, ids, c, np.zeros((len(seen), 64, 3), np.float32), np.zeros(len(seen)),
                            np.full(len(seen), 100), np.zeros(0, np.int64), np.array([0.0, 0.0, 1.0, 1.6]), vel)
        persons = LidarPersons("l0", t, k, ids, joints, np.full((len(seen), 24), 0.5), c)
        want = _facing_flips_reference(cfg, state, t, seen, body_facing_xy(persons.joints), vel)
        got = stage.resolve_facing(frame, persons)
        np.testing.assert_array_equal(got.joints, turn_persons_round(persons, want).joints, err_msg=f"sweep {k}")
        flips += int(want.sum())
    assert flips > 20  # the rule had something to decide


def _waver_and_turner_facings(seed):
    """Two people who never walk, seen through a stand-in model (resolve_facing) for 8 s at 10 Hz: track 1 waves
    facing a fixed way, track 2 turns round on the spot over 1 s (t 4-5 s). The model's facing is the true one
    plus 20 deg of noise, or in runs (a turned answer stays turned with probability 0.6, starts with 0.1) the
    other way round plus 29 deg: the way a sparse standing person's answers come on ``crowd20``. Returns
    ({track: [(t, output facing . true facing, evidence_s, decided)]}, the stage's stats)."""
    from freecap_core.frames import LidarPersons

    rng = np.random.default_rng(seed)
    base = _asymmetric_body_facing_sensor()  # faces -x (angle pi)

    def body(angle):
        a = angle - np.pi
        return base @ np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]).T

    stage = LidarPersonsStage(_FixedBodyEstimator(base))
    c = np.array([[8.0, -2.0, 0.0], [8.0, 2.0, 0.0]])
    turned = [False, False]
    out = {1: [], 2: []}
    for k in range(80):
        t = 0.1 * k
        true = np.array([0.3, 1.0 + np.pi * np.clip(t - 4.0, 0.0, 1.0)])
        ang = []
        for i in range(2):
            turned[i] = rng.random() < (0.6 if turned[i] else 0.1)
            ang.append(true[i] + (np.pi + rng.normal(0.0, 0.5) if turned[i] else rng.normal(0.0, 0.35)))
        frame = PeopleFrame("l0", t, k, np.array([1, 2]), c, np.zeros((2, 64, 3), np.float32), np.zeros(2),
                            np.array([20, 20]), np.zeros(0, np.int64), np.array([0.0, 0.0, 1.0, 1.6]),
                            rng.normal(0.0, 0.05, (2, 2)))  # centroid jitter, no walk
        persons = LidarPersons("l0", t, k, np.array([1, 2]), np.stack([c[i] + body(ang[i]) for i in range(2)]),
                               np.full((2, 24), 0.5), c)
        facing = body_facing_xy(stage.resolve_facing(frame, persons).joints)
        for i, tid in enumerate((1, 2)):
            out[tid].append((t, float(facing[i] @ [np.cos(true[i]), np.sin(true[i])]), stage.facing_evidence_s[i],
                             bool(stage.facing_decided[i])))
    return out, stage.stats


def test_a_waver_keeps_the_right_facing_and_a_turn_on_the_spot_is_refaced_within_a_second():
    # 30 seeds (a few seconds in all): the waver faces the right way in every sweep from 2 s on, and the turner in every
    # sweep from 1 s after the turn ends, in at least 28 seeds each (measured: 29 and 29; a seed fails on a run of
    # turned answers as long as the evidence the track has gathered). The per-sweep model alone is wrong in ~20 %.
    waver_ok = turner_ok = 0
    raw_runs = []
    for seed in range(30):
        out, stats = _waver_and_turner_facings(seed)
        # the stage counts the estimates it gave out undecided; a decided one has evidence >= flip_evidence_s (0.4 s)
        assert stats["facing_undecided"] == sum(not dec for track in out.values() for *_, dec in track)
        assert all(e >= 0.4 for track in out.values() for _, _, e, dec in track if dec)
        waver_ok += all(d > 0.0 for t, d, *_ in out[1] if t >= 2.0)
        turner_ok += all(d > 0.0 for t, d, *_ in out[2] if t >= 6.0)
        raw_runs.append(out)
    assert waver_ok >= 28 and turner_ok >= 28, (waver_ok, turner_ok)
    # the facing comes out with its status: never decided and wrong (measured: 0 of 4 800), and the waver, whose
    # answers are turned round in runs 20 % of the time, decided in most of its sweeps from 2 s on (measured: 0.69
    # on average over the seeds; a seed's share 0.18-1: runs of turned answers make its votes look like a coin's)
    assert not any(dec and d < 0.0 for out in raw_runs for track in out.values() for _, d, _, dec in track)
    assert np.mean([np.mean([dec for t, _, _, dec in out[1] if t >= 2.0]) for out in raw_runs]) >= 0.6


def _standing_facings(p_right, seed, seconds=8.0):
    """One standing person facing +y, 8 s at 10 Hz, through a stand-in model whose answer faces the right way
    with probability ``p_right`` (20 deg of noise; else turned round, 40 deg of noise: a front/back flip's axis
    is the noisier). Returns [(t, output facing . true facing, decided)] and the stage."""
    from freecap_core.frames import LidarPersons

    rng = np.random.default_rng(seed)
    base = _asymmetric_body_facing_sensor()  # faces -x (angle pi)
    stage = LidarPersonsStage(_FixedBodyEstimator(base))
    c = np.array([[8.0, 0.0, 0.0]])
    out = []
    for k in range(int(seconds * 10)):
        t = 0.1 * k
        right = rng.random() < p_right
        a = np.pi / 2 + (rng.normal(0.0, 0.35) if right else np.pi + rng.normal(0.0, 0.7)) - np.pi
        rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
        frame = PeopleFrame("l0", t, k, np.array([1]), c, np.zeros((1, 64, 3), np.float32), np.zeros(1),
                            np.array([20]), np.zeros(0, np.int64), np.array([0.0, 0.0, 1.0, 1.6]),
                            rng.normal(0.0, 0.05, (1, 2)))
        persons = LidarPersons("l0", t, k, np.array([1]), (c[0] + base @ rot.T)[None], np.full((1, 24), 0.5), c)
        faced = stage.resolve_facing(frame, persons)
        # the output frame carries the votes' evidence for the facing it comes out with (LidarPersons.facing_llr)
        np.testing.assert_array_equal(faced.facing_llr, stage.facing_vote_llr)
        f = body_facing_xy(faced.joints)[0]
        out.append((t, float(f[1]), bool(stage.facing_decided[0])))
    return out, stage


def test_a_coin_flip_track_is_reported_undecided_and_a_reliable_one_decided():
    # FacingConfig step 4: the votes of a track whose model answers split about evenly say no more than a coin,
    # however the running evidence happens to lean, so its facing comes out undecided; a track answered right
    # in 90 % of the sweeps comes out decided, and rightly. 20 seeds each.
    coin_decided, coin_decided_wrong, reliable_decided, reliable_decided_wrong, n = 0, 0, 0, 0, 0
    for seed in range(20):
        coin, _ = _standing_facings(0.5, seed)
        good, stage = _standing_facings(0.9, 100 + seed)
        late = [r for r in coin if r[0] >= 2.0]
        n += len(late)
        coin_decided += sum(d for _, _, d in late)
        coin_decided_wrong += sum(d and c < 0.0 for _, c, d in late)
        reliable = [r for r in good if r[0] >= 2.0]
        reliable_decided += sum(d for _, _, d in reliable)
        reliable_decided_wrong += sum(d and c < 0.0 for _, c, d in reliable)
    assert coin_decided <= 0.1 * n and coin_decided_wrong <= 0.05 * n, (coin_decided, coin_decided_wrong, n)
    assert reliable_decided >= 0.9 * n and reliable_decided_wrong <= 0.01 * n, (reliable_decided,
                                                                                reliable_decided_wrong, n)
    # the votes' log-likelihood ratio comes with each output, for the facing it comes out with
    assert stage.facing_vote_llr.shape == (1,)


def test_facing_config_refuses_a_vote_model_out_of_range():
    with pytest.raises(ValueError, match="vote_reliability"):
        FacingConfig(vote_reliability=0.5)
    with pytest.raises(ValueError, match="vote_memory_s"):
        FacingConfig(vote_memory_s=0.0)
