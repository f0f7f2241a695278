"""``freecap models``: downloads (faked network) are verified, extracted and stored atomically."""

from __future__ import annotations

import pytest

from freecap_core.pose2d import DetectorConfig, Pose2DConfig, PoseModelConfig, TopDownPose
from services.offline.stand_in_models import make_blob_pose_onnx, make_box_detector_onnx


@pytest.fixture(scope="module")
def pose_model(tmp_path_factory):
    path = tmp_path_factory.mktemp("onnx") / "pose.onnx"
    make_blob_pose_onnx(path, input_wh=(30, 40), split=2, channel=1)
    return path


def det_model(directory):
    path = directory / "det.onnx"
    make_box_detector_onnx(path, input_wh=(64, 64), threshold=0.5)
    return path


def _zip_with(onnx_bytes: bytes) -> bytes:
    import io
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("rtmpose-m/end2end.onnx", onnx_bytes)
        zf.writestr("rtmpose-m/pipeline.json", "{}")
    return buf.getvalue()


def test_models_download_offline_fails_clearly(tmp_path, monkeypatch, capsys):
    import urllib.error
    import urllib.request

    from services.commands import models as mcmd

    def no_network(*a, **k):
        raise urllib.error.URLError("[Errno -2] Name or service not known")

    monkeypatch.setattr(urllib.request, "urlopen", no_network)
    from services.cli import main

    assert main(["models", "download", "--dir", str(tmp_path), "rtmpose-m"]) == 1
    err = capsys.readouterr().err
    assert "no internet access" in err and "end2end.onnx" in err
    assert not (tmp_path / "rtmpose-m.onnx").exists()
    with pytest.raises(RuntimeError, match="unknown model"):
        mcmd.download(["rtmpose-x"], tmp_path)


def test_models_download_records_then_verifies_checksum(tmp_path, monkeypatch, pose_model):
    import hashlib

    from services.commands import models as mcmd

    good = _zip_with(pose_model.read_bytes())
    monkeypatch.setattr(mcmd, "_fetch", lambda url, timeout: good)
    rows = mcmd.download(["rtmpose-m"], tmp_path)
    assert rows[0]["sha256"] == hashlib.sha256(good).hexdigest() and not rows[0]["verified"]
    out = tmp_path / "rtmpose-m.onnx"
    assert out.read_bytes() == pose_model.read_bytes()          # end2end.onnx extracted
    assert hashlib.sha256(good).hexdigest() in (tmp_path / "SHA256SUMS").read_text()
    # the written file loads as the pose model of the pipeline
    TopDownPose(Pose2DConfig(DetectorConfig(str(det_model(tmp_path))), PoseModelConfig(str(out))))
    # second download: must match the recorded digest; a changed file is refused, nothing overwritten
    assert mcmd.download(["rtmpose-m"], tmp_path)[0]["verified"]
    monkeypatch.setattr(mcmd, "_fetch", lambda url, timeout: _zip_with(b"tampered"))
    with pytest.raises(RuntimeError, match="does not match"):
        mcmd.download(["rtmpose-m"], tmp_path)
    assert out.read_bytes() == pose_model.read_bytes()
    # a pinned digest wins over trust-on-first-use
    with pytest.raises(RuntimeError, match="does not match"):
        mcmd.download(["rtmpose-m"], tmp_path / "fresh", pins={"rtmpose-m": "0" * 64})
