"""Typer application behind the ``qwm`` console script.

Every command turns :class:`~qwm_newton.errors.QwmInputError` into a one-line error on
stderr and exit code 2. Heavy packages are imported inside the commands.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable

import typer

app = typer.Typer(
    name="qwm",
    help="Morphology-conditioned world model (QWM) for cross-embodiment quadruped locomotion.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Morphology-conditioned world model (QWM) for cross-embodiment quadruped locomotion."""


def fail(message: str) -> None:
    """Print a one-line error and exit with code 2."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2)


def handles_input_errors(func: Callable) -> Callable:
    """Decorator: QwmInputError (and a missing file) -> one-line error, exit code 2."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        from qwm_newton.errors import QwmInputError

        try:
            return func(*args, **kwargs)
        except QwmInputError as exc:
            fail(str(exc))
        except FileNotFoundError as exc:
            fail(f"{exc.filename}: no such file" if exc.filename else str(exc))

    return wrapper


COMMAND_MODULES: tuple[str, ...] = ("author_usd", "inspect_mu", "train", "evaluate", "play", "study", "report")
"""Modules under ``qwm_newton.cli`` that each register one command on :data:`app`."""


def register_commands() -> None:
    """Import every :data:`COMMAND_MODULES` module, which adds its command to :data:`app` (idempotent). The console
    script does it before parsing; code that invokes :data:`app` itself (a test's ``CliRunner``) calls it first."""
    import importlib

    for name in COMMAND_MODULES:
        importlib.import_module(f"qwm_newton.cli.{name}")


def main() -> None:
    """Console-script entry point."""
    register_commands()
    app(prog_name="qwm")


if __name__ == "__main__":  # pragma: no cover
    # the commands register on the imported module's app, not on this __main__ copy's
    from qwm_newton.cli.app import main as _main

    sys.exit(_main())
