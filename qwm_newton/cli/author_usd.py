"""``qwm author-usd``: write a canonical-template USD stage from an MJCF/URDF description."""

from __future__ import annotations

from pathlib import Path

import typer

from qwm_newton.cli.app import app, handles_input_errors


@app.command("author-usd")
@handles_input_errors
def author_usd(
    description: Path = typer.Argument(..., help="Robot description (.urdf, or MJCF .xml)."),
    out: Path = typer.Option(..., "-o", "--out", help="Output stage (.usda)."),
    actuators: Path | None = typer.Option(
        None, "--actuators", help="Actuator facts JSON (schema of shared/robots/actuators.json)."
    ),
    robot_id: str | None = typer.Option(None, "--robot-id", help="Robot id (default: the output file's stem)."),
    stiffness: float | None = typer.Option(None, "--stiffness", help="PD stiffness for every joint (N m/rad)."),
    damping: float | None = typer.Option(None, "--damping", help="PD damping for every joint (N m s/rad)."),
    effort_limit: float | None = typer.Option(None, "--effort-limit", help="Torque limit for every joint (N m)."),
    base_height: float | None = typer.Option(None, "--base-height", help="Nominal spawn base height (m)."),
    stance: str | None = typer.Option(
        None, "--stance", help="Default pose HIP,THIGH,KNEE in rad for the left legs, mirrored onto the right "
        "(e.g. 0,0.8,-1.5); default: the sources', else each foot under its hip at 0.7 of the leg's reach."
    ),
) -> None:
    """Author a canonical-template stage: 13 bodies, 12 revolute joints, primitive colliders."""
    from rich.console import Console

    from qwm_newton.errors import QwmInputError
    from qwm_newton.robots.authoring import ActuatorOverrides, author_stage

    if out.suffix != ".usda":
        raise QwmInputError("output must be a .usda file", path=str(out))
    angles = None
    if stance is not None:
        try:
            angles = tuple(float(v) for v in stance.split(","))
        except ValueError:
            raise QwmInputError(f"--stance must be three numbers HIP,THIGH,KNEE in rad, not '{stance}'") from None
        if len(angles) != 3:
            raise QwmInputError(f"--stance must be three numbers HIP,THIGH,KNEE in rad, not '{stance}'")
    overrides = ActuatorOverrides(
        stiffness=stiffness, damping=damping, effort_limit=effort_limit, base_height=base_height, stance=angles
    )
    robot = author_stage(description, out, actuators=actuators, robot_id=robot_id, overrides=overrides)
    total = sum(b.mass for b in robot.bodies.values())
    console = Console()
    console.print(
        f"wrote [bold]{out}[/bold]: {robot.robot_id}, 13 bodies, 12 joints, {total:.4f} kg, "
        f"base height {robot.nominal_base_height:.3f} m (touchdown {robot.touchdown_base_height:.3f} m)"
    )
    for note in robot.notes:
        console.print(f"  note: {note}", highlight=False)
