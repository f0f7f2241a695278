"""``freecap process``: the offline pipeline (matching + fusion + SMPL solver) on a recording.

Reads a recording's ``lidar.<id>.persons`` and ``camera.<id>.keypoints`` streams
(``docs/formats.md``), runs :func:`freecap_core.pipeline.run_offline` on them and writes a
**results recording**: ``results.smpl`` (one ``freecap.pose_results`` per LiDAR frame),
``fused.joints`` and one ``camera.<id>.estimate`` stream per camera, which ``freecap eval
RECORDING RESULTS`` and ``freecap export RESULTS`` read.

Replay order. A recording holds each stream in its own time order, camera frames on the
camera's own clock, and no arrival order across streams. The frames are handed to the
pipeline in :func:`freecap_core.replay.lookahead_order`: every camera frame delayed by the
matcher's clock-offset search range (``MatchingConfig.refit.max_offset_s``, 0.3 s), so it comes
after every LiDAR frame it can belong with whatever its unknown offset, and each LiDAR frame
waits that much longer for the views (``PipelineConfig.camera_delay_s``). Merging by the
cameras' own clocks instead matched 85 % of a +0.18 s camera's pairs against 96 %.

Deterministic: the matcher counts work, never the clock, and here its refits run to completion
(``refit_steps_per_frame=0``), so the same recording gives the same results, byte for byte.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

from ..bus.recording import Recording, RecordingWriter

RESULTS_STREAM = "results.smpl"
FUSED_STREAM = "fused.joints"


class ProcessError(ValueError):
    """The recording cannot be processed (no LiDAR persons stream, unknown camera)."""


def input_streams(rec: Recording, cameras: list[str] | None = None, lidar_only: bool = False):
    """(LiDAR persons streams, {camera id: keypoints stream}) of a recording, restricted to ``cameras``."""
    lidar = [s for s in rec.streams if s.startswith("lidar.") and s.endswith(".persons")]
    cams = {s[len("camera."):-len(".keypoints")]: s for s in rec.streams
            if s.startswith("camera.") and s.endswith(".keypoints")}
    if not lidar:
        raise ProcessError(f"{rec.dir}: no 'lidar.<id>.persons' stream (has {rec.streams}); the pipeline needs the "
                           f"LiDAR people (record a running system, or `freecap simulate`)")
    if lidar_only:
        return lidar, {}
    if cameras is not None:
        unknown = sorted(set(cameras) - set(cams))
        if unknown:
            raise ProcessError(f"{rec.dir}: no keypoints stream for camera(s) {unknown} (has {sorted(cams)})")
        cams = {c: cams[c] for c in cameras}
    return lidar, cams


def process_recording(recording_dir: str | os.PathLike, results_dir: str | os.PathLike, *,
                      cameras: list[str] | None = None, lidar_only: bool = False, overwrite: bool = False,
                      progress=None, config=None) -> dict:
    """Run the offline pipeline on RECORDING and write RESULTS; returns a summary dict.

    cameras: camera ids to use (None = all); lidar_only: no camera at all; progress(done, total)
    is called with LiDAR frames fused so far and the total (or None); config: a
    :class:`freecap_core.pipeline.PipelineConfig` (its matching and camera settings are
    overridden as described in the module docstring).
    """
    from freecap_core.frames import CameraEstimate
    from freecap_core.matching import MatchingConfig
    from freecap_core.pipeline import PipelineConfig, run_offline
    from freecap_core.replay import lookahead_order

    rec = Recording(recording_dir)
    lidar, cams = input_streams(rec, cameras, lidar_only)
    cfg = config or PipelineConfig()
    matching = replace(cfg.matching or MatchingConfig(), refit_steps_per_frame=0)
    lookahead = float(matching.refit.max_offset_s)
    # two-way matching off: the backward pass needs the frames in capture order, and this replay delivers each camera
    # frame up to the lookahead after its capture, which played backwards puts it before the LiDAR frames of its
    # instant (review, 2026-12-21: 0 % of the backward estimates fusable on a lookahead replay)
    cfg = replace(cfg, matching=matching, cameras=tuple(cams), camera_delay_s=2.0 * lookahead, two_way_matching=False)
    total = sum(int(rec.manifest.get("streams", {}).get(s, {}).get("frames", 0)) for s in lidar) or None
    streams = {s: rec.iter_frames(s) for s in lidar + list(cams.values())}
    frames = (fr for _, fr in lookahead_order(streams, lookahead))
    done = [0]

    def tick(_t):
        done[0] += 1
        if progress is not None:
            progress(done[0], total)

    out = run_offline(frames, config=cfg, progress=tick)
    meta = {"processed_by": "freecap process", "source": str(Path(recording_dir)), "cameras": sorted(cams),
            "lidar_only": bool(lidar_only), "replay": f"lookahead {lookahead:g} s"}
    with RecordingWriter(results_dir, metadata=meta, overwrite=overwrite) as w:
        for r in out.results:
            w.append(RESULTS_STREAM, r)
        for f in out.fused:
            w.append(FUSED_STREAM, f)
        for cid, ests in sorted(out.estimates.items()):
            for e in ests:
                if isinstance(e, CameraEstimate):
                    w.append(f"camera.{cid}.estimate", e)
    return {"results": str(Path(results_dir)), "lidar_frames": len(out.results), "person_frames": out.person_frames,
            "cameras": sorted(cams), "estimates": {c: len(v) for c, v in sorted(out.estimates.items())}}


__all__ = ["process_recording", "input_streams", "ProcessError", "RESULTS_STREAM", "FUSED_STREAM"]
