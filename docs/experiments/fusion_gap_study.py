"""Decompose the calibration-free vs calibration-based J Err (PS) gap by mechanism (issue 19).

Development rows only (``ten_people_4cams`` and its ``+coco17`` / ``+drop20`` LiDAR skeletons, seed 0, the
bench's quick length 3 s unless ``--seconds``). Every variant runs the offline pipeline with the live matcher
(``CameraMatcher``, blocking refits: ``--refit-budget-ms 0``) wrapped by :class:`Hybrid`, which replaces one
part of each estimate by the synthetic truth:

- ``assoc``: the matches (LiDAR track id, detection) of the truth (every detection of a real, recently seen person);
- ``pose``: R, t (and K) of the truth;
- ``clock``: t_lidar and the clock offset of the truth;
- ``quality``: reproj_err_px NaN (the fuser's quality factor 1, as the oracle's);
- ``avail``: the status ok on every frame (as the oracle) instead of the matcher's fusable() verdict;
- ``amb``: an ``ambiguous`` estimate fused as it is (status ok, nothing else changed); ``ambnc``: the same where
  the matcher's doubt is not a competing solution (the pose's covariance is wide, the focal length not pinned);
- ``warm``: before the camera's first fusable estimate, the truth's estimate (the most a backward fill can give).

A part not replaced keeps the matcher's. With every part replaced the estimate is the oracle's. Availability is
kept the matcher's unless ``avail`` is replaced: a frame the matcher did not make fusable stays unfusable.

Every variant but ``two_way`` runs one-way (``PipelineConfig.two_way_matching`` off: the forward matchers only);
``two_way`` is the pipeline's default (forward and backward matchers, no truth).

Usage: python docs/experiments/fusion_gap_study.py [--seconds 3] [--variants ...] [--per-camera]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import numpy as np

sys.path.insert(0, ".")

from freecap_core import metrics as M  # noqa: E402
from freecap_core.fusion import fusable  # noqa: E402
from freecap_core.matching import CameraMatcher, MatchingConfig, refit_steps_for_ms  # noqa: E402
from freecap_core.pipeline import OracleMatcher, PipelineConfig, results_to_arrays, run_offline  # noqa: E402
from freecap_core.synthetic import build_scene, preset_config  # noqa: E402
from services.offline.bench.accuracy import _partial_lidar  # noqa: E402

PARTS = ("assoc", "pose", "clock", "quality", "avail", "amb", "ambnc", "warm")


class Hybrid:
    """The live matcher with the parts ``true`` (a subset of PARTS) of each estimate taken from the truth."""

    def __init__(self, camera_id, truth, matching, true=(), log=None):
        self.m = CameraMatcher(camera_id, matching)
        self.o = OracleMatcher(camera_id, truth)
        self.truth = truth
        self.true = set(true)
        self.log = log if log is not None else []

    def add_lidar(self, frame):
        self.m.add_lidar(frame)
        self.o.add_lidar(frame)

    def process(self, frame):
        est = self.m.process(frame)
        ora = self.o.process(frame)
        ok = fusable(est)
        if est.status == "ambiguous" and ("amb" in self.true or ("ambnc" in self.true and not self.m.ambiguity.competing)):
            ok = fusable(dataclasses.replace(est, status="ok"))  # an ambiguous view fused as it is
        self.acquired = getattr(self, "acquired", False) or ok
        if "warm" in self.true and not self.acquired:
            return ora  # before the camera's first fusable estimate: the truth's (a perfect backward fill)
        self.log.append(dict(cam=frame.camera_id, seq=int(frame.seq), t_true=float(ora.t_lidar), t_est=float(est.t_lidar),
                             fusable=bool(ok), status=est.status, R=est.R_cam_from_world, tc=est.t_cam_from_world,
                             R0=ora.R_cam_from_world, tc0=ora.t_cam_from_world, matches=est.matches, true_matches=ora.matches,
                             reproj=float(est.reproj_err_px), pose_cov=est.pose_cov))
        if not self.true - {"amb", "ambnc", "warm"} and ok == fusable(est):
            return est
        ch = {}
        if "assoc" in self.true:
            ch.update(matches=ora.matches, match_confidence=ora.match_confidence, cam_track_ids=ora.cam_track_ids)
        if "pose" in self.true and (est.has_pose or "avail" in self.true):
            ch.update(R_cam_from_world=ora.R_cam_from_world, t_cam_from_world=ora.t_cam_from_world, K=ora.K,
                      pose_cov=None)
        if "clock" in self.true:
            ch.update(t_lidar=ora.t_lidar, clock_offset_s=ora.clock_offset_s, clock_residual_s=float("nan"))
        if "quality" in self.true:
            ch.update(reproj_err_px=float("nan"))
        if "avail" in self.true:
            if not est.has_pose:
                ch.update(R_cam_from_world=ora.R_cam_from_world, t_cam_from_world=ora.t_cam_from_world, K=ora.K)
            ch.update(status="ok", clock_residual_s=float("nan"))
        elif ok:  # keep the matcher's verdict: fusable stays fusable whatever was replaced
            ch.update(status="ok" if est.status not in ("ok", "tracking") else est.status)
            if "clock" not in self.true:
                ch.update(clock_residual_s=float("nan"))
        else:
            ch.update(status="searching")
        return dataclasses.replace(est, **ch)


def scenes(seconds, seed=0):
    scene = build_scene(preset_config("ten_people_4cams", seconds), seed=seed, seconds=seconds)
    frames = list(scene.iter_frames())
    return scene, {"base": frames, "coco17": _partial_lidar(frames, "coco17", seed),
                   "drop20": _partial_lidar(frames, "drop20", seed)}


def run(scene, frames, true, matching, oracle=False, fusion=None, per_cam_true=None, two_way=False):
    gt = scene.ground_truth
    logs = []
    if oracle:
        def factory(cid):
            return OracleMatcher(cid, gt.cameras[cid])
    else:
        def factory(cid):
            t = true if per_cam_true is None else (true if cid in per_cam_true else ())
            return Hybrid(cid, gt.cameras[cid], matching, t, logs)
    cfg = PipelineConfig(matching=matching, two_way_matching=two_way)
    if fusion is not None:
        cfg = dataclasses.replace(cfg, fusion=fusion)
    res = run_offline(frames, config=cfg, matcher_factory=factory)
    J, _, _ = results_to_arrays(res.results, gt.lidar_t, gt.person_ids)
    return res, J, logs


def per_frame_err(J, G):
    """Pelvis-aligned per-(frame, person) mean joint error (mm), NaN where missing (J Err PS's terms)."""
    Ja = J - J[..., :1, :]
    Ga = G - G[..., :1, :]
    return 1000.0 * np.linalg.norm(Ja - Ga, axis=-1).mean(-1)


def camera_use(res, cams):
    n = sum(len(fr.sensors) for fr in res.fused)
    return {c: round(sum(c in s for fr in res.fused for s in fr.sensors) / max(n, 1), 3) for c in cams}


def rot_err_deg(Ra, Rb):
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--rows", default="base,coco17,drop20")
    ap.add_argument("--variants", default="free,assoc,pose,clock,quality,avail,pose+clock,assoc+pose+clock,"
                                          "assoc+pose+clock+quality")
    ap.add_argument("--per-camera", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    matching = MatchingConfig(refit_steps_per_frame=refit_steps_for_ms(0))
    scene, rows = scenes(args.seconds)
    gt = scene.ground_truth
    G = gt.joints
    out = {}
    for row in args.rows.split(","):
        frames = rows[row]
        t0 = time.time()
        res_c, Jc, _ = run(scene, frames, (), matching, oracle=True)
        ec = per_frame_err(Jc, G)
        cal = M.j_err_ps_mm(Jc, G)
        R = {"cal": dict(j=cal, use=camera_use(res_c, gt.cameras))}
        for v in args.variants.split(","):
            true = () if v in ("free", "two_way") else tuple(v.split("+"))
            if v == "two_way":  # the pipeline's two-way matching (plain matchers: the truth has no reversed clock)
                res = run_offline(frames, config=PipelineConfig(matching=matching))
                J, logs = results_to_arrays(res.results, gt.lidar_t, gt.person_ids)[0], []
            else:
                res, J, logs = run(scene, frames, true, matching)
            e = per_frame_err(J, G)
            R[v] = dict(j=M.j_err_ps_mm(J, G), use=camera_use(res, gt.cameras))
            if v == "free":
                # warm-up: each camera's first fusable estimate (true LiDAR time); frames before the last one
                first = {}
                for d in logs:
                    if d["fusable"] and d["cam"] not in first:
                        first[d["cam"]] = d["t_true"]
                t_all = max(first.values()) if len(first) == len(gt.cameras) else np.inf
                after = gt.lidar_t >= t_all
                R["warm"] = dict(first_fusable_s={k: round(x, 3) for k, x in first.items()},
                                 t_all_s=round(float(t_all), 3), frames_after=int(after.sum()), frames=len(after),
                                 cal_after=float(np.nanmean(ec[after])), free_after=float(np.nanmean(e[after])),
                                 cal_before=float(np.nanmean(ec[~after])) if (~after).any() else None,
                                 free_before=float(np.nanmean(e[~after])) if (~after).any() else None)
                # per-camera pose / clock / association errors on fusable frames
                pc = {}
                for cid in gt.cameras:
                    ds = [d for d in logs if d["cam"] == cid and d["fusable"] and d["R"] is not None]
                    if not ds:
                        continue
                    rerr = [rot_err_deg(d["R"], d["R0"]) for d in ds]
                    cen = [float(np.linalg.norm(-d["R"].T @ d["tc"] + d["R0"].T @ d["tc0"])) for d in ds]
                    clk = [1000 * abs(d["t_est"] - d["t_true"]) for d in ds]
                    wrong = tot = 0
                    for d in ds:
                        tm = {int(b): int(a) for a, b in d["true_matches"]}
                        for a, b in np.asarray(d["matches"]).reshape(-1, 2):
                            tot += 1
                            wrong += tm.get(int(b), -99) != int(a)
                    sig = [np.sqrt(np.trace(d["pose_cov"][:3, :3])) * 57.3 for d in ds if d["pose_cov"] is not None]
                    sigc = [np.sqrt(np.trace(d["pose_cov"][3:, 3:])) for d in ds if d["pose_cov"] is not None]
                    pc[cid] = dict(frames=len(ds), rot_deg_med=float(np.median(rerr)), rot_deg_p90=float(np.percentile(rerr, 90)),
                                   centre_m_med=float(np.median(cen)), centre_m_p90=float(np.percentile(cen, 90)),
                                   clock_ms_med=float(np.median(clk)), clock_ms_p90=float(np.percentile(clk, 90)),
                                   wrong_match_share=wrong / max(tot, 1), matches=tot,
                                   rot_sigma_deg_med=float(np.median(sig)) if sig else None,
                                   centre_sigma_m_med=float(np.median(sigc)) if sigc else None,
                                   reproj_med=float(np.nanmedian([d["reproj"] for d in ds])))
                R["per_camera"] = pc
            print(f"{row:7s} {v:28s} {R[v]['j']:6.2f} mm (cal {cal:.2f}; gap {R[v]['j'] - cal:+.2f})", flush=True)
        if args.per_camera:
            for cid in gt.cameras:
                res, J, _ = run(scene, frames, ("pose", "clock"), matching, per_cam_true={cid})
                R[f"pose+clock@{cid}"] = dict(j=M.j_err_ps_mm(J, G))
                print(f"{row:7s} pose+clock only on {cid:10s} {R[f'pose+clock@{cid}']['j']:6.2f} mm", flush=True)
        R["secs"] = time.time() - t0
        out[row] = R
        print(json.dumps({k: v for k, v in R.items() if k in ("warm", "per_camera")}, indent=1, default=float), flush=True)
        print(json.dumps({k: v.get("use") for k, v in R.items() if isinstance(v, dict) and "use" in v}), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1, default=float)


if __name__ == "__main__":
    main()
