"""Pose-aware Cross-sensor Matching (PCM, the paper's Alg. 1 and 2), streaming, one camera at a time.

:class:`CameraMatcher` takes every LiDAR persons frame and every camera keypoints frame of ONE camera
and says, per camera frame, which 2D person is which LiDAR track and where the camera is (world ->
camera), with no calibration: no extrinsics, no clock sync, and no intrinsics when the camera reports
none. Cameras are independent: run one matcher per camera. See ``docs/matching.md`` for the algorithm,
its states, its knobs and the module table; units and frames as in ``docs/conventions.md``.
"""

from .camera_pose_filter import CHI2_3_95, PoseFilter, rotation_error_mahalanobis, rotation_sigma_deg
from .config import (
    METHODS,
    ConfigError,
    FilterConfig,
    GuardConfig,
    MatchingConfig,
    RefitConfig,
    SearchConfig,
    StaticPoolConfig,
    TrackingConfig,
    load_matching_config,
    matching_config_from_dict,
    matching_config_to_dict,
    refit_steps_for_ms,
)
from .costs import assign, person_sizes, reprojection_costs
from .matcher import CameraMatcher, MatcherState
from .static_camera import StaticPool

__all__ = ["CameraMatcher", "MatchingConfig", "MatcherState", "METHODS", "PoseFilter", "StaticPool", "assign",
           "reprojection_costs", "person_sizes", "SearchConfig", "TrackingConfig", "FilterConfig", "StaticPoolConfig",
           "RefitConfig", "GuardConfig", "ConfigError", "load_matching_config", "matching_config_from_dict",
           "matching_config_to_dict", "refit_steps_for_ms", "CHI2_3_95", "rotation_error_mahalanobis",
           "rotation_sigma_deg"]
