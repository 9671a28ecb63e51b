"""Generate docs/performance.md, and the README's results table, from bench/results/*.json.

Every figure on that page is read from a JSON file here, so the page cannot drift from its data
(as DreamerV3 keeps ``scores/`` beside a plot script). Runs whose figures no JSON holds are told,
with their dates, devices and commits, in docs/notes.md, which is written by hand.

    python bench/make_docs.py            # rewrite docs/performance.md and the README's results table
    python bench/make_docs.py --check    # exit 1 if either differs from what the data gives (tests/test_docs.py)

Stdlib only. A JSON file of a kind this script does not know is an error, so a new result cannot
be left off the page silently.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results"
PAGE = ROOT / "docs" / "performance.md"

ABOUT: dict[str, dict[str, str]] = {
    # What each file measured, and its device and commit where the JSON itself does not record them.
    # Those two are copied from the notes written when the run was made (docs/notes.md) and are marked
    # on the page; every figure comes from the JSON.
    "scene_cpu_16.json": {"what": "`bench/scene_throughput.py --num-envs 16 --steps 100 --warmup 10 --device cpu`"},
    "scene_cpu_16_v2.json": {"what": "the same, after action scale / k and the armature floor"},
    "scene_h100_4096_v1.json": {
        "what": "`bench/scene_throughput.py --num-envs 4096 --steps 100`: per-robot host syncs, solver iterations uncapped",
        "commit": "9d4cebe",
    },
    "scene_h100_v2.json": {
        "what": "`bench/scene_throughput.py --num-envs 4096 8192 --steps 50`: one host sync per step, "
        "solver iterations capped at 10/20",
        "commit": "37bb209",
    },
    "scene_h100_v3_force_stance.json": {
        "what": "`bench/scene_throughput.py --num-envs 4096 8192 --steps 50 --warmup 5`: force contact sensor inside the "
        "CUDA graph, stance gains with the source action scales, armature",
    },
    "wm_h100_paper_2048.json": {
        "what": "`bench/wm_throughput.py --preset paper --num-envs 2048 --train-ratio 0.5 --updates 10 --iterations 10`",
        "commit": "9700946",
    },
    "wm_h100_paper_2048_v2.json": {
        "what": "the same with `--updates 20 --iterations 20`: prior once per sequence, `Normal(validate_args=False)`",
    },
    "wm_h100_paper_2048_b64.json": {"what": "the same with `--batch-size 64`"},
    "wm_update_paper_cpu_compile.json": {
        "what": "`bench/wm_throughput.py --preset paper --num-envs 16 --synthetic-replay --updates 2 "
        "--variants eager,update_compiled --device cpu` (`OMP_NUM_THREADS=2`)",
        "commit": "a00a222",
    },
    "wm_update_paper_h200_decoded.json": {
        "what": "`bench/wm_throughput.py --preset paper --num-envs 2048 --synthetic-replay --updates 20` (`gpu_run.sh "
        "wm-update`), the default update with the `decoded_tracking` reward source; eager, then "
        "`update_compiled_cudagraphs` in a second call on the same machine",
        "commit": "91800dc",
    },
    "wm_update_paper_h100_b64_compiled.json": {
        "what": "`bench/wm_throughput.py --preset paper --num-envs 2048 --synthetic-replay --batch-size 64` (`gpu_run.sh "
        "wm-update`, `WM_BATCH=64`), the whole update in CUDA graphs only: 64 × 64 = 4,096 replayed steps per update",
    },
    "wm_update_smoke_cpu_ppo.json": {
        "what": "`bench/wm_throughput.py --preset smoke --num-envs 16 --synthetic-replay --updates 20 --variants eager --device cpu "
        "--set behavior.algorithm=ppo --set behavior.horizon=8 --set behavior.ppo_epochs=2 --set behavior.ppo_minibatches=2`: the "
        "update of the CPU from-scratch runs (t1-t5)",
    },
    "wm_update_trot_h200.json": {
        "what": "`bench/wm_throughput.py --preset trot --num-envs 1792 --synthetic-replay --updates 20` (`gpu_run.sh wm-update`, "
        "`WM_PRESET=trot WM_ENVS=1792`): the update of the default cohort run (PPO in imagination through the trot "
        "generator, 112 × 32 replayed steps); eager, then `update_compiled_cudagraphs`, in one call",
        "commit": "510122f",
    },
    "ppo_specialist_go1_h100.json": {
        "what": "PPO specialist Go1, 4096 envs, Isaac Lab flat config, first session's gains",
        "device": "NVIDIA H100 80GB HBM3",
        "commit": "37bb209",
    },
    "ppo_specialist_go1_v2.json": {
        "what": "PPO specialist Go1, 4096 envs, 150 s: stance gains with the source action scales",
        "device": "NVIDIA H100 80GB HBM3",
        "commit": "9700946",
    },
    "ppo_specialist_go1_v3.json": {
        "what": "PPO specialist Go1, 4096 envs, 270 s call: stance gains, action scale / k, armature floor",
        "device": "NVIDIA H100 80GB HBM3",
        "commit": "b94e66c",
    },
    "pme_ppo_holdout_anymal_d.json": {
        "what": "PME-PPO, cohort minus ANYmal-D, 4096 envs, 390 s: stance gains with the source action scales",
        "device": "NVIDIA H100 80GB HBM3",
        "commit": "9700946",
    },
    "pme_ppo_holdout_anymal_d_v2.json": {
        "what": "PME-PPO, cohort minus ANYmal-D, 4096 envs, 320 s call",
        "device": "NVIDIA H100 80GB HBM3",
        "commit": "b94e66c",
    },
    "pme_ppo_holdout_anymal_d_h200_115s.json": {
        "what": "PME-PPO, cohort minus ANYmal-D, 4096 envs, `gpu_run.sh pme` with `PME_SECONDS=150` (115 s of training): "
        "the checkpoint for the ANYmal gait measurements on the CPU",
        "device": "NVIDIA H200",
        "commit": "510122f",
    },
    "pme_ppo_holdout_anymal_d_h200_330s.json": {
        "what": "PME-PPO, cohort minus ANYmal-D, 4096 envs, `gpu_run.sh pme` with `PME_SECONDS=330` (289 s of training), "
        "alone on the GPU after the three QWM runs of session 32",
        "device": "NVIDIA H200",
        "commit": "24e6aec",
    },
    "zero_shot_anymal_d_c11_pme_ppo_dv3_cpu.json": {
        "what": "ANYmal-D held out: `c11_agent` is the QWM defaults at 8,038 updates (`qwm_cohort_h200.json`), "
        "`pme_ppo_holdout_anymal_d` PME-PPO after 289 s (`pme_ppo_holdout_anymal_d_h200_330s.json`), `dv3_agent` "
        "`--ablation dreamerv3` at 7,008 updates (`qwm_cohort_dreamerv3_h200.json`), all on one H200 and scored here on the CPU",
        "commit": "e8adbc8",
    },
    "eval_c12c_anymal_b_b2_cpu.json": {
        "what": "The QWM defaults at 11,595 updates (c12c's agent copy, `qwm_cohort_c12_h200_h100.json`) on the two robots "
        "that fell in its GPU evaluation (16 envs each: ANYmal-B 20 %, B2 16 %), with four times the envs",
        "commit": "b19d218",
    },
    "eval_c12c_b2_nominal_cpu.json": {
        "what": "The same policy on B2 alone with `--nominal`: whether its falls come with the randomisation",
        "commit": "b19d218",
    },
    "zero_shot_anymal_d_c12c_cpu.json": {
        "what": "ANYmal-D held out: `c12c_agent` is the QWM defaults at 11,595 updates (`qwm_cohort_c12_h200_h100.json`), "
        "scored here on the CPU with the settings of `zero_shot_anymal_d_c11_pme_ppo_dv3_cpu.json`, whose PME-PPO and "
        "`--ablation dreamerv3` rows it is read beside",
        "commit": "cb44049",
    },
    "mu_perturbation_c11_go1_anymal_c_cpu.json": {
        "what": "The QWM defaults at 8,038 updates (c11's agent copy, `qwm_cohort_h200.json`) on Go1 and ANYmal-C, two of "
        "its training robots",
        "commit": "0f626cf",
    },
    "qwm_paper_h100.json": {
        "what": "QWM `--preset paper --num-envs 2048`, cohort minus ANYmal-D, 3 minutes",
        "device": "NVIDIA H100 80GB HBM3",
        "commit": "37bb209",
    },
    "qwm_paper_v2.json": {
        "what": "QWM `--preset paper --num-envs 2048`, cohort minus ANYmal-D, 330 s",
        "device": "NVIDIA H100 80GB HBM3",
        "commit": "9700946",
    },
    "qwm_paper_h200_13min.json": {
        "what": "QWM `--preset paper --num-envs 2048`, cohort minus ANYmal-D, 13 minutes over four device calls "
        "(`bench/gpu_run.sh qwm-bg`)",
        "device": "NVIDIA H200 (143,771 MiB)",
        "commit": "725348c",
    },
    "standing_reward_cpu.json": {"what": "`python bench/standing_reward.py`"},
    "ppo_specialist_go1_teacher_h100.json": {
        "what": "PPO specialist Go1, 4096 envs, 210 s call (`bench/gpu_run.sh ppo`); its last checkpoint is the walking "
        "data policy `tests/fixtures/ppo_go1_walker.safetensors`",
    },
}

NOTE_MARK = "ⁿ"


def _meta(name: str, data: dict, key: str) -> str:
    """The JSON's own ``device``/``commit``, else the notes' value marked with NOTE_MARK, else a dash."""
    if data.get(key):
        return f"`{data[key]}`" if key == "commit" else str(data[key])
    noted = ABOUT.get(name, {}).get(key)
    if noted:
        return (f"`{noted}`" if key == "commit" else noted) + NOTE_MARK
    return "not recorded"


def _what(name: str) -> str:
    return ABOUT.get(name, {}).get("what", "")


def _n(x: float, digits: int = 0) -> str:
    return f"{x:,.{digits}f}"


def _mega(steps: int) -> str:
    return f"{steps / 1e6:.2f} M"


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _figure(name: str, caption: str) -> list[str]:
    """A blank line and the link to the PNG beside result file ``name``, if there is one."""
    png = RESULTS / (Path(name).stem + ".png")
    return ["", f"![{caption}](../bench/results/{png.name})"] if png.exists() else []


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    return [_row(head), _row(["---"] * len(head)), *(_row(r) for r in rows)]


def kind(data: dict) -> str:
    if "runs" in data:
        return "scene"
    if any(key.startswith("grad_steps_per_s") for key in data):
        return "wm"
    if "summary" in data and "curves" in data:
        return "curves"
    if data.get("bench") == "qwm_run":
        return "qwm_run"
    if data.get("bench") == "reward_head_fit":
        return "reward_head_fit"
    if data.get("bench") == "imagined_returns":
        return "imagined_returns"
    if data.get("bench") == "action_response":
        return "action_response"
    if data.get("bench") == "policy_latency":
        return "policy_latency"
    if data.get("bench") == "actor_on_fixed_model":
        return "actor_on_fixed_model"
    if data.get("bench") == "command_probe":
        return "command_probe"
    if data.get("bench") == "unmodeled_dynamics":
        return "unmodeled_dynamics"
    if data.get("bench") == "advantage_scales":
        return "advantage_scales"
    if "algo" in data and "run" in data and isinstance(data.get("robots"), list):  # `qwm eval --json`, as printed
        return "eval"
    if "robots" in data and all("penalty_per_step" in v for v in data["robots"].values()):
        return "standing"
    if data.get("study") == "zero_shot":
        return "zero_shot"
    if data.get("study") == "mu_perturbation":
        return "mu_perturbation"
    if data.get("bench") == "gait_statistics":
        return "gait"
    if data.get("bench") in ("trot_prior", "trot_prior_model", "trot_prior_reward", "trot_prior_generator"):
        return "trot_prior"
    if data.get("bench") == "command_response":
        return "command_response"
    if data.get("bench") == "command_response_trace":
        return "command_response_trace"
    if data.get("bench") == "gait_generator_alone":
        return "gait_generator_alone"
    if data.get("bench") == "fall_prediction":
        return "fall_prediction"
    raise ValueError("unknown kind")


def scene_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Simulator throughput",
        "",
        "`bench/scene_throughput.py`: random actions in the heterogeneous scene, the mixed 8-robot cohort against a "
        "Go1-only scene of the same size; env steps per second of wall time (control steps × envs).",
        "",
    ]
    rows = []
    for name, d in files:
        by_envs: dict[int, dict[str, dict]] = {}
        for run in d["runs"]:
            label = "mixed" if len(run["robots"]) > 1 else "+".join(run["robots"])
            by_envs.setdefault(run["num_envs"], {})[label] = run
        for envs, runs in sorted(by_envs.items()):
            mixed, single = runs.get("mixed"), runs.get("go1")
            ratio = f"{100 * mixed['env_steps_per_s'] / single['env_steps_per_s']:.0f} %" if mixed and single else ""
            steps = (mixed or single)["steps"]
            rows.append(
                [
                    f"`{name}`",
                    _meta(name, d, "device"),
                    _meta(name, d, "commit"),
                    d.get("contact_sensing", "not recorded"),
                    str(envs),
                    str(steps),
                    _n(mixed["env_steps_per_s"]) if mixed else "",
                    _n(single["env_steps_per_s"]) if single else "",
                    ratio,
                    " / ".join(f"{r['build_s']:g}" for r in (mixed, single) if r),
                ]
            )
    out += _table(
        [
            "file",
            "device",
            "commit",
            "contacts",
            "envs",
            "timed steps",
            "mixed (env-steps/s)",
            "Go1 only (env-steps/s)",
            "mixed / Go1",
            "build s (mixed / Go1)",
        ],
        rows,
    )
    out += ["", *(f"- `{name}`: {_what(name)}" for name, _ in files if _what(name))]
    return out


WM_VARIANTS = {
    "": "eager fp32",
    "_bf16": "bf16 autocast",
    "_compiled": "compiled RSSM steps",
    "_bf16_compiled": "bf16 + compiled RSSM steps",
    "_update_compiled": '`compile("default")`, whole update',
    "_wm_compiled_cudagraphs": '`compile("reduce-overhead")`, world model only',
    "_update_compiled_cudagraphs": '`compile("reduce-overhead")`, whole update (CUDA graphs)',
}


def wm_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## World-model update throughput",
        "",
        "`bench/wm_throughput.py`: `QWMAgent.train_step` (updates per second on batch × sequence-length replayed "
        "sequences, warm-up in seconds) and, where measured, full iterations (collect plus the updates the train "
        "ratio asks for) in env steps per second.",
        "",
    ]
    rows = []
    for name, d in files:
        variants = []
        for suffix, label in WM_VARIANTS.items():
            if f"grad_steps_per_s{suffix}" in d:
                warm = d.get(f"warmup_s{suffix}")
                variants.append(f"{label} {d[f'grad_steps_per_s{suffix}']:g}" + (f" ({warm:g} s)" if warm is not None else ""))
        unknown = [k for k in d if k.startswith("grad_steps_per_s") and k[len("grad_steps_per_s") :] not in WM_VARIANTS]
        if unknown:
            raise ValueError(f"{name}: unknown variants {unknown}")
        rows.append(
            [
                f"`{name}`",
                _meta(name, d, "device"),
                _meta(name, d, "commit"),
                d.get("preset", ""),
                str(d.get("num_envs", "")),
                " × ".join(str(b) for b in d.get("batch", [])),
                "synthetic replay" if d.get("synthetic_replay") else f"{d['train_ratio']:g}" if "train_ratio" in d else "",
                _n(d["iteration_env_steps_per_s"]) if "iteration_env_steps_per_s" in d else "",
                "; ".join(variants),
            ]
        )
    out += _table(
        ["file", "device", "commit", "preset", "envs", "batch", "train ratio", "iteration (env-steps/s)", "updates/s (warm-up)"],
        rows,
    )
    out += ["", *(f"- `{name}`: {_what(name)}" for name, _ in files if _what(name))]
    return out


def _when(point: dict | None) -> str:
    return f"{_mega(point['env_step'])} / {point['wall_s']:g} s" if point else "not reached"


def curves_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Training runs",
        "",
        "Per-robot summaries that `qwm_newton.eval.curves.summarize` wrote from each run's TensorBoard scalars: the last "
        "logged point, the mean of the last ten (final), when the mean episode length first stayed above 900 for ten "
        "log points, and when the return first stayed within 90 % of its final value (only for a positive final "
        "return). Episodes start at random lengths and the robots stand from the start, so the episode length is "
        "above 900 at once in the later runs; the return is the measure of learning. Episode length is in control "
        "steps out of 1000; env steps are summed over envs.",
        "",
    ]
    for name, d in files:
        summary = d["summary"]
        last = max(s["last_env_step"] for s in summary.values())
        wall = max(s["last_wall_s"] for s in summary.values())
        out += [
            f"### `{name}`",
            "",
            f"{_what(name)}. Device {_meta(name, d, 'device')}, commit {_meta(name, d, 'commit')}. "
            f"{_mega(last)} env steps in {wall:g} s of training ({_n(last / wall)} env-steps/s).",
            "",
        ]
        # Older summaries lack the later fields; a column is shown where the file has it.
        has_length = any("final_episode_length" in s for s in summary.values())
        has_final = any("final_return" in s for s in summary.values())
        head = ["robot", "last length", "last return"]
        head += ["final length"] if has_length else []
        head += ["final return"] if has_final else []
        head += ["length > 900 from"]
        head += ["return within 90 % of final from"] if has_final else []
        rows = []
        for robot, s in summary.items():
            row = [robot, f"{s['last_episode_length']:g}", f"{s['last_episode_return']:g}"]
            if has_length:
                row.append(f"{s['final_episode_length']:g}")
            if has_final:
                row.append(f"{s['final_return']:g}" if s.get("final_return") is not None else "")
            row.append(_when(s["first_over_900"]))
            if has_final:
                row.append(_when(s.get("return_at_90pct_of_final")))
            rows.append(row)
        out += _table(head, rows)
        if "eval" in d:  # the last checkpoint under `qwm eval`, where it was kept and scored
            e = d["eval"]
            out += ["", f"Its last checkpoint under `qwm eval` ({e['envs']} envs x {e['steps']} steps on {e['device']}, "
                    f"commit `{e['commit']}`): the tracking terms' share of their maximum, deployed.", ""]
            out += _table(["robot", "eval lin", "eval yaw", "eval falls"],
                          [[r["robot"] + (" (held out)" if r["robot"] in e.get("holdout", []) else ""), _pct(r["tracking_lin_vel"]),
                            _pct(r["tracking_yaw"]), _pct(r["fall_rate"])] for r in e["robots"]])
        out += _figure(name, _what(name)) + [""]
    return out[:-1]


def standing_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## What standing earns",
        "",
        "`bench/standing_reward.py`: each robot held in its default pose with zero actions, the env's own reward "
        "kernels; the penalties it pays per control step (dt-scaled) and the largest of them, the tracking reward "
        "standing earns at most and on average over commands drawn from the env's command ranges, and the share of "
        "those commands for which standing earns less than nothing.",
        "",
    ]
    for name, d in files:
        out += [f"`{name}`: device {_meta(name, d, 'device')}, commit {_meta(name, d, 'commit')}, {d['steps']} steps.", ""]
        rows = []
        for robot, r in d["robots"].items():
            worst = min(r["penalty_terms"], key=r["penalty_terms"].get)
            rows.append(
                [
                    robot,
                    f"{r['penalty_per_step']:.4f}",
                    f"`{worst}` {r['penalty_terms'][worst]:.4f}",
                    f"{r['tracking_per_step_max']:g}",
                    f"{r['standing_reward_per_step_mean']:.4f}",
                    f"{100 * r['share_of_commands_negative']:.0f} %",
                ]
            )
        out += _table(
            [
                "robot",
                "penalty / step",
                "largest penalty term",
                "tracking / step, max",
                "standing reward / step, mean",
                "commands where standing < 0",
            ],
            rows,
        )
    return out


def _scene(d: dict, envs: int) -> str:
    runs = {("mixed" if len(r["robots"]) > 1 else r["robots"][0]): r for r in d["runs"] if r["num_envs"] == envs}
    mixed, go1 = runs["mixed"]["env_steps_per_s"], runs["go1"]["env_steps_per_s"]
    return f"{_n(mixed)} env-steps/s at {envs} envs ({100 * mixed / go1:.0f} % of a Go1-only scene)"


def _wm(d: dict) -> str:
    batch = " × ".join(str(b) for b in d["batch"])
    iteration = _n(d["iteration_env_steps_per_s"])
    return f"{d['grad_steps_per_s']:g} updates/s on {batch} sequences; full iterations {iteration} env-steps/s"


def _episodes(d: dict) -> str:
    summary = d["summary"]
    up = [r for r, s in summary.items() if s.get("final_episode_length", s["last_episode_length"]) >= 999.5]
    down = ", ".join(
        f"{r} {s.get('final_episode_length', s['last_episode_length']):g}" for r, s in summary.items() if r not in up
    )
    last = max(s["last_env_step"] for s in summary.values())
    wall = max(s["last_wall_s"] for s in summary.values())
    kind = "final" if any("final_episode_length" in s for s in summary.values()) else "last"
    return (
        f"{kind} episode length 1000 for {len(up)} of {len(summary)} training robots" + (f" ({down})" if down else "")
        + f"; {_mega(last)} env steps in {wall:g} s"
    )


def _return(d: dict, robot: str) -> str:
    s = d["summary"][robot]
    return f"final return {s['final_return']:g}, within 90 % of it from {_when(s['return_at_90pct_of_final'])}"


HEADLINES: list[tuple[str, str, object]] = [
    # (what, result file, the figure from its data); the README's results table.
    ("simulator, mixed 8-robot cohort", "scene_h100_v3_force_stance.json", lambda d: _scene(d, 8192)),
    ("world-model update, paper width", "wm_h100_paper_2048_v2.json", _wm),
    ("PPO specialist, Go1", "ppo_specialist_go1_v3.json", lambda d: _return(d, "go1")),
    ("PME-PPO, ANYmal-D held out", "pme_ppo_holdout_anymal_d_v2.json", _episodes),
    ("PME-PPO, ANYmal-D held out, 289 s", "pme_ppo_holdout_anymal_d_h200_330s.json", lambda d: _deployed(d)),
    ("QWM, the defaults, ANYmal-D held out, 11,526 updates", "qwm_cohort_c12_h200_h100.json", lambda d: _deployed(d)),
    ("QWM, `--ablation dreamerv3` (plain DreamerV3), 7,008 updates", "qwm_cohort_dreamerv3_h200.json", lambda d: _deployed(d)),
]


def _deployed(d: dict) -> str:
    """The range of the training robots' linear-velocity tracking under `qwm eval`, and the held-out robot's."""
    e = d["eval"]
    held = set(e.get("holdout") or {r["robot"] for r in e["robots"]} - set(d["robots"]))  # a qwm_run record: not trained on
    trained = [r for r in e["robots"] if r["robot"] not in held]
    low, high = min(trained, key=lambda r: r["tracking_lin_vel"]), max(trained, key=lambda r: r["tracking_lin_vel"])
    zero_shot = ", ".join(f"{_pct(r['tracking_lin_vel'])} zero-shot on {r['robot']}" for r in e["robots"] if r["robot"] in held)
    return (f"deployed linear-velocity tracking {_pct(low['tracking_lin_vel'])} ({low['robot']}) to "
            f"{_pct(high['tracking_lin_vel'])} ({high['robot']}) of its maximum on the training robots (standing: ~20 %)"
            + (f"; {zero_shot}" if zero_shot else ""))
README_BEGIN, README_END = "<!-- results:begin (bench/make_docs.py) -->", "<!-- results:end -->"


def headline(results: Path = RESULTS) -> str:
    rows = []
    for what, name, figure in HEADLINES:
        d = json.loads((results / name).read_text())
        rows.append([what, _meta(name, d, "device"), _meta(name, d, "commit"), figure(d), f"[`{name}`](bench/results/{name})"])
    return "\n".join(_table(["run", "device", "commit", "result", "data"], rows))


def update_readme(text: str, results: Path = RESULTS) -> str:
    """``text`` with the block between README_BEGIN and README_END replaced by the headline table."""
    start, end = text.index(README_BEGIN) + len(README_BEGIN), text.index(README_END)
    return text[:start] + "\n" + headline(results) + "\n" + text[end:]


def _pct(x: float | None) -> str:
    return "" if x is None else f"{100 * x:.0f} %"


def qwm_run_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## QWM learning runs",
        "",
        "Records of `bench/qwm_run_record.py`: per robot, the mean episode length and the tracking terms' share of "
        "their maximum over the last tenth of the run (standing still earns ~20 % linear and ~45 % yaw for the "
        "standard robots; from finished episodes, and in runs since 2026-12-21 also per step, over every step "
        "collected), the same shares of the frozen policy under `qwm eval` where it ran, and the learning "
        "diagnostics over four spans of the run.",
        "",
    ]
    for name, d in files:
        out += [
            f"### `{name}`",
            "",
            f"{d['what']}. Device {d['device']}, commit `{d['commit']}`. {_mega(d['env_steps'])} env steps, "
            f"{_n(d['updates'])} updates in {d['wall_s']:g} s.",
            "",
        ]
        evaluated = {r["robot"]: r for r in d.get("eval", {}).get("robots", [])}
        per_step = any("tracking_step_lin_vel" in r for r in d["robots"].values())
        head = ["robot", "length", "lin tracking", "yaw tracking"]
        head += ["lin per step", "yaw per step"] if per_step else []
        head += ["eval lin", "eval yaw", "eval falls"] if evaluated else []
        rows = []
        for robot in sorted(set(d["robots"]) | set(evaluated)):
            r = d["robots"].get(robot, {})
            row = [robot if robot in d["robots"] else f"{robot} (held out)"]
            row += [f"{r['episode_length']:g}" if r.get("episode_length") is not None else "", _pct(r.get("tracking_lin_vel")),
                    _pct(r.get("tracking_yaw"))]
            if per_step:
                row += [_pct(r.get("tracking_step_lin_vel")), _pct(r.get("tracking_step_yaw"))]
            if evaluated:
                e = evaluated.get(robot, {})
                row += [_pct(e.get("tracking_lin_vel")), _pct(e.get("tracking_yaw")), _pct(e.get("fall_rate"))]
            rows.append(row)
        out += _table(head, rows) + [""]
        diag = d["diagnostics"]
        spans = diag["steps"]
        out += _table(
            ["diagnostic", *(f"to {_mega(s)}" for s in spans)],
            [[tag, *("" if v is None else f"{v:g}" for v in values)] for tag, values in diag.items() if tag != "steps"],
        )
        out += _figure(name, d["what"]) + [""]
    return out[:-1]


def reward_head_fit_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Reward head on fixed data",
        "",
        "`bench/reward_head_fit.py`: world-model updates only, on a fixed replay of one robot collected by the "
        "untrained actor; the reward head's explained variance on fixed replayed batches after each number of updates.",
        "",
    ]
    for name, d in files:
        variants = d["variants"]
        updates = [c["update"] for c in next(iter(variants.values()))["curve"]]
        out += [
            f"### `{name}`",
            "",
            f"{d['robot']}, preset `{d['preset']}`, {d['env_steps']:,} env steps of data. Device {d['device']}, "
            f"commit `{d['commit']}`.",
            "",
        ]
        if d.get("collect_with"):
            out += [f"Collected with `{d['collect_with']}`'s deterministic policy.", ""]
        out += _table(
            ["variant", "overrides", *(str(u) for u in updates)],
            [[k, " ".join(f"`{o}`" for o in v["overrides"]) or "the run's defaults", *(f"{c['reward_ev']:g}" for c in v["curve"])]
             for k, v in variants.items()],
        )
        if "cont_acc_terminal" in next(iter(variants.values()))["curve"][0]:  # recorded since session 25
            out += ["", "The continuation head's accuracy on the probes' terminal steps (falls) / on the others:", ""]

            def acc(c: dict) -> str:
                terminal = "n/a" if c["cont_acc_terminal"] is None else f"{c['cont_acc_terminal']:g}"
                return f"{terminal} / {c['cont_acc_live']:g}"

            out += _table(["variant", "terminal steps", *(str(u) for u in updates)],
                          [[k, str(v["curve"][0]["terminal_steps"]), *(acc(c) for c in v["curve"])] for k, v in variants.items()])
        out.append("")
    return out[:-1]


def fall_prediction_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Fall prediction",
        "",
        "`bench/fall_prediction.py`: a QWM checkpoint's deterministic policy on one robot; its world model's "
        "p(continue) on the observations where the robot really fell and on the others, and the shares it marks "
        "terminal (p < 0.5, the mode imagination ends an episode on).",
        "",
    ]
    rows = [[f"`{name}`", d["robot"], f"{d['num_envs']} × {d['steps']}", str(d["falls"]),
             "n/a" if d["p_continue_fallen"] is None else f"{d['p_continue_fallen']:.3f}", f"{d['p_continue_other']:.3f}",
             "n/a" if d["falls_marked_terminal"] is None else f"{d['falls_marked_terminal']:.2f}", f"{d['other_marked_terminal']:.3f}",
             d["device"], f"`{d['commit']}`"] for name, d in files]
    out += _table(["file", "robot", "envs × steps", "falls", "p(continue), fallen", "p(continue), other",
                   "falls marked terminal", "other steps marked terminal", "device", "commit"], rows)
    out += ["", *(f"- `{name}`: {d['what']}" for name, d in files if d.get("what"))]
    return out


def imagined_returns_section(files: list[tuple[str, dict]]) -> list[str]:
    out = ["## What the world model predicts each policy earns", ""]
    for name, d in files:
        out += [f"### `{name}`", "", f"{d['what']}. Device {d['device']}, commit `{d['commit']}`.", ""]
        runs = d["checkpoints"]
        policies = list(next(iter(runs.values()))["imagined_reward_per_step"])
        errors = all("imagined_vel_error_xy" in r for r in runs.values())  # the decoded velocity errors (2026-12-18 on)
        out += _table(
            ["checkpoint", *(f"imagined: {p}" for p in policies), "the walker, real",
             *((*(f"decoded xy velocity error: {p}" for p in policies), "the walker's real xy velocity error") if errors else ())],
            [[run, *(f"{r['imagined_reward_per_step'][p]:g}" for p in policies), f"{r['walker_real_reward_per_step']:g}",
              *((*(f"{r['imagined_vel_error_xy'][p]:g}" for p in policies), f"{r['walker_real_vel_error_xy']:g}") if errors else ())]
             for run, r in runs.items()],
        )
        out.append("")
    return out[:-1]


def zero_shot_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Zero-shot on held-out robots",
        "",
        "`qwm study zero-shot`: each checkpoint's frozen deterministic policy on robots it never saw, mean ± std over "
        "seeds; the tracking terms' share of their maximum (standing still earns ~20 % linear, ~45 % yaw), the velocity "
        "errors and the fall rate.",
        "",
    ]
    for name, d in files:
        c = d["config"]
        rows = []
        for robot, r in d["robots"].items():
            for label, row in r["rows"].items():
                m = row["summary"]
                rows.append([robot, label, _pm(m["tracking_lin_vel"]), _pm(m["tracking_yaw"]), _pm(m["e_xy"]), _pm(m["e_yaw"]),
                             _pm(m["fall_rate"])])
        out += _study_entry(name, d, f"{len(c['seeds'])} seeds × {c['num_envs']} envs × {c['steps']} steps, randomisation "
                            f"{'on' if c['randomize'] else 'off'}",
                            ["robot", "checkpoint", "linear tracking", "yaw tracking", "e_xy (m/s)", "e_yaw (rad/s)", "fall rate"], rows)
    return out[:-1]


def _study_entry(name: str, d: dict, setup: str, head: list[str], rows: list[list[str]]) -> list[str]:
    """One `qwm study` record's subsection: its description, device, commit and set-up, its table, its figure."""
    return [f"### `{name}`", "", f"{_what(name)}. Device {d['device']}, commit {_meta(name, d, 'commit')}; {setup}.", "",
            *_table(head, rows), *_figure(name, _what(name)), ""]


def mu_perturbation_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Robustness to mu errors",
        "",
        "`qwm study mu-perturbation`: the policy shown a morphology vector with each feature scaled by a random factor in "
        "[1 - delta, 1 + delta] (the robot itself unchanged); episode length and reward per step retained (perturbed over "
        "nominal, the same envs; mean ± std over the draws), with the tracking terms' share of their maximum and the fall "
        "rate.",
        "",
    ]
    for name, d in files:
        c = d["config"]
        rows = []
        for robot, r in d["robots"].items():
            n = r["nominal"]
            rows.append([robot, "0 (nominal)", "1", "1", _pct(n["tracking_lin_vel"]), _pct(n["tracking_yaw"]), _pct(n["fall_rate"])])
            for delta, row in r["deltas"].items():
                reward = "n/a" if row["reward_retained_mean"] is None else f"{row['reward_retained_mean']:.3f} ± {row['reward_retained_std']:.2g}"
                rows.append([robot, delta, f"{row['length_retained_mean']:.3f} ± {row['length_retained_std']:.2g}", reward,
                             _pct(row["tracking_lin_vel"]), _pct(row["tracking_yaw"]), _pct(row["fall_rate"])])
        out += _study_entry(name, d, f"{d['algo']} trained on {', '.join(d['cohort'])}; {c['draws']} draws × {c['envs_per_draw']} "
                            f"envs per robot and delta, {c['steps']} steps",
                            ["robot", "delta", "length retained", "reward retained", "linear tracking", "yaw tracking", "falls"], rows)
    return out[:-1]


def advantage_scales_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Each robot's PPO advantages in imagination",
        "",
        "`bench/advantage_scales.py`: the checkpoint's deployed policy drives each robot, the world model filters the "
        "recording, and from every posterior state past the first quarter the actor imagines one PPO rollout: the std "
        "of each robot's GAE advantages (before any normalisation), the mean imagined reward per step (the model's "
        "units) and its std over the rollouts, the std of the critic's values over the start states, and the share of "
        "imagined steps alive.",
        "",
    ]
    for name, d in files:
        out += [f"### `{name}`", "", f"{d['what']}. {d['num_envs']} envs x {d['steps']} steps. Device {d['device']}, "
                f"commit `{d['commit']}`.", ""]
        values = all("value_std" in r for r in d["robots"])
        out += _table(["robot", "starts", "horizon", "advantage std", "imagined reward / step", "its std over rollouts",
                       *(["critic value std over starts"] if values else []), "alive"],
                      [[r["robot"], str(r["starts"]), str(r["horizon"]), f"{r['advantage_std']:.3f}", f"{r['imagined_reward_per_step']:.4f}",
                        f"{r['imagined_reward_std_over_rollouts']:.4f}", *([f"{r['value_std']:.3f}"] if values else []), f"{r['alive']:.2f}"]
                       for r in d["robots"]])
        out.append("")
    return out[:-1]


def action_response_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## What the world model predicts when the robot stops acting",
        "",
        "`bench/action_response.py`: two envs of one seed run the walker for a context, then env B takes zero actions; "
        "the model rolls open loop under each env's actions. *Response* is how far apart the model puts the two "
        "futures relative to the simulator (1: as far, 0: it ignores the actions); rewards per step over the horizon, "
        "in the model's units.",
        "",
    ]
    for name, d in files:
        out += [f"### `{name}`", "", f"{d['what']} Device {d['device']}, commit `{d['commit']}`.", ""]
        rows = []
        for run, r in d["checkpoints"].items():
            ratio = {g: v["response_ratio"] for g, v in r["groups"].items()}
            rows.append([run, *(f"{ratio[g]:g}" for g in ("lin_vel", "joint_pos")),
                         *(f"{r['reward'][k]:g}" for k in ("sim_A", "model_A", "sim_B", "model_B"))])
        for row in d.get("world_model_only", []):
            rows.append([f"world model only, {row['run']}, {row['updates']} updates", f"{row['ratio']['lin_vel']:g}",
                         f"{row['ratio']['joint_pos']:g}", *(f"{row['reward'][k]:g}" for k in ("sim_A", "model_A", "sim_B", "model_B"))])
        out += _table(
            ["model", "response: base velocity", "response: joints", "walking: sim", "walking: model",
             "stopped: sim", "stopped: model"],
            rows,
        )
        out.append("")
    return out[:-1]


def actor_on_fixed_model_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## A fresh actor in a frozen world model",
        "",
        "`bench/actor_on_fixed_model.py`: a new actor-critic trained by imagination in a checkpoint's frozen world "
        "model from its replay. *Deployed*: `qwm eval`'s tracking fractions from the episode start. *Handed a gait*: "
        "the walker for 40 steps, then the actor (`bench/action_response.py --plan actor`), linear tracking over "
        "the next 30 steps in the simulator and in the model's decoded observations (the walker's own: "
        "the simulator's and the model's figures in the first row).",
        "",
    ]
    for name, d in files:
        out += [f"### `{name}`", "", f"{d['what']} Device {d['device']}, commit `{d['commit']}`.", ""]
        handover = any("handover_vel_error_xy" in r for r in d["rows"])  # action_response --handover (2026-12-18 on)
        keys = ("deployed_lin_vel", "deployed_yaw", *(("handover_vel_error_xy", "handover_falls") if handover else
                                                      ("handover_tracking_sim", "handover_tracking_model")))
        out += _table(
            ["actor", "updates", "deployed: linear", "deployed: yaw",
             *(("handed a gait: xy velocity error", "handed a gait: falls") if handover else
               ("handed a gait: simulator", "handed a gait: model"))],
            [[r["actor"], str(r["updates"]), *(f"{r[k]:g}" if r.get(k) is not None else "-" for k in keys)] for r in d["rows"]],
        )
        out.append("")
    return out[:-1]


def command_probe_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Does the model state carry the velocity command?",
        "",
        "`bench/command_probe.py`: the walker drives; R² of the command (vx, vy, wz) decoded from the filtered "
        "states, from the prior rolled open loop (its first 5 and last 10 steps), and by a linear probe of the "
        "feature fitted on half the envs and scored on the others.",
        "",
    ]
    for name, d in files:
        out += [f"### `{name}`", "", f"{d['what']} Device {d['device']}, commit `{d['commit']}`.", ""]
        out += _table(
            ["checkpoint", "command an input", "decoded, filtered", "decoded, open loop 1-5", "decoded, open loop last 10",
             "linear probe"],
            [[run, "yes" if r["command_input"] else "no",
              *(" / ".join(f"{x:g}" for x in r[k]) for k in ("posterior_decode", "open_loop_first5", "open_loop_last10", "linear_probe"))]
             for run, r in d["checkpoints"].items()],
        )
        out.append("")
    return out[:-1]


def policy_latency_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Exported policies: per-step latency",
        "",
        "`bench/policy_latency.py`: one call per control step at batch 1, one CPU thread, QWM's recurrent state fed "
        "back; the goal is p99 < 1 ms (the 50 Hz budget is 20 ms).",
        "",
    ]
    for name, d in files:
        load = d["load_average"]["start"][0]
        out += [f"### `{name}`", "", f"{d.get('what', '')} Device {d['device']} ({d['cpu_count']} cores, load "
                f"average {load:g} at the start), commit `{d['commit']}`, torch {d['torch']}, onnxruntime {d['onnxruntime']}.", ""]
        out += _table(
            ["policy", "runtime", "steps", "p50 (µs)", "p99 (µs)", "p99 < 1 ms"],
            [[p.get("label", p["source"]), p["runtime"], str(p["steps"]), f"{p['p50_us']:.0f}", f"{p['p99_us']:.0f}",
              "yes" if p["p99_us"] < d["goal_p99_us"] else "no"] for p in d["policies"]],
        )
        out.append("")
    return out[:-1]


def unmodeled_dynamics_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Unmodeled dynamics: Analytical-μ and the world model",
        "",
        "`qwm study unmodeled-dynamics`: mean open-loop NMSE over the horizon (mean ± std over seeds) of the Analytical-μ "
        "predictor and of the world model (QWM checkpoints only), each on the policy's own recorded windows, and the "
        "closed-loop episode length retained relative to nominal.",
        "",
    ]
    for name, d in files:
        s = d["study"]
        out += [f"### `{name}`", "", f"{d['what']}. Device {d['device']}, commit `{d['commit']}`.", ""]
        rows = []
        for condition, by_robot in s["results"].items():
            for robot, by_policy in by_robot.items():
                for policy, r in by_policy.items():
                    ol = r["open_loop"]
                    wm = ol.get("world_model")
                    rows.append([condition, robot, policy, _pm(ol["analytical_mu"]["mean_over_horizon"]),
                                 _pm(wm["mean_over_horizon"]) if wm else "n/a", _pm(r["closed_loop"]["summary"]["length_retained"])])
        out += _table(["condition", "robot", "policy (recorded)", "Analytical-μ NMSE", "world-model NMSE", "length retained"], rows)
        out.append("")
    return out[:-1]


def gait_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## How a policy moves its legs",
        "",
        "`bench/gait_statistics.py`: a checkpoint's deterministic policy in the simulator; the dominant frequency of its "
        "hip-flexion and knee actions and the correlation over time of each leg's with the front-left leg's (a trot: "
        "the diagonal RR positive, FR and RL negative).",
        "",
    ]
    for name, d in files:
        out += [f"`{name}`: `{d['checkpoint']}` on {d['robot']}, {d['num_envs']} envs × {d['steps']} steps (first {d['settle']} "
                f"dropped), {d['falls']} falls. Device {_meta(name, d, 'device')}, commit {_meta(name, d, 'commit')}.", ""]
        rows = [[kind, f"{d['peak_hz'][kind]:g}", *(f"{d['correlation_with_FL'][kind][leg]:+.2f}" for leg in ("FR", "RL", "RR"))]
                for kind in d["peak_hz"]]
        out += _table(["joint", "peak (Hz)", "corr. with FL: FR", "RL", "RR"], rows)
        out.append("")
    return out[:-1]


def trot_prior_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## The trot prior",
        "",
        "`bench/trot_prior.py`: open-loop `TrotNoise` actions alone (`qwm train --collect-trot`'s exploration prior), "
        "the forward velocity of the forward and the backward trots (m/s) and the falls; with `--checkpoint`, a world "
        "model's decoded forward velocity rolled open loop under a recorded trot, beside the simulator's and beside zero "
        "actions', and its rating of the two; with `--commands`, the simulator's reward per step of a forward trot against "
        "zero actions at a held command; with `--commands --generator`, that of the policy's own trot generator "
        "(`gait.kind=trot`) over a grid of cadences and amplitudes, standing (hip 0, knee 0) first.",
        "",
    ]
    for name, d in files:
        hz = f"{d['hz'][0]:g}-{d['hz'][1]:g} Hz" if "hz" in d else "3 Hz, forward trots, the command held"
        if d["bench"] == "trot_prior_generator":
            hz = "the policy's generator open loop (no turn, no residual), the command held"
            shaped = d["rows"][0].get("shaped")  # recorded since session 25; before, the pattern was in each robot's units
            hz += ", the pattern mapped onto the robot by its gait shape" if shaped else ", the pattern in the robot's own action units"
        out += [f"`{name}`: {d['robot']}, {d['num_envs']} envs, {hz}. Device "
                f"{_meta(name, d, 'device')}, commit {_meta(name, d, 'commit')}.", ""]
        if d["bench"] == "trot_prior_reward":
            plans = [p for p in ("trot", "zero_actions", "policy") if p in d["rows"][0]]

            def cell(plan: dict) -> str:
                text = f"{plan['reward_per_step']:+.4f} ({plan['tracking_per_step']:.4f} / {plan['rest_per_step']:+.4f})"
                terms = plan.get("terms")  # the two tracking terms, when the bench recorded every term
                return text if terms is None else f"{text}; lin {terms['track_lin_vel_xy_exp']:.4f}, yaw {terms['track_ang_vel_z_exp']:.4f}"

            if d.get("policy"):
                out += [f"Policy: `{Path(d['policy']).name}`; trots {'without' if d['rows'][0].get('straight') else 'with'} a turn.", ""]
            rows = [[f"{r['amplitude']:g}", f"{r['command_vx']:g}", *(cell(r[p]) for p in plans)] for r in d["rows"]]
            labels = {"trot": "trot", "zero_actions": "zero actions", "policy": "policy"}
            out += _table(["amplitude", "command vx", *(f"{labels[p]}: reward / step (tracking / rest)" for p in plans)], rows)
        elif d["bench"] == "trot_prior_generator":
            swing = "angular_velocity_swing" in d["rows"][0]  # rows since session 23: abduction, vx, the base's rocking
            servo = "joint_swing_over_target" in d["rows"][0]  # rows since session 27: how the servos follow the pattern
            rows = [[f"{r['command_vx']:g}", f"{r['hz']:g}", f"{r['hip']:g}", f"{r['knee']:g}",
                     *([f"{r['abduction']:g}", f"{r['vx']:+.2f}", " / ".join(f"{w:.2f}" for w in r["angular_velocity_swing"])] if swing else []),
                     f"{r['reward_per_step']:+.4f}", f"{r['track_lin_vel_xy_exp']:.4f}", f"{r['track_ang_vel_z_exp']:.4f}", str(r["falls"]),
                     *([_servo_cell(r["joint_swing_over_target"]), _servo_cell(r["torque_over_limit"])] if servo else [])]
                    for r in d["rows"]]
            out += _table(["command vx", "cadence (Hz)", "hip", "knee",
                           *(["abduction", "vx", "roll / pitch / yaw rate swing (rad/s)"] if swing else []),
                           "reward / step", "lin. tracking / step", "yaw tracking / step", "falls",
                           *(["joint swing / target's: abd. / hip / knee", "mean abs. torque / limit: abd. / hip / knee"] if servo else [])], rows)
        elif d["bench"] == "trot_prior":
            rows = [[r.get("robot", d["robot"]), f"{r['amplitude']:g}", f"{r['forward_trots_vx']:+.2f}", f"{r['backward_trots_vx']:+.2f}",
                     f"{r['turn_yaw_rate_correlation']:+.2f}", f"{r['speed_xy']:.2f}", str(r["falls"])] for r in d["by_amplitude"]]
            out += _table(["robot", "amplitude", "forward trots vx", "backward trots vx", "turn-yaw corr.", "speed xy", "falls"], rows)
        else:
            twin = all("simulator_zero_actions" in m for m in d["models"])  # records since session 30: the simulator's zero-action roll

            def simulator_rating(parts: dict) -> float:
                return parts["linear"] + parts["yaw"] + parts["penalties"]

            rows = [[f"`{Path(m['checkpoint']).parent.name}`", f"{m['amplitude']:g}",
                     *([" / ".join(f"{m['plan'][k]:g}" for k in ("hip", "knee")), str(m["horizon"])] if twin else []),
                     *(f"{m[key]['forward_trots']:+.2f} / {m[key]['backward_trots']:+.2f}"
                       for key in ("real_vx", "model_vx_recorded_actions", "model_vx_zero_actions")),
                     f"{m['model_rating']['trot']:.2f} / {m['model_rating']['zero_actions']:.2f}" if "model_rating" in m else "n/a",
                     *([f"{m['real_vx_zero_actions']['forward_trots']:+.2f}",
                        f"{simulator_rating(m['simulator_plan']):.2f} / {simulator_rating(m['simulator_zero_actions']):.2f}"] if twin else [])]
                    for m in d["models"]]
            out += _table(["run", "amplitude", *(["hip / knee", "horizon"] if twin else []), "simulator vx fwd / bwd", "model, the trot",
                           "model, zero actions", "model's rating: trot / zero actions",
                           *(["simulator vx fwd, zero actions", "simulator's rating: trot / zero actions"] if twin else [])], rows)
        out.append("")
    return out[:-1]


def _servo_cell(by_kind: dict) -> str:
    """A ``trot_prior_generator`` row's per-joint-kind figure as "abd. / hip / knee" ("-" for a joint held still)."""
    return " / ".join("-" if by_kind[k] is None else f"{by_kind[k]:.2f}" for k in ("abduction", "hip", "knee"))


def command_response_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Command response",
        "",
        "`bench/command_response.py`: a checkpoint's deterministic policy with each command (vx, vy, wz) held, the mean "
        "base velocity it reaches (m/s, m/s, rad/s, base frame) and the two tracking terms as fractions of their "
        "maximum. A policy that stands reaches ~0 for every command.",
        "",
    ]
    for name, d in files:
        out += [f"`{name}`: `{d['checkpoint']}` on {d['robot']}, {d['num_envs']} envs × {d['steps']} steps (first {d['settle']} "
                f"dropped). Device {_meta(name, d, 'device')}, commit {_meta(name, d, 'commit')}.", ""]
        out += _command_rows_table(d["rows"]) + [""]
    return out[:-1]


def _command_rows_table(rows: list[dict]) -> list[str]:
    """One checkpoint's rows of bench/command_response.py: what each held command reached."""
    gait = "gait_modulation" in rows[0]
    cells = [[_command_response_module().command_label(r["command"]), f"{r['vx']:+.2f}", f"{r['vy']:+.2f}", f"{r['wz']:+.2f}", f"{r['tracking_lin_vel']:.2f}",
              f"{r['tracking_yaw']:.2f}", str(r["falls"]), *([" / ".join(f"{u:+.2f}" for u in r["gait_modulation"])] if gait else [])]
             for r in rows]
    return _table(["command", "vx", "vy", "wz", "linear tracking", "yaw tracking", "falls", *(["u_h / u_k / u_t"] if gait else [])], cells)


@functools.cache
def _command_response_module():
    """bench/command_response.py as a module (bench/ is no package)."""
    spec = importlib.util.spec_from_file_location("command_response", Path(__file__).with_name("command_response.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _reached(row: dict) -> str:
    """A held command's velocity reached along its axis (bench/command_response.py's ``reached``) and its tracking
    term: "+0.76 (0.70)"; standing: the term alone."""
    if not any(row["command"]):
        return f"({row['tracking_lin_vel']:.2f})"
    axis, value = _command_response_module().reached(row)
    return f"{value:+.2f} ({row['tracking_yaw' if axis == 'wz' else 'tracking_lin_vel']:.2f})"


def command_response_trace_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Command response through a run",
        "",
        "`bench/command_response.py` on several checkpoints of one run: per checkpoint and held command, the velocity "
        "reached along the command's axis (vx, vy in m/s or wz in rad/s; for standing, none) and, in brackets, its "
        "tracking term as a fraction of the maximum (linear, or yaw for a turn); then the last checkpoint in full.",
        "",
    ]
    for name, d in files:
        out += [f"`{name}`: {d.get('run', 'one run')} on {d['robot']}, {d['num_envs']} envs × {d['steps']} steps (first "
                f"{d['settle']} dropped). Device {_meta(name, d, 'device')}, commit {_meta(name, d, 'commit')}.", ""]
        probes = d["checkpoints"]
        rows = [[f"{p['env_steps']:,}", f"{p['updates']:,}", *(_reached(r) for r in p["rows"])] for p in probes]
        out += _table(["env steps", "updates", *(_command_response_module().command_label(r["command"]) for r in probes[0]["rows"])], rows)
        out += ["", f"At {probes[-1]['env_steps']:,} env steps:", ""] + _command_rows_table(probes[-1]["rows"]) + [""]
    return out[:-1]


def gait_generator_alone_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## The policy's gait generator alone",
        "",
        "A `gait.kind=trot` policy before any update (its actor outputs ~0), deployed with `qwm eval` under the env's "
        "random commands: what the generator does by itself, the start every such run learns from.",
        "",
    ]
    for name, d in files:
        out += [f"`{name}`: {d['robot']}; {d['how']}. Device {_meta(name, d, 'device')}.", ""]
        rows = [[r["run"], r["generator"], f"`{r['commit']}`", f"{r['tracking_lin_vel']:.3f}", f"{r['tracking_yaw']:.3f}",
                 f"{r['mean_step_reward']:+.4f}", f"{r['fall_rate']:.2f}"] for r in d["rows"]]
        out += _table(["run", "generator", "commit", "linear tracking", "yaw tracking", "reward / step", "fall rate"], rows)
        out.append("")
    return out[:-1]


def eval_section(files: list[tuple[str, dict]]) -> list[str]:
    out = [
        "## Evaluations",
        "",
        "`qwm eval --json` of a checkpoint as it printed it: per robot its envs' episodes over the run's steps, under the "
        "evaluation's random commands, the mean episode length, the share of episodes ended by a fall, and the two "
        "tracking terms as fractions of their maximum.",
        "",
    ]
    for name, d in files:
        run = d["run"]
        setting = "randomisation on" if run.get("randomize", True) else "nominal (randomisation off)"
        out += [f"`{name}`: {_what(name)}. `{run['checkpoint']}` ({d['algo']}), {run['num_envs']} envs × "
                f"{run['steps']} steps, {setting}, seed {run['seed']}. Device {run['device']}, commit {_meta(name, d, 'commit')}.", ""]
        cells = [[r["robot"], str(r["envs"]), str(r["episodes"]), f"{r['mean_episode_length']:.0f}", f"{100 * r['fall_rate']:.1f} %",
                  f"{r['tracking_lin_vel']:.3f}", f"{r['tracking_yaw']:.3f}"] for r in d["robots"]]
        out += _table(["robot", "envs", "episodes", "episode length", "falls", "linear tracking", "yaw tracking"], cells) + [""]
    return out[:-1]


def _pm(summary: dict) -> str:
    return "n/a" if summary["mean"] is None else f"{summary['mean']:.3g} ± {summary['std']:.2g}"


SECTIONS = {
    "scene": scene_section,
    "wm": wm_section,
    "curves": curves_section,
    "qwm_run": qwm_run_section,
    "reward_head_fit": reward_head_fit_section,
    "imagined_returns": imagined_returns_section,
    "action_response": action_response_section,
    "policy_latency": policy_latency_section,
    "actor_on_fixed_model": actor_on_fixed_model_section,
    "command_probe": command_probe_section,
    "unmodeled_dynamics": unmodeled_dynamics_section,
    "standing": standing_section,
    "gait": gait_section,
    "trot_prior": trot_prior_section,
    "command_response": command_response_section,
    "command_response_trace": command_response_trace_section,
    "gait_generator_alone": gait_generator_alone_section,
    "fall_prediction": fall_prediction_section,
    "advantage_scales": advantage_scales_section,
    "zero_shot": zero_shot_section,
    "mu_perturbation": mu_perturbation_section,
    "eval": eval_section,
}


def render(results: Path = RESULTS) -> str:
    grouped: dict[str, list[tuple[str, dict]]] = {k: [] for k in SECTIONS}
    for path in sorted(results.glob("*.json")):
        data = json.loads(path.read_text())
        try:
            grouped[kind(data)].append((path.name, data))
        except ValueError:
            raise ValueError(f"{path}: a result of a kind bench/make_docs.py does not know; add a section for it") from None
    lines = [
        "# Performance",
        "",
        "<!-- Generated by bench/make_docs.py from bench/results/*.json; do not edit by hand. -->",
        "",
        "Every figure below is read from a file in `bench/results/` by `bench/make_docs.py`, and "
        "`tests/test_docs.py` fails when this page and the files disagree. Figures are recorded with the device "
        "they ran on; figures from different machines are not compared. Where a file does not record its device or "
        f"commit, the value from the run's notes is shown marked {NOTE_MARK}. What each run showed, and the runs "
        "whose figures no file holds (the first CPU benchmarks, the CPU learning experiments), are in "
        "[notes](notes.md).",
        "",
    ]
    for key, fn in SECTIONS.items():
        if grouped[key]:
            lines += fn(grouped[key]) + [""]
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/performance.md is not up to date")
    args = parser.parse_args(argv)
    readme = ROOT / "README.md"
    pages = {PAGE: render(), readme: update_readme(readme.read_text())}
    stale = [p for p, text in pages.items() if not p.exists() or p.read_text() != text]
    if args.check:
        for p in stale:
            print(f"{p.relative_to(ROOT)} is out of date: run python bench/make_docs.py", file=sys.stderr)
        return 1 if stale else 0
    PAGE.parent.mkdir(exist_ok=True)
    for p in stale:
        p.write_text(pages[p])
        print(f"wrote {p.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
