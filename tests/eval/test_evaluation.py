"""Zero-shot evaluation and TorchScript export of QWM and PPO checkpoints."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import FIXTURES
from qwm_cli import invoke_qwm

from qwm_newton.eval.evaluate import evaluate, export_policy, load_policy

COHORT = ("go1", "spot")


def test_evaluate_defaults_to_the_holdout_and_normalises_it_by_the_training_cohort(qwm_ckpt):
    reports, ckpt = evaluate(qwm_ckpt, num_envs=3, steps=30, seed=1)
    assert ckpt.holdout == ["a1"]
    assert [r.robot for r in reports] == ["a1"]
    report = reports[0]
    assert report.envs == 3
    assert 1.0 <= report.mean_episode_length <= 30.0
    assert 0.0 <= report.fall_rate <= 1.0
    # A1 is the lightest robot: its log mass lies below the go1/spot range it is normalised by
    assert "log_total_mass" in report.mu_out_of_range
    # the tracking terms' share of their maximum: an exp kernel per step, so in (0, 1]
    assert 0.0 < report.tracking_lin_vel <= 1.0 and 0.0 < report.tracking_yaw <= 1.0


def test_evaluate_a_ppo_checkpoint_on_its_cohort(ppo_ckpt):
    reports, _ = evaluate(ppo_ckpt, robots=COHORT, num_envs=4, steps=20)
    assert [r.robot for r in reports] == list(COHORT)
    assert sum(r.envs for r in reports) == 4
    assert all(r.velocity_error >= 0.0 for r in reports)


def _fixed_inputs(n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, 48, generator=g), torch.rand(n, 10, generator=g) * 2 - 1


def test_exported_qwm_policy_matches_the_live_policy_over_steps(qwm_ckpt, tmp_path):
    from tensordict import TensorDict

    path = export_policy(qwm_ckpt, tmp_path / "qwm.pt")
    extra = {"qwm.json": ""}
    module = torch.jit.load(str(path), _extra_files=extra)
    meta = json.loads(extra["qwm.json"])
    assert meta["algo"] == "qwm" and meta["inputs"][-1] == "is_first"
    # deployment facts: Go1 trains with kp 20 x 4 = 80 N m/rad and 0.25 / 4 rad per unit action
    go1, spot = meta["control"]["go1"], meta["control"]["spot"]
    assert go1["gain_scale"] == 4 and go1["stiffness"][0] == pytest.approx(80.0, rel=1e-6)
    assert go1["action_scale"] == pytest.approx(0.0625) and go1["default_joint_pos"][2] == pytest.approx(-1.5)
    assert spot["stiffness"][0] * spot["action_scale"] == pytest.approx(60.0 * 0.2, rel=1e-6)
    policy, _ = load_policy(qwm_ckpt)
    cfg = policy.agent.config
    n = 3
    deter = torch.zeros(n, cfg.rssm.deter)
    stoch = torch.zeros(n, cfg.rssm.stoch, cfg.rssm.classes)
    prev = torch.zeros(n, 12)
    first = torch.ones(n, dtype=torch.bool)
    for step in range(3):
        obs, mu = _fixed_inputs(n, seed=step)
        live = policy(TensorDict({"policy": obs, "morphology": mu}, batch_size=[n]), first)
        action, deter, stoch = module(obs, mu, deter, stoch, prev, first)
        torch.testing.assert_close(action, live)
        prev, first = action, torch.zeros(n, dtype=torch.bool)


def test_exported_pme_ppo_policy_matches_and_uses_mu(ppo_ckpt, tmp_path):
    from tensordict import TensorDict

    module = torch.jit.load(str(export_policy(ppo_ckpt, tmp_path / "ppo.pt")))
    policy, _ = load_policy(ppo_ckpt)
    obs, mu = _fixed_inputs()
    live = policy(TensorDict({"policy": obs, "morphology": mu}, batch_size=[3]), torch.zeros(3, dtype=torch.bool))
    torch.testing.assert_close(module(obs, mu), live)
    assert not torch.allclose(module(obs, mu), module(obs, -mu))


def test_cli_eval_json_and_export(qwm_ckpt, tmp_path, load_bench):
    result = invoke_qwm(["eval", str(qwm_ckpt), "--num-envs", "2", "--steps", "10", "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output[result.output.index("{") :])
    assert data["algo"] == "qwm" and data["robots"][0]["robot"] == "a1"
    # the printed JSON, copied into bench/results/, is a kind bench/make_docs.py renders: one row per robot
    make_docs = load_bench("make_docs")
    assert make_docs.kind(data) == "eval"
    page = "\n".join(make_docs.eval_section([("e.json", data)]))
    a1 = data["robots"][0]
    assert f"| a1 | {a1['envs']} | {a1['episodes']} | {a1['mean_episode_length']:.0f} | {100 * a1['fall_rate']:.1f} % |" in page
    assert "10 steps, randomisation on" in page
    out = tmp_path / "p.pt"
    result = invoke_qwm(["export", str(qwm_ckpt), "-o", str(out)])
    assert result.exit_code == 0 and out.is_file()


def test_cli_eval_bad_checkpoint_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"\x00" * 10)
    for args in (["eval", str(tmp_path / "missing.safetensors")], ["eval", str(bad)], ["export", str(bad)]):
        result = invoke_qwm(args)
        assert result.exit_code == 2, args
        assert "Traceback" not in result.output


def test_cli_eval_a_truncated_stage_is_one_line_exit_2(qwm_ckpt, tmp_path):
    """``inspect-mu`` refused a truncated stage cleanly while ``eval --robots`` ended in USD's parse-error traceback."""
    from qwm_newton.robots.cohort import stage_path

    truncated = tmp_path / "cut.usda"
    truncated.write_text(stage_path("go1").read_text()[:3000])
    result = invoke_qwm(["eval", str(qwm_ckpt), "--robots", str(truncated), "--num-envs", "2", "--steps", "2"])
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert result.output.strip().splitlines() == [result.output.strip()]
    assert "cut.usda: not a readable USD stage" in result.output


def test_cli_export_to_a_directory_or_an_unwritable_path_is_one_line_exit_2(qwm_ckpt, tmp_path):
    folder = tmp_path / "exports"
    folder.mkdir()
    (folder / "keep.txt").write_text("kept")
    a_file = tmp_path / "plain.txt"
    a_file.write_text("not a folder")
    for out, message in ((folder, "is a directory"), (a_file / "p.pt", "cannot write")):
        result = invoke_qwm(["export", str(qwm_ckpt), "-o", str(out)])
        assert result.exit_code == 2, result.output
        assert message in result.output and "Traceback" not in result.output
        assert len(result.output.strip().splitlines()) == 1
    assert sorted(p.name for p in folder.iterdir()) == ["keep.txt"] and (folder / "keep.txt").read_text() == "kept"
    assert a_file.read_text() == "not a folder" and not list(tmp_path.glob(".*.tmp"))


def test_cli_export_refuses_a_checkpoint_whose_tensor_bytes_were_overwritten(qwm_ckpt, tmp_path):
    tampered = tmp_path / "tampered.safetensors"
    data = bytearray(qwm_ckpt.read_bytes())
    data[-64:] = bytes(b ^ 0x5A for b in data[-64:])  # the last tensor's data; the header (metadata) is untouched
    tampered.write_bytes(bytes(data))
    out = tmp_path / "p.pt"
    result = invoke_qwm(["export", str(tampered), "-o", str(out)])
    assert result.exit_code == 2, result.output
    assert "tampered.safetensors: tensor data does not match the checkpoint's digest" in result.output
    assert not out.exists()


def test_cli_eval_table_is_readable_at_80_columns_and_says_what_it_counts(qwm_ckpt):
    result = invoke_qwm(["eval", str(qwm_ckpt), "--robots", "a1,anymal_d,go1", "--num-envs", "3", "--steps", "3"],
                        env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    assert "…" not in result.output and max(len(line) for line in result.output.splitlines()) <= 80
    for robot in ("a1", "anymal_d", "go1", "zero-shot"):
        assert robot in result.output
    text = " ".join(result.output.split())
    assert "ended: episodes that finished (fall or time-out) within 3 steps" in text
    assert "running ones at their current length" in text
    assert "anymal_d: mu outside the training range:" in text


def test_the_committed_walker_walks_for_a_whole_episode_and_its_length_reads_1000():
    """The Go1 PPO fixture (trained on an H100) tracks its commands in the CPU scene for a full 1000-step
    episode without a fall; the report counts that episode at 1000 steps (not the restarted one at 0)."""

    walker = FIXTURES / "ppo_go1_walker.safetensors"
    reports, _ = evaluate(str(walker), robots=("go1",), num_envs=2, steps=1000, seed=0, progress=False)
    (go1,) = reports
    assert go1.fall_rate == 0.0 and go1.episodes == 2
    assert go1.mean_episode_length == 1000.0
    assert go1.tracking_lin_vel > 0.8 and go1.tracking_yaw > 0.8
