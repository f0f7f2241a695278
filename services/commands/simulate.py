"""``freecap simulate``: write a synthetic capture (streams + ground truth) to a recording directory."""

from __future__ import annotations

import json
import sys


def _run(args) -> int:
    from freecap_core.errors import FreeCapError
    from services.offline.simulate import simulate_recording

    try:
        st = simulate_recording(args.scene, args.out, seed=args.seed, seconds=args.seconds,
                                points=not args.no_points, site=args.site, overwrite=args.overwrite,
                                progress=not args.quiet)
    except FileExistsError as exc:
        print(f"freecap simulate: {exc}", file=sys.stderr)
        return 1
    except FreeCapError as exc:
        print(f"freecap simulate: {exc}", file=sys.stderr)
        return 2
    print(f"simulated {st.seconds:g} s in {st.wall_s:.2f} s ({st.speed:.1f} x real time)", file=sys.stderr)
    print(f"CPU time {st.cpu_s:.2f} s ({st.seconds / max(st.cpu_s, 1e-9):.1f} x real time on one core)", file=sys.stderr)
    if args.json:
        print(json.dumps({"rows": [{"scene": args.scene, "seed": args.seed, "seconds": st.seconds,
                                    "wall_s": round(st.wall_s, 3), "speed_x": round(st.speed, 2),
                                    "cpu_s": round(st.cpu_s, 3),
                                    "points": st.points, "frames": st.frames, "out": str(args.out)}]}))
    else:
        print(f"wrote {args.out}: " + ", ".join(f"{k} {v}" for k, v in sorted(st.frames.items())))
    return 0


def register(sub) -> None:
    p = sub.add_parser("simulate", help="simulate a synthetic scene into a recording (streams + ground truth)")
    p.add_argument("--scene", default="ten_people_4cams", help="preset name (see `freecap scenes`)")
    p.add_argument("--seconds", type=float, default=10.0, help="capture length, seconds (default 10)")
    p.add_argument("--seed", type=int, default=0, help="random seed (scenes are deterministic per seed)")
    p.add_argument("-o", "--out", required=True, help="output recording directory")
    p.add_argument("--no-points", action="store_true", help="skip the LiDAR point clouds (persons stream only)")
    p.add_argument("--site", default="default", help="bus site the stream names derive from")
    p.add_argument("--overwrite", action="store_true", help="replace an existing recording in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} with the figures on stdout')
    p.set_defaults(func=_run)
