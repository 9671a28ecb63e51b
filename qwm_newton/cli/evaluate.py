"""``qwm eval`` (zero-shot evaluation of any checkpoint) and ``qwm export`` (frozen TorchScript or ONNX policy)."""

from __future__ import annotations

from pathlib import Path

import typer

from qwm_newton.cli.app import app, handles_input_errors


@app.command("eval")
@handles_input_errors
def evaluate_cmd(
    checkpoint: Path = typer.Argument(..., help="A checkpoint of any algorithm (.safetensors)."),
    robots: str | None = typer.Option(None, "--robots", help="Comma list of robot ids or stage paths; default: the holdout, else the cohort."),
    num_envs: int = typer.Option(16, "--num-envs"),
    steps: int = typer.Option(1000, "--steps", help="Control steps to run (1000 = one full episode)."),
    device: str = typer.Option("cpu", "--device"),
    seed: int = typer.Option(0, "--seed"),
    effort_scale: float = typer.Option(1.0, "--effort-scale", help="Multiply every joint torque (actuator attenuation)."),
    payload: float = typer.Option(0.0, "--payload", help="Add this fraction of each robot's mass to its trunk."),
    nominal: bool = typer.Option(False, "--nominal", help="Turn domain randomisation off."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """Evaluate a trained policy (QWM or PPO variants) per robot; a held-out robot is zero-shot."""
    from rich import box
    from rich.console import Console
    from rich.table import Table

    from qwm_newton.devices import resolve_device
    from qwm_newton.errors import QwmInputError
    from qwm_newton.eval.evaluate import evaluate, reports_to_json
    from qwm_newton.robots.cohort import split_robot_list

    if steps < 1 or num_envs < 1:
        raise QwmInputError("--steps and --num-envs must be positive")
    chosen = split_robot_list(robots) or None
    reports, ckpt = evaluate(
        checkpoint, chosen, num_envs=num_envs, steps=steps, seed=seed, device=resolve_device(device),
        effort_scale=effort_scale, payload=payload, randomize=not nominal, progress=not as_json,
    )
    if as_json:
        typer.echo(reports_to_json(reports, ckpt, checkpoint=str(checkpoint), seed=seed, device=resolve_device(device), steps=steps,
                                   num_envs=num_envs, effort_scale=effort_scale, payload=payload, randomize=not nominal))
        return
    # narrow enough for 80 columns: short headers explained in the caption, no vertical rules, no cell cut;
    # the out-of-range mu features are listed below the table
    table = Table(
        title=f"{ckpt.algo} trained on {', '.join(ckpt.cohort)}",
        caption="seen: in the training cohort (no: zero-shot); "
        f"ended: episodes that finished (fall or time-out) within {steps} steps; mean len: steps, over ended "
        "episodes and running ones at their current length; falls: falls / episodes started; "
        "vel err: mean |v_xy - cmd| (m/s); lin/yaw: the velocity and yaw-rate tracking terms' share of their maximum; "
        "rew/step: reward per step, dt-scaled",
        box=box.SIMPLE_HEAD,
        pad_edge=False,
        collapse_padding=True,
    )
    for col in ("robot", "seen", "envs", "ended", "mean len", "falls", "rew/step", "vel err", "lin/yaw"):
        table.add_column(col, no_wrap=True, min_width=len(col), justify="left" if col in ("robot", "seen") else "right")
    for r in reports:
        table.add_row(
            r.robot, "yes" if r.robot in ckpt.cohort else "no", str(r.envs), str(r.episodes),
            f"{r.mean_episode_length:.1f}", f"{r.fall_rate:.2f}", f"{r.mean_step_reward:.4f}", f"{r.velocity_error:.3f}",
            f"{r.tracking_lin_vel:.2f}/{r.tracking_yaw:.2f}",
        )
    console = Console()
    console.print(table)
    for r in reports:
        if r.mu_out_of_range:
            console.print(f"{r.robot}: mu outside the training range: {', '.join(r.mu_out_of_range)}", highlight=False)


@app.command("export")
@handles_input_errors
def export_cmd(
    checkpoint: Path = typer.Argument(..., help="A checkpoint of any algorithm (.safetensors)."),
    out: Path = typer.Option(Path("policy.pt"), "-o", "--out", help="File to write: policy.pt (TorchScript) or policy.onnx (ONNX)."),
    fmt: str | None = typer.Option(None, "--format", help="torchscript or onnx (default: from the suffix of --out, .pt or .onnx)."),
) -> None:
    """Export the deterministic policy as TorchScript or ONNX (metadata embedded as qwm.json)."""
    from qwm_newton.eval.export import export_policy

    path = export_policy(checkpoint, out, fmt)
    typer.echo(f"wrote {path}")


@app.command("open-loop")
@handles_input_errors
def open_loop_cmd(
    checkpoint: Path = typer.Argument(..., help="A QWM checkpoint (.safetensors)."),
    robots: str | None = typer.Option(None, "--robots", help="Comma list of robot ids or stage paths; default: the holdout, else the cohort."),
    num_envs: int = typer.Option(32, "--num-envs", help="Trajectories recorded (spread over the robots)."),
    context: int = typer.Option(5, "--context", help="Steps filtered through the posterior before the open-loop rollout."),
    horizon: int = typer.Option(85, "--horizon", help="Steps predicted open loop from the recorded actions alone."),
    device: str = typer.Option("cpu", "--device"),
    seed: int = typer.Option(0, "--seed"),
    nominal: bool = typer.Option(False, "--nominal", help="Turn domain randomisation off."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON (the NMSE at every step) instead of a table."),
) -> None:
    """Open-loop prediction error of the world model per robot (NMSE; predicting the mean scores 1)."""
    import json
    from dataclasses import asdict

    from rich.console import Console
    from rich.table import Table

    from qwm_newton.devices import resolve_device
    from qwm_newton.eval.fidelity import open_loop_fidelity
    from qwm_newton.robots.cohort import split_robot_list

    reports, ckpt = open_loop_fidelity(
        checkpoint, split_robot_list(robots) or None, num_envs=num_envs, context=context, horizon=horizon,
        seed=seed, device=resolve_device(device), randomize=not nominal, progress=not as_json,
    )
    if as_json:
        typer.echo(json.dumps({"checkpoint": str(checkpoint), "context": context, "horizon": horizon,
                               "robots": [asdict(r) | {"mean_nmse": r.mean_nmse} for r in reports]}))
        return
    shown = sorted({h for h in (1, 10, 45, 85, horizon) if h <= horizon})
    table = Table(title=f"open-loop NMSE, context {context}, {ckpt.algo} trained on {', '.join(ckpt.cohort)}")
    for col in ("robot", "seen", "traj", *(f"step {h}" for h in shown), "mean"):
        table.add_column(col)
    for r in reports:
        table.add_row(
            r.robot, "yes" if r.robot in ckpt.cohort else "zero-shot", str(r.trajectories),
            *(f"{r.nmse[h - 1]:.3f}" for h in shown), f"{r.mean_nmse:.3f}",
        )
    Console().print(table)
