"""The learning-diagnostics benches on the CPU: bench/run_scalars.py and bench/qwm_run_record.py on a real
(debug) QWM run's TensorBoard events, and bench/reward_head_fit.py's fit on a tiny replay."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer, run_qwm


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A debug QWM run on go1 whose envs all finish an episode in its first steps, logged every step."""
    out = tmp_path_factory.mktemp("run")
    cfg = QWMTrainConfig(preset="debug", num_envs=4, steps=4 * 12, seed=3, train_ratio=32.0, log_every=1, checkpoint_minutes=0)
    trainer = QWMTrainer(("go1",), (), cfg, out)
    trainer.env.episode_length_buf.fill_(trainer.env.max_episode_length - 3)
    run_qwm(trainer, progress=False)
    (out / "updates.txt").write_text(str(trainer.updates))  # the run's own count, for the record's
    return out


def test_run_scalars_averages_each_tag_over_spans_of_the_run(finished_run, load_bench):
    windows = load_bench("run_scalars").scalar_windows(finished_run, ("episode_length/", "perf/updates"), 2)
    assert windows["steps"] == [24, 48]
    length = windows["tags"]["episode_length/go1"]
    assert length[0] == pytest.approx(1000.0)  # every env timed out at step 1000 of its episode
    assert windows["tags"]["perf/updates"][1] > 0
    with pytest.raises(SystemExit, match="no matching scalars"):
        load_bench("run_scalars").scalar_windows(finished_run, ("no/such/tag",), 2)


def test_qwm_run_record_holds_the_goal_table_and_the_diagnostics(finished_run, load_bench, tmp_path):
    record = load_bench("qwm_run_record").record(finished_run, "debug run", "CPU", "abc1234", None, 0.5)
    assert record["bench"] == "qwm_run" and record["env_steps"] == 48 and record["device"] == "CPU"
    made = int((finished_run / "updates.txt").read_text())
    assert made > 0 and record["updates"] == made  # the last count logged, not a mean over the last span
    go1 = record["robots"]["go1"]
    assert go1["episode_length"] == pytest.approx(1000.0)
    assert 0.0 < go1["tracking_lin_vel"] <= 1.0 and 0.0 < go1["tracking_yaw"] <= 1.0
    # the per-step means of the last half: every collected step's kernel, logged each step here
    assert 0.0 < go1["tracking_step_lin_vel"] <= 1.0 and 0.0 < go1["tracking_step_yaw"] <= 1.0
    diagnostics = record["diagnostics"]
    assert len(diagnostics["steps"]) == 4 and "model/reward_ev" in diagnostics and "behavior/actor_std" in diagnostics
    # bench/make_docs.py renders the record
    make_docs = load_bench("make_docs")
    assert make_docs.kind(record) == "qwm_run"
    page = "\n".join(make_docs.qwm_run_section([("x.json", record)]))
    assert "| go1 | 1000 |" in page and "debug run" in page and "lin per step" in page


def test_reward_head_fit_trains_a_fresh_world_model_and_records_its_ev(tmp_path, load_bench):
    bench = load_bench("reward_head_fit")
    assert bench.parse_variant("wide:heads.reward_head=symlog_mse,rssm.deter=32") == (
        "wide", ("heads.reward_head=symlog_mse", "rssm.deter=32"))
    with pytest.raises(SystemExit):
        bench.parse_variant("no-colon")
    trainer = QWMTrainer(("go1",), (), QWMTrainConfig(preset="debug", num_envs=4, steps=10**6, seed=0), tmp_path)
    for _ in range(12):
        trainer.collect()
    result = bench.fit(trainer, ("heads.reward_head=symlog_mse",), updates=4, eval_every=2, eval_batches=2, seed=0)
    assert [c["update"] for c in result["curve"]] == [0, 2, 4]
    assert result["curve"][0]["reward_ev"] == pytest.approx(0.0, abs=1e-6)  # the zero-initialised head predicts 0
    assert result["reward_scale"] == pytest.approx(50.0)
    assert result["curve"][-1]["reward_ev"] != 0.0  # four updates moved the head off its constant start
    json.dumps(result)  # a JSON record


def test_reward_head_fit_refuses_non_positive_sizes(monkeypatch, load_bench):
    monkeypatch.setattr(sys, "argv", ["reward_head_fit.py", "--updates", "0"])
    with pytest.raises(SystemExit) as exc:
        load_bench("reward_head_fit").main()
    assert exc.value.code == 2


def test_imagined_returns_rates_each_policy_from_the_same_states(qwm_ckpt, ppo_ckpt, load_bench, tmp_path):
    import math

    bench = load_bench("imagined_returns")
    result = bench.imagined_rewards(str(qwm_ckpt), str(ppo_ckpt), "go1", 2, 8, 3, 0)
    assert result["horizon"] == 3 and set(result["imagined_reward_per_step"]) == {
        "qwm_actor", "zero_action", "walker_on_decoded_obs"}
    assert all(math.isfinite(v) for v in result["imagined_reward_per_step"].values())
    assert math.isfinite(result["walker_real_reward_per_step"])
    # the decoded imagined and the recorded planar velocity errors against the command: finite distances in m/s
    assert set(result["imagined_vel_error_xy"]) == set(result["imagined_reward_per_step"])
    assert all(0.0 <= v < 10.0 for v in [*result["imagined_vel_error_xy"].values(), result["walker_real_vel_error_xy"]])
    # a model whose actor-critic sees only the decoded tracking terms is rated by them: Go1's lie in (0, 1.5 + 0.75]
    cfg = QWMTrainConfig(preset="debug", num_envs=4, steps=100, seed=1, overrides=("behavior.reward_source=decoded_tracking_only",))
    only = bench.imagined_rewards(str(QWMTrainer(("go1",), (), cfg, tmp_path / "only").save()), str(ppo_ckpt), "go1", 2, 8, 3, 0)
    assert only["reward_source"] == "decoded_tracking_only" and result["reward_source"] == "decoded_tracking"
    assert all(0.0 < v <= 2.25 for v in only["imagined_reward_per_step"].values())
    # and compared with the recording's tracking terms alone (positive; the whole reward is not: penalties)
    assert 0.0 < only["walker_real_reward_per_step"] <= 2.25 and only["walker_real_reward_per_step"] != pytest.approx(
        result["walker_real_reward_per_step"], rel=1e-3)
    with pytest.raises(SystemExit, match="not in the checkpoint's cohort"):
        bench.imagined_rewards(str(qwm_ckpt), str(ppo_ckpt), "b2", 2, 8, 3, 0)


def test_action_response_compares_the_models_futures_with_the_simulators(qwm_ckpt, ppo_ckpt, load_bench):
    """Two envs of one seed under the same actions stay identical; stopping moves the joints in the simulator;
    the control plan (B goes on as A) gives zero gaps in the simulator and in the model."""
    bench = load_bench("action_response")
    stop = bench.action_response(str(qwm_ckpt), str(ppo_ckpt), "go1", 2, 6, 4, "zero", 0)
    assert stop["context_max_gap"] == 0.0
    joints = stop["groups"]["joint_pos"]
    assert joints["sim_gap"][0] == 0.0  # the first predicted step follows the last shared action
    assert min(joints["sim_gap"][1:]) > 1e-3
    assert all(x >= 0.0 for x in joints["model_gap"] + joints["error_A"] + joints["error_B"])
    same = bench.action_response(str(qwm_ckpt), str(ppo_ckpt), "go1", 2, 6, 4, "walker", 0)
    for group in same["groups"].values():
        assert max(group["sim_gap"]) == 0.0 and max(group["model_gap"]) == 0.0
    assert same["reward"]["sim_A"] == same["reward"]["sim_B"] and same["reward"]["model_A"] == same["reward"]["model_B"]
    # the checkpoint's own actor takes over after the context: the simulator's futures part
    actor = bench.action_response(str(qwm_ckpt), str(ppo_ckpt), "go1", 2, 6, 4, "actor", 0)
    assert actor["context_max_gap"] == 0.0 and min(actor["groups"]["joint_pos"]["sim_gap"][1:]) > 1e-3


def test_actor_on_fixed_model_trains_a_fresh_actor_and_leaves_the_world_model_as_it_was(qwm_ckpt, ppo_ckpt, load_bench, tmp_path, capsys):
    import torch

    from qwm_newton.learning.checkpoint import load_checkpoint

    bench = load_bench("actor_on_fixed_model")
    result = bench.train_actor(str(qwm_ckpt), str(ppo_ckpt), "go1", 3, 3, ("behavior.actor_gradient=dynamics",), 0, 2, tmp_path)
    assert [row["updates"] for row in result["curve"]] == [3]
    assert set(result["deployed"]["go1"]) == {"tracking_lin_vel", "tracking_yaw", "fall_rate"}
    before = load_checkpoint(qwm_ckpt).state["agent"]
    trained = load_checkpoint(tmp_path / "actor_last.safetensors")
    after = trained.state["agent"]
    frozen = [k for k in before if k.startswith(("world_model.", "reward_normalizer."))]
    assert frozen and all(torch.equal(before[k], after[k]) for k in frozen)
    # a fresh actor was trained: it differs from the checkpoint's and took 3 optimiser steps
    actor = [k for k in before if k.startswith("actor_critic.actor.")]
    assert any(not torch.equal(before[k], after[k]) for k in actor)
    assert int(after["train_steps"]) == 0 and trained.config["world_model"]["behavior"]["actor_gradient"] == "dynamics"
    # without the simulator (a bare GPU machine): neither scored nor deployed, the actor kept for a later eval
    (tmp_path / "bare").mkdir()
    bare = bench.train_actor(str(qwm_ckpt), str(ppo_ckpt), "go1", 2, 2, (), 0, 2, tmp_path / "bare", score=False, deploy=False)
    assert bare["deployed"] is None and bare["curve"][0]["imagined_reward_per_step"] is None
    assert load_checkpoint(tmp_path / "bare" / "actor_last.safetensors").state["agent"].keys() == after.keys()
    with pytest.raises(SystemExit) as exc:
        bench.train_actor(str(qwm_ckpt), str(ppo_ckpt), "go1", 1, 1, ("rssm.deter=8",), 0, 2, tmp_path)
    assert exc.value.code == 2 and "behavior.* settings only" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        bench.train_actor(str(qwm_ckpt), str(ppo_ckpt), "go1", 1, 1, ("behavior.nosuch=1",), 0, 2, tmp_path)
    assert exc.value.code == 2 and "unknown world-model config key 'behavior.nosuch'" in capsys.readouterr().err
    # reward_source=decoded_tracking_only: the imagined rewards are Go1's two tracking kernels of the decoded states, so
    # they lie between 0 and (1.5 + 0.75) x dt x reward scale / ARN divisor
    (tmp_path / "decoded").mkdir()
    decoded = bench.train_actor(str(qwm_ckpt), str(ppo_ckpt), "go1", 2, 2,
                                ("behavior.algorithm=ppo", "behavior.reward_source=decoded_tracking_only"), 0, 2,
                                tmp_path / "decoded", score=False, deploy=False)
    imagined = decoded["curve"][0]["imag_reward"]
    assert decoded["reward_source"] == "decoded_tracking_only" and 0.0 < imagined <= (1.5 + 0.75) * 0.02 * 50.0
    # a checkpoint whose head predicts the whole reward: adding the decoded tracking terms to it would count them twice
    cfg = QWMTrainConfig(preset="debug", num_envs=4, steps=100, seed=1, reward_source="head")
    head = QWMTrainer(("go1",), (), cfg, tmp_path / "head").save()
    with pytest.raises(SystemExit) as exc:
        bench.train_actor(str(head), str(ppo_ckpt), "go1", 1, 1, ("behavior.reward_source=decoded_tracking",), 0, 2, tmp_path)
    assert exc.value.code == 2 and "decoded_tracking_only" in capsys.readouterr().err


def test_command_probe_reads_the_command_exactly_from_a_state_that_carries_it(ppo_ckpt, load_bench, tmp_path):
    """R² is 1 for a perfect prediction and 0 for the mean; a checkpoint with the command as an input carries it
    in its feature, so the linear probe recovers it (R² ~ 1) even untrained, and one without reports finite scores."""
    import torch

    bench = load_bench("command_probe")
    true = torch.randn(50, 3)
    assert bench.r_squared(true, true) == [1.0, 1.0, 1.0]
    assert bench.r_squared(true.mean(0).expand(50, 3), true) == pytest.approx([0.0, 0.0, 0.0], abs=0.03)
    trainer = QWMTrainer(("go1",), (), QWMTrainConfig(preset="debug", num_envs=4, steps=100, seed=1, command_input=True), tmp_path / "c")
    carried = bench.command_probe(str(trainer.save()), str(ppo_ckpt), "go1", 32, 16, 4, 0)
    assert carried["command_input"] and min(carried["linear_probe"]) > 0.99
    old = QWMTrainer(("go1",), (), QWMTrainConfig(preset="debug", num_envs=4, steps=100, seed=1, command_input=False), tmp_path / "p")
    plain = bench.command_probe(str(old.save()), str(ppo_ckpt), "go1", 8, 16, 4, 0)
    assert not plain["command_input"] and all(x <= 1.0 for x in plain["posterior_decode"] + plain["open_loop_last10"])


def test_handover_measures_the_simulator_after_the_walker_hands_over(qwm_ckpt, load_bench):
    """--handover: every plan shares the walker's context; the walker going on tracks its commands far better than
    zero actions, which stop the robot (both stay up); unknown plans are refused."""
    walker = str(Path(__file__).resolve().parents[1] / "fixtures" / "ppo_go1_walker.safetensors")
    bench = load_bench("action_response")
    rows = bench.handover(str(qwm_ckpt), walker, "go1", 4, 30, 60, ("walker", "zero", "actor"), 0)
    by_plan = {row["plan"]: row for row in rows}
    assert set(by_plan) == {"walker", "zero", "actor"}
    assert by_plan["walker"]["vel_error_xy"] < 0.6 * by_plan["zero"]["vel_error_xy"]
    assert by_plan["walker"]["fell"] == 0 and by_plan["zero"]["fell"] == 0
    assert all(0.0 <= row["vel_error_xy"] < 5.0 and row["envs"] == 4 for row in rows)
    with pytest.raises(ValueError, match="unknown plan"):
        bench.handover(str(qwm_ckpt), walker, "go1", 2, 4, 4, ("dance",), 0)


def test_the_model_benches_take_a_gait_policy(ppo_ckpt, load_bench, tmp_path):
    """imagined_returns and actor_on_fixed_model on a checkpoint whose policy has the trot generator (gait.kind=trot):
    its actor is rated with its clock, and a fresh one trains on the replay's stored phases."""
    import math

    cfg = QWMTrainConfig(preset="debug", num_envs=4, steps=200, seed=2, train_ratio=8.0, overrides=("gait.kind=trot",))
    tr = QWMTrainer(("go1",), (), cfg, tmp_path / "run")
    for _ in range(12):
        tr.collect()
    ckpt = str(tr.save())
    rated = load_bench("imagined_returns").imagined_rewards(ckpt, str(ppo_ckpt), "go1", 2, 8, 3, 0)
    assert all(math.isfinite(v) for v in rated["imagined_reward_per_step"].values())
    (tmp_path / "actor").mkdir()
    trained = load_bench("actor_on_fixed_model").train_actor(ckpt, str(ppo_ckpt), "go1", 2, 2, (), 0, 2, tmp_path / "actor",
                                                             score=False, deploy=False)
    assert [row["updates"] for row in trained["curve"]] == [2] and math.isfinite(trained["curve"][0]["imag_return"])


def test_reward_head_fit_reports_the_continuation_head_on_the_falls(tmp_path, load_bench):
    bench = load_bench("reward_head_fit")
    trainer = QWMTrainer(("go1",), (), QWMTrainConfig(preset="debug", num_envs=4, steps=10**6, seed=0), tmp_path)
    trainer.env.effort_scale.fill_(0.0)  # no torque: Go1 collapses onto its trunk again and again, a replay with falls
    for _ in range(100):
        trainer.collect()
    plain = bench.fit(trainer, (), updates=40, eval_every=40, eval_batches=4, seed=0)
    weighted = bench.fit(trainer, ("heads.cont_terminal_weight=50",), updates=40, eval_every=40, eval_batches=4, seed=0)
    start, end = plain["curve"]
    assert start["terminal_steps"] > 0 and start["terminal_steps"] == end["terminal_steps"]  # the same fixed probes
    assert 0.0 <= end["cont_acc_terminal"] <= 1.0 and 0.0 <= end["cont_acc_live"] <= 1.0
    # weighting the rare terminal steps makes the head mark more of them terminal than the unweighted loss does
    assert weighted["curve"][-1]["cont_acc_terminal"] > end["cont_acc_terminal"]
