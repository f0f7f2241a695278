"""SMPL meshes at the gateway (``services/gateway/mesh.py``) with a tiny random SMPL-layout model.

SMPL itself is licensed and never used in tests: ``tiny_smpl.write_tiny_model`` builds a model with
SMPL's layout (V vertices, 24 joints, 207 pose features, SMPL's kintree_table, faces 'f'). The real
SmplSolver fits it, the gateway (TestClient on a real Zenoh session) serves the mesh, and the
mesh must equal the model's own forward pass of the published result.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
import livekit as lk  # noqa: E402
from tiny_smpl import write_tiny_model  # noqa: E402

from freecap_core.errors import ModelError  # noqa: E402
from freecap_core.frames import FusedPersons, PersonResult, PoseResults  # noqa: E402
from freecap_core.skeleton import bone_lengths  # noqa: E402
from freecap_core.smpl_model import load_smpl_model  # noqa: E402
from freecap_core.smpl_solver import SmplSolver, SolverConfig  # noqa: E402
from services.bus import keys, schema  # noqa: E402
from services.bus.session import BusConfig  # noqa: E402
from services.gateway.app import GatewayConfig, create_app  # noqa: E402
from services.gateway.mesh import unpack_array  # noqa: E402


def solved_results(model_path, rng, ids=(3, 8), t=5.0, seq=50) -> PoseResults:
    """Results of the real SmplSolver (with the model) on the joints of random poses of the model."""
    m = load_smpl_model(model_path)
    n = len(ids)
    theta = rng.normal(0, 0.2, (n, 24, 3))
    trans = np.c_[rng.uniform(2, 6, (n, 2)), np.zeros(n)]
    betas = rng.normal(0, 1, (n, 10))
    _, J = m.forward(theta, trans, betas)
    fused = FusedPersons(t, seq, np.array(ids), J, np.ones((n, 24)), bone_lengths(J), tuple(("lidar0",) for _ in ids))
    return SmplSolver(SolverConfig(smpl_model_path=str(model_path))).process(fused)


def _app(hub, model_path=None):
    return create_app(GatewayConfig(bus=BusConfig(hub=hub), smpl_model_path=None if model_path is None else str(model_path)))


def test_mesh_endpoint_returns_the_models_forward_pass_of_the_latest_result(tmp_path):
    rng = np.random.default_rng(40)
    path = write_tiny_model(tmp_path / "tiny_smpl.npz", seed=40)
    model = load_smpl_model(path)
    res = solved_results(path, rng)
    assert res.shape_model == "smpl" and all(p.betas is not None and p.betas.shape == (10,) for p in res.persons)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    try:
        with TestClient(_app(hub, path), base_url="http://127.0.0.1") as client:
            cfg = client.get("/viewer/config").json()
            assert cfg["mesh"] is True and cfg["mesh_vertices"] == model.num_vertices and cfg["mesh_faces"] == len(model.faces)
            assert client.get("/status").json()["gateway"]["mesh"]["loaded"] is True
            time.sleep(0.3)
            s.put(keys.smpl_results("default"), schema.encode(res))
            lk.wait_for(lambda: client.get("/poses/latest").json()["seq"] == 50, 5, what="results at the gateway")
            for p in res.persons:
                want, _ = model.forward(p.theta, p.trans, p.betas)  # (V, 3) metres, world
                r = client.get(f"/persons/{p.person_id}/mesh")
                assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
                header, v = unpack_array(r.content)
                assert header["id"] == p.person_id and header["t"] == res.t and v.dtype == np.dtype("<f4")
                # the gateway runs the same float64 forward pass and casts to float32: equal to float32 rounding
                np.testing.assert_allclose(v, want.astype(np.float32), rtol=0, atol=1e-6)
                assert np.abs(want).max() < 50  # sanity: metres, not garbage
                j = client.get(f"/persons/{p.person_id}/mesh", params={"format": "json"}).json()
                np.testing.assert_allclose(np.array(j["vertices"]), want, atol=1e-6)
            fr = client.get("/mesh/faces")
            assert fr.status_code == 200
            hf, f = unpack_array(fr.content)
            np.testing.assert_array_equal(f, model.faces)
            assert hf["vertices"] == model.num_vertices
            # a person never seen: 404 naming the way to list ids
            r = client.get("/persons/999/mesh")
            assert r.status_code == 404 and "GET /persons" in r.json()["detail"]
    finally:
        s.close()


def test_without_a_model_mesh_routes_say_how_to_load_one_and_results_without_betas_are_409(tmp_path):
    rng = np.random.default_rng(41)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    try:
        with TestClient(_app(hub), base_url="http://127.0.0.1") as client:
            assert client.get("/viewer/config").json()["mesh"] is False
            for url in ("/persons/3/mesh", "/mesh/faces"):
                r = client.get(url)
                assert r.status_code == 404 and "--smpl-model" in r.json()["detail"], r.text
        path = write_tiny_model(tmp_path / "m.npz", seed=41)
        with TestClient(_app(hub, path), base_url="http://127.0.0.1") as client:
            time.sleep(0.3)
            p = PersonResult(4, rng.normal(size=(24, 3)), rng.normal(0, 0.2, (24, 3)), rng.normal(size=3), 1.7,
                             np.ones(23), None, ("lidar0",), 0.01)  # a template-only solver: no betas
            s.put(keys.smpl_results("default"), schema.encode(PoseResults(1.0, 1, (p,))))
            lk.wait_for(lambda: client.get("/poses/latest").json()["seq"] == 1, 5, what="results at the gateway")
            r = client.get("/persons/4/mesh")
            assert r.status_code == 409 and "--smpl-model" in r.json()["detail"]
    finally:
        s.close()


def test_gateway_refuses_to_start_with_a_missing_or_corrupt_model(tmp_path, caplog):
    from services.gateway.app import EXIT_BAD_MODEL, add_arguments, main

    with pytest.raises(ModelError, match="not found"):
        create_app(GatewayConfig(smpl_model_path=str(tmp_path / "nope.npz")))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ModelError, match="cannot read"):
        create_app(GatewayConfig(smpl_model_path=str(bad)))
    p = argparse.ArgumentParser()
    add_arguments(p)
    with caplog.at_level("ERROR", logger="freecap.gateway"):
        assert main(p.parse_args(["--smpl-model", str(bad)])) == EXIT_BAD_MODEL  # before uvicorn starts
    assert "bad.npz" in caplog.text


def test_smpl_model_default_comes_from_the_environment(tmp_path, monkeypatch):
    from services.gateway.app import add_arguments

    monkeypatch.setenv("FREECAP_SMPL_MODEL", str(tmp_path / "x.npz"))
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert p.parse_args([]).smpl_model == str(tmp_path / "x.npz")
    monkeypatch.delenv("FREECAP_SMPL_MODEL")
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert p.parse_args([]).smpl_model is None
