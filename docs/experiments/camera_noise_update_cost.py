"""Cost of CameraNoiseEstimate's update with full buffers (the steady state of a live fuser; the 40 frames of
camera_noise_cost.py fill few of the 2000-sample group buffers): the update calls of 40 frames of 10 people x 4
cameras recorded from Fuser.process, replayed 300 times to fill the buffers, then 80 timed (process time per frame),
this tree's one update per frame against a git revision's estimator (one update per camera), interleaved; and
whether the two agree to the bit on every replayed frame.
Usage: python docs/experiments/camera_noise_update_cost.py [REVISION, default 30e398c: before one update a frame]"""

import importlib.util
import subprocess
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, ".")
import freecap_core.fusion_camera_noise as this  # noqa: E402
from freecap_core.fusion import Fuser, FusionConfig  # noqa: E402

rev = sys.argv[1] if len(sys.argv) > 1 else "30e398c"
src = subprocess.run(["git", "show", f"{rev}:freecap_core/fusion_camera_noise.py"], check=True, capture_output=True,
                     text=True).stdout
with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as fh:
    fh.write(src)
spec = importlib.util.spec_from_file_location("freecap_core._camera_noise_then", fh.name)
then = importlib.util.module_from_spec(spec)
then.__package__ = "freecap_core"
spec.loader.exec_module(then)

exec(open("docs/experiments/camera_noise_cost.py").read().split("def run(")[0])  # the cost harness's frames
calls = []
_update_frame = this.CameraNoiseEstimate.update_frame


def _record(self, ids, cam, j, q, used):
    calls.append((list(ids), np.array(cam), np.array(j), np.array(q), np.array(used)))
    return _update_frame(self, ids, cam, j, q, used)


this.CameraNoiseEstimate.update_frame = _record
fuser = Fuser(FusionConfig())
for lid, views in frames:  # noqa: F821 (the harness's)
    fuser.process(lid, views)
this.CameraNoiseEstimate.update_frame = _update_frame


def per_camera(est, call):
    ids, cam, j, q, used = call
    for k, cid in enumerate(ids):
        sel = cam == k
        if sel.any():
            est.update(cid, j[sel], q[sel], used[sel])


def steady(make, step, warm=300, timed=80):
    est = make()
    for i in range(warm):
        step(est, calls[i % len(calls)])
    t0 = time.process_time()
    for i in range(timed):
        step(est, calls[i % len(calls)])
    return (time.process_time() - t0) * 1000 / timed


a, b = then.CameraNoiseEstimate(), this.CameraNoiseEstimate()
same = 0
for i in range(400):
    per_camera(a, calls[i % len(calls)])
    b.update_frame(*calls[i % len(calls)])
    same += all(np.array_equal(a.ratio(c), b.ratio(c)) and a.camera_ratio(c) == b.camera_ratio(c) for c in a.cameras())
print(f"{len(calls)} recorded frames, {np.mean([len(c[1]) for c in calls]):.0f} samples a frame; "
      f"bit-identical on {same} of 400 replayed frames")
for k in range(3):
    x = steady(then.CameraNoiseEstimate, per_camera)
    y = steady(this.CameraNoiseEstimate, lambda est, call: est.update_frame(*call))
    print(f"pair {k}: {rev} {x:.2f} ms/frame, this tree {y:.2f} ms/frame (buffers full)")
