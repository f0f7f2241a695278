"""`freecap bench matching --seeds`: the full method over several seeds, per-seed overall and the mean."""

import argparse
import json

import numpy as np

from services.offline.bench import matching


def _args(**kw):
    ns = dict(quick=True, json=True, methods="", scenes="people5", stride=0, seed=0, no_timing=True,
              refit_steps=0, refit_budget_ms=None, seeds="0,1", floor=False)
    ns.update(kw)
    return argparse.Namespace(**ns)


def test_seeds_rows_sum_per_seed_and_average_over_seeds(capsys):
    # quick people5 (5 people, 2 cameras, 5 s) under seeds 0 and 1: the full method matches >= 97 % of the
    # detections on each (measured 99.4-99.8 %); each seed's "all" row is the sum over its scenes and the
    # last row the mean of the seeds' overall figures
    assert matching.run(_args()) == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    overall = [r for r in rows if r["scene"] == "all"]
    assert [r["seed"] for r in overall] == [0, 1]
    for o in overall:
        scene_rows = [r for r in rows if r["seed"] == o["seed"] and r["scene"] not in ("all", "mean over seeds")]
        assert [r["scene"] for r in scene_rows] == ["people5"]
        assert o["correct"] == sum(r["correct"] for r in scene_rows) and o["truth"] == sum(r["truth"] for r in scene_rows)
        assert o["accuracy"] >= 97.0 and o["false_matches"] <= 1.0
    assert any(r.get("max_estimate_ms") is not None for r in rows)
    for r in rows:  # the estimate is a part of the call: process() = estimate() + finish()
        if r.get("max_estimate_ms") is not None:
            assert 0.0 < r["max_estimate_ms"] <= r["max_call_ms"]
    mean = rows[-1]
    assert mean["scene"] == "mean over seeds"
    assert np.isclose(mean["accuracy"], np.mean([o["accuracy"] for o in overall]), atol=0.006)


def test_seeds_must_be_integers(capsys):
    assert matching.run(_args(seeds="0,x")) == 2
    assert "--seeds" in capsys.readouterr().err


def test_pose_floor_recovers_the_true_pose_of_noise_free_keypoints_and_is_printed(capsys):
    # `--floor`: each camera's pose fitted with the true pairs and clock. Quick people5 (5 s, a static and an
    # orbiting camera): without keypoint or LiDAR noise the fits are exact up to the interpolation of 10 Hz
    # LiDAR joints to the camera frames (measured 0.26 cm static, 0.99 cm per orbit frame); with the scene's
    # noise 3.6 cm (one fit to all frames) and 8.8 cm (per frame)
    from dataclasses import replace

    from freecap_core.synthetic import build_scene

    cfg, secs = next((c, s) for n, c, s, _ in matching.scene_specs(True) if n == "people5")
    clean = replace(cfg, lidar_joint_sigma_m=0.0,
                    cameras=[replace(c, kp_noise_frac=0.0, miss_rate=0.0, fp_rate=0.0) for c in cfg.cameras])
    rows = {r["trajectory"]: r for r in matching.pose_floor(build_scene(clean, seed=0, seconds=secs))}
    assert set(rows) == {"static", "orbit"}
    assert rows["static"]["center_err_cm"] < 1.0 and rows["static"]["rot_err_deg"] < 0.05
    assert rows["orbit"]["center_err_cm"] < 2.5 and rows["orbit"]["rot_err_deg"] < 0.2
    noisy = {r["trajectory"]: r for r in matching.pose_floor(build_scene(cfg, seed=0, seconds=secs))}
    assert 1.0 < noisy["static"]["center_err_cm"] < 8.0 and 3.0 < noisy["orbit"]["center_err_cm"] < 20.0
    assert matching.run(_args(seeds="", floor=True, json=False)) == 0
    out = capsys.readouterr().out
    assert "true pairs and clock" in out and "people5" in out and "static" in out


def test_causal_pose_floor_pays_for_extrapolated_lidar_joints_and_for_fewer_frames():
    # `pose_floor(causal=True)`: the floor of a live estimator -- each frame's LiDAR joints as the buffer has them
    # when the frame arrives (extrapolated from the last two sweeps), a static camera's pose fitted to the frames so
    # far. Quick people5 without noise: the offline floor is exact up to interpolation (0.26 cm static, 0.99 cm
    # orbit); the causal one pays for the extrapolation (measured 0.66 cm, 1.95 cm); with the scene's noise 3.6 ->
    # 4.9 cm (static) and 8.8 -> 10.9 cm (orbit). It scores the frames after the warm-up only (120 of 150 static).
    from dataclasses import replace

    from freecap_core.synthetic import build_scene

    cfg, secs = next((c, s) for n, c, s, _ in matching.scene_specs(True) if n == "people5")
    clean = replace(cfg, lidar_joint_sigma_m=0.0,
                    cameras=[replace(c, kp_noise_frac=0.0, miss_rate=0.0, fp_rate=0.0) for c in cfg.cameras])
    for sc, lo in ((clean, 1.5), (cfg, 1.1)):
        scene = build_scene(sc, seed=0, seconds=secs)
        off = {r["trajectory"]: r for r in matching.pose_floor(scene)}
        cau = {r["trajectory"]: r for r in matching.pose_floor(scene, causal=True)}
        assert set(cau) == {"static", "orbit"} and cau["static"]["frames"] < off["static"]["frames"]
        for k in ("static", "orbit"):
            assert cau[k]["center_err_cm"] > lo * off[k]["center_err_cm"]
            assert cau[k]["center_err_known_K_cm"] == cau[k]["center_err_cm"]  # both cameras report K
    assert cau["static"]["center_err_cm"] < 8.0 and cau["orbit"]["center_err_cm"] < 20.0


def test_a_validation_scene_recovers_the_ground_truth():
    # wide-distribution validation seed 4 (3 people doing procedural motions, two static cameras at 0.7 m and
    # 2.0 m, detector faults), 4 s: measured 99.1 % accuracy, 0.9 % false matches (split detections and swaps),
    # rotation error 1.0 deg, no frame reported ok with a rotation error over 5 deg
    from freecap_core.synthetic import build_scene
    from freecap_core.synthetic.wide import DetectorFaults, wide_scene_config

    sc = build_scene(wide_scene_config(4, "validation"), seed=4, seconds=4.0)
    row = matching.evaluate(sc, "P&T&K", faults=DetectorFaults(), fault_seed=4)
    assert row["accuracy"] >= 97.0 and row["false_matches"] <= 2.0
    assert row["rot_err_deg"] < 2.0 and row["center_err_cm"] < 40.0
    assert row["status_ok_wrong_pct"] == 0.0
    # the most counted search work in one call (116 units measured): within the per-call budget's scale
    from freecap_core.matching import MatchingConfig

    assert 0 < row["search_units_call_max"] <= 2 * MatchingConfig().search.steps_per_frame


def test_the_floor_of_a_moving_camera_without_K_fits_one_focal_length_shared_by_its_frames():
    # the floor has the matcher's unknowns: a moving camera that reports no K gets one focal length for all its
    # frames, fitted jointly with a pose per frame. 20 frames of a camera walking past 40 points 6-10 m away;
    # started 8 % off in f and a few cm / tenths of a degree off in each pose, noise-free pixels recover f to
    # < 1e-4 and every centre to < 1 mm; with 1 px noise f stays within 1 % (measured 0.004-0.18 % over seeds 0-4)
    from freecap_core.geometry import opencv_rvec_to_matrix, project_pinhole

    rng = np.random.default_rng(0)
    f_true = 1400.0
    K = np.array([[f_true, 0, 960], [0, f_true, 540], [0, 0, 1]])
    Rs, ts, data = [], [], []
    for i in range(20):
        R = opencv_rvec_to_matrix(np.array([0.05, 0.02 * i, 0.01]))
        c = np.array([0.3 * i - 3.0, -1.5, -8.0])  # camera centre (world)
        t = -R @ c
        X = (R.T @ (np.column_stack([rng.uniform(-3, 3, 40), rng.uniform(-1.5, 1.5, 40), rng.uniform(6, 10, 40)]).T
                    )).T + c
        Rs.append(R)
        ts.append(t)
        data.append((X, project_pinhole(X, R, t, K)))
    R0s = [opencv_rvec_to_matrix(np.array([0.05, 0.02 * i + 0.004, 0.01])) for i in range(20)]
    t0s = [t + rng.normal(0, 0.05, 3) for t in ts]
    K0 = K.copy()
    K0[0, 0] = K0[1, 1] = 1.08 * f_true
    R_fit, t_fit, f = matching.fit_poses_shared_focal(data, K0, R0s, t0s)
    assert abs(f / f_true - 1) < 1e-4
    for R, t, Rt, tt in zip(R_fit, t_fit, Rs, ts):
        assert np.linalg.norm(-R.T @ t + Rt.T @ tt) < 1e-3
    noisy = [(X, x + rng.normal(0, 1.0, x.shape)) for X, x in data]
    _, _, f = matching.fit_poses_shared_focal(noisy, K0, R0s, t0s)
    assert abs(f / f_true - 1) < 0.01


def test_split_summary_reports_the_centre_ratio_per_camera_beside_the_scene_ratio():
    # The scene ratio pools both cameras' frames against the median of their floors; a static camera's few cm then
    # hardly move it. The summary also gives the median and max over cameras of each camera's own ratio.
    def row(scene, split, per_camera):
        return {"method": "P&T&K", "scene": scene, "split": split, "conf_bins": [[0, 0]] * (len(matching.CONF_BINS) - 1),
                "correct": 90, "wrong": 1, "truth": 100, "ok_frames": 10, "ok_wrong_frames": 0, "scored_frames": 10,
                "ambiguous_frames": 2, "frames_all": 10, "fps_all_frames": 100.0, "max_call_ms": 5.0,
                "center_ratio": 1.0, "center_ratio_by_camera": per_camera}

    rows = [row("wide0", "train", [["static0", "static", True, 0.6], ["follow1", "follow", False, 2.0]]),
            row("wide1", "train", [["orbit0", "orbit", True, 1.1]]),
            row("wide0", "validation", [["static0", "static", True, 3.0]])]
    out = {s["split"]: s for s in matching.split_summary(rows)}
    assert out["train"]["center_ratio_camera_median"] == 1.1 and out["train"]["center_ratio_camera_max"] == 2.0
    assert out["validation"]["center_ratio_camera_median"] == 3.0
    assert out["train"]["center_ratio_median"] == 1.0
