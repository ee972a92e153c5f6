"""Progress of every command, one implementation: tqdm bars on a terminal, sparse log lines in a log.

On a terminal (stderr is a TTY) the steps of a command are one bar and a long step's inner loop (tiles,
files, chunks) a bar of its own with its rate and ETA. Off a terminal (a log file, a CI job, a pipe) there is no
``\\r`` line at all: one log line when a step ends (with its time) and, inside a long step, at most one
line every :data:`LOG_EVERY` seconds with the count and the ETA.
"""
from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger("forestseg.progress")

LOG_EVERY = 30.0  # seconds between two progress lines in a log
_QUIET = [False]  # the command line's --quiet, for the bars of functions that take no quiet argument


def set_quiet(quiet: bool) -> None:
    """Silence (or not) the bars whose caller passes no `quiet` (the command line's ``-q``)."""
    _QUIET[0] = bool(quiet)


def on_terminal(stream=None) -> bool:
    """Whether `stream` (stderr by default) is a terminal, where bars redraw in place."""
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # closed or replaced by something without isatty
        return False


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}" if seconds >= 3600 else \
        f"{seconds // 60}:{seconds % 60:02d}"


class Progress:
    """The named steps of a command: ``step(name)`` starts one (and ends the one before), ``close()`` ends the
    last (as a context, the last did not finish when an exception leaves it); ``timings`` holds each step's
    seconds (a step started twice adds up). `total`: the number of steps, when it is not ``len(steps)``.
    Silent with `quiet`."""

    def __init__(self, steps=(), quiet: bool = False, label: str = "", total: int | None = None):
        self.quiet, self.label = quiet, label
        self.terminal = on_terminal() and not quiet
        self._total = len(steps) if total is None else int(total)
        self.bar = None
        if self.terminal:
            from tqdm import tqdm

            head = f"{label}: " if label else ""
            self.bar = tqdm(total=self._total, file=sys.stderr, leave=False,
                            bar_format=head + "{desc:<24} {bar} {n_fmt}/{total_fmt} [{elapsed}]")
        self.timings: dict[str, float] = {}
        self._current, self._done, self._start = None, 0, time.perf_counter()

    @property
    def total(self) -> int:
        return self._total

    @total.setter
    def total(self, value: int) -> None:
        self._total = int(value)
        if self.bar is not None:
            self.bar.total = self._total
            self.bar.refresh()

    def step(self, name: str | None) -> None:
        now = time.perf_counter()
        if self._current is not None:
            seconds = now - self._start
            self.timings[self._current] = round(self.timings.get(self._current, 0.0) + seconds, 3)
            self._done += 1
            if self.bar is not None:
                self.bar.update(1)
            elif not self.quiet:  # a line per finished step: a command that fails at once prints its error alone
                head = f"{self.label}: " if self.label else ""
                log.info("%s%s done in %.1f s (step %d of %d)", head, self._current, seconds,
                         min(self._done, max(self._total, 1)), self._total)
        self._current, self._start = name, now
        if name is not None and self.bar is not None:
            self.bar.set_description_str(name)

    stage = step  # the run's word for it

    def close(self, failed: bool = False) -> None:
        """End the last step; `failed`: it did not finish (no "done" line, no timing)."""
        if failed:
            self._current = None
        self.step(None)
        if self.bar is not None:
            self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, traceback):
        self.close(failed=exc_type is not None)


class _LogBar:
    """The off-terminal stand-in of a tqdm bar: a log line at most every :data:`LOG_EVERY` seconds."""

    def __init__(self, iterable, total, desc, unit, quiet, initial: int = 0):
        self.iterable, self.desc, self.unit, self.quiet = iterable, desc, unit, quiet
        self.total = total if total is not None else (len(iterable) if hasattr(iterable, "__len__") else None)
        self.n = self._first = initial
        self._start = self._last = time.perf_counter()

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.perf_counter()
        if self.quiet or now - self._last < LOG_EVERY:
            return
        self._last = now
        rate = (self.n - self._first) / max(now - self._start, 1e-9)
        if self.total:
            eta = f", ETA {_duration((self.total - self.n) / rate)}" if rate > 0 else ""
            log.info("%s: %d of %d %ss%s", self.desc, self.n, self.total, self.unit, eta)
        else:
            log.info("%s: %d %ss", self.desc, self.n, self.unit)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def bar(iterable=None, *, total: int | None = None, desc: str = "", unit: str = "it", quiet: bool | None = None,
        initial: int = 0):
    """A bar over the items of a long step: tqdm (rate and ETA) on a terminal, else :class:`_LogBar` (a log
    line at most every 30 s). Iterate over it, or call ``update(n)`` and ``close()``. `quiet` None: as
    :func:`set_quiet` said."""
    quiet = _QUIET[0] if quiet is None else quiet
    if on_terminal() and not quiet:
        from tqdm import tqdm

        return tqdm(iterable, total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, initial=initial)
    return _LogBar(iterable if iterable is not None else (), total, desc, unit, quiet, initial)
