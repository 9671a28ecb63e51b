"""Robustness to errors in mu (the paper's mu-perturbation study).

Every raw morphology feature f the policy is shown becomes f (1 + eps), eps ~ U(-delta, delta) drawn per
feature, before the training cohort's normaliser; the knee flag (``knee_config``, a discrete feature) is kept.
The simulated robot is never changed: only what the policy reads (``env.set_policy_mu``).

Protocol (:func:`mu_perturbation`): for each robot, ``draws`` perturbations per delta, each shown to
``envs_per_draw`` envs. A nominal run and one run per delta use the same env seed, so env ``i`` meets the same
commands and domain randomisation in every run until the policies' behaviour differs: each draw is compared
with the nominal run of the same envs. Reported per robot and delta: episode length and reward per step
retained (perturbed / nominal of the same envs, mean and std over the draws; the reward ratio is left out
where the nominal reward per step is not positive, as a ratio of it means nothing), and the tracking terms.
Frozen weights, deterministic actions; commands from the training ranges (the env's).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError


@dataclass(frozen=True)
class MuPerturbationConfig:
    """What :func:`mu_perturbation` runs."""

    deltas: tuple[float, ...] = (0.05, 0.1, 0.2)
    """Half-widths delta of the relative noise U(-delta, delta), each in [0, 1) (paper: 0.05, 0.1, 0.2)."""
    draws: int = 20
    """Perturbations per robot and delta (paper: 20)."""
    envs_per_draw: int = 4
    """Envs that see each perturbation (the envs per robot are ``draws`` x this)."""
    steps: int = 1000
    """Control steps per run (1000: one full episode)."""
    seed: int = 0
    """Seed of the envs (the same in every run) and of the perturbations."""
    randomize: bool = True
    """Domain randomisation as in ``qwm eval`` (the same draws in every run)."""

    def __post_init__(self) -> None:
        if not self.deltas or any(not 0.0 <= d < 1.0 for d in self.deltas):
            raise QwmInputError(f"every delta must lie in [0, 1), not {', '.join(str(d) for d in self.deltas) or 'none'}")
        if min(self.draws, self.envs_per_draw, self.steps) < 1:
            raise QwmInputError("--draws, --envs-per-draw and --steps must be positive")


def perturb(mu_raw: np.ndarray, delta: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``(perturbed, eps)``: raw features [..., 10] times (1 + eps), eps ~ U(-delta, delta) per feature, the
    knee flag's eps set to 0 (it is kept)."""
    from qwm_newton.morphology import FEATURE_NAMES

    eps = rng.uniform(-delta, delta, size=mu_raw.shape)
    eps[..., FEATURE_NAMES.index("knee_config")] = 0.0
    return mu_raw * (1.0 + eps), eps


def _group_of_each_env(robot_index: np.ndarray, num_robots: int, draws: int) -> np.ndarray:
    """Group id robot * draws + draw of each env: a robot's envs take the draws in turn."""
    group = np.empty_like(robot_index)
    for k in range(num_robots):
        envs = np.flatnonzero(robot_index == k)
        group[envs] = k * draws + np.arange(len(envs)) % draws
    return group


def mu_perturbation(checkpoint, robots: tuple[str, ...] | None, config: MuPerturbationConfig, device: str = "cpu",
                    progress: bool = True) -> dict:
    """Run the study (module docstring) and return its results as a JSON-able dict."""
    import torch

    from qwm_newton.eval.evaluate import evaluation_env, load_policy, run_episodes

    policy, ckpt = load_policy(checkpoint, device=device)
    chosen = tuple(robots or ckpt.holdout or ckpt.cohort)
    num_envs = len(chosen) * config.draws * config.envs_per_draw
    rng = np.random.default_rng(config.seed)

    def run(delta: float | None):
        env, _ = evaluation_env(ckpt, chosen, num_envs, config.seed, device, config.randomize)
        index = env.robot_index.cpu().numpy()
        groups = _group_of_each_env(index, len(env.robot_ids), config.draws)
        eps = None
        if delta is not None:
            raw = env.mu_raw_by_robot.astype(np.float64)
            perturbed, eps = perturb(np.repeat(raw, config.draws, 0), delta, rng)  # [robots * draws, 10]
            env.set_policy_mu(perturbed[groups])
        if hasattr(policy, "reset"):
            policy.reset()
        label = "nominal" if delta is None else f"delta {delta}"
        totals = run_episodes(policy, env, config.steps, progress, f"mu perturbation: {label}")
        stats = totals.reduce(torch.as_tensor(groups, device=env.device), len(env.robot_ids) * config.draws)
        return env, {key: value.cpu().numpy().reshape(len(env.robot_ids), config.draws) for key, value in stats.items()}, eps

    env, nominal, _ = run(None)
    results: dict = {
        "study": "mu_perturbation",
        "checkpoint": str(checkpoint),
        "algo": ckpt.algo,
        "cohort": ckpt.cohort,
        "holdout": ckpt.holdout,
        "config": asdict(config),
        "device": device,
        "robots": {},
    }
    for k, rid in enumerate(env.robot_ids):
        results["robots"][rid] = {
            "nominal": {key: float(value[k].mean()) for key, value in nominal.items() if key not in ("envs", "episodes")},
            "deltas": {},
        }
    for delta in config.deltas:
        _, perturbed, eps = run(delta)
        for k, rid in enumerate(env.robot_ids):
            length = perturbed["mean_episode_length"][k] / nominal["mean_episode_length"][k]
            base_reward = nominal["mean_step_reward"][k]
            reward = np.where(base_reward > 0.0, perturbed["mean_step_reward"][k] / np.where(base_reward > 0.0, base_reward, 1.0), np.nan)
            row = {
                "length_retained_mean": float(length.mean()),
                "length_retained_std": float(length.std()),
                "reward_retained_mean": float(np.nanmean(reward)) if np.isfinite(reward).any() else None,
                "reward_retained_std": float(np.nanstd(reward)) if np.isfinite(reward).any() else None,
                "fall_rate": float(perturbed["fall_rate"][k].mean()),
                "tracking_lin_vel": float(perturbed["tracking_lin_vel"][k].mean()),
                "tracking_yaw": float(perturbed["tracking_yaw"][k].mean()),
                "max_abs_eps": float(np.abs(eps[k * config.draws : (k + 1) * config.draws]).max()),
                "per_draw": {
                    "length_retained": [round(float(x), 4) for x in length],
                    "reward_retained": [None if not np.isfinite(x) else round(float(x), 4) for x in reward],
                },
            }
            results["robots"][rid]["deltas"][str(delta)] = row
    return results


def write_outputs(results: dict, out: str | Path) -> list[Path]:
    """``mu_perturbation.json``, ``.md`` (the table) and ``.png`` (retained vs delta per robot) in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qwm_newton.atomic_file import atomic_output, atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "mu_perturbation.json", out / "mu_perturbation.md", out / "mu_perturbation.png"]
    atomic_write_text(files[0], json.dumps(results, indent=1) + "\n")
    cfg = results["config"]
    lines = [
        f"# mu perturbation: {results['algo']} ({results['checkpoint']})",
        "",
        f"Trained on {', '.join(results['cohort'])}; {cfg['draws']} draws x {cfg['envs_per_draw']} envs per robot and delta, "
        f"{cfg['steps']} steps, seed {cfg['seed']}, device {results['device']}. Retained: perturbed / nominal of the same "
        "envs, mean ± std over the draws.",
        "",
        "| robot | delta | length retained | reward retained | falls | lin / yaw tracking |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for rid, robot in results["robots"].items():
        nominal = robot["nominal"]
        lines.append(f"| {rid} | 0 (nominal) | {nominal['mean_episode_length']:.1f} steps | {nominal['mean_step_reward']:.4f} /step | "
                     f"{nominal['fall_rate']:.2f} | {nominal['tracking_lin_vel']:.2f} / {nominal['tracking_yaw']:.2f} |")
        for delta, row in robot["deltas"].items():
            reward = "n/a" if row["reward_retained_mean"] is None else f"{row['reward_retained_mean']:.3f} ± {row['reward_retained_std']:.3f}"
            lines.append(f"| {rid} | {delta} | {row['length_retained_mean']:.3f} ± {row['length_retained_std']:.3f} | {reward} | "
                         f"{row['fall_rate']:.2f} | {row['tracking_lin_vel']:.2f} / {row['tracking_yaw']:.2f} |")
    atomic_write_text(files[1], "\n".join(lines) + "\n")
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for rid, robot in results["robots"].items():
        deltas = [0.0] + [float(d) for d in robot["deltas"]]
        for ax, key in zip(axes, ("length", "reward"), strict=True):
            mean = [1.0] + [row[f"{key}_retained_mean"] for row in robot["deltas"].values()]
            std = [0.0] + [row[f"{key}_retained_std"] for row in robot["deltas"].values()]
            if None in mean:
                continue
            ax.errorbar(deltas, mean, yerr=std, marker="o", capsize=3, label=rid)
    for ax, key in zip(axes, ("episode length", "reward per step"), strict=True):
        ax.set_xlabel("delta (relative mu noise)")
        ax.set_ylabel(f"{key} retained")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"mu perturbation: {results['algo']}")
    fig.tight_layout()
    with atomic_output(files[2], "figure", files[2].with_name(f".{files[2].name}.tmp")) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return files
