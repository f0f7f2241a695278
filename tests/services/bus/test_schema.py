"""The wire schema (services/schema.py): round trips, versioning, hostile input, golden bytes."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from helpers import frames_equal, sample_frames
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from freecap_core.errors import FrameError
from freecap_core.frames import MAX_FACING_LLR, MAX_WIRE_FLOAT, CameraKeypoints, LidarPersons, LidarSweep
from services.bus import schema
from services.bus.schema import WireError

#: One small frame, byte for byte, as docs/formats.md shows it: LidarSweep("lidar0", t=1.5,
#: seq=7, points [[1, 2, -0.5, 0.25], [10, 0, -1.75, 1]] float32). If this changes, the wire
#: format changed: bump the schema version and update docs/formats.md.
GOLDEN_SWEEP_HEX = (
    "86"                                          # map of 6
    "a6736368656d61" "b3667265656361702e6c696461725f7377656570"  # "schema": "freecap.lidar_sweep"
    "a176" "920100"                               # "v": [1, 0]
    "a174" "cb3ff8000000000000"                   # "t": 1.5 (float64)
    "a3736571" "07"                               # "seq": 7
    "a673656e736f72" "a66c6964617230"             # "sensor": "lidar0"
    "a6706f696e7473" "83"                         # "points": map of 3
    "a26e64" "a33c6634"                           #   "nd": "<f4"
    "a57368617065" "920204"                       #   "shape": [2, 4]
    "a464617461" "c420"                           #   "data": bin 32 bytes
    "0000803f00000040000000bf0000803e"            #   1.0 2.0 -0.5 0.25
    "00002041000000000000e0bf0000803f"            #   10.0 0.0 -1.75 1.0
)


def _golden_frame():
    pts = np.array([[1.0, 2.0, -0.5, 0.25], [10.0, 0.0, -1.75, 1.0]], np.float32)
    return LidarSweep("lidar0", 1.5, 7, pts)


def test_golden_bytes():
    assert schema.encode(_golden_frame()).hex() == GOLDEN_SWEEP_HEX
    frames_equal(schema.decode(bytes.fromhex(GOLDEN_SWEEP_HEX)), _golden_frame(), float32=False)


@pytest.mark.parametrize("optional", [True, False])
def test_round_trip_every_frame_type(optional):
    frames = sample_frames(np.random.default_rng(1), optional=optional)
    names = set()
    for fr in frames:
        payload = schema.encode(fr)
        back = schema.decode(payload)
        frames_equal(fr, back)  # joints etc. travel as float32: 1e-6 relative
        names.add(schema.unpack(payload)["schema"])
        assert schema.encode(back) == payload  # decode/encode is a fixed point
    assert names == set(schema.SCHEMA_VERSIONS)


def test_float64_fields_stay_exact():
    est = sample_frames(np.random.default_rng(2))[3]
    back = schema.decode(schema.encode(est))
    np.testing.assert_array_equal(back.R_cam_from_world, est.R_cam_from_world)  # poses travel as <f8
    np.testing.assert_array_equal(back.K, est.K)
    assert back.t == est.t and back.t_lidar == est.t_lidar and back.clock_offset_s == est.clock_offset_s


def _wire(frame=None) -> dict:
    return schema.unpack(schema.encode(frame or _golden_frame()))


def _pack(d) -> bytes:
    return msgpack.packb(d, use_bin_type=True)


def test_versioning():
    d = _wire()
    d["v"] = [1, 7]  # newer minor: accepted, unknown fields ignored
    d["new_field_from_the_future"] = {"x": 1}
    frames_equal(schema.decode(_pack(d)), _golden_frame(), float32=False)
    d["v"] = [2, 0]
    with pytest.raises(WireError, match="unsupported major version 2"):
        schema.decode(_pack(d))
    d["v"] = [0, 9]
    with pytest.raises(WireError, match="major"):
        schema.decode(_pack(d))
    for bad in ("1.0", [1], [1, "0"], None):
        d["v"] = bad
        with pytest.raises(WireError, match="version"):
            schema.decode(_pack(d))
    d = _wire()
    d["schema"] = "freecap.lidar_sweeps"
    with pytest.raises(WireError, match="unknown schema"):
        schema.decode(_pack(d))
    del d["schema"]
    with pytest.raises(WireError, match="unknown schema"):
        schema.decode(_pack(d))


@pytest.mark.parametrize("payload", [b"", b"\xc1", b"\x92\x01", b"\x86\xa6sch", "not bytes", b"\xff" * 10,
                                     _pack([1, 2, 3]), _pack("freecap.lidar_sweep")])
def test_malformed_msgpack(payload):
    with pytest.raises(WireError):
        schema.decode(payload)


def test_camera_keypoints_time_uncertainty_travels_and_is_checked():
    kp, sc = np.zeros((1, 17, 2)), np.full((1, 17), 0.5)
    fr = CameraKeypoints("phone-1", 12.5, 3, (640, 360), kp, sc, t_sigma_s=0.0031)
    assert schema.decode(schema.encode(fr)).t_sigma_s == pytest.approx(0.0031)
    d = schema.unpack(schema.encode(fr))
    for bad, match in ((-0.1, "plausible"), (float("nan"), "finite"), ("soon", "number")):
        d["t_sigma_s"] = bad
        with pytest.raises(WireError, match=match):
            schema.decode(_pack(d))
    d.pop("t_sigma_s")  # a 1.0 producer (no field): unknown
    assert schema.decode(_pack(d)).t_sigma_s is None


def test_camera_keypoints_on_the_lidar_time_base_says_so_and_an_older_frame_is_on_its_own_clock():
    kp, sc = np.zeros((1, 17, 2)), np.full((1, 17), 0.5)
    on_base = CameraKeypoints("phone-1", 12.5, 3, (640, 360), kp, sc, t_sigma_s=0.004, t_lidar_base=True)
    assert schema.decode(schema.encode(on_base)).t_lidar_base is True
    own = CameraKeypoints("cam0", 12.5, 3, (640, 360), kp, sc, t_sigma_s=0.004)
    assert schema.decode(schema.encode(own)).t_lidar_base is False
    d = schema.unpack(schema.encode(on_base))
    d["t_lidar_base"] = "yes"
    with pytest.raises(WireError, match="bool"):
        schema.decode(_pack(d))
    d.pop("t_lidar_base")  # a 1.1 producer (no field): the camera's own clock
    assert schema.decode(_pack(d)).t_lidar_base is False


def test_bad_fields():
    d = _wire()
    del d["points"]
    with pytest.raises(WireError, match="missing or malformed"):
        schema.decode(_pack(d))
    d = _wire()
    d["seq"] = 7.5
    with pytest.raises(WireError, match="seq"):
        schema.decode(_pack(d))
    d = _wire()
    d["t"] = "soon"
    with pytest.raises(WireError, match="timestamp"):
        schema.decode(_pack(d))
    d = _wire()
    d["sensor"] = "../../etc"
    with pytest.raises(WireError, match="id"):
        schema.decode(_pack(d))


@pytest.mark.parametrize("mutate, match", [
    (lambda a: a.update(nd="|O"), "not allowed"),                 # object arrays (pickle) never
    (lambda a: a.update(nd=">f4"), "not allowed"),                # big-endian is not the wire format
    (lambda a: a.update(nd="<c16"), "not allowed"),
    (lambda a: a.update(shape=[2, 5]), "do not match"),           # 32 bytes are not 2x5 float32
    (lambda a: a.update(shape=[3, 4]), "do not match"),
    (lambda a: a.update(shape=[2, -4]), "bad shape"),
    (lambda a: a.update(shape="2x4"), "bad shape"),
    (lambda a: a.update(shape=[1] * 7), "bad shape"),
    (lambda a: a.update(shape=[1 << 20, 1 << 20]), "exceeds the limit"),
    (lambda a: a.update(data="0000"), "bytes"),
    (lambda a: a.pop("data"), "nd, shape, data"),
    (lambda a: a.update(nd="<f8", data=a["data"] * 2, shape=[4, 2]), r"points: expected shape \(N, 4\)"),
])
def test_bad_arrays(mutate, match):
    d = _wire()
    mutate(d["points"])
    with pytest.raises(WireError, match=match):
        schema.decode(_pack(d))


def test_wrong_dtype_and_shape_for_the_field():
    d = _wire(sample_frames(np.random.default_rng(3))[1])  # LidarPersons
    d["joints"] = schema.encode_array(np.zeros((3, 17, 3), np.float32))
    with pytest.raises(WireError, match="joints: expected shape"):
        schema.decode(_pack(d))
    d = _wire(sample_frames(np.random.default_rng(3))[1])
    d["track_ids"] = schema.encode_array(np.array([1.5, 2.5, 3.5]))  # float ids are converted... to 1, 2, 3
    fr = schema.decode(_pack(d))
    assert fr.track_ids.dtype == np.int64
    d["joints"] = schema.encode_array(np.full((3, 24, 3), np.inf, np.float32))
    with pytest.raises(WireError, match="contains inf"):
        schema.decode(_pack(d))


def test_lidar_persons_nan_joints_joint_sets_and_no_centroids_on_the_wire():
    """lidar_persons 1.1: NaN = a joint not given (confidence 0), centroids may be nil (derived), and
    an outside producer may send another joint set (``joint_set``: "coco17" or SMPL joint names)."""
    from freecap_core.skeleton import SMPL_JOINT_INDEX

    rng = np.random.default_rng(4)
    d = _wire(sample_frames(rng)[1])
    J = schema.decode_array(d["joints"], "joints").copy()
    J[0, [3, 6, 9]] = np.nan
    d["joints"] = schema.encode_array(J)
    d["centroids"] = None
    d["v"] = [1, 0]  # an older producer's version: NaN joints decode the same
    fr = schema.decode(_pack(d))
    assert np.all(fr.confidence[0, [3, 6, 9]] == 0.0) and np.all(np.isnan(fr.joints[0, [3, 6, 9]]))
    np.testing.assert_allclose(fr.centroids[0], np.nanmean(J[0], axis=0), rtol=1e-6)
    again = schema.decode(schema.encode(fr))  # FreeCap re-encodes SMPL-24, NaN kept
    np.testing.assert_array_equal(again.joints, fr.joints)
    np.testing.assert_allclose(again.centroids, fr.centroids, rtol=1e-6)  # float32 on the wire
    # a COCO-17 producer, and one sending a named subset
    coco = rng.normal(size=(3, 17, 3)).astype(np.float32)
    d.update(joints=schema.encode_array(coco), confidence=schema.encode_array(np.ones((3, 17), np.float32)),
             joint_set="coco17")
    fr = schema.decode(_pack(d))
    assert fr.joints.shape == (3, 24, 3)
    np.testing.assert_array_equal(fr.joints[:, SMPL_JOINT_INDEX["left_hip"]], coco[:, 11])
    d.update(joints=schema.encode_array(coco[:, :2]), confidence=schema.encode_array(np.ones((3, 2), np.float32)),
             joint_set=["neck", "pelvis"])
    fr = schema.decode(_pack(d))
    np.testing.assert_array_equal(fr.joints[:, 0], coco[:, 1])
    assert int(np.isfinite(fr.joints[..., 0]).sum()) == 6
    d["joint_set"] = ["neck", "nose"]
    with pytest.raises(WireError, match="not SMPL-24 joints"):
        schema.decode(_pack(d))


def test_lidar_persons_facing_evidence_travels_and_an_older_frame_without_it_still_decodes():
    """lidar_persons 1.3: ``facing_llr`` (P,) nats for the facing as given, NaN = none for that person; a frame
    without it (a 1.2 producer's, or a source that gives none) has no such key and decodes to None."""
    rng = np.random.default_rng(5)
    with_llr, without = sample_frames(rng, optional=True)[1], sample_frames(rng, optional=False)[1]
    assert with_llr.facing_llr is not None and without.facing_llr is None
    d = _wire(with_llr)
    assert d["v"] == [1, 3] and d["facing_llr"]["nd"] == "<f4" and d["facing_llr"]["shape"] == [3]
    back = schema.decode(_pack(d))
    np.testing.assert_array_equal(back.facing_llr, [2.5, np.nan, -7.25])  # exact in float32, NaN kept
    assert schema.encode(back) == schema.encode(with_llr)
    d = _wire(without)
    assert "facing_llr" not in d
    assert schema.decode(_pack(d)).facing_llr is None
    old = _wire(with_llr)
    del old["facing_llr"]
    old["v"] = [1, 2]  # an older producer: no evidence, everything else as before
    fr = schema.decode(_pack(old))
    assert fr.facing_llr is None
    frames_equal(fr, LidarPersons(**{f: getattr(with_llr, f) for f in (
        "sensor_id", "t", "seq", "track_ids", "joints", "confidence", "centroids", "body_pose",
        "body_pose_sigma_rad")}))
    bad = _wire(with_llr)
    bad["facing_llr"] = schema.encode_array(np.array([1.0, np.inf, 0.0], np.float32))
    with pytest.raises(WireError, match="facing_llr: contains inf"):
        schema.decode(_pack(bad))
    bad["facing_llr"] = schema.encode_array(np.zeros(2, np.float32))
    with pytest.raises(WireError, match="facing_llr"):
        schema.decode(_pack(bad))


def test_a_lidar_frame_whose_values_the_wire_cannot_carry_is_refused_where_it_is_built():
    """A finite float64 beyond float32's range would arrive as inf, and the receiver would refuse the whole frame
    (every person's pose lost for one value): such a frame is refused where it is built, with the field's name.
    facing_llr is bounded at MAX_FACING_LLR (1e6 nats: no evidence is that strong); joints and centroids at
    float32's largest value. Up to the bounds the frame travels, the values exact where float32 holds them."""
    rng = np.random.default_rng(6)
    fr = sample_frames(rng, optional=True)[1]
    fields = {f: getattr(fr, f) for f in ("sensor_id", "t", "seq", "track_ids", "joints", "confidence", "centroids",
                                          "body_pose", "body_pose_sigma_rad")}
    assert MAX_FACING_LLR == 1e6 and MAX_WIRE_FLOAT == float(np.finfo(np.float32).max)
    at_bound = LidarPersons(**fields, facing_llr=[MAX_FACING_LLR, np.nan, -MAX_FACING_LLR])
    back = schema.decode(schema.encode(at_bound))
    np.testing.assert_array_equal(back.facing_llr, [1e6, np.nan, -1e6])  # 1e6 is exact in float32
    for llr in (1e39, -2e6, np.nextafter(1e6, np.inf)):
        with pytest.raises(FrameError, match=r"facing_llr: a value beyond \+-1e\+06"):
            LidarPersons(**fields, facing_llr=[0.0, llr, 1.0])
    far = np.array(fr.joints)
    far[1, 4, 0] = 3e38  # within float32: travels
    back = schema.decode(schema.encode(LidarPersons(**{**fields, "joints": far})))
    assert np.isfinite(back.joints[1, 4, 0]) and back.joints[1, 4, 0] == np.float32(3e38)
    far[1, 4, 0] = 1e39  # finite in float64, inf in float32
    with pytest.raises(FrameError, match="joints: a value beyond"):
        LidarPersons(**{**fields, "joints": far})
    cen = np.array(fr.centroids)
    cen[0, 2] = -1e300
    with pytest.raises(FrameError, match="centroids: a value beyond"):
        LidarPersons(**{**fields, "centroids": cen})


def test_absurd_sizes():
    with pytest.raises(WireError, match="exceeds the limit"):
        schema.unpack(b"\x00" * (schema.MAX_FRAME_BYTES + 1))
    # a shape whose element count overflows int64 must not slip through the limit check
    d = _wire()
    d["points"].update(shape=[1 << 32, 1 << 32], data=b"")
    with pytest.raises(WireError):
        schema.decode(_pack(d))
    # more persons than a frame may hold
    n = 300
    d = _wire(sample_frames(np.random.default_rng(4))[1])
    d.update(track_ids=schema.encode_array(np.arange(n)), joints=schema.encode_array(np.zeros((n, 24, 3), np.float32)),
             confidence=schema.encode_array(np.zeros((n, 24), np.float32)),
             centroids=schema.encode_array(np.zeros((n, 3), np.float32)), body_pose=None)
    with pytest.raises(WireError, match="exceeds the limit"):
        schema.decode(_pack(d))


def test_encode_array_is_little_endian_c_order():
    a = np.arange(6, dtype=">i4").reshape(2, 3).T  # big-endian, Fortran order
    enc = schema.encode_array(a)
    assert enc["nd"] == "<i4" and enc["shape"] == [3, 2]
    np.testing.assert_array_equal(schema.decode_array(enc), a)
    dec = schema.decode_array(enc)
    assert not dec.flags.writeable  # a read-only view of the frame's bytes, not a copy
    assert np.shares_memory(dec, np.frombuffer(enc["data"], np.uint8))
    assert schema.encode_array(np.zeros(2, np.float16))["nd"] == "<f8"
    with pytest.raises(TypeError, match="not a FreeCap frame"):
        schema.encode(object())


# ----------------------------------------------------------------------- property: any valid frame round-trips
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(0, 12), d=st.integers(0, 9), seed=st.integers(0, 2**32 - 1),
       t=st.floats(-1e6, 1e6, allow_nan=False), seq=st.integers(0, 2**62))
def test_random_frames_round_trip(n, d, seed, t, seq):
    rng = np.random.default_rng(seed)
    persons = LidarPersons("lidar_0", t, seq, rng.choice(10_000, size=n, replace=False), rng.normal(size=(n, 24, 3)) * 30,
                           rng.uniform(size=(n, 24)), rng.normal(size=(n, 3)))
    kp = rng.uniform(-100, 5000, size=(d, 17, 2))
    kp[rng.uniform(size=(d, 17)) < 0.2] = np.nan  # missing keypoints travel as NaN
    cam = CameraKeypoints("c.1", t, seq, (4000, 3000), kp, rng.uniform(size=(d, 17)))
    for fr in (persons, cam):
        back = schema.decode(schema.encode(fr))
        frames_equal(fr, back)  # float32 on the wire: 1e-6 relative
        assert back.seq == seq and back.t == t


@pytest.mark.parametrize("obj", [{"nd": "<f4", "shape": [1], "x": 1},
                                 {"nd": "<f4", "shape": [1 << 32, 1 << 32], "data": b""}])
def test_decode_array_alone_raises_wire_error(obj):
    with pytest.raises(WireError):
        schema.decode_array(obj)
