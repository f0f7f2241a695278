"""Exports: per-person tracks on a uniform grid, AMASS-style .npz, JSON and BVH of a known motion."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from freecap_core.bvh import bvh_to_smpl, read_bvh
from freecap_core.errors import ShapeError
from freecap_core.export import (
    collect_tracks,
    estimate_fps,
    export_bytes,
    motion_json,
    smpl_npz_arrays,
)
from freecap_core.frames import PersonResult, PoseResults
from freecap_core.kinematics import TEMPLATE_TO_ZUP, forward_kinematics
from freecap_core.skeleton import template_offsets


def smooth_motion(rng, frames, fps):
    """A person walking a circle with slowly swinging joints (rad), smooth at ``fps``."""
    t = np.arange(frames) / fps
    yaw = 0.5 * t + rng.uniform(-np.pi, np.pi)
    root = Rotation.from_euler("z", yaw[:, None]) * Rotation.from_matrix(TEMPLATE_TO_ZUP)
    amp = rng.uniform(0.1, 0.5, (24, 3))
    phase = rng.uniform(0, 2 * np.pi, (24, 3))
    theta = amp * np.sin(2 * np.pi * 0.4 * t[:, None, None] + phase)
    theta[:, 0] = root.as_rotvec()
    trans = np.stack([2 * np.cos(0.5 * t), 2 * np.sin(0.5 * t), np.full_like(t, -0.85)], axis=1)
    return t, theta, trans


def make_results(rng, *, persons=3, frames=40, fps=10.0, drop=None):
    """PoseResults of ``persons`` people; ``drop[pid]`` = frame indices where pid is missing."""
    drop = drop or {}
    motions = {}
    for pid in range(persons):
        h = float(rng.uniform(1.5, 1.95))
        s = rng.uniform(0.9, 1.1, 23)
        t, theta, trans = smooth_motion(rng, frames, fps)
        joints = forward_kinematics(theta, trans, template_offsets(h, s))
        motions[pid] = dict(t=t, theta=theta, trans=trans, joints=joints, height=h, scale=s)
    out = []
    for k in range(frames):
        ps = tuple(
            PersonResult(person_id=pid, joints=m["joints"][k], theta=m["theta"][k], trans=m["trans"][k],
                         height_m=m["height"], bone_scale=m["scale"], sensors=("lidar0", f"cam{pid}"))
            for pid, m in motions.items() if k not in drop.get(pid, ())
        )
        out.append(PoseResults(t=100.0 + k / fps, seq=k, persons=ps))
    return out, motions


@pytest.mark.parametrize("seed", [0, 1])
def test_tracks_recover_motion_and_fill_gaps(seed):
    rng = np.random.default_rng(seed)
    results, motions = make_results(rng, drop={1: {5, 6, 7}, 2: {0, 1, 39}})
    rng.shuffle(results)  # any order in
    tracks = collect_tracks(results)
    assert sorted(tracks) == [0, 1, 2]
    tr0, tr1, tr2 = tracks[0], tracks[1], tracks[2]
    assert tr0.fps == pytest.approx(10.0) and tr0.num_frames == 40
    np.testing.assert_allclose(tr0.theta, motions[0]["theta"], atol=1e-12)
    np.testing.assert_allclose(tr0.t, 100.0 + np.arange(40) / 10.0, atol=1e-9)
    assert tr0.sensors == ("cam0", "lidar0") and tr0.height_m == pytest.approx(motions[0]["height"])
    # person 2 starts at frame 2 and ends at frame 38: its grid covers exactly that
    assert tr2.num_frames == 37 and tr2.t[0] == pytest.approx(100.2) and tr2.observed.all()
    # person 1: 3 missing frames filled; observed frames exact, filled frames near the truth.
    # The motion swings at 0.4 Hz, <= 0.5 rad per axis (<= 0.87 rad over 3 axes): over a 0.4 s
    # gap, linear interpolation errs by at most amp * (2 pi f)^2 * (gap/2)^2 / 2
    # = 0.87 * 6.3 * 0.04 / 2 = 0.11 rad = 6.3 deg -> 7 deg bound (seeds 0, 1: 4.1 and 5.3 deg);
    # joints are interpolated linearly: a hand at the end of a 6-joint chain, each joint swinging
    # <= 0.87 rad, moves with amplitude <= ~1.2 m, so its chord error is <= 1.2 * 6.3 * 0.02 = 0.15 m.
    assert tr1.observed.sum() == 37 and not tr1.observed[[5, 6, 7]].any()
    obs = tr1.observed
    np.testing.assert_allclose(tr1.theta[obs], motions[1]["theta"][obs], atol=1e-12)
    err = (Rotation.from_rotvec(tr1.theta[~obs].reshape(-1, 3)).inv()
           * Rotation.from_rotvec(motions[1]["theta"][~obs].reshape(-1, 3))).magnitude()
    assert np.degrees(err).max() < 7.0
    assert np.abs(tr1.joints_m[~obs] - motions[1]["joints"][~obs]).max() < 0.15
    assert np.abs(tr1.trans_m[~obs] - motions[1]["trans"][~obs]).max() < 0.02  # circle of r=2 m: chord sag 0.4 cm


def test_npz_is_amass_style():
    rng = np.random.default_rng(2)
    results, motions = make_results(rng, persons=1, frames=12, fps=20.0)
    track = collect_tracks(results)[0]
    arrays = smpl_npz_arrays(track)
    data = np.load(io.BytesIO(export_bytes(track, "smpl")))
    assert data["poses"].shape == (12, 72) and data["trans"].shape == (12, 3) and data["betas"].shape == (10,)
    assert float(data["mocap_framerate"]) == pytest.approx(20.0) and str(data["gender"]) == "neutral"
    assert not bool(data["betas_valid"]) and np.all(data["betas"] == 0) and "No SMPL model" in str(data["note"])
    np.testing.assert_allclose(data["poses"].reshape(12, 24, 3), motions[0]["theta"], atol=1e-12)
    np.testing.assert_allclose(data["trans"], motions[0]["trans"], atol=1e-12)
    # the stored skeleton reproduces the joints by forward kinematics
    off = template_offsets(float(data["height_m"]), data["bone_scale"])
    np.testing.assert_allclose(forward_kinematics(data["poses"].reshape(12, 24, 3), data["trans"], off),
                               motions[0]["joints"], atol=1e-9)
    assert set(arrays) == set(data.files)


def test_json_and_bvh_agree_with_truth():
    rng = np.random.default_rng(3)
    results, motions = make_results(rng, persons=2, frames=15)
    tracks = collect_tracks(results)
    doc = json.loads(export_bytes(tracks[1], "json"))
    assert doc["format"] == "freecap.motion" and doc["person_id"] == 1 and doc["fps"] == pytest.approx(10.0)
    # 5 decimals in JSON: 1e-5 m / rad rounding
    np.testing.assert_allclose(np.array(doc["joints_m"]), motions[1]["joints"], atol=1e-5)
    np.testing.assert_allclose(np.array(doc["theta"]), motions[1]["theta"], atol=1e-5)
    assert motion_json(tracks[1])["joint_names"][0] == "pelvis"
    bvh = read_bvh(export_bytes(tracks[1], "bvh").decode())
    assert bvh.frame_time_s == pytest.approx(0.1)
    # BVH round trip: file precision 1e-8 m, positions to 1e-6 m
    np.testing.assert_allclose(bvh_to_smpl(bvh).joints_m, motions[1]["joints"], atol=1e-6)
    with pytest.raises(ShapeError, match="format"):
        export_bytes(tracks[1], "fbx")


def test_estimate_fps_ignores_gaps_and_duplicates():
    t = np.concatenate([np.arange(10) / 20.0, [0.45, 1.0, 1.05]])
    assert estimate_fps(t) == pytest.approx(20.0)
    assert estimate_fps(np.array([3.0])) == 10.0
