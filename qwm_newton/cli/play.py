"""``qwm play``: an exported policy in closed loop in MuJoCo (the robot's description) or the Newton scene."""

from __future__ import annotations

from pathlib import Path

import typer

from qwm_newton.cli.app import app, handles_input_errors


@app.command("play")
@handles_input_errors
def play_cmd(
    policy: Path = typer.Argument(..., help="An exported policy (qwm export): policy.pt (TorchScript) or policy.onnx."),
    robot: str = typer.Option(..., "--robot", help="Robot id in the policy's metadata (e.g. go1)."),
    description: Path | None = typer.Option(
        None, "--description", help="The robot's MJCF (.xml) or URDF: what --engine mujoco simulates and every video renders."
    ),
    engine: str = typer.Option("mujoco", "--engine", help="mujoco, newton, or both (mujoco,newton): one report each."),
    command: str | None = typer.Option(None, "--command", help="Constant command vx,vy,yaw (m/s, m/s, rad/s); default 0.5,0,0."),
    commands: Path | None = typer.Option(None, "--commands", help="Timed commands: JSON or CSV segments of start (s), vx, vy, yaw."),
    seconds: float = typer.Option(10.0, "--seconds", help="Length of the run (s); control at 50 Hz."),
    video: Path | None = typer.Option(None, "--video", help="Write the run as out.mp4 or out.gif (per engine: out_<engine>.mp4)."),
    fps: int = typer.Option(30, "--fps", help="Video frame rate (frames = seconds x fps)."),
    width: int = typer.Option(640, "--width", help="Video width (pixels, even)."),
    height: int = typer.Option(480, "--height", help="Video height (pixels, even)."),
    passive: str = typer.Option(
        "keep", "--passive", help="MuJoCo: keep the description's joint damping/friction loss, or 'off' (the training scene has none)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """Run an exported policy sim-to-sim: per command segment, tracking error, falls and base height."""
    from qwm_newton.eval.mujoco_robot import prefer_headless_gl

    prefer_headless_gl()  # before anything imports mujoco
    from rich import box
    from rich.console import Console
    from rich.table import Table

    from qwm_newton.eval.play import FALL_RULE, check_video, command_schedule, parse_engines, play, reports_to_json

    engines = parse_engines(engine)
    segments = command_schedule(command, commands, seconds)
    spec = check_video(video, fps, width, height)
    reports = play(
        policy, robot, engines=engines, segments=segments, seconds=seconds, description=description, video=spec,
        passive=passive, progress=not as_json,
    )
    if as_json:
        typer.echo(reports_to_json(reports))
        return
    console = Console()
    for r in reports:
        table = Table(
            title=f"{r.algo} policy {policy.name} on {robot} in {r.engine}, {seconds:g} s",
            caption="t: segment start-end (s); cmd: vx, vy (m/s), yaw rate (rad/s); measured: their means; "
            "vel err: mean |v_xy - cmd| (m/s); yaw err: mean |yaw rate - cmd| (rad/s); height: mean base height (m)",
            box=box.SIMPLE_HEAD,
            pad_edge=False,
            collapse_padding=True,
        )
        for col in ("t (s)", "cmd", "measured", "vel err", "yaw err", "falls", "height"):
            table.add_column(col, no_wrap=True, min_width=len(col), justify="left" if col == "t (s)" else "right")
        for s in r.segments:
            table.add_row(
                f"{s.start:g}-{s.end:g}", ",".join(f"{v:.2f}" for v in s.command),
                ",".join(f"{v:.2f}" for v in s.mean_velocity), f"{s.velocity_error:.3f}", f"{s.yaw_rate_error:.3f}",
                f"[bold red]{s.falls}[/]" if s.falls else "0", f"{s.mean_base_height:.3f}",
            )
        console.print(table)
        verdict = f"[bold red]{r.falls} fall{'s' if r.falls != 1 else ''}[/]" if r.falls else "no fall"
        console.print(f"{r.engine}: {verdict} in {r.seconds:g} s", highlight=False)
        for note in r.notes:
            console.print(f"  {note}", highlight=False, markup=False)
        if r.video:
            console.print(f"  video: {r.video}", highlight=False, markup=False)
    if len(reports) > 1 and len({r.falls > 0 for r in reports}) > 1:
        counts = ", ".join(f"{r.engine} {r.falls}" for r in reports)
        console.print(f"[bold red]the engines disagree: falls {counts}[/]", highlight=False)
    console.print(f"fall: {FALL_RULE}", highlight=False, markup=False)
