"""``freecap scenes``: list the synthetic scene presets with a one-line description each."""

from __future__ import annotations

import json


def _run(args) -> int:
    from freecap_core.synthetic import list_presets, preset_config

    presets = list_presets()
    if args.json:
        rows = []
        for name, desc in presets.items():
            cfg = preset_config(name)
            rows.append({"name": name, "description": desc, "people": cfg.total_people,
                         "cameras": [c.camera_id for c in cfg.cameras], "lidar_beams": cfg.lidar_beams,
                         "lidar_hz": cfg.lidar_hz})
        print(json.dumps({"rows": rows}))
        return 0
    width = max(len(n) for n in presets)
    for name, desc in presets.items():
        print(f"{name:<{width}}  {desc}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("scenes", help="list the synthetic scene presets")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} on stdout')
    p.set_defaults(func=_run)
