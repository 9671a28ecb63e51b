"""The ``qwm`` command line in-process for tests (:func:`invoke_qwm`), shared by every test that goes through the CLI."""

from __future__ import annotations

from collections.abc import Sequence
from os import PathLike

from typer.testing import CliRunner


def invoke_qwm(args: Sequence[str | PathLike], **kwargs):
    """``qwm ARGS`` in-process: ``CliRunner().invoke`` of :data:`qwm_newton.cli.app.app` with every command registered
    (``register_commands``, idempotent, imported on call so that collecting a test module loads no command module),
    ``args`` as strings (a path may be given as such) and ``CliRunner.invoke``'s keywords (``env``, ``input``,
    ``catch_exceptions``); returns the click ``Result``."""
    if isinstance(args, str):
        raise TypeError("invoke_qwm takes the arguments as a list, not one string")
    from qwm_newton.cli.app import app, register_commands

    register_commands()
    return CliRunner().invoke(app, [str(arg) for arg in args], **kwargs)
