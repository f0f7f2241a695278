"""Trace a camera-without-K's focal length over time (issue 18, the focal convergence), TRAIN data only.

For every camera that reports no K in the chosen scenes: per frame the matcher's focal estimate (``Calibration.f_est``)
against the truth, and per refit (clock_offset_focal.Calibration) its slot (tracked frames), the camera time it was
scheduled and finished, its focal length before / after, whether the frame rejected it (``rejected``), the focal
prior's information and the steps it took. Beside it the offline floor's own focal error (``pose_floor``).

    python -m services.offline.bench.focal_trace --wide 0-11 [--scenes no_K] [--json out.json]

Deterministic (counted work). Diagnosis only: no figure here is tuned on.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from freecap_core.frames import CameraKeypoints, LidarPersons
from freecap_core.matching import CameraMatcher, MatchingConfig
from freecap_core.matching import clock_offset_focal as cof
from freecap_core.synthetic import build_scene

from .matching import WIDE_SECONDS, pose_floor, scene_specs


def _instrument(log: dict):
    """Patch Calibration.start / apply to record refits into ``log[name]`` (list of dicts)."""
    orig_start, orig_apply = cof.Calibration.start, cof.Calibration.apply

    def start(self, frame, K, coarse, window, pool, pool_pose, walk=False):
        r = orig_start(self, frame, K, coarse, window, pool, pool_pose, walk)
        ev = {"t_start": float(frame.t), "f_before": float(K[0, 0]), "coarse": bool(coarse), "walk": bool(walk),
              "steps0": self.steps, "ran": r is not None, "pool_static": bool(pool.static)}
        log.setdefault(self.name, []).append(ev)
        self._trace_ev = ev
        return r

    def apply(self, out, K, pool):
        ev = getattr(self, "_trace_ev", None)
        ch = orig_apply(self, out, K, pool)
        if ev is not None:
            ev.update(f_refit=float(out[1]), info_refit=None if out[3] is None else float(out[3][1]),
                      pool_holds=bool(out[2] and pool.holds_focal(out[1])), steps=self.steps - ev["steps0"],
                      f_after_apply=float(self.f_est) if self.f_est is not None else None, offset_after=float(self.offset))
        return ch

    cof.Calibration.start, cof.Calibration.apply = start, apply
    return lambda: (setattr(cof.Calibration, "start", orig_start), setattr(cof.Calibration, "apply", orig_apply))


def trace_scene(scene, faults=None, fault_seed=0, config=None):
    gt = scene.ground_truth
    cfg = config or MatchingConfig()
    matchers = {c.camera_id: CameraMatcher(c.camera_id, cfg) for c in scene.cameras}
    noK = [cid for cid in matchers if not gt.cameras[cid].reports_K]
    if not noK:
        return {}
    log: dict = {}
    undo = _instrument(log)
    per_frame = {cid: [] for cid in noK}
    try:
        for f in scene.iter_frames():
            if isinstance(f, LidarPersons):
                for m in matchers.values():
                    m.add_lidar(f)
                continue
            if not isinstance(f, CameraKeypoints):
                continue
            cid = f.camera_id
            if faults is not None:
                from freecap_core.synthetic.wide import apply_faults

                f, _ = apply_faults(f, gt.cameras[cid].detection_persons(f.seq), faults, fault_seed)
                if f is None:
                    continue
            m = matchers[cid]
            cal = m.calibration
            rej0, run0 = cal.rejected, cal.running
            ev_before = len(log.get(cid, []))
            m.process(f)
            if cid not in per_frame:
                continue
            ct = gt.cameras[cid]
            evs = log.get(cid, [])
            if cal.rejected > rej0 and evs:
                evs[-1]["rejected"] = True
            if run0 is not None and cal.running is None and len(evs) == ev_before and evs:
                evs[-1]["t_done"] = float(f.t)
            elif len(evs) > ev_before and cal.running is None and evs[-1].get("ran"):
                evs[-1]["t_done"] = float(f.t)  # started and finished in this call
            n_people = int(len(f.keypoints))
            per_frame[cid].append((float(ct.t_lidar[f.seq]), float(f.t),
                                   None if cal.f_est is None else float(cal.f_est / ct.K[0, 0] - 1) * 100,
                                   cal.focal_rel_sigma() * 100, m.state.status if hasattr(m.state, "status") else "",
                                   int(m.tracker.tracked_frames),
                                   n_people, float(cal.offset - ct.clock_offset_s) * 1000))
    finally:
        undo()
    for cid, evs in log.items():
        if cid in per_frame:
            for ev in evs:
                if "f_refit" in ev:
                    ev["err_before_pct"] = float(ev["f_before"] / gt.cameras[cid].K[0, 0] - 1) * 100
                    ev["err_refit_pct"] = float(ev["f_refit"] / gt.cameras[cid].K[0, 0] - 1) * 100
                    ev["offset_err_ms"] = float(ev["offset_after"] - gt.cameras[cid].clock_offset_s) * 1000
    return {cid: {"trajectory": gt.cameras[cid].trajectory, "frames": per_frame[cid], "refits": log.get(cid, [])}
            for cid in noK}


def window_profiles(scene, faults=None, fault_seed=0, config=None, iterations: int = 60) -> dict:
    """Per refit of each camera without K: where its own window's objective (``calib_cost_steps``: the matcher's
    pairs, per-record LM poses from the tracked ones, ``iterations`` LM iterations) has its minimum over the focal
    length (log grid +-0.6 around the truth, parabola-refined), at the refit's starting clock offset and at the true
    one -> {camera: [(t camera s of the window's last record, offset used s, focal error at start %, minimum at that
    offset %, minimum at the true offset %)]}. Tells a refit's search (bounds, prior, budget) from its window's
    information and from the clock offset's coupling."""
    stash: list = []
    orig_cs, orig_start = cof.calibrate_steps, cof.Calibration.start
    name = {}

    def cs(recs, lidar, K, off, f0, *a, **kw):
        stash.append((name.get("cur"), recs, lidar, np.array(K, float), float(off), kw.get("joint")))
        return orig_cs(recs, lidar, K, off, f0, *a, **kw)

    def start(self, *a, **kw):
        name["cur"] = self.name
        return orig_start(self, *a, **kw)

    cof.calibrate_steps, cof.Calibration.start = cs, start
    try:
        trace_scene(scene, faults, fault_seed, config)
    finally:
        cof.calibrate_steps, cof.Calibration.start = orig_cs, orig_start
    gt = scene.ground_truth
    grid = np.linspace(-0.6, 0.6, 49)
    old_it = cof.CALIB_LM_ITERATIONS
    cof.CALIB_LM_ITERATIONS = iterations
    out: dict = {}
    try:
        for cid, recs, lidar, K, off, joint in stash:
            ct = gt.cameras.get(cid)
            if ct is None or ct.reports_K or len(recs) < 10:
                continue
            ftrue = float(ct.K[0, 0])
            mins = []
            for o in (off, float(ct.clock_offset_s)):
                vals = []
                for g in grid:
                    gen = cof.calib_cost_steps(recs, o, ftrue * math.exp(g), K, lidar, {}, joint=joint)
                    try:
                        while True:
                            next(gen)
                    except StopIteration as stop:
                        vals.append(stop.value)
                k = int(np.argmin(vals))
                gm = grid[k]
                if 0 < k < len(grid) - 1 and all(map(math.isfinite, vals[k - 1:k + 2])):
                    y0, y1, y2 = vals[k - 1:k + 2]
                    d = y0 - 2 * y1 + y2
                    gm = grid[k] + (0.5 * (y0 - y2) / d) * (grid[1] - grid[0]) if d > 0 else gm
                mins.append(round((math.exp(gm) - 1) * 100, 2))
            out.setdefault(cid, []).append((round(float(recs[-1].t), 2), round(off, 3),
                                            round(float(K[0, 0] / ftrue - 1) * 100, 2), *mins))
    finally:
        cof.CALIB_LM_ITERATIONS = old_it
    return out


def first_within(frames, pct, t0):
    """Seconds from the first frame (LiDAR time) after which |err| stays within pct to the end; frames; None: never."""
    idx = None
    for k in range(len(frames) - 1, -1, -1):
        e = frames[k][2]
        if e is None or abs(e) > pct:
            idx = k + 1
            break
    else:
        idx = 0
    if idx >= len(frames):
        return None, None
    return frames[idx][0] - t0, idx


def summarise(name, tr, floor_rows):
    out = []
    fl = {r["camera"]: r.get("focal_err_pct") for r in floor_rows}
    for cid, d in tr.items():
        fr = [x for x in d["frames"] if x[2] is not None]
        if not fr:
            continue
        t0 = d["frames"][0][0]
        s3, k3 = first_within(fr, 3.0, t0)
        s1, k1 = first_within(fr, 1.0, t0)
        refits = [e for e in d["refits"] if "f_refit" in e]
        t_cam0 = fr[0][1]

        def n_by(s, refits=refits, t_cam0=t_cam0):
            """Refits finished within ``s`` seconds of the camera's first estimate."""
            return None if s is None else sum(1 for e in refits if e.get("t_done", 1e9) - t_cam0 <= s + 1e-9)
        last = fr[-1][2]
        med_after1 = float(np.median([abs(x[2]) for x in fr if x[0] - t0 >= 1.0])) if any(x[0] - t0 >= 1.0 for x in fr) else None
        out.append({"scene": name, "camera": cid, "trajectory": d["trajectory"], "floor_pct": fl.get(cid),
                    "final_pct": round(last, 2), "median_abs_after_1s_pct": None if med_after1 is None else round(med_after1, 2),
                    "s_to_3pct": None if s3 is None else round(s3, 2), "frames_to_3pct": k3, "refits_to_3pct": n_by(s3),
                    "s_to_1pct": None if s1 is None else round(s1, 2), "frames_to_1pct": k1, "refits_to_1pct": n_by(s1),
                    # the clock offset's error (ms, matcher - truth) at the last frame and when |focal| first stays <= 3 %
                    "offset_err_final_ms": round(fr[-1][7], 1),
                    "offset_err_at_3pct_ms": None if k3 is None else round(fr[k3][7], 1),
                    # the first coarse refit after the acquisition's (slot 40)
                    "coarse_done_s": next((round(e["t_done"] - t_cam0, 2) for e in refits[1:]
                                           if e.get("coarse") and e.get("t_done") is not None), None),
                    "refits": len(refits), "rejected": sum(1 for e in refits if e.get("rejected")),
                    "pool_holds": sum(1 for e in refits if e.get("pool_holds")),
                    # every 10th frame: (s since the camera's first frame, focal error %, reported 1 sigma %, status)
                    "series": [(round(x[0] - t0, 2), None if x[2] is None else round(x[2], 2),
                                round(x[3], 2) if math.isfinite(x[3]) else None, x[4]) for x in d["frames"][::10]],
                    "refit_log": [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in e.items() if k != "steps0"}
                                  for e in d["refits"]]})
    return out


def window_floor(scene, camera_id: str, frames: int = 15, window: int = 90, every: int = 30) -> list[tuple]:
    """What one refit's window allows: the offline floor's fit (true pairs, true clock, LiDAR joints interpolated to
    each frame's true LiDAR time, one pose per frame and one shared focal length; a static camera one pose) on
    ``frames`` frames spread over the last ``window`` camera frames, every ``every`` frames
    -> [(s since the first frame, focal error %)]. The scatter of these is the information a refit's window holds."""
    from freecap_core.bodypose import camera_pcm_keypoints, lidar_pcm_joints
    from freecap_core.timesync import LidarBuffer

    from .matching import fit_poses_shared_focal

    gt = scene.ground_truth
    ct = gt.cameras[camera_id]
    buf = LidarBuffer(horizon_s=1e6, reduce=lidar_pcm_joints)
    fr = []
    for f in scene.iter_frames():
        if isinstance(f, LidarPersons):
            buf.push(f.t, f.track_ids, f.joints, f.confidence)
        elif isinstance(f, CameraKeypoints) and f.camera_id == camera_id:
            fr.append(f)

    def pairs(f):
        ids, X3, w3 = buf.at(float(ct.t_lidar[f.seq]))
        x2, w2 = camera_pcm_keypoints(f.keypoints, f.scores)
        Xs, xs = [], []
        for d, p in enumerate(ct.detection_persons(f.seq)):
            k = np.flatnonzero(ids == p)
            if len(k):
                ok = (w3[k[0]] >= 0.3) & (w2[d] >= 0.3) & np.isfinite(X3[k[0]]).all(-1)
                Xs.append(X3[k[0]][ok])
                xs.append(x2[d][ok])
        return (np.concatenate(Xs), np.concatenate(xs)) if Xs else None

    out = []
    t0 = float(ct.t_lidar[fr[0].seq])
    for end in range(every, len(fr) + 1, every):
        sel = fr[max(0, end - window):end]
        idx = np.linspace(0, len(sel) - 1, min(frames, len(sel))).round().astype(int)
        data = [(sel[i].seq, pairs(sel[i])) for i in idx]
        data = [(s, d) for s, d in data if d is not None and len(d[0]) >= 6]
        if len(data) < 3:
            continue
        if ct.trajectory == "static":
            data = [(data[0][0], (np.concatenate([d[0] for _, d in data]), np.concatenate([d[1] for _, d in data])))]
        R0 = [ct.R_cam_from_world[s] for s, _ in data]
        T0 = [ct.t_cam_from_world[s] for s, _ in data]
        _, _, f = fit_poses_shared_focal([d for _, d in data], ct.K, R0, T0)
        out.append((round(float(ct.t_lidar[sel[-1].seq]) - t0, 2), round(float(f / ct.K[0, 0] - 1) * 100, 2)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--wide", default="0-3", help="train wide seeds, 'a-b' or comma list ('' none)")
    ap.add_argument("--scenes", default="no_K", help="bench train scenes (comma list; '' none)")
    ap.add_argument("--json", default="")
    ap.add_argument("--no-floor", action="store_true")
    ap.add_argument("--profile", action="store_true",
                    help="also each refit window's own focal minimum at its offset and at the true one (slow)")
    ap.add_argument("--steps", type=int, default=None,
                    help="diagnosis: refit_steps_per_frame override (0: every refit runs to completion at once)")
    args = ap.parse_args(argv)
    from freecap_core.synthetic.wide import DetectorFaults, wide_scene_config

    jobs = []
    if args.scenes:
        want = set(args.scenes.split(","))
        for name, cfg, secs, _opts in scene_specs(False):
            if name in want:
                jobs.append((name, build_scene(cfg, seed=0, seconds=secs), None, 0))
    if args.wide:
        if "-" in args.wide:
            a, b = map(int, args.wide.split("-"))
            seeds = range(a, b + 1)
        else:
            seeds = [int(s) for s in args.wide.split(",")]
        for i in seeds:
            cfg = wide_scene_config(i, "train")  # TRAIN split only
            if all(c.reports_K for c in cfg.cameras):
                continue
            jobs.append((f"wide{i}", build_scene(cfg, seed=i, seconds=WIDE_SECONDS), DetectorFaults(), i))
    rows = []
    for name, scene, faults, fseed in jobs:
        cfg = None if args.steps is None else MatchingConfig(refit_steps_per_frame=args.steps)
        tr = trace_scene(scene, faults, fseed, cfg)
        if not tr:
            continue
        fl = [] if args.no_floor else pose_floor(scene)
        rs = summarise(name, tr, fl)
        rows.extend(rs)
        for r in rs:
            print(f"{r['scene']:8s} {r['camera']:12s} {r['trajectory']:9s} floor {r['floor_pct']}% final {r['final_pct']:+.2f}% "
                  f"med>1s {r['median_abs_after_1s_pct']} | 3%: {r['s_to_3pct']} s {r['frames_to_3pct']} fr "
                  f"{r['refits_to_3pct']} refits | 1%: {r['s_to_1pct']} s {r['frames_to_1pct']} fr {r['refits_to_1pct']} "
                  f"| offset err {r['offset_err_final_ms']} ms coarse done {r['coarse_done_s']} s "
                  f"refits | refits {r['refits']} rejected {r['rejected']} poolholds {r['pool_holds']}", flush=True)
            for e in r["refit_log"]:
                print("     ", {k: e.get(k) for k in ("t_start", "t_done", "coarse", "walk", "pool_static", "err_before_pct",
                                                      "err_refit_pct", "info_refit", "rejected", "pool_holds", "steps")},
                      flush=True)
        if args.profile:
            for cid, prof in window_profiles(scene, faults, fseed, cfg).items():
                print(f"  window minima {name} {cid} (true offset {scene.ground_truth.cameras[cid].clock_offset_s:+.3f} s):"
                      " (t, offset, start %, min at offset %, min at true offset %)", prof, flush=True)
                for r in rows:
                    if r["scene"] == name and r["camera"] == cid:
                        r["window_minima"] = prof
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1, default=lambda o: None if isinstance(o, float) and not math.isfinite(o) else str(o))
    return 0


if __name__ == "__main__":
    sys.exit(main())
