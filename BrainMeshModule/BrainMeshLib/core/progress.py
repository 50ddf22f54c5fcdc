"""Progress reporting and cancellation for long stages.

A stage receives a :class:`Progress` and calls ``progress(fraction, message)``; the CLI
prints it on stderr, the Slicer logic forwards it to its progress bar and may cancel by
returning True from its callback (or calling :meth:`Progress.cancel`).
"""

import sys
import time
from typing import Callable, Optional

from BrainMeshLib.core.errors import Cancelled

#: callback(stage, fraction 0..1, message) -> True to cancel
Callback = Callable[[str, float, str], Optional[bool]]


class Progress:
    def __init__(self, callback: Optional[Callback] = None, quiet: bool = False,
                 stream=None, stage: str = ""):
        self.callback = callback
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.stage = stage
        self._cancelled = False
        self._t0 = time.perf_counter()
        self._lo, self._hi = 0.0, 1.0

    def cancel(self) -> None:
        self._cancelled = True

    def __call__(self, fraction: float, message: str = "") -> None:
        f = self._lo + (self._hi - self._lo) * min(max(fraction, 0.0), 1.0)
        if not self.quiet:
            dt = time.perf_counter() - self._t0
            print(f"[{self.stage or 'brainmesh'}] {100 * f:5.1f}% {dt:7.1f}s {message}",
                  file=self.stream, flush=True)
        if self.callback is not None and self.callback(self.stage, f, message):
            self._cancelled = True
        if self.cancelled:
            raise Cancelled(f"{self.stage or 'operation'} cancelled")

    def sub(self, stage: str, lo: float, hi: float) -> "Progress":
        """A child reporter for *stage* that maps its 0..1 onto this reporter's [lo, hi]."""
        child = Progress(self.callback, self.quiet, self.stream, stage)
        child._t0 = self._t0
        span = self._hi - self._lo
        child._lo, child._hi = self._lo + span * lo, self._lo + span * hi
        child._parent = self
        return child

    @property
    def cancelled(self) -> bool:
        return self._cancelled or bool(getattr(self, "_parent", None) and self._parent.cancelled)


def silent() -> Progress:
    return Progress(quiet=True)
