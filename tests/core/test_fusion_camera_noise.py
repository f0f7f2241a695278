"""The cameras' 2D noise measured while fusing (freecap_core/fusion_camera_noise.py, FusionConfig.camera_noise_*)."""

import numpy as np
import pytest

from freecap_core.errors import FrameError
from freecap_core.fusion import Fuser, FusionConfig
from freecap_core.fusion_camera_noise import JOINT_GROUPS, CameraNoiseEstimate, variance_ratio_samples
from tests.core.test_fusion import camera_view, lidar_frame, make_cameras, make_people


def _frame_samples(rng, n, ratio, leverage):
    """Whitened residuals of n observations of true std ratio ``ratio`` (per axis) that a solution absorbed by
    ``leverage`` (tr H, split evenly over the two axes): r ~ N(0, ratio^2 (1 - h/2) I)."""
    r = rng.normal(size=(n, 2)) * (np.asarray(ratio, float) * np.sqrt(1.0 - leverage / 2.0)).reshape(-1, 1)
    return variance_ratio_samples(r, np.broadcast_to((1.0 - leverage / 2.0) * np.eye(2), (n, 2, 2)))


def _rotation(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def test_the_redundancy_undoes_what_the_solution_absorbed():
    rng = np.random.default_rng(0)
    for h in (0.0, 0.8, 1.6):
        q, ok = _frame_samples(rng, 20000, 1.7, h)
        assert ok.all()
        # without the redundancy the residuals say 1.7 * sqrt(1 - h / 2): 1.7, 1.31, 0.76
        assert np.sqrt(np.mean(q)) == pytest.approx(1.7, rel=0.02)
    # an observation that alone decided its joint (or one axis of it) says nothing; NaN is dropped
    R = np.array([np.diag([0.005, 0.005]), np.diag([0.9, 0.01]), np.full((2, 2), np.nan), np.diag([0.5, 0.6])])
    q, ok = variance_ratio_samples(np.ones((4, 2)), R)
    assert ok.tolist() == [False, False, False, True]
    assert q[3] == pytest.approx((1 / 0.5 + 1 / 0.6) / 2)


def test_the_median_reads_the_ratio_when_the_two_axes_are_absorbed_unequally():
    """A camera's residual is absorbed more along one image axis than the other (another camera or the LiDAR fixes
    that direction): its redundancy I - H has unequal eigenvalues, rotated anyhow. The median over ln 2 of
    r^T (I - H)^-1 r / 2 recovers the true ratio; that of the trace's sample |r|^2 / (2 - tr H), right in mean, does
    not (its law is no longer exponential: the median reads low, ~19 % at one axis fully absorbed)."""
    rng = np.random.default_rng(3)
    n, ratio = 200000, 1.6
    lam = np.stack([rng.uniform(0.7, 1.0, n), rng.uniform(0.03, 0.3, n)], -1)  # the redundancy's eigenvalues
    U = _rotation(rng.uniform(0, np.pi, n))
    R = U @ (lam[..., None] * np.eye(2)) @ np.swapaxes(U, -1, -2)  # (n, 2, 2)
    r = ratio * np.einsum("nab,nb->na", U, np.sqrt(lam) * rng.normal(size=(n, 2)))  # ~ N(0, ratio^2 R)
    q, ok = variance_ratio_samples(r, R)
    assert ok.all()
    ln2 = np.log(2.0)
    assert np.sqrt(np.median(q) / ln2) == pytest.approx(ratio, rel=0.01)
    q_trace = (r * r).sum(-1) / np.trace(R, axis1=1, axis2=2)  # the old sample
    assert np.sqrt(np.mean(q_trace)) == pytest.approx(ratio, rel=0.01)  # right in mean ...
    assert np.sqrt(np.median(q_trace) / ln2) < 0.93 * ratio  # ... and biased low in median
    # the running estimate, solved with what it has so far, converges to the ratio
    est = CameraNoiseEstimate(memory=2000, prior=100)
    for k in range(40):
        sl = slice(k * 500, (k + 1) * 500)
        used = est.ratio("cam0")[np.full(500, 18)]
        est.update("cam0", np.full(500, 18), variance_ratio_samples(r[sl] / used[:, None], R[sl])[0], used)
    assert est.ratio("cam0")[18] == pytest.approx(ratio, rel=0.04)


def test_running_estimate_starts_at_the_prior_converges_and_forgets():
    rng = np.random.default_rng(1)
    est = CameraNoiseEstimate(memory=500, prior=100)
    assert np.all(est.ratio("cam0") == 1.0) and est.camera_ratio("cam0") == 1.0
    est.update("cam0", np.full(5, 18), _frame_samples(rng, 5, 3.0, 0.5)[0], np.ones(5))
    assert 1.0 <= est.camera_ratio("cam0") < 1.2  # five samples against 100 of the prior
    for _ in range(30):  # elbows (group of joints 18, 19) 3x the model, solved with the estimate so far
        j = np.full(50, 18)
        used = est.ratio("cam0")[j]
        q, _ = _frame_samples(rng, 50, 3.0 / used, 0.5)  # whitened by the ratio in use
        est.update("cam0", j, q, used)
    assert est.ratio("cam0")[18] == pytest.approx(3.0, rel=0.1)
    assert est.ratio("cam0")[19] == est.ratio("cam0")[18]  # left and right are one group
    # a group never seen takes the camera's ratio (its prior), the camera's own shrunk to 1 by 100 of 500 samples
    assert est.samples("cam0")[JOINT_GROUPS[4]] == 0
    assert est.ratio("cam0")[4] == pytest.approx(est.camera_ratio("cam0"))
    assert 2.0 < est.camera_ratio("cam0") < 3.0
    for _ in range(20):  # the detector gets better: the memory of 500 samples forgets the old noise
        j = np.full(50, 18)
        used = est.ratio("cam0")[j]
        est.update("cam0", j, _frame_samples(rng, 50, 1.0 / used, 0.5)[0], used)
    assert est.ratio("cam0")[18] == pytest.approx(1.0, rel=0.1)
    assert np.all(est.ratio("other") == 1.0)


def test_bad_settings_are_refused():
    with pytest.raises(FrameError):
        CameraNoiseEstimate(memory=0)
    with pytest.raises(FrameError):
        CameraNoiseEstimate(prior=-1)
    with pytest.raises(FrameError):
        FusionConfig(camera_noise_memory=-1)
    with pytest.raises(FrameError):
        FusionConfig(camera_noise_prior=1e9)


def _run(noise_fracs, memory, seed=4, P=4, F=60, dt=0.05):
    """Fuse F frames of P people seen by cameras whose detectors err ``noise_fracs`` of the person's pixel height
    per axis (the fuser's model: 2 cm at the person, i.e. 1.18 % of 1.7 m); returns the mean fused joint error over
    the last half (m) and the fuser."""
    rng = np.random.default_rng(seed)
    times = np.arange(F) * dt
    truth, _ = make_people(rng, P, times)
    cams = make_cameras(len(noise_fracs))
    ids = np.arange(P, dtype=np.int64) * 3 + 1
    fuser = Fuser(FusionConfig(camera_noise_memory=memory))
    rng_cam = np.random.default_rng(seed + 1000)
    err = []
    for f, t in enumerate(times):
        lid = lidar_frame(rng, t, f, truth[f], ids)
        views = [camera_view(rng_cam, c, t, f, truth[f], ids, noise_frac=nf) for c, nf in zip(cams, noise_fracs)]
        out = fuser.process(lid, views)
        err.append(np.linalg.norm(out.joints - truth[f], axis=-1).mean())
    return float(np.mean(err[F // 2:])), fuser


def test_the_fuser_measures_each_cameras_noise_and_weighs_by_it():
    # detectors at 0.5x, 1.7x and 3.4x the fuser's model (per axis, at the non-extremity joints; test helper:
    # sigma = noise_frac x 1.7 m, x 1.6 at wrists and ankles as the model assumes)
    fracs = (0.006, 0.02, 0.04, 0.02)
    e_on, fuser = _run(fracs, memory=2000)
    e_off, _ = _run(fracs, memory=0)
    truth = np.array(fracs) * 1.7 / 0.02
    est = np.array([fuser.camera_noise.camera_ratio(f"cam{k}") for k in range(len(fracs))])
    # the estimate recovers the truth's ranking and, for the cameras at 1.7x, its size within 25 % (the LiDAR's
    # 3.6 cm per axis against the model's 4.5 cm makes the residuals read low; the data-only leverage reads high);
    # the noisiest camera's share beyond it is taken by the fuser's consistency factor (its residual against the
    # LiDAR joints), which multiplies the same std
    assert np.all(np.argsort(est) == np.argsort(truth, kind="stable")), (est, truth)
    assert np.all(np.abs(est[[1, 3]] / truth[[1, 3]] - 1.0) < 0.25), (est, truth)
    assert est[2] > 1.3 * est[1] and est[0] < 0.5 * est[1]
    # weighing each camera by its own noise beats the one assumed for all
    assert e_on < 0.97 * e_off, (e_on, e_off)


@pytest.mark.parametrize("memory, prior", [(2000, 100), (50, 7), (9, 0), (8, 3)])
def test_the_running_medians_are_the_medians_of_what_is_held(memory, prior):
    """The estimate is np.median of each buffer's newest ``memory`` samples with the prior's pseudo-samples (the
    quantiles of an exponential, of ratio 1 for the camera and of the camera's ratio for each group), however
    full the buffers are."""
    rng = np.random.default_rng(memory)
    est = CameraNoiseEstimate(memory, prior)
    n0 = int(round(prior))
    unit = -np.log1p(-(np.arange(n0) + 0.5) / n0)
    held: dict = {}
    for k in range(120):
        n = int(rng.integers(1, 60))
        j, q, used = rng.integers(0, 24, n), rng.exponential(size=n) * 2, rng.uniform(0.5, 2.0, n)
        cid = f"c{k % 3}"
        est.update(cid, j, q, used)
        v = q * used**2
        h = held.setdefault(cid, {"all": [], **{g: [] for g in range(int(JOINT_GROUPS.max()) + 1)}})
        h["all"] = (h["all"] + v.tolist())[-memory:]
        for g in np.unique(JOINT_GROUPS[j]).tolist():
            h[g] = (h[g] + v[JOINT_GROUPS[j] == g].tolist())[-memory:]
        c2 = np.median(np.r_[h["all"], unit]) / np.log(2.0)
        assert est.camera_ratio(cid) == pytest.approx(np.sqrt(c2), rel=1e-12)
        want = [np.sqrt(np.median(np.r_[h[g], unit * c2]) / np.log(2.0)) if h[g] else np.sqrt(c2)
                for g in JOINT_GROUPS]
        np.testing.assert_allclose(est.ratio(cid), want, rtol=1e-12)


def test_the_cameras_held_are_bounded_and_a_camera_that_left_is_forgotten():
    """Camera ids come from outside: past ``max_cameras`` the least recently updated camera is dropped, never a
    camera still sending; ``forget`` drops one at once and it comes back at the prior."""
    est = CameraNoiseEstimate(memory=50, prior=10, max_cameras=3)
    j, q, used = np.arange(24), np.full(24, 4.0), np.ones(24)  # a camera at twice the modelled std
    for cid in ("a", "b", "c"):
        est.update(cid, j, q, used)
    est.update("a", j, q, used)  # a is the most recent now: b is the oldest
    est.update("d", j, q, used)
    assert est.cameras() == ["c", "a", "d"]
    assert est.camera_ratio("b") == 1.0 and est.camera_ratio("a") > 1.5
    est.forget("a")
    assert est.cameras() == ["c", "d"] and est.camera_ratio("a") == 1.0
    np.testing.assert_array_equal(est.ratio("a"), np.ones(24))
    with pytest.raises(FrameError):
        CameraNoiseEstimate(max_cameras=0)


def test_a_fuser_forgets_a_camera_that_left():
    """``Fuser.forget_camera`` drops the camera's measured noise (the fuser service calls it when a camera leaves)."""
    _, fuser = _run([0.03, 0.012], memory=500, F=10)
    assert sorted(fuser.camera_noise.cameras()) == ["cam0", "cam1"]
    assert fuser.camera_noise.camera_ratio("cam0") > 1.0
    fuser.forget_camera("cam0")
    fuser.forget_camera("never-seen")  # no error
    assert fuser.camera_noise.cameras() == ["cam1"] and fuser.camera_noise.camera_ratio("cam0") == 1.0


def test_exact_keypoints_do_not_take_the_weights_past_the_ratio_range():
    """Cameras without noise (a replay of exact keypoints) measure a ratio near 0; the fuser uses it only down to
    ``CAMERA_NOISE_RATIO_RANGE[0]``, so the pixel floor still holds within that factor."""
    from freecap_core.fusion import CAMERA_NOISE_RATIO_RANGE

    err, fuser = _run([0.0, 0.0, 0.0], memory=500, F=40)
    assert fuser.camera_noise.camera_ratio("cam0") < CAMERA_NOISE_RATIO_RANGE[0]  # the estimate itself goes lower
    used = fuser.last_camera_noise_samples[6]  # the ratio each observation was weighed with
    assert used.min() >= CAMERA_NOISE_RATIO_RANGE[0] and np.isfinite(err)


@pytest.mark.parametrize("memory, prior, max_cameras", [(2000, 100, 256), (50, 7, 3), (9, 0, 2), (8, 3, 5)])
def test_one_update_of_a_frames_cameras_is_one_update_per_camera_to_the_bit(memory, prior, max_cameras):
    """``update_frame`` (all cameras of a frame at once, as the fuser calls it) leaves every estimate, count and
    held camera exactly as ``update`` called camera by camera in order: with repeated ids in a frame, cameras
    evicted by later ones of the same frame, NaN samples, cameras without samples and forgotten ones."""
    rng = np.random.default_rng(memory + max_cameras)
    one, batch = CameraNoiseEstimate(memory, prior, max_cameras), CameraNoiseEstimate(memory, prior, max_cameras)
    names = [f"c{i}" for i in range(7)]
    for _ in range(150):
        C = int(rng.integers(1, 6))
        ids = [str(s) for s in rng.choice(names, C, replace=bool(rng.random() < 0.2))]
        n = int(rng.integers(0, 300))
        cam, j, q, used = rng.integers(0, C, n), rng.integers(0, 24, n), rng.exponential(size=n) * 2, rng.uniform(0.5, 2, n)
        q[rng.random(n) < 0.05] = np.nan
        for k, cid in enumerate(ids):
            if np.any(cam == k):
                one.update(cid, j[cam == k], q[cam == k], used[cam == k])
        batch.update_frame(ids, cam, j, q, used)
        if rng.random() < 0.05:
            gone = str(rng.choice(names))
            one.forget(gone)
            batch.forget(gone)
        assert batch.cameras() == one.cameras()
        for cid in names:
            np.testing.assert_array_equal(batch.ratio(cid), one.ratio(cid))
            np.testing.assert_array_equal(batch.samples(cid), one.samples(cid))
