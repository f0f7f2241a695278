"""Thread CPU of each ``CameraMatcher.estimate`` call in a joining camera's first frames (issues 18 / 20,
docs/experiments/acquire-cost-2026-12-22.md).

The Chromium phone test's camera without the browser (the scene of ``phone_settle_study.py``: ``mixed5`` seed 0,
static ``cam0`` at 640 x 360 px, at most 5 people a frame), at a phone's rate (5 / 10 fps), K given and not, joining at
0 / 7 / 15 s (LiDAR clock), each frame reaching the matcher ``lag`` s after its LiDAR frame, its clock ``offset`` s
behind the LiDAR's. Per call (the first ``--frames`` of the camera) it times ``estimate`` and ``finish`` with
``time.thread_time`` (OpenCV on one thread) and records the status, the counted search units and refit steps.

Two callers:

* ``split`` (``bench matching`` / ``bench matcher-cost``): ``estimate`` then ``finish`` at once;
* ``live`` (the matcher stage under load: ``services/stages/matcher.py`` runs ``finish`` only while no frame waits,
  so when frames keep coming the next ``estimate`` does the previous frame's deferred refit slice first): ``finish``
  never called by the caller, so each ``estimate`` includes the previous frame's slice.

Both give the same estimates (the script checks it: a digest per case). ``--profile N``: the N slowest calls of each
case are re-run (deterministic: the same stream) under cProfile and broken down by section (:data:`SECTIONS`,
inclusive ms). Timings depend on the machine and its load: state ``uptime``; the estimates do not.

    python docs/experiments/acquire_cost_study.py [--fps 5 10] [--k both] [--frames 30] [--profile 3] [--json]

``--hops DIR``: instead, the live figures from a run's hop marks (the matcher's ``start`` / ``cpu`` / ``publish``
marks, e.g. ``DIR`` = ``<basetemp>/test_phone_pages_with_wrong_cl0/hops`` of ``python -m pytest
tests/services/sources/test_phone_clock_chromium.py -m slow -s -k wrong_clocks --basetemp=<basetemp>``): per camera,
its first ``--frames`` estimates and the rest, thread CPU and wall ms (``start`` -> ``publish``) and the queue
(``recv`` -> ``start``).
"""

from __future__ import annotations

import argparse
import cProfile
import hashlib
import json
import os
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # this checkout's freecap_core

import numpy as np
from phone_settle_study import CAMERA, SEED, H, W, scene_frames

from freecap_core.frames import CameraKeypoints
from freecap_core.matching import CameraMatcher, MatchingConfig

JOINS = (0.0, 7.0, 15.0)
LAG_S = 0.3
OFFSET_S = 0.15

#: (section label, (file suffix, function name)) read from cProfile's inclusive (cumulative) times
SECTIONS = (
    ("finish (prev. frame's refit slice)", ("matching/matcher.py", "finish")),
    ("refit advance / run_now", ("matching/clock_offset_focal.py", "advance")),
    ("refit run_now (blocking)", ("matching/clock_offset_focal.py", "run_now")),
    ("refit start (records)", ("matching/clock_offset_focal.py", "start")),
    ("acquisition search", ("matching/acquisition.py", "search")),
    ("focal search slice", ("matching/optmatch.py", "advance_units")),
    ("commit", ("matching/matcher.py", "_commit")),
    ("carry pose", ("matching/matcher.py", "_carry_pose")),
    ("tracked refine", ("matching/tracking.py", "refine")),
    ("assign", ("matching/tracking.py", "assign")),
    ("ambiguity update (rival/flip)", ("matching/ambiguity.py", "update")),
    ("take flip", ("matching/matcher.py", "_take_flip")),
    ("focal robust", ("matching/matcher.py", "_focal_robust")),
    ("guard check", ("matching/guards.py", "check")),
    ("degraded search", ("matching/matcher.py", "_advance_degraded")),
    ("scale veto", ("matching/image_scale.py", "veto")),
    ("scale observe", ("matching/image_scale.py", "observe")),
    ("uncertainty (honest_cov)", ("matching/matcher.py", "_uncertainty")),
    ("take refit", ("matching/matcher.py", "_take_refit")),
    ("explains_as_well", ("matching/matcher.py", "_explains_as_well")),
    ("lidar snapshot", ("freecap_core/timesync.py", "snapshot")),
)


def digest_update(h, est) -> None:
    h.update(f"{est.seq}|{est.status}|{est.inliers}|".encode())
    for a in (est.matches, est.match_confidence, est.cam_track_ids, est.R_cam_from_world, est.t_cam_from_world,
              est.K, est.pose_cov):
        h.update(b"-" if a is None else np.ascontiguousarray(a).tobytes())
    h.update(np.array([est.clock_offset_s, est.reproj_err_px, est.focal_sigma_px], float).tobytes())


def stream(lidar, cams, K, *, join, k_given, n_frames, lag=LAG_S, offset=OFFSET_S):
    """[(LiDAR frames to add before it, the camera frame)] of the camera's first ``n_frames`` after ``join``."""
    out, li, seq = [], 0, 0
    for t_l, kp, sc, _ in cams:
        if t_l < join:
            continue
        add = []
        while li < len(lidar) and lidar[li].t <= t_l + lag:
            add.append(lidar[li])
            li += 1
        out.append((add, CameraKeypoints(CAMERA, t_l - offset, seq, (W, H), kp, sc, K=K if k_given else None)))
        seq += 1
        if seq >= n_frames:
            break
    # the LiDAR frames before the join are the matcher stage's warm-up history (it feeds its recent frames)
    return out


def run(items, *, mode, profile_at=(), config=None):
    """One pass -> (rows per call, digest, {call index: pstats.Stats})."""
    m = CameraMatcher(CAMERA, config or MatchingConfig())
    rows, h, prof = [], hashlib.sha1(), {}
    for i, (add, fr) in enumerate(items):
        for lf in add:
            m.add_lidar(lf)
        pending = m.pending
        p = cProfile.Profile(time.thread_time) if i in profile_at else None
        if p is not None:
            p.enable()
        w0, t0 = time.perf_counter(), time.thread_time()
        est = m.estimate(fr)
        t1, w1 = time.thread_time(), time.perf_counter()
        if p is not None:
            p.disable()
        fin = 0.0
        if mode == "split":
            p2 = cProfile.Profile(time.thread_time) if i in profile_at else None
            if p2 is not None:
                p2.enable()
            f0 = time.thread_time()
            m.finish()
            fin = time.thread_time() - f0
            if p2 is not None:
                p2.disable()
                prof[(i, "finish")] = pstats.Stats(p2)
        if p is not None:
            prof[(i, "estimate")] = pstats.Stats(p)
        st = m.state
        digest_update(h, est)
        rows.append({"i": i, "status": est.status, "est_ms": 1e3 * (t1 - t0), "fin_ms": 1e3 * fin,
                     "est_wall_ms": 1e3 * (w1 - w0),
                     "pending_before": pending, "units": st.search_units_last, "refit_steps": st.refit_steps_last,
                     "refit_running": st.refit_running, "acq": st.acquisitions, "refits": st.refits})
    return rows, h.hexdigest()[:16], prof


def phases(rows) -> dict:
    """Estimate CPU ms by phase: ``search`` (before the first acquisition), ``acq+10`` (the acquisition's call and
    the 10 after it: the early refits' slices), ``later``; each (median, max, calls), and the wall / CPU ratio."""
    first = next((r["i"] for r in rows if r["acq"] > 0), len(rows))
    groups = {"search": rows[:first], "acq+10": rows[first:first + 11], "later": rows[first + 11:]}
    out = {}
    for name, g in groups.items():
        if g:
            e = [r["est_ms"] for r in g]
            out[name] = (round(float(np.median(e)), 1), round(max(e), 1), len(g))
    cpu = sum(r["est_ms"] for r in rows)
    out["wall/cpu"] = round(sum(r["est_wall_ms"] for r in rows) / cpu, 2) if cpu > 0 else None
    return out


def sections_of(stats: pstats.Stats) -> dict:
    """Inclusive ms of the :data:`SECTIONS` in one profiled call (the outermost entry of each function)."""
    out = {}
    for label, (suffix, name) in SECTIONS:
        tot = 0.0
        for (file, _line, fn), (_cc, _nc, _tt, ct, _callers) in stats.stats.items():
            if fn == name and file.replace("\\", "/").endswith(suffix):
                tot += ct
        if tot > 0:
            out[label] = round(1e3 * tot, 1)
    return out


def top_functions(stats: pstats.Stats, n=8) -> list:
    rows = sorted(stats.stats.items(), key=lambda kv: -kv[1][2])[:n]  # by own time
    return [(f"{Path(f).name}:{ln}:{fn}", round(1e3 * tt, 1), nc) for (f, ln, fn), (_cc, nc, tt, _ct, _c) in rows]


def hop_cpu(directory, n_first: int) -> None:
    """Print the matcher's per-estimate CPU / wall / queue from the hop marks in ``directory`` (module docstring)."""
    from collections import defaultdict

    from services.bus.hoptrace import load_marks

    by = defaultdict(dict)
    for ev, src, seq, _t, w in load_marks(directory).get("matcher", []):
        by[(src, seq)][ev] = w
    for cam in sorted({c for c, _ in by}):
        rows = [(1e3 * (m["cpu"] - m["start"]), 1e3 * (m["publish"] - m["start"]), 1e3 * (m["start"] - m["recv"]))
                for (c, _s), m in sorted(by.items()) if c == cam and {"cpu", "start", "publish", "recv"} <= set(m)]
        for name, part in (("first", rows[:n_first]), ("later", rows[n_first:])):
            if not part:
                continue
            a = np.array(part)
            q = [f"{k} med {np.median(a[:, i]):.1f} p90 {np.percentile(a[:, i], 90):.1f} max {a[:, i].max():.1f}"
                 for i, k in enumerate(("cpu", "wall", "queue"))]
            print(f"{cam} {name} {len(a)}: " + " | ".join(q) + f" | wall/cpu {a[:, 1].sum() / a[:, 0].sum():.2f}")


def main(argv=None):
    import cv2

    cv2.setNumThreads(1)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fps", type=float, nargs="+", default=[5.0, 10.0])
    p.add_argument("--k", choices=("both", "given", "none"), default="both")
    p.add_argument("--joins", type=float, nargs="+", default=list(JOINS))
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--modes", nargs="+", default=["split", "live"], choices=("split", "live"))
    p.add_argument("--profile", type=int, default=0, help="cProfile the N slowest calls of each case")
    p.add_argument("--per-call", action="store_true")
    p.add_argument("--json", action="store_true")
    p.add_argument("--hops", default=None, help="a live run's hop-mark directory: its matcher CPU / wall instead")
    args = p.parse_args(argv)
    if args.hops:
        hop_cpu(args.hops, args.frames)
        return
    k_cases = {"both": (True, False), "given": (True,), "none": (False,)}[args.k]
    out = []
    for fps in args.fps:
        lidar, cams, K = scene_frames(fps, SEED)
        for k_given in k_cases:
            for join in args.joins:
                items = stream(lidar, cams, K, join=join, k_given=k_given, n_frames=args.frames)
                digests = {}
                for mode in args.modes:
                    rows, dig, _ = run(items, mode=mode)
                    digests[mode] = dig
                    call = [r["est_ms"] + r["fin_ms"] for r in rows]
                    est = [r["est_ms"] for r in rows]
                    case = {"fps": fps, "k_given": k_given, "join": join, "mode": mode, "digest": dig,
                            "load_1min": round(os.getloadavg()[0], 2),
                            "estimate_ms": {"median": round(float(np.median(est)), 1),
                                            "p90": round(float(np.percentile(est, 90)), 1),
                                            "max": round(max(est), 1), "sum": round(sum(est), 1)},
                            "call_ms_sum": round(sum(call), 1),
                            "statuses": "".join(r["status"][0] for r in rows), "phases": phases(rows)}
                    slow = sorted(range(len(rows)), key=lambda i: -rows[i]["est_ms"])[:3]
                    case["slowest"] = [{k: (round(v, 1) if isinstance(v, float) else v) for k, v in rows[i].items()}
                                       for i in slow]
                    if args.profile:
                        worst = sorted(range(len(rows)), key=lambda i: -(rows[i]["est_ms"] + rows[i]["fin_ms"]))
                        _, dig2, prof = run(items, mode=mode, profile_at=set(worst[:args.profile]))
                        assert dig2 == dig, "the profiled pass gave other estimates"
                        case["profiles"] = [{"call": f"{i}:{what}", "ms": round(1e3 * st.total_tt, 1),
                                             "sections": sections_of(st), "top_own": top_functions(st)}
                                            for (i, what), st in sorted(prof.items())]
                    if args.per_call:
                        case["calls"] = [{k: (round(v, 1) if isinstance(v, float) else v) for k, v in r.items()}
                                         for r in rows]
                    out.append(case)
                if len(set(digests.values())) > 1:
                    print(f"WARNING: modes gave different estimates {digests}", file=sys.stderr)
    if args.json:
        print(json.dumps(out, indent=1))
        return
    for c in out:
        e = c["estimate_ms"]
        print(f"fps {c['fps']:4.0f} K {'y' if c['k_given'] else 'n'} join {c['join']:4.1f} {c['mode']:5s} "
              f"est med {e['median']:5.1f} p90 {e['p90']:6.1f} max {e['max']:6.1f} sum {e['sum']:7.1f} | "
              f"est+fin sum {c['call_ms_sum']:7.1f}  {c['statuses']}  {c['digest']}")
        print(f"      phases (median, max, calls): {c['phases']}")
        for s in c["slowest"]:
            print(f"      slow: {s}")
        for pr in c.get("profiles", []):
            print(f"      prof {pr['call']} {pr['ms']} ms: {pr['sections']}")
            print(f"           own: {pr['top_own']}")
    allc = [c for c in out]
    print(f"load {os.getloadavg()[0]:.2f}; cases {len(allc)}")


if __name__ == "__main__":
    main()
