"""vmc-out's encoding (python-osc, byte for byte its bundle builder's) and its destination parsing."""

from __future__ import annotations

import numpy as np
import pytest
from pythonosc.osc_bundle import OscBundle
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

from freecap_core.frames import PersonResult, PoseResults
from freecap_core.kinematics import forward_kinematics, heading_orientation
from freecap_core.skeleton import template_offsets
from freecap_core.vmc import VmcPlanner
from services.outputs.vmc_out import encode_bundle, parse_destination


def _frame():
    theta = np.zeros((24, 3))
    theta[0] = heading_orientation(0.4)
    j = forward_kinematics(theta, np.array([1.0, 2.0, -0.9]), template_offsets(1.7))
    return PoseResults(3.25, 1, (PersonResult(5, j, theta, j[0], 1.7, np.ones(23)),))


def test_bundle_is_python_osc_bundle_builder_output():
    msgs = VmcPlanner().plan(_frame())[0].messages
    ref = OscBundleBuilder(IMMEDIATELY)
    for address, args in msgs:
        m = OscMessageBuilder(address=address)
        for a in args:
            m.add_arg(a)
        ref.add_content(m.build())
    data = encode_bundle(msgs)
    assert data == ref.build().dgram
    parsed = list(OscBundle(data))
    assert [m.address for m in parsed] == [a for a, _ in msgs]
    assert parsed[1].params[0] == "Hips" and parsed[-2].params == [1, 3, 0, 1] and parsed[-1].params == [3.25]
    np.testing.assert_allclose(parsed[1].params[1:], msgs[1][1][1:], rtol=1e-6, atol=1e-7)  # float32


def test_parse_destination():
    assert parse_destination("10.1.2.3:39540") == ("10.1.2.3", 39540)
    assert parse_destination("39539") == ("127.0.0.1", 39539)
    assert parse_destination("[::1]:4000") == ("::1", 4000)
    with pytest.raises(ValueError):
        parse_destination("host:port")


def test_up_adds_the_output_services():
    from services.bus.session import BusConfig
    from services.cli import build_parser
    from services.commands.up import vmc_argv
    from services.supervisor import system_specs

    a = build_parser().parse_args(["up", "--vmc", "127.0.0.1:40000", "--vmc-rate", "30", "--floor-z", "-2.1",
                                   "--rerun", "save", "x.rrd"])
    specs, _ = system_specs(BusConfig(hub="tcp/127.0.0.1:7999"), epoch=1.0, vmc=a.vmc, vmc_args=vmc_argv(a),
                            rerun=" ".join(a.rerun))
    by = {s.name: list(s.argv) for s in specs}
    assert by["vmc-out"][0] == "vmc-out" and by["vmc-out"][-6:] == ["--to", "127.0.0.1:40000", "--rate-hz", "30.0",
                                                                   "--floor-z", "-2.1"]
    assert by["rerun-out"][-2:] == ["--sink", "save x.rrd"]
    run = build_parser().parse_args(["run", "vmc-out", "--to", "127.0.0.1:40000"])
    assert run.to == "127.0.0.1:40000" and run.rate_hz == 60.0


def test_service_counts_bad_frames_and_sends_good_ones():
    """The service's handle() alone (no bus): garbage is counted as bad, a result becomes one UDP bundle."""
    import socket
    import time

    from services.bus import keys, schema
    from services.bus.inbox import Item
    from services.bus.session import BusConfig
    from services.outputs.vmc_out import VmcOutService

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5)
    port = rx.getsockname()[1]
    from freecap_core.vmc import VmcConfig

    svc = VmcOutService(BusConfig(), host="127.0.0.1", config=VmcConfig(base_port=port, max_slots=1))
    key = keys.smpl_results("default")
    svc.handle(Item("results", key, b"\x93not a frame", time.time()))
    assert svc.counters.get("bad", "results") == 1
    svc.handle(Item("results", key, schema.encode(_frame()), time.time()))
    data = rx.recv(65536)
    assert [m.address for m in OscBundle(data)][-1] == "/VMC/Ext/T"
    st = svc.status_extra()
    assert st["bundles"] == 1 and st["frames_sent"] == 1 and st["ports"] == {"5": port}
    svc.sock.close()
    rx.close()
