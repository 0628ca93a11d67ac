"""Progress for logs: one plain line per source, at most every few seconds.

On a terminal the commands show live bars (tqdm, rich). Piped or redirected (`make demo 2>&1 | cat`,
a CI log, nohup) a bar prints nothing useful for minutes, so the same loops print lines instead,
to stderr like the bars:

    agent 0: frame 120/300 (40%), 14 keyframes, 4 submaps (3 sent), 51234 G, 1.21 frame/s, 1m39s, ETA 2m29s
    server: waiting, submaps received 7 (agent 0: 4, agent 1: 3), registered 6, loops 2 accepted / 3 rejected

`is_terminal(stream)` picks the mode; `LineReporter` throttles the lines (per key, so each agent
and the server get their own budget) and always lets a final line through. Bottom layer: imports
nothing of cokoslam, so agent, server and launch all use it.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

# A 5-minute demo then prints about 60 lines per agent: often enough to see that it moves and how
# fast, rare enough that a log of several agents stays readable.
LINE_INTERVAL_S = 5.0
# A line that says the same as the last one of its source (a server waiting for submaps) is
# repeated only this often, as a sign of life.
REPEAT_INTERVAL_S = 60.0


def is_terminal(stream: TextIO | None) -> bool:
    """True when `stream` is an interactive terminal (bars), False for pipes, files, buffers (lines)."""
    try:
        return bool(stream is not None and stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False


def format_duration(seconds: float | None) -> str:
    """1m39s, 2h05m, 42s; '?' when unknown."""
    if seconds is None or seconds != seconds or seconds == float("inf") or seconds < 0:
        return "?"
    s = int(round(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


def rate_and_eta(done: int, total: int, elapsed_s: float) -> tuple[float | None, float | None]:
    """Items per second and seconds left at that rate (None until there is a rate)."""
    if done <= 0 or elapsed_s <= 0:
        return None, None
    rate = done / elapsed_s
    return rate, max(0, total - done) / rate if total else None


class LineReporter:
    """Writes `key: text` lines, at most one per key every `interval_s` seconds (the first at once);
    a text equal to the key's previous line waits `repeat_s` instead.

    `final=True` always writes (the last line of a source). `stream` None means sys.stderr at the
    time of writing; `clock` is injectable so tests need not wait.
    """

    def __init__(self, stream: TextIO | None = None, interval_s: float = LINE_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic, repeat_s: float = REPEAT_INTERVAL_S) -> None:
        if interval_s < 0 or repeat_s < 0:
            raise ValueError(f"interval_s and repeat_s must be >= 0, got {interval_s} and {repeat_s}")
        self.stream = stream
        self.interval_s = interval_s
        self.repeat_s = repeat_s
        self.clock = clock
        self._last: dict[str, float] = {}
        self._text: dict[str, str] = {}

    def due(self, key: str) -> bool:
        """Whether a line for `key` would be written now (lets a caller skip building the text)."""
        last = self._last.get(key)
        return last is None or self.clock() - last >= self.interval_s

    def report(self, key: str, text: str | Callable[[], str], *, final: bool = False) -> bool:
        """Write `key: text` if due (or final); `text` may be a callable, called only then. Returns
        whether a line was written."""
        if not (final or self.due(key)):
            return False
        now = self.clock()
        line = text() if callable(text) else text
        if not final and line == self._text.get(key) and now - self._last[key] < self.repeat_s:
            return False
        self._last[key], self._text[key] = now, line
        stream = self.stream if self.stream is not None else sys.stderr
        stream.write(f"{key}: {line}\n")
        stream.flush()
        return True
