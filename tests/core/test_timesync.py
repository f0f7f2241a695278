"""Tests of freecap_core.timesync: interpolation, extrapolation, gaps, appearing tracks, offset search."""

from __future__ import annotations

import numpy as np
import pytest

from freecap_core.timesync import FrameInterval, LidarBuffer, search_offset

VEL = np.array([1.0, -0.5, 0.2])  # m/s


def _frame(t, ids, v=VEL):
    """Joints moving at constant velocity v m/s: exactly linear in t, so interpolation is exact."""
    ids = np.asarray(ids)
    base = ids[:, None, None] * 10.0 + np.arange(24)[None, :, None] * 0.01
    return ids, base + v * t, np.ones((len(ids), 24))


def test_interpolation_and_extrapolation_are_exact_on_linear_motion():
    buf = LidarBuffer(horizon_s=2.0, max_extrapolation_s=0.3)
    for k in range(10):
        buf.push(0.1 * k, *_frame(0.1 * k, [3, 1, 2]))
    for t in (0.0, 0.234, 0.55, 0.9, 1.05, 1.15):  # 1.05 / 1.15: beyond the newest frame (0.9)
        ids, J, C = buf.at(t)
        _, want, _ = _frame(t, [1, 2, 3])
        assert ids.tolist() == [1, 2, 3]
        assert np.allclose(J, want, atol=1e-9)
    ids, J, C = buf.at(1.3)  # 0.4 s past the newest frame: beyond max_extrapolation_s
    assert len(ids) == 0 and J.shape == (0, 24, 3)


def test_tracks_appearing_and_leaving_and_bounded_history():
    buf = LidarBuffer(horizon_s=1.0)
    buf.push(0.0, *_frame(0.0, [1, 2]))
    buf.push(0.1, *_frame(0.1, [2, 3]))
    ids, J, _ = buf.at(0.03)  # 2 interpolated; 1 and 3 (one frame each) taken as they are
    assert ids.tolist() == [1, 2, 3]
    _, want1, _ = _frame(0.0, [1])
    _, want2, _ = _frame(0.03, [2])
    assert np.allclose(J[0], want1[0]) and np.allclose(J[1], want2[0], atol=1e-9)
    ids, J, _ = buf.at(0.2)  # extrapolating; track 1 (missed by the newest sweep) is held where it was
    assert ids.tolist() == [1, 2, 3]
    assert np.allclose(J[0], _frame(0.0, [1])[1][0]) and np.allclose(J[1], _frame(0.2, [2])[1][0])
    for k in range(2, 40):
        buf.push(0.1 * k, *_frame(0.1 * k, [2]))
    lo, hi = buf.t_range
    assert hi - lo <= 1.1 and len(buf) <= 12
    buf.push(0.5, *_frame(0.5, [9]))  # older than the newest: ignored
    assert buf.t_range[1] == hi


def test_nan_joints_get_zero_confidence():
    buf = LidarBuffer()
    ids, J, C = _frame(0.0, [1])
    J[0, 5] = np.nan
    buf.push(0.0, ids, J, C)
    _, J2, C2 = buf.at(0.0)
    assert C2[0, 5] == 0 and np.isfinite(J2).all()


def test_search_offset_finds_minimum():
    rng = np.random.default_rng(0)
    for true in rng.uniform(-0.28, 0.28, 5):
        best, val = search_offset(lambda o, tr=true: abs(o - tr), -0.3, 0.3, coarse_step=0.03, fine_step=0.002)
        assert abs(best - true) <= 0.001 + 1e-9  # half the fine step
    assert search_offset(lambda o: float("nan"), -0.3, 0.3, coarse_step=0.1, fine_step=0.01)[1] == float("inf")


def test_reduced_buffer_equals_reducing_the_interpolated_joints():
    # reduce=lidar_pcm_joints stores the 15 PCM joints per frame; interpolating them must give what
    # reducing the interpolated 24 joints gives (selection, means and minima commute with linear
    # interpolation): equal to float rounding (1e-12 m), with random motion, confidences and a track
    # that appears and one the newest sweep misses (held / extrapolated).
    from freecap_core.bodypose import NUM_PCM, lidar_pcm_joints

    rng = np.random.default_rng(3)
    full = LidarBuffer(horizon_s=2.0, max_extrapolation_s=0.3)
    red = LidarBuffer(horizon_s=2.0, max_extrapolation_s=0.3, reduce=lidar_pcm_joints)
    assert len(red.at(0.0)[0]) == 0
    for k in range(8):
        ids = np.array([1, 2, 5]) if k < 4 else (np.array([1, 2, 7]) if k < 7 else np.array([2, 7]))
        J = rng.normal(0, 1, (len(ids), 24, 3))
        C = rng.uniform(0.2, 1.0, (len(ids), 24))
        full.push(0.1 * k, ids, J, C)
        red.push(0.1 * k, ids, J, C)
    for t in (0.05, 0.33, 0.41, 0.68, 0.75, 0.9):
        i0, J0, C0 = full.at(t)
        i1, J1, C1 = red.at(t)
        X0, w0 = lidar_pcm_joints(J0, C0)
        assert i0.tolist() == i1.tolist() and J1.shape == (len(i1), NUM_PCM, 3)
        assert np.allclose(J1, X0, atol=1e-12) and np.allclose(C1, w0, atol=1e-12)
    assert red.at(5.0)[1].shape == (0, NUM_PCM, 3)


def test_resumable_bounded_minimisation_matches_scipy():
    # the generator version of the bounded Brent search must make exactly scipy's evaluations and give its
    # answer (the matcher's blocking refits, budget 0, reproduce the earlier scipy-based ones bit for bit)
    from scipy.optimize import minimize_scalar

    from freecap_core.timesync import minimize_bounded_steps, run_steps

    rng = np.random.default_rng(0)
    for k in range(60):
        c, a = rng.uniform(-1, 1), rng.uniform(0.5, 3)

        def f(x, c=c, a=a, k=k):
            return a * (x - c) ** 2 + 0.1 * np.sin(7 * x) + (abs(x) ** 3 if k % 2 else 0.0)

        lo, hi = sorted(rng.uniform(-2, 2, 2))
        xatol = (2e-3, 1e-5, 0.1)[k % 3]
        seen_scipy, seen_ours = [], []
        ref = minimize_scalar(lambda x, seen=seen_scipy: (seen.append(x), f(x))[1], bounds=(lo, hi), method="bounded",
                              options={"xatol": xatol})

        def steps(x, seen=seen_ours, f=f):
            seen.append(x)
            yield  # a step: the search is resumed after it
            return f(x)

        gen = minimize_bounded_steps(steps, lo, hi, xatol=xatol)
        n_yields = 0
        while True:
            try:
                next(gen)
                n_yields += 1
            except StopIteration as stop:
                x, fx = stop.value
                break
        assert seen_ours == seen_scipy and x == ref.x and fx == ref.fun
        assert n_yields == len(seen_ours)  # every evaluation's step passed through to the caller
        assert run_steps(minimize_bounded_steps(steps, lo, hi, xatol=xatol)) == (x, fx)


def test_offset_search_steps_and_snapshot():
    from freecap_core.timesync import run_steps, search_offset_steps

    def steps(o):
        yield
        return (o - 0.123) ** 2

    assert run_steps(search_offset_steps(steps, -0.3, 0.3, coarse_step=0.05, fine_step=0.005))[0] == 0.125
    # a snapshot keeps its history while the live buffer moves on and drops old frames
    buf = LidarBuffer(horizon_s=0.5)
    for k in range(6):
        buf.push(0.1 * k, *_frame(0.1 * k, [1, 2]))
    snap = buf.snapshot()
    for k in range(6, 20):
        buf.push(0.1 * k, *_frame(0.1 * k, [1, 2]))
    assert snap.t_range == (0.0, 0.5) and buf.t_range[0] > 1.0
    ids, J, _ = snap.at(0.25)
    assert ids.tolist() == [1, 2] and np.allclose(J, _frame(0.25, [1, 2])[1], atol=1e-9)
    assert len(buf.at(0.25)[0]) == 0  # the live buffer no longer holds t = 0.25


def test_frame_interval_is_the_median_of_the_last_positive_gaps():
    iv = FrameInterval(samples=3)
    assert iv.median_s is None
    for t in (0.0, 0.1, 0.1, 0.05, 0.25, 0.30, 0.40):  # a repeated frame and a jump back are no interval
        iv.push(t)
    assert iv.median_s == pytest.approx(0.1)  # gaps kept: 0.2 (0.05 -> 0.25), 0.05, 0.1
    iv.push(float("nan"))
    iv.restart()
    iv.push(10.0)  # after a restart the first frame makes no gap
    assert iv.median_s == pytest.approx(0.1)
    with pytest.raises(ValueError, match="samples"):
        FrameInterval(samples=0)


def test_brackets_says_where_at_interpolates():
    buf = LidarBuffer(horizon_s=10.0, max_gap_s=0.5)
    j = np.zeros((1, 24, 3))
    for t in (1.0, 1.1, 2.0):  # a 0.9 s gap after 1.1
        buf.push(t, np.array([3]), j, np.ones((1, 24)))
    assert buf.brackets(1.05) and buf.brackets(1.0) and buf.brackets(1.1)
    assert not buf.brackets(0.95)  # older than the buffer: at() holds the oldest sweep
    assert not buf.brackets(1.5)  # across the gap: at() takes the nearer sweep
    assert not buf.brackets(2.05) and not buf.brackets(float("nan"))  # past the newest: extrapolated
