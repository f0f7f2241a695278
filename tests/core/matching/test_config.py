"""MatchingConfig: validation of the nested configs, and loading one from TOML or JSON."""

from __future__ import annotations

import pytest

from freecap_core.errors import ShapeError
from freecap_core.matching import MatchingConfig

def test_config_validation():
    from freecap_core.errors import ShapeError

    with pytest.raises(ShapeError):
        MatchingConfig(method="magic")
    with pytest.raises(ShapeError):
        MatchingConfig(gate=0.0)
    for bad in ({"acquire_focal_steps": 1}, {"acquire_focal_ratio": 0.0}, {"acquire_focal_ratio": 1.5},
                {"calib_frames": 2}, {"focal_prior_decay": 0.0}, {"focal_prior_decay": 1.5},
                {"focal_prior_settle": 0.0}, {"offset_jump_s": 0.0}, {"offset_jump_ratio": 0.0},
                {"offset_jump_ratio": 1.2}, {"reacquire_single_deg": 0.0}, {"reacquire_single_m": -1.0},
                {"acquire_retries": -1}, {"guard_near_m": -1.0}, {"guard_near_speed": -0.5},
                {"relock_motion_window_s": 0.5}, {"relock_motion_max_s": 0.0}, {"offset_prior_decay": 0.0},
                {"offset_prior_step_s": 0.0}):
        with pytest.raises(ShapeError):
            MatchingConfig(**bad)
