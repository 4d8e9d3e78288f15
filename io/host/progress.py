"""Progress bars on a terminal only; a one-line summary where the output is a log.

tqdm's `\\r` updates turn a log file into dozens of overwritten lines per bar, so off a terminal
a bar prints nothing while it runs and one line when it closes: what it counted, in how long.
"""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, iterable=None, total: int | None = None, desc: str = "", enabled: bool = True, initial: int = 0):
        self.iterable, self.total, self.desc, self.n = iterable, total, desc, initial
        self.enabled = enabled
        self.postfix: dict = {}
        self._t0 = time.monotonic()
        self._bar = None
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(
                total=total if total is not None else _len(iterable),
                desc=desc,
                leave=False,
                dynamic_ncols=True,
                initial=initial,
            )

    def update(self, n: int = 1) -> None:
        self.n += n
        if self._bar is not None:
            self._bar.update(n)

    def set_postfix(self, **values) -> None:
        self.postfix = values
        if self._bar is not None:
            self._bar.set_postfix(**values)

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.enabled and self.desc:
            of = f" of {self.total}" if self.total else ""
            extra = "".join(f", {k} {v}" for k, v in self.postfix.items())
            print(
                f"{self.desc}: {self.n}{of} in {time.monotonic() - self._t0:.1f} s{extra}", file=sys.stderr, flush=True
            )
        self.enabled = False

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _len(iterable):
    try:
        return len(iterable)
    except TypeError:
        return None
