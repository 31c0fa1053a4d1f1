"""A progress line on stderr, for the long runs of the application layer."""

from __future__ import annotations

import sys
import time


class Progress:
    """A progress line on stderr: rewritten in place on a terminal, every ~10% otherwise."""

    def __init__(self, label: str, total: int, enabled: bool = True) -> None:
        self.label, self.total, self.enabled = label, max(1, total), enabled
        self.tty = sys.stderr.isatty()
        self.start = time.perf_counter()
        self._last_decile = -1

    def update(self, done: int, extra: str = "") -> None:
        if not self.enabled:
            return
        frac = min(1.0, done / self.total)
        elapsed = time.perf_counter() - self.start
        eta = elapsed / frac - elapsed if frac > 0 else 0.0
        bar = "#" * int(frac * 30)
        line = f"{self.label} [{bar:<30}] {done}/{self.total} {elapsed:5.0f}s eta {eta:4.0f}s {extra}"
        if self.tty:
            sys.stderr.write("\r" + line[:160].ljust(160))
            if done >= self.total:
                sys.stderr.write("\n")
        elif int(frac * 10) != self._last_decile or extra:
            self._last_decile = int(frac * 10)
            sys.stderr.write(line + "\n")
        sys.stderr.flush()
