"""A dependency-free progress bar on stderr.

On a terminal it redraws one line at most every `interval` seconds; when stderr is a file or a
pipe (CI logs) it prints a full line at most every `interval * 20` seconds instead of carriage
returns.
"""

from __future__ import annotations

import sys
import time


def clock(seconds: float, *, hours_always: bool = False) -> str:
    """`m:ss`, or `h:mm:ss` from an hour on (or always, with `hours_always`)."""
    minutes, seconds = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    if hours or hours_always:
        return f"{hours}:{minutes:02d}:{seconds:02d}"
    return f"{minutes}:{seconds:02d}"


class Progress:
    """`Progress(total, "train")`, then `update(done, loss=0.1)` and finally `close()`.

    The rate (`it/s`) is measured from the first update on, so compilation of the first step
    does not drag it down.
    """

    def __init__(self, total: int, label: str, unit: str = "steps", interval: float = 0.5):
        self.total, self.label, self.unit = total, label, unit
        self.tty = sys.stderr.isatty()
        self.interval = interval if self.tty else interval * 20
        self._start: tuple[float, int] | None = None
        self._shown = 0.0
        self._line = ""

    def update(self, done: int, force: bool = False, **fields: float) -> None:
        now = time.perf_counter()
        if self._start is None:
            self._start = (now, done)
        if not force and now - self._shown < self.interval:
            return
        self._shown = now
        elapsed = now - self._start[0]
        rate = (done - self._start[1]) / elapsed if elapsed > 0 else 0.0
        width = 24
        filled = int(width * done / self.total) if self.total else width
        parts = [f"{self.label} {done}/{self.total} [{'#' * filled}{'.' * (width - filled)}]"]
        parts += [f"{key} {value:.5g}" for key, value in fields.items()]
        if rate > 0:
            parts.append(f"{rate:.3g} {self.unit}/s")
            parts.append(f"eta {clock((self.total - done) / rate)}")
        self._line = "  ".join(parts)
        if self.tty:
            sys.stderr.write("\r" + self._line + "\x1b[K")
        else:
            sys.stderr.write(self._line + "\n")
        sys.stderr.flush()

    def close(self) -> None:
        if self.tty and self._line:
            sys.stderr.write("\n")
            sys.stderr.flush()
