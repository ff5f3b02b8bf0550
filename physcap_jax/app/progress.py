"""Feedback while a command works: a line with a spinner and the elapsed time during a
compilation, so the terminal is never blank for the 10-30 s XLA takes on a first run.

`Compiling` is a context manager (or start/stop object) used around a compilation, or
around work whose first part is one: its line appears only when the wait is longer than
`delay` (a program loaded from the persistent compilation cache prints nothing) and is
cleared when the work is done, so a progress bar can take the line over. On a terminal the
line redraws itself (spinner, elapsed seconds); into a file or pipe it is written once,
with one more line saying how long it took.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import TextIO

__all__ = ["COMPILE_NOTE", "Compiling", "compile_then_bar"]

COMPILE_NOTE = "first run of this configuration; cached afterwards"
_FRAMES = "|/-\\"


class Compiling:
    """Shows ``compiling <what> (<note>) 12 s`` on stderr while the block runs.

    Args:
        what: what is being compiled, e.g. "the simulator".
        enabled: False shows nothing (``--no-progress``).
        note: the parenthesised remark (default `COMPILE_NOTE`; "" for none).
        stream: where to write (default ``sys.stderr`` at start time).
        delay: seconds before the line appears (shorter waits print nothing).
        interval: seconds between redraws on a terminal.
    """

    def __init__(self, what: str, enabled: bool = True, note: str = COMPILE_NOTE,
                 stream: TextIO | None = None, delay: float = 0.5, interval: float = 0.2):
        self.text = f"compiling {what}" + (f" ({note})" if note else "")
        self.enabled = bool(enabled)
        self.stream = stream
        self.delay = float(delay)
        self.interval = float(interval)
        self.shown = False  # whether the line was written
        self.elapsed = 0.0  # seconds from start to stop
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = 0.0
        self._width = 0

    def start(self) -> Compiling:
        """Starts the clock (and the line after `delay`); returns self."""
        self._t0 = time.perf_counter()
        if self.enabled and self._thread is None:
            out = self.stream if self.stream is not None else sys.stderr
            self.stream = out
            tty = bool(getattr(out, "isatty", lambda: False)())
            self._thread = threading.Thread(target=self._run, args=(out, tty), daemon=True)
            self._thread.start()
        return self

    def stop(self) -> float:
        """Stops the clock and clears the line (safe to call more than once); returns the
        elapsed seconds."""
        if not self._stop.is_set():
            self.elapsed = time.perf_counter() - self._t0
            self._stop.set()
            if self._thread is not None:
                self._thread.join()
        return self.elapsed

    def _run(self, out: TextIO, tty: bool) -> None:
        if self._stop.wait(self.delay):
            return
        i = 0
        try:
            if not tty:
                out.write(self.text + " ...\n")
                out.flush()
                self.shown = True
                self._stop.wait()
                out.write(f"{self.text.split(' (')[0]}: done in {self.elapsed:.1f} s\n")
                out.flush()
                return
            while True:
                line = f"{_FRAMES[i % len(_FRAMES)]} {self.text} " \
                       f"{time.perf_counter() - self._t0:.0f} s"
                self._width = max(self._width, len(line))
                out.write("\r" + line.ljust(self._width))
                out.flush()
                self.shown = True
                i += 1
                if self._stop.wait(self.interval):
                    break
            out.write("\r" + " " * self._width + "\r")
            out.flush()
        except (OSError, ValueError):  # a closed stream: feedback is not worth a crash
            pass

    def __enter__(self) -> Compiling:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


@contextlib.contextmanager
def compile_then_bar(what: str, total: int, desc: str, unit: str = "frame",
                     enabled: bool = True, stream: TextIO | None = None
                     ) -> Iterator[Callable[[int], None]]:
    """For work whose first unit compiles: the `Compiling` line until the first unit is
    done, then a tqdm bar of `total` units. Yields ``update(n)``, the bar's callback.

    Example::

        with compile_then_bar("the tracker", n, "track") as update:
            tracker.run(progress=lambda _t: update(1))
    """
    from tqdm import tqdm

    out = stream if stream is not None else sys.stderr
    spin = Compiling(what, enabled=enabled, stream=out)
    bar: list = []

    def update(n: int) -> None:
        if not bar:
            spin.stop()
            bar.append(tqdm(total=total, desc=desc, unit=unit, file=out,
                            disable=not enabled, leave=False))
        bar[0].update(n)

    spin.start()
    try:
        yield update
    finally:
        spin.stop()
        if bar:
            bar[0].close()
