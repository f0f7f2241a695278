"""Share of Fuser.process spent in the camera noise estimator's update once its buffers are full (the steady state of a
live fuser: the 2000-sample group buffers fill in ~235 frames at 10 people x 4 cameras): 300 frames of the cost
harness's scene (docs/experiments/camera_noise_cost.py), wall time of the update and of Fuser.process over frames
250-300. Runs on any tree (it wraps ``update_frame`` where there is one, else ``update``), so the same file gives an
A/B against main: ``cd /work/main && python /path/to/this/file``. Usage: python docs/experiments/camera_noise_steady_cost.py"""

import sys
import time
import warnings

import numpy as np

sys.path.insert(0, ".")
import freecap_core.fusion_camera_noise as cn  # noqa: E402

warnings.filterwarnings("ignore", category=RuntimeWarning)  # camera_facing's logaddexp of -inf at 300 frames (as main)
src = open("docs/experiments/camera_noise_cost.py").read().split("def run(")[0].replace("P, F = 10, 40", "P, F = 10, 300")
g: dict = {}
exec(compile(src, "camera_noise_cost", "exec"), g)
name = "update_frame" if hasattr(cn.CameraNoiseEstimate, "update_frame") else "update"
spent: list[float] = []
frame_of: list[int] = []
_inner = getattr(cn.CameraNoiseEstimate, name)


def _timed(self, *args):
    t0 = time.perf_counter()
    _inner(self, *args)
    spent.append(time.perf_counter() - t0)
    frame_of.append(len(process))


setattr(cn.CameraNoiseEstimate, name, _timed)
fuser = g["Fuser"](g["FusionConfig"]())
process: list[float] = []
for lid, views in g["frames"]:
    t0 = time.perf_counter()
    fuser.process(lid, views)
    process.append(time.perf_counter() - t0)
update = np.bincount(frame_of, weights=spent, minlength=len(process))
u, p = update[-50:].sum(), np.sum(process[-50:])
print(f"frames 250-300 (buffers full): estimator update {u / 50 * 1e3:.2f} ms/frame of Fuser.process "
      f"{p / 50 * 1e3:.1f} ms/frame ({100 * u / p:.1f} %)")
