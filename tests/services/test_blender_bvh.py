"""A real consumer reads our BVH: Blender (headless) imports it and reports the joint world
positions, which must equal ours within 1 mm, for the SMPL-named file and the humanoid one (Mixamo
names, ``--skeleton humanoid``); plus the round trip through our own reader.

Blender comes from Debian's ``blender`` package (``apt-get install -y blender``; 3.4.1 on
bookworm, ~780 MB installed). Without it the Blender test is skipped with that reason.

Debian's Blender 3.4 runs on Python 3.11, where its BVH importer's ``open(path, 'rU')`` fails
(mode 'U' was removed in Python 3.11); the import script below wraps ``open`` in the importer's
module to drop the 'U' flag. That is a workaround for the packaged importer, not for our file.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from freecap_core.bvh import bvh_to_smpl, read_bvh
from freecap_core.export import BVH_SKELETONS, collect_tracks, export_bytes
from freecap_core.frames import PersonResult, PoseResults
from freecap_core.kinematics import TEMPLATE_TO_ZUP, forward_kinematics
from freecap_core.skeleton import template_offsets

BLENDER = shutil.which("blender")

BLENDER_SCRIPT = r'''
import builtins, importlib, json, sys
import bpy
path, out = sys.argv[sys.argv.index("--") + 1:][:2]
bpy.ops.wm.read_factory_settings(use_empty=True)
ib = importlib.import_module("io_anim_bvh.import_bvh")
ib.open = lambda p, mode="r", *a, **k: builtins.open(p, mode.replace("U", ""), *a, **k)
# Blender's defaults: BVH y-up -> Blender z-up (axis_forward=-Z, axis_up=Y); cm -> m with 0.01
bpy.ops.import_anim.bvh(filepath=path, global_scale=0.01, rotate_mode="NATIVE", use_fps_scale=False,
                        update_scene_fps=True, update_scene_duration=True)
arm = [o for o in bpy.context.scene.objects if o.type == "ARMATURE"][0]
scene = bpy.context.scene
a0, a1 = arm.animation_data.action.frame_range
res = {"fps": scene.render.fps / scene.render.fps_base, "frames": []}
for f in range(int(round(a0)), int(round(a1)) + 1):
    scene.frame_set(f)
    res["frames"].append({pb.name: list(arm.matrix_world @ pb.head) for pb in arm.pose.bones})
json.dump(res, open(out, "w"))
'''


def captured_person(rng, frames=30, fps=10.0):
    """PoseResults of one person turning, walking and moving every joint (seeded)."""
    t = np.arange(frames) / fps
    root = Rotation.from_euler("z", (rng.uniform(-np.pi, np.pi) + 0.8 * t)[:, None]) * Rotation.from_matrix(TEMPLATE_TO_ZUP)
    theta = rng.uniform(0.1, 0.6, (24, 3)) * np.sin(2 * np.pi * 0.5 * t[:, None, None] + rng.uniform(0, 6, (24, 3)))
    theta[:, 0] = root.as_rotvec()
    trans = np.stack([1.5 + 0.4 * t, -2.0 + 0.1 * t, -0.85 + 0.02 * np.sin(t)], axis=1)
    h, scale = float(rng.uniform(1.55, 1.9)), rng.uniform(0.9, 1.1, 23)
    joints = forward_kinematics(theta, trans, template_offsets(h, scale))
    res = [PoseResults(t=k / fps, seq=k, persons=(PersonResult(7, joints[k], theta[k], trans[k], h, scale),))
           for k in range(frames)]
    return res, joints


@pytest.mark.parametrize("skeleton", ["smpl", "humanoid"])
def test_own_reader_round_trip(skeleton):
    rng = np.random.default_rng(11)
    results, joints = captured_person(rng)
    text = export_bytes(collect_tracks(results)[7], "bvh", skeleton=skeleton).decode()
    # file precision (6 decimals in cm, degrees) -> < 1e-7 m; 1e-6 m tolerance
    np.testing.assert_allclose(bvh_to_smpl(read_bvh(text)).joints_m, joints, atol=1e-6)


@pytest.mark.skipif(BLENDER is None, reason="Blender is not installed (Debian: apt-get install -y blender)")
@pytest.mark.timeout(180)
@pytest.mark.parametrize("skeleton", ["smpl", "humanoid"])
def test_blender_imports_joint_positions_within_1mm(tmp_path: Path, skeleton: str):
    rng = np.random.default_rng(12)
    results, joints = captured_person(rng)
    bvh = tmp_path / "person7.bvh"
    bvh.write_bytes(export_bytes(collect_tracks(results)[7], "bvh", skeleton=skeleton))
    names = BVH_SKELETONS[skeleton]
    script = tmp_path / "import_bvh.py"
    script.write_text(BLENDER_SCRIPT)
    out = tmp_path / "blender.json"
    proc = subprocess.run(
        [BLENDER, "-b", "--factory-startup", "--python-exit-code", "3", "--python", str(script), "--",
         str(bvh), str(out)], capture_output=True, text=True, timeout=150,
    )
    assert proc.returncode == 0 and out.exists(), proc.stdout[-2000:] + proc.stderr[-2000:]
    got = json.loads(out.read_text())
    assert got["fps"] == pytest.approx(10.0)  # Blender took the capture rate from Frame Time
    bl = np.array([[fr[name] for name in names] for fr in got["frames"]])  # Blender's bones carry our names
    assert bl.shape == joints.shape
    # Blender stores bones in float32: ~1e-6 m at these coordinates; the bar is 1 mm.
    err = np.abs(bl - joints).max()
    assert err < 1e-3, f"Blender joints differ by {err * 1000:.3f} mm"
    print(f"blender max joint error ({skeleton}): {err * 1e6:.2f} um", file=sys.stderr)
