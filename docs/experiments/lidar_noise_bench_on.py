"""bench accuracy with FusionConfig.lidar_noise_memory defaulting to 2000 (the LiDAR variance component applied).

Usage (from the repository root): python docs/experiments/lidar_noise_bench_on.py bench accuracy --refit-budget-ms 0 --json [--quick]
"""
import dataclasses
import os
import runpy
import sys

sys.path.insert(0, os.getcwd())
import freecap_core.fusion as F  # noqa: E402

names = [f.name for f in dataclasses.fields(F.FusionConfig) if f.init]
d = list(F.FusionConfig.__init__.__defaults__)
d[names.index("lidar_noise_memory")] = 2000
F.FusionConfig.__init__.__defaults__ = tuple(d)
assert F.__file__.startswith(os.getcwd()), F.__file__
assert F.FusionConfig().lidar_noise_memory == 2000
sys.argv = ["services.cli"] + sys.argv[1:]
runpy.run_module("services.cli", run_name="__main__")
