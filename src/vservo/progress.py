"""Saying what a long command is doing: a tqdm bar on a terminal, a line per stage otherwise (a log, a
pipe, CI), and Ctrl-C for a single run (stop at the next step, keep what ran)."""

from __future__ import annotations

import signal
import sys
import threading
import time
from typing import Any

from tqdm import tqdm

LONG_S = 2.0  # a command that has worked this long says what it is doing


class RunProgress:
    """Progress of one simulation (a tqdm bar over simulated time on a terminal, one line at the start and
    the end otherwise, nothing for runs under 2 s) and its Ctrl-C: the first stops the run at the next
    step (its status ``interrupted``), a second one aborts at once."""

    def __init__(self, name: str, dt: float, enabled: bool = True) -> None:
        self.name, self.dt, self.enabled = name, dt, enabled
        self.interrupted = False
        self.bar: Any = None
        self.t0 = 0.0
        self._old: Any = None
        self._said = False

    def __enter__(self) -> RunProgress:
        self.t0 = time.monotonic()
        if threading.current_thread() is threading.main_thread():  # handlers: main thread only
            self._old = signal.signal(signal.SIGINT, self._sigint)
        return self

    def _sigint(self, signum: int, frame: Any) -> None:
        self.interrupted = True
        signal.signal(signal.SIGINT, self._old or signal.default_int_handler)  # a second Ctrl-C aborts

    def step(self, k: int, n: int) -> bool:
        if self.interrupted:
            return False
        if not self.enabled or k % 10:
            return True
        elapsed = time.monotonic() - self.t0
        if self.bar is None and not self._said and elapsed > LONG_S:  # only runs that take a while say so
            if sys.stderr.isatty():
                self.bar = tqdm(total=round(n * self.dt, 2), desc=self.name, unit="sim s", dynamic_ncols=True,
                                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.2f}/{total:.2f} sim s "
                                           "[{elapsed}<{remaining}]")
            else:
                print(f"vservo run: simulating {self.name}, up to {n * self.dt:g} s of simulated time "
                      f"(at {k * self.dt:.2f} s after {elapsed:.0f} s)", file=sys.stderr, flush=True)
            self._said = True
        if self.bar is not None:
            self.bar.n = round(k * self.dt, 2)
            self.bar.refresh()
        return True

    def __exit__(self, *exc: object) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        if self.bar is not None:
            self.bar.close()
        elif self._said:
            print(f"vservo run: {self.name} simulated", file=sys.stderr, flush=True)


class LineProgress:
    """tqdm's update / set_postfix / close for a stderr that is not a terminal: a line when the work
    starts, one at most every ``every_s`` seconds while it goes on, and one at the end."""

    def __init__(self, total: int, desc: str, unit: str = "run", every_s: float = 10.0) -> None:
        self.total, self.desc, self.unit, self.every_s = total, desc, unit, every_s
        self.n = 0
        self.postfix = ""
        self.t0 = self.last = time.monotonic()
        self._say(f"{total} {unit}(s) to do")

    def _say(self, text: str) -> None:
        print(f"vservo: {self.desc}: {text}", file=sys.stderr, flush=True)

    def update(self, n: int = 1) -> None:
        self.n += n
        now = time.monotonic()
        if now - self.last >= self.every_s and self.n < self.total:
            self.last = now
            self._say(f"{self.n}/{self.total} {self.unit}(s) done after {now - self.t0:.0f} s{self.postfix}")

    def set_postfix(self, refresh: bool = False, **values: Any) -> None:
        self.postfix = "".join(f", {k} {v}" for k, v in values.items())

    def close(self) -> None:
        self._say(f"{self.n}/{self.total} {self.unit}(s) done in {time.monotonic() - self.t0:.1f} s{self.postfix}")


def progress_bar(total: int, desc: str, unit: str = "run") -> Any:
    """A tqdm bar when stderr is a terminal, else a :class:`LineProgress` (lines a log can keep)."""
    if sys.stderr.isatty():
        return tqdm(total=total, desc=desc, unit=unit, dynamic_ncols=True, smoothing=0.1)
    return LineProgress(total, desc, unit)
