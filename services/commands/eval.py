"""``freecap eval RECORDING RESULTS [--json]``: the paper's metrics of pipeline results against ground truth."""

from __future__ import annotations

import json
import sys


def _run(args) -> int:
    from services.offline.evaluation import EvaluationError, evaluate, format_table

    try:
        joints = None
        if args.joints:
            joints = args.joints if args.joints in ("coco17", "smpl24") else [j for j in args.joints.split(",") if j]
        report = evaluate(args.recording, args.results, joints=joints, warmup_s=args.warmup_s)
    except (EvaluationError, FileNotFoundError, ValueError, KeyError) as exc:
        print(f"freecap eval: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"rows": report["rows"]}))
    else:
        print(format_table(report["rows"]))
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "eval",
        help="score pipeline results against a recording's ground truth (J/V Err, Ang Err, Accel Err, matching, "
             "camera pose)",
        description="RECORDING: a recording directory with ground_truth.npz. RESULTS: a recording directory with "
                    "the pipeline's 'results.smpl' and 'camera.<id>.estimate' streams (may be the same directory). "
                    "Formats: docs/formats.md.",
    )
    p.add_argument("recording", help="recording directory holding ground_truth.npz")
    p.add_argument("results", help="results directory (results.smpl, camera.<id>.estimate streams)")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} instead of the table')
    p.add_argument("--joints", default=None,
                   help="score only these joints: coco17, or comma-separated SMPL-24 names (default: every joint the "
                        "truth has; without a pelvis in the truth, J Err (PS) aligns the mid-hips)")
    p.add_argument("--warmup-s", type=float, default=0.0,
                   help="leave the first seconds out of every figure (persons and cameras), default 0")
    p.set_defaults(func=_run)
