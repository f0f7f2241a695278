"""VMC (Virtual Motion Capture protocol) output, the pure part: messages, person -> port slots, rate.

What travels is documented in ``docs/vmc.md``; the rig and the change of basis in
:mod:`freecap_core.humanoid`. Here messages are plain ``(address, args)`` tuples of Python
``str``/``float``/``int`` (OSC types ``s``/``f``/``i``); the service encodes them with python-osc
into one OSC bundle per person per frame and sends it over UDP.

Per person per sent frame, in this order::

    /VMC/Ext/Root/Pos  "root" p.x p.y p.z q.x q.y q.z q.w       the floor under the pelvis, identity
    /VMC/Ext/Bone/Pos  <HumanBodyBones name> p.xyz q.xyzw      24 bones, local to the parent bone
    /VMC/Ext/OK        1 3 0 1      loaded, calibration state (3 = calibrated), mode (0 = normal), tracking ok
    /VMC/Ext/T         <results time t, s>

A person who has left gets ``/VMC/Ext/OK 0 0 0 0`` and ``/VMC/Ext/T`` (the "not loaded" state:
receivers hide or release the avatar instead of freezing it).

Several people: each person gets a **slot** ``k`` and their stream goes to port ``base_port + k``
(one receiver, or one avatar, per port). Slots are handed out lowest-free-first when a person
first appears and kept while they are seen; a person unseen for ``leave_after_s`` (results time)
has left: their slot sends ``OK 0`` for ``linger_s`` more (a person seen again meanwhile gets the same slot back),
then is free for the next newcomer.
People beyond ``max_slots`` get no slot (counted in ``VmcPlanner.unslotted``).

Rate: at most ``rate_hz`` frames a second by the **results' timestamps** (never the wall clock),
latest-wins: the service drains the newest result and :class:`RateGate` decides from its ``t``
whether it is due. The gate keeps a grid of due times ``1 / rate_hz`` apart with a tolerance of a
tenth of an interval, so 10 Hz results through a 10 Hz gate all pass and 20 Hz results through a
15 Hz gate pass 3 in 4 (15 Hz on average).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ShapeError
from .frames import PoseResults
from .humanoid import DEFAULT_FLOOR_Z_M, UNITY_BONE_NAMES, HumanoidPose, humanoid_pose

#: VMC's customary port of a receiving application ("performer" -> "marionette").
DEFAULT_VMC_PORT = 39539

ROOT_POS = "/VMC/Ext/Root/Pos"
BONE_POS = "/VMC/Ext/Bone/Pos"
OK = "/VMC/Ext/OK"
TIME = "/VMC/Ext/T"
#: /VMC/Ext/OK arguments: loaded, calibration state (3 = calibrated), calibration mode (0 = normal), tracking (1 = ok).
OK_ON = (1, 3, 0, 1)
OK_OFF = (0, 0, 0, 0)

Message = tuple[str, tuple]


@dataclass(frozen=True)
class VmcConfig:
    """VMC output settings.

    base_port: slot k goes to ``base_port + k``; max_slots: people served at once; rate_hz: the
    receiver's rate (frames per second of results time; raise it if the avatar lags behind fast
    motion, lower it for a slow receiver); leave_after_s: unseen this long (results time) = left
    (raise it if avatars blink off during short occlusions); linger_s: how long a left person's
    slot keeps sending ``OK 0`` before reuse; floor_z_m: the floor's world z (Unity y = 0).
    """

    base_port: int = DEFAULT_VMC_PORT
    max_slots: int = 16
    rate_hz: float = 60.0
    leave_after_s: float = 0.5
    linger_s: float = 1.0
    floor_z_m: float = DEFAULT_FLOOR_Z_M

    def __post_init__(self):
        if not 1 <= self.base_port <= 65535 or not 1 <= self.base_port + self.max_slots - 1 <= 65535:
            raise ShapeError(f"base_port {self.base_port} + {self.max_slots} slots: ports must lie in 1-65535")
        if self.max_slots < 1:
            raise ShapeError(f"max_slots: must be >= 1, got {self.max_slots}")
        if not np.isfinite(self.rate_hz) or self.rate_hz <= 0:
            raise ShapeError(f"rate_hz: must be > 0 Hz, got {self.rate_hz!r}")
        if not (self.leave_after_s >= 0 and self.linger_s >= 0):
            raise ShapeError("leave_after_s and linger_s: must be >= 0 seconds")
        if not np.isfinite(self.floor_z_m):
            raise ShapeError(f"floor_z_m: must be finite, got {self.floor_z_m!r}")


def pose_messages(pose: HumanoidPose, t: float) -> list[Message]:
    """The VMC messages of one person's frame (root, 24 bones, OK on, time); see the module docstring."""
    root = np.concatenate([pose.root_pos_m, pose.root_quat_xyzw]).tolist()  # Python floats
    bones = np.concatenate([pose.local_pos_m, pose.local_quat_xyzw], axis=1).tolist()
    out: list[Message] = [(ROOT_POS, ("root", *root))]
    for name, b in zip(UNITY_BONE_NAMES, bones):
        out.append((BONE_POS, (name, *b)))
    out.append((OK, OK_ON))
    out.append((TIME, (float(t),)))
    return out


def off_messages(t: float) -> list[Message]:
    """The messages of a slot whose person has left: ``OK 0`` and the time."""
    return [(OK, OK_OFF), (TIME, (float(t),))]


class RateGate:
    """Admit frames at most ``rate_hz`` per second of their own timestamps (latest-wins upstream).

    ``admit(t)`` is True when ``t`` reaches the next due time (less a tenth of an interval); due
    times advance on a fixed grid so the average rate is ``rate_hz`` when results come faster. A
    result older than the last admitted one (a replay restarting) resets the grid.
    """

    def __init__(self, rate_hz: float):
        self.interval_s = 1.0 / float(rate_hz)
        self._due: float | None = None
        self._last: float | None = None

    @property
    def last_t(self) -> float | None:
        """The timestamp of the last admitted frame (None before the first)."""
        return self._last

    def admit(self, t: float) -> bool:
        t = float(t)
        if self._due is None or self._last is None or t < self._last:
            self._due, self._last = t + self.interval_s, t
            return True
        if t < self._due - 0.1 * self.interval_s:
            return False
        self._due = self._due + self.interval_s if t < self._due + self.interval_s else t + self.interval_s
        self._last = t
        return True


@dataclass
class _Slot:
    person_id: int
    last_seen_t: float
    left_t: float | None = None


@dataclass
class SlotTable:
    """Person -> slot (port ``base_port + slot``) assignment over results time; see the module docstring."""

    max_slots: int
    leave_after_s: float
    linger_s: float
    slots: dict[int, _Slot] = field(default_factory=dict)
    unslotted: int = 0

    def update(self, person_ids, t: float) -> tuple[dict[int, int], list[int]]:
        """Register the people seen at ``t``: ({person_id: slot} of those seen, [slots whose person has left]).

        A slot is in the second list from ``leave_after_s`` after its person was last seen until
        ``linger_s`` later; then it is free again.
        """
        seen = {int(p) for p in person_ids}
        by_person = {s.person_id: k for k, s in self.slots.items()}
        for k, s in list(self.slots.items()):
            s.last_seen_t = min(s.last_seen_t, t)  # time going backwards (a replay restarted) counts from now
            s.left_t = None if s.left_t is None else min(s.left_t, t)
            if s.person_id in seen:
                continue
            if s.left_t is None and t - s.last_seen_t >= self.leave_after_s:
                s.left_t = t
            if s.left_t is not None and t - s.left_t > self.linger_s:
                del self.slots[k]
                by_person.pop(s.person_id, None)
        live: dict[int, int] = {}
        for pid in sorted(seen):
            k = by_person.get(pid)  # a person back while their slot still lingers gets it back
            if k is None:
                free = [i for i in range(self.max_slots) if i not in self.slots]
                if not free:
                    self.unslotted += 1
                    continue
                k = free[0]
            self.slots[k] = _Slot(pid, t)
            live[pid] = k
        gone = sorted(k for k, s in self.slots.items() if s.left_t is not None)
        return live, gone


@dataclass(frozen=True)
class Outgoing:
    """One bundle to send: ``port`` (``base_port + slot``), the ``slot``, the ``person_id`` (None for an
    ``OK 0`` of a left person) and its ``messages``."""

    port: int
    slot: int
    person_id: int | None
    messages: list[Message]


class VmcPlanner:
    """Per results frame, the bundles to send: rate gate -> slots -> humanoid pose -> messages.

    ``plan(results)`` returns a list of :class:`Outgoing` (empty when the gate skips the frame);
    ``skipped`` counts frames the rate gate held back, ``unslotted`` people beyond ``max_slots``.
    """

    def __init__(self, config: VmcConfig | None = None):
        self.config = config or VmcConfig()
        self.gate = RateGate(self.config.rate_hz)
        self.table = SlotTable(self.config.max_slots, self.config.leave_after_s, self.config.linger_s)
        self.skipped = 0

    @property
    def unslotted(self) -> int:
        return self.table.unslotted

    def plan(self, results: PoseResults) -> list[Outgoing]:
        if not self.gate.admit(results.t):
            self.skipped += 1
            return []
        by_id = {p.person_id: p for p in results.persons}
        live, gone = self.table.update(list(by_id), results.t)
        base = self.config.base_port
        out = []
        order = sorted(live.items(), key=lambda kv: kv[1])
        if order:
            people = [by_id[pid] for pid, _ in order]
            poses = humanoid_pose(theta=np.stack([p.theta for p in people]), joints_m=np.stack([p.joints for p in people]),
                                  floor_z_m=self.config.floor_z_m)  # one vectorised call for everyone
            for k, (pid, slot) in enumerate(order):
                out.append(Outgoing(base + slot, slot, int(pid), pose_messages(poses[k], results.t)))
        for slot in gone:
            out.append(Outgoing(base + slot, slot, None, off_messages(results.t)))
        return out

    def all_off(self) -> list[Outgoing]:
        """``OK 0`` for every slot in use, and forget them (the results stopped: no avatar stays frozen)."""
        t = self.gate.last_t if self.gate.last_t is not None else 0.0
        out = [Outgoing(self.config.base_port + k, k, None, off_messages(t)) for k in sorted(self.table.slots)]
        self.table.slots.clear()
        return out

    def slot_map(self) -> dict[int, int]:
        """{person_id: port} of the people currently holding a slot (for status pages)."""
        return {s.person_id: self.config.base_port + k for k, s in self.table.slots.items() if s.left_t is None}


__all__ = [
    "DEFAULT_VMC_PORT", "ROOT_POS", "BONE_POS", "OK", "TIME", "OK_ON", "OK_OFF", "VmcConfig", "pose_messages",
    "off_messages", "RateGate", "SlotTable", "Outgoing", "VmcPlanner",
]
