"""``qwm report``: one Markdown page (and its figures) from study folders, training runs and ``qwm eval --json``
files (:mod:`qwm_newton.eval.report`)."""

from __future__ import annotations

from pathlib import Path

import typer

from qwm_newton.cli.app import app, handles_input_errors


@app.command("report")
@handles_input_errors
def report_cmd(
    inputs: list[Path] | None = typer.Argument(
        None, help="Study folders (qwm study -o DIR), training run folders (qwm train --out RUN) or qwm eval --json files, in page order."
    ),
    out: Path = typer.Option(..., "-o", "--out", help="Folder for report.md and the figures it links (figures/)."),
    title: str = typer.Option("Report", "--title", help="The page's title."),
) -> None:
    """Assemble the tables and figures of studies, runs and evaluations into one Markdown page, each section saying
    which checkpoint, seeds and device produced its numbers."""
    from qwm_newton.eval.report import build_report

    page = build_report(inputs or [], out, title=title)
    typer.echo(f"wrote {page}")
