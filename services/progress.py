"""One progress bar for every long command (simulate, export, ...): a single line on stderr."""

from __future__ import annotations

import sys
import time


class ProgressBar:
    """A one-line text progress bar, redrawn at most every 0.1 s.

    ``total`` None makes it a plain counter. Set the absolute progress with :meth:`update` or
    count with :meth:`advance`; ``unit`` follows the numbers (``" s"`` for simulated seconds).
    """

    def __init__(self, total: float | None, label: str, *, unit: str = "", stream=None, width: int = 30):
        self.total = None if total is None else max(float(total), 1e-9)
        self.label, self.unit, self.width = label, unit, width
        self.stream = sys.stderr if stream is None else stream
        self.done = 0.0
        self._last = -1.0

    def update(self, done: float, *, force: bool = False) -> None:
        """Progress is now ``done`` (of ``total``)."""
        self.done = float(done)
        now = time.monotonic()
        if force or now - self._last >= 0.1:
            self._last = now
            self._draw()

    def advance(self, k: float = 1) -> None:
        """``k`` more done."""
        self.update(self.done + k)

    def _draw(self) -> None:
        if self.total is None:
            self.stream.write(f"\r{self.label} {self.done:g}{self.unit}")
        else:
            frac = min(max(self.done / self.total, 0.0), 1.0)
            n = int(round(frac * self.width))
            self.stream.write(f"\r{self.label} [{'#' * n}{'.' * (self.width - n)}] {100 * frac:5.1f}% "
                              f"{self.done:g}/{self.total:g}{self.unit}")
        self.stream.flush()

    def close(self) -> None:
        """Draw the final state and end the line."""
        self._draw()
        self.stream.write("\n")
        self.stream.flush()
