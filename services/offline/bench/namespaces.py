"""A LAN of network namespaces standing in for hosts (``freecap bench scale --hosts N`` and the multi-host tests).

:func:`lan` makes one namespace per host on one Linux bridge (``10.A.B.0/24``; this namespace is ``10.A.B.1``,
the hosts ``.11``, ``.12``, ...), each with its own loopback, addresses and ``eth0``; :meth:`LanHost.unplug`
cuts a host's cable. Needs root and ``ip`` (iproute2): :func:`namespaces_unavailable` says why not.
"""

from __future__ import annotations

import contextlib
import os
import random
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def _run(*args: str) -> bool:
    return subprocess.run(list(args), capture_output=True).returncode == 0


@dataclass
class LanHost:
    """One host of :func:`lan`: network namespace ``netns`` with address ``ip`` on the LAN bridge (``eth0``
    there), its cable ``veth`` (the bridge side, in this namespace: :meth:`unplug` cuts the host off)."""

    name: str
    netns: str
    ip: str
    veth: str

    def cmd(self, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.netns, *argv]

    def popen(self, argv: list[str], *, log: Path, env: dict | None = None) -> subprocess.Popen:
        """Start ``python -m services.cli ARGV...`` (or ``python ARGV`` when it starts with ``-c``) on this
        host, output appended to ``log``; its own process group, the repository first on ``PYTHONPATH``."""
        e = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1", **(env or {})}
        cmd = self.cmd([sys.executable, *(argv if argv[0] == "-c" else ["-m", "services.cli", *argv])])
        f = open(log, "ab")
        try:
            return subprocess.Popen(cmd, cwd=ROOT, env=e, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                    start_new_session=True)
        finally:
            f.close()

    def unplug(self) -> None:
        """Cut this host's cable (``ip link set VETH down`` on the bridge side)."""
        subprocess.run(["ip", "link", "set", self.veth, "down"], check=True)

    def plug(self) -> None:
        subprocess.run(["ip", "link", "set", self.veth, "up"], check=True)


def namespaces_unavailable() -> str | None:
    """Why :func:`lan` cannot run here (None: it can): root and ``ip netns`` are needed."""
    if shutil.which("ip") is None:
        return "the `ip` command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root (run the tests as root, or in a container with CAP_NET_ADMIN)"
    probe = f"fcprobe{os.getpid() % 100000}"
    r = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f"`ip netns add` is not allowed here: {r.stderr.strip()[:200]}"
    _run("ip", "netns", "del", probe)
    return None


@contextlib.contextmanager
def lan(names: tuple[str, ...]):
    """Yield ``{name: LanHost}``: one network namespace per name on one bridge (10.A.B.0/24, this namespace
    10.A.B.1, the hosts .11, .12, ...); everything is removed afterwards. Call :func:`namespaces_unavailable`
    first (this raises RuntimeError where a step fails)."""
    tag = f"{os.getpid() % 10000}{random.randrange(100)}"
    a, b = random.randrange(1, 250), random.randrange(1, 250)
    bridge = f"fcb{tag}"
    hosts: dict[str, LanHost] = {}
    made: list[str] = []

    def must(*args: str) -> None:
        r = subprocess.run(list(args), capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(f"{' '.join(args)}: {r.stderr.strip()}")

    try:
        must("ip", "link", "add", bridge, "type", "bridge")
        must("ip", "addr", "add", f"10.{a}.{b}.1/24", "dev", bridge)
        must("ip", "link", "set", bridge, "up")
        for k, name in enumerate(names):
            ns, veth = f"fc{tag}{k}{name[:4]}", f"fc{tag}v{k}"  # k: compute0 and compute1 share "comp"
            must("ip", "netns", "add", ns)
            made.append(ns)
            must("ip", "link", "add", veth, "type", "veth", "peer", "name", f"{veth}p")
            must("ip", "link", "set", f"{veth}p", "netns", ns)
            must("ip", "link", "set", veth, "master", bridge)
            must("ip", "link", "set", veth, "up")
            ip = f"10.{a}.{b}.{11 + k}"
            must("ip", "netns", "exec", ns, "ip", "link", "set", f"{veth}p", "name", "eth0")
            must("ip", "netns", "exec", ns, "ip", "addr", "add", f"{ip}/24", "dev", "eth0")
            must("ip", "netns", "exec", ns, "ip", "link", "set", "eth0", "up")
            must("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
            hosts[name] = LanHost(name, ns, ip, veth)
        yield hosts
    finally:
        for ns in made:
            _run("ip", "netns", "del", ns)  # takes its veth pair with it
        for h in hosts.values():
            _run("ip", "link", "del", h.veth)
        _run("ip", "link", "del", bridge)
