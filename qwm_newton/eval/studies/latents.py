"""What the world model's latent state knows about the robot (the paper's latent analysis).

Collection (:func:`collect_latents`): ``trajectories`` envs per robot in one heterogeneous evaluation env (every
robot of the checkpoint's cohort plus its holdout by default), the checkpoint's own deterministic QWM policy
acting (latent modes, action means). Each env gets one velocity command drawn uniformly from the env's training
ranges (vx, vy, wz each U(-1, 1), :mod:`qwm_newton.sim.kernels.commands`) with this study's seeded generator
and held for the whole trajectory: it is set before every step, so neither the env's 10 s resampling timer nor
the reset after a fall changes it, and the env's 2 % of zero ("standing") commands are left out. The first
``warmup`` control steps are run and not recorded (the posterior starts from zeros at a reset, so its first
steps are a function of mu and the first observation alone); the next ``steps`` control steps are recorded: per
env and step the posterior (h_t, z_t) the policy acted on, the noiseless base velocity at the same time, and the
age of the env's episode. A fall inside the window resets the env and its posterior as in training; those
samples are kept (the count per robot is fixed at trajectories x steps) and counted in the results
(``young_samples``: samples less than ``warmup`` steps into their episode).

h_t is the RSSM's GRU state (``deter``); z_t is its categorical latent (``stoch``, [groups, classes]), flattened
to groups x classes one-hot values (the mode: the policy is deterministic); [h, z] is the feature the heads
read, without the command that some configurations append. All coordinates are raw (not standardised).

Analysis (:func:`analyse`), per representation h, z and [h, z]:

* the silhouette score of the robot labels (:func:`silhouette_by_label`, Euclidean, every sample);
* the between-robot variance fraction (:func:`between_robot_variance_fraction`, every sample);
* PCA to 2-D of every sample (scikit-learn, its explained variance ratios reported) and t-SNE to 2-D of at most
  ``max_points`` samples (a seeded uniform subsample without replacement, the same for every representation;
  perplexity ``tsne_perplexity`` clipped to (samples - 1) / 3; PCA initialisation).

The embeddings and colour values (robot, v_x, planar base speed |v|, yaw rate |omega|) are saved to
``latents_embeddings.npz``; the figures are drawn from that file alone (:func:`plot_embeddings`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError

REPRESENTATIONS = ("h", "z", "hz")
"""The representations analysed: h_t, z_t and their concatenation [h_t, z_t]."""

REPRESENTATION_LABELS = {"h": "h", "z": "z", "hz": "[h, z]"}
"""How the tables and figures name each representation."""

COLOURS = (("robot", "robot"), ("v_x", "v_x (m/s)"), ("speed", "|v| (m/s)"), ("yaw_rate", "|ω| (rad/s)"))
"""The colour values of the figures (npz key, label): robot index, base v_x, planar base speed, |yaw rate|."""

MIN_SAMPLES = 10
"""Fewest samples (robots x trajectories x steps) the analysis accepts."""

INSTALL_HINT = "pip install 'qwm-newton[analysis]'"


@dataclass(frozen=True)
class LatentsConfig:
    """What :func:`latents` runs."""

    trajectories: int = 128
    """Trajectories (envs) per robot."""
    steps: int = 32
    """Recorded control steps per trajectory (after the warm-up)."""
    warmup: int = 50
    """Control steps run before recording starts (not recorded; 50 = 1 s)."""
    seed: int = 0
    """Seed of the env, of the commands and of the t-SNE subsample, PCA and t-SNE."""
    tsne_perplexity: float = 30.0
    """t-SNE perplexity, clipped to (samples - 1) / 3."""
    max_points: int = 4000
    """Most samples t-SNE embeds (a seeded uniform subsample when there are more)."""
    randomize: bool = True
    """Domain randomisation as in ``qwm eval``."""

    def __post_init__(self) -> None:
        if min(self.trajectories, self.steps) < 1:
            raise QwmInputError("--trajectories and --steps must be positive")
        if self.warmup < 0:
            raise QwmInputError("--warmup must not be negative")
        if not self.tsne_perplexity > 0:
            raise QwmInputError(f"--tsne-perplexity must be positive, not {self.tsne_perplexity}")
        if self.max_points < MIN_SAMPLES:
            raise QwmInputError(f"--max-points must be at least {MIN_SAMPLES}")


def require_sklearn() -> None:
    """A one-line :class:`QwmInputError` naming the extra to install where scikit-learn is missing."""
    try:
        import sklearn  # noqa: F401
    except ImportError:
        raise QwmInputError(f"the latent analysis needs scikit-learn: {INSTALL_HINT}") from None


def silhouette_by_label(x, labels) -> float | None:
    """Mean silhouette coefficient of the samples ``x`` [n, d] grouped by ``labels`` [n] (Euclidean, scikit-learn's
    ``silhouette_score``): near 1 for compact, well-separated groups, near 0 for overlapping ones. None where it
    is undefined (fewer than 2 labels, or a label per sample)."""
    from sklearn.metrics import silhouette_score

    x = np.asarray(x, dtype=np.float64)
    labels = np.asarray(labels)
    if not 2 <= len(np.unique(labels)) <= len(labels) - 1:
        return None
    return float(silhouette_score(x, labels, metric="euclidean"))


def between_robot_variance_fraction(x, labels) -> float:
    """Between-group variance / total variance of the samples ``x`` [n, d] grouped by ``labels`` [n], each summed
    over the dimensions: sum_g n_g |m_g - m|^2 / sum_i |x_i - m|^2 (m the mean of every sample, m_g of group g).
    1 for groups that are point masses, ~0 for identically distributed groups; NaN where every sample is equal."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim == 1:
        x = x[:, None]
    labels = np.asarray(labels)
    mean = x.mean(0)
    total = float(((x - mean) ** 2).sum())
    if total == 0.0:
        return float("nan")
    between = 0.0
    for label in np.unique(labels):
        group = x[labels == label]
        between += len(group) * float(((group.mean(0) - mean) ** 2).sum())
    return between / total


def _commands(num_envs: int, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, list[float]]]:
    """Uniform commands [num_envs, 3] from the env's training ranges, and the ranges."""
    from qwm_newton.sim.kernels.commands import velocity_command_params

    params = velocity_command_params()
    ranges = {name: [float(v) for v in getattr(params, name)] for name in ("lin_vel_x", "lin_vel_y", "ang_vel_z")}
    low = np.array([r[0] for r in ranges.values()])
    high = np.array([r[1] for r in ranges.values()])
    return rng.uniform(low, high, size=(num_envs, 3)).astype(np.float32), ranges


def collect_latents(policy, env, config: LatentsConfig, commands: np.ndarray, progress: bool = True) -> dict[str, np.ndarray]:
    """Run ``policy`` (a :class:`~qwm_newton.eval.evaluate.QWMPolicy`) in ``env`` with ``commands`` [num_envs, 3]
    held, ``config.warmup`` steps unrecorded, then ``config.steps`` recorded. Returns arrays of n = num_envs x steps
    samples, env-major (sample env * steps + t): ``h`` [n, deter], ``z`` [n, groups * classes], ``robot``,
    ``trajectory``, ``step``, ``episode_step`` (age of the episode), ``is_first`` [n], ``base_lin_vel`` and
    ``base_ang_vel`` [n, 3] (body frame, noiseless) and ``command`` [n, 3]."""
    import torch
    from rich.progress import Progress

    policy.reset()
    record: dict[str, list] = {key: [] for key in ("h", "z", "episode_step", "is_first", "base_lin_vel", "base_ang_vel", "command")}
    total = config.warmup + config.steps
    with torch.inference_mode(), Progress(transient=True, disable=not progress) as bar:
        task = bar.add_task("latents", total=total)
        for t in range(total):
            bar.advance(task)
            env.set_commands(commands)  # held: the env's own sampler resamples on its timer and at resets
            obs = env.get_observations()
            is_first = env.is_first.clone()
            action = policy(obs, is_first)
            if t >= config.warmup:
                state = env.privileged_state()
                stoch = policy.state["stoch"]
                record["h"].append(policy.state["deter"].float().cpu().numpy())
                record["z"].append(stoch.reshape(stoch.shape[0], -1).float().cpu().numpy())
                record["episode_step"].append(env.episode_length_buf.cpu().numpy().copy())
                record["is_first"].append(is_first.cpu().numpy())
                record["base_lin_vel"].append(state["base_lin_vel_b"].cpu().numpy())
                record["base_ang_vel"].append(state["base_ang_vel_b"].cpu().numpy())
                record["command"].append(state["command"].cpu().numpy())
            env.step(action)
    arrays = {key: np.swapaxes(np.stack(values), 0, 1).reshape(-1, *values[0].shape[1:]) for key, values in record.items()}
    n_envs = env.num_envs
    arrays["robot"] = np.repeat(env.robot_index.cpu().numpy(), config.steps)
    arrays["trajectory"] = np.repeat(np.arange(n_envs), config.steps)
    arrays["step"] = np.tile(np.arange(config.steps), n_envs)
    return arrays


def _tsne(x: np.ndarray, perplexity: float, seed: int) -> tuple[np.ndarray, float]:
    from sklearn.manifold import TSNE

    tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed)
    return tsne.fit_transform(x).astype(np.float32), float(tsne.kl_divergence_)


def analyse(samples: dict[str, np.ndarray], config: LatentsConfig) -> tuple[dict, dict[str, np.ndarray]]:
    """``(numbers, embeddings)`` of collected samples (module docstring): per representation its dimension,
    silhouette, between-robot variance fraction, PCA explained variance ratios and t-SNE KL divergence; and the
    arrays of ``latents_embeddings.npz`` (``pca_<rep>`` [n, 2], ``tsne_<rep>`` [m, 2], ``tsne_index`` [m], the
    colour values [n])."""
    from sklearn.decomposition import PCA

    features = {"h": samples["h"], "z": samples["z"], "hz": np.concatenate([samples["h"], samples["z"]], axis=1)}
    labels = samples["robot"]
    n = len(labels)
    subsample = np.random.default_rng(np.random.SeedSequence(config.seed).spawn(2)[1])
    index = np.arange(n) if n <= config.max_points else np.sort(subsample.choice(n, config.max_points, replace=False))
    perplexity = float(min(config.tsne_perplexity, (len(index) - 1) / 3))
    embeddings: dict[str, np.ndarray] = {
        "robot": labels.astype(np.int64),
        "v_x": samples["base_lin_vel"][:, 0].astype(np.float32),
        "speed": np.linalg.norm(samples["base_lin_vel"][:, :2], axis=1).astype(np.float32),
        "yaw_rate": np.abs(samples["base_ang_vel"][:, 2]).astype(np.float32),
        "command": samples["command"].astype(np.float32),
        "trajectory": samples["trajectory"],
        "step": samples["step"],
        "tsne_index": index,
    }
    numbers: dict = {}
    for rep, x in features.items():
        x = x.astype(np.float64)
        pca = PCA(n_components=2, random_state=config.seed).fit(x)
        embeddings[f"pca_{rep}"] = pca.transform(x).astype(np.float32)
        embeddings[f"tsne_{rep}"], kl = _tsne(x[index], perplexity, config.seed)
        fraction = between_robot_variance_fraction(x, labels)
        numbers[rep] = {
            "dim": int(x.shape[1]),
            "silhouette": silhouette_by_label(x, labels),
            "between_robot_variance_fraction": None if not np.isfinite(fraction) else fraction,
            "pca_explained_variance_ratio": [float(v) for v in pca.explained_variance_ratio_],
            "tsne_kl_divergence": kl,
        }
    tsne = {"points": int(len(index)), "subsampled": bool(len(index) < n), "perplexity": perplexity,
            "requested_perplexity": config.tsne_perplexity, "init": "pca"}
    return {"representations": numbers, "tsne": tsne}, embeddings


def latents(checkpoint, robots: tuple[str, ...] | None, config: LatentsConfig, device: str = "cpu",
            progress: bool = True) -> tuple[dict, dict[str, np.ndarray]]:
    """Run the study (module docstring): ``(results, embeddings)``, the JSON-able results and the arrays of
    ``latents_embeddings.npz``. ``robots`` defaults to the checkpoint's cohort plus its holdout."""
    require_sklearn()
    from qwm_newton.eval.evaluate import evaluation_env, load_policy
    from qwm_newton.learning.checkpoint import load_checkpoint
    from qwm_newton.robots.cohort import check_robot

    if robots:
        robots = tuple(dict.fromkeys(check_robot(r, "--robots") for r in robots))
    ckpt = load_checkpoint(checkpoint, device="cpu")
    if ckpt.algo != "qwm":
        raise QwmInputError(f"the latent analysis needs a QWM checkpoint (this one is {ckpt.algo})", path=str(checkpoint))
    chosen = tuple(robots or dict.fromkeys([*ckpt.cohort, *ckpt.holdout]))
    num_envs = len(chosen) * config.trajectories
    if num_envs * config.steps < MIN_SAMPLES:
        raise QwmInputError(f"the analysis needs at least {MIN_SAMPLES} samples (robots x --trajectories x --steps), "
                            f"not {num_envs * config.steps}")
    policy, ckpt = load_policy(ckpt, device=device)
    env, _ = evaluation_env(ckpt, chosen, num_envs, config.seed, device, config.randomize)
    commands, ranges = _commands(num_envs, np.random.default_rng(np.random.SeedSequence(config.seed).spawn(2)[0]))
    samples = collect_latents(policy, env, config, commands, progress)
    numbers, embeddings = analyse(samples, config)
    per_robot = {}
    for k, rid in enumerate(env.robot_ids):
        mine = samples["robot"] == k
        per_robot[rid] = {
            "held_out": rid in ckpt.holdout,
            "trajectories": int(len(np.unique(samples["trajectory"][mine]))),
            "samples": int(mine.sum()),
            "young_samples": int((samples["episode_step"][mine] < config.warmup).sum()),
            "episode_starts": int(samples["is_first"][mine].sum()),
            "mean_speed": float(embeddings["speed"][mine].mean()),
            "mean_abs_yaw_rate": float(embeddings["yaw_rate"][mine].mean()),
            "mean_v_x": float(embeddings["v_x"][mine].mean()),
        }
    embeddings["robot_ids"] = np.array(env.robot_ids)
    results = {
        "study": "latents",
        "checkpoint": str(checkpoint),
        "algo": ckpt.algo,
        "cohort": ckpt.cohort,
        "holdout": ckpt.holdout,
        "config": asdict(config),
        "device": device,
        "seeds": {
            "env": config.seed,
            "commands": f"numpy default_rng(SeedSequence({config.seed}).spawn(2)[0])",
            "tsne_subsample": f"numpy default_rng(SeedSequence({config.seed}).spawn(2)[1])",
            "pca_random_state": config.seed,
            "tsne_random_state": config.seed,
        },
        "commands": {"distribution": "uniform, one per trajectory, held (set before every step)", "ranges": ranges},
        "latent_dims": {"h": int(samples["h"].shape[1]), "z_groups": int(policy.state["stoch"].shape[1]),
                        "z_classes": int(policy.state["stoch"].shape[2])},
        "robots": per_robot,
        **numbers,
    }
    return results, embeddings


def _fmt(value, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def write_outputs(results: dict, embeddings: dict[str, np.ndarray], out: str | Path) -> list[Path]:
    """``latents.json``, ``latents.md``, ``latents_embeddings.npz`` and the figures ``latents_pca.png`` and
    ``latents_tsne.png`` (drawn from the npz, :func:`plot_embeddings`) in ``out``."""
    from qwm_newton.atomic_file import atomic_output, atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "latents.json", out / "latents.md", out / "latents_embeddings.npz"]
    atomic_write_text(files[0], json.dumps(results, indent=1) + "\n")
    cfg = results["config"]
    tsne = results["tsne"]
    dims = results["latent_dims"]
    lines = [
        f"# Latent analysis: {results['algo']} ({results['checkpoint']})",
        "",
        f"Trained on {', '.join(results['cohort'])}" + (f", {', '.join(results['holdout'])} held out" if results["holdout"] else "")
        + f"; {cfg['trajectories']} trajectories x {cfg['steps']} steps per robot after a {cfg['warmup']}-step warm-up, "
        f"seed {cfg['seed']}, device {results['device']}, domain randomisation {'on' if cfg['randomize'] else 'off'}.",
        "",
        "| representation | dim | silhouette by robot | between-robot variance fraction | PCA variance explained (2 PCs) |",
        "| --- | --- | --- | --- | --- |",
    ]
    for rep in REPRESENTATIONS:
        row = results["representations"][rep]
        lines.append(f"| {REPRESENTATION_LABELS[rep]} | {row['dim']} | {_fmt(row['silhouette'])} | "
                     f"{_fmt(row['between_robot_variance_fraction'])} | {sum(row['pca_explained_variance_ratio']):.3f} |")
    lines += ["", "| robot | held out | samples | young samples | mean \\|v\\| (m/s) | mean \\|ω\\| (rad/s) |", "| --- | --- | --- | --- | --- | --- |"]
    for rid, robot in results["robots"].items():
        lines.append(f"| {rid} | {'yes' if robot['held_out'] else 'no'} | {robot['samples']} | {robot['young_samples']} | "
                     f"{robot['mean_speed']:.3f} | {robot['mean_abs_yaw_rate']:.3f} |")
    lines += [
        "",
        "How each number was produced:",
        "",
        "* Samples: the posterior (h_t, z_t) of the checkpoint's deterministic policy acting in the evaluation env "
        "(no observation noise), one env per trajectory, each with one velocity command drawn uniformly from the "
        "training ranges (vx, vy, wz each in [-1, 1]) and held; the warm-up steps are not recorded. A fall resets an env "
        "and its posterior; 'young samples' are those fewer than warm-up steps into their episode.",
        f"* h: the RSSM's GRU state ({dims['h']} values); z: its categorical latent, the mode ({dims['z_groups']} groups x "
        f"{dims['z_classes']} classes, flattened one-hot); [h, z]: their concatenation. Raw coordinates, not standardised.",
        "* Silhouette by robot: scikit-learn's `silhouette_score` of the robot labels, Euclidean, every sample "
        "(1: compact, separate robots; 0: overlapping).",
        "* Between-robot variance fraction: sum over robots of n_r |mean_r - mean|^2 / sum over samples of "
        "|x - mean|^2 (between-robot / total variance, each summed over the dimensions; 1: each robot a point, 0: the "
        "robots' samples distributed alike).",
        f"* PCA: scikit-learn, 2 components of every sample. t-SNE: scikit-learn, {tsne['points']} samples"
        + (" (a seeded uniform subsample)" if tsne["subsampled"] else "")
        + f", perplexity {tsne['perplexity']:.1f}, PCA initialisation, random state {cfg['seed']}.",
        "* Colours: base v_x and planar speed |v| = |(v_x, v_y)| (body frame) and yaw rate |ω_z| at the sample's step, "
        "noiseless; the arrays are in latents_embeddings.npz.",
    ]
    atomic_write_text(files[1], "\n".join(lines) + "\n")
    with atomic_output(files[2], "embeddings", files[2].with_name(f".{files[2].name}.tmp")) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **embeddings)
    return files + plot_embeddings(files[2], out)


def plot_embeddings(npz: str | Path, out: str | Path) -> list[Path]:
    """``latents_pca.png`` and ``latents_tsne.png`` in ``out`` from a ``latents_embeddings.npz`` alone: per method a
    grid of rows h, z, [h, z] by columns robot, v_x, |v|, |ω|."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qwm_newton.atomic_file import atomic_output

    with np.load(npz) as data:
        arrays = {key: data[key] for key in data.files}
    robot_ids = [str(r) for r in arrays["robot_ids"]]
    cmap = plt.get_cmap("tab10" if len(robot_ids) <= 10 else "tab20")
    files = []
    for method, title in (("pca", "PCA"), ("tsne", "t-SNE")):
        rows = slice(None) if method == "pca" else arrays["tsne_index"]
        fig, axes = plt.subplots(len(REPRESENTATIONS), len(COLOURS), figsize=(4 * len(COLOURS), 3.6 * len(REPRESENTATIONS)), squeeze=False)
        for i, rep in enumerate(REPRESENTATIONS):
            xy = arrays[f"{method}_{rep}"]
            for j, (key, label) in enumerate(COLOURS):
                ax = axes[i, j]
                values = arrays[key][rows]
                if key == "robot":
                    for k, rid in enumerate(robot_ids):
                        mine = values == k
                        ax.scatter(xy[mine, 0], xy[mine, 1], s=3, color=cmap(k % cmap.N), label=rid, alpha=0.7, linewidths=0)
                    ax.legend(fontsize=7, markerscale=3, loc="best")
                else:
                    diverging = key == "v_x"
                    vmax = (float(np.abs(values).max()) or 1.0) if diverging and len(values) else None
                    points = ax.scatter(xy[:, 0], xy[:, 1], c=values, s=3, cmap="coolwarm" if diverging else "viridis",
                                        vmin=-vmax if diverging else None, vmax=vmax, alpha=0.8, linewidths=0)
                    fig.colorbar(points, ax=ax, shrink=0.85)
                ax.set_title(f"{REPRESENTATION_LABELS[rep]} by {label}", fontsize=9)
                ax.set_xticks([])
                ax.set_yticks([])
        fig.suptitle(f"{title} of the world model's latents")
        fig.tight_layout()
        path = Path(out) / f"latents_{method}.png"
        with atomic_output(path, "figure", path.with_name(f".{path.name}.tmp")) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
        plt.close(fig)
        files.append(path)
    return files
