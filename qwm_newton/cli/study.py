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


def _seeds(count: int | None, listed: str | None, count_option: str, list_option: str) -> tuple[int, ...]:
    """Seeds 0..count-1 (default 3) or the comma list ``listed``; not both."""
    from qwm_newton.errors import QwmInputError

    if count is not None and listed is not None:
        raise QwmInputError(f"give {count_option} or {list_option}, not both")
    if listed is not None:
        chosen = _floats(listed, list_option)
        if not all(s.is_integer() for s in chosen):  # nan and inf too
            raise QwmInputError(f"{list_option} takes a comma list of integers, not '{listed}'")
        return tuple(int(s) for s in chosen)
    if count is not None and count < 1:
        raise QwmInputError(f"{count_option} must be positive, not {count}")
    return tuple(range(3 if count is None else count))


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


@study_app.command("open-loop")
@handles_input_errors
def open_loop_cmd(
    checkpoint: Path = typer.Argument(..., help="A QWM checkpoint (.safetensors)."),
    out: Path = typer.Option(..., "-o", "--out", help="Folder for open_loop.npz, .json, .md and the figures."),
    robots: str | None = typer.Option(None, "--robots", help="Comma list of robot ids or stage paths; default: the cohort and the holdout."),
    context: int = typer.Option(5, "--context", help="Steps filtered through the posterior before the open-loop rollout."),
    horizon: int = typer.Option(85, "--horizon", help="Steps predicted open loop from the recorded actions alone."),
    num_envs: int = typer.Option(16, "--num-envs", help="Recorded sequences (envs) per robot."),
    channels: str = typer.Option("lin_vel_x,lin_vel_y,ang_vel_z,joint_pos_FL_knee", "--channels",
                                 help="Comma list of observation channels to draw, e.g. lin_vel_x, ang_vel_z, joint_pos_FL_knee."),
    seed: int = typer.Option(0, "--seed"),
    device: str = typer.Option("cpu", "--device"),
    nominal: bool = typer.Option(False, "--nominal", help="Turn domain randomisation off."),
) -> None:
    """Predicted vs true trajectories of a few channels and NMSE against horizon per robot (the world model open loop)."""
    from qwm_newton.devices import resolve_device
    from qwm_newton.eval.studies.open_loop import OpenLoopConfig, open_loop, write_outputs
    from qwm_newton.robots.cohort import split_robot_list

    config = OpenLoopConfig(context=context, horizon=horizon, num_envs=num_envs, seed=seed, randomize=not nominal,
                            channels=tuple(c.strip() for c in channels.split(",") if c.strip()))
    results, arrays = open_loop(checkpoint, split_robot_list(robots) or None, config, device=resolve_device(device))
    for path in write_outputs(results, arrays, out):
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


@study_app.command("unmodeled-dynamics")
@handles_input_errors
def unmodeled_dynamics_cmd(
    checkpoints: list[Path] | None = typer.Argument(None, help="Checkpoints of any algorithm (.safetensors), in table order."),
    out: Path = typer.Option(..., "-o", "--out", help="Folder for unmodeled_dynamics.json, .md, .npz and .png."),
    robots: str | None = typer.Option(None, "--robots", help="Comma list of robot ids or stage paths; default: the first checkpoint's holdout, else cohort."),
    attenuations: str = typer.Option("0,0.1,0.2", "--attenuations", help="Torque attenuations eta, each in [0, 1): the true torque is (1 - eta) tau."),
    payloads: str = typer.Option("0,0.1,0.2", "--payloads", help="Trunk payloads as fractions of each robot's nominal mass, each >= 0."),
    payload_com: str = typer.Option("0,0,0.05", "--payload-com", help="Where the payload sits in the base frame: x,y,z (m)."),
    seeds: int = typer.Option(3, "--seeds", help="Number of seeds, 0..N-1."),
    num_envs: int = typer.Option(32, "--num-envs", help="Envs per robot and run (one open-loop window each)."),
    steps: int = typer.Option(1000, "--steps", help="Closed-loop control steps per run (1000 = one full episode)."),
    warmup: int = typer.Option(100, "--warmup", help="Steps before the open-loop window."),
    context: int = typer.Option(5, "--context", help="Window steps the world model filters before predicting."),
    horizon: int = typer.Option(45, "--horizon", help="Steps predicted open loop."),
    device: str = typer.Option("cpu", "--device"),
    randomize: bool = typer.Option(False, "--randomize", help="Domain randomisation of the true robot (off: nominal but for the perturbation)."),
) -> None:
    """Torque attenuation and trunk payload with mu nominal: closed-loop episode length, and open-loop NMSE of the world
    model beside the Analytical-mu predictor (the nominal robot simulated from the true state)."""
    from qwm_newton.devices import resolve_device
    from qwm_newton.eval.studies.unmodeled_dynamics import UnmodeledDynamicsConfig, unmodeled_dynamics, write_outputs
    from qwm_newton.robots.cohort import split_robot_list

    config = UnmodeledDynamicsConfig(
        attenuations=_floats(attenuations, "--attenuations"), payloads=_floats(payloads, "--payloads"),
        payload_com=_floats(payload_com, "--payload-com"), seeds=_seeds(seeds, None, "--seeds", "--seed-list"),
        num_envs=num_envs, steps=steps, warmup=warmup, context=context, horizon=horizon, randomize=randomize,
    )
    results, arrays = unmodeled_dynamics(checkpoints or [], split_robot_list(robots) or None, config, device=resolve_device(device))
    for path in write_outputs(results, arrays, out):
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
    from qwm_newton.eval.studies.zero_shot import ZeroShotConfig, write_outputs, zero_shot
    from qwm_newton.robots.cohort import split_robot_list

    chosen = _seeds(seeds, seed_list, "--seeds", "--seed-list")
    config = ZeroShotConfig(seeds=chosen, num_envs=num_envs, steps=steps, randomize=not nominal)
    results = zero_shot(checkpoints or [], split_robot_list(robots) or None, config, specialists=specialist or [],
                        device=resolve_device(device))
    for path in write_outputs(results, out):
        typer.echo(f"wrote {path}")


@study_app.command("leave-one-out")
@handles_input_errors
def leave_one_out_cmd(
    out: Path = typer.Option(..., "-o", "--out", help="Folder of the runs (holdout_<robot>/) and leave_one_out.json/.md."),
    algo: str = typer.Option("qwm", "--algo", help="The algorithm trained once per holdout (qwm train --algo)."),
    holdouts: str = typer.Option("anymal_d,go1,b2", "--holdouts", help="Comma list of the robots held out, one run each."),
    cohort: str = typer.Option("all", "--cohort", help="The training cohort before each holdout is removed."),
    steps: int | None = typer.Option(None, "--steps", help="Env steps per run (default: qwm train's)."),
    num_envs: int | None = typer.Option(None, "--num-envs", help="Envs per run (default: qwm train's)."),
    seed: int = typer.Option(0, "--seed", help="Training seed of every run."),
    train_args: str = typer.Option("", "--train-args", help="Further qwm train options, quoted, e.g. '--preset smoke'."),
    specialist: list[Path] | None = typer.Option(None, "--specialist", help="Reward reference(s) of the zero-shot scores."),
    eval_seeds: int | None = typer.Option(None, "--eval-seeds", help="Evaluation seeds 0..N-1 (default 3)."),
    eval_seed_list: str | None = typer.Option(None, "--eval-seed-list", help="Comma list of evaluation seeds instead."),
    eval_envs: int = typer.Option(128, "--eval-envs", help="Envs per robot and evaluation seed."),
    eval_steps: int = typer.Option(1000, "--eval-steps", help="Control steps per evaluation."),
    device: str = typer.Option("cpu", "--device"),
) -> None:
    """Train ALGO once per held-out robot and score each run zero-shot on it; resumable per holdout."""
    import shlex

    from qwm_newton.devices import resolve_device
    from qwm_newton.eval.studies.leave_one_out import LeaveOneOutConfig, leave_one_out, write_outputs
    from qwm_newton.robots.cohort import split_robot_list

    config = LeaveOneOutConfig(
        algo=algo, holdouts=tuple(split_robot_list(holdouts)), cohort=cohort, steps=steps, num_envs=num_envs, seed=seed,
        train_args=tuple(shlex.split(train_args)), eval_seeds=_seeds(eval_seeds, eval_seed_list, "--eval-seeds", "--eval-seed-list"),
        eval_envs=eval_envs, eval_steps=eval_steps, specialists=tuple(str(s) for s in specialist or ()),
    )
    results = leave_one_out(config, out, device=resolve_device(device))
    for path in write_outputs(results, out):
        typer.echo(f"wrote {path}")
