"""Cost of the camera noise estimate: interleaved A/B of Fuser.process (off / on) on 40 frames of 10 people x 4 cameras
(tests/core/test_fusion.py helpers), process time per frame. Usage: python docs/experiments/camera_noise_cost.py"""

import sys
import time

import numpy as np

sys.path.insert(0, ".")
from freecap_core.fusion import Fuser, FusionConfig  # noqa: E402
from tests.core.test_fusion import camera_view, lidar_frame, make_cameras, make_people  # noqa: E402

P, F = 10, 40
rng = np.random.default_rng(0)
times = np.arange(F) * 0.1
truth, _ = make_people(rng, P, times)
cams = make_cameras(4)
ids = np.arange(P, dtype=np.int64)
rc = np.random.default_rng(1)
frames = [(lidar_frame(rng, t, f, truth[f], ids), [camera_view(rc, c, t, f, truth[f], ids) for c in cams])
          for f, t in enumerate(times)]


def run(memory: int) -> float:
    fuser = Fuser(FusionConfig(camera_noise_memory=memory))
    t0 = time.process_time()
    for lid, views in frames:
        fuser.process(lid, views)
    return time.process_time() - t0


for k in range(3):
    a, b = run(0), run(2000)
    print(f"pair {k}: off {a * 1000 / F:.1f} ms/frame, on {b * 1000 / F:.1f} ms/frame ({P} people, 4 cameras, {F} frames)")
