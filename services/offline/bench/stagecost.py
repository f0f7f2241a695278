"""``freecap bench stage-cost``: the CPU per LiDAR frame of the fuser and the solver, by people, cameras and shards.

The live stages' own work, without the bus, the other processes or the matchers, so that the figures do not
swing with whatever else the machine runs: per configuration (people x cameras, every camera at 30 fps, LiDAR
10 Hz) the ``freecap bench scale`` scene (:func:`services.offline.bench.scale.scale_scene`) is simulated, each
camera frame is matched by the scene's truth (:class:`freecap_core.pipeline.OracleMatcher`: true poses and
identities, so every configuration fuses the cameras that really see each person), and the LiDAR frames with
the views the live fuser would take (:class:`freecap_core.view_timing.ViewSelector`) are fused by a
:class:`~freecap_core.fusion.Fuser` and solved by a :class:`~freecap_core.smpl_solver.SmplSolver`, timed with
``time.thread_time`` (CPU of this thread). Reported per row, ms CPU per LiDAR frame: ``fuser_ms``,
``solver_ms``, ``decode_ms`` (decoding and validating the LiDAR frame and every camera message that arrived
for it: ``services.bus.schema.decode`` of the keypoint frames and estimates, as a fuser process does),
``fuser_ms_per_person`` and ``fuser_ms_per_observation`` (per person x camera that sees the person).

With ``--shards`` (default 2) the same frames are split by person as the live shards split them
(:func:`services.bus.shards.owner_of` over shards ``0..n-1``): shard ``i`` fuses and solves its persons with its
own Fuser and SmplSolver and decodes every camera message (today's fuser shards subscribe to all cameras).
``shards`` then gives per n the cost of each shard (fuser + solver + decode) and ``stage_ms`` their sum.

Printed after the rows: per stage the least-squares fit of ``log ms = log k + a log people + b log cameras``
(``cost ∝ people^a × cameras^b``: linear or better means a, b <= 1), and per shard count how a shard's cost
compares with an n-th of one process's (``shard / (one / n)``: 1 when a shard's cost is independent of how
many shards there are, above 1 by the work each shard repeats) and the shards' summed cost over one process's.

``--repeat N`` (default 1) measures every part (one process, its decoding, each shard) N times in turn and keeps
each part's least CPU time: on a loaded machine the parts of one row, measured one after another, otherwise
move by up to 30 % against each other, which is the size of what the shard ratios are to show.

Default: 10/20/30 people x 4/8/16 cameras, 3-s scenes (30 LiDAR frames; under 3 minutes on the shared 2-core
machine at load 12); ``--quick``: 10 x 4, 20 x 4, 10 x 8 on 2-s scenes (under a minute). ``--json`` prints ``{"rows": [...], "fit": {...},
"shards": {...}}``. The figures are CPU time: on a loaded machine they still grow (caches, frequency), so say
the load with them.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Iterator

import numpy as np

#: The stages whose cost is fitted.
FITTED = ("fuser_ms", "solver_ms", "decode_ms")


def _log(msg: str) -> None:
    print(f"[bench stage-cost] {msg}", file=sys.stderr, flush=True)


def fusion_inputs(scene, *, max_wait_s: float = 0.12, history: int = 6) -> Iterator[tuple]:
    """``(lidar, views, messages)`` per LiDAR frame of a synthetic ``scene`` in LiDAR-time order: the frame
    (:class:`~freecap_core.frames.LidarPersons`), the :class:`~freecap_core.fusion.CameraView` list the live
    fuser would fuse with it (views matched by the scene's truth) and the camera messages (keypoint frames and
    estimates) that arrived since the previous LiDAR frame was released."""
    from freecap_core.frames import CameraKeypoints, LidarPersons
    from freecap_core.fusion import CameraView
    from freecap_core.pipeline import oracle_factory
    from freecap_core.view_timing import ViewSelector

    make = oracle_factory(scene.ground_truth)
    matchers: dict = {}
    views = ViewSelector(history=history, max_wait_s=max_wait_s)
    recent: list = []
    messages: list = []
    now = -math.inf
    for fr in scene.iter_frames(points=False):
        if isinstance(fr, LidarPersons):
            for m in matchers.values():
                m.add_lidar(fr)
            recent = (recent + [fr])[-40:]
            views.wait(fr, t=fr.t, since=fr.t)
            now = max(now, fr.t)
        elif isinstance(fr, CameraKeypoints):
            if fr.camera_id not in matchers:
                matchers[fr.camera_id] = make(fr.camera_id)
                for lf in recent:
                    matchers[fr.camera_id].add_lidar(lf)
            est = matchers[fr.camera_id].process(fr)
            views.add(fr.camera_id, CameraView(fr, est))
            messages += [fr, est]
            now = max(now, est.t_lidar)
        else:
            continue
        for lid in views.pop_ready(now):
            yield lid, views.views_at(lid.t), messages
            messages = []
    for lid in views.pop_ready(now, final=True):
        yield lid, views.views_at(lid.t), messages
        messages = []


def _observations(lid, views) -> int:
    """Person x camera pairs of a frame: each person of ``lid`` matched in a camera's view (counted once per
    camera however many of its views bracket the frame)."""
    ids = {int(t) for t in lid.track_ids}
    seen = set()
    for v in views:
        for tid in np.asarray(v.estimate.matches, dtype=np.int64).reshape(-1, 2)[:, 0]:
            if int(tid) in ids:
                seen.add((v.estimate.camera_id, int(tid)))
    return len(seen)


def measure(frames: list, shard_counts=(2,), repeat: int = 1) -> dict:
    """Time the fuser, the solver and the decoding over ``frames`` (``fusion_inputs``' tuples) as one process
    and split into each of ``shard_counts`` shards, each part the least of ``repeat`` runs taken in turn; see the
    module docstring for the row's fields."""
    from freecap_core.fusion import Fuser, FusionConfig
    from freecap_core.smpl_solver import SmplSolver, SolverConfig

    from ...bus import schema
    from ...bus.shards import lidar_subset, owner_of

    payloads = [[schema.encode(lid)] + [schema.encode(m) for m in msgs] for lid, _, msgs in frames]

    def decode_all() -> float:
        t0 = time.thread_time()
        for frame_payloads in payloads:
            for b in frame_payloads:
                schema.decode(b)
        return time.thread_time() - t0

    def fuse_and_solve(part) -> tuple[float, float, int]:
        fuser, solver = Fuser(FusionConfig()), SmplSolver(SolverConfig())
        tf = ts = 0.0
        persons = 0
        for lid, views, _ in frames:
            lid = part(lid)
            persons += len(lid.track_ids)
            if not len(lid.track_ids):
                continue
            t0 = time.thread_time()
            fused = fuser.process(lid, views)
            t1 = time.thread_time()
            solver.process(fused)
            tf, ts = tf + t1 - t0, ts + time.thread_time() - t1
        return tf, ts, persons

    def shard_part(i: int, count: int):
        def part(lid):
            return lidar_subset(lid, np.array([owner_of(int(t), range(count)) == i for t in lid.track_ids], bool))
        return part

    # every part measured ``repeat`` times in turn (one process, its decoding, each shard), each keeping its least
    # CPU time: the run least inflated by the machine's other work, with the parts compared measured side by side
    tf = ts = td = math.inf
    best: dict = {}
    for _ in range(repeat):
        f, s, _ = fuse_and_solve(lambda lid: lid)
        tf, ts, td = min(tf, f), min(ts, s), min(td, decode_all())
        for count in shard_counts:
            for i in range(count):
                sf, ss, sp = fuse_and_solve(shard_part(i, count))
                old = best.get((count, i), (math.inf, math.inf, sp, math.inf))
                best[count, i] = (min(old[0], sf), min(old[1], ss), sp, min(old[3], decode_all()))
    n = len(frames)
    persons = sum(len(lid.track_ids) for lid, _, _ in frames) / n
    obs = sum(_observations(lid, views) for lid, views, _ in frames) / n
    row = {"lidar_frames": n, "repeat": repeat, "persons_per_frame": round(persons, 2),
           "observations_per_frame": round(obs, 1),
           "camera_messages_per_frame": round(sum(len(m) for _, _, m in frames) / n, 1),
           "fuser_ms": round(1e3 * tf / n, 2), "solver_ms": round(1e3 * ts / n, 2), "decode_ms": round(1e3 * td / n, 2),
           "fuser_ms_per_person": round(1e3 * tf / n / max(persons, 1e-9), 3),
           "fuser_ms_per_observation": round(1e3 * tf / n / max(obs, 1e-9), 3)}
    shards = {}
    for count in shard_counts:
        per = [{"persons_per_frame": round(sp / n, 2), "fuser_ms": round(1e3 * sf / n, 2),
                "solver_ms": round(1e3 * ss / n, 2), "decode_ms": round(1e3 * sd / n, 2)}
               for sf, ss, sp, sd in (best[count, i] for i in range(count))]
        total = [p["fuser_ms"] + p["solver_ms"] + p["decode_ms"] for p in per]
        shards[str(count)] = {"shard": per, "stage_ms": round(sum(total), 2), "largest_shard_ms": round(max(total), 2)}
    row["shards"] = shards
    return row


def fit_growth(rows: list[dict]) -> dict:
    """Per fitted field ``{"k", "a", "b"}`` of ``ms = k people^a cameras^b`` (least squares in logs; a or b is None
    where the rows do not vary that factor)."""
    out = {}
    for name in FITTED:
        pts = [(r["persons"], r["cameras"], r[name]) for r in rows if r[name] > 0]
        if len(pts) < 2:
            continue
        P, C, V = (np.log(np.array(x, float)) for x in zip(*pts))
        cols, names = [np.ones_like(P)], ["k"]
        for arr, nm in ((P, "a"), (C, "b")):
            if np.ptp(arr) > 0:
                cols.append(arr)
                names.append(nm)
        f = dict(zip(names, np.linalg.lstsq(np.stack(cols, 1), V, rcond=None)[0].tolist()))
        out[name] = {"k": round(math.exp(f["k"]), 4), "a": round(f["a"], 2) if "a" in f else None,
                     "b": round(f["b"], 2) if "b" in f else None}
    return out


def shard_ratios(rows: list[dict]) -> dict:
    """Per shard count n, per row: ``total``, the shards' cost summed over the one-process cost (fuser + solver +
    decode; 1 when splitting repeats no work), ``largest``, the largest shard's over an n-th of the one-process
    cost (also above 1 where the persons split unevenly), and ``decode_share``, the largest shard's decoding over
    its cost (work every shard repeats)."""
    out: dict = {}
    for r in rows:
        one = r["fuser_ms"] + r["solver_ms"] + r["decode_ms"]
        for count, s in r["shards"].items():
            out.setdefault(count, []).append({"persons": r["persons"], "cameras": r["cameras"],
                                              "total": round(s["stage_ms"] / one, 2),
                                              "largest": round(s["largest_shard_ms"] / (one / int(count)), 2),
                                              "decode_share": round(max(p["decode_ms"] for p in s["shard"])
                                                                    / s["largest_shard_ms"], 2)})
    return out


def register(sub) -> None:
    p = sub.add_parser("stage-cost", help="CPU per LiDAR frame of the fuser and solver by people, cameras, shards",
                       description=(__doc__ or "").strip().splitlines()[0])
    p.add_argument("--quick", action="store_true", help="10x4, 20x4, 10x8 on 2-s scenes")
    p.add_argument("--json", action="store_true", help='print {"rows": [...], "fit": ..., "shards": ...}')
    p.add_argument("--seconds", type=float, default=None, help="scene length per configuration, s (default 3)")
    p.add_argument("--persons", type=int, action="append", default=None, help="people (repeatable)")
    p.add_argument("--cameras", type=int, action="append", default=None, help="cameras (repeatable)")
    p.add_argument("--repeat", type=int, default=1,
                   help="runs of every part, taken in turn, each part's least CPU time kept (default 1; 2-3 under load)")
    p.add_argument("--shards", type=int, action="append", default=None,
                   help="shard counts to split each configuration into (repeatable; default 2; 1: none)")
    p.set_defaults(func=main)


def main(args) -> int:
    from freecap_core.synthetic import build_scene

    from .scale import scale_scene

    seconds = args.seconds or (2.0 if args.quick else 3.0)
    if args.persons or args.cameras:
        grid = [(p, c) for p in (args.persons or [10]) for c in (args.cameras or [4])]
    else:
        grid = [(10, 4), (20, 4), (10, 8)] if args.quick else [(p, c) for p in (10, 20, 30) for c in (4, 8, 16)]
    counts = tuple(n for n in (args.shards or [2]) if n > 1)
    rows = []
    for persons, cams in grid:
        scene = build_scene(scale_scene(persons, cams, seconds), seed=0, seconds=seconds)
        row = {"persons": persons, "cameras": cams, **measure(list(fusion_inputs(scene)), counts, max(1, args.repeat))}
        rows.append(row)
        _log(json.dumps(row))
    fit, ratios = fit_growth(rows), shard_ratios(rows)
    if args.json:
        print(json.dumps({"rows": rows, "fit": fit, "shards": ratios}))
        return 0
    cols = ["persons", "cameras", "persons_per_frame", "observations_per_frame", "camera_messages_per_frame",
            "fuser_ms", "solver_ms", "decode_ms", "fuser_ms_per_person", "fuser_ms_per_observation"]
    print(" | ".join(cols) + " | shards: largest shard ms (stage ms)")
    for r in rows:
        sh = ", ".join(f"{n}: {s['largest_shard_ms']} ({s['stage_ms']})" for n, s in r["shards"].items())
        print(" | ".join(str(r[c]) for c in cols) + " | " + sh)
    for name, f in fit.items():
        print(f"{name}: cost ∝ people^{f['a']} × cameras^{f['b']} (k {f['k']} ms)")
    for count, per in ratios.items():
        print(f"{count} shards: shards summed / one process, largest shard / (one process / {count}), its decoding: "
              + ", ".join(f"{p['persons']}x{p['cameras']} {p['total']}, {p['largest']}, {p['decode_share']:.0%}"
                          for p in per))
    return 0
