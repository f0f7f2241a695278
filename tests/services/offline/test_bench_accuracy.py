"""``freecap bench accuracy``'s account of the largest joint error (where, and what the LiDAR gave there)."""

import json

import numpy as np
import pytest

from services.offline.bench.accuracy import max_joint_err_seen_mm, track_age_frames, worst_joint


def test_worst_joint_names_the_frame_joint_and_the_lidar_input():
    rng = np.random.default_rng(0)
    G = rng.normal(size=(5, 2, 24, 3))
    J = G + 0.01
    J[3, 1, 7] += [0.0, 0.6, 0.0]  # person 1's left ankle, frame 3: 0.6 m off
    L = G + 0.02
    L[3, 1, 7] += [0.0, 0.5, 0.0]
    C = np.full((5, 2, 24), 0.9)
    C[3, 1, :6] = 0.1  # six of the person's joints occluded in that frame...
    C[3, 1, 7] = 0.2
    C[3, 1, 22:] = 0.0  # ...and two not given at all
    w = worst_joint(J, G, L, C)
    assert (w["frame"], w["person"], w["joint"]) == (3, 1, "left_ankle")
    assert abs(w["err_mm"] - 1000 * np.linalg.norm(J[3, 1, 7] - G[3, 1, 7])) < 0.1
    assert abs(w["lidar_err_mm"] - 1000 * np.linalg.norm(L[3, 1, 7] - G[3, 1, 7])) < 0.1
    assert w["lidar_conf"] == 0.2
    assert w["person_low_conf_share"] == round(7 / 22, 3)


def test_a_joint_the_lidar_did_not_give_has_no_lidar_error():
    G = np.zeros((2, 1, 24, 3))
    J = G.copy()
    J[1, 0, 10] = [0.3, 0.0, 0.0]
    L = np.full_like(G, np.nan)
    C = np.zeros((2, 1, 24))
    w = worst_joint(J, G, L, C)
    assert w["joint"] == "left_foot" and w["lidar_err_mm"] is None and w["person_low_conf_share"] is None
    assert worst_joint(np.full_like(G, np.nan), G, L, C) == {}


def test_the_track_age_counts_frames_since_the_track_began_across_short_gaps():
    """Age 0 in a track's first frame; a person missing for a frame or two (within the fuser's gap) keeps its
    track, a longer gap starts a new one; None where the LiDAR did not give the person."""
    L = np.full((12, 1, 24, 3), np.nan)
    for f in (2, 3, 5, 6, 10, 11):  # given in frames 2-3, 5-6 (2 apart: the same track), 10-11 (4 apart: a new one)
        L[f, 0, :12] = 0.0
    ages = [track_age_frames(L, f, 0, max_gap_frames=2) for f in range(12)]
    assert ages == [None, None, 0, 1, None, 3, 4, None, None, None, 0, 1]
    G = np.zeros((12, 1, 24, 3))
    J = np.where(np.isfinite(L), 0.01, np.nan)
    J[6, 0, 3] = [0.5, 0.0, 0.0]
    assert worst_joint(J, G, L, np.where(np.isfinite(L[..., 0]), 0.9, 0.0), max_gap_frames=2)["track_age_frames"] == 4


def test_the_noise_fit_gives_the_table_the_occlusion_factor_and_the_correlation_time():
    """Two short train-split scenes: the stand-in's errors are AR(1) with 0.6 per 0.1 s (tau = 0.196 s), and
    scaled by 1 + 0.8 x the person's occluded share, which the occlusion factor finds (rising in o)."""
    from services.offline.bench.accuracy import fit_stand_in_noise

    table, factor, tau = fit_stand_in_noise(2, 3.0)
    assert table[-1][1] == 1.0 and table[0][1] > 2.0  # occluded joints err several times a visible one's
    o, g_visible, g_occluded = np.array(factor).T
    assert np.all(np.diff(o) > 0) and np.all(np.diff(g_visible) >= 0) and np.all(np.diff(g_occluded) >= 0)
    assert g_visible[-1] / g_visible[0] > 1.3, factor
    assert 0.15 < tau < 0.25, tau


def test_the_seen_maximum_leaves_out_only_the_joints_reported_unseen():
    """Printed beside the plain maximum: the largest error over the joints reported at confidence > 0."""
    G = np.zeros((3, 2, 24, 3))
    J = G + 0.01
    J[1, 0, 22] = [0.9, 0.0, 0.0]  # a hand no sensor saw, reported at confidence 0: 0.9 m off
    J[2, 1, 7] = [0.0, 0.4, 0.0]  # an ankle seen at confidence 0.1: 0.4 m off
    C = np.full((3, 2, 24), 0.9)
    C[1, 0, 22] = 0.0
    C[2, 1, 7] = 0.1
    assert abs(max_joint_err_seen_mm(J, G, C) - 400.0) < 1e-6
    J[1, 0, 22] = np.nan  # an absent person's NaN joints count neither way
    assert abs(max_joint_err_seen_mm(J, G, C) - 400.0) < 1e-6


@pytest.mark.slow
def test_the_validation_split_prints_the_held_out_rows(capsys):
    """``--split validation``: per wide validation scene and LiDAR skeleton, raw LiDAR, LiDAR only and
    calibration-free rows; fusion beats its raw input (0.5 s of one scene: ~5 s of CPU, hence slow)."""
    from services.cli import main

    assert main(["bench", "accuracy", "--split", "validation", "--validation-scenes", "1", "--seconds", "0.5",
                 "--refit-budget-ms", "0", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    assert [(r["method"], r["scene"]) for r in rows[:3]] == [
        ("lidar_raw", "wide_validation_0"), ("lidar_only", "wide_validation_0"), ("freecap_all_cams", "wide_validation_0")]
    assert {r["scene"] for r in rows} == {"wide_validation_0", "wide_validation_0+coco17", "wide_validation_0+drop20"}
    assert rows[1]["j_err_ps_mm"] < rows[0]["j_err_ps_mm"] and rows[1]["max_joint_err_at"]["frame"] >= 0
    assert all(r["max_joint_err_seen_mm"] <= r["max_joint_err_mm"] and 0.0 <= r["unseen_share"] <= 1.0 for r in rows)
