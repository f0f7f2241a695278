"""services.supervisor: children as real processes, SIGKILL -> restart with back-off, visible on the bus."""

from __future__ import annotations

import os
import signal
import sys
import threading
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import livekit as lk  # noqa: E402

from services.bus import keys  # noqa: E402
from services.bus.service import decode_status  # noqa: E402
from services.bus.session import BusConfig  # noqa: E402
from services.supervisor import (  # noqa: E402
    EXIT_CONFIG_ERROR,
    ChildSpec,
    Supervisor,
    SupervisorConfig,
    system_specs,  # noqa: E402
)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead too
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def test_crashed_child_is_restarted_and_the_crash_is_visible():
    hub = lk.hub_endpoint()
    bus = BusConfig(hub=hub)
    solver = ChildSpec("solver", ("solver", "--hub", hub), module=("tests.services.livekit",))
    lines: list[str] = []
    sup = Supervisor([solver], bus, SupervisorConfig(backoff_s=0.2, progress_s=0.5), progress=lines.append)
    th = threading.Thread(target=sup.run, kwargs={"install_signals": False}, daemon=True)
    th.start()
    try:
        lk.wait_for(lambda: sup.session is not None, 20, what="supervisor bus")
        watcher = lk.open_hub_session(hub)  # joins the supervisor's hub
        statuses: list = []
        sub = watcher.declare_subscriber(keys.status("default", "supervisor"),
                                         lambda s: statuses.append(decode_status(s.payload.to_bytes())))
        lk.wait_for(lambda: lk.latest_status(watcher, "default", "solver", timeout=20), 30, what="solver up")
        pid1 = sup.pid_of("solver")
        os.kill(pid1, signal.SIGKILL)
        lk.wait_for(lambda: sup.pid_of("solver") not in (None, pid1), 15, what="restart")
        pid2 = sup.pid_of("solver")
        st = lk.wait_for(lambda: [x for x in statuses if x["children"]["solver"]["restarts"] == 1], 10,
                         what="the restart in the supervisor status")[-1]
        child = st["children"]["solver"]
        assert child["last_exit"]["code"] == -signal.SIGKILL and child["pid"] == pid2
        assert any("people tracked" in ln for ln in lines)
        sub.undeclare()
        watcher.close()
    finally:
        sup.stop()
        th.join(30)
    assert not th.is_alive()
    assert not _pid_alive(pid2)  # clean shutdown stopped the child


def test_system_specs_share_one_epoch_and_shard_the_matchers():
    specs, epoch = system_specs(BusConfig(hub="tcp/127.0.0.1:7999"), scene="mixed5", matchers=3, port=8123,
                                epoch=1234.5)
    names = [s.name for s in specs]
    assert names == ["lidar-ingest", "camera-ingest", "matcher-0", "matcher-1", "matcher-2", "fuser", "solver",
                     "gateway"]
    for s in specs[:2]:
        assert s.argv[s.argv.index("--epoch") + 1] == "1234.5" and "--loop" in s.argv
    assert [s.argv[s.argv.index("--shard") + 1] for s in specs[2:5]] == ["0/3", "1/3", "2/3"]
    assert all(s.argv[s.argv.index("--hub") + 1] == "tcp/127.0.0.1:7999" for s in specs)
    assert specs[-1].argv[-2:] == ("--port", "8123")


def test_system_specs_shard_the_fusers_and_solvers_with_a_merger():
    specs, _ = system_specs(BusConfig(hub="tcp/127.0.0.1:7999"), fusers=2, solvers=3, epoch=1.0)
    by = {s.name: s.argv for s in specs}
    assert [n for n in by if n.startswith(("fuser", "solver", "merger"))] == [
        "fuser-0", "fuser-1", "solver-0", "solver-1", "solver-2", "merger"]
    assert by["fuser-1"][by["fuser-1"].index("--shard") + 1] == "1/2"
    assert by["solver-2"][by["solver-2"].index("--shard") + 1] == "2/3"
    assert all("--to-merger" in by[f"solver-{i}"] for i in range(3))
    one, _ = system_specs(BusConfig(hub="tcp/127.0.0.1:7999"), epoch=1.0)  # the default: no shards, no merger
    assert not any("--shard" in s.argv or s.name == "merger" for s in one if s.name in ("fuser", "solver", "merger"))


def test_a_child_with_a_configuration_error_is_not_restarted_and_stops_the_system(tmp_path):
    """A solver given an unreadable SMPL model exits with code 2; restarting it would fail the same way,
    so the supervisor marks it failed, stops the other children and returns that code (not a loop)."""
    hub = lk.hub_endpoint()
    bad = tmp_path / "smpl.npz"
    bad.write_bytes(b"not a model")
    solver = ChildSpec("solver", ("solver", "--hub", hub, "--smpl-model", str(bad)))
    other = ChildSpec("fuser", ("fuser", "--hub", hub))
    lines: list[str] = []
    sup = Supervisor([solver, other], BusConfig(hub=hub), SupervisorConfig(backoff_s=0.2, progress_s=0.5),
                     progress=lines.append)
    result: list[int] = []
    th = threading.Thread(target=lambda: result.append(sup.run(install_signals=False)), daemon=True)
    th.start()
    th.join(60)
    assert not th.is_alive(), "the supervisor kept running after a configuration error"
    assert result == [EXIT_CONFIG_ERROR]
    st = sup.child_status()
    assert st["solver"]["state"] == "failed" and st["solver"]["restarts"] == 0
    assert st["solver"]["last_exit"]["code"] == EXIT_CONFIG_ERROR
    assert st["fuser"]["state"] == "stopped" and not _pid_alive(st["fuser"]["pid"])
