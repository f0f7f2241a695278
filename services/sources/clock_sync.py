"""A phone's clock against the host's: an NTP-like exchange over the phone's WebSocket.

Each exchange (the page starts it, the server answers at once)::

    phone -> server  {"type": "sync", "t0": phone time at sending}
    server -> phone  {"type": "sync", "t0", "t1": host time at receipt, "t2": host time at reply}
    phone -> server  {"type": "sync_result", "t0", "t1", "t2", "t3": phone time at receipt}

gives one sample: offset ``theta = ((t1 - t0) + (t2 - t3)) / 2`` (host minus phone, s) and round
trip ``delta = (t3 - t0) - (t2 - t1)``. The page runs a burst of ``BURST`` exchanges when it joins and
another every few seconds; of each burst only the sample with the smallest round trip counts (its
offset error is at most ``delta / 2``, whatever the network's asymmetry). The offsets of the last
bursts, against phone time, are fitted by a line: its slope is the phone's drift against the host.

:meth:`ClockSync.to_host` stamps a phone time on the host clock with an uncertainty: half the best
round trip of the bursts used, plus the drift's spread over the time since the last burst. All times
are seconds since the Unix epoch (the page: ``performance.timeOrigin + performance.now()``; the host:
``time.time()``).
"""

from __future__ import annotations

import threading
from collections import deque

import numpy as np

BURST = 8
MAX_RTT_S = 1.0


class ClockSync:
    """Offset and drift of one phone's clock from sync samples. Thread-safe.

    window: bursts kept for the drift fit; burst_gap_s: a sample this long after the previous one
    starts a new burst."""

    def __init__(self, window: int = 12, burst_gap_s: float = 0.5):
        self._lock = threading.Lock()
        self._bursts: deque = deque(maxlen=window)  # (phone t, offset, rtt) of each burst's best sample
        self._cur: tuple[float, float, float] | None = None
        self._last_t3 = -np.inf
        self.burst_gap_s = burst_gap_s
        self.samples = 0
        self._version = 0  # bumped when the points of the fit change (a burst's best sample, a burst closed)
        self._fit: tuple[int, dict | None] = (-1, None)  # (version, estimate): the fit is made once per change

    def add_sample(self, t0: float, t1: float, t2: float, t3: float) -> bool:
        """One exchange (phone send, host receive, host send, phone receive, s); False if implausible."""
        vals = np.array([t0, t1, t2, t3], dtype=np.float64)
        rtt = (t3 - t0) - (t2 - t1)
        if not np.all(np.isfinite(vals)) or not (0.0 <= rtt <= MAX_RTT_S) or t2 < t1 or t3 < t0:
            return False
        theta = ((t1 - t0) + (t2 - t3)) / 2.0
        mid = (t0 + t3) / 2.0
        with self._lock:
            self.samples += 1
            if self._cur is not None and t0 - self._last_t3 > self.burst_gap_s:
                self._bursts.append(self._cur)
                self._cur = None
                self._version += 1
            if self._cur is None or rtt < self._cur[2]:
                self._cur = (mid, theta, rtt)
                self._version += 1
            self._last_t3 = t3
        return True

    def _points(self) -> list[tuple[float, float, float]]:
        pts = list(self._bursts)
        if self._cur is not None:
            pts.append(self._cur)
        return pts

    @property
    def synced(self) -> bool:
        with self._lock:
            return bool(self._points())

    def estimate(self) -> dict | None:
        """{offset_s (at the last burst), drift_ppm, rtt_ms (best of the last burst), bursts} or None.
        Fitted once per change of its points (a new best sample, a closed burst), not per call: every
        phone frame asks (:meth:`to_host`)."""
        with self._lock:
            version, fit = self._fit
            if version == self._version:
                return None if fit is None else dict(fit)
            version, pts = self._version, self._points()
        fit = self._fit_points(pts)
        with self._lock:
            self._fit = (version, fit)
        return None if fit is None else dict(fit)

    @staticmethod
    def _fit_points(pts) -> dict | None:
        if not pts:
            return None
        t, off, rtt = (np.array(v) for v in zip(*pts))
        drift = 0.0
        if len(pts) >= 3 and t[-1] - t[0] >= 5.0:
            w = 1.0 / np.maximum(rtt, 1e-4) ** 2
            A = np.stack([np.ones_like(t), t - t[-1]], axis=1)
            coef = np.linalg.lstsq(A * np.sqrt(w)[:, None], off * np.sqrt(w), rcond=None)[0]
            off_now, drift = float(coef[0]), float(coef[1])
        else:
            off_now = float(off[np.argmin(rtt)])
        return {"offset_s": off_now, "drift_ppm": drift * 1e6, "rtt_ms": float(rtt[-1] * 1e3),
                "t_ref": float(t[-1]), "bursts": len(pts), "best_rtt_s": float(np.min(rtt))}

    def to_host(self, t_phone: float) -> tuple[float, float] | None:
        """(host time, uncertainty s) of a phone time; None before the first sample."""
        e = self.estimate()
        if e is None:
            return None
        dt = t_phone - e["t_ref"]
        t_host = t_phone + e["offset_s"] + e["drift_ppm"] * 1e-6 * dt
        unc = e["best_rtt_s"] / 2.0 + 50e-6 * abs(dt)  # 50 ppm: a phone crystal's worst drift between bursts
        return t_host, unc

    def status(self) -> dict:
        """For ``/status``: synced, offset_ms, drift_ppm, rtt_ms, uncertainty_ms, samples."""
        e = self.estimate()
        if e is None:
            return {"synced": False, "samples": self.samples}
        return {"synced": True, "offset_ms": round(e["offset_s"] * 1e3, 2), "drift_ppm": round(e["drift_ppm"], 1),
                "rtt_ms": round(e["rtt_ms"], 2), "uncertainty_ms": round(e["best_rtt_s"] * 500, 2),
                "bursts": e["bursts"], "samples": self.samples}


def sync_reply(msg: dict, t1: float, t2: float) -> dict | None:
    """The server's answer to a ``sync`` message (None if it is not one with a numeric t0)."""
    t0 = msg.get("t0")
    if msg.get("type") != "sync" or not isinstance(t0, int | float) or isinstance(t0, bool) or not np.isfinite(t0):
        return None
    return {"type": "sync", "t0": t0, "t1": t1, "t2": t2}


def sync_result(msg: dict) -> tuple[float, float, float, float] | None:
    """(t0, t1, t2, t3) of a ``sync_result`` message, or None."""
    if msg.get("type") != "sync_result":
        return None
    try:
        return tuple(float(msg[k]) for k in ("t0", "t1", "t2", "t3"))  # type: ignore[return-value]
    except (KeyError, TypeError, ValueError):
        return None


__all__ = ["BURST", "ClockSync", "sync_reply", "sync_result"]
