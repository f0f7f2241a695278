"""Partial LiDAR skeletons end to end through the live services, and ``freecap process`` ->
``freecap eval`` on the recording ``freecap record`` made of that live run.

A synthetic recording (mixed5, 6 s) re-sent as an outside COCO-17 LiDAR model would send it
(``joint_set`` on the wire, 10 % of the joints NaN, no centroids) is replayed through the real
ingest, matcher, fuser and solver processes while the recorder captures the bus. Checked: the
live results cover the people, their J Err (PS) is close to the offline pipeline's on the same
frames, and the live recording processed offline scores like the live run.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import coco17_recording

from services.bus.recording import Recording
from services.cli import main
from services.offline.bench.live import run_config
from services.offline.simulate import simulate_recording


@pytest.mark.slow
def test_coco17_lidar_through_the_live_services_then_process_and_eval(tmp_path, capsys):
    scene = tmp_path / "scene"
    simulate_recording("mixed5", scene, seed=2, seconds=6.0, points=False, progress=False)
    part = tmp_path / "coco"
    coco17_recording(scene, part, drop=0.1)
    work = tmp_path / "work"
    work.mkdir()
    row = run_config(scene="mixed5", seconds=6.0, lidar_hz=10.0, camera_fps=30.0, workdir=work, recording=part,
                     offline=True)
    print(row)
    # on a loaded machine the ingest processes may start late and miss the first seconds of the replay
    # (one run: 36 of 60 LiDAR frames): the figures are over what arrived
    assert row["results"] >= 0.5 * row["lidar_frames"] and row["coverage"] >= 0.5
    # the offline pipeline on the same frames (62 mm); live, the matcher drops camera frames when the
    # machine is loaded (runs on the shared 2-core machine: 61 and 78 mm), hence the wide margin
    assert row["offline_j_err_ps_mm"] < 70.0
    assert row["j_err_ps_mm"] is not None and row["j_err_ps_mm"] <= 1.4 * row["offline_j_err_ps_mm"], row
    live = work / "live"
    assert {"lidar.lidar0.persons", "results.smpl"} <= set(Recording(live).streams)
    # the live recording's results carry confidence 0 where no sensor saw a joint
    pr = [p for fr in Recording(live).iter_frames("results.smpl") for p in fr.persons]
    assert pr and all(p.confidence is not None for p in pr)
    # freecap process on what freecap record wrote, scored against the scene's truth
    res = tmp_path / "res"
    assert main(["process", str(live), "-o", str(res), "-q"]) == 0
    capsys.readouterr()
    assert main(["eval", str(part), str(res), "--json", "--warmup-s", "1"]) == 0
    rows = {(r["section"], r["metric"]): r["value"] for r in json.loads(capsys.readouterr().out)["rows"]}
    print(rows[("persons", "J Err (PS)")], rows[("persons", "coverage")])
    assert rows[("persons", "J Err (PS)")] < 70.0 and rows[("persons", "coverage")] >= 0.5
    assert np.isfinite(rows[("camera cam0", "clock offset error (final)")])
