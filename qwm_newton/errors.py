"""Error types that the CLI turns into one-line messages and exit code 2."""

from __future__ import annotations


class QwmInputError(Exception):
    """Bad user input: a missing or malformed file, a foreign checkpoint, a bad option.

    The message is one line that names the file (and the prim or key, where there is one).
    The CLI prints it and exits with code 2; library callers can catch it.
    """

    def __init__(self, message: str, *, path: str | None = None, prim: str | None = None):
        self.path = path
        self.prim = prim
        parts = []
        if path is not None:
            parts.append(str(path))
        if prim is not None:
            parts.append(f"prim {prim}")
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)
