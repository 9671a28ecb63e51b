"""Zero-shot evaluation and frozen-policy export, the same for every algorithm's checkpoint.

:func:`load_policy` rebuilds the deterministic policy of a checkpoint (QWM: encoder + RSSM filter +
actor mean, the posterior carried per env; PPO variants: the rsl_rl actor's mean). :func:`evaluate`
runs it in a fresh heterogeneous env on any robots (a held-out robot is normalised by the training
cohort's mu normaliser stored in the checkpoint) and reports per robot. :func:`export_policy` writes a
TorchScript file that needs neither this package nor the simulator.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from qwm_newton.checkpoint import Checkpoint, load_checkpoint
from qwm_newton.errors import QwmInputError


class QWMPolicy:
    """Deterministic QWM policy over a vectorised env (posterior state per env)."""

    def __init__(self, agent):
        self.agent = agent
        self.state = None

    def __call__(self, obs, is_first: torch.Tensor) -> torch.Tensor:
        mu = obs["morphology"] if self.agent.world_model.uses_mu else None
        action, self.state = self.agent.act(obs["policy"], mu, self.state, is_first, deterministic=True)
        return action


class PPOVecPolicy:
    """Deterministic rsl_rl actor over a vectorised env (no recurrent state)."""

    def __init__(self, policy):
        self.policy = policy

    def __call__(self, obs, is_first: torch.Tensor) -> torch.Tensor:
        return self.policy(obs)


def _qwm_agent(ckpt: Checkpoint, device: str):
    from qwm_newton.world_model.agent import QWMAgent
    from qwm_newton.world_model.config import WorldModelConfig

    try:
        config = WorldModelConfig.from_dict(ckpt.config["world_model"])
    except (KeyError, TypeError) as exc:
        raise QwmInputError(f"QWM checkpoint has no usable world-model config ({exc})") from exc
    agent = QWMAgent(config, device=device)
    agent.load_state_dict(ckpt.state["agent"])
    return agent


def load_policy(checkpoint: str | Path | Checkpoint, device: str = "cpu"):
    """``(policy, ckpt)``: ``policy(obs TensorDict, is_first) -> actions`` for any algorithm."""
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint, device="cpu")
    if ckpt.algo == "qwm":
        return QWMPolicy(_qwm_agent(ckpt, device)), ckpt
    from qwm_newton.ppo import load_ppo_policy

    policy, ckpt = load_ppo_policy(ckpt, device=device)
    return PPOVecPolicy(policy), ckpt


def evaluation_env(ckpt: Checkpoint, robots: tuple[str, ...] | None, num_envs: int, seed: int, device: str, randomize: bool):
    """``(env, robots)``: the env a checkpoint is evaluated in. ``robots`` defaults to its holdout, else its
    cohort; every robot's mu is normalised by the training cohort's normaliser stored in the checkpoint
    (a held-out robot may fall outside its range); no observation noise; domain randomisation if ``randomize``."""
    from qwm_newton.env import EnvConfig, HeteroLocomotionEnv
    from qwm_newton.morphology import MorphologyNormalizer

    robots = tuple(robots or ckpt.holdout or ckpt.cohort)
    env = HeteroLocomotionEnv(
        EnvConfig(robots=robots, num_envs=num_envs, seed=seed, device=device, observation_noise=False, randomize=randomize),
        mu_normalizer=MorphologyNormalizer.from_dict(ckpt.mu_normalizer),
    )
    return env, robots


@dataclass
class RobotReport:
    """Evaluation of one robot."""

    robot: str
    """Robot id."""
    envs: int
    """Environments that ran this robot."""
    episodes: int
    """Episodes finished within the evaluation (falls and time-outs)."""
    mean_episode_length: float
    """Mean length (steps) over finished episodes plus the still-running ones at their current length."""
    fall_rate: float
    """Terminated (not timed-out) episodes / episodes started."""
    mean_step_reward: float
    """Mean reward per step (dt-scaled, unnormalised)."""
    velocity_error: float
    """Mean ||v_xy - cmd_xy|| (m/s) over all steps, noiseless base velocity."""
    tracking_lin_vel: float
    """Share of its maximum the linear-velocity tracking term earned over all steps (the training logs'
    ``tracking/<robot>/lin_vel``; standing still earns ~0.2 of it, a walking PPO policy 0.9)."""
    tracking_yaw: float
    """The same for the yaw-rate tracking term."""
    mu_out_of_range: list[str]
    """Features of this robot's mu outside the training cohort's range."""


def evaluate(
    checkpoint: str | Path,
    robots: tuple[str, ...] | None = None,
    num_envs: int = 16,
    steps: int = 1000,
    seed: int = 0,
    device: str = "cpu",
    effort_scale: float = 1.0,
    payload: float = 0.0,
    randomize: bool = True,
    progress: bool = True,
) -> tuple[list[RobotReport], Checkpoint]:
    """Run the checkpoint's deterministic policy for ``steps`` control steps on ``robots``.

    ``robots`` defaults to the checkpoint's holdout, else its cohort. Observation noise is off;
    domain randomisation is on unless ``randomize=False``. ``effort_scale`` multiplies every
    torque; ``payload`` adds that fraction of each robot's mass to its trunk.
    """
    from qwm_newton.morphology import FEATURE_NAMES
    from qwm_newton.rewards import reward_weights, tracking_terms

    policy, ckpt = load_policy(checkpoint, device=device)
    env, robots = evaluation_env(ckpt, robots, num_envs, seed, device, randomize)
    if not 0.0 <= effort_scale:
        raise QwmInputError("--effort-scale must be non-negative")
    env.effort_scale[:] = effort_scale
    if payload:
        env.set_payload(payload)
    n, r = env.num_envs, len(env.robot_ids)
    idx = env.robot_index
    finished_len = torch.zeros(r, device=env.device)
    episodes = torch.zeros(r, device=env.device)
    falls = torch.zeros(r, device=env.device)
    reward_sum = torch.zeros(r, device=env.device)
    vel_err = torch.zeros(r, device=env.device)
    ones = torch.ones(n, device=env.device)
    tracking_cols = [[env.term_names.index(t) for t in tracking_terms(p)] for p in env.profiles]
    tracking = torch.zeros(n, 2, device=env.device)
    cols_by_env = torch.as_tensor(tracking_cols, device=env.device)[idx]
    obs = env.get_observations()
    from rich.progress import Progress

    with torch.inference_mode(), Progress(transient=True, disable=not progress) as bar:
        task = bar.add_task(f"eval {', '.join(robots)}", total=steps)
        for _ in range(steps):
            bar.advance(task)
            action = policy(obs, env.is_first.clone())
            clean = obs["critic"]  # noiseless observation: base lin vel at [0:3], command at [9:12]
            err = (clean[:, 0:2] - clean[:, 9:11]).norm(dim=1)
            vel_err.index_add_(0, idx, err)
            length_before = env.episode_length_buf.clone().float() + 1
            obs, reward, dones, extras = env.step(action)
            reward_sum.index_add_(0, idx, reward)
            tracking += env.terms_t[torch.arange(n, device=env.device)[:, None], cols_by_env]
            d = dones.float()
            episodes.index_add_(0, idx, d)
            falls.index_add_(0, idx, extras["terminated"].float())
            finished_len.index_add_(0, idx, d * length_before)
    running = torch.zeros(r, device=env.device).index_add_(0, idx, env.episode_length_buf.float())
    tracking_sum = torch.zeros(r, 2, device=env.device).index_add_(0, idx, tracking)
    count = torch.zeros(r, device=env.device).index_add_(0, idx, ones)
    started = episodes + count
    weights = [[getattr(reward_weights(p), term) for term in tracking_terms(p)] for p in env.profiles]
    reports = []
    for k, rid in enumerate(env.robot_ids):
        reports.append(
            RobotReport(
                robot=rid,
                envs=int(count[k]),
                episodes=int(episodes[k]),
                mean_episode_length=float((finished_len[k] + running[k]) / started[k]),
                fall_rate=float(falls[k] / started[k]),
                mean_step_reward=float(reward_sum[k] / (count[k] * steps)),
                velocity_error=float(vel_err[k] / (count[k] * steps)),
                tracking_lin_vel=float(tracking_sum[k, 0] / (count[k] * steps * env.control_dt * weights[k][0])),
                tracking_yaw=float(tracking_sum[k, 1] / (count[k] * steps * env.control_dt * weights[k][1])),
                mu_out_of_range=[FEATURE_NAMES[i] for i in range(len(FEATURE_NAMES)) if env.mu_out_of_range[k][i]],
            )
        )
    return reports, ckpt


def reports_to_json(reports: list[RobotReport], ckpt: Checkpoint, **run) -> str:
    """JSON text of an evaluation."""
    return json.dumps(
        {"algo": ckpt.algo, "cohort": ckpt.cohort, "holdout": ckpt.holdout, "run": run, "robots": [asdict(r) for r in reports]},
        indent=2,
    )


# ----------------------------------------------------------------------------- export


class _QWMStep(torch.nn.Module):
    """One deterministic QWM control step as a pure function of tensors (for tracing)."""

    def __init__(self, agent):
        super().__init__()
        self.world_model = agent.world_model
        self.actor_critic = agent.actor_critic

    def forward(self, obs, mu, deter, stoch, prev_action, is_first):
        wm = self.world_model
        embed = wm.encoder(obs, mu if wm.encoder.use_mu else None)
        state = {"deter": deter, "stoch": stoch, "logits": torch.zeros_like(stoch)}
        post, _ = wm.rssm.obs_step(state, prev_action, embed, mu if wm.rssm.use_mu else None, is_first, sample=False)
        action = self.actor_critic.policy(wm.rssm.feature(post)).mean
        return action, post["deter"], post["stoch"]


class _PPOStep(torch.nn.Module):
    """The rsl_rl actor's mean on [obs, (mu)] (for tracing)."""

    def __init__(self, jit_actor, uses_mu: bool):
        super().__init__()
        self.actor = jit_actor
        self.uses_mu = uses_mu

    def forward(self, obs, mu):
        x = torch.cat([obs, mu], dim=-1) if self.uses_mu else obs
        return self.actor(x)


def _control_metadata(robots) -> dict:
    """Per robot, how an action becomes a joint target and a torque in training (deployment needs it)."""
    from qwm_newton.env import resolve_stage
    from qwm_newton.scene import control_gains, load_robot

    control = {"joint_target": "default_joint_pos + action_scale * action", "torque": "stiffness * (target - q) - damping * qd"}
    for robot in dict.fromkeys(robots):
        control[robot] = control_gains(load_robot(resolve_stage(robot))).as_json()
    return control


def export_policy(checkpoint: str | Path, out: str | Path) -> Path:
    """Write a TorchScript policy; metadata (algo, cohort, mu normaliser, I/O, and per robot the action
    scale, default pose, PD gains and torque limits the policy was trained with) as the ``qwm.json`` extra file.

    QWM: ``forward(obs[N,48], mu[N,10], deter, stoch, prev_action[N,12], is_first[N] bool) ->
    (action, deter, stoch)``; start with zero ``deter``/``stoch``/``prev_action`` and ``is_first`` true.
    PPO variants: ``forward(obs[N,48], mu[N,10]) -> action`` (mu ignored unless pme-ppo).
    """
    from qwm_newton.atomic_file import atomic_output, check_output

    out = check_output(out, "policy", "e.g. policy.pt")
    ckpt = load_checkpoint(checkpoint)
    # the temporary file exists before the tracing: an output that cannot be written is found at once
    with atomic_output(out, "policy", out.with_name(f".{out.name}.tmp")) as tmp, open(tmp, "wb") as fh:
        _write_policy(ckpt, fh)
    return out


def _write_policy(ckpt: Checkpoint, fh) -> None:
    meta = {"algo": ckpt.algo, "cohort": ckpt.cohort, "holdout": ckpt.holdout, "mu_normalizer": ckpt.mu_normalizer}
    meta["control"] = _control_metadata([*ckpt.cohort, *ckpt.holdout])
    if ckpt.algo == "qwm":
        agent = _qwm_agent(ckpt, "cpu")
        cfg = agent.config
        module = _QWMStep(agent).eval()
        example = (
            torch.zeros(2, cfg.obs_dim),
            torch.zeros(2, cfg.mu_dim),
            torch.zeros(2, cfg.rssm.deter),
            torch.zeros(2, cfg.rssm.stoch, cfg.rssm.classes),
            torch.zeros(2, cfg.action_dim),
            torch.tensor([True, False]),
        )
        meta["inputs"] = ["obs", "mu", "deter", "stoch", "prev_action", "is_first"]
        meta["outputs"] = ["action", "deter", "stoch"]
        meta["state_shapes"] = {"deter": [cfg.rssm.deter], "stoch": [cfg.rssm.stoch, cfg.rssm.classes]}
    else:
        from qwm_newton.ppo import load_ppo_policy

        policy, _ = load_ppo_policy(ckpt)
        uses_mu = "morphology" in policy.obs_groups
        module = _PPOStep(policy.actor.as_jit(), uses_mu).eval()
        example = (torch.zeros(2, 48), torch.zeros(2, 10))
        meta["inputs"] = ["obs", "mu"]
        meta["outputs"] = ["action"]
    with torch.no_grad():
        traced = torch.jit.trace(module, example, check_trace=False)
    torch.jit.save(traced, fh, _extra_files={"qwm.json": json.dumps(meta)})
