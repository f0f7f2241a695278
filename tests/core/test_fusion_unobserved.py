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
