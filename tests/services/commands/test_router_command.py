"""``freecap router``: two of a site's routers linked over TLS, each enforcing its clients' roles; what one
host's client may publish reaches the other host's readers, what it may not reaches no one."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import livekit as lk  # noqa: E402

from services.bus.secrets import ensure_secret, export_secret  # noqa: E402
from services.bus.session import BusConfig, free_port, open_session  # noqa: E402
from services.cli import main  # noqa: E402

SITE = "routers"


def _router(argv: list[str], log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--site", SITE, *argv], cwd=lk.ROOT,
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, env={**__import__("os").environ,
                                                                                  "PYTHONPATH": str(lk.ROOT)})


def test_linked_routers_carry_each_roles_keys_and_nothing_else(tmp_path):
    full = ensure_secret(SITE, tmp_path / "full")
    a_dir = export_secret(full, tmp_path / "host-a", ("router", "gateway"))  # each router: its own clients' roles
    b_dir = export_secret(full, tmp_path / "host-b", ("router", "lidar", "camera"))
    hub_a, hub_b, link = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}", free_port()
    ra = _router(["--hub", hub_a, "--listen", f"tls/127.0.0.1:{link}", "--secure", "--secret", str(a_dir)],
                 tmp_path / "a.log")
    rb = _router(["--hub", hub_b, "--connect", f"tls/127.0.0.1:{link}", "--secure", "--secret", str(b_dir)],
                 tmp_path / "b.log")
    sessions = []
    try:
        for log in ("a.log", "b.log"):
            lk.wait_for(lambda log=log: "freecap router" in (tmp_path / log).read_text(), 60, what=log)
        gw = open_session(BusConfig(site=SITE, connect=(hub_a,), user="gateway", secret=str(a_dir)))
        sessions.append(gw)
        got: list = []
        sub = gw.declare_subscriber(f"freecap/{SITE}/**", lambda s: got.append(str(s.key_expr)))
        lidar = open_session(BusConfig(site=SITE, connect=(hub_b,), user="lidar", secret=str(b_dir)))
        cam = open_session(BusConfig(site=SITE, connect=(hub_b,), user="camera", secret=str(b_dir)))
        sessions += [lidar, cam]
        persons, results, kp = (f"freecap/{SITE}/lidar/l0/persons", f"freecap/{SITE}/results/smpl",
                                f"freecap/{SITE}/camera/c0/keypoints")
        deadline = time.monotonic() + 20  # the routers link (and retry) within about a second
        while persons not in got and time.monotonic() < deadline:
            lidar.put(persons, b"p")
            time.sleep(0.1)
        for _ in range(10):
            lidar.put(results, b"fake")
            cam.put(results, b"fake")
            cam.put(kp, b"k")
            time.sleep(0.02)
        lk.wait_for(lambda: kp in got, 10, what="the camera's keypoints across the link")
        time.sleep(0.5)
        assert set(got) == {persons, kp}, set(got)  # no role of host B may publish results
        sub.undeclare()
        # host A's router holds no lidar credential: a LiDAR cannot join there, and nobody without a password can
        for user, d in (("lidar", b_dir), (None, None)):
            try:
                s = open_session(BusConfig(site=SITE, connect=(hub_a,), user=user, secret=str(d) if d else None,
                                           open_timeout_s=0.0))
            except ConnectionError:
                continue
            s.close()
            raise AssertionError(f"{user or 'anonymous'} joined host A's router")
    finally:
        for s in sessions:
            s.close()
        for r in (rb, ra):
            r.terminate()
            r.wait(timeout=20)
    assert ra.returncode == 0 and rb.returncode == 0


def test_a_secured_router_links_only_over_tls(tmp_path, capsys):
    rc = main(["router", "--secure", "--secret", str(tmp_path / "s"), "--hub", f"tcp/127.0.0.1:{free_port()}",
               "--connect", "tcp/127.0.0.1:1", "--seconds", "0"])
    assert rc == 2 and "tls/" in capsys.readouterr().err
