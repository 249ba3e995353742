"""What the command line prints: ``--quiet`` (errors only), normal (a line per stage, a progress
bar for long stages on a terminal) and ``--verbose`` (every line a library step reports). On a
terminal a long stage is a tqdm bar with counts, rate and ETA on stderr; elsewhere (CI logs, pipes)
it is a plain line about every tenth of the way and at the end."""

from __future__ import annotations

import sys
import time


class Progress:
    """Counts ``done`` of ``total`` for one stage; see :meth:`Console.progress`."""

    def __init__(self, console: "Console", total: int, desc: str, unit: str):
        self.console, self.total, self.desc, self.unit = console, max(int(total), 0), desc, unit
        self.done, self.t0, self._next = 0, time.perf_counter(), 0
        self.bar = None
        if console.bars and self.total:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True, leave=False)
        self._step = max(1, self.total // 10)

    def update(self, n: int = 1, note: str = "") -> None:
        self.done += n
        if self.bar is not None:
            self.bar.update(n)
            if note:
                self.bar.set_postfix_str(note, refresh=False)
            return
        if self.console.quiet:
            return
        if self.done >= self._next or self.done >= self.total:
            self._next = self.done + self._step
            self.console.say(self.line(note))

    def set(self, done: int, note: str = "") -> None:
        """Move to ``done`` (for callers that report totals, not increments)."""
        if done > self.done:
            self.update(done - self.done, note)

    def line(self, note: str = "") -> str:
        dt = time.perf_counter() - self.t0
        rate = self.done / dt if dt > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 and self.total else 0.0
        pct = f" ({100 * self.done / self.total:.0f}%)" if self.total else ""
        return (f"  {self.desc} {self.done}/{self.total}{pct}, {rate:.2f} {self.unit}/s, ETA {left:.0f} s"
                + (f"; {note}" if note else ""))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
            self.console.say(self.line())

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Console:
    """``say`` for the stage lines, ``detail`` for ``--verbose`` only, ``progress`` for a long stage."""

    def __init__(self, quiet: bool = False, verbose: bool = False, bars: bool | None = None):
        self.quiet, self.verbose = quiet, verbose
        self.bars = (not quiet and not verbose and sys.stderr.isatty()) if bars is None else bars

    @staticmethod
    def of(args) -> "Console":
        return Console(getattr(args, "quiet", False), getattr(args, "verbose", False))

    def say(self, msg: str) -> None:
        if not self.quiet:
            print(msg, flush=True)

    def detail(self, msg: str) -> None:
        if self.verbose:
            print(msg, flush=True)

    def progress(self, total: int, desc: str, unit: str = "item") -> Progress:
        return Progress(self, total, desc, unit)
