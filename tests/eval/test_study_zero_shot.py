"""``qwm study zero-shot``: the paper's zero-shot table on tiny checkpoints, CPU, a few envs and steps."""

from __future__ import annotations

import json
import shutil
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from qwm_cli import invoke_qwm

from qwm_newton.errors import QwmInputError
from qwm_newton.eval.evaluate import evaluate, evaluation_env, load_policy, run_episodes
from qwm_newton.eval.studies import zero_shot as study
from qwm_newton.eval.studies.zero_shot import ZeroShotConfig, mean_std, reward_percentage, write_outputs, zero_shot

WALKER = "tests/fixtures/ppo_go1_walker.safetensors"
"""A walking Go1 specialist (algo ``specialist``, cohort go1, no holdout)."""


def test_per_seed_numbers_are_a_direct_evaluation_at_that_seed_and_the_reference_itself_scores_100():
    config = ZeroShotConfig(seeds=(0, 3), num_envs=2, steps=20)
    results = zero_shot([WALKER], ("go1",), config, specialists=[WALKER], progress=False)
    row = results["robots"]["go1"]["rows"]["specialist (ppo_go1_walker.safetensors)"]
    assert row["reference"] and not row["zero_shot"] and row["seeds"] == [0, 3]
    per_seed, summary = row["per_seed"], row["summary"]
    for i, seed in enumerate(config.seeds):
        (report,), _ = evaluate(WALKER, ("go1",), num_envs=2, steps=20, seed=seed, progress=False)
        assert per_seed["episode_length"][i] == report.mean_episode_length
        assert per_seed["mean_step_reward"][i] == report.mean_step_reward
        assert per_seed["e_xy"][i] == report.velocity_error
        assert per_seed["fall_rate"][i] == report.fall_rate and per_seed["envs"][i] == 2
    assert per_seed["e_xy"][0] != per_seed["e_xy"][1]  # the seeds give other commands and draws
    # the walker earns a positive reward per step by step 20, so its percentage of itself is defined: exactly 100
    assert all(r > 0 for r in per_seed["mean_step_reward"]) and per_seed["reward_pct"] == [100.0, 100.0]
    assert summary["reward_pct"] == {"mean": 100.0, "std": 0.0, "seeds": 2}
    for name in ("episode_length", "mean_step_reward", "e_xy", "e_yaw"):
        values = np.asarray(per_seed[name])
        assert summary[name]["mean"] == pytest.approx(values.mean(), rel=1e-12)
        assert summary[name]["std"] == pytest.approx(np.sqrt(((values - values.mean()) ** 2).mean()), rel=1e-9)
        assert summary[name]["seeds"] == 2


def test_the_same_checkpoint_twice_gives_identical_rows_and_one_seed_has_zero_std(tmp_path):
    copy = tmp_path / "walker_copy.safetensors"
    shutil.copyfile(WALKER, copy)
    results = zero_shot([WALKER, copy, WALKER], ("go1",), ZeroShotConfig(seeds=(1,), num_envs=2, steps=10), progress=False)
    rows = results["robots"]["go1"]["rows"]
    assert list(rows) == ["specialist (ppo_go1_walker.safetensors)", "specialist (walker_copy.safetensors)",
                          "specialist (ppo_go1_walker.safetensors) #2"]
    first, *others = rows.values()
    for other in others:  # the copy ran in its own env: the simulation is deterministic on CPU
        assert other["per_seed"] == first["per_seed"] and other["summary"] == first["summary"]
    assert "reward_pct" not in first["per_seed"] and results["robots"]["go1"]["reference"] is None
    assert all(stat["std"] == 0.0 and stat["seeds"] == 1 for stat in first["summary"].values())
    table = write_outputs(results, tmp_path / "out")[1].read_text()
    assert "reward per step (absolute)" in table and "No --specialist given" in table and "1 seed (1) x 2 envs" in table


def test_e_xy_and_e_yaw_are_the_mean_velocity_and_yaw_rate_errors_over_the_steps():
    policy, ckpt = load_policy(WALKER)
    env, _ = evaluation_env(ckpt, ("go1",), 2, 3, "cpu", True)
    seen = []

    def recorded(obs, is_first):
        seen.append(obs["critic"].clone())
        return policy(obs, is_first)

    totals = run_episodes(recorded, env, 10, progress=False)
    clean = torch.stack(seen)  # [steps, envs, 48]: base lin vel [0:3], ang vel [3:6], command [9:12]
    assert clean[..., 9:12].abs().max() > 0.1  # commands from the training ranges
    e_xy = (clean[..., 0:2] - clean[..., 9:11]).norm(dim=-1).mean(0)
    e_yaw = (clean[..., 5] - clean[..., 11]).abs().mean(0)
    torch.testing.assert_close(totals.velocity_error / 10, e_xy)
    torch.testing.assert_close(totals.yaw_error / 10, e_yaw)
    stats = totals.reduce(env.robot_index, 1)
    torch.testing.assert_close(stats["yaw_error"], e_yaw.mean().reshape(1))


def test_a_robot_commanded_to_stand_that_stands_has_errors_near_zero():
    env, _ = evaluation_env(load_policy(WALKER)[1], ("go1",), 2, 0, "cpu", False)
    env.set_commands(torch.zeros(2, 3))
    totals = run_episodes(lambda obs, first: torch.zeros(2, 12), env, 20, progress=False)  # the default pose's PD targets
    stats = totals.reduce(env.robot_index, 1)
    assert float(stats["fall_rate"]) == 0.0
    assert 0.0 < float(stats["velocity_error"]) < 0.1 and 0.0 <= float(stats["yaw_error"]) < 0.05  # settling only


def test_held_out_rows_references_and_warnings(qwm_ckpt, ppo_ckpt, tmp_path):
    """QWM and PME-PPO (trained on go1 + spot, a1 held out) on a1 (zero-shot) and go1 (seen: a warning); the
    go1 specialist is go1's own reference and the single reference of a1 too (a warning)."""
    config = ZeroShotConfig(seeds=(0,), num_envs=2, steps=20)
    results = zero_shot([qwm_ckpt, ppo_ckpt], ("a1", "go1"), config, specialists=[WALKER], progress=False)
    assert [e["role"] for e in results["checkpoints"]] == ["method", "method", "reference"]
    assert [e["holdout"] for e in results["checkpoints"][:2]] == [["a1"], ["a1"]]
    for robot in ("a1", "go1"):
        block = results["robots"][robot]
        assert block["reference"] == "specialist (ppo_go1_walker.safetensors) [reference]"
        ref = block["rows"][block["reference"]]["per_seed"]["mean_step_reward"][0]
        for label, row in block["rows"].items():
            assert row["zero_shot"] == (robot == "a1")  # the go1 specialist too: a1 is zero-shot for it
            expected = 100.0 * row["per_seed"]["mean_step_reward"][0] / ref if ref > 0 else None
            assert row["per_seed"]["reward_pct"] == [expected]
    assert "log_total_mass" in results["robots"]["a1"]["rows"][results["checkpoints"][0]["label"]]["mu_out_of_range"]
    table = write_outputs(results, tmp_path / "out")[1].read_text()
    qwm = results["checkpoints"][0]["label"]
    assert f"Warning: {qwm} was trained on go1: its go1 row is not zero-shot." in table
    assert f"Warning: {qwm} was trained on a1" not in table
    assert "Warning: the reference for a1 is a specialist of go1, not of a1." in table
    assert "the reference for go1 is a specialist" not in table and "reward (% of specialist)" in table
    # without --robots: the first checkpoint's holdout
    default = zero_shot([ppo_ckpt], None, ZeroShotConfig(seeds=(0,), num_envs=1, steps=2), progress=False)
    assert list(default["robots"]) == ["a1"]


def test_the_reward_rule_and_mean_std():
    assert reward_percentage(0.02, 0.04) == 50.0 and reward_percentage(-0.01, 0.04) == -25.0
    assert reward_percentage(0.02, 0.0) is None and reward_percentage(0.02, -0.1) is None
    assert mean_std([1.0, None, 3.0]) == (2.0, 1.0, 2) and mean_std([None]) == (None, None, 0)


def test_each_robot_takes_its_own_specialist_or_the_single_reference():
    def spec(robot, path):
        return {"algo": "specialist", "cohort": [robot], "path": path}

    a1, go1, qwm = spec("a1", "a.safetensors"), spec("go1", "g.safetensors"), {"algo": "qwm", "cohort": ["go1", "spot"], "path": "q"}
    assert study._references(("a1", "go1"), [go1, a1]) == {"a1": a1, "go1": go1}
    assert study._references(("a1", "spot"), [qwm]) == {"a1": qwm, "spot": qwm}
    assert study._references(("a1",), []) == {"a1": None}
    with pytest.raises(QwmInputError, match="none of the 2 references is a specialist of spot"):
        study._references(("a1", "spot"), [go1, a1])
    with pytest.raises(QwmInputError, match="2 specialists of a1 given"):
        study._references(("a1",), [a1, spec("a1", "b.safetensors")])


def test_a_checkpoint_that_cannot_control_the_robot_is_an_input_error():
    env = SimpleNamespace(num_obs=48, num_actions=12, mu=torch.zeros(2, 10))
    ppo = SimpleNamespace(algo="pme-ppo", config={"obs_dims": {"policy": 48, "morphology": 10}, "num_actions": 16})
    with pytest.raises(QwmInputError, match="pme-ppo .x. cannot control a1: it takes actions 16 .robot: 12."):
        study._check_controls(ppo, env, "pme-ppo (x)", "a1")
    qwm = SimpleNamespace(algo="qwm", config={"world_model": {"obs_dim": 48, "action_dim": 12, "mu_dim": 10}})
    study._check_controls(qwm, env, "qwm (x)", "a1")


def test_cli_writes_the_json_the_table_and_the_figure(tmp_path):
    out = tmp_path / "zs"
    result = invoke_qwm(["study", "zero-shot", WALKER, "-o", str(out), "--robots", "go1", "--seed-list", "4",
                         "--num-envs", "1", "--steps", "3", "--specialist", WALKER, "--nominal"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["zero_shot.json", "zero_shot.md", "zero_shot.png"]
    data = json.loads((out / "zero_shot.json").read_text())
    assert data["config"] == {"seeds": [4], "num_envs": 1, "steps": 3, "randomize": False} and data["device"] == "cpu"
    assert data["checkpoints"][0] == {"label": "specialist (ppo_go1_walker.safetensors)", "path": WALKER, "algo": "specialist",
                                           "cohort": ["go1"], "holdout": [], "role": "method and reference"}
    table = (out / "zero_shot.md").read_text()
    assert "1 seed (4) x 1 envs" in table and f"Reference for go1: specialist (ppo_go1_walker.safetensors), {WALKER}" in table
    assert (out / "zero_shot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_make_docs_renders_a_zero_shot_record(tmp_path, load_bench):
    """A study's JSON copied into bench/results/ is a docs record: one row per robot and checkpoint, mean ± std."""
    out = tmp_path / "zs"
    result = invoke_qwm(["study", "zero-shot", WALKER, "-o", str(out), "--robots", "go1", "--seed-list", "4,5",
                         "--num-envs", "1", "--steps", "3", "--nominal"])
    assert result.exit_code == 0, result.output
    data = json.loads((out / "zero_shot.json").read_text())
    make_docs = load_bench("make_docs")
    assert make_docs.kind(data) == "zero_shot"
    page = "\n".join(make_docs.zero_shot_section([("zs.json", data)]))
    lin = data["robots"]["go1"]["rows"]["specialist (ppo_go1_walker.safetensors)"]["summary"]["tracking_lin_vel"]
    assert "2 seeds × 1 envs × 3 steps, randomisation off" in page
    assert f"| go1 | specialist (ppo_go1_walker.safetensors) | {lin['mean']:.3g} ± {lin['std']:.2g} |" in page


@pytest.mark.parametrize(
    "args, message",
    [
        ([], "give at least one checkpoint"),
        (["missing.safetensors"], "missing.safetensors: no such checkpoint"),
        ([WALKER, "--seeds", "0"], "--seeds must be positive"),
        ([WALKER, "--seeds", "2", "--seed-list", "0,1"], "give --seeds or --seed-list, not both"),
        ([WALKER, "--seed-list", "0,0"], "seeds must be distinct non-negative integers"),
        ([WALKER, "--seed-list", "0.5"], "--seed-list takes a comma list of integers"),
        ([WALKER, "--seed-list", "1,nan"], "--seed-list takes a comma list of integers"),
        ([WALKER, "--num-envs", "0"], "--num-envs and --steps must be positive"),
        ([WALKER, "--robots", "robodog"], "unknown robot 'robodog'"),
        ([WALKER], "has no held-out robot"),
        ([WALKER, "--robots", "go1,go1"], "--robots lists go1 twice"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(tmp_path, args, message):
    result = invoke_qwm(["study", "zero-shot", *args, "-o", str(tmp_path / "o"), "--steps", "2"])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1, result.output
    assert not (tmp_path / "o").exists()
