"""The focal-convergence trace (services/offline/bench/focal_trace.py) on the bench's no_K scene."""

from freecap_core.synthetic import build_scene
from services.offline.bench.focal_trace import summarise, trace_scene, window_floor
from services.offline.bench.matching import scene_specs


def _no_k_scene(seconds=3.0):
    cfg = next(c for n, c, s, o in scene_specs(False) if n == "no_K")
    return build_scene(cfg, seed=0, seconds=seconds)


def test_trace_follows_each_camera_without_k_to_its_true_focal_length():
    # no_K (6 people, two cameras without K, f 0.6 and 1.1 x width): both acquired 9-16 % off, the refits bring them
    # within 3 % of the truth (measured +-0.3 % at 8 s; 3 s here); every finished refit is logged with its focal
    # error before and after, and the trace's last focal error is the matcher's final estimate
    scene = _no_k_scene()
    tr = trace_scene(scene)
    assert set(tr) == {"static_noK", "orbit_noK"}
    rows = summarise("no_K", tr, [])
    for r in rows:
        done = [e for e in r["refit_log"] if "f_refit" in e]
        assert len(done) >= 1 and all("err_before_pct" in e and e["steps"] > 0 for e in done)
        assert abs(r["final_pct"]) < 3.0 and r["s_to_3pct"] is not None and r["s_to_3pct"] < 3.0


def test_window_floor_recovers_the_focal_length_from_true_pairs():
    # a refit-sized window (15 frames over 90) with the true pairs and clock: the static camera's focal length
    # within 2 % (measured 0.1-1.2 %)
    scene = _no_k_scene()
    out = window_floor(scene, "static_noK")
    assert len(out) >= 2 and all(abs(e) < 2.0 for _, e in out)
