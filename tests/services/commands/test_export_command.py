"""``freecap export`` on a recording: one file per person, each decoding back to the captured motion."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from freecap_core.bvh import bvh_to_smpl, read_bvh
from freecap_core.frames import LidarPersons, PersonResult, PoseResults
from freecap_core.kinematics import TEMPLATE_TO_ZUP, forward_kinematics
from freecap_core.skeleton import template_offsets
from services.bus.recording import RecordingWriter
from services.cli import main

REPO = Path(__file__).resolve().parents[3]


def write_recording(path: Path, rng, *, persons=3, frames=30, fps=10.0):
    """A recording with a LiDAR stream and a results.smpl stream of known motion (seeded)."""
    truth = {}
    for pid in range(persons):
        t = np.arange(frames) / fps
        root = Rotation.from_euler("z", (rng.uniform(-3, 3) + 0.5 * t)[:, None]) * Rotation.from_matrix(TEMPLATE_TO_ZUP)
        theta = rng.uniform(0.05, 0.4, (24, 3)) * np.sin(2 * np.pi * 0.5 * t[:, None, None] + rng.uniform(0, 6, (24, 3)))
        theta[:, 0] = root.as_rotvec()
        trans = np.stack([pid + 0.3 * t, -1.0 + 0 * t, -0.85 + 0 * t], axis=1)
        h, s = float(rng.uniform(1.55, 1.9)), rng.uniform(0.9, 1.1, 23)
        truth[pid] = dict(theta=theta, trans=trans, joints=forward_kinematics(theta, trans, template_offsets(h, s)),
                          h=h, s=s)
    with RecordingWriter(path, metadata={"scene": "test"}) as w:
        for k in range(frames):
            t = 50.0 + k / fps
            j = np.stack([truth[p]["joints"][k] for p in truth])
            w.append("lidar.lidar0.persons", LidarPersons("lidar0", t, k, np.arange(persons), j,
                                                          np.ones((persons, 24)), j[:, 0]))
            w.append("results.smpl", PoseResults(t, k, tuple(
                PersonResult(p, truth[p]["joints"][k], truth[p]["theta"][k], truth[p]["trans"][k], truth[p]["h"],
                             truth[p]["s"], sensors=("lidar0",)) for p in truth)))
    return truth


def test_export_all_formats(tmp_path, capsys):
    rng = np.random.default_rng(5)
    truth = write_recording(tmp_path / "rec", rng)
    for fmt in ("bvh", "smpl", "json"):
        rc = main(["export", str(tmp_path / "rec"), "--format", fmt, "-o", str(tmp_path / fmt), "--json"])
        assert rc == 0
        rows = json.loads(capsys.readouterr().out)["rows"]
        assert [r["person_id"] for r in rows] == [0, 1, 2] and all(r["frames"] == 30 for r in rows)
    for pid, m in truth.items():
        # BVH: positions to 1e-6 m (file precision 1e-8 m); npz exact float64; JSON 5 decimals
        bvh = bvh_to_smpl(read_bvh((tmp_path / "bvh" / f"person_{pid}.bvh").read_text()))
        np.testing.assert_allclose(bvh.joints_m, m["joints"], atol=1e-6)
        npz = np.load(tmp_path / "smpl" / f"person_{pid}.npz")
        np.testing.assert_allclose(npz["poses"], m["theta"].reshape(30, 72), atol=1e-12)
        assert float(npz["mocap_framerate"]) == pytest.approx(10.0)
        doc = json.loads((tmp_path / "json" / f"person_{pid}.json").read_text())
        np.testing.assert_allclose(doc["trans_m"], m["trans"], atol=1e-5)
    assert not list((tmp_path / "bvh").glob(".*.tmp"))  # atomic writes leave no temp files


def test_export_errors_are_actionable(tmp_path, capsys):
    rng = np.random.default_rng(6)
    write_recording(tmp_path / "rec", rng, persons=1, frames=3)
    assert main(["export", str(tmp_path / "rec"), "-f", "bvh", "-o", str(tmp_path / "o"), "--person", "9"]) == 2
    assert "persons [9] not in the recording" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["export", str(tmp_path / "empty"), "-f", "bvh", "-o", str(tmp_path / "o")]) == 2
    assert "not a FreeCap recording" in capsys.readouterr().err


def test_export_cli_subprocess_with_progress(tmp_path):
    """The installed entry point path: ``python -m services.cli export`` on a results .fcr file."""
    rng = np.random.default_rng(7)
    truth = write_recording(tmp_path / "rec", rng, persons=2, frames=20)
    fcr = tmp_path / "rec" / "streams" / "results.smpl.fcr"
    proc = subprocess.run([sys.executable, "-m", "services.cli", "export", str(fcr), "-f", "bvh", "--units", "m",
                           "-o", str(tmp_path / "out")], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "reading results" in proc.stderr and "writing bvh" in proc.stderr
    back = bvh_to_smpl(read_bvh((tmp_path / "out" / "person_1.bvh").read_text()), units="m")
    np.testing.assert_allclose(back.joints_m, truth[1]["joints"], atol=1e-6)


def test_export_a_recording_made_by_freecap_record(tmp_path, capsys):
    """``freecap record``'s Recorder on a real (in-process) Zenoh session records the results the
    solver would publish; ``freecap export`` turns that recording back into the same motion."""
    zenoh = pytest.importorskip("zenoh")
    from services.bus import keys
    from services.bus.recorder import Recorder
    from services.bus.session import BusConfig

    rng = np.random.default_rng(8)
    src = write_recording(tmp_path / "truth", rng, persons=2, frames=20)  # the motion to publish
    conf = {"mode": "peer", "listen": {"endpoints": []}, "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}}}
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    try:
        rec = Recorder(BusConfig(site="exporttest"), tmp_path / "rec", session=session)
        rec.start()
        from services.bus.recording import Recording

        for payload in Recording(tmp_path / "truth").iter_bytes("results.smpl"):
            session.put(keys.smpl_results("exporttest"), payload)
        deadline = time.monotonic() + 10
        while rec.frames < 20 and time.monotonic() < deadline:
            time.sleep(0.02)
        rec.close()
    finally:
        session.close()
    assert rec.frames == 20
    assert main(["export", str(tmp_path / "rec"), "-f", "bvh", "-o", str(tmp_path / "out"), "-q"]) == 0
    for pid in (0, 1):
        back = bvh_to_smpl(read_bvh((tmp_path / "out" / f"person_{pid}.bvh").read_text()))
        np.testing.assert_allclose(back.joints_m, src[pid]["joints"], atol=1e-6)  # file precision
