"""``qwm study ...``: the paper's studies on any checkpoint, each writing JSON, a Markdown table and figures
into ``--out`` (:mod:`qwm_newton.eval.studies`)."""

from __future__ import annotations

from pathlib import Path

import typer

from qwm_newton.cli.app import app, handles_input_errors

study_app = typer.Typer(help="The paper's studies on any checkpoint (JSON, a Markdown table and figures per study).",
                        no_args_is_help=True)
app.add_typer(study_app, name="study")


def _floats(text: str, option: str) -> tuple[float, ...]:
    from qwm_newton.errors import QwmInputError

    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise QwmInputError(f"{option} takes a comma list of numbers, not '{text}'") from None


@study_app.command("mu-perturbation")
@handles_input_errors
def mu_perturbation_cmd(
    checkpoint: Path = typer.Argument(..., help="A checkpoint of any algorithm (.safetensors)."),
    out: Path = typer.Option(..., "-o", "--out", help="Folder for mu_perturbation.json, .md and .png."),
    robots: str | None = typer.Option(None, "--robots", help="Comma list of robot ids or stage paths; default: the holdout, else the cohort."),
    deltas: str = typer.Option("0.05,0.1,0.2", "--deltas", help="Half-widths of the relative mu noise, each in [0, 1)."),
    draws: int = typer.Option(20, "--draws", help="Perturbations per robot and delta."),
    envs_per_draw: int = typer.Option(4, "--envs-per-draw", help="Envs that see each perturbation."),
    steps: int = typer.Option(1000, "--steps", help="Control steps per run (1000 = one full episode)."),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("cpu", "--device"),
    nominal: bool = typer.Option(False, "--nominal", help="Turn domain randomisation off."),
) -> None:
    """Multiplicative noise on the mu the policy is shown (the robot unchanged): episode length and reward retained."""
    from qwm_newton.devices import resolve_device
    from qwm_newton.eval.studies.mu_perturbation import MuPerturbationConfig, mu_perturbation, write_outputs
    from qwm_newton.robots.cohort import split_robot_list

    config = MuPerturbationConfig(
        deltas=_floats(deltas, "--deltas"), draws=draws, envs_per_draw=envs_per_draw, steps=steps, seed=seed, randomize=not nominal
    )
    results = mu_perturbation(checkpoint, split_robot_list(robots) or None, config, device=resolve_device(device))
    for path in write_outputs(results, out):
        typer.echo(f"wrote {path}")
