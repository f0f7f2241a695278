"""Frame validation (freecap_core/frames.py): bad shapes, NaN, inf and absurd sizes -> FrameError."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from helpers import sample_frames

from freecap_core.errors import FrameError
from freecap_core.frames import (
    MAX_DETECTIONS,
    MAX_PERSONS,
    MAX_POINTS,
    CameraEstimate,
    CameraKeypoints,
    FusedPersons,
    LidarPersons,
    LidarSweep,
    PersonResult,
    PoseResults,
)


@pytest.fixture
def frames():
    return sample_frames(np.random.default_rng(0))


def _replace(frame, **kw):
    return dataclasses.replace(frame, **kw)


def test_valid_frames_are_frozen_and_read_only(frames):
    sweep, persons, cam, est, fused, res = frames
    assert sweep.points.dtype == np.float32 and persons.track_ids.dtype == np.int64
    assert persons.num_persons == 3 and cam.num_detections == 4 and est.has_pose
    with pytest.raises(dataclasses.FrozenInstanceError):
        sweep.t = 0.0
    with pytest.raises(ValueError):
        persons.joints[0, 0, 0] = 1.0


def test_frames_do_not_alias_or_freeze_the_callers_arrays():
    pts = np.zeros((2, 4), np.float32)
    s = LidarSweep("l", 0.0, 0, pts)
    pts[0, 0] = 9.0
    assert s.points[0, 0] == 0.0


def test_frames_keep_an_immutable_array_without_a_copy_and_copy_a_read_only_view_of_a_writable_one():
    wire = np.frombuffer(np.arange(16, dtype="<f4").tobytes(), np.float32).reshape(4, 4)  # as a decoder gives it
    assert np.shares_memory(LidarSweep("l", 0.0, 0, wire).points, wire)
    pts = np.zeros((2, 4), np.float32)
    view = pts.view()
    view.setflags(write=False)  # read-only, but its owner can still change it
    s = LidarSweep("l", 0.0, 0, view)
    pts[0, 0] = 9.0
    assert s.points[0, 0] == 0.0 and not s.points.flags.writeable


def test_finite_values_whose_squares_overflow_are_accepted_and_nan_or_inf_rejected():
    big = np.full((2, 4), 3e38, np.float32)  # finite; its sum of squares overflows float32
    assert np.array_equal(LidarSweep("l", 0.0, 0, big).points, big)
    K = np.array([[1e200, 0, 1.0], [0, 1e200, 1.0], [0, 0, 1.0]])  # the same in float64
    assert CameraKeypoints("c", 0.0, 0, (8, 8), np.zeros((0, 17, 2)), np.zeros((0, 17)), K).K[0, 0] == 1e200
    for bad in (np.inf, -np.inf, np.nan):
        pts = big.copy()
        pts[1, 2] = bad
        with pytest.raises(FrameError, match="points: contains NaN or inf"):
            LidarSweep("l", 0.0, 0, pts)
    kp = np.full((1, 17, 2), np.nan)  # NaN: a keypoint not detected (allowed), inf never
    assert CameraKeypoints("c", 0.0, 0, (8, 8), kp, np.zeros((1, 17))).num_detections == 1
    kp[0, 3, 1] = -np.inf
    with pytest.raises(FrameError, match="keypoints: contains inf"):
        CameraKeypoints("c", 0.0, 0, (8, 8), kp, np.zeros((1, 17)))


@pytest.mark.parametrize("bad", ["", "a/b", "x" * 65, "cam 0", None, 3])
def test_bad_ids(bad, frames):
    with pytest.raises(FrameError, match="id"):
        _replace(frames[0], sensor_id=bad)
    with pytest.raises(FrameError, match="id"):
        _replace(frames[2], camera_id=bad)


@pytest.mark.parametrize("t", [float("nan"), float("inf"), "1.0", None])
def test_bad_timestamps(t, frames):
    for fr in (frames[0], frames[1], frames[2], frames[4], frames[5]):
        with pytest.raises(FrameError, match="timestamp"):
            _replace(fr, t=t)


def test_lidar_sweep(frames):
    s = frames[0]
    with pytest.raises(FrameError, match=r"points: expected shape \(N, 4\)"):
        _replace(s, points=np.zeros((10, 3)))
    with pytest.raises(FrameError, match="NaN or inf"):
        _replace(s, points=np.full((2, 4), np.nan))
    with pytest.raises(FrameError, match="cannot convert"):
        _replace(s, points=[["a", "b", "c", "d"]])
    big = np.broadcast_to(np.zeros(4, np.float32), (MAX_POINTS + 1, 4))
    with pytest.raises(FrameError, match="exceeds the limit"):
        _replace(s, points=big)
    assert len(_replace(s, points=np.zeros((0, 4))).points) == 0  # an empty sweep is valid


def test_lidar_persons(frames):
    p = frames[1]
    with pytest.raises(FrameError, match=r"joints: expected shape \(3, 24, 3\)"):
        _replace(p, joints=np.zeros((2, 24, 3)))
    j = p.joints.copy()
    j[0, 0, 0] = np.inf
    with pytest.raises(FrameError, match="joints: contains inf"):
        _replace(p, joints=j)
    # NaN = a joint the source does not give: the whole joint NaN, its confidence 0
    j[0, 0, 0] = np.nan
    q = _replace(p, joints=j)
    assert np.all(np.isnan(q.joints[0, 0])) and q.confidence[0, 0] == 0.0 and q.confidence[0, 1] == p.confidence[0, 1]
    np.testing.assert_array_equal(q.joints[1:], p.joints[1:])
    # no centroids (or a NaN row): the mean of the given joints
    j[1] = np.nan
    with pytest.raises(FrameError, match="neither a centroid nor any joint"):
        _replace(p, joints=j, centroids=None)
    cen = p.centroids.copy()
    cen[0] = np.nan
    q = _replace(p, centroids=cen)
    np.testing.assert_allclose(q.centroids[0], p.joints[0].mean(0))
    np.testing.assert_array_equal(q.centroids[1:], p.centroids[1:])
    np.testing.assert_allclose(_replace(p, centroids=None).centroids, p.joints.mean(1))
    with pytest.raises(FrameError, match="confidence: values must lie in"):
        _replace(p, confidence=np.full((3, 24), 1.5))
    with pytest.raises(FrameError, match="duplicate"):
        _replace(p, track_ids=np.array([1, 1, 2]))
    with pytest.raises(FrameError, match="centroids"):
        _replace(p, centroids=np.zeros((3, 2)))
    with pytest.raises(FrameError, match="body_pose"):
        _replace(p, body_pose=np.zeros((3, 23, 3)))
    n = MAX_PERSONS + 1
    with pytest.raises(FrameError, match="exceeds the limit"):
        LidarPersons("l", 0.0, 0, np.arange(n), np.zeros((n, 24, 3)), np.zeros((n, 24)), np.zeros((n, 3)))
    empty = LidarPersons("l", 0.0, 0, np.zeros(0, int), np.zeros((0, 24, 3)), np.zeros((0, 24)), np.zeros((0, 3)))
    assert empty.num_persons == 0


def test_camera_keypoints(frames):
    c = frames[2]
    kp = c.keypoints.copy()
    kp[0, 0, 0] = np.inf
    with pytest.raises(FrameError, match="keypoints: contains inf"):
        _replace(c, keypoints=kp)  # NaN (missing) is allowed, inf never
    with pytest.raises(FrameError, match="keypoints"):
        _replace(c, keypoints=np.zeros((4, 24, 2)))
    with pytest.raises(FrameError, match=r"scores: expected shape \(4, 17\)"):
        _replace(c, scores=np.zeros((3, 17)))
    with pytest.raises(FrameError, match="scores: contains NaN"):
        _replace(c, scores=np.full((4, 17), np.nan))
    with pytest.raises(FrameError, match="scores: values"):
        _replace(c, scores=np.full((4, 17), -0.1))
    for size in [(0, 480), (640, 20000), (640,), "640x480", None]:
        with pytest.raises(FrameError, match="image_size"):
            _replace(c, image_size=size)
    with pytest.raises(FrameError, match="K: focal"):
        _replace(c, K=np.diag([-1.0, 1.0, 1.0]))
    with pytest.raises(FrameError, match="boxes"):
        _replace(c, boxes=np.zeros((4, 5)))
    with pytest.raises(FrameError, match="track_ids"):
        _replace(c, track_ids=np.zeros(3, int))
    d = MAX_DETECTIONS + 1
    with pytest.raises(FrameError, match="exceeds the limit"):
        CameraKeypoints("c", 0.0, 0, (640, 480), np.zeros((d, 17, 2)), np.zeros((d, 17)))


def test_camera_estimate(frames):
    e = frames[3]
    with pytest.raises(FrameError, match="both"):
        _replace(e, t_cam_from_world=None)
    with pytest.raises(FrameError, match="matches"):
        _replace(e, matches=np.zeros((2, 3), int))
    with pytest.raises(FrameError, match="match_confidence"):
        _replace(e, match_confidence=np.zeros(3))
    with pytest.raises(FrameError, match="R_cam_from_world: contains NaN"):
        _replace(e, R_cam_from_world=np.full((3, 3), np.nan))
    with pytest.raises(FrameError, match="K"):
        _replace(e, K=np.eye(2))
    lost = _replace(e, R_cam_from_world=None, t_cam_from_world=None, status="lost")
    assert not lost.has_pose


def test_fused_persons_and_results(frames):
    f, r = frames[4], frames[5]
    with pytest.raises(FrameError, match="bone_lengths"):
        _replace(f, bone_lengths=np.zeros((3, 24)))
    with pytest.raises(FrameError, match="sensors"):
        _replace(f, sensors=(("a",),))
    assert _replace(f, sensors=()).sensors == ((), (), ())
    p = r.persons[0]
    for name, bad in [("joints", np.zeros((17, 3))), ("theta", np.full((24, 3), np.nan)), ("trans", np.zeros(2)),
                      ("bone_scale", np.ones(24)), ("betas", np.ones((2, 10)))]:
        with pytest.raises(FrameError, match=name):
            _replace(p, **{name: bad})
    too_many = tuple(p for _ in range(MAX_PERSONS + 1))
    with pytest.raises(FrameError, match="exceeds"):
        PoseResults(0.0, 0, too_many)
    assert isinstance(PersonResult(1, p.joints, p.theta, p.trans, 1.7, p.bone_scale).fit_err_m, float)
    assert FusedPersons(0.0, 0, np.zeros(0, int), np.zeros((0, 24, 3)), np.zeros((0, 24)), np.zeros((0, 23))).sensors == ()
    assert isinstance(frames[3], CameraEstimate)


@pytest.mark.parametrize("field, bad", [("t", float("nan")), ("t_lidar", "soon"), ("image_size", (0, -5))])
def test_camera_estimate_validates_times_and_image_size(frames, field, bad):
    with pytest.raises(FrameError):
        _replace(frames[3], **{field: bad})


def _fields(e):
    return {f.name: getattr(e, f.name) for f in dataclasses.fields(e)}


def test_camera_estimate_from_own_arrays_equals_the_checked_constructor(frames):
    e = frames[3]
    kw = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in _fields(e).items()}
    fast = CameraEstimate.from_own_arrays(**kw)
    for name, want in _fields(e).items():
        got = getattr(fast, name)
        if isinstance(want, np.ndarray):
            assert got.dtype == want.dtype and got.shape == want.shape and np.array_equal(got, want), name
        else:
            assert got == want or (got != got and want != want), name  # NaN (focal_sigma_px unknown) equals NaN
    # the pose and K are copied: the caller's arrays stay writable and unshared
    assert not np.may_share_memory(fast.R_cam_from_world, kw["R_cam_from_world"])
    # fields left out take the dataclass defaults
    short = {k: v for k, v in kw.items() if k not in ("status", "inliers")}
    assert CameraEstimate.from_own_arrays(**short).status == "ok"


def test_camera_estimate_from_own_arrays_still_rejects_bad_fields(frames):
    kw = _fields(frames[3])
    with pytest.raises(FrameError, match="not finite"):
        CameraEstimate.from_own_arrays(**{**kw, "t_cam_from_world": np.array([0.0, np.inf, 1.0])})
    with pytest.raises(FrameError, match="not finite"):
        CameraEstimate.from_own_arrays(**{**kw, "match_confidence": np.full(len(kw["matches"]), np.nan)})
    with pytest.raises(FrameError, match="matches"):  # a wrong shape takes the checked path, which names it
        CameraEstimate.from_own_arrays(**{**kw, "matches": np.zeros((2, 3), np.int64)})
    with pytest.raises(TypeError, match="unknown"):
        CameraEstimate.from_own_arrays(**kw, colour="red")
    with pytest.raises(TypeError, match="missing"):
        CameraEstimate.from_own_arrays(**{k: v for k, v in kw.items() if k != "seq"})


def _stacked_results(rng, n=3):
    return dict(person_ids=np.arange(n) + 7, joints=rng.normal(size=(n, 24, 3)), theta=rng.normal(size=(n, 24, 3)),
                trans=rng.normal(size=(n, 3)), height_m=rng.uniform(1.5, 1.9, n), bone_scale=rng.uniform(0.9, 1.1, (n, 23)),
                sensors=[("lidar0", f"cam{k}") for k in range(n)], fit_err_m=rng.uniform(0, 0.02, n),
                betas=rng.normal(size=(n, 10)), confidence=rng.uniform(0, 1, (n, 24)))


def test_person_results_checked_once_per_frame_equal_the_constructor_field_for_field():
    kw = _stacked_results(np.random.default_rng(3))
    many = PersonResult.many(**kw)
    assert len(many) == 3
    for k, r in enumerate(many):
        one = PersonResult(int(kw["person_ids"][k]), kw["joints"][k], kw["theta"][k], kw["trans"][k],
                           float(kw["height_m"][k]), kw["bone_scale"][k], kw["betas"][k], kw["sensors"][k],
                           float(kw["fit_err_m"][k]), kw["confidence"][k])
        for f in dataclasses.fields(PersonResult):
            a, b = getattr(r, f.name), getattr(one, f.name)
            if isinstance(b, np.ndarray):
                assert a.dtype == b.dtype and np.array_equal(a, b) and not a.flags.writeable
            else:
                assert type(a) is type(b) and a == b
    kw["joints"][0, 0, 0] = 5.0  # the results do not alias the caller's arrays
    assert many[0].joints[0, 0] != 5.0
    assert PersonResult.many(**dict(kw, betas=None, confidence=None))[1].betas is None
    assert PersonResult.many(**{**kw, **{k: v[:0] for k, v in kw.items() if k != "sensors"}, "sensors": []}) == ()


@pytest.mark.parametrize("field, bad, match", [
    ("theta", lambda a: a.__setitem__((1, 2, 0), np.nan) or a, "theta: contains NaN or inf"),
    ("trans", lambda a: a.__setitem__((2, 1), np.inf) or a, "trans: contains NaN or inf"),
    ("joints", lambda a: a[:, :17], r"joints: expected shape \(3, 24, 3\)"),
    ("bone_scale", lambda a: a[:2], r"bone_scale: expected shape \(3, 23\)"),
    ("confidence", lambda a: a + 1.0, r"confidence: values must lie in \[0, 1\]"),
    ("betas", lambda a: a.__setitem__((0, 0), -np.inf) or a, "betas: contains NaN or inf"),
    ("sensors", lambda a: a[:2], "sensors: 2 entries for 3 persons"),
])
def test_person_results_checked_once_per_frame_still_reject_bad_fields(field, bad, match):
    kw = _stacked_results(np.random.default_rng(4))
    kw[field] = bad(kw[field])
    with pytest.raises(FrameError, match=match):
        PersonResult.many(**kw)
