"""``freecap run vmc-out``: the results as VMC (OSC over UDP) to Unity, Unreal, Blender, VSeeFace ...

Subscribes ``keys.smpl_results`` into a latest-wins lane (a slow sender skips to the newest result,
counted as dropped), and per result: decode -> :class:`freecap_core.vmc.VmcPlanner` (rate gate on
the results' timestamps, person -> slot, humanoid pose, messages) -> python-osc bundle -> UDP to
``HOST:PORT + slot``. One bundle per person per sent frame; people who left get ``/VMC/Ext/OK 0``.
A bad frame is counted and logged, never fatal; a send that fails (no route, buffer full) is
counted in ``send_errors``. If no result comes for ``--stale-s`` seconds of wall time every slot
gets ``OK 0`` (the avatars are released, not frozen, when the solver stops).

Status (``freecap/<site>/status/vmc-out/<instance>``, like every service): ``host``, ``ports``
({person id: port}), ``bundles``, ``frames_sent``, ``frames_skipped`` (rate gate), ``unslotted``,
``send_errors``; ``latency`` is result received -> last bundle of the frame sent. What is sent, the
rig and the port map: ``docs/vmc.md``.
"""

from __future__ import annotations

import argparse
import socket
import time

from freecap_core.frames import PoseResults
from freecap_core.vmc import DEFAULT_VMC_PORT, Message, Outgoing, VmcConfig, VmcPlanner

from ..bus import keys
from ..bus.inbox import Item
from ..bus.service import Service
from ..bus.session import BusConfig, add_bus_arguments, bus_config_from_args

_OSC_TYPE = {str: "s", float: "f", int: "i"}


def encode_bundle(messages: list[Message]) -> bytes:
    """One OSC bundle (time tag "immediately") of ``messages``, encoded by python-osc: str -> s, float -> f, int -> i.

    Each message is python-osc's ``OscMessageBuilder``; the bundle is joined with python-osc's own
    ``write_date``/``write_int``, exactly what its ``OscBundleBuilder.build`` writes (tested byte for byte)
    without the parse of the finished bundle that ``build`` adds (a third of the encoding time).
    """
    from pythonosc.osc_bundle_builder import IMMEDIATELY
    from pythonosc.osc_message_builder import OscMessageBuilder
    from pythonosc.parsing import osc_types

    parts = [b"#bundle\x00", osc_types.write_date(IMMEDIATELY)]
    for address, args in messages:
        msg = OscMessageBuilder(address=address)
        for a in args:
            msg.add_arg(a, _OSC_TYPE[type(a)])
        dgram = msg.build().dgram
        parts += [osc_types.write_int(len(dgram)), dgram]
    return b"".join(parts)


def parse_destination(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (or ``PORT``, host 127.0.0.1; ``[v6]:PORT``) -> (host, port)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = "127.0.0.1", text
    host = host.strip("[]") or "127.0.0.1"
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"VMC destination {text!r}: write HOST:PORT (port 1-65535)")
    return host, int(port)


class VmcOutService(Service):
    name = "vmc-out"

    def __init__(self, bus: BusConfig, *, host: str = "127.0.0.1", config: VmcConfig | None = None,
                 stale_s: float = 2.0):
        super().__init__(bus)
        self.host = host
        self.planner = VmcPlanner(config)
        self.stale_s = float(stale_s)
        info = socket.getaddrinfo(host, self.planner.config.base_port, type=socket.SOCK_DGRAM)[0]
        self._family = info[0]
        self.sock = socket.socket(self._family, socket.SOCK_DGRAM)
        self.bundles = 0
        self.frames_sent = 0
        self.send_errors = 0
        self._last_wall: float | None = None

    def setup(self) -> None:
        self.lane("results", policy="latest", maxlen=1, priority=0)
        self.subscribe(keys.smpl_results(self.site), "results")

    def _send(self, out: list[Outgoing]) -> None:
        for o in out:
            try:
                self.sock.sendto(encode_bundle(o.messages), (self.host, o.port))
                self.bundles += 1
            except OSError as exc:
                self.send_errors += 1
                self.rlog.warning("send", "vmc-out: send to %s:%d failed: %s", self.host, o.port, exc)

    def handle(self, item: Item) -> None:
        fr = self.decode(item, PoseResults)
        if fr is None:
            return
        self._last_wall = time.monotonic()
        out = self.planner.plan(fr)
        if not out:
            return
        self._send(out)
        self.frames_sent += 1
        self.latency.add(time.time() - item.t_recv)

    def tick(self) -> None:
        if self._last_wall is not None and time.monotonic() - self._last_wall > self.stale_s:
            self._send(self.planner.all_off())
            self._last_wall = None

    def status_extra(self) -> dict:
        return {"host": self.host, "ports": {str(k): v for k, v in self.planner.slot_map().items()},
                "bundles": self.bundles, "frames_sent": self.frames_sent, "frames_skipped": self.planner.skipped,
                "unslotted": self.planner.unslotted, "send_errors": self.send_errors,
                "rate_hz": self.planner.config.rate_hz}

    def run(self, **kwargs) -> int:
        try:
            return super().run(**kwargs)
        finally:
            self._send(self.planner.all_off())  # leaving: release every avatar
            self.sock.close()


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    g = p.add_argument_group("VMC output (docs/vmc.md)")
    g.add_argument("--to", default=f"127.0.0.1:{DEFAULT_VMC_PORT}", metavar="HOST:PORT",
                   help=f"receiver; person slot k goes to PORT + k (default 127.0.0.1:{DEFAULT_VMC_PORT})")
    g.add_argument("--rate-hz", type=float, default=60.0, help="receiver's rate, frames/s of results time (default 60)")
    g.add_argument("--max-slots", type=int, default=16, help="people served at once, one port each (default 16)")
    g.add_argument("--leave-after-s", type=float, default=0.5,
                   help="unseen this long (results time) = left, OK 0 (default 0.5; raise if avatars blink off)")
    g.add_argument("--linger-s", type=float, default=1.0, help="OK 0 repeated this long before a slot is reused")
    g.add_argument("--floor-z", type=float, default=-1.8, metavar="M",
                   help="world z of the floor = minus the LiDAR's height above it (default -1.8): Unity y = 0 there")
    g.add_argument("--stale-s", type=float, default=2.0, help="no result for this long (wall s): every slot OK 0")


def main(args) -> int:
    host, port = parse_destination(args.to)
    cfg = VmcConfig(base_port=port, max_slots=args.max_slots, rate_hz=args.rate_hz, leave_after_s=args.leave_after_s,
                    linger_s=args.linger_s, floor_z_m=args.floor_z)
    svc = VmcOutService(bus_config_from_args(args), host=host, config=cfg, stale_s=args.stale_s)
    svc.log.info("vmc-out: to %s:%d.. (%d slots) at <= %g Hz", host, port, cfg.max_slots, cfg.rate_hz)
    return svc.run()
