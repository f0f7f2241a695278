"""Seeded synthetic capture scenes with ground truth (people, a spinning LiDAR, moving cameras).

>>> from freecap_core.synthetic import build_scene, list_presets
>>> "ten_people_4cams" in list_presets()
True

See ``docs/synthetic.md`` for the models and the measured figures.
"""

from .config import MOTIONS, TRAJECTORIES, CameraSpec, PersonSpec, SceneConfig, make_intrinsics
from .scenes import Scene, build_scene, list_presets, preset_config
from .truth import CameraTruth, GroundTruth

__all__ = [
    "build_scene", "list_presets", "preset_config", "Scene", "SceneConfig", "PersonSpec", "CameraSpec",
    "GroundTruth", "CameraTruth", "make_intrinsics", "MOTIONS", "TRAJECTORIES",
]
