"""services.bus.secrets / acl and `freecap secrets`: owner-only files, stable across calls, the shipped router
config is what `freecap secrets router-config` writes and the installed Zenoh accepts it."""

from __future__ import annotations

import json
import stat
from pathlib import Path

from services.bus.secrets import ROLES, ensure_secret, export_secret, load_secret
from services.bus.session import BusConfig, free_port, open_session
from services.cli import main
from services.commands.secrets import router_config_text

ROOT = Path(__file__).resolve().parents[3]


def _json5_body(text: str) -> dict:
    return json.loads("\n".join(ln for ln in text.splitlines() if not ln.startswith("//")))


def test_secret_is_owner_only_and_stable(tmp_path, monkeypatch):
    monkeypatch.setenv("FREECAP_CONFIG_DIR", str(tmp_path / "cfg"))
    a = ensure_secret("s1")
    assert a.path == tmp_path / "cfg" / "sites" / "s1"
    assert stat.S_IMODE(a.path.stat().st_mode) == 0o700
    assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in a.path.iterdir())
    assert set(ROLES) <= set(a.passwords) and a.tokens["gateway"] and a.tokens["phone"]
    b = ensure_secret("s1", cameras=("door",))  # adds a role, keeps everything else
    assert b.passwords["camera-door"] and {k: b.passwords[k] for k in a.passwords} == a.passwords
    assert b.tokens == a.tokens and Path(b.ca).read_bytes() == Path(a.ca).read_bytes()
    out = export_secret(b, tmp_path / "export", ("camera-door",))
    assert sorted(p.name for p in out.iterdir()) == ["ca.pem", "tokens.json", "users.txt"]
    assert load_secret("s1", out).passwords == {"camera-door": b.passwords["camera-door"]}
    gw = export_secret(b, tmp_path / "gw", ("gateway",))
    again = ensure_secret("s1", gw)  # on another host: only loaded, never re-made (no new CA)
    assert again.tokens == {"gateway": a.tokens["gateway"]} and Path(again.ca).read_bytes() == Path(a.ca).read_bytes()
    assert sorted(p.name for p in gw.iterdir()) == ["ca.pem", "tokens.json", "users.txt"]


def test_shipped_router_config_matches_and_zenoh_accepts_it(tmp_path):
    shipped = (ROOT / "deploy" / "zenoh-router.json5").read_text()
    assert shipped == router_config_text("default", ["tls/0.0.0.0:7447"], "/etc/freecap/secret")
    sec = ensure_secret("default", tmp_path / "secret")
    conf = _json5_body(shipped.replace("/etc/freecap/secret", str(sec.path)))
    port = free_port()
    conf["listen"]["endpoints"] = [f"tls/127.0.0.1:{port}"]
    import zenoh

    with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))):
        c = open_session(BusConfig(mode="client", connect=(f"tls/127.0.0.1:{port}",), user="solver",
                                   secret=str(sec.path), open_timeout_s=0.0))
        c.close()


def test_secrets_command(tmp_path, capsys):
    d = tmp_path / "sec"
    assert main(["secrets", "--secret", str(d), "init", "--camera", "c1"]) == 0
    assert main(["secrets", "--secret", str(d), "token", "gateway"]) == 0
    assert capsys.readouterr().out.strip().splitlines()[-1] == load_secret("default", d).tokens["gateway"]
    assert main(["secrets", "--secret", str(d), "export", str(tmp_path / "x"), "--role", "lidar"]) == 0
    assert main(["secrets", "--secret", str(d), "router-config", str(tmp_path / "r.json5")]) == 0
    conf = _json5_body((tmp_path / "r.json5").read_text())
    assert conf["access_control"]["enabled"] and conf["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(d / "users.txt")
