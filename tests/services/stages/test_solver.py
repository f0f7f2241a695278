"""solver service in-process over real Zenoh: bounded FIFO with counted drops; the real SmplSolver end to end."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
import livekit as lk  # noqa: E402

from freecap_core.frames import FusedPersons  # noqa: E402
from freecap_core.skeleton import bone_lengths  # noqa: E402
from services.bus import keys, schema  # noqa: E402
from services.bus.session import BusConfig  # noqa: E402
from services.stages.solver import SolverService  # noqa: E402


class SlowSolver(lk.DoubleSolver):
    """Test double that takes 0.15 s per frame, to overflow the service's queue."""

    def process(self, fused):
        time.sleep(0.15)
        return super().process(fused)


def _run(svc):
    th = threading.Thread(target=svc.run, kwargs={"install_signals": False}, daemon=True)
    th.start()
    lk.wait_for(lambda: svc.session is not None and svc._subs, 20, what="service up")
    time.sleep(0.3)
    return th


def _fused(J, t, seq):
    n = len(J)
    return FusedPersons(t, seq, np.arange(n) + 1, J, np.ones((n, 24)), bone_lengths(J), tuple(("lidar0",) for _ in J))


def test_a_slow_solver_drops_the_oldest_waiting_frames_and_counts_them():
    rng = np.random.default_rng(0)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    svc = SolverService(BusConfig(hub=hub), queue=2, factory=SlowSolver)
    th = _run(svc)
    try:
        out = lk.Collector(s, keys.smpl_results("default"))
        for seq in range(10):
            s.put(keys.fused_joints("default"), schema.encode(_fused(rng.normal(size=(2, 24, 3)), 0.1 * seq, seq)))
        lk.wait_for(lambda: out.frames() and out.frames()[-1].seq == 9, 10, what="the newest frame solved")
        time.sleep(0.4)
        seqs = [f.seq for f in out.frames()]
        assert seqs == sorted(seqs) and seqs[-1] == 9 and len(seqs) <= 5  # 10 in 0.0x s, 0.15 s each, queue 2
        c = svc.counters.snapshot()
        assert c["in"]["fused"] == 10 and c["dropped"]["fused"] == 10 - len(seqs) and c["out"]["results"] == len(seqs)
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_real_solver_fits_the_fused_joints_of_a_synthetic_person():
    from freecap_core.synthetic import build_scene

    scene = build_scene("single_walker", seed=1, seconds=1.0)
    J = scene.ground_truth.joints  # (T, 1, 24, 3) metres, world
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    svc = SolverService(BusConfig(hub=hub), queue=32)  # the real freecap_core.smpl_solver; room for every frame
    th = _run(svc)
    try:
        out = lk.Collector(s, keys.smpl_results("default"))
        for k in range(len(J)):
            s.put(keys.fused_joints("default"), schema.encode(_fused(J[k], float(scene.lidar_t[k]), k)))
        lk.wait_for(lambda: len(out) == len(J), 60, what="every frame solved")
        err = np.array([np.linalg.norm(f.persons[0].joints - J[f.seq][0], axis=-1).mean() for f in out.frames()])
        # exact (noise-free) joints of the FreeCap template: the IK fit is within 3 cm mean per joint
        assert err.max() < 0.03, err
        assert all(f.persons[0].person_id == 1 for f in out.frames())
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_solver_with_an_smpl_model_publishes_betas_and_shape_model_smpl(tmp_path):
    from tiny_smpl import write_tiny_model

    from freecap_core.smpl_model import load_smpl_model
    from services.stages.solver import default_solver_factory

    rng = np.random.default_rng(42)
    path = write_tiny_model(tmp_path / "tiny_smpl.npz", seed=42)
    m = load_smpl_model(path)
    beta = rng.normal(0, 1, 10)
    _, J = m.forward(rng.normal(0, 0.2, (3, 24, 3)), np.c_[rng.uniform(2, 6, (3, 2)), np.zeros(3)], beta)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    svc = SolverService(BusConfig(hub=hub), queue=8, factory=lambda: default_solver_factory(str(path)))
    th = _run(svc)
    try:
        out = lk.Collector(s, keys.smpl_results("default"))
        for k in range(3):
            s.put(keys.fused_joints("default"), schema.encode(_fused(J[k:k + 1], 0.05 * k, k)))
        lk.wait_for(lambda: len(out) == 3, 20, what="every frame solved")
        for f in out.frames():
            assert f.shape_model == "smpl" and f.persons[0].betas is not None and f.persons[0].betas.shape == (10,)
            # the fitted shape reproduces the person's bones: the model's rest skeleton at the published betas
            got = np.linalg.norm(m.offsets(f.persons[0].betas)[1:], axis=-1)
            want = bone_lengths(J[f.seq])
            # fit_betas with the default Tikhonov weight on a random model: worst bone 0.4-1.5 mm over seeds 40-47
            assert np.abs(got - want).max() < 0.005, np.abs(got - want).max()
        assert svc.status_extra()["shape_model"] == "smpl"
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_solver_refuses_to_start_with_a_missing_or_corrupt_model(tmp_path, monkeypatch, caplog):
    import argparse

    from services.stages.solver import EXIT_BAD_MODEL, add_arguments, main

    bad = tmp_path / "corrupt.pkl"
    bad.write_bytes(b"\x80\x04garbage")
    monkeypatch.setenv("FREECAP_SMPL_MODEL", str(tmp_path / "missing.npz"))
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert p.parse_args([]).smpl_model == str(tmp_path / "missing.npz")  # the environment gives the default
    with caplog.at_level("ERROR", logger="freecap.solver"):
        assert main(p.parse_args([])) == EXIT_BAD_MODEL  # the missing file from the environment: no fallback
        assert main(p.parse_args(["--smpl-model", str(bad)])) == EXIT_BAD_MODEL
    assert "missing.npz" in caplog.text and "corrupt.pkl" in caplog.text and "not found" in caplog.text
