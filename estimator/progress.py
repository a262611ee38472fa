"""A progress bar for long CLI work; library code reports through a plain callback.

Library functions take ``progress: Callable[[str, float], None] | None`` and
call it with a stage name and the fraction done; only the CLI draws.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

ProgressFn = Callable[[str, float], None]


class ProgressBar:
    """Draws ``stage [#####.....] 50%`` on a stream, at most every ``interval`` seconds.

    On a terminal the line is redrawn in place; otherwise (logs, CI) one line
    per tenth is printed.
    """

    def __init__(self, stream: TextIO | None = None, width: int = 30, interval: float = 0.2) -> None:
        self.stream = stream or sys.stderr
        self.width = width
        self.interval = interval
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last = 0.0
        self._stage = ""
        self._tenth = -1

    def __call__(self, stage: str, fraction: float) -> None:
        fraction = min(max(fraction, 0.0), 1.0)
        now = time.monotonic()
        if self.tty:
            if stage == self._stage and fraction < 1.0 and now - self._last < self.interval:
                return
            filled = int(round(fraction * self.width))
            end = "\n" if fraction >= 1.0 else ""
            bar = "#" * filled + "." * (self.width - filled)
            self.stream.write(f"\r{stage:<12} [{bar}] {100 * fraction:3.0f}%{end}")
        else:
            tenth = int(fraction * 10)
            if stage == self._stage and tenth == self._tenth:
                return
            self._tenth = tenth
            self.stream.write(f"{stage}: {100 * fraction:.0f}%\n")
        self.stream.flush()
        self._stage = stage
        self._last = now
