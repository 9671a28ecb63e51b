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


@study_app.command("latents")
@handles_input_errors
def latents_cmd(
    checkpoint: Path = typer.Argument(..., help="A QWM checkpoint (.safetensors)."),
    out: Path = typer.Option(..., "-o", "--out", help="Folder for latents.json, .md, latents_embeddings.npz and the figures."),
    robots: str | None = typer.Option(None, "--robots", help="Comma list of robot ids or stage paths; default: the cohort and the holdout."),
    trajectories: int = typer.Option(128, "--trajectories", help="Trajectories (envs) per robot."),
    steps: int = typer.Option(32, "--steps", help="Recorded control steps per trajectory."),
    warmup: int = typer.Option(50, "--warmup", help="Control steps run before recording (not recorded)."),
    tsne_perplexity: float = typer.Option(30.0, "--tsne-perplexity", help="t-SNE perplexity, clipped to (samples - 1) / 3."),
    max_points: int = typer.Option(4000, "--max-points", help="Most samples t-SNE embeds (a seeded subsample beyond)."),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("cpu", "--device"),
    nominal: bool = typer.Option(False, "--nominal", help="Turn domain randomisation off."),
) -> None:
    """PCA, t-SNE, silhouette and between-robot variance of the world model's posterior (h, z) on every robot."""
    from qwm_newton.devices import resolve_device
    from qwm_newton.eval.studies.latents import LatentsConfig, latents, write_outputs
    from qwm_newton.robots.cohort import split_robot_list

    config = LatentsConfig(trajectories=trajectories, steps=steps, warmup=warmup, seed=seed, tsne_perplexity=tsne_perplexity,
                           max_points=max_points, randomize=not nominal)
    results, embeddings = latents(checkpoint, split_robot_list(robots) or None, config, device=resolve_device(device))
    for path in write_outputs(results, embeddings, out):
        typer.echo(f"wrote {path}")


@study_app.command("zero-shot")
@handles_input_errors
def zero_shot_cmd(
    checkpoints: list[Path] | None = typer.Argument(None, help="Checkpoints of any algorithm (.safetensors), in table order."),
    out: Path = typer.Option(..., "-o", "--out", help="Folder for zero_shot.json, .md and .png."),
    robots: str | None = typer.Option(None, "--robots", help="Comma list of robot ids or stage paths; default: the first checkpoint's holdout."),
    specialist: list[Path] | None = typer.Option(
        None, "--specialist", help="Reward reference: a specialist of the held-out robot (or any checkpoint); once per robot, or once for all."
    ),
    seeds: int | None = typer.Option(None, "--seeds", help="Number of seeds, 0..N-1 (default 3)."),
    seed_list: str | None = typer.Option(None, "--seed-list", help="Comma list of seeds instead of --seeds, e.g. 0,1,2."),
    num_envs: int = typer.Option(128, "--num-envs", help="Envs per robot and seed."),
    steps: int = typer.Option(1000, "--steps", help="Control steps per run (1000 = one full episode)."),
    device: str = typer.Option("cpu", "--device"),
    nominal: bool = typer.Option(False, "--nominal", help="Turn domain randomisation off."),
) -> None:
    """Zero-shot table: episode length, reward (% of --specialist), e_xy and e_yaw on held-out robots, mean ± std over seeds."""
    from qwm_newton.devices import resolve_device
    from qwm_newton.errors import QwmInputError
    from qwm_newton.eval.studies.zero_shot import ZeroShotConfig, write_outputs, zero_shot
    from qwm_newton.robots.cohort import split_robot_list

    if seeds is not None and seed_list is not None:
        raise QwmInputError("give --seeds or --seed-list, not both")
    if seed_list is not None:
        chosen = _floats(seed_list, "--seed-list")
        if not all(s.is_integer() for s in chosen):  # nan and inf too
            raise QwmInputError(f"--seed-list takes a comma list of integers, not '{seed_list}'")
        chosen = tuple(int(s) for s in chosen)
    else:
        if seeds is not None and seeds < 1:
            raise QwmInputError(f"--seeds must be positive, not {seeds}")
        chosen = tuple(range(3 if seeds is None else seeds))
    config = ZeroShotConfig(seeds=chosen, num_envs=num_envs, steps=steps, randomize=not nominal)
    results = zero_shot(checkpoints or [], split_robot_list(robots) or None, config, specialists=specialist or [],
                        device=resolve_device(device))
    for path in write_outputs(results, out):
        typer.echo(f"wrote {path}")
