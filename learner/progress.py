"""A one-line progress bar for local training: updates done, phase, the latest losses and evaluation, ETA.

On a terminal it redraws one line (``\\r``) at most every ``interval`` seconds; otherwise (a log file, CI) it
prints a plain line every ``every`` updates, so logs stay readable. Written to stderr, so the final table on
stdout can be piped on its own.
"""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, total: int, budget_s: float = 0.0, stream=None, interval: float = 0.5, every: int = 50):
        self.total, self.budget_s = max(1, total), budget_s
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.interval, self.every = interval, every
        self.t0, self.last = time.time(), 0.0
        self.figures: dict[str, float] = {}

    def line(self, done: int, phase: str) -> str:
        elapsed = time.time() - self.t0
        frac = min(1.0, done / self.total)
        if self.budget_s:
            frac = max(frac, min(1.0, elapsed / self.budget_s))  # the run ends at whichever comes first
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        bar = "#" * int(24 * frac) + "." * (24 - int(24 * frac))
        figs = " ".join(f"{k} {v:.3f}" for k, v in self.figures.items())
        return f"[{bar}] {done}/{self.total} {phase} {figs} {elapsed:4.0f}s eta {eta:4.0f}s"

    def update(self, done: int, phase: str, **figures: float) -> None:
        self.figures.update({k: float(v) for k, v in figures.items() if v is not None})
        now = time.time()
        if self.tty:
            if now - self.last >= self.interval or done >= self.total:
                self.last = now
                self.stream.write("\r" + self.line(done, phase)[:160].ljust(160))
                self.stream.flush()
        elif done % self.every == 0:
            self.stream.write(self.line(done, phase) + "\n")
            self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
