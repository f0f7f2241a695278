"""A VMC receiver for the live tests: python-osc's own dispatcher and UDP servers, in a process of its own.

``python -m tests.services.outputs.vmc_receiver --base-port P --ports N --out FILE.jsonl [--floor-z -1.8]`` listens on
ports P .. P+N-1; per port it collects the messages of a frame (a bundle ends with ``/VMC/Ext/T``) and
writes one JSON line per frame: ``{"port", "t", "ok": [...], "joints": (24, 3) world metres or null,
"wall"}``, the joints rebuilt from the received root and bone local positions/rotations with the humanoid
rig (:func:`freecap_core.humanoid.rebuild_unity_joints`), the way a Unity receiver poses its avatar.
Runs until SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import numpy as np


def main(argv=None) -> int:
    from pythonosc import dispatcher, osc_server

    from freecap_core.humanoid import UNITY_BONE_NAMES, rebuild_unity_joints, world_from_unity_points

    p = argparse.ArgumentParser()
    p.add_argument("--base-port", type=int, required=True)
    p.add_argument("--ports", type=int, default=1)
    p.add_argument("--out", required=True)
    p.add_argument("--floor-z", type=float, default=-1.8)
    a = p.parse_args(argv)
    out = open(a.out, "w", buffering=1)
    lock = threading.Lock()
    servers = []

    def make(port):
        frame: dict = {"root": None, "bones": {}, "ok": None}

        def on_root(_addr, name, *v):
            frame["root"] = v

        def on_bone(_addr, name, *v):
            frame["bones"][name] = v

        def on_ok(_addr, *v):
            frame["ok"] = list(v)

        def on_t(_addr, t):
            joints = None
            if frame["root"] is not None and all(n in frame["bones"] for n in UNITY_BONE_NAMES):
                b = frame["bones"]
                ju = rebuild_unity_joints(root_pos_m=np.array(frame["root"][:3]),
                                          root_quat_xyzw=np.array(frame["root"][3:7]),
                                          local_pos_m=np.array([b[n][:3] for n in UNITY_BONE_NAMES]),
                                          local_quat_xyzw=np.array([b[n][3:7] for n in UNITY_BONE_NAMES]))
                joints = world_from_unity_points(ju, a.floor_z).tolist()
            line = json.dumps({"port": port, "t": t, "ok": frame["ok"], "joints": joints, "wall": time.time()})
            with lock:
                out.write(line + "\n")
            frame.update(root=None, bones={}, ok=None)

        d = dispatcher.Dispatcher()
        d.map("/VMC/Ext/Root/Pos", on_root)
        d.map("/VMC/Ext/Bone/Pos", on_bone)
        d.map("/VMC/Ext/OK", on_ok)
        d.map("/VMC/Ext/T", on_t)
        srv = osc_server.BlockingOSCUDPServer(("127.0.0.1", port), d)  # one thread per port: bundles stay whole
        servers.append(srv)
        threading.Thread(target=srv.serve_forever, daemon=True).start()

    for k in range(a.ports):
        make(a.base_port + k)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print("listening", flush=True)
    stop.wait()
    for s in servers:
        s.shutdown()
    out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
