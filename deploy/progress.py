"""Progress on a terminal for anything that takes longer than 2 s; nothing when stderr is not a terminal."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from types import TracebackType
from typing import TextIO

REFRESH_S = 0.2


class Progress:
    """``with Progress() as show: show("simulating", 0.4)`` redraws one line on stderr, and clears it at the end."""

    def __init__(self, stream: TextIO | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream or sys.stderr
        self.clock = clock
        self.live = self.stream.isatty()
        self._shown_at = 0.0
        self._width = 0

    def __call__(self, what: str, fraction: float | None = None) -> None:
        """Show ``what`` (and ``fraction`` 0-1 as a percentage); redrawn at most every REFRESH_S."""
        now = self.clock()
        if not self.live or now - self._shown_at < REFRESH_S:
            return
        self._shown_at = now
        text = what if fraction is None else f"{what} {100.0 * fraction:3.0f}%"
        self.stream.write("\r" + text.ljust(self._width))
        self.stream.flush()
        self._width = len(text)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self.live and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()
