"""Status lines and progress of a campaign on stderr (stdout carries the verdict)."""

from __future__ import annotations

import os
import sys
import time

__all__ = ["PROGRESS_LOG_INTERVAL_S", "Progress", "say"]

#: Seconds between progress log lines when stderr is not a terminal.
PROGRESS_LOG_INTERVAL_S = 10.0


class Progress:
    """Progress on stderr: a one-line bar with ETA on a terminal; elsewhere (CI logs, make,
    pipes) a log line every :data:`PROGRESS_LOG_INTERVAL_S` seconds and at every tenth of the
    runs. ``enabled=False`` is silent."""

    def __init__(self, total: int, enabled: bool | None) -> None:
        self.total, self.done, self.t0 = total, 0, time.perf_counter()
        self.enabled = enabled is not False
        self.bar = bool(enabled) or (
            enabled is None and sys.stderr.isatty() and not os.environ.get("CI")
        )
        self._last_log, self._last_tenth = self.t0, 0

    def _rate_eta(self) -> tuple[float, float, float]:
        elapsed = time.perf_counter() - self.t0
        rate = self.done / elapsed if elapsed > 0 else float("nan")
        eta = (self.total - self.done) / rate if self.done else float("nan")
        return elapsed, rate, eta

    def update(self, n: int) -> None:
        self.done += n
        if not self.enabled:
            return
        if not self.bar:
            tenth = 10 * self.done // max(self.total, 1)
            if tenth > self._last_tenth or self.done >= self.total:
                self._last_tenth = tenth
                self.log()
            return
        elapsed, _, eta = self._rate_eta()
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        sys.stderr.write(
            f"\r[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} runs"
            f"  {elapsed:6.1f} s  ETA {eta:6.1f} s"
        )
        sys.stderr.flush()
        if self.done >= self.total:
            sys.stderr.write("\n")

    def tick(self) -> None:
        """Called while waiting for chunks: a log line if none was printed for a while."""
        now = time.perf_counter()
        if self.enabled and not self.bar and now - self._last_log >= PROGRESS_LOG_INTERVAL_S:
            self.log()

    def log(self) -> None:
        self._last_log = time.perf_counter()
        elapsed, rate, eta = self._rate_eta()
        eta_text = f"ETA {eta:.0f} s" if eta == eta else "ETA unknown until a chunk finishes"
        rate_text = f"{rate:.2f} runs/s" if self.done else "first chunks running"
        say(
            f"progress: {self.done}/{self.total} runs ({100 * self.done / max(self.total, 1):.0f}"
            f" %), {elapsed:.0f} s, {rate_text}, {eta_text}"
        )


def say(message: str) -> None:
    """A status line on stderr (stdout carries the verdict)."""
    print(message, file=sys.stderr, flush=True)

