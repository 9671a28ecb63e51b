"""The paper's studies (``qwm study``) on tiny checkpoints, CPU."""

from __future__ import annotations

import json

import numpy as np
import pytest
from qwm_cli import invoke_qwm

from qwm_newton.errors import QwmInputError
from qwm_newton.eval.studies.mu_perturbation import MuPerturbationConfig, mu_perturbation, perturb, write_outputs
from qwm_newton.morphology import FEATURE_NAMES

WALKER = "tests/fixtures/ppo_go1_walker.safetensors"


def test_a_perturbation_scales_each_feature_by_at_most_delta_and_keeps_the_knee_flag():
    rng = np.random.default_rng(0)
    raw = np.linspace(0.2, 3.0, len(FEATURE_NAMES))[None].repeat(500, 0)
    knee = FEATURE_NAMES.index("knee_config")
    raw[:, knee] = 1.0
    perturbed, eps = perturb(raw, 0.1, rng)
    assert np.allclose(perturbed, raw * (1.0 + eps))  # exactly f (1 + eps)
    assert np.all(eps[:, knee] == 0.0) and np.all(perturbed[:, knee] == 1.0)
    others = np.delete(eps, knee, axis=1)
    assert np.abs(others).max() <= 0.1 and np.abs(others).max() > 0.09  # U(-0.1, 0.1), filled out
    assert abs(others.mean()) < 0.005
    zero, _ = perturb(raw, 0.0, rng)
    assert np.array_equal(zero, raw)


def test_the_env_shows_the_policy_another_mu_and_leaves_the_robot_as_it_was():
    import torch

    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv

    env = HeteroLocomotionEnv(EnvConfig(robots=("go1", "spot"), num_envs=4, seed=0, observation_noise=False))
    masses_before = env.scene.model.body_mass.numpy().copy()
    own = env.mu_raw_by_robot[env.robot_index.numpy()].astype(np.float64)
    env.set_policy_mu(own * 1.1)
    expected = np.stack([env.mu_normalizer.transform(row * 1.1)[0] for row in own])
    assert np.allclose(env.mu.numpy(), expected, atol=1e-6)
    assert torch.equal(env.get_observations()["morphology"], env.mu)
    assert np.array_equal(env.scene.model.body_mass.numpy(), masses_before)
    assert np.array_equal(env.mu_raw_by_robot[env.robot_index.numpy()], own.astype(np.float32))
    with pytest.raises(ValueError, match="expected mu_raw of shape"):
        env.set_policy_mu(own[:2])


def test_a_policy_that_ignores_mu_retains_everything_and_one_that_reads_it_does_not(ppo_ckpt):
    """The runs share their seed, so each draw's envs meet the nominal run's commands: the specialist (no mu)
    retains exactly 1; PME-PPO reads mu, so a 50 % perturbation changes its reward."""
    config = MuPerturbationConfig(deltas=(0.5,), draws=2, envs_per_draw=1, steps=20)
    blind = mu_perturbation(WALKER, ("go1",), config, progress=False)["robots"]["go1"]["deltas"]["0.5"]
    assert blind["length_retained_mean"] == 1.0 and blind["reward_retained_mean"] == 1.0
    assert blind["length_retained_std"] == 0.0 and 0.0 < blind["max_abs_eps"] <= 0.5
    reads = mu_perturbation(ppo_ckpt, ("go1",), config, progress=False)
    row = reads["robots"]["go1"]["deltas"]["0.5"]
    nominal = reads["robots"]["go1"]["nominal"]
    assert row["per_draw"]["length_retained"] and nominal["mean_episode_length"] > 0
    if nominal["mean_step_reward"] > 0:
        assert row["reward_retained_mean"] != 1.0
    else:  # the ratio of a non-positive reward means nothing: left out
        assert row["reward_retained_mean"] is None


def test_the_outputs_are_a_json_a_table_and_a_figure(tmp_path, load_bench):
    results = mu_perturbation(WALKER, ("go1",), MuPerturbationConfig(deltas=(0.1, 0.2), draws=2, envs_per_draw=1, steps=10),
                              progress=False)
    files = write_outputs(results, tmp_path / "out")
    data = json.loads(files[0].read_text())
    assert set(data["robots"]["go1"]["deltas"]) == {"0.1", "0.2"} and data["config"]["draws"] == 2
    table = files[1].read_text()
    assert "| go1 | 0.2 | 1.000 ± 0.000 |" in table and "0 (nominal)" in table
    assert files[2].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the JSON copied into bench/results/ is a docs record (bench/make_docs.py): the walker does not read mu, so it keeps it all
    make_docs = load_bench("make_docs")
    assert make_docs.kind(data) == "mu_perturbation"
    page = "\n".join(make_docs.mu_perturbation_section([("mu.json", data)]))
    assert "| go1 | 0.2 | 1.000 ± 0 | 1.000 ± 0 |" in page and "2 draws × 1 envs per robot and delta, 10 steps" in page


@pytest.mark.parametrize(
    "args, message",
    [
        (["--deltas", "0.1,1.0"], "every delta must lie in [0, 1)"),
        (["--deltas", "-0.1"], "every delta must lie in [0, 1)"),
        (["--deltas", "a,b"], "--deltas takes a comma list of numbers"),
        (["--draws", "0"], "must be positive"),
        (["--robots", "robodog"], "robodog"),
    ],
)
def test_cli_mu_perturbation_bad_input_is_one_line_exit_2(tmp_path, args, message):
    result = invoke_qwm(["study", "mu-perturbation", WALKER, "-o", str(tmp_path / "o"), "--steps", "5", *args])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output


def test_cli_mu_perturbation_of_a_foreign_file_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "x.safetensors"
    bad.write_text("not a checkpoint")
    result = invoke_qwm(["study", "mu-perturbation", str(bad), "-o", str(tmp_path / "o")])
    assert result.exit_code == 2 and "Traceback" not in result.output


def test_cli_mu_perturbation_writes_its_files(tmp_path):
    out = tmp_path / "study"
    result = invoke_qwm(["study", "mu-perturbation", WALKER, "-o", str(out), "--deltas", "0.1", "--draws", "2",
                         "--envs-per-draw", "1", "--steps", "5", "--robots", "go1"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["mu_perturbation.json", "mu_perturbation.md", "mu_perturbation.png"]


def test_a_config_with_no_deltas_is_an_input_error():
    with pytest.raises(QwmInputError, match="every delta"):
        MuPerturbationConfig(deltas=())


def test_study_labels_name_each_checkpoints_algorithm_its_qwm_ablation_and_its_file():
    """The plain-DreamerV3 baseline is a QWM checkpoint too: its label says so, so a table can tell it from the method."""
    from pathlib import Path
    from types import SimpleNamespace

    from qwm_newton.eval.studies._labels import checkpoint_labels

    def ckpt(algo, ablation=None):
        return SimpleNamespace(algo=algo, config={"train": {"ablation": ablation}} if ablation else {})

    paths = [Path("runs/a/ckpt.safetensors"), Path("b/ckpt.safetensors"), Path("dv3.safetensors"), Path("p.safetensors"),
             Path("c/ckpt.safetensors")]
    labels = checkpoint_labels(paths, [ckpt("qwm", "full"), ckpt("qwm"), ckpt("qwm", "dreamerv3"), ckpt("pme-ppo"), ckpt("qwm", "full")])
    assert labels == ["qwm (ckpt.safetensors)", "qwm (ckpt.safetensors) #2", "qwm --ablation dreamerv3 (dv3.safetensors)",
                      "pme-ppo (p.safetensors)", "qwm (ckpt.safetensors) #3"]
