"""Shared command-line plumbing: one-line errors instead of tracebacks."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError, KeyError, RuntimeError)


def run_cli(fn: Callable[[], T]) -> T:
    """Run ``fn``; a user error (bad task, camera, path, mismatched checkpoint) exits 2 with one line."""
    try:
        return fn()
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    except USER_ERRORS as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"error: {msg}", file=sys.stderr)
        raise SystemExit(2) from None
