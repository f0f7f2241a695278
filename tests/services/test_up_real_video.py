"""``freecap up --camera video:PATH`` on a real demo video with the shipped 2D model (no model flag).

Slow, and it needs the pose2sim demo videos (``pip download --no-deps pose2sim==0.10.49 -d DIR``;
``FREECAP_REAL_DATA=DIR``, default ``~/.cache/freecap/pose2sim``): skipped with that reason where they
are absent, so the test suite never depends on the network.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import livekit as lk  # noqa: E402

from services.bus import keys  # noqa: E402
from services.bus.session import free_port  # noqa: E402

DATA = Path(os.environ.get("FREECAP_REAL_DATA", Path.home() / ".cache" / "freecap" / "pose2sim"))


def _demo_video():
    try:
        from services.offline.real_data import find_trials

        trials = [t for t in find_trials(DATA) if t.name == "Demo_MultiPerson"]
    except FileNotFoundError:
        return None
    return trials[0].videos["cam02"] if trials else None


@pytest.mark.slow
def test_up_with_a_real_video_and_the_shipped_model_shows_its_people(tmp_path):
    video = _demo_video()
    if video is None:
        pytest.skip(f"pose2sim demo videos not found in {DATA}: `pip download --no-deps pose2sim==0.10.49 -d {DATA}` "
                    "(or set FREECAP_REAL_DATA)")
    hub, port = lk.hub_endpoint(), free_port()
    log = open(tmp_path / "up.log", "w")
    argv = [sys.executable, "-m", "services.cli", "up", "--scene", "single_walker", "--seconds", "4", "--hub", hub,
            "--port", str(port), "--no-synthetic-cameras", "--camera", f"demo=video:{video}"]
    p = subprocess.Popen(argv, cwd=lk.ROOT, stdout=subprocess.PIPE, stderr=log, text=True)
    s = None
    try:
        s = lk.open_hub_session(hub)
        cam = lk.Collector(s, keys.camera_keypoints("default", "demo"))
        frames = lk.wait_for(lambda: (f := cam.frames()) and len(f) >= 10 and f, 120, every=0.5,
                             what="keypoint frames of the real video")
        two = [f for f in frames if f.num_detections == 2]
        assert len(two) >= 0.8 * len(frames)  # Demo_MultiPerson: two people
        f = two[-1]
        assert f.image_size == (1088, 1920) and f.track_ids is not None
        assert np.mean(f.scores) > 0.4 and np.all(np.isfinite(f.keypoints[f.scores > 0]))
        def camera_live_status():  # the gateway learns of a service from its periodic status: wait for one
            st = httpx.get(f"http://127.0.0.1:{port}/status", timeout=5).json()
            return next((x for x in st["services"] if x["name"] == "camera-live" and x["alive"]), None)

        cl = lk.wait_for(camera_live_status, 30, every=0.5, what="camera-live alive in /status")
        assert cl["extra"]["model_error"] is None and cl["extra"]["cameras"]["demo"]["published"] >= 1
        cams = httpx.get(f"http://127.0.0.1:{port}/cameras", timeout=5).json()
        assert "demo" in str(cams)
    except Exception:
        log.flush()
        print((tmp_path / "up.log").read_text()[-4000:])
        raise
    finally:
        p.terminate()
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
        if s is not None:
            s.close()
