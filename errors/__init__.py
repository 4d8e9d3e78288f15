"""One base for the project's foreseeable errors, and the one boundary every tool's main goes through.

A foreseeable failure (a bad bundle, scene, limits file, calibration set, a bus that will not open)
raises a TiwmError subclass where it is found. The tool's boundary prints it as one line,
`PROG: error: ...`, and exits 2, as cantools' `_main` does; nothing else is caught there, so a bug
still shows its traceback. TIWM_DEBUG=1 lets every traceback through.
"""

from __future__ import annotations

import functools
import os
import sys
from collections.abc import Callable

EXIT_ERROR = 2  # argparse's code for a usage error; ours for every foreseeable one


class TiwmError(Exception):
    """A foreseeable failure, told to the user in one line."""


def boundary(prog: str, also: tuple[type[BaseException], ...] = ()) -> Callable:
    """Wrap a tool's `main(argv) -> int`: TiwmError, OSError (a missing or unwritable file, a refused
    socket) and the tool's own `also` (a library's error, such as python-can's CanError) become one
    line on stderr and exit code 2."""
    foreseeable: tuple[type[BaseException], ...] = (TiwmError, OSError, *also)

    def wrap(main: Callable[..., int]) -> Callable[..., int]:
        @functools.wraps(main)
        def run(argv: list[str] | None = None) -> int:
            try:
                return main(argv)
            except foreseeable as exc:
                if os.environ.get("TIWM_DEBUG"):
                    raise
                print(f"{prog}: error: {describe(exc)}", file=sys.stderr, flush=True)
                return EXIT_ERROR

        return run

    return wrap


def describe(exc: BaseException) -> str:
    """The error's own words; a library's error also names its type, which the words often lack."""
    text = str(exc) or type(exc).__name__
    return text if isinstance(exc, TiwmError) else f"{type(exc).__name__}: {text}"
