"""The ``qwm`` command line in-process for tests: the Typer app with every command registered (:func:`qwm_app`), and
one call that runs it (:func:`invoke_qwm`). Shared by every test that goes through the CLI."""

from __future__ import annotations

from collections.abc import Sequence
from os import PathLike

from typer.testing import CliRunner


def qwm_app():
    """:data:`qwm_newton.cli.app.app` with every command registered (``register_commands``, idempotent). Imported on
    call, so that collecting a test module loads no command module."""
    from qwm_newton.cli.app import app, register_commands

    register_commands()
    return app


def invoke_qwm(args: Sequence[str | PathLike], **kwargs):
    """``qwm ARGS`` in-process: ``CliRunner().invoke`` of :func:`qwm_app` with ``args`` as strings (a path may be
    given as such) and its keywords (``env``, ``input``, ``catch_exceptions``); returns the click ``Result``."""
    if isinstance(args, str):
        raise TypeError("invoke_qwm takes the arguments as a list, not one string")
    return CliRunner().invoke(qwm_app(), [str(arg) for arg in args], **kwargs)
