"""MatchingConfig: validation of the nested configs, and loading one from TOML or JSON."""

from __future__ import annotations

import json

import pytest

from freecap_core.errors import ShapeError
from freecap_core.matching import (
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
)
from freecap_core.tracking2d import Tracker2DConfig


def test_config_validation():
    with pytest.raises(ShapeError):
        MatchingConfig(method="magic")
    for bad in ({"gate": 0.0}, {"search_gate": 1.5}, {"inlier_frac": 1.0}, {"refit_steps_per_frame": -1}):
        with pytest.raises(ShapeError):
            MatchingConfig(**bad)
    for cls, bad in ((SearchConfig, {"window": 0}), (SearchConfig, {"min_hit_ratio": 0.0}),
                     (SearchConfig, {"acquire_retries": -1}), (SearchConfig, {"delta_m2": 0.0}),
                     (TrackingConfig, {"lost_after_s": 0.0}), (TrackingConfig, {"hysteresis": 1.5}),
                     (TrackingConfig, {"keep_gate": 0.5}), (FilterConfig, {"accel_rot": 0.0}),
                     (FilterConfig, {"adaptive_min": 0.0}), (StaticPoolConfig, {"min_frames": 1}),
                     (StaticPoolConfig, {"drift_m": 0.0}), (RefitConfig, {"frames": 2}),
                     (RefitConfig, {"focal_range": (1.2, 2.0)}), (RefitConfig, {"max_offset_s": 2.0}),
                     (RefitConfig, {"early_steps_per_frame": 1.5}), (GuardConfig, {"gate": 0.0})):
        with pytest.raises(ShapeError):
            cls(**bad)
    # config errors are ShapeErrors (callers catching those keep working)
    assert issubclass(ConfigError, ShapeError)


def _custom() -> MatchingConfig:
    return MatchingConfig(gate=0.12, refit_steps_per_frame=None, search=SearchConfig(window=12, acquire_retries=0),
                          tracking=TrackingConfig(lost_after_s=0.8), filter=FilterConfig(accel_rot=3.0),
                          static_pool=StaticPoolConfig(window_s=0.0), refit=RefitConfig(focal_range=(0.5, 2.0)),
                          guards=GuardConfig(interval_s=0.0), tracker=Tracker2DConfig(gate=0.4))


def test_load_matching_config_round_trips_toml_and_json(tmp_path):
    cfg = _custom()
    d = matching_config_to_dict(cfg)
    assert matching_config_from_dict(d) == cfg
    p = tmp_path / "m.json"
    p.write_text(json.dumps(d))
    assert load_matching_config(p) == cfg
    toml = tmp_path / "m.toml"
    toml.write_text('method = "P&T&K"\ngate = 0.12\n\n[search]\nwindow = 12\nacquire_retries = 0\n\n'
                    '[tracking]\nlost_after_s = 0.8\n\n[filter]\naccel_rot = 3.0\n\n[static_pool]\nwindow_s = 0.0\n\n'
                    '[refit]\nfocal_range = [0.5, 2.0]\n\n[guards]\ninterval_s = 0.0\n\n[tracker]\ngate = 0.4\n')
    got = load_matching_config(toml)
    assert got == MatchingConfig(**{**cfg.__dict__, "refit_steps_per_frame": MatchingConfig().refit_steps_per_frame})
    # an empty file is the defaults
    empty = tmp_path / "e.toml"
    empty.write_text("")
    assert load_matching_config(empty) == MatchingConfig()


def test_load_matching_config_rejects_unknown_keys_and_bad_values(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text("[tracking]\nlost_after = 0.8\n")
    with pytest.raises(ConfigError, match="tracking: unknown key.*lost_after"):
        load_matching_config(p)
    p.write_text("gaet = 0.2\n")
    with pytest.raises(ConfigError, match="unknown key.*gaet"):
        load_matching_config(p)
    p.write_text("[search]\nwindow = 0\n")
    with pytest.raises(ConfigError, match="window"):
        load_matching_config(p)
    p.write_text("search = 3\n")
    with pytest.raises(ConfigError, match="expected a table"):
        load_matching_config(p)
    p.write_text("gate = [\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_matching_config(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_matching_config(tmp_path / "missing.json")
