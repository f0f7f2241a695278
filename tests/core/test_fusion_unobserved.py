"""Joints no sensor observes: the fused skeleton stays bounded (the divergence of issue 19).

A LiDAR pose model that gives no spine, collars, head, feet or hands sends those joints at
confidence 0 (or NaN). Before the damped solve, a 4.7 m jumping person's fused spine3 ran 100 m from the
neck within 4 s (LiDAR only). The scene: one person jumping for 12 s at 4.7 m from the LiDAR,
the synthetic LiDAR stand-in's joints with those ten joints at confidence 0 (their values zeroed
or 1 km away, i.e. garbage, or NaN), LiDAR only and with two cameras at their true poses (the calibration-based
matcher). Bounds: every fused joint within 0.5 m of the truth (issue 19's target; measured
max 0.21 m LiDAR only (the causal fuser), 0.27 m with the cameras (the offline pipeline, with its fixed-lag
smoother; 0.21 m without)), no bone longer than twice its true length, the unobserved joints
reported at confidence 0 when no camera sees them.
"""

from dataclasses import replace

import numpy as np
import pytest

from freecap_core.frames import LidarPersons
from freecap_core.fusion import Fuser, FusionConfig
from freecap_core.pipeline import PipelineConfig, oracle_factory, run_offline
from freecap_core.skeleton import SMPL_JOINT_INDEX, SMPL_PARENTS
from freecap_core.synthetic import PersonSpec, SceneConfig, build_scene, make_intrinsics
from freecap_core.synthetic.config import CameraSpec

MISSING = np.array([SMPL_JOINT_INDEX[n] for n in (
    "spine1", "spine2", "spine3", "left_collar", "right_collar", "head", "left_foot", "right_foot", "left_hand",
    "right_hand")])


def jump_scene(seconds=12.0):
    cams = [CameraSpec("cam0", make_intrinsics(1920, 1080, 0.8), fps=30.0, azimuth_deg=25.0, distance_m=6.0),
            CameraSpec("cam1", make_intrinsics(1280, 720, 0.7), fps=25.0, azimuth_deg=-80.0, distance_m=6.0,
                       clock_offset_s=0.05)]
    cfg = SceneConfig(name="jump1", people=[PersonSpec("jump", height_m=1.75, start_xy_m=(4.7, 0.0))],
                      area_center_m=(6.0, 0.0), area_size_m=(4.0, 4.0), cameras=cams)
    return build_scene(cfg, seed=0, seconds=seconds)


def partial(frame, fill):
    """The frame with the MISSING joints at confidence 0 and their values replaced by ``fill``."""
    if not isinstance(frame, LidarPersons):
        return frame
    J, c = frame.joints.copy(), frame.confidence.copy()
    J[:, MISSING] = fill
    c[:, MISSING] = 0.0
    return replace(frame, joints=J, confidence=c)


def check_bounded(fused, gt, *, unobserved_conf_zero):
    true_len = np.linalg.norm(gt.joints[:, :, 1:] - gt.joints[:, :, SMPL_PARENTS[1:]], axis=-1)
    worst = 0.0
    for fr in fused:
        f = int(np.argmin(np.abs(gt.lidar_t - fr.t)))
        for k, pid in enumerate(fr.person_ids):
            p = int(np.flatnonzero(gt.person_ids == pid)[0])
            err = np.linalg.norm(fr.joints[k] - gt.joints[f, p], axis=-1)
            worst = max(worst, float(err.max()))
            bones = np.linalg.norm(fr.joints[k, 1:] - fr.joints[k, SMPL_PARENTS[1:]], axis=-1)
            assert np.all(bones < 2.0 * true_len[f, p] + 0.02), f"frame {f}: bone lengths {bones}"
            if unobserved_conf_zero:
                assert np.all(fr.confidence[k, MISSING] == 0.0)
    assert worst < 0.5, f"a fused joint {worst:.2f} m from the truth"
    return worst


@pytest.mark.parametrize("fill", [0.0, 1e3, np.nan])
def test_unobserved_joints_stay_bounded_lidar_only(fill):
    scene = jump_scene()
    fuser = Fuser(FusionConfig())
    fused, converged = [], []
    for seq in range(len(scene.lidar_t)):
        fused.append(fuser.process(partial(scene.lidar_persons(seq), fill), []))
        converged.append(bool(np.all(fuser.last_solve.converged)))
    check_bounded(fused, scene.ground_truth, unobserved_conf_zero=True)
    # the damped solve converges (its work bound is counted in iterations, not time)
    assert np.mean(converged) > 0.9


def test_unobserved_joints_stay_bounded_with_cameras():
    scene = jump_scene()
    frames = [partial(f, 0.0) for f in scene.iter_frames()]
    out = run_offline(frames, config=PipelineConfig(), matcher_factory=oracle_factory(scene.ground_truth))
    check_bounded(out.fused, scene.ground_truth, unobserved_conf_zero=False)
    # the cameras see the head (ears), the LiDAR does not: it gets confidence from them
    assert np.mean([fr.confidence[0, SMPL_JOINT_INDEX["head"]] > 0 for fr in out.fused]) > 0.5


def _standing(rng, torso_sigma_m, limb_sigma_m=0.03):
    """A standing template person 5 m from the LiDAR: the truth (24, 3), and LiDAR joints with the torso
    occluded (confidence 0.1, ``torso_sigma_m`` per axis) and the limbs seen (0.9, ``limb_sigma_m``)."""
    from freecap_core.posed_template import TORSO_JOINTS
    from freecap_core.skeleton import template_joints

    truth = template_joints(1.75) + np.array([5.0, 0.0, 1.0])
    conf = np.full(24, 0.9)
    conf[TORSO_JOINTS] = 0.1
    noise = rng.normal(0.0, 1.0, (24, 3)) * np.where(conf < 0.3, torso_sigma_m, limb_sigma_m)[:, None]
    return truth, truth + noise, conf


def test_a_person_with_an_occluded_torso_still_gets_a_prior_for_a_dropped_joint():
    """A track's first frame, its torso occluded (readings 16 cm off per axis, the stand-in's), its left
    ankle dropped (NaN). The posed template's torso fit to such readings leaves ~28 cm RMS; a fixed 15 cm
    gate rejected it, the person got no prior, and the ankle stayed at the person's centroid (0.9 m
    off, as on the train split). The gate now allows the readings' own noise: the ankle is placed between
    its knee and foot readings. Over seeds 0-7 the ankle ends 0.02-0.12 m from the truth (0.86 m before)."""
    ankle = SMPL_JOINT_INDEX["left_ankle"]
    rng = np.random.default_rng(0)
    truth, L, conf = _standing(rng, 0.16)
    L[ankle] = np.nan
    fused = Fuser(FusionConfig()).process(LidarPersons("lidar0", 0.0, 0, [7], L[None], conf[None], truth.mean(0)[None]), [])
    assert np.linalg.norm(fused.joints[0, ankle] - truth[ankle]) < 0.15
    assert fused.confidence[0, ankle] == 0.0  # no sensor saw it: reported as such


def test_a_joint_with_no_prior_is_not_clamped_to_a_stale_prediction():
    """A person walking at 3 m/s stops and is missed for 0.4 s (a gap the track survives), then comes back
    with only two torso joints (no torso fit, so no posed-template prior) and no left foot. Its constant-
    velocity prediction is then 1 m ahead; bounding the foot within 0.6 m of it pulled the foot off its ankle
    across the 5 mm bone link (1.2 m from its ankle on the train split). The bound of a joint with no prior
    is now ``bound_sigmas`` stds of that prediction (7.5 m after 0.5 s): the foot stays on its bone."""
    from freecap_core.posed_template import TORSO_JOINTS

    foot, ankle = SMPL_JOINT_INDEX["left_foot"], SMPL_JOINT_INDEX["left_ankle"]
    rng = np.random.default_rng(1)
    fuser = Fuser(FusionConfig())
    truth = None
    for seq in range(5):  # walking along +x at 3 m/s
        truth, L, _ = _standing(rng, 0.0, 0.01)
        L = L + np.array([0.3 * seq, 0.0, 0.0])
        fuser.process(LidarPersons("lidar0", 0.1 * seq, seq, [7], L[None], np.full((1, 24), 0.9), L.mean(0)[None]), [])
    stop = truth + np.array([0.3 * 4, 0.0, 0.0])  # it stopped where it was last seen
    conf = np.full(24, 0.9)
    conf[TORSO_JOINTS[2:]] = 0.0  # only the pelvis and left hip of the torso: no fit
    conf[foot] = 0.0
    L = stop + rng.normal(0.0, 0.01, (24, 3))
    fused = fuser.process(LidarPersons("lidar0", 0.9, 9, [7], L[None], conf[None], L.mean(0)[None]), [])
    held = np.linalg.norm(stop[foot] - stop[ankle])
    assert abs(np.linalg.norm(fused.joints[0, foot] - fused.joints[0, ankle]) - held) < 0.02
    assert np.linalg.norm(fused.joints[0, foot] - stop[foot]) < 0.3


def test_a_new_tracks_links_hold_the_population_lengths_until_it_has_its_own():
    """A track's first frame, every joint an occluded reading (confidence 0.1: such readings give no bone
    samples, so an occluded person's own estimate can take many frames), its right wrist read 0.5 m beyond
    its elbow along the forearm (a 0.75 m forearm). With the links free until the track's own estimate,
    the fused wrist was that reading; held by the template's lengths at 7 % (the population's spread), the
    forearm comes back to its length (within 6 mm over seeds 0-5; the template is this person's height here)."""
    from freecap_core.skeleton import template_joints

    elbow, wrist = SMPL_JOINT_INDEX["right_elbow"], SMPL_JOINT_INDEX["right_wrist"]
    truth = template_joints(1.7) + np.array([5.0, 0.0, 1.0])
    L = truth + np.random.default_rng(2).normal(0.0, 0.01, truth.shape)
    forearm = truth[wrist] - truth[elbow]
    L[wrist] = truth[wrist] + 0.5 * forearm / np.linalg.norm(forearm)
    fused = Fuser(FusionConfig()).process(
        LidarPersons("lidar0", 0.0, 0, [3], L[None], np.full((1, 24), 0.1), L.mean(0)[None]), [])
    length = np.linalg.norm(fused.joints[0, wrist] - fused.joints[0, elbow])
    assert abs(length - np.linalg.norm(forearm)) < 0.08, length
    free = Fuser(FusionConfig(bone_population_frac=None)).process(
        LidarPersons("lidar0", 0.0, 0, [3], L[None], np.full((1, 24), 0.1), L.mean(0)[None]), [])
    assert np.linalg.norm(free.joints[0, wrist] - free.joints[0, elbow]) > 0.6  # the reading, as it came


@pytest.mark.parametrize("motion, bound_m", [("walk", 0.4), ("idle", 0.2)])
def test_an_arm_never_seen_is_placed_hanging_down_not_in_t_pose(motion, bound_m):
    """A person walking (or standing) 5 m from the LiDAR whose right elbow, wrist and hand the LiDAR never
    gives (NaN from the track's first frame): no previous posture exists, so the posed template places
    the arm. The T-pose's horizontal arm put the wrist 0.9 m from the truth in every frame (0.96 / 0.94 m
    at worst); the neutral shape (arms down) keeps the arm within ``bound_m`` of the truth (measured
    0.33 m walking, 0.14 m standing), and the arm is reported unseen (confidence 0)."""
    arm = np.array([SMPL_JOINT_INDEX[n] for n in ("right_elbow", "right_wrist", "right_hand")])
    cfg = SceneConfig(name="arm1", people=[PersonSpec(motion, height_m=1.75, start_xy_m=(5.0, 0.0))],
                      area_center_m=(6.0, 0.0), area_size_m=(4.0, 4.0), cameras=[])
    scene = build_scene(cfg, seed=3, seconds=4.0)
    fuser = Fuser(FusionConfig())
    worst, frames = 0.0, 0
    for seq in range(len(scene.lidar_t)):
        fr = scene.lidar_persons(seq)
        if not fr.num_persons:
            continue
        J = fr.joints.copy()
        J[:, arm] = np.nan
        out = fuser.process(replace(fr, joints=J), [])
        worst = max(worst, float(np.linalg.norm(out.joints[0, arm] - scene.ground_truth.joints[seq, 0, arm], axis=-1).max()))
        assert np.all(out.confidence[0, arm] == 0.0)
        frames += 1
    assert frames > 30
    assert worst < bound_m, f"the unseen arm {worst:.2f} m from the truth"
