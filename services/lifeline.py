"""A supervised child dies with its supervisor: ``kill -9`` of ``freecap up`` leaves no process behind.

The supervisor starts each child with ``$FREECAP_SUPERVISOR_PID`` set; :func:`die_with_parent` (called by
``freecap`` at start-up) asks the kernel for SIGTERM when the parent dies (``prctl(PR_SET_PDEATHSIG)``,
Linux, through ctypes) and also watches ``getppid()`` from a daemon thread (other systems, and the race of
a parent dying before the call): once orphaned, the child gets SIGTERM (its normal clean stop: sessions
closed, tokens withdrawn) and is hard-exited :data:`GRACE_S` later if it is still there. (The kernel
ties PDEATHSIG to the *thread* that started the child: the supervisor starts and restarts children from
its run loop, which lives as long as it does; the ``getppid()`` watch is per process.)
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time

ENV = "FREECAP_SUPERVISOR_PID"
PR_SET_PDEATHSIG = 1
#: Seconds an orphaned child has to stop after its SIGTERM before it is hard-exited.
GRACE_S = 5.0

_parent: int | None = None


def die_with_parent(parent_pid: int | None = None) -> bool:
    """Arrange SIGTERM on the parent's death (see the module docstring); False when not supervised."""
    global _parent
    if parent_pid is None:
        text = os.environ.get(ENV, "")
        if not text.isdigit():
            return False
        parent_pid = int(text)
    _parent = parent_pid
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    threading.Thread(target=_watch, name="lifeline", daemon=True).start()
    return True


def orphaned() -> bool:
    """True when this supervised process's supervisor is gone."""
    return _parent is not None and os.getppid() != _parent


def _watch() -> None:
    while not orphaned():
        time.sleep(0.5)
    with contextlib.suppress(OSError):
        os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(GRACE_S)
    os._exit(3)
