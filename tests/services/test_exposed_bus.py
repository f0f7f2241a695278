"""``freecap up --listen``: one router (the supervisor), every child its client, reached from another host
over a real non-loopback address (a network namespace: tests/services/netkit.py); secured by default there."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import livekit as lk  # noqa: E402
import netkit  # noqa: E402

from services.bus.secrets import ensure_secret, export_secret, load_secret  # noqa: E402
from services.bus.session import free_port  # noqa: E402

SITE = "exposed"

#: Runs on the foreign host: join the bus at ENDPOINT (as USER with SECRET, or anonymously), optionally put
#: PUTS [(key, payload)], count what arrives on WATCH for SECONDS; prints one JSON line.
CLIENT = r"""
import json, os, time
from services.bus.session import BusConfig, open_session
a = json.loads(os.environ["FC_CLIENT"])
try:
    s = open_session(BusConfig(site=a["site"], mode="client", connect=(a["endpoint"],), user=a.get("user"),
                               secret=a.get("secret"), open_timeout_s=0.0))
except Exception as exc:
    print(json.dumps({"opened": False, "error": str(exc)[:200]})); raise SystemExit(0)
got = []
sub = s.declare_subscriber(a["watch"], lambda smp: got.append(smp.payload.to_bytes()[:64].hex())) if a.get("watch") else None
time.sleep(0.5)
for key, payload in a.get("puts", []):
    for _ in range(20):
        s.put(key, payload.encode()); time.sleep(0.02)
time.sleep(a.get("seconds", 0))
print(json.dumps({"opened": True, "received": len(got), "payloads": sorted(set(got))[:20]}))
s.close()
"""


def _client(host: netkit.ForeignHost, **a) -> dict:
    out = host.python(CLIENT, env={"FC_CLIENT": json.dumps({"site": SITE, **a})}, timeout=40)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def _up(tmp_path: Path, listen: str, *extra: str) -> tuple[subprocess.Popen, str, str]:
    hub, port = lk.hub_endpoint(), free_port()
    argv = [sys.executable, "-m", "services.cli", "up", "--site", SITE, "--scene", "single_walker",
            "--seconds", "4", "--hub", hub, "--port", str(port), "--listen", listen, *extra]
    log = open(tmp_path / "up.log", "w")
    env = {**os.environ, "FREECAP_CONFIG_DIR": str(tmp_path / "config"), "PYTHONPATH": str(lk.ROOT)}
    p = subprocess.Popen(argv, cwd=lk.ROOT, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    return p, hub, f"http://127.0.0.1:{port}"


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)


def _results_at_gateway(url: str, tmp_path: Path) -> dict:
    def ready():
        try:
            st = httpx.get(url + "/status", timeout=2).json()
        except (httpx.HTTPError, ValueError):
            return None
        return st if st.get("results_received", 0) > 0 else None
    try:
        return lk.wait_for(ready, 60, every=0.5, what="results at the gateway")
    except TimeoutError:
        raise AssertionError("no results; up log:\n" + (tmp_path / "up.log").read_text()[-4000:]) from None


def _restarts(st: dict) -> dict:
    sup = [s for s in st["services"] if s["name"] == "supervisor" and s["alive"]][0]
    return {n: c["restarts"] for n, c in sup["extra"]["children"].items()}


@pytest.fixture(scope="module")
def host():
    with netkit.foreign_host() as h:
        yield h


@pytest.mark.slow
def test_up_listen_insecure_one_router_every_child_connects(tmp_path, host):
    port = free_port()
    p, hub, url = _up(tmp_path, f"tcp/{host.ip}:{port}", "--insecure")
    try:
        st = _results_at_gateway(url, tmp_path)
        got = _client(host, endpoint=f"tcp/{host.ip}:{port}", watch=f"freecap/{SITE}/results/smpl", seconds=1.5)
        assert got["opened"] and got["received"] >= 5, got  # 10 Hz results reach the other host
        time.sleep(1.0)
        st = httpx.get(url + "/status", timeout=5).json()
        assert set(_restarts(st).values()) == {0}, _restarts(st)  # no child crash-loops on the endpoint
    finally:
        _stop(p)
    assert p.returncode == 0


def test_up_listen_off_loopback_is_secured(tmp_path, host):
    port = free_port()
    p, hub, url = _up(tmp_path, f"tcp/{host.ip}:{port}")
    try:
        _results_at_gateway(url, tmp_path)
        sec = load_secret(SITE, tmp_path / "config" / "sites" / SITE)
        for f in sec.path.iterdir():  # owner-only
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
        assert stat.S_IMODE(sec.path.stat().st_mode) == 0o700
        ep = f"tls/{host.ip}:{port}"  # the tcp/ listener off loopback became TLS
        results = f"freecap/{SITE}/results/smpl"
        # no credentials: refused over TLS, over plain TCP and on the children's loopback hub
        assert not _client(host, endpoint=ep, watch=results)["opened"]
        assert not _client(host, endpoint=f"tcp/{host.ip}:{port}", watch=results)["opened"]
        local = netkit.ForeignHost("127.0.0.1", "local", None)
        assert not _client(local, endpoint=hub, watch=results)["opened"]
        # a wrong password is refused too
        bad = tmp_path / "bad"
        export_secret(sec, bad, ("camera",))
        (bad / "users.txt").write_text("gateway:not-the-password\n")
        assert not _client(host, endpoint=ep, watch=results, user="gateway", secret=str(bad))["opened"]
        # a camera's credential (exported alone) may publish keypoints but never results; a reader sees the
        # real results and not the fake ones
        cam = tmp_path / "cam-host"
        export_secret(sec, cam, ("camera",))
        assert not (cam / "ca.key").exists() and "gateway" not in (cam / "users.txt").read_text()
        obs = tmp_path / "obs-host"
        export_secret(sec, obs, ("observer",))
        import threading
        seen: dict = {}
        reader = threading.Thread(target=lambda: seen.update(_client(
            host, endpoint=ep, watch=results, user="observer", secret=str(obs), seconds=3.0)))
        reader.start()
        time.sleep(1.5)
        fake = _client(host, endpoint=ep, user="camera", secret=str(cam),
                       puts=[(results, "FAKE-RESULT"), (f"freecap/{SITE}/camera/intruder/keypoints", "kp")])
        reader.join(30)
        assert fake["opened"] and seen["opened"], (fake, seen)
        assert seen["received"] >= 1, seen  # real results flowed meanwhile (how many depends on the machine's speed)
        assert b"FAKE-RESULT".hex() not in seen["payloads"], seen
        # observer may not publish results either
        assert _client(host, endpoint=ep, user="observer", secret=str(obs), puts=[(results, "FAKE-2")])["opened"]
        st = httpx.get(url + "/status", timeout=5).json()
        assert st["results_received"] > 0 and set(_restarts(st).values()) == {0}, _restarts(st)
    finally:
        _stop(p)


def test_camera_id_credential_is_limited_to_its_camera(tmp_path, host):
    os.environ["FREECAP_CONFIG_DIR"] = str(tmp_path / "config")
    try:
        sec = ensure_secret(SITE, cameras=("c7",))
    finally:
        del os.environ["FREECAP_CONFIG_DIR"]
    from services.bus.session import BusConfig, open_session
    port = free_port()
    router = open_session(BusConfig(site=SITE, mode="router", hub=f"tcp/{host.ip}:{port}", secret=str(sec.path)))
    try:
        got: list = []
        sub = router.declare_subscriber(f"freecap/{SITE}/camera/*/keypoints", lambda s: got.append(str(s.key_expr)))
        d = tmp_path / "c7"
        export_secret(sec, d, ("camera-c7",))
        r = _client(host, endpoint=f"tcp/{host.ip}:{port}", user="camera-c7", secret=str(d),
                    puts=[(f"freecap/{SITE}/camera/c7/keypoints", "mine"), (f"freecap/{SITE}/camera/c8/keypoints", "x")])
        assert r["opened"]
        lk.wait_for(lambda: got, 5, what="c7's frames")
        assert set(got) == {f"freecap/{SITE}/camera/c7/keypoints"}
        sub.undeclare()
    finally:
        router.close()


@pytest.mark.slow
def test_shards_on_a_secured_bus(tmp_path):
    """``--fusers 2 --solvers 2`` with credentials on: each shard and the merger authenticate as their roles
    (fuser, solver) and the ACL lets their shard tokens and partial results through."""
    p, hub, url = _up(tmp_path, f"tcp/127.0.0.1:{free_port()}", "--secure", "--fusers", "2", "--solvers", "2")
    try:
        _results_at_gateway(url, tmp_path)

        def sharded():
            st = httpx.get(url + "/status", timeout=5).json()
            live = {x["name"]: x for x in st["services"] if x["alive"]}
            shards = [x for x in st["services"] if x["name"] in ("fuser", "solver") and x["alive"]]
            ok = (len(shards) == 4 and all(x["extra"].get("live_shards") == [0, 1] for x in shards)
                  and "merger" in live and live["merger"]["extra"].get("merged", 0) > 5)
            return st if ok else None
        st = lk.wait_for(sharded, 60, every=0.5, what="2 fuser and 2 solver shards seeing each other, merged results")
        assert set(_restarts(st).values()) == {0}, _restarts(st)
        # the children authenticated as their roles (the supervisor passed --user per child)
        sup = [x for x in st["services"] if x["name"] == "supervisor" and x["alive"]][0]
        argv = {n: c["argv"] for n, c in sup["extra"]["children"].items()}
        assert "fuser" in argv["fuser-1"] and argv["fuser-1"][argv["fuser-1"].index("--user") + 1] == "fuser"
        assert argv["merger"][argv["merger"].index("--user") + 1] == "solver"
    finally:
        _stop(p)
