"""``freecap process RECORDING -o RESULTS [--cameras ...] [--lidar-only]``: the offline pipeline on a recording.

Writes a results recording (``results.smpl``, ``fused.joints``, ``camera.<id>.estimate``) that
``freecap eval RECORDING RESULTS`` and ``freecap export RESULTS`` read; replay order and
determinism: ``services/offline/process.py``.
"""

from __future__ import annotations

import json
import sys


def _run(args) -> int:
    from services.offline.process import ProcessError, process_recording
    from services.progress import ProgressBar

    cameras = [c for c in args.cameras.split(",") if c] if args.cameras else None
    bar = None

    def progress(done, total):
        nonlocal bar
        if args.quiet:
            return
        if bar is None:
            bar = ProgressBar(total, "freecap process", unit=" frames")
        bar.update(done)

    try:
        summary = process_recording(args.recording, args.output, cameras=cameras, lidar_only=args.lidar_only,
                                    overwrite=args.overwrite, progress=progress)
    except (ProcessError, FileNotFoundError, FileExistsError, ValueError) as exc:
        if bar is not None:
            bar.close()
        print(f"freecap process: {exc}", file=sys.stderr)
        return 2
    if bar is not None:
        bar.close()
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{summary['lidar_frames']} LiDAR frames, {summary['person_frames']} person-frames, cameras "
              f"{', '.join(summary['cameras']) or 'none'} -> {summary['results']}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("process", help="run the offline pipeline (matching, fusion, SMPL) on a recording",
                       description=(__doc__ or "").strip().splitlines()[0])
    p.add_argument("recording", help="recording directory (lidar.<id>.persons, camera.<id>.keypoints streams)")
    p.add_argument("-o", "--output", required=True, help="results directory to write (a recording)")
    p.add_argument("--cameras", default=None, help="comma-separated camera ids to use (default: all)")
    p.add_argument("--lidar-only", action="store_true", help="use no camera")
    p.add_argument("--overwrite", action="store_true", help="replace an existing results directory")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)
