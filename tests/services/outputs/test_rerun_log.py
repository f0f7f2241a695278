"""Rerun output: what is logged comes back from the ``.rrd`` through Rerun's own dataframe reader.

Needs ``rerun-sdk`` with its dataframe reader (``datafusion``): the ``test`` extra installs both.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "gateway"))  # test_mesh's tiny SMPL-layout model
rr = pytest.importorskip("rerun")
pytest.importorskip("datafusion")

from freecap_core.frames import CameraEstimate, LidarSweep, PersonResult, PoseResults  # noqa: E402
from freecap_core.skeleton import SMPL_PARENTS  # noqa: E402
from services.bus.recording import RecordingWriter  # noqa: E402
from services.cli import main  # noqa: E402
from services.outputs.rerun_log import TIMELINE, RerunLog, camera_health, open_stream  # noqa: E402

K = np.array([[520.0, 0, 320], [0, 515.0, 240], [0, 0, 1]])


def read_rrd(path, *, latest_at: bool = False) -> dict[str, dict[float, object]]:
    """{column: {capture time s: value}} of every non-null cell, with Rerun's reader (``rerun.chunk``);
    ``latest_at``: what the viewer shows at each time (the latest value, or nothing after a Clear)."""
    store = rr.chunk.RrdReader(str(path)).stream().collect()
    table = store.reader(index=TIMELINE, fill_latest_at=latest_at).to_arrow_table()
    import pyarrow as pa

    times = [ns * 1e-9 for ns in table.column(TIMELINE).cast(pa.int64()).to_pylist()]  # duration, ns
    out: dict[str, dict[float, object]] = {}
    for name in table.column_names:
        if name in (TIMELINE, "log_time"):
            continue
        for t, v in zip(times, table.column(name).to_pylist()):
            if v is not None:
                out.setdefault(name, {})[round(t, 6)] = v
    return out


def frames(rng, n=5):
    res, sweeps, ests = [], [], []
    for k in range(n):
        t = 10.0 + 0.1 * k
        people = [PersonResult(pid, rng.normal(0, 1, (24, 3)), np.zeros((24, 3)), np.zeros(3), 1.7, np.ones(23))
                  for pid in ((3, 8) if k < 3 else (3,))]
        res.append(PoseResults(t, k, tuple(people)))
        sweeps.append(LidarSweep("lidar0", t, k, rng.normal(0, 3, (200, 4)).astype(np.float32)))
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        R *= np.linalg.det(R)
        ests.append(CameraEstimate("cam0", 3.0 + 0.1 * k, t + 0.02, k, np.array([[3, 0]]), np.array([0.9]),
                                   np.array([1]), R, rng.normal(0, 2, 3), K, (640, 480), 7.02, 1.5 + k, 14,
                                   "ok" if k else "searching"))
    return res, sweeps, ests


def check_rrd(path, res, sweeps, ests):
    got = read_rrd(path)
    for r in res:
        for p in r.persons:
            j = got[f"/world/persons/{p.person_id}/joints:Points3D:positions"][round(r.t, 6)]
            np.testing.assert_array_equal(np.array(j, np.float32), p.joints.astype(np.float32))
            bones = np.array(got[f"/world/persons/{p.person_id}/bones:LineStrips3D:strips"][round(r.t, 6)], np.float32)
            np.testing.assert_array_equal(bones[:, 1], p.joints[1:].astype(np.float32))
            np.testing.assert_array_equal(bones[:, 0], p.joints[SMPL_PARENTS[1:]].astype(np.float32))
    # person 8 left after the third frame: cleared, not frozen (the viewer shows nothing from then on)
    shown = read_rrd(path, latest_at=True)["/world/persons/8/joints:Points3D:positions"]
    assert round(res[2].t, 6) in shown and max(shown) < res[3].t
    for s in sweeps:
        pts = got["/world/lidar/lidar0:Points3D:positions"][round(s.t, 6)]
        np.testing.assert_array_equal(np.array(pts, np.float32), s.points[:, :3])
    for e in ests:
        t = round(e.t_lidar, 6)
        cam = {k.split(":", 1)[1]: np.ravel(v[t]) for k, v in got.items() if k.startswith("/world/cameras/cam0:")}
        np.testing.assert_array_equal(cam["Pinhole:image_from_camera"], K.T.ravel())  # Rerun stores column-major
        np.testing.assert_array_equal(cam["Pinhole:resolution"], [640, 480])
        centre = -e.R_cam_from_world.T @ e.t_cam_from_world  # float32 in the file
        np.testing.assert_allclose(cam["Transform3D:translation"], centre, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(cam["Transform3D:mat3x3"].reshape(3, 3).T, e.R_cam_from_world.T, atol=1e-6)
        assert got["/world/cameras/cam0/status:TextLog:text"][t] == [e.status]
        for name, v in camera_health(e).items():
            assert got[f"/health/cam0/{name}:Scalars:scalars"][t] == [pytest.approx(v)]


def test_logged_frames_come_back_from_the_rrd(tmp_path: Path):
    rng = np.random.default_rng(0)
    res, sweeps, ests = frames(rng)
    stream = open_stream(f"save {tmp_path / 'a.rrd'}")
    log = RerunLog(stream)
    for fr in [*res, *sweeps, *ests]:
        assert log.log(fr)
    stream.flush()
    stream.disconnect()
    assert log.logged == {"results": 5, "sweeps": 5, "estimates": 5}
    check_rrd(tmp_path / "a.rrd", res, sweeps, ests)


def test_export_rrd_of_a_recording(tmp_path: Path, capsys):
    rng = np.random.default_rng(1)
    res, sweeps, ests = frames(rng)
    with RecordingWriter(tmp_path / "rec") as w:
        for r, s, e in zip(res, sweeps, ests):
            w.append("lidar.lidar0.points", s)
            w.append("camera.cam0.estimate", e)
            w.append("results.smpl", r)
    assert main(["export", str(tmp_path / "rec"), "-f", "rrd", "-o", str(tmp_path / "out"), "-q", "--json"]) == 0
    row = json.loads(capsys.readouterr().out)["rows"][0]
    assert row["file"] == str(tmp_path / "out" / "recording.rrd")
    assert (row["results"], row["sweeps"], row["estimates"]) == (5, 5, 5)
    check_rrd(row["file"], res, sweeps, ests)


def test_big_sweeps_are_thinned(tmp_path: Path):
    stream = open_stream(f"save {tmp_path / 'b.rrd'}")
    RerunLog(stream, max_points=100).log_sweep(LidarSweep("l", 1.0, 0, np.ones((1000, 4), np.float32)))
    stream.flush()
    stream.disconnect()
    assert len(read_rrd(tmp_path / "b.rrd")["/world/lidar/l:Points3D:positions"][1.0]) == 100


def test_bad_sink_is_an_error():
    with pytest.raises(ValueError, match="spawn"):
        open_stream("print")


def test_meshes_with_an_smpl_model(tmp_path: Path):
    """With a (tiny, SMPL-layout) model the mesh of each result is logged: the model's own forward pass."""
    from tiny_smpl import write_tiny_model

    from freecap_core.smpl_model import load_smpl_model
    from services.outputs.rerun_log import smpl_mesh_fn

    path = write_tiny_model(tmp_path / "tiny.npz")
    model = load_smpl_model(path)
    rng = np.random.default_rng(2)
    theta, betas = rng.normal(0, 0.2, (24, 3)), rng.normal(0, 1, 10)
    verts, joints = model.forward(theta, np.array([3.0, 1.0, -0.9]), betas)
    res = PoseResults(2.0, 0, (PersonResult(4, joints, theta, joints[0], 1.7, np.ones(23), betas),))
    stream = open_stream(f"save {tmp_path / 'm.rrd'}")
    RerunLog(stream, mesh_fn=smpl_mesh_fn(str(path))).log_results(res)
    stream.flush()
    stream.disconnect()
    got = read_rrd(tmp_path / "m.rrd")
    np.testing.assert_allclose(got["/world/persons/4/mesh:Mesh3D:vertex_positions"][2.0], verts, atol=1e-6)
    np.testing.assert_array_equal(np.reshape(got["/world/persons/4/mesh:Mesh3D:triangle_indices"][2.0], (-1, 3)),
                                  model.faces)
