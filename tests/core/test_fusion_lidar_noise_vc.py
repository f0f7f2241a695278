"""The LiDAR's 3-D joint noise measured while fusing (FusionConfig.lidar_noise_memory; the cameras' estimator,
freecap_core/fusion_camera_noise.py, with 3-D samples)."""

import dataclasses

import numpy as np
import pytest

from freecap_core.fusion import Fuser, FusionConfig
from freecap_core.fusion_camera_noise import CameraNoiseEstimate, direction_samples, variance_ratio_samples
from freecap_core.fusion_lidar_noise import lidar_sigma
from tests.core.test_fusion import lidar_frame, make_people


def test_the_3d_sample_undoes_an_unequal_redundancy_and_its_median_reads_the_ratio():
    """A LiDAR joint's residual absorbed unequally along three axes (a bone fixes one direction, the time prior
    another): q = r^T R^-1 r / 3 is s^2 chi2_3 / 3 whatever R, so the estimator's median reads s."""
    rng = np.random.default_rng(0)
    n, s = 20000, 1.4
    lam = rng.uniform([0.05, 0.3, 0.7], [0.3, 0.7, 1.0], (n, 3))
    V = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    R = V @ (lam[..., None] * np.swapaxes(V, -1, -2))
    r = np.einsum("mij,mj->mi", V, rng.normal(size=(n, 3)) * np.sqrt(lam)) * s
    q, ok = variance_ratio_samples(r, R)
    assert ok.all()
    assert np.sqrt(np.mean(q)) == pytest.approx(s, rel=0.02)
    est = CameraNoiseEstimate(memory=n, prior=0, dof=3)
    est.update("lidar0", np.zeros(n, np.int64), q, np.ones(n))
    assert est.camera_ratio("lidar0") == pytest.approx(s, rel=0.02)
    # one axis taken up entirely (a joint only the LiDAR places along it): no sample
    q, ok = variance_ratio_samples(np.ones((2, 3)), np.array([np.diag([0.9, 0.5, 0.01]), np.eye(3)]))
    assert ok.tolist() == [False, True] and q[1] == pytest.approx(1.0)
    # per direction (the fuser's LiDAR samples): only the well-determined ones, each s^2 chi2_1
    q1, ok1 = direction_samples(r, R, 0.6)
    assert ok1.sum() == np.sum(lam > 0.6) and np.sqrt(np.mean(q1[ok1])) == pytest.approx(s, rel=0.02)


@pytest.mark.parametrize("true_ratio", [0.7, 1.5])
def test_a_known_lidar_noise_ratio_is_recovered_while_fusing(true_ratio):
    """LiDAR only, 4 walking people, 80 frames at 10 Hz; the LiDAR joints err independently (per joint, axis and
    frame) at ``true_ratio`` times the fuser's modelled std. The running estimate, each frame solved with the ratio
    estimated so far, recovers it (the prior's 100 pseudo-samples of 1 weigh ~1/100 at the end). Read at the time of
    writing: 0.68 for 0.7, 1.39 for 1.5 (the rest of the linearisation's error); the joint groups 0.60-0.73 and
    1.22-1.73."""
    cfg = dataclasses.replace(FusionConfig(), lidar_noise_memory=20000)
    model = float(lidar_sigma(np.ones((1, 24)), cfg.lidar_sigma_m, cfg.lidar_noise_table, cfg.lidar_conf_power,
                              cfg.lidar_occlusion_factor, cfg.lidar_low_confidence)[0, 0])
    rng = np.random.default_rng(4)
    times = np.arange(80) * 0.1
    truth, _ = make_people(rng, 4, times)
    ids = np.arange(4, dtype=np.int64)
    fuser = Fuser(cfg)
    for f, t in enumerate(times):
        fuser.process(lidar_frame(rng, t, f, truth[f], ids, sigma=true_ratio * model))
    assert fuser.lidar_noise.cameras() == ["lidar0"]
    assert fuser.lidar_noise.camera_ratio("lidar0") == pytest.approx(true_ratio, rel=0.10)
    # every joint group near it too (each ~1/15 of the samples)
    assert np.all(np.abs(fuser.lidar_noise.ratio("lidar0") / true_ratio - 1) < 0.2)


def test_off_keeps_the_model():
    assert Fuser(dataclasses.replace(FusionConfig(), lidar_noise_memory=0)).lidar_noise is None
