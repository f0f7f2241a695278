"""Test kit: a *foreign host* reaching this one over a real non-loopback address.

:func:`foreign_host` creates a network namespace joined to this host by a veth pair (``10.x.y.1`` here,
``10.x.y.2`` there) and runs Python code inside it, as another machine on the venue's LAN would. Without
the rights to create namespaces (not root) it falls back to the second loopback address ``127.0.0.2``
(still not ``127.0.0.1``: a service bound only to ``127.0.0.1`` is unreachable) and says so in ``kind``.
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

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class ForeignHost:
    """``ip``: this host's address as the foreign host sees it; ``kind``: ``netns`` or ``loopback2``."""

    ip: str
    kind: str
    netns: str | None

    def python(self, code: str, *, timeout: float = 30.0, env: dict | None = None) -> subprocess.CompletedProcess:
        """Run ``python -c code`` on the foreign host (the repository importable), capturing its output."""
        e = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
        cmd = [sys.executable, "-c", code]
        if self.netns:
            cmd = ["ip", "netns", "exec", self.netns, *cmd]
        return subprocess.run(cmd, cwd=ROOT, env=e, capture_output=True, text=True, timeout=timeout)


def _run(*args: str) -> bool:
    return subprocess.run(list(args), capture_output=True).returncode == 0


@contextlib.contextmanager
def foreign_host():
    """Yield a :class:`ForeignHost`; the namespace and its veth pair are removed afterwards."""
    name = f"fc{os.getpid() % 100000}{random.randrange(1000)}"
    a, b = random.randrange(1, 250), random.randrange(1, 250)
    here, there = f"10.{a}.{b}.1", f"10.{a}.{b}.2"
    ok = shutil.which("ip") is not None and os.geteuid() == 0 and _run("ip", "netns", "add", name)
    if ok:
        ok = (_run("ip", "link", "add", f"{name}h", "type", "veth", "peer", "name", f"{name}n")
              and _run("ip", "link", "set", f"{name}n", "netns", name)
              and _run("ip", "addr", "add", f"{here}/24", "dev", f"{name}h")
              and _run("ip", "link", "set", f"{name}h", "up")
              and _run("ip", "netns", "exec", name, "ip", "addr", "add", f"{there}/24", "dev", f"{name}n")
              and _run("ip", "netns", "exec", name, "ip", "link", "set", f"{name}n", "up")
              and _run("ip", "netns", "exec", name, "ip", "link", "set", "lo", "up"))
        if not ok:
            _run("ip", "netns", "del", name)
            _run("ip", "link", "del", f"{name}h")
    try:
        yield ForeignHost(here, "netns", name) if ok else ForeignHost("127.0.0.2", "loopback2", None)
    finally:
        if ok:
            _run("ip", "netns", "del", name)  # takes the veth pair with it
            _run("ip", "link", "del", f"{name}h")


# --------------------------------------------------------------------------- a LAN of namespaced hosts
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
        """Start ``python -m services.cli ARGV...`` (or ``argv`` as is when it starts with ``-c``) on this
        host, output to ``log``; its own process group."""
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
            ns, veth = f"fc{tag}{name[:4]}", f"fc{tag}v{k}"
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
