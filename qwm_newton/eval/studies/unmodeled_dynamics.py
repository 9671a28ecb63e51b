"""Robustness to unmodeled dynamics (the paper's unmodeled-dynamics study, with the Analytical-mu predictor).

mu stays nominal while the true robot departs from it through effects mu cannot encode:

* torque attenuation eta: the realised joint torque becomes (1 - eta) tau on all 12 joints (``env.effort_scale``);
  the effort limits, and so mu, are unchanged;
* payload p: p x the robot's nominal total mass added to the trunk at ``payload_com`` (base frame), which moves
  the trunk's COM by the payload's share (``env.set_payload``; the trunk's inertia tensor is left as it is, as
  the scene's mass randomisation leaves it).

Conditions, one factor at a time as in the paper's tables: nominal (eta = 0, p = 0), each eta > 0 of
``attenuations`` at p = 0, and each p > 0 of ``payloads`` at eta = 0.

Protocol (:func:`unmodeled_dynamics`), per checkpoint, seed and condition: a fresh env (``qwm eval``'s: no
observation noise, the checkpoint's mu normaliser; seed ``s`` gives the same commands, reset states and, with
``randomize``, domain randomisation in every condition and to every checkpoint) with the perturbation applied,
in which the checkpoint's deterministic policy runs ``steps`` control steps.

* Closed loop: ``qwm eval``'s episode length, fall rate, reward per step and e_xy per robot; length retained =
  condition / nominal of the same checkpoint, robot and seed.
* Open loop: after ``warmup`` steps a window of ``context + horizon`` steps of that run is recorded
  (observations, actions, episode starts), and the true env's simulator state is copied when it shows the
  window's step ``context - 1``. Two predictors forecast steps ``context .. context + horizon - 1`` from the
  recorded actions alone. The world model (QWM checkpoints only): the context filtered by the posterior, the
  prior rolled under the recorded actions with the nominal mu (:meth:`WorldModel.open_loop`, as
  :mod:`qwm_newton.eval.fidelity`). Analytical-mu (:mod:`qwm_newton.eval.analytical_mu`): the nominal robot in a
  second Newton scene, started from the copied state and driven by the recorded actions through the same PD,
  never told the perturbation; it needs no checkpoint, so every policy's recordings get it.

Both are scored by :func:`qwm_newton.eval.fidelity.nmse_by_step` against the recorded (perturbed) observations
on the physical channels (base linear and angular velocity, projected gravity, joint positions and
velocities); the command and previous-action channels are inputs, not predictions (the paper's rule), and a
window with an episode start after its first step is dropped for both. The normaliser is each robot's total
variance over its windows of that run; NMSE is reported at steps 1, 5, 15 and 45 (those within the horizon,
and its last) and averaged over the horizon, as mean ± std (population, ddof 0) over the seeds.

Domain randomisation is off by default: the true robot is then nominal apart from the perturbation, and the
Analytical-mu error is the perturbation's alone (exactly 0 at nominal). With ``randomize`` the true robot also
carries its randomised mass, COM shift and pushes, which Analytical-mu is not told either.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.eval.studies._labels import checkpoint_labels

METHODS: tuple[str, ...] = ("world_model", "analytical_mu")
"""The open-loop predictors, in the order of the curves' method axis."""
CLOSED_LOOP: dict[str, str] = {"episode_length": "mean_episode_length", "fall_rate": "fall_rate",
                               "mean_step_reward": "mean_step_reward", "e_xy": "velocity_error"}
"""Closed-loop numbers stored per seed, and the :meth:`EnvTotals.reduce` statistic each is."""


@dataclass(frozen=True)
class UnmodeledDynamicsConfig:
    """What :func:`unmodeled_dynamics` runs."""

    attenuations: tuple[float, ...] = (0.0, 0.1, 0.2)
    """Torque attenuations eta, each in [0, 1): the true torque is (1 - eta) tau (paper: 0.1, 0.2; 0 is the nominal
    condition, always run)."""
    payloads: tuple[float, ...] = (0.0, 0.1, 0.2)
    """Trunk payloads p as fractions of each robot's nominal total mass, each >= 0 (paper: 0.1, 0.2)."""
    payload_com: tuple[float, float, float] = (0.0, 0.0, 0.05)
    """Where the payload sits in the base frame (m): the trunk's COM moves by p M / (m_trunk + p M) times this."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Env seeds, one run per checkpoint, seed and condition."""
    num_envs: int = 32
    """Envs per robot in each run (each records one open-loop window)."""
    steps: int = 1000
    """Closed-loop control steps per run (1000: one full episode); the window lies inside them."""
    warmup: int = 100
    """Steps before the open-loop window (the robots leave their reset pose)."""
    context: int = 5
    """Window steps the world model filters before predicting (paper: 5); the analytical state is copied at the last."""
    horizon: int = 45
    """Steps predicted open loop (paper: 45)."""
    randomize: bool = False
    """Domain randomisation of the true env (off: the true robot is nominal apart from the perturbation)."""

    def __post_init__(self) -> None:
        if not self.attenuations or any(not 0.0 <= a < 1.0 for a in self.attenuations):
            raise QwmInputError(f"every attenuation must lie in [0, 1), not {', '.join(str(a) for a in self.attenuations) or 'none'}")
        if not self.payloads or any(not 0.0 <= p < math.inf for p in self.payloads):
            raise QwmInputError("every payload must be a non-negative fraction of the nominal mass, not "
                                f"{', '.join(str(p) for p in self.payloads) or 'none'}")
        if len(self.payload_com) != 3 or not all(math.isfinite(x) for x in self.payload_com):
            raise QwmInputError(f"the payload COM offset takes three finite numbers (x, y, z in m), not {self.payload_com}")
        if not self.seeds or any(s < 0 for s in self.seeds) or len(set(self.seeds)) != len(self.seeds):
            raise QwmInputError(f"seeds must be distinct non-negative integers, not {', '.join(str(s) for s in self.seeds) or 'none'}")
        if min(self.num_envs, self.steps, self.context, self.horizon) < 1 or self.warmup < 0:
            raise QwmInputError("--num-envs, --steps, --context and --horizon must be positive and --warmup non-negative")
        if self.warmup + self.context + self.horizon > self.steps:
            raise QwmInputError(f"the open-loop window (--warmup {self.warmup} + --context {self.context} + --horizon "
                                f"{self.horizon}) does not fit in --steps {self.steps}")


def conditions(config: UnmodeledDynamicsConfig) -> list[dict]:
    """The conditions run, in table order: nominal, then each eta > 0 at p = 0, then each p > 0 at eta = 0."""
    rows = [{"name": "nominal", "perturbation": "none", "level": 0.0, "attenuation": 0.0, "payload": 0.0}]
    rows += [{"name": f"torque {a:g}", "perturbation": "torque", "level": a, "attenuation": a, "payload": 0.0}
             for a in dict.fromkeys(config.attenuations) if a > 0.0]
    rows += [{"name": f"payload {p:g}", "perturbation": "payload", "level": p, "attenuation": 0.0, "payload": p}
             for p in dict.fromkeys(config.payloads) if p > 0.0]
    return rows


def report_horizons(horizon: int) -> tuple[int, ...]:
    """Prediction steps reported: 1, 5, 15 and 45 where within ``horizon``, and ``horizon`` itself."""
    return tuple(sorted({h for h in (1, 5, 15, 45) if h <= horizon} | {horizon}))


def apply_perturbation(env, attenuation: float, payload: float, payload_com=(0.0, 0.0, 0.0)) -> None:
    """Perturb ``env``'s true robots, mu untouched: every env's ``effort_scale`` becomes ``1 - attenuation``, and
    with ``payload`` > 0, ``payload`` x the nominal total mass is added to each trunk at ``payload_com``."""
    env.effort_scale[:] = 1.0 - attenuation
    if payload > 0.0:
        env.set_payload(payload, np.asarray(payload_com, dtype=np.float32))


class _WindowRecorder:
    """Wraps a policy for :func:`run_episodes`: records the observations, actions and episode starts of control
    steps ``start .. start + length - 1`` and the env's simulator state when it shows step ``start + context - 1``."""

    def __init__(self, policy, env, start: int, context: int, length: int):
        self.policy, self.env, self.start, self.context, self.length = policy, env, start, context, length
        self.t = 0
        self.state = None
        self.obs, self.action, self.is_first = [], [], []

    def __call__(self, obs, is_first):
        if self.t == self.start + self.context - 1:
            self.state = self.env.simulator_state()
        action = self.policy(obs, is_first)
        if self.start <= self.t < self.start + self.length:
            self.obs.append(obs["policy"].clone())
            self.action.append(action.clone())
            self.is_first.append(is_first.clone())
        self.t += 1
        return action


def _mean_std(values) -> dict | None:
    """``{"mean", "std"}`` (population) of the finite values; None if there are none."""
    kept = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=np.float64)
    return None if not kept.size else {"mean": float(kept.mean()), "std": float(kept.std())}


def unmodeled_dynamics(checkpoints, robots: tuple[str, ...] | None, config: UnmodeledDynamicsConfig, device: str = "cpu",
                       progress: bool = True) -> tuple[dict, dict[str, np.ndarray]]:
    """Run the study (module docstring) on ``checkpoints`` (paths, in table order; robots default to the first one's
    holdout, else its cohort). Returns the JSON-able results and the per-step NMSE curves: ``nmse``
    [conditions, robots, checkpoints, methods, seeds, horizon] (NaN: no world model, or no window scored),
    ``trajectories`` and ``analytical_fell`` [conditions, robots, checkpoints, seeds]."""
    import torch

    from qwm_newton.eval.analytical_mu import AnalyticalMuPredictor
    from qwm_newton.eval.evaluate import evaluation_env, load_policy, run_episodes
    from qwm_newton.eval.fidelity import nmse_by_step
    from qwm_newton.robots.cohort import check_robot
    from qwm_newton.sim.observation import PREDICTED_GROUPS, obs_channels, predicted_channels

    checkpoints = [Path(c) for c in checkpoints]
    if not checkpoints:
        raise QwmInputError("give at least one checkpoint")
    loaded = [load_policy(path, device=device) for path in checkpoints]
    first = loaded[0][1]
    robots = tuple(robots or first.holdout or first.cohort)
    for robot in robots:
        check_robot(robot, "--robots")
        if robots.count(robot) > 1:
            raise QwmInputError(f"--robots lists {robot} twice")
    labels = checkpoint_labels(checkpoints, [ckpt for _, ckpt in loaded])
    conds = conditions(config)
    horizons = report_horizons(config.horizon)
    scored = torch.as_tensor(predicted_channels())
    cmd_lo, cmd_hi = obs_channels("command")
    shape = (len(conds), len(robots), len(checkpoints), len(config.seeds))
    curves = np.full(shape[:3] + (len(METHODS),) + shape[3:] + (config.horizon,), np.nan, dtype=np.float64)
    trajectories = np.zeros(shape, dtype=np.int64)
    fell = np.zeros(shape, dtype=np.int64)
    closed = np.full(shape + (len(CLOSED_LOOP),), np.nan, dtype=np.float64)
    predictors: dict[int, AnalyticalMuPredictor] = {}  # seed -> the nominal twin of that seed's envs
    robot_ids = None
    c, h = config.context, config.horizon
    for k, ((policy, ckpt), label) in enumerate(zip(loaded, labels, strict=True)):
        for s, seed in enumerate(config.seeds):
            for ci, cond in enumerate(conds):
                env, _ = evaluation_env(ckpt, robots, len(robots) * config.num_envs, seed, device, config.randomize)
                robot_ids = robot_ids or tuple(env.robot_ids)
                apply_perturbation(env, cond["attenuation"], cond["payload"], config.payload_com)
                if seed not in predictors:
                    predictors[seed] = AnalyticalMuPredictor(env)
                if hasattr(policy, "reset"):
                    policy.reset()
                recorder = _WindowRecorder(policy, env, config.warmup, c, c + h)
                totals = run_episodes(recorder, env, config.steps, progress, f"unmodeled dynamics: {label}, {cond['name']}, seed {seed}")
                stats = totals.reduce(env.robot_index, len(robots))
                for j, source in enumerate(CLOSED_LOOP.values()):
                    closed[ci, :, k, s, j] = stats[source].cpu().numpy()
                obs = torch.stack(recorder.obs, 1)  # [N, context + horizon, 48]
                action = torch.stack(recorder.action, 1)
                is_first = torch.stack(recorder.is_first, 1)
                truth = obs[:, c:]
                whole = (~is_first[:, 1:].bool().any(dim=1)).cpu()
                index = env.robot_index.cpu()

                def score(predicted, m, ci=ci, k=k, s=s, whole=whole, index=index, truth=truth):
                    nmse, count = nmse_by_step(predicted[whole][..., scored].cpu(), truth.cpu()[whole][..., scored],
                                               index[whole], len(robots))
                    curves[ci, :, k, m, s] = nmse.double().numpy()
                    trajectories[ci, :, k, s] = count.numpy()

                with torch.inference_mode():
                    analytical, twin_fell = predictors[seed].predict(recorder.state, action[:, c - 1 : -1], truth[..., cmd_lo:cmd_hi])
                    score(analytical.cpu(), METHODS.index("analytical_mu"))
                    fell[ci, :, k, s] = np.bincount(index[whole & twin_fell.cpu()].numpy(), minlength=len(robots))
                    if ckpt.algo == "qwm":
                        batch = {"obs": obs, "action": action, "is_first": is_first, "mu": env.mu}
                        predicted = policy.agent.world_model.open_loop(batch, context=c)["obs"]
                        score(predicted.float().cpu(), METHODS.index("world_model"))
                env.close()

    results: dict = {
        "study": "unmodeled_dynamics",
        "config": asdict(config),
        "device": device,
        "seeds": list(config.seeds),
        "robots": list(robot_ids),
        "std": "population standard deviation over the seeds (ddof 0)",
        "nmse_rule": "squared error summed over the scored channels, averaged over the windows, divided by the robot's "
                     "total variance of those channels over its windows of the run (qwm_newton.eval.fidelity.nmse_by_step)",
        "scored_channels": list(PREDICTED_GROUPS),
        "horizons": list(horizons),
        "checkpoints": [{"label": label, "path": str(path), "algo": ckpt.algo, "cohort": list(ckpt.cohort),
                         "holdout": list(ckpt.holdout), "world_model": ckpt.algo == "qwm"}
                        for path, (_, ckpt), label in zip(checkpoints, loaded, labels, strict=True)],
        "conditions": [cond | {"payload_com": list(config.payload_com) if cond["payload"] > 0 else None} for cond in conds],
        "results": {},
    }
    for ci, cond in enumerate(conds):
        block = results["results"].setdefault(cond["name"], {})
        for r, rid in enumerate(robot_ids):
            for k, label in enumerate(labels):
                per_seed = {name: [float(x) for x in closed[ci, r, k, :, j]] for j, name in enumerate(CLOSED_LOOP)}
                nominal = closed[0, r, k, :, 0]
                per_seed["length_retained"] = [float(x) if np.isfinite(x) else None
                                               for x in closed[ci, r, k, :, 0] / np.where(nominal > 0, nominal, np.nan)]
                open_loop = {"trajectories": trajectories[ci, r, k].tolist(), "analytical_mu_fell": fell[ci, r, k].tolist()}
                for m, method in enumerate(METHODS):
                    curve = curves[ci, r, k, m]  # [seeds, horizon]
                    if method == "world_model" and loaded[k][1].algo != "qwm":
                        open_loop[method] = None
                        continue
                    over_horizon = curve.mean(axis=1)  # NaN for a seed without a scored window (left out below)
                    open_loop[method] = {
                        "at": {str(step): _mean_std(curve[:, step - 1]) for step in horizons},
                        "mean_over_horizon": _mean_std(over_horizon),
                        "per_seed_at": {str(step): [None if not np.isfinite(x) else float(x) for x in curve[:, step - 1]] for step in horizons},
                    }
                block.setdefault(rid, {})[label] = {
                    "closed_loop": {"per_seed": per_seed, "summary": {name: _mean_std(v) for name, v in per_seed.items()}},
                    "open_loop": open_loop,
                }
    arrays = {
        "nmse": curves.astype(np.float32),
        "trajectories": trajectories,
        "analytical_fell": fell,
        "conditions": np.array([cond["name"] for cond in conds]),
        "robots": np.array(robot_ids),
        "checkpoints": np.array(labels),
        "methods": np.array(METHODS),
        "seeds": np.array(config.seeds, dtype=np.int64),
        "step": np.arange(1, config.horizon + 1),
    }
    return results, arrays


def _nanmean(values: np.ndarray, axis: int) -> np.ndarray:
    """Mean of the finite entries along ``axis``; NaN where there are none (a seed without a scored window)."""
    finite = np.isfinite(values)
    count = finite.sum(axis)
    return np.where(count > 0, np.where(finite, values, 0.0).sum(axis) / np.maximum(count, 1), np.nan)


def _cell(stat: dict | None, fmt: str = ".3g") -> str:
    return "n/a" if stat is None else f"{stat['mean']:{fmt}} ± {stat['std']:{fmt}}"


def write_outputs(results: dict, arrays: dict[str, np.ndarray], out: str | Path) -> list[Path]:
    """``unmodeled_dynamics.json``, ``.md`` (the crossover table and the closed-loop table), ``.npz`` (the per-step
    NMSE curves) and ``.png`` (NMSE against the prediction step per condition, drawn from the npz) in ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from qwm_newton.atomic_file import atomic_output, atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "unmodeled_dynamics.json", out / "unmodeled_dynamics.md", out / "unmodeled_dynamics.npz",
             out / "unmodeled_dynamics.png"]
    text = json.dumps(results, indent=1) + "\n"
    atomic_write_text(files[0], text)
    results = json.loads(text)  # the tables show exactly what the JSON holds
    cfg = results["config"]
    h = cfg["horizon"]
    seeds = ", ".join(str(s) for s in results["seeds"])
    conds = results["conditions"]
    lines = [
        f"# Unmodeled dynamics on {', '.join(results['robots'])}",
        "",
        f"mu nominal; the true robot's torque attenuated ((1 - eta) tau) or its trunk loaded (p x nominal mass at "
        f"{cfg['payload_com']} m, base frame). {len(results['seeds'])} seed{'s' if len(results['seeds']) > 1 else ''} ({seeds}) "
        f"x {cfg['num_envs']} envs per robot, {cfg['steps']} steps, domain randomisation {'on' if cfg['randomize'] else 'off'}, "
        f"device {results['device']}. Mean ± std (population) over the seeds.",
        "",
        f"## Open loop: NMSE over a {h}-step horizon (context {cfg['context']}, window after {cfg['warmup']} steps)",
        "",
        "Analytical-mu: the nominal robot simulated from the true state with the recorded actions (never told the "
        "perturbation). World model: the checkpoint's prior rolled under the same actions. Scored channels: "
        f"{', '.join(results['scored_channels'])} (command and previous action are inputs); normalised by each robot's "
        "motion variance over its windows. Windows: scored windows per seed, recorded with the policy's own actions.",
        "",
        f"| perturbation | level | robot | policy (recorded) | windows | Analytical-mu, mean 1..{h} | world model, mean 1..{h} "
        f"| Analytical-mu @{h} | world model @{h} |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for cond in conds:
        for rid, rows in results["results"][cond["name"]].items():
            for label, row in rows.items():
                ol = row["open_loop"]
                wm, am = ol["world_model"], ol["analytical_mu"]
                lines.append(
                    f"| {cond['perturbation']} | {cond['level']:g} | {rid} | {label} | {'/'.join(str(n) for n in ol['trajectories'])} | "
                    f"{_cell(am['mean_over_horizon'])} | {'n/a (no world model)' if wm is None else _cell(wm['mean_over_horizon'])} | "
                    f"{_cell(am['at'][str(h)])} | {'n/a' if wm is None else _cell(wm['at'][str(h)])} |"
                )
    horizons = results["horizons"]
    lines += ["", "NMSE at prediction steps " + ", ".join(str(x) for x in horizons) + ":", "",
              "| perturbation | level | robot | policy (recorded) | predictor | " + " | ".join(f"@{x}" for x in horizons) + " |",
              "| --- | --- | --- | --- | --- | " + " | ".join("---" for _ in horizons) + " |"]
    for cond in conds:
        for rid, rows in results["results"][cond["name"]].items():
            for label, row in rows.items():
                for method, name in (("analytical_mu", "Analytical-mu"), ("world_model", "world model")):
                    stat = row["open_loop"][method]
                    if stat is not None:
                        lines.append(f"| {cond['perturbation']} | {cond['level']:g} | {rid} | {label} | {name} | "
                                     + " | ".join(_cell(stat["at"][str(x)]) for x in horizons) + " |")
    falls = [f"{cond['name']}, {rid}, {label}: {sum(row['open_loop']['analytical_mu_fell'])}"
             for cond in conds for rid, rows in results["results"][cond["name"]].items() for label, row in rows.items()
             if sum(row["open_loop"]["analytical_mu_fell"])]
    if falls:
        lines += ["", "Windows where the Analytical-mu robot fell (its prediction then holds its last observation): " + "; ".join(falls) + "."]
    lines += [
        "",
        "## Closed loop",
        "",
        "Retained: episode length in the condition / nominal, same policy, robot and seed.",
        "",
        "| policy | perturbation | level | robot | episode length | retained | fall rate | reward per step | e_xy (m/s) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label in [e["label"] for e in results["checkpoints"]]:
        for cond in conds:
            for rid, rows in results["results"][cond["name"]].items():
                s = rows[label]["closed_loop"]["summary"]
                lines.append(f"| {label} | {cond['perturbation']} | {cond['level']:g} | {rid} | {_cell(s['episode_length'], '.1f')} | "
                             f"{_cell(s['length_retained'], '.3f')} | {_cell(s['fall_rate'], '.2f')} | "
                             f"{_cell(s['mean_step_reward'], '.4f')} | {_cell(s['e_xy'], '.3f')} |")
    atomic_write_text(files[1], "\n".join(lines) + "\n")

    with atomic_output(files[2], "curves", files[2].with_name(f".{files[2].name}.tmp")) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    with np.load(files[2]) as data:  # the figure shows exactly what the npz holds
        nmse, names, robots, labels, step = (data[key] for key in ("nmse", "conditions", "robots", "checkpoints", "step"))
    cols = min(len(names), 3)
    rows_n = -(-len(names) // cols)
    fig, axes = plt.subplots(rows_n, cols, figsize=(4.2 * cols, 3.2 * rows_n), squeeze=False, sharey=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ci, name in enumerate(names):
        ax = axes[ci // cols, ci % cols]
        line = 0
        for r, rid in enumerate(robots):
            for k, label in enumerate(labels):
                for m, (method, style) in enumerate(zip(METHODS, ("-", "--"), strict=True)):
                    curve = nmse[ci, r, k, m]  # [seeds, horizon]
                    if not np.isfinite(curve).any():
                        continue
                    mean = _nanmean(curve, axis=0)
                    who = "Analytical-mu" if method == "analytical_mu" else "world model"
                    ax.plot(step, mean, style, color=colours[(r * len(labels) + k) % len(colours)],
                            label=f"{who}, {rid}" + (f", {label}" if len(labels) > 1 else ""))
                    line += 1
        ax.set_title(str(name), fontsize=9)
        ax.set_xlabel("prediction step")
        ax.grid(alpha=0.3)
        if ci % cols == 0:
            ax.set_ylabel("NMSE")
        if line:
            ax.legend(fontsize=6)
    for extra in range(len(names), rows_n * cols):
        axes[extra // cols, extra % cols].axis("off")
    fig.suptitle(f"open-loop NMSE under unmodeled dynamics (mean over seeds {seeds})", fontsize=10)
    fig.tight_layout()
    with atomic_output(files[3], "figure", files[3].with_name(f".{files[3].name}.tmp")) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return files
