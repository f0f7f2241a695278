"""A match the frame cannot single out (no margin to the second-best assignment) is not reported: the lower half of
a split person beside its upper half, with ``tracking.withhold_tied`` on (docs/matching.md, "Tied matches")."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from freecap_core.frames import CameraKeypoints, LidarPersons
from freecap_core.matching import CameraMatcher, MatchingConfig
from freecap_core.synthetic import build_scene
from freecap_core.synthetic.wide import DetectorFaults, apply_faults, wide_scene_config


def _false_and_right(scene, camera_id: str, config: MatchingConfig, faults_seed: int, last_seq: int):
    """Run one camera of ``scene`` with the wide distribution's detector faults up to frame ``last_seq`` -> (the false
    matches per frame seq, the number of right matches)."""
    gt = scene.ground_truth.cameras[camera_id]
    m = CameraMatcher(camera_id, config)
    false, right = {}, 0
    for f in scene.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        if not isinstance(f, CameraKeypoints) or f.camera_id != camera_id:
            continue
        if f.seq > last_seq:
            break
        f, pid = apply_faults(f, gt.detection_persons(f.seq), DetectorFaults(), faults_seed)
        if f is None:  # a missed frame
            continue
        est = m.process(f)
        ok = np.array([pid[d] == lid for lid, d in est.matches], bool)
        right += int(ok.sum())
        if (~ok).any():
            false[int(f.seq)] = [(int(lid), int(pid[d])) for (lid, d), o in zip(est.matches, ok) if not o]
    return false, right


def test_the_lower_half_of_a_split_person_is_not_matched_when_its_upper_half_fits_as_well():
    # wide train seed 4 (one person, detector faults of seed 4), its static camera without K: on frame 111 the
    # detector splits the person into two detections (upper body; hips to ankles, a false positive). The lower half
    # kept the person's 2D track (committed to LiDAR person 1 for 33 frames) and costs 0.145 of its size; the upper
    # half fits LiDAR person 1 better (0.029 cheaper), but the committed pair's hysteresis (x 0.7) gave the person to
    # the lower half: a false match at margin <= 0 (confidence 0). Withheld, the frame reports no false match; the
    # right matches are the same
    scene = build_scene(wide_scene_config(4, "train"), seed=4, seconds=6.0)
    off = MatchingConfig(tracking=replace(MatchingConfig().tracking, withhold_tied=False))  # the default
    on = MatchingConfig(tracking=replace(MatchingConfig().tracking, withhold_tied=True))
    false_before, right_before = _false_and_right(scene, "static1", off, 4, 112)
    false_after, right_after = _false_and_right(scene, "static1", on, 4, 112)
    assert false_before.get(111) == [(1, -1)]  # LiDAR person 1 matched to the split's lower half
    assert 111 not in false_after
    assert set(false_after) <= set(false_before)
    assert right_after == right_before > 0
