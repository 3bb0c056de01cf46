"""One-line progress display for the command-line tools (replay, offline, demo), on stderr."""
from __future__ import annotations

import sys
import time
from typing import TextIO

BAR_WIDTH = 30


class ProgressLine:
    """``label [#####.....] 12.3/17.0 s`` redrawn in place on a terminal, every ``every`` s.

    When the stream is not a terminal (a log, a CI job) it prints a plain line at most every
    ``log_every`` s instead, so logs stay short.
    """

    def __init__(self, label: str, total: float, unit: str = 's', stream: TextIO | None = None,
                 every: float = 0.1, log_every: float = 5.0, enabled: bool = True) -> None:
        self.label = label
        self.total = max(total, 1e-9)
        self.unit = unit
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self._tty = self.stream.isatty()
        self._every = every if self._tty else log_every
        self._last = -float('inf')

    def update(self, position: float, extra: str = '') -> None:
        """Show ``position`` (same unit as the total), throttled."""
        now = time.monotonic()
        if not self.enabled or now - self._last < self._every:
            return
        self._last = now
        self._draw(position, extra)

    def finish(self, position: float | None = None, extra: str = '') -> None:
        """Draw the final state and end the line."""
        if not self.enabled:
            return
        self._draw(self.total if position is None else position, extra)
        if self._tty:
            self.stream.write('\n')
            self.stream.flush()

    def _draw(self, position: float, extra: str) -> None:
        fraction = min(max(position / self.total, 0.0), 1.0)
        filled = int(round(fraction * BAR_WIDTH))
        text = (f'{self.label} [{"#" * filled}{"." * (BAR_WIDTH - filled)}] '
                f'{position:6.1f}/{self.total:.1f} {self.unit} {extra}'.rstrip())
        self.stream.write(('\r' + text + '\x1b[K') if self._tty else text + '\n')
        self.stream.flush()
