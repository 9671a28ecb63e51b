"""Zero-shot transfer to held-out robots (the paper's zero-shot table).

Protocol (:func:`zero_shot`): every checkpoint (QWM, PME-PPO, a specialist, ...) runs on every robot under
``qwm eval``'s rules: frozen weights, deterministic actions, each robot's mu normalised by the normaliser of
the checkpoint's own training cohort (stored in it), no observation noise, commands from the training ranges
(the env's sampler), domain randomisation unless ``randomize=False``. Each robot gets its own env of
``num_envs`` envs per seed; seed ``s`` seeds the env (domain randomisation, commands, pushes, reset states),
so every checkpoint meets the same draws at the same seed until the policies' behaviour differs.

Reported per robot and checkpoint, per seed and as mean ± std over the seeds (the population std, ddof 0:
0 for one seed):

* episode length: mean steps over the episodes started (``qwm eval``'s mean length; at most ``steps`` and
  the env's time-out, 1000);
* reward: mean reward per step (dt-scaled); with a reference (``--specialist``), the percentage
  100 x method / reference of the reference's reward per step on the same robot and seed, left out (n/a)
  for a seed where the reference's reward per step is not positive (a percentage of it means nothing), the
  mean ± std taken over the seeds where it is defined;
* e_xy: mean over the envs of each env's mean over the steps of ||v_xy - cmd_xy|| (m/s), the noiseless
  base-frame linear velocity against the command (``qwm eval``'s velocity error);
* e_yaw: the same of |w_z - cmd_yaw| (rad/s), the noiseless base yaw rate against the commanded one.

Every env runs all ``steps`` steps, so the mean over envs of per-env means is the mean over all env-steps.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.eval.studies._labels import checkpoint_labels

METRICS: tuple[str, ...] = ("episode_length", "mean_step_reward", "reward_pct", "e_xy", "e_yaw", "fall_rate",
                            "tracking_lin_vel", "tracking_yaw")
"""Per-seed numbers stored for each robot and checkpoint (``reward_pct`` only with a reference)."""
_FROM_STATS = {"episode_length": "mean_episode_length", "mean_step_reward": "mean_step_reward", "e_xy": "velocity_error",
               "e_yaw": "yaw_error", "fall_rate": "fall_rate", "tracking_lin_vel": "tracking_lin_vel", "tracking_yaw": "tracking_yaw"}


@dataclass(frozen=True)
class ZeroShotConfig:
    """What :func:`zero_shot` runs."""

    seeds: tuple[int, ...] = (0, 1, 2)
    """Env seeds, one run per robot, checkpoint and seed (paper: 3 seeds)."""
    num_envs: int = 128
    """Envs per robot and seed (paper: 128)."""
    steps: int = 1000
    """Control steps per run (1000: one full episode, the env's time-out)."""
    randomize: bool = True
    """Domain randomisation as in ``qwm eval`` (the same draws for every checkpoint at a seed)."""

    def __post_init__(self) -> None:
        if not self.seeds:
            raise QwmInputError("give at least one seed")
        if any(s < 0 for s in self.seeds) or len(set(self.seeds)) != len(self.seeds):
            raise QwmInputError(f"seeds must be distinct non-negative integers, not {', '.join(str(s) for s in self.seeds)}")
        if min(self.num_envs, self.steps) < 1:
            raise QwmInputError("--num-envs and --steps must be positive")


def mean_std(values) -> tuple[float | None, float | None, int]:
    """``(mean, population std, count)`` of the values that are not None; ``(None, None, 0)`` if none are."""
    kept = np.asarray([v for v in values if v is not None], dtype=np.float64)
    if not kept.size:
        return None, None, 0
    return float(kept.mean()), float(kept.std()), int(kept.size)


def reward_percentage(method: float, reference: float) -> float | None:
    """100 x ``method`` / ``reference`` (rewards per step); None where ``reference`` is not positive."""
    return 100.0 * method / reference if reference > 0.0 else None


def _check_controls(ckpt, env, label: str, robot: str) -> None:
    """A one-line :class:`QwmInputError` unless the checkpoint's policy reads the env's observation and
    mu and writes its actions (sizes taken from the checkpoint's own config)."""
    if ckpt.algo == "qwm":
        wm = ckpt.config.get("world_model", {})
        wants = {"obs": wm.get("obs_dim"), "actions": wm.get("action_dim"), "mu": wm.get("mu_dim")}
    else:
        dims = ckpt.config.get("obs_dims", {})
        wants = {"obs": dims.get("policy"), "actions": ckpt.config.get("num_actions"), "mu": dims.get("morphology")}
    has = {"obs": env.num_obs, "actions": env.num_actions, "mu": int(env.mu.shape[-1])}
    wrong = [f"{key} {wants[key]} (robot: {has[key]})" for key in has if wants[key] is not None and int(wants[key]) != has[key]]
    if wrong:
        raise QwmInputError(f"{label} cannot control {robot}: it takes {', '.join(wrong)}")


def _references(robots: tuple[str, ...], refs: list[dict]) -> dict[str, dict | None]:
    """The reference of each robot: the one ``specialist`` checkpoint trained on just that robot among
    ``refs``; else, if a single reference was given, that one (for every robot); else an error."""
    chosen = {}
    for robot in robots:
        own = [r for r in refs if r["algo"] == "specialist" and r["cohort"] == [robot]]
        if len(own) > 1:
            raise QwmInputError(f"--specialist: {len(own)} specialists of {robot} given ({', '.join(r['path'] for r in own)})")
        if own:
            chosen[robot] = own[0]
        elif len(refs) == 1:
            chosen[robot] = refs[0]
        elif refs:
            raise QwmInputError(f"--specialist: none of the {len(refs)} references is a specialist of {robot}; give one "
                                "specialist checkpoint per robot, or a single reference for all")
        else:
            chosen[robot] = None
    return chosen


def zero_shot(checkpoints, robots: tuple[str, ...] | None, config: ZeroShotConfig, specialists=(), device: str = "cpu",
              progress: bool = True) -> dict:
    """Run the study (module docstring) and return its results as a JSON-able dict.

    ``checkpoints``: paths of the methods' checkpoints, in table order. ``robots``: robot ids or stage
    paths, default the first checkpoint's holdout. ``specialists``: the reward references (:func:`_references`
    picks one per robot); none: the reward column is the absolute reward per step. A checkpoint given twice
    (the same resolved path) is evaluated once."""
    from qwm_newton.eval.evaluate import evaluation_env, load_policy, run_episodes
    from qwm_newton.morphology import FEATURE_NAMES
    from qwm_newton.robots.cohort import check_robot

    checkpoints = [Path(c) for c in checkpoints]
    specialists = list({str(Path(s).resolve()): Path(s) for s in specialists}.values())  # each reference once
    if not checkpoints:
        raise QwmInputError("give at least one checkpoint")
    loaded = {}  # resolved path -> (policy, ckpt)
    for path in checkpoints + specialists:
        key = str(path.resolve())
        if key not in loaded:
            loaded[key] = load_policy(path, device=device)
    ckpt_of = {str(p): loaded[str(p.resolve())][1] for p in checkpoints + specialists}
    first = ckpt_of[str(checkpoints[0])]
    robots = tuple(robots or first.holdout)
    if not robots:
        raise QwmInputError(f"{checkpoints[0]} has no held-out robot ({first.algo} trained on {', '.join(first.cohort)}): "
                            "name the robots with --robots")
    for robot in robots:
        check_robot(robot, "--robots")
        if robots.count(robot) > 1:
            raise QwmInputError(f"--robots lists {robot} twice")

    labels = checkpoint_labels(checkpoints, [ckpt_of[str(p)] for p in checkpoints])
    entries = []
    for path, label in zip(checkpoints, labels, strict=True):
        ckpt = ckpt_of[str(path)]
        entries.append({"label": label, "path": str(path), "algo": ckpt.algo, "cohort": list(ckpt.cohort),
                        "holdout": list(ckpt.holdout), "role": "method"})
    method_keys = {str(p.resolve()): e for p, e in zip(checkpoints, entries, strict=True)}
    refs = []
    for path in specialists:
        if str(path.resolve()) in method_keys:  # the reference is one of the methods: its row, marked
            entry = method_keys[str(path.resolve())]
            entry["role"] = "method and reference"
        else:
            ckpt = ckpt_of[str(path)]
            entry = {"label": f"{checkpoint_labels([path], [ckpt])[0]} [reference]", "path": str(path), "algo": ckpt.algo,
                     "cohort": list(ckpt.cohort), "holdout": list(ckpt.holdout), "role": "reference"}
            entries.append(entry)
        if all(entry is not r for r in refs):
            refs.append(entry)
    reference_of = _references(robots, refs)

    runs: dict = {}  # (resolved path, robot, seed) -> per-seed numbers

    def run(path: str, label: str, robot: str, seed: int) -> dict:
        key = (str(Path(path).resolve()), robot, seed)
        if key not in runs:
            policy, ckpt = loaded[key[0]]
            env, _ = evaluation_env(ckpt, (robot,), config.num_envs, seed, device, config.randomize)
            _check_controls(ckpt, env, label, robot)
            if hasattr(policy, "reset"):
                policy.reset()
            totals = run_episodes(policy, env, config.steps, progress, f"zero-shot: {label} on {robot}, seed {seed}")
            stats = totals.reduce(env.robot_index, len(env.robot_ids))
            runs[key] = {name: float(stats[source][0]) for name, source in _FROM_STATS.items()}
            runs[key]["envs"], runs[key]["episodes"] = int(stats["envs"][0]), int(stats["episodes"][0])
            runs[key]["mu_out_of_range"] = [FEATURE_NAMES[i] for i in range(len(FEATURE_NAMES)) if env.mu_out_of_range[0][i]]
            runs[key]["max_episode_length"] = int(env.max_episode_length)
            env.close()
        return runs[key]

    results: dict = {
        "study": "zero_shot",
        "config": asdict(config),
        "device": device,
        "std": "population standard deviation over the seeds (ddof 0)",
        "reward_rule": "reward_pct = 100 x mean reward per step / the reference's on the same robot and seed; "
                       "null (n/a) where the reference's is not positive; mean and std over the seeds where defined",
        "checkpoints": entries,
        "robots": {},
    }
    for robot in robots:
        ref = reference_of[robot]
        ref_runs = [run(ref["path"], ref["label"], robot, s) for s in config.seeds] if ref is not None else None
        rows, max_length = {}, config.steps
        for entry in entries:
            if entry["role"] == "reference" and entry is not ref:
                continue  # the reference of another robot
            seeds = [run(entry["path"], entry["label"], robot, s) for s in config.seeds]
            max_length = min(config.steps, seeds[0]["max_episode_length"])
            per_seed = {name: [r[name] for r in seeds] for name in _FROM_STATS}
            if ref_runs is not None:
                per_seed["reward_pct"] = [reward_percentage(r["mean_step_reward"], b["mean_step_reward"])
                                          for r, b in zip(seeds, ref_runs, strict=True)]
            summary = {}
            for name in METRICS:
                if name in per_seed:
                    mean, std, count = mean_std(per_seed[name])
                    summary[name] = {"mean": mean, "std": std, "seeds": count}
            ckpt = ckpt_of[entry["path"]]
            rows[entry["label"]] = {
                "zero_shot": robot not in ckpt.cohort,
                "reference": entry is ref,
                "seeds": list(config.seeds),
                "per_seed": per_seed | {"envs": [r["envs"] for r in seeds], "episodes": [r["episodes"] for r in seeds]},
                "summary": summary,
                "mu_out_of_range": seeds[0]["mu_out_of_range"],
            }
        results["robots"][robot] = {"reference": None if ref is None else ref["label"], "max_episode_length": max_length,
                                    "rows": rows}
    return results


def cell(summary: dict | None, digits: int, unit: str = "") -> str:
    """``mean ± std`` of a summary over seeds as a table cell; ``n/a`` where it has no mean."""
    if summary is None or summary.get("mean") is None:
        return "n/a"
    return f"{summary['mean']:.{digits}f} ± {summary['std']:.{digits}f}{unit}"


def write_outputs(results: dict, out: str | Path) -> list[Path]:
    """``zero_shot.json``, ``.md`` (the paper's table) and ``.png`` (bars from the JSON's numbers) in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qwm_newton.atomic_file import atomic_output, atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "zero_shot.json", out / "zero_shot.md", out / "zero_shot.png"]
    text = json.dumps(results, indent=1) + "\n"
    atomic_write_text(files[0], text)
    results = json.loads(text)  # the table and the figure show exactly what the JSON holds
    cfg = results["config"]
    seeds = ", ".join(str(s) for s in cfg["seeds"])
    with_ref = any(r["reference"] is not None for r in results["robots"].values())
    specialist_refs = all(e["algo"] == "specialist" for e in results["checkpoints"] if "reference" in e["role"])
    reward_head = f"reward (% of {'specialist' if specialist_refs else 'reference'})" if with_ref else "reward per step (absolute)"
    lines = [
        f"# Zero-shot evaluation on {', '.join(results['robots'])}",
        "",
        f"Frozen weights, deterministic actions; each robot's mu normalised by the checkpoint's training-cohort "
        f"normaliser; commands from the training ranges; {len(cfg['seeds'])} seed{'s' if len(cfg['seeds']) > 1 else ''} "
        f"({seeds}) x {cfg['num_envs']} envs per robot, {cfg['steps']} steps, domain randomisation "
        f"{'on' if cfg['randomize'] else 'off'}, device {results['device']}. Mean ± std (population, ddof 0) over the seeds. "
        "e_xy: mean ||v_xy - cmd_xy|| (m/s), e_yaw: mean |w_z - cmd_yaw| (rad/s), per env over the steps, then over the envs.",
        "",
    ]
    if with_ref:
        lines.append("Reward: 100 x the mean reward per step / the reference's on the same robot and seed; n/a for a seed "
                     "where the reference's reward per step is not positive (mean ± std over the seeds where it is defined).")
        for robot, block in results["robots"].items():
            ref = next(e for e in results["checkpoints"] if e["label"] == block["reference"])
            lines.append(f"Reference for {robot}: {ref['label']}, {ref['path']} ({ref['algo']} trained on {', '.join(ref['cohort'])}).")
    else:
        lines.append("No --specialist given: the reward column is the absolute mean reward per step (dt-scaled), not a percentage.")
    lines += [
        "",
        f"| robot | checkpoint | trained on | episode length (of {max(b['max_episode_length'] for b in results['robots'].values())}) "
        f"| {reward_head} | e_xy (m/s) | e_yaw (rad/s) |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    notes = []
    cohort_of = {e["label"]: e["cohort"] for e in results["checkpoints"]}
    for robot, block in results["robots"].items():
        for label, row in block["rows"].items():
            s = row["summary"]
            if with_ref:
                reward = cell(s.get("reward_pct"), 1, " %")
                if s.get("reward_pct") and 0 < s["reward_pct"]["seeds"] < len(row["seeds"]):
                    reward += f" ({s['reward_pct']['seeds']}/{len(row['seeds'])} seeds)"
            else:
                reward = cell(s["mean_step_reward"], 4)
            name = f"{label} (reference)" if row["reference"] and "[reference]" not in label else label
            lines.append(f"| {robot} | {name} | {', '.join(cohort_of[label])} | {cell(s['episode_length'], 1)} | {reward} | "
                         f"{cell(s['e_xy'], 3)} | {cell(s['e_yaw'], 3)} |")
            if not row["zero_shot"] and not row["reference"]:
                notes.append(f"Warning: {label} was trained on {robot}: its {robot} row is not zero-shot.")
            if row["mu_out_of_range"]:
                notes.append(f"{robot}: mu outside the training range of {label}: {', '.join(row['mu_out_of_range'])}.")
        ref = next((e for e in results["checkpoints"] if e["label"] == block["reference"]), None)
        if ref is not None and ref["algo"] == "specialist" and ref["cohort"] != [robot]:
            notes.append(f"Warning: the reference for {robot} is a specialist of {', '.join(ref['cohort'])}, not of {robot}.")
    if notes:
        lines += [""] + notes
    atomic_write_text(files[1], "\n".join(lines) + "\n")

    panels = [("episode_length", "episode length (steps)"), ("reward_pct" if with_ref else "mean_step_reward", reward_head),
              ("e_xy", "e_xy (m/s)"), ("e_yaw", "e_yaw (rad/s)")]
    robots = list(results["robots"])
    labels = list(dict.fromkeys(label for b in results["robots"].values() for label in b["rows"]))
    width = 0.8 / max(len(labels), 1)
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels) + 1, 3.6))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (key, title) in zip(axes, panels, strict=True):
        drawn = False
        for j, label in enumerate(labels):
            xs, means, stds = [], [], []
            for i, robot in enumerate(robots):
                stat = results["robots"][robot]["rows"].get(label, {}).get("summary", {}).get(key)
                if stat and stat["mean"] is not None:
                    xs.append(i - 0.4 + width * (j + 0.5))
                    means.append(stat["mean"])
                    stds.append(stat["std"])
            ax.bar(xs, means, width, yerr=stds, capsize=3, label=label, color=colours[j % len(colours)])
            drawn = drawn or bool(xs)
        if not drawn:
            ax.text(0.5, 0.5, "n/a (no positive reference reward)", transform=ax.transAxes, ha="center", fontsize=8)
            ax.set_yticks([])
        ax.set_xticks(range(len(robots)), robots)
        ax.set_xlim(-0.5, len(robots) - 0.5)
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3, axis="y")
    handles = [plt.Rectangle((0, 0), 1, 1, color=colours[j % len(colours)]) for j in range(len(labels))]
    rows = (len(labels) + 2) // 3
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 3), fontsize=7, frameon=False)
    fig.suptitle(f"zero-shot: mean ± std over seeds {seeds}", fontsize=10)
    fig.tight_layout(rect=(0, 0.06 * rows + 0.02, 1, 1))
    with atomic_output(files[2], "figure", files[2].with_name(f".{files[2].name}.tmp")) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return files
