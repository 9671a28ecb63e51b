"""``qwm train``: the world model (default) or a model-free baseline on the heterogeneous cohort.

Several GPUs of one host (:mod:`qwm_newton.learning.distributed`): ``qwm train --gpus N ...`` checks its
arguments, then re-launches itself as ``python -m torch.distributed.run --standalone
--nproc-per-node N -m qwm_newton.cli train ...`` (one process per GPU) and returns the
launcher's exit code; ``torchrun --nproc-per-node N -m qwm_newton.cli train ...`` does the same
by hand (``--gpus`` may then be left out). ``--gpus N`` on a machine with fewer than N CUDA GPUs
is a one-line error with exit code 2, except with ``--device cpu``, which runs N CPU processes on
the gloo backend (for tests and debugging, not for speed).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import typer

from qwm_newton.cli.app import app, handles_input_errors
from qwm_newton.learning.algorithms import ALGOS  # a light module: torch and rsl_rl load on use

"""What ``--algo`` takes: the world model and the model-free baselines of :mod:`qwm_newton.learning.ppo`."""


@app.command("train")
@handles_input_errors
def train(
    cohort: str = typer.Option("all", "--cohort", help="'all' or a comma list of robot ids and stage paths (.usda)."),
    holdout: str | None = typer.Option(None, "--holdout", help="Comma list of robots left out of training."),
    algo: str = typer.Option("qwm", "--algo", help=f"One of: {', '.join(ALGOS)}."),
    robot: str | None = typer.Option(None, "--robot", help="The robot of --algo specialist (an id or a stage path)."),
    preset: str | None = typer.Option(
        None, "--preset", help="World-model preset (paper, smoke, trot, debug); default: trot."
    ),
    ablation: str = typer.Option("full", "--ablation", help="QWM ablation: full, wo_pme, wo_arn, wo_rssm_conditioning, "
                                 "wo_encoder_conditioning, wo_arn_rssm_conditioning, wo_arn_encoder_conditioning, dreamerv3 "
                                 "(plain DreamerV3: no PME, no ARN, DreamerV3's learner without the gait generator)."),
    no_pme: bool = typer.Option(False, "--no-pme", help="QWM ablation switch: no morphology vector anywhere."),
    no_arn: bool = typer.Option(False, "--no-arn", help="QWM ablation switch: no Adaptive Reward Normaliser."),
    no_mu_rssm: bool = typer.Option(False, "--no-mu-rssm", help="QWM ablation switch: mu not fed to the GRU."),
    no_mu_encoder: bool = typer.Option(False, "--no-mu-encoder", help="QWM ablation switch: no morphology tower."),
    steps: int | None = typer.Option(None, "--steps", help="Total env steps (summed over envs)."),
    num_envs: int | None = typer.Option(None, "--num-envs", help="Parallel environments."),
    device: str | None = typer.Option(None, "--device", help="cpu or cuda:N (default: cuda:0 when available)."),
    seed: int = typer.Option(0, "--seed"),
    out: Path = typer.Option(Path("runs/train"), "--out", help="Output folder: checkpoints and TensorBoard logs."),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its latest checkpoint."),
    train_ratio: float | None = typer.Option(None, "--train-ratio", help="QWM: replayed steps per env step."),
    batch_size: int | None = typer.Option(None, "--batch-size", help="QWM: sequences per update (default: the preset's)."),
    compile_mode: str | None = typer.Option(
        None, "--compile", help="QWM: torch.compile the update with this mode (default, reduce-overhead = CUDA graphs, "
        "max-autotune, max-autotune-no-cudagraphs) or none (eager); default: reduce-overhead on one CUDA device, else eager."
    ),
    entropy_coef: float | None = typer.Option(
        None, "--entropy-coef", help="QWM: the actor's entropy bonus (default: the preset's, 3e-5; DreamerV3's is 3e-4)."
    ),
    collect_with: Path | None = typer.Option(
        None, "--collect-with", help="QWM: collect the data with this checkpoint's deterministic policy (any algorithm) instead of "
        "the QWM actor (the world model and its actor still train as usual)."
    ),
    collect_noise: float | None = typer.Option(
        None, "--collect-noise", help="QWM: std of the Gaussian noise on the --collect-with policy's actions (default 0.5)."
    ),
    collect_with_share: float | None = typer.Option(
        None, "--collect-with-share", help="QWM: share of the envs the --collect-with policy drives; the QWM actor drives "
        "the others (default 1: all)."
    ),
    collect_switch_steps: float | None = typer.Option(
        None, "--collect-switch-steps", help="QWM: mean control steps between re-draws of which policy drives each env "
        "(the --collect-with policy with probability --collect-with-share, else the QWM actor), so the replay holds "
        "hand-overs inside episodes (default 0: each env keeps its driver)."
    ),
    collect_noise_spread: bool = typer.Option(
        False, "--collect-noise-spread", help="QWM: spread the --collect-with envs' noise levels evenly from 0 to --collect-noise."
    ),
    noise_correlation: float | None = typer.Option(
        None, "--noise-correlation", help="QWM: step-to-step correlation in [0, 1) of the collection's exploration noise "
        "(AR(1), same per-step distribution; default 0: independent draws)."
    ),
    collect_trot: float | None = typer.Option(
        None, "--collect-trot", help="QWM: amplitude (action units) of trot-phase oscillations added to the collected "
        "actions, spread evenly from 0 to it over the envs: an exploration prior for runs from scratch (default 0: off)."
    ),
    collect_gait_share: float | None = typer.Option(
        None, "--collect-gait-share", help="QWM, with the trot generator: share of each robot's envs whose collected "
        "actions keep the generator's amplitudes (the actor's gait modulations set to 0), so the replay keeps "
        "showing the trot (default: 0.25 with --preset trot, else 0: off)."
    ),
    command_input: bool | None = typer.Option(
        None, "--command-input/--no-command-input", help="QWM: the velocity command as an input of the world model's "
        "state (held fixed in imagination, read exactly by every head) instead of a channel it predicts (default: yes; "
        "runs from before 2026-12-15 resume with --no-command-input)."
    ),
    reward_source: str | None = typer.Option(
        None, "--reward-source", help="QWM: where the imagined rewards come from: decoded_tracking (the tracking terms of "
        "the decoded states, the reward head for the rest; the default with --command-input), head (DreamerV3's reward "
        "head; the default of --ablation dreamerv3 and --no-command-input) or decoded_tracking_only."
    ),
    overrides: list[str] | None = typer.Option(
        None, "--set", help="QWM: a world-model config setting section.field=value (repeatable), applied after the "
        "preset, e.g. --set behavior.entropy_coef=3e-4 --set arn.statistic=return."
    ),
    reward_weight: list[str] | None = typer.Option(
        None, "--reward-weight", help="A reward term weight SET.TERM=WEIGHT (repeatable) replacing the paper table's for every "
        "robot of that weight set (anymal_flat, unitree_small_flat, b2_flat, spot_flat: docs/environment.md), "
        "e.g. --reward-weight anymal_flat.feet_air_time=0. Any algorithm; a resumed run must pass the same ones."
    ),
    checkpoint_every: str | None = typer.Option(
        None, "--checkpoint-every", help="QWM: checkpoint every N env steps (e.g. 500000) or every N wall-clock minutes "
        "(e.g. 15min); 0: only at the end and on Ctrl-C/SIGTERM. Default: 15min. The PPO baselines checkpoint every "
        "50 iterations (Isaac Lab's save_interval; 50 x 24 x --num-envs env steps)."
    ),
    gpus: int = typer.Option(
        1, "--gpus", help="Processes (one per GPU, torch.distributed); --num-envs and --steps are totals over them. "
        "With --device cpu: N CPU processes on gloo (testing)."
    ),
) -> None:
    """Train on the cohort minus the holdout; writes checkpoints and TensorBoard scalars to --out."""
    from rich.console import Console

    from qwm_newton.devices import resolve_device
    from qwm_newton.errors import QwmInputError
    from qwm_newton.learning.algorithms import training_robots
    from qwm_newton.robots.cohort import parse_cohort, split_robot_list

    console = Console(stderr=True)
    if no_pme or no_arn or no_mu_rssm or no_mu_encoder:
        from qwm_newton.learning.world_model.config import ablation_from_switches

        if ablation != "full":
            raise QwmInputError("give either --ablation NAME or the --no-* switches, not both")
        ablation = ablation_from_switches(not no_pme, not no_arn, not no_mu_rssm, not no_mu_encoder)
        console.print(f"ablation: [bold]{ablation}[/bold]")
    robots = parse_cohort(cohort, holdout)
    held = split_robot_list(holdout)
    robots, _ = training_robots(algo, robots, tuple(held), robot)
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if gpus < 1:
        raise QwmInputError("--gpus must be positive")
    if world_size > 1 and gpus not in (1, world_size):
        raise QwmInputError(f"--gpus {gpus} disagrees with the launcher's WORLD_SIZE {world_size}")
    cpu_processes = device is not None and device.startswith("cpu")  # --gpus N --device cpu: gloo, for testing
    device = resolve_device(device)
    if gpus > 1 and world_size == 1 and not cpu_processes:
        import torch

        available = torch.cuda.device_count()
        if available < gpus:
            raise QwmInputError(
                f"--gpus {gpus} needs {gpus} CUDA GPUs, this machine has {available} "
                f"(--device cpu runs {gpus} CPU processes on gloo, for testing)"
            )
    if steps is not None and steps < 1:
        raise QwmInputError("--steps must be positive")
    if num_envs is not None and num_envs < 1:
        raise QwmInputError("--num-envs must be positive")
    if algo != "qwm" and (
        preset is not None or ablation != "full" or train_ratio is not None or batch_size is not None or compile_mode is not None
        or entropy_coef is not None or checkpoint_every is not None or overrides or collect_with is not None
        or collect_noise is not None or collect_with_share is not None or collect_noise_spread or noise_correlation is not None
        or collect_trot is not None or collect_gait_share is not None or command_input is not None or collect_switch_steps is not None
        or reward_source is not None
    ):
        raise QwmInputError(
            "--preset, --ablation, --train-ratio, --batch-size, --compile, --entropy-coef, --checkpoint-every, "
            "--collect-with, --collect-noise, --collect-with-share, --collect-switch-steps, --collect-noise-spread, "
            "--noise-correlation, --collect-trot, --collect-gait-share, "
            "--command-input, --reward-source and --set "
            "apply to --algo qwm only"
        )
    interval = parse_checkpoint_every(checkpoint_every)
    overrides = tuple(overrides or ())
    from qwm_newton.sim.reward_config import parse_reward_overrides

    reward_weights = tuple(str(o) for o in parse_reward_overrides(reward_weight or ()))  # a bad one fails here, in one line
    if collect_with is not None:
        collect_with = str(collect_with)  # the trainer loads it before building the scene
    if collect_with is None and (
        collect_noise is not None or collect_with_share is not None or collect_noise_spread or collect_switch_steps is not None
    ):
        raise QwmInputError(
            "--collect-noise, --collect-with-share, --collect-switch-steps and --collect-noise-spread need --collect-with"
        )
    given = {
        "collect_with": collect_with,
        "collect_noise": collect_noise,
        "collect_with_share": collect_with_share,
        "collect_switch_steps": collect_switch_steps,
        "collect_noise_spread": collect_noise_spread or None,
        "noise_correlation": noise_correlation,
        "collect_trot": collect_trot,
        "collect_gait_share": collect_gait_share,
        "command_input": command_input,
        "reward_source": reward_source,
    }
    qwm_settings = {key: value for key, value in given.items() if value is not None}  # the rest: the config's defaults
    if compile_mode is not None:
        from qwm_newton.learning.qwm_trainer import check_compile_mode

        check_compile_mode(compile_mode)
    if batch_size is not None and batch_size < 1:
        raise QwmInputError("--batch-size must be positive")
    if entropy_coef is not None and not entropy_coef >= 0.0:
        raise QwmInputError("--entropy-coef must be a non-negative number")
    if gpus > 1 and world_size == 1:
        argv = _relaunch_argv(
            cohort=cohort, holdout=holdout, algo=algo, robot=robot, preset=preset, ablation=ablation, steps=steps,
            num_envs=num_envs, device=device, seed=seed, out=out, resume=resume, train_ratio=train_ratio,
            batch_size=batch_size, compile=compile_mode, entropy_coef=entropy_coef, checkpoint_every=checkpoint_every,
            **qwm_settings, set=overrides, reward_weight=reward_weights,
            gpus=gpus,
        )
        console.print(f"launching {gpus} processes ({'gloo, CPU' if device.startswith('cpu') else 'NCCL'}): torch.distributed.run")
        code = subprocess.call(argv)
        raise typer.Exit(code=code)

    options = (algo, robots, held, robot, preset, ablation, steps, num_envs)
    run = (train_ratio, batch_size, compile_mode, entropy_coef, interval, qwm_settings, overrides, reward_weights)
    if world_size > 1:  # one rank of a torch.distributed.run launch
        from qwm_newton.learning.distributed import distributed

        with _reports_interrupt(out, int(os.environ.get("RANK", "0")) == 0), distributed(device) as ctx:
            path = _train(*options, ctx.device, seed, out, resume, *run, ctx, console)
        if ctx.is_main:
            console.print(f"final checkpoint: {path}")
        return
    try:
        with _reports_interrupt(out, True):
            path = _train(*options, device, seed, out, resume, *run, None, console)
    except FloatingPointError as exc:  # training diverged: say so in one line, keep the checkpoints
        typer.echo(f"error: training diverged: {exc}", err=True)
        raise typer.Exit(code=1) from None
    console.print(f"final checkpoint: {path}")


def parse_checkpoint_every(text: str | None) -> tuple[int, float] | None:
    """``--checkpoint-every``: ``N`` env steps or ``Nmin`` (``Nm``) wall-clock minutes -> ``(steps, minutes)``
    (:attr:`QWMTrainConfig.checkpoint_every`, :attr:`QWMTrainConfig.checkpoint_minutes`); None: the defaults."""
    from qwm_newton.errors import QwmInputError

    if text is None:
        return None
    value = text.strip().lower()
    try:
        for suffix in ("min", "m"):
            if value.endswith(suffix):
                minutes = float(value[: -len(suffix)])
                if not minutes >= 0 or minutes == float("inf"):
                    raise ValueError
                return 0, minutes
        steps = int(value)
        if steps < 0:
            raise ValueError
        return steps, 0.0
    except ValueError:
        raise QwmInputError(
            f"--checkpoint-every must be env steps (e.g. 500000) or wall-clock minutes (e.g. 15min), not '{text}'"
        ) from None


@contextlib.contextmanager
def _reports_interrupt(out: Path, is_main: bool):
    """Ctrl-C / SIGTERM (which the trainers checkpoint): say where the run's latest checkpoint is and how to
    continue it, then exit with code 130, as a shell reports an interrupted command."""
    try:
        yield
    except KeyboardInterrupt:
        if is_main:
            from qwm_newton.learning.checkpoint import latest_checkpoint

            latest = latest_checkpoint(out) if out.is_dir() else None
            where = f"latest checkpoint {latest}" if latest is not None else f"no checkpoint in {out}"
            typer.echo(f"interrupted: {where}; run the same qwm train command with --resume to continue", err=True)
        raise typer.Exit(code=130) from None


def _relaunch_argv(**opts) -> list[str]:
    """``python -m torch.distributed.run ... -m qwm_newton.cli train <the same options>``."""
    args = ["train"]
    for name, value in opts.items():
        flag = "--" + name.replace("_", "-")
        if name == "command_input" and value is False:  # the one option whose default a flag can turn off
            args.append("--no-command-input")
            continue
        if value is None or value is False:
            continue
        if isinstance(value, tuple):  # a repeatable option
            for item in value:
                args += [flag, str(item)]
            continue
        args += [flag] if value is True else [flag, str(value)]
    gpus = opts["gpus"]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={gpus}",
            "-m", "qwm_newton.cli", *args]


def _train(
    algo, robots, held, robot, preset, ablation, steps, num_envs, device, seed, out, resume, train_ratio, batch_size, compile_mode,
    entropy_coef, interval, qwm_settings, overrides, reward_weights, ctx, console,
):
    on_cuda = device.startswith("cuda")
    if algo == "qwm":
        from qwm_newton.learning.qwm_trainer import QWMTrainConfig, resolve_compile_mode, train_qwm
        from qwm_newton.learning.world_model.config import DEFAULT_PRESET

        chosen = preset or DEFAULT_PRESET
        if preset is None and (ctx is None or ctx.is_main):
            console.print(f"preset: [bold]{chosen}[/bold] (the default; pass --preset to choose, e.g. smoke for a run of minutes on a CPU)")
        given = {"num_envs": num_envs, "steps": steps, "train_ratio": train_ratio}  # None: the preset's run size
        compiled = resolve_compile_mode(compile_mode, device, 1 if ctx is None else ctx.world_size)
        if compile_mode is None and compiled is not None and (ctx is None or ctx.is_main):
            console.print(f"update: torch.compile [bold]{compiled}[/bold] (the default on one CUDA device; the first update "
                          "waits for its compilation, about 2 minutes; --compile none runs it eager)")
        cfg = QWMTrainConfig.from_preset(
            chosen,
            robots=len(robots),
            **{key: value for key, value in given.items() if value is not None},
            ablation=ablation,
            seed=seed,
            device=device,
            batch_size=batch_size,
            compile=compiled,
            entropy_coef=entropy_coef,
            **qwm_settings,
            overrides=overrides,
            reward_overrides=reward_weights,
            **({} if interval is None else {"checkpoint_every": interval[0], "checkpoint_minutes": interval[1]}),
        )
        from qwm_newton.learning.qwm_trainer import world_model_config
        from qwm_newton.sim.scene import SceneConfig

        world_model_config(cfg, len(robots), SceneConfig().control_dt)  # a bad --set fails before the scene is built
        return train_qwm(robots, held, cfg, out, resume=resume, dist=ctx)
    else:
        from qwm_newton.learning.ppo import PPOConfig, train_ppo

        return train_ppo(
            algo,
            robots,
            held,
            num_envs=num_envs or (4096 if on_cuda else 16),
            steps=steps or (100_000_000 if on_cuda else 2000),
            seed=seed,
            device=device,
            out=out,
            resume=resume,
            robot=robot,
            # Isaac Lab's per-robot flat config for a specialist; the ANYmal-D one for a mixed cohort
            config=_specialist_config(robot) if algo == "specialist" else PPOConfig(),
            dist=ctx,
            reward_overrides=reward_weights,
        )


def _specialist_config(robot: str):
    """Isaac Lab's per-robot PPO config of the specialist's robot; a stage path's from its stage's mass."""
    from qwm_newton.learning.ppo import isaaclab_flat_config
    from qwm_newton.robots.cohort import ROBOT_IDS

    if robot in ROBOT_IDS:
        return isaaclab_flat_config(robot)
    from qwm_newton.robots.stage import read_robot_stage

    return isaaclab_flat_config(robot, total_mass=read_robot_stage(robot).total_mass)
