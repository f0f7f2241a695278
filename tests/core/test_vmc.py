"""VMC messages, person -> port slots and the results-time rate gate."""

from __future__ import annotations

import numpy as np
import pytest

from freecap_core.errors import ShapeError
from freecap_core.frames import PersonResult, PoseResults
from freecap_core.humanoid import UNITY_BONE_NAMES, HumanoidPose, rebuild_world_joints
from freecap_core.kinematics import forward_kinematics, heading_orientation
from freecap_core.skeleton import template_offsets
from freecap_core.vmc import (
    BONE_POS,
    OK,
    OK_OFF,
    OK_ON,
    ROOT_POS,
    TIME,
    RateGate,
    SlotTable,
    VmcConfig,
    VmcPlanner,
)


def person(pid, rng, x=0.0):
    theta = rng.normal(0, 0.3, (24, 3))
    theta[0] = heading_orientation(rng.uniform(-3, 3))
    j = forward_kinematics(theta, np.array([x, 1.0, -0.9]), template_offsets(1.7))
    return PersonResult(pid, j, theta, j[0], 1.7, np.ones(23))


def pose_from_messages(msgs) -> HumanoidPose:
    """What a receiver keeps of one bundle (by address and bone name)."""
    root = next(a for addr, a in msgs if addr == ROOT_POS)
    bones = {a[0]: a[1:] for addr, a in msgs if addr == BONE_POS}
    lp = np.array([bones[n][:3] for n in UNITY_BONE_NAMES])
    lq = np.array([bones[n][3:] for n in UNITY_BONE_NAMES])
    return HumanoidPose(np.array(root[1:4]), np.array(root[4:8]), lp, lq)


def test_messages_of_a_frame_rebuild_the_joints():
    rng = np.random.default_rng(0)
    res = PoseResults(12.5, 3, (person(4, rng),))
    out = VmcPlanner(VmcConfig(base_port=40000, floor_z_m=-1.8)).plan(res)
    assert len(out) == 1 and out[0].port == 40000 and out[0].person_id == 4
    msgs = out[0].messages
    assert [m[0] for m in msgs] == [ROOT_POS] + [BONE_POS] * 24 + [OK, TIME]
    assert msgs[0][1][0] == "root" and msgs[-2][1] == OK_ON and msgs[-1][1] == (12.5,)
    assert all(isinstance(v, float) for _, a in msgs[:25] for v in a[1:])
    np.testing.assert_allclose(rebuild_world_joints(pose_from_messages(msgs), -1.8), res.persons[0].joints,
                               atol=1e-9)


def test_slots_ports_leaving_and_reuse():
    t = SlotTable(max_slots=2, leave_after_s=0.5, linger_s=1.0)
    assert t.update([7, 3], 0.0) == ({3: 0, 7: 1}, [])
    assert t.update([7], 0.3) == ({7: 1}, [])  # 3 unseen for 0.3 s: still theirs, nothing sent for them
    assert t.update([7], 0.6) == ({7: 1}, [0])  # 3 has left: slot 0 sends OK 0 ...
    assert t.update([7, 9], 1.0) == ({7: 1}, [0])  # ... and is not reused while it lingers; 9 gets no slot
    assert t.unslotted == 1
    assert t.update([7, 9], 1.7) == ({7: 1, 9: 0}, [])  # linger over: slot 0 reused by 9
    # a person who comes back while their slot lingers gets it back
    t.update([9], 2.3)
    assert t.update([9], 2.4) == ({9: 0}, [1])
    assert t.update([7, 9], 2.5) == ({7: 1, 9: 0}, [])


def test_planner_sends_ok_off_for_people_who_left():
    rng = np.random.default_rng(1)
    a, b = person(1, rng, 0.0), person(2, rng, 2.0)
    pl = VmcPlanner(VmcConfig(base_port=41000, rate_hz=10, leave_after_s=0.25, linger_s=0.35))
    ports = []
    for k in range(12):
        people = (a, b) if k < 4 else (a,)
        out = pl.plan(PoseResults(k * 0.1, k, people))
        ports.append({(o.port, o.person_id, o.messages[0][1] if o.person_id is None else "pose") for o in out})
    assert ports[0] == {(41000, 1, "pose"), (41001, 2, "pose")}
    assert ports[5] == {(41000, 1, "pose")}  # 2 unseen for 0.2 s: nothing on 41001
    assert (41001, None, OK_OFF) in ports[6]  # unseen 0.3 s >= 0.25: OK 0 on their port
    assert ports[9] == {(41000, 1, "pose"), (41001, None, OK_OFF)}
    assert ports[10] == {(41000, 1, "pose")}  # linger over: the slot is free and silent
    assert pl.slot_map() == {1: 41000}


def test_rate_gate_counts_results_time():
    g = RateGate(10.0)
    assert all(g.admit(k * 0.1) for k in range(50))  # 10 Hz through 10 Hz: every frame
    g = RateGate(15.0)
    n = sum(g.admit(k * 0.05) for k in range(400))  # 20 Hz through 15 Hz over 20 s
    assert n == pytest.approx(300, abs=2)
    g = RateGate(5.0)
    jitter = np.random.default_rng(2).uniform(-0.004, 0.004, 200)
    n = sum(g.admit(k * 0.1 + jitter[k]) for k in range(200))  # jittered 10 Hz through 5 Hz
    assert n == pytest.approx(100, abs=2)
    assert g.admit(0.0)  # time went back (a replay restarted): admitted, grid reset
    assert not g.admit(0.05)


def test_planner_skips_frames_by_timestamp_not_wall_clock():
    rng = np.random.default_rng(3)
    pl = VmcPlanner(VmcConfig(rate_hz=10))
    p = person(1, rng)
    sent = [bool(pl.plan(PoseResults(k * 0.025, k, (p,)))) for k in range(40)]  # 40 Hz results, instantly
    assert sum(sent) == 10 and pl.skipped == 30
    assert sent[:5] == [True, False, False, False, True]


def test_config_is_checked():
    with pytest.raises(ShapeError):
        VmcConfig(base_port=65535, max_slots=2)
    with pytest.raises(ShapeError):
        VmcConfig(rate_hz=0)
