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

# a LAN of namespaced hosts (the multi-host tests; also `freecap bench scale --hosts N`)
from services.offline.bench.namespaces import LanHost, lan, namespaces_unavailable  # noqa: F401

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

