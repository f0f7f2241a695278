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
