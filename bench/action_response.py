"""Does a QWM world model know what the actions do? Its predicted response to a change of actions beside the
simulator's.

    python bench/action_response.py runs/go1/ckpt_17280.safetensors \
        --teacher tests/fixtures/ppo_go1_walker.safetensors --robot go1 --out response.json

Two envs of the same seed run the teacher (deterministic) for ``--context`` steps with the same actions, so
they are in the same states (checked: ``context_max_gap``); then env A goes on with the teacher and env B
switches to the ``--plan`` actions (``zero``: the default pose, i.e. stop walking; ``random``: standard-normal
draws; ``walker``: the control, B goes on as A does and every gap is zero; ``actor``: the checkpoint's own
actor, deterministic, its latent filtered over the context with the walker's actions) for ``--horizon`` steps.
With ``actor`` the reward rows say whether the actor walks on in the simulator from a walker's gait
(``sim_B``) and what the model predicts for the trajectory it really took (``model_B``): a model rating the
actor far above what the simulator gives is being exploited.
The world model filters the shared context and rolls its prior open loop under A's and under B's recorded
actions (latent modes). Per channel group (base linear velocity, joint positions; observation units) and
horizon step it reports

* ``sim_gap``: mean |obs_A - obs_B|, how far apart the simulator puts the two futures;
* ``model_gap``: mean |pred_A - pred_B|, how far apart the model puts them;
* ``error_A`` / ``error_B``: mean |pred - obs| under each plan;

``reward``: the mean reward per step over the horizon under each plan, the simulator's and the reward head's
(the model's units: x reward scale, ARN-normalised); and ``response_ratio`` = sum(model_gap) / sum(sim_gap) over the horizon: 1 when the model moves the future
as far as the simulator does, 0 when it ignores the actions (docs/notes.md, 2026-12-15: a model trained on a
walker's data rated standing still as high as walking).

``--handover`` measures the simulator alone, where episodes may end (the model comparison refuses a window in
which one does): the walker hands over after the context to each of the ``--plan`` list (default
``walker,zero,actor``), and per plan the xy velocity error against the command over the horizon and the falls
are reported (:func:`handover`): an actor handed a gait walks on (the walker's error), stops (zero actions')
or falls.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

GROUPS = {"lin_vel": (0, 3), "ang_vel": (3, 6), "joint_pos": (12, 24)}
"""Observation channel groups compared (slices of the 48-dim observation)."""


PLANS = ("walker", "zero", "random", "actor")
"""What takes over from the walker after the context (see the module docstring)."""


class Takeover:
    """The actions of an env that the walker drives for ``context`` steps and ``plan`` after: ``walker`` (it goes
    on), ``zero``, ``random`` (standard-normal draws of generator ``seed``) or ``actor`` (the QWM agent's
    deterministic actor, its latent filtered over the context with the walker's actions). Call once per step."""

    def __init__(self, plan: str, walker, agent, context: int, horizon: int, num_envs: int, num_actions: int, seed: int):
        import torch

        self.plan, self.walker, self.agent, self.context = plan, walker, agent, context
        self.random_plan = torch.randn(horizon, num_envs, num_actions, generator=torch.Generator().manual_seed(seed))
        self.actor_state = None

    def __call__(self, t: int, obs, env):
        import torch

        action = self.walker(obs, env.is_first.clone()).float()
        if self.plan == "actor":
            own, self.actor_state = self.agent.act(obs["policy"], env.mu, self.actor_state, env.is_first.clone(), deterministic=True,
                                                   gait_shape=env.gait_shape)
            if t >= self.context:
                action = own
            self.actor_state["action"] = action  # the latent is filtered with the action taken
        elif t >= self.context and self.plan != "walker":
            action = torch.zeros_like(action) if self.plan == "zero" else self.random_plan[t - self.context]
        return action


def action_response(
    checkpoint: str, teacher: str, robot: str, num_envs: int, context: int, horizon: int, plan: str, seed: int
) -> dict:
    import torch

    from qwm_newton.eval.evaluate import _qwm_agent, evaluation_env, load_policy
    from qwm_newton.learning.checkpoint import load_checkpoint

    ckpt = load_checkpoint(checkpoint)
    agent = _qwm_agent(ckpt, "cpu")
    wm = agent.world_model
    walker, _ = load_policy(teacher)
    envs = [evaluation_env(ckpt, (robot,), num_envs, seed, "cpu", False)[0] for _ in range(2)]
    obs = [env.get_observations() for env in envs]
    rows: list[dict[str, list]] = [{"obs": [], "action": [], "reward": []} for _ in envs]
    drivers = [Takeover(p, walker, agent, context, horizon, num_envs, envs[0].num_actions, seed) for p in ("walker", plan)]
    with torch.inference_mode():
        for t in range(context + horizon):
            actions = []
            for k, env in enumerate(envs):
                action = drivers[k](t, obs[k], env)
                rows[k]["obs"].append(obs[k]["policy"].clone())
                rows[k]["action"].append(action.clone())
                actions.append(action)
            for k, env in enumerate(envs):
                obs[k], reward, dones, _ = env.step(actions[k])
                rows[k]["reward"].append(reward.clone())
                if bool(dones.any()):
                    raise RuntimeError("an episode ended inside the measured window; use a shorter --context/--horizon")
    seq = [{key: torch.stack(value, 1) for key, value in r.items()} for r in rows]  # [N, T, ...]
    context_gap = float((seq[0]["obs"][:, :context] - seq[1]["obs"][:, :context]).abs().max())
    mu = envs[0].mu.float()
    predicted = []
    with torch.no_grad():
        for s in seq:
            batch = {"obs": s["obs"], "action": s["action"], "is_first": torch.zeros(num_envs, context + horizon, dtype=torch.bool), "mu": mu}
            predicted.append(wm.open_loop(batch, context))  # steps context .. context + horizon - 1
    # reward[t] follows action[t]: the reward of arriving at obs t + 1, in the model's units
    divisor = agent.reward_normalizer.divisor(torch.zeros(1, dtype=torch.long))[0] if agent.reward_normalizer is not None else 1.0
    true_reward = [s["reward"][:, context - 1 : -1] * agent.config.reward_scale / divisor for s in seq]
    pred_reward = [p["reward"] for p in predicted]
    true = [s["obs"][:, context:] for s in seq]
    predicted = [p["obs"] for p in predicted]
    result: dict = {
        "robot": robot,
        "plan": plan,
        "context": context,
        "horizon": horizon,
        "num_envs": num_envs,
        "context_max_gap": context_gap,
        "groups": {},
        "reward": {
            "sim_A": round(float(true_reward[0].mean()), 4),
            "sim_B": round(float(true_reward[1].mean()), 4),
            "model_A": round(float(pred_reward[0].mean()), 4),
            "model_B": round(float(pred_reward[1].mean()), 4),
        },
    }
    for name, (lo, hi) in GROUPS.items():

        def gap(a, b, lo=lo, hi=hi):
            return (a[..., lo:hi] - b[..., lo:hi]).abs().mean(dim=(0, 2))  # per horizon step

        sim_gap, model_gap = gap(true[0], true[1]), gap(predicted[0], predicted[1])
        result["groups"][name] = {
            "response_ratio": round(float(model_gap.sum() / sim_gap.sum().clamp_min(1e-9)), 4),
            "sim_gap": [round(float(x), 4) for x in sim_gap],
            "model_gap": [round(float(x), 4) for x in model_gap],
            "error_A": [round(float(x), 4) for x in gap(predicted[0], true[0])],
            "error_B": [round(float(x), 4) for x in gap(predicted[1], true[1])],
        }
    return result


def handover(
    checkpoint: str, teacher: str, robot: str, num_envs: int, context: int, horizon: int, plans: tuple[str, ...], seed: int
) -> list[dict]:
    """The simulator alone, episodes allowed to end: the walker drives ``context`` steps, then each plan ``horizon``
    steps (one env set per plan, the same seed: the same context). Per plan: ``vel_error_xy``, the mean |v_xy - c_xy|
    of the base's planar velocity against the command (base frame, m/s) over the horizon, ``vel_error_last50`` over
    its last 50 steps (or all of them), counting each env only until its episode ends; ``fell``, the envs whose
    episode terminated (not timed out) inside the horizon; ``reward_per_step``, the simulator's reward while alive.
    Does an actor handed a gait walk on, stop like zero actions, or fall (docs/notes.md, 2026-12-18)?"""
    import torch

    from qwm_newton.eval.evaluate import _qwm_agent, evaluation_env, load_policy
    from qwm_newton.learning.checkpoint import load_checkpoint

    unknown = set(plans) - set(PLANS)
    if unknown:
        raise ValueError(f"unknown plan(s) {sorted(unknown)}; known: {', '.join(PLANS)}")
    ckpt = load_checkpoint(checkpoint)
    agent = _qwm_agent(ckpt, "cpu") if "actor" in plans else None
    walker, _ = load_policy(teacher)
    results = []
    for plan in plans:
        env = evaluation_env(ckpt, (robot,), num_envs, seed, "cpu", False)[0]
        obs = env.get_observations()
        driver = Takeover(plan, walker, agent, context, horizon, num_envs, env.num_actions, seed)
        alive = torch.ones(num_envs, dtype=torch.bool)
        fell = torch.zeros(num_envs, dtype=torch.bool)
        errors, rewards = [], []
        with torch.inference_mode():
            for t in range(context + horizon):
                obs, reward, dones, extras = env.step(driver(t, obs, env))
                if t < context:
                    if bool(dones.any()):
                        raise RuntimeError("an episode ended during the walker's context; use a shorter --context")
                    continue
                state = env.privileged_state()
                error = (state["base_lin_vel_b"][:, :2] - state["command"][:, :2]).norm(dim=-1)
                alive_now = alive & ~dones.bool()  # a finished episode's state is the next one's start
                errors.append(torch.where(alive_now, error, torch.nan))
                rewards.append(torch.where(alive, reward, torch.nan))
                fell |= alive & dones.bool() & extras["terminated"].bool()
                alive = alive_now
        errors, rewards = torch.stack(errors), torch.stack(rewards)  # [horizon, envs], NaN once an episode ended
        results.append({
            "plan": plan,
            "context": context,
            "horizon": horizon,
            "envs": num_envs,
            "vel_error_xy": round(float(errors.nanmean()), 4),
            "vel_error_last50": round(float(errors[-50:].nanmean()), 4),
            "fell": int(fell.sum()),
            "reward_per_step": round(float(rewards.nanmean()), 5),
        })
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--teacher", required=True, help="the walking policy's checkpoint (any algorithm)")
    parser.add_argument("--robot", default="go1")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--context", type=int, default=40)
    parser.add_argument("--horizon", type=int, default=30)
    parser.add_argument("--plan", default=None, help="env B's actions after the context: zero (the default), random, walker "
                        "or actor; with --handover a comma list (default there: walker,zero,actor)")
    parser.add_argument("--handover", action="store_true", help="the simulator alone, episodes may end: per plan the xy velocity "
                        "error against the command and the falls after the walker hands over (handover())")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if min(args.num_envs, args.context, args.horizon) < 1:
        parser.error("--num-envs, --context and --horizon must be positive")
    plans = tuple(p.strip() for p in (args.plan or ("walker,zero,actor" if args.handover else "zero")).split(","))
    if set(plans) - set(PLANS) or (len(plans) > 1 and not args.handover):
        parser.error(f"--plan takes one of {', '.join(PLANS)} (a comma list with --handover), not {args.plan!r}")
    if args.handover:
        result = handover(args.checkpoint, args.teacher, args.robot, args.num_envs, args.context, args.horizon, plans, args.seed)
    else:
        result = action_response(
            args.checkpoint, args.teacher, args.robot, args.num_envs, args.context, args.horizon, plans[0], args.seed
        )
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
