"""Shared command-line plumbing: a user error is one line on stderr and exit code 2, never a traceback.

:class:`UsageError` is the library's way of saying "the user asked for something that cannot be
done" (a bad setting, a run folder that does not match); it depends on nothing else of the package,
so any layer may raise it and every command prints it the same way."""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Callable


class UsageError(ValueError):
    """A user mistake reported as one line on stderr with exit code 2."""


USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, FileExistsError, MemoryError)
"""Exceptions that mean bad input (unknown task, camera, encoder, path, a checkpoint that does not
match, not enough memory); anything else is a bug and keeps its traceback."""


def _terminated(signum, frame) -> None:
    raise KeyboardInterrupt


def run_cli(prog: str, fn: Callable[[], object], interrupted: str | Callable[[], str] = "interrupted") -> int:
    """Run ``fn`` and return the exit code: 0, 2 for a user error (one line), 130 on Ctrl-C or a
    ``kill`` (SIGTERM takes the Ctrl-C path, so the command closes what it opened, its env workers
    and files, instead of dying with them mid-write).

    ``interrupted`` is the Ctrl-C line, or a function that writes it once ``fn`` has stopped (to name
    what ``fn`` had made by then, such as the run folder to resume)."""
    main = threading.current_thread() is threading.main_thread()
    before = signal.signal(signal.SIGTERM, _terminated) if main else None
    try:
        fn()
    except KeyboardInterrupt:
        message = interrupted() if callable(interrupted) else interrupted
        print(f"{prog}: {message}", file=sys.stderr)
        return 130
    except USER_ERRORS as e:
        lines = str(e).strip().splitlines()
        print(f"{prog}: error: {lines[0] if lines else type(e).__name__}", file=sys.stderr)
        return 2
    finally:
        if main:
            signal.signal(signal.SIGTERM, before)
    return 0
