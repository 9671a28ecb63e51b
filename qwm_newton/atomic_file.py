"""Atomic output files: write a temporary file beside the target, rename it over the target when done.

Used by every command that writes a user's file (``qwm author-usd``, ``qwm export``); checkpoints
(:mod:`qwm_newton.learning.checkpoint`) follow the same rule with their own permissions step.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

from qwm_newton.errors import QwmInputError


def check_output(out: str | Path, what: str, example: str) -> Path:
    """``out`` as a Path, or a one-line :class:`QwmInputError` if it is a directory (``what``: "stage",
    "policy"; ``example``: a file name to suggest)."""
    out = Path(out)
    if out.is_dir():
        raise QwmInputError(f"is a directory; give the {what}'s file name ({example})", path=str(out))
    return out


@contextlib.contextmanager
def atomic_output(out: Path, what: str, tmp: Path) -> Iterator[Path]:
    """Yield the temporary path ``tmp`` (created empty first, so an output that cannot be written is a
    one-line :class:`QwmInputError` before any work); rename it to ``out`` when the block ends, delete it if
    the block raises."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.touch()
    except OSError as exc:
        raise QwmInputError(f"cannot write the {what} ({exc.strerror or exc})", path=str(out)) from None
    try:
        yield tmp
        tmp.replace(out)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(out: str | Path, text: str, what: str = "output") -> Path:
    """Write ``text`` to ``out`` atomically (a study's JSON or Markdown)."""
    out = Path(out)
    with atomic_output(out, what, out.with_name(f".{out.name}.tmp")) as tmp:
        tmp.write_text(text)
    return out
