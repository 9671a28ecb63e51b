"""What the trot prior alone does to a robot: open-loop `TrotNoise` actions in the simulator.

    python bench/trot_prior.py --robot go1 --amplitudes 2.5 5 --out trot.json

For each amplitude, ``--num-envs`` envs act with nothing but :class:`~qwm_newton.learning.exploration.TrotNoise`
oscillations (cadences from ``--hz``, a direction and a turn drawn per env) for ``--steps`` control steps; after the
first ``--settle`` steps it reports the mean forward velocity of the forward and of the backward trots (m/s, base
frame), the correlation over envs of the turn d with the mean yaw rate, the mean planar speed, and the falls. The
exploration prior of ``qwm train --collect-trot`` is worth having only if it moves the base, in both directions
and turning both ways (docs/notes.md, 2026-12-22).

With ``--checkpoint CKPT`` (a QWM checkpoint with the robot in its cohort) it asks instead whether that world model
learnt what the prior does: the trots are recorded for ``--context`` + ``--horizon`` steps in the checkpoint's
evaluation env, the model filters the first ``--context`` steps and rolls its prior open loop under the recorded
actions for ``--horizon`` steps (latent modes), and the decoded forward velocity of the forward and of the backward
trots is reported beside the simulator's, and beside a roll under zero actions (a model that never saw a trot predicts
the same for both); with ``--generator`` the plan is the policy's own trot generator open loop at the
``--gen-hz``/``--hip``/``--knee``/``--abduction`` grid, as the actor would trot at zero output. ``model_rating`` is the
model's imagined reward per step of the two rolls (its own reward source, in its units, as its actor-critic sees them)
with each env's command set to the forward velocity its trot really reached over the horizon: a model that rates the
trot above standing offers its actor the gait, and an actor that still stands fails in its own optimisation.
``model_rating_terms`` splits each roll's rating into its decoded tracking terms (``linear``, ``yaw``) and the
reward head's prediction of the rest (``head``), with the continuation head's mean probability (``cont``);
``model_filtered_plan`` is the head and the continuation on the states the model filtered from the recorded plan
itself (what it makes of states it has seen), and ``simulator_plan`` the simulator's own tracking terms (against the
same command), penalties and terminations over those steps, all in the model's units (the env's reward times
``scale``): which of the model's parts misjudges the trot. ``simulator_zero_actions`` and ``real_vx_zero_actions`` are
the simulator's own zero-action roll, from a twin env (same seed) that replays the plan up to the roll's start and
then holds zero actions (``start_offset``, the largest difference of the twins' observations there, is 0 when both
start from the same state): what the model's zero-action roll should have predicted.

With ``--commands V ...`` it measures the simulator's own verdict: forward trots at each amplitude (3 Hz) against
zero actions, every env's command held at (V, 0, 0), the env's reward per step over steps 100-300 split into the
tracking terms and the rest (the penalties), and per reward term. ``--straight`` drops the trots' turn (the trot the
policy's generator starts from, ``gait.kind=trot``); ``--policy CKPT`` adds a checkpoint's deterministic policy
(e.g. the PPO walker) as a third plan. ``--commands V --generator`` runs the policy's own trot generator
(``gait.kind=trot``) open loop instead, over a grid of cadences (``--gen-hz``) and hip, knee and abduction amplitudes
(``--hip``, ``--knee``, ``--abduction``; a negative knee amplitude is a backward trot), beside standing: the search
that chose :class:`~qwm_newton.learning.world_model.config.GaitConfig`'s defaults.
"""

from __future__ import annotations

import argparse
import inspect
import json
from pathlib import Path

import numpy as np


def trot_prior(robot: str, amplitude: float, hz: tuple[float, float], num_envs: int, steps: int = 250, settle: int = 50, seed: int = 0,
               device: str = "cpu") -> dict:
    """The statistics of the module docstring for one amplitude, as a JSON-ready dict."""
    import torch

    from qwm_newton.learning.exploration import TrotNoise
    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv
    from qwm_newton.sim.observation import obs_channels

    env = HeteroLocomotionEnv(EnvConfig(robots=(robot,), num_envs=num_envs, seed=seed, device=device, observation_noise=False))
    trot = TrotNoise(torch.full((num_envs,), float(amplitude), device=env.device), env.control_dt, hz, torch.Generator().manual_seed(seed))
    vel, ang = obs_channels("lin_vel")[0], obs_channels("ang_vel")[0]
    obs = env.get_observations()
    rows, falls = [], 0
    with torch.no_grad():
        for t in range(steps):
            obs, _, _, extras = env.step(trot.sample(env.is_first.clone()))
            falls += int(extras["terminated"].sum())
            if t >= settle:
                clean = obs["critic"]
                rows.append(torch.stack([clean[:, vel], clean[:, vel + 1], clean[:, ang + 2]], -1).cpu().numpy())
    v = np.asarray(rows)  # [T, N, 3]: vx, vy, wz
    per_env = v.mean(0)
    direction = trot.direction.cpu().numpy()
    turn = trot.turn.cpu().numpy()
    return {
        "amplitude": amplitude,
        "forward_trots_vx": float(per_env[direction > 0, 0].mean()),
        "backward_trots_vx": float(per_env[direction < 0, 0].mean()),
        "turn_yaw_rate_correlation": float(np.corrcoef(turn, per_env[:, 2])[0, 1]),
        "speed_xy": float(np.linalg.norm(v[..., :2], axis=-1).mean()),
        "falls": falls,
    }


def open_loop_generator(hz: float, hip: float, knee: float, abduction: float, control_dt: float, num_envs: int, seed: int,
                        shaped: bool = True):
    """The policy's trot generator (``gait.kind=trot``, :class:`TrotGenerator`) at cadence ``hz`` and those amplitudes,
    and a seeded random start phase [num_envs] per env: ``(generator, phase)``. Driven at zero actor output it is the
    trot the actor starts from; ``shaped``: mapped onto each robot by its gait shape (``gait.robot_shape``)."""
    import torch

    from qwm_newton.learning.world_model.config import GaitConfig
    from qwm_newton.learning.world_model.gait import TrotGenerator

    gen = TrotGenerator(GaitConfig(kind="trot", hz=hz, hip_amplitude=hip, knee_amplitude=knee, abduction_amplitude=abduction,
                                   robot_shape=shaped, control_dt=control_dt))
    return gen, 2.0 * np.pi * torch.rand(num_envs, generator=torch.Generator().manual_seed(seed))


def model_trot_velocity(checkpoint: str, robot: str, amplitude: float, hz: tuple[float, float], num_envs: int, context: int,
                        horizon: int, seed: int, generator: tuple[float, float, float, float] | None = None,
                        plan_noise: float = 0.0) -> dict:
    """The ``--checkpoint`` comparison of the module docstring, as a JSON-ready dict. ``generator`` (cadence, hip, knee,
    abduction amplitudes): the plan is the policy's trot generator open loop at zero actor output (``--generator``,
    every env at its own random phase, all trotting forward) instead of ``TrotNoise``'s trots. ``plan_noise``: std of
    independent Gaussian noise (action units, seeded) added to every planned joint target, as the actor's sampled
    residual adds it during collection (``--plan-noise``)."""
    import torch

    from qwm_newton.eval.evaluate import _qwm_agent, evaluation_env
    from qwm_newton.learning.checkpoint import load_checkpoint
    from qwm_newton.learning.exploration import TrotNoise
    from qwm_newton.learning.world_model.behavior import imagined_rewards
    from qwm_newton.learning.world_model.tracking import TrackingTerms
    from qwm_newton.sim.observation import obs_channels

    ckpt = load_checkpoint(checkpoint)
    if ckpt.algo != "qwm" or robot not in ckpt.cohort:
        raise SystemExit(f"error: {checkpoint} is not a QWM checkpoint with {robot} in its cohort")
    agent = _qwm_agent(ckpt, "cpu")
    wm = agent.world_model
    env, _ = evaluation_env(ckpt, (robot,), num_envs, seed, "cpu", True)
    trot = TrotNoise(torch.full((num_envs,), float(amplitude)), env.control_dt, hz, torch.Generator().manual_seed(seed))
    if generator is not None:
        gen, phase = open_loop_generator(*generator, env.control_dt, num_envs, seed)
    vx = obs_channels("lin_vel")[0]
    noise_generator = torch.Generator().manual_seed(seed + 1)
    steps = context + horizon + 1

    def record(sim, plan_step) -> dict[str, torch.Tensor]:
        """``sim`` stepped ``steps`` times under the actions ``plan_step(k)``: the observation before each step, the
        action, the reward, its tracking share and the termination, each stacked over steps [N, steps, ...]."""
        obs, out = sim.get_observations(), {"obs": [], "action": [], "reward": [], "tracked": [], "terminated": []}
        for k in range(steps):
            action = plan_step(k)
            out["obs"].append(obs["policy"].clone())
            out["action"].append(action)
            obs, reward, _, extras = sim.step(action)
            out["reward"].append(reward.clone())
            out["tracked"].append(extras["tracking_reward"].clone())
            out["terminated"].append(extras["terminated"].clone())
        return {key: torch.stack(value, 1) for key, value in out.items()}

    def planned_action(_: int) -> torch.Tensor:
        nonlocal phase
        if generator is None:
            action = trot.sample(env.is_first.clone())
        else:
            action = gen.joint_targets(torch.zeros(num_envs, 15), phase, shape=env.gait_shape)
            phase = gen.advance(phase)
        if plan_noise > 0.0:
            action = action + plan_noise * torch.randn(action.shape, generator=noise_generator)
        return action

    with torch.no_grad():
        recorded = record(env, planned_action)
        observed, actions, rewards, tracked, terminated = (recorded[key] for key in ("obs", "action", "reward", "tracked", "terminated"))
        # the simulator's own zero-action roll: a twin env (same seed, so the same start) replays the plan up to
        # `context`, then holds zero actions, as the model's zero-action roll does
        twin, _ = evaluation_env(ckpt, (robot,), num_envs, seed, "cpu", True)
        replayed = record(twin, lambda k: actions[:, k] if k < context else torch.zeros_like(actions[:, k]))
        twin_offset = float((replayed["obs"][:, context] - observed[:, context]).abs().max())  # 0: the twin started the roll from the same state
        whole = {"obs": observed, "action": actions, "is_first": torch.zeros(num_envs, steps, dtype=torch.bool),
                 "mu": env.mu.float()}
        post, _ = wm.observe(whole, sample=False)  # the filter over the whole recording: its first context + 1 steps start the rolls
        mu = env.mu.float() if wm.rssm.use_mu else None

        real = observed[:, context + 1 :, vx]  # what each planned action led to
        start = {k: v[:, context] for k, v in post.items()}
        robot_index = torch.full((num_envs,), list(ckpt.cohort).index(robot))
        tracking = None
        if "command" in start and agent.config.behavior.reward_source != "head":
            start["command"] = torch.zeros_like(start["command"])
            start["command"][:, 0] = real.mean(1)  # the command the trot really tracks
            agent.tracking = TrackingTerms.of(tuple(ckpt.cohort), env.control_dt)
            tracking = agent.imagined_tracking({"robot_index": robot_index})

        def tracking_parts(decoded: torch.Tensor) -> dict[str, torch.Tensor]:
            """The tracking terms (``linear``, ``yaw``) [N] of states decoded as ``decoded``, in the model's units; none
            for a model whose rewards come from its head alone."""
            if tracking is None:
                return {}
            lin, yaw = tracking.terms.weighted(decoded, robot_index, start["command"])
            return {"linear": lin * tracking.scale, "yaw": yaw * tracking.scale}

        def terms(decoded: torch.Tensor, feat: torch.Tensor) -> dict[str, torch.Tensor]:
            """The rating's parts [N] at states decoded as ``decoded`` with features ``feat``, in the model's units."""
            return {"head": wm.reward_head.mean(feat), "cont": wm.cont_head.prob(feat), **tracking_parts(decoded)}

        def roll(plan: torch.Tensor) -> tuple[torch.Tensor, float, dict]:  # decoded vx [N, horizon], reward per step, its parts
            state, out, reward, parts = dict(start), [], 0.0, []
            for k in range(horizon):
                feat = wm.rssm.feature(state)
                state = wm.rssm.img_step(state, plan[:, k], mu, False)
                after = wm.rssm.feature(state)
                decoded = wm.decoder.predict(after)
                out.append(decoded[:, vx])
                parts.append(terms(decoded, after))
                reward += float(imagined_rewards(wm, torch.stack([feat, after]), plan[:, k].unsqueeze(0), 0.0, tracking)[0].mean())
            return torch.stack(out, 1), reward / horizon, {key: float(torch.stack([p[key] for p in parts]).mean()) for key in parts[0]}

        planned = actions[:, context : context + horizon]  # the posterior at `context` has seen obs[context]; a[context] follows it
        (recorded_model, trot_reward, trot_parts), (zero_model, zero_reward, zero_parts) = roll(planned), roll(torch.zeros_like(planned))
        # the same parts on the filtered states of the recorded trot (the model sees what happened) and the simulator's own
        after_start = {k: v[:, context + 1 :] for k, v in post.items()}
        if "command" in after_start:
            after_start["command"] = start["command"].unsqueeze(1).expand_as(after_start["command"])
        filtered = wm.rssm.feature(after_start)
        seen = terms(observed[:, context + 1 :].transpose(0, 1), filtered.transpose(0, 1))
        scale = tracking.scale[0] if tracking is not None else agent.config.reward_scale
        span = slice(context, context + horizon)  # the rewards of a[context] .. a[context + horizon - 1]
        simulator = {key: float(seen[key].mean()) for key in ("linear", "yaw") if key in seen}
        simulator["penalties"] = float((rewards[:, span] - tracked[:, span]).mean() * scale)
        simulator["terminated"] = float(terminated[:, span].float().mean())
        simulator_zero = {key: float(v.mean()) for key, v in tracking_parts(replayed["obs"][:, context + 1 :].transpose(0, 1)).items()}
        simulator_zero["penalties"] = float((replayed["reward"][:, span] - replayed["tracked"][:, span]).mean() * scale)
        simulator_zero["terminated"] = float(replayed["terminated"][:, span].float().mean())
        simulator_zero["start_offset"] = twin_offset
        twin_real = replayed["obs"][:, context + 1 :, vx]
        filtered_parts = {key: float(seen[key].mean()) for key in ("head", "cont")}
    forward = trot.direction > 0 if generator is None else torch.ones(num_envs, dtype=torch.bool)

    def split(v: torch.Tensor) -> dict:
        return {"forward_trots": float(v[forward].mean()), "backward_trots": float(v[~forward].mean())}

    return {"checkpoint": str(checkpoint), "plan": "trot_noise" if generator is None else dict(zip(("hz", "hip", "knee", "abduction"), generator)),
            "amplitude": amplitude, "context": context, "horizon": horizon, "plan_noise": plan_noise,
            "real_vx": split(real), "real_vx_zero_actions": split(twin_real), "model_vx_recorded_actions": split(recorded_model),
            "model_vx_zero_actions": split(zero_model),
            "model_rating": {"trot": trot_reward, "zero_actions": zero_reward},
            "model_rating_terms": {"trot": trot_parts, "zero_actions": zero_parts}, "model_filtered_plan": filtered_parts,
            "simulator_plan": simulator, "simulator_zero_actions": simulator_zero, "scale": float(scale)}


def trot_reward_vs_standing(robot: str, amplitude: float, command: float, num_envs: int, seed: int, steps: int = 300, settle: int = 100,
                            straight: bool = False, policy: str | None = None) -> dict:
    """The ``--commands`` comparison of the module docstring for one amplitude and command, as a JSON-ready dict:
    per plan the reward, its tracking and other share per step, and every reward term's weighted mean per step
    (``terms``, the env's log keys; terms that stay 0 left out). ``straight`` zeroes the trots' turn; ``policy``
    (a checkpoint, any algorithm) adds its deterministic policy as one more plan."""
    import torch

    from qwm_newton.eval.evaluate import evaluation_env, load_policy
    from qwm_newton.learning.exploration import TrotNoise
    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv

    out = {"amplitude": amplitude, "command_vx": command, "straight": straight}
    act, ckpt = load_policy(policy) if policy else (None, None)
    for plan in ("trot", "zero_actions") + (("policy",) if policy else ()):
        if ckpt is not None:  # every plan in the env qwm eval gives the policy: mu normalised by its training cohort
            env, _ = evaluation_env(ckpt, (robot,), num_envs, seed, "cpu", True)
        else:
            env = HeteroLocomotionEnv(EnvConfig(robots=(robot,), num_envs=num_envs, seed=seed, device="cpu", observation_noise=False))
        if plan == "trot":
            trot = TrotNoise(torch.full((num_envs,), float(amplitude)), env.control_dt, (3.0, 3.0), torch.Generator().manual_seed(seed))
            trot.sample()
            trot.direction.fill_(1.0)  # forward trots
            if straight:
                trot.turn.zero_()
        commands = np.tile(np.array([[command, 0.0, 0.0]], np.float32), (num_envs, 1))
        reward, tracking, terms = [], [], []
        with torch.no_grad():
            for t in range(steps):
                env.set_commands(commands)
                if plan == "trot":
                    action = trot.sample()
                elif plan == "policy":
                    action = act(env.get_observations(), env.is_first.clone())
                else:
                    action = torch.zeros(num_envs, env.num_actions)
                _, r, _, extras = env.step(action)
                if t >= settle:
                    reward.append(float(r.mean()))
                    tracking.append(float(extras["tracking_reward"].mean()))
                    terms.append(env.terms_t.mean(0).cpu().numpy())
        mean_terms = np.mean(terms, 0)
        out[plan] = {"reward_per_step": float(np.mean(reward)), "tracking_per_step": float(np.mean(tracking)),
                     "rest_per_step": float(np.mean(reward) - np.mean(tracking)),
                     "terms": {name: float(v) for name, v in zip(env.term_names, mean_terms, strict=True) if abs(v) > 1e-7}}
    return out


def generator_reward(robot: str, hz: float, hip: float, knee: float, command: float, num_envs: int, seed: int, steps: int = 250,
                     settle: int = 80, abduction: float = 0.0, shaped: bool = True) -> dict:
    """``--generator``: the policy's trot generator (``gait.kind=trot``, :class:`TrotGenerator`) open loop at cadence
    ``hz`` and hip/knee/abduction amplitudes ``hip``/``knee``/``abduction`` with no turn and no residual, every env at
    its own random phase and the command held at (``command``, 0, 0): the reward per step and its two tracking terms
    over steps ``settle`` .. ``steps``, the base's mean forward velocity and the swing of its angular velocity (the
    standard deviation over time of each axis, averaged over envs: roll, pitch, yaw rate, rad/s), and the falls.
    How well the servos follow the pattern, per joint kind (abduction, hip flexion, knee; the mean over legs and
    envs): ``joint_swing_over_target``, the standard deviation over time of the joint angle over that of its PD
    target (1: the joint swings as far as asked; below 1 the PD lags or is held back; null for a joint held still), and ``torque_over_limit``,
    the mean |torque| over the joint's effort limit (near 1: saturated). ``terms``: every reward term's weighted mean
    per step (the env's log keys; terms that stay 0 left out), what a walk pays and costs against standing.
    hip = knee = abduction = 0 is standing (zero actions). ``shaped``: the pattern mapped onto the robot by its gait shape
    (``gait.robot_shape``, the default; :mod:`qwm_newton.robots.gait_shape`), else in the robot's own action units."""
    import torch

    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv
    from qwm_newton.sim.observation import obs_channels

    env = HeteroLocomotionEnv(EnvConfig(robots=(robot,), num_envs=num_envs, seed=seed, device="cpu", observation_noise=False))
    gen, phase = open_loop_generator(hz, hip, knee, abduction, env.control_dt, num_envs, seed, shaped=shaped)
    lin, ang = obs_channels("lin_vel"), obs_channels("ang_vel")
    held = np.tile(np.array([[command, 0.0, 0.0]], np.float32), (num_envs, 1))
    zero = torch.zeros(num_envs, 15)
    gains = env.scene.control_gains[0]
    reward, terms, vx, omega, target, joint, torque, falls = [], [], [], [], [], [], [], 0
    with torch.no_grad():
        for t in range(steps):
            env.set_commands(held)
            _, r, _, extras = env.step(gen.joint_targets(zero, phase, shape=env.gait_shape))
            phase = gen.advance(phase)
            falls += int(extras["terminated"].sum())
            if t >= settle:
                reward.append(float(r.mean()))
                terms.append(env.terms_t.mean(0).cpu().numpy())
                obs = env.get_observations()["policy"]
                vx.append(obs[:, lin[0]].cpu().numpy())
                omega.append(obs[:, ang[0]:ang[1]].cpu().numpy())
                state = env.privileged_state()
                target.append(env.wp.to_torch(env.scene.target).cpu().numpy().copy())  # the PD's q*, as the env set it
                joint.append(state["joint_pos"].cpu().numpy())
                torque.append(np.abs(state["joint_torque"].cpu().numpy()) / gains.effort_limit)
    mean = dict(zip(env.term_names, np.mean(terms, 0), strict=True))
    swing = np.std(np.array(omega), 0).mean(0)  # [3]: per axis, std over time, mean over envs
    asked = np.std(np.array(target), 0)
    ratio = np.where(asked > 1e-6, np.std(np.array(joint), 0) / np.maximum(asked, 1e-6), np.nan).reshape(num_envs, 4, 3)
    follows = [float(np.nanmean(ratio[..., k])) if np.isfinite(ratio[..., k]).any() else None for k in range(3)]  # None: held still
    effort = np.mean(np.array(torque), (0, 1)).reshape(4, 3).mean(0)
    kinds = ("abduction", "hip", "knee")  # JOINT_KINDS' order within a leg
    return {"hz": hz, "hip": hip, "knee": knee, "abduction": abduction, "shaped": shaped, "command_vx": command,
            "reward_per_step": float(np.mean(reward)),
            "track_lin_vel_xy_exp": float(mean["track_lin_vel_xy_exp"]), "track_ang_vel_z_exp": float(mean["track_ang_vel_z_exp"]),
            "vx": float(np.mean(vx)), "angular_velocity_swing": [float(x) for x in swing], "falls": falls,
            "joint_swing_over_target": dict(zip(kinds, follows, strict=True)),
            "torque_over_limit": {k: float(v) for k, v in zip(kinds, effort, strict=True)},
            "terms": {name: float(v) for name, v in mean.items() if abs(v) > 1e-7}}


def run_window(mode, args: argparse.Namespace) -> dict[str, int]:
    """The ``steps`` and ``settle`` a mode's function runs with: ``--steps`` / ``--settle`` where given, else that
    function's own defaults (so the modes keep the windows their records were taken with)."""
    params = inspect.signature(mode).parameters
    return {key: params[key].default if getattr(args, key) is None else getattr(args, key) for key in ("steps", "settle")}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="go1")
    parser.add_argument("--amplitudes", type=float, nargs="+", default=[2.5])
    parser.add_argument("--hz", type=float, nargs=2, default=[1.5, 4.5])
    parser.add_argument("--num-envs", type=int, default=32)
    parser.add_argument("--steps", type=int, help="control steps per roll (default: the mode's, 250; 300 with --commands, "
                        "250 with --commands --generator)")
    parser.add_argument("--settle", type=int, help="first steps dropped, the start from rest (default: the mode's, 50; 100 "
                        "with --commands, 80 with --commands --generator)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--checkpoint", nargs="+", help="QWM checkpoints: compare their models' predictions instead")
    parser.add_argument("--context", type=int, default=100, help="with --checkpoint: steps the model filters")
    parser.add_argument("--horizon", type=int, default=40, help="with --checkpoint: steps it rolls open loop")
    parser.add_argument("--plan-noise", type=float, default=0.0, help="with --checkpoint: std of Gaussian noise on the planned joint targets")
    parser.add_argument("--commit", default="", help="commit the figures were taken at (recorded)")
    parser.add_argument("--out", type=Path)
    parser.add_argument("--commands", type=float, nargs="+", help="forward commands (m/s): the trot's reward against zero actions'")
    parser.add_argument("--straight", action="store_true", help="with --commands: trots without a turn")
    parser.add_argument("--policy", help="with --commands: a checkpoint whose deterministic policy is one more plan")
    parser.add_argument("--generator", action="store_true", help="with --commands: the policy's trot generator over a grid")
    parser.add_argument("--gen-hz", type=float, nargs="+", default=[4.0], help="with --generator: cadences")
    parser.add_argument("--hip", type=float, nargs="+", default=[1.0], help="with --generator: hip amplitudes")
    parser.add_argument("--knee", type=float, nargs="+", default=[2.5], help="with --generator: knee amplitudes")
    parser.add_argument("--abduction", type=float, nargs="+", default=[0.0], help="with --generator: abduction amplitudes")
    parser.add_argument("--unshaped", action="store_true", help="with --generator: the pattern in the robot's own action units")
    args = parser.parse_args()
    if args.commands and args.generator:  # standing (0, 0) first, then the grid
        grid = [(args.gen_hz[0], 0.0, 0.0, 0.0)] + [(f, h, k, a) for f in args.gen_hz for h in args.hip for k in args.knee for a in args.abduction]
        kind, key = "trot_prior_generator", "rows"
        window = run_window(generator_reward, args)
        rows = [generator_reward(args.robot, f, h, k, v, args.num_envs, args.seed, abduction=a, shaped=not args.unshaped, **window)
                for v in args.commands for f, h, k, a in grid]
        device, meta = "cpu", {"num_envs": args.num_envs, **window}
    elif args.commands:  # the result's kind, its rows, and what the report records beside them
        kind, key = "trot_prior_reward", "rows"
        window = run_window(trot_reward_vs_standing, args)
        rows = [trot_reward_vs_standing(args.robot, a, v, args.num_envs, args.seed, straight=args.straight, policy=args.policy, **window)
                for a in args.amplitudes for v in args.commands]
        device, meta = "cpu", {"num_envs": args.num_envs, "policy": args.policy, **window}
    elif args.checkpoint:
        kind, key = "trot_prior_model", "models"
        plans = [(f, h, k, a) for f in args.gen_hz for h in args.hip for k in args.knee for a in args.abduction] if args.generator else [None]
        rows = [model_trot_velocity(c, args.robot, args.amplitudes[0], tuple(args.hz), args.num_envs, args.context, args.horizon, args.seed,
                                    generator=plan, plan_noise=args.plan_noise)
                for c in args.checkpoint for plan in plans]
        device, meta = "cpu", {"hz": args.hz, "num_envs": args.num_envs}
    else:
        kind, key = "trot_prior", "by_amplitude"
        window = run_window(trot_prior, args)
        rows = [trot_prior(args.robot, a, tuple(args.hz), args.num_envs, seed=args.seed, device=args.device, **window) for a in args.amplitudes]
        device, meta = args.device, {"hz": args.hz, "num_envs": args.num_envs, **window}
    for row in rows:
        print(json.dumps(row))
    if args.out:
        report = {"bench": kind, "device": device, "commit": args.commit, "robot": args.robot, **meta, key: rows}
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
