"""``qwm study open-loop``: the NMSE it stores against the saved arrays, its wiring on a synthetic recording, and the
command on a tiny QWM checkpoint (CPU) against the env and ``qwm open-loop``'s report."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from qwm_cli import invoke_qwm

from qwm_newton.errors import QwmInputError
from qwm_newton.eval.fidelity import OpenLoopRecording, nmse_by_step
from qwm_newton.eval.studies.open_loop import CHANNEL_NAMES, OpenLoopConfig, open_loop, robot_nmse, write_outputs
from qwm_newton.robots.template import JOINT_NAMES
from qwm_newton.sim.observation import OBS_GROUPS, obs_channels, predicted_channels

FILES = ["open_loop.json", "open_loop.md", "open_loop.npz", "open_loop_nmse.png", "open_loop_trajectories.png"]
ROBOTS = ("go1", "spot", "a1")  # the tiny checkpoint's cohort, then its holdout
SMALL = ["--context", "2", "--horizon", "6", "--num-envs", "2"]


def _npz(path) -> dict[str, np.ndarray]:
    with np.load(path) as data:
        return {key: data[key] for key in data.files}


def test_a_perfect_prediction_scores_zero_and_the_per_channel_mean_scores_one():
    rng = np.random.default_rng(0)
    truth = rng.standard_normal((5, 7, 3)) * np.array([0.01, 1.0, 100.0])  # channels 10^4 apart in scale
    assert np.array_equal(robot_nmse(truth.copy(), truth), np.zeros(7))
    mean = np.broadcast_to(truth.mean(axis=(0, 1)), truth.shape)
    # the total variance is the mean squared deviation over the window: averaged over the steps, exactly 1
    assert robot_nmse(mean, truth).mean() == pytest.approx(1.0, rel=1e-5)
    # by hand: two sequences, one step, one channel taking 0 and 2 (variance 1); predicting 1 and 1 scores 1
    assert robot_nmse(np.ones((2, 1, 1)), np.array([[[0.0]], [[2.0]]])).tolist() == pytest.approx([1.0])


def test_channel_names_follow_the_observation_layout():
    assert len(CHANNEL_NAMES) == sum(size for _, size in OBS_GROUPS) == 48 and len(set(CHANNEL_NAMES)) == 48
    assert CHANNEL_NAMES.index("lin_vel_x") == 0 and CHANNEL_NAMES.index("ang_vel_z") == obs_channels("ang_vel")[0] + 2
    knee = obs_channels("joint_pos")[0] + JOINT_NAMES.index("FL_knee")
    assert CHANNEL_NAMES[knee] == "joint_pos_FL_knee"
    assert CHANNEL_NAMES[obs_channels("action")[1] - 1] == "action_RR_knee"


def test_a_config_with_bad_counts_a_window_longer_than_an_episode_or_an_unknown_channel_is_an_input_error():
    with pytest.raises(QwmInputError, match="must be positive"):
        OpenLoopConfig(num_envs=0)
    with pytest.raises(QwmInputError, match=r"must fit in one episode \(1000 steps\)"):
        OpenLoopConfig(context=5, horizon=996)
    OpenLoopConfig(context=5, horizon=995)  # exactly one episode
    with pytest.raises(QwmInputError, match="unknown channel 'knee'.*joint_pos_<joint>.*FL_knee"):
        OpenLoopConfig(channels=("lin_vel_x", "knee"))
    with pytest.raises(QwmInputError, match="twice"):
        OpenLoopConfig(channels=("lin_vel_x", "lin_vel_x"))


def _fake_qwm_checkpoint(tmp_path):
    from qwm_newton.learning.checkpoint import Checkpoint, save_checkpoint

    return save_checkpoint(tmp_path / "qwm.safetensors", Checkpoint("qwm", ["go1"], ["a1"], {}, {}, {}, {"w": torch.zeros(2)}))


def _synthetic_recording(context: int, horizon: int, reset_env: list[int]) -> OpenLoopRecording:
    g = torch.Generator().manual_seed(1)
    n = 6
    is_first = torch.zeros(n, context + horizon, dtype=torch.bool)
    is_first[:, 0] = True
    for env in reset_env:
        is_first[env, context + 1] = True  # a fall inside the window
    return OpenLoopRecording(
        robot_ids=("go1", "a1"), robot_index=torch.tensor([0, 1, 0, 1, 0, 1]),
        obs=torch.randn(n, context + horizon, 48, generator=g), action=torch.randn(n, context + horizon, 12, generator=g),
        is_first=is_first, predicted=torch.randn(n, horizon, 48, generator=g), context=context,
    )


def test_the_study_keeps_the_whole_sequences_and_slices_the_recording_as_it_says(tmp_path, monkeypatch):
    import qwm_newton.eval.fidelity as fidelity

    ckpt_path = _fake_qwm_checkpoint(tmp_path)
    recording = _synthetic_recording(3, 4, reset_env=[2])

    def fake(ckpt, robots, num_envs, *args):
        assert robots == ("go1", "a1") and num_envs == 6  # cohort + holdout, 3 sequences each
        return recording, ckpt

    monkeypatch.setattr(fidelity, "record_open_loop", fake)
    config = OpenLoopConfig(context=3, horizon=4, num_envs=3, channels=("ang_vel_z", "joint_pos_FL_knee"))
    results, arrays = open_loop(ckpt_path, None, config, progress=False)
    cols = [5, 14]
    assert arrays["env_go1"].tolist() == [0, 4] and arrays["env_a1"].tolist() == [1, 3, 5]  # env 2 fell
    obs, pred = recording.obs.numpy(), recording.predicted.numpy()
    for rid in ("go1", "a1"):
        envs = arrays[f"env_{rid}"]
        assert np.array_equal(arrays[f"true_{rid}"], obs[envs, 3:][..., cols])  # step 1 is recorded step `context`
        assert np.array_equal(arrays[f"context_{rid}"], obs[envs, :3][..., cols])
        assert np.array_equal(arrays[f"predicted_{rid}"], pred[envs][..., cols])
    whole = recording.whole
    scored = predicted_channels()  # the command and the previous action are inputs, not scored
    nmse, count = nmse_by_step(recording.predicted[whole][..., scored], recording.recorded[whole][..., scored],
                               recording.robot_index[whole], 2)
    assert np.allclose(arrays["nmse_go1"], nmse[0].numpy(), rtol=1e-6) and np.allclose(arrays["nmse_a1"], nmse[1].numpy(), rtol=1e-6)
    assert [results["robots"][r]["sequences"] for r in ("go1", "a1")] == count.tolist() == [2, 3]
    assert results["robots"]["go1"]["recorded"] == 3 and results["horizons"] == [1, 4]
    assert arrays["held_out"].tolist() == [False, True] and arrays["horizon_steps"].tolist() == [1, 2, 3, 4]
    files = write_outputs(results, arrays, tmp_path / "out")
    assert sorted(p.name for p in files) == FILES
    # every robot of a recording with a fall in each of its sequences: nothing to score, one line
    monkeypatch.setattr(fidelity, "record_open_loop", lambda ckpt, *a: (_synthetic_recording(3, 4, reset_env=[0, 2, 4]), ckpt))
    with pytest.raises(QwmInputError, match="every recorded sequence of go1 restarts"):
        open_loop(ckpt_path, None, config, progress=False)


@pytest.fixture(scope="module")
def small_run(qwm_ckpt, tmp_path_factory):
    out = tmp_path_factory.mktemp("open_loop")
    result = invoke_qwm(["study", "open-loop", str(qwm_ckpt), "-o", str(out), *SMALL])
    assert result.exit_code == 0, result.output
    return out, result.output


def test_cli_writes_the_five_files_and_its_numbers_are_the_nmse_of_the_saved_arrays(small_run):
    out, output = small_run
    assert sorted(p.name for p in out.iterdir()) == FILES
    assert output.count("wrote ") == 5
    data = json.loads((out / "open_loop.json").read_text())
    arrays = _npz(out / "open_loop.npz")
    assert list(data["robots"]) == list(ROBOTS) and arrays["robots"].tolist() == list(ROBOTS)
    assert [r["held_out"] for r in data["robots"].values()] == [False, False, True] == arrays["held_out"].tolist()
    assert data["config"]["context"] == 2 and data["horizons"] == [1, 5, 6] and data["seeds"] == {"env": 0}
    assert arrays["channels"].tolist() == ["lin_vel_x", "lin_vel_y", "ang_vel_z", "joint_pos_FL_knee"]
    groups = [name for name, _ in OBS_GROUPS]
    for rid, robot in data["robots"].items():
        true, pred = arrays[f"obs_true_{rid}"], arrays[f"obs_predicted_{rid}"]
        assert true.shape == pred.shape == (robot["sequences"], 6, 48) and robot["sequences"] >= 1
        assert np.array_equal(arrays[f"true_{rid}"], true[..., arrays["channel_index"]])
        assert np.array_equal(arrays[f"predicted_{rid}"], pred[..., arrays["channel_index"]])
        index = torch.zeros(len(true), dtype=torch.long)
        scored = predicted_channels()
        recomputed, _ = nmse_by_step(torch.from_numpy(pred[..., scored]), torch.from_numpy(true[..., scored]), index, 1)
        assert np.array_equal(arrays[f"nmse_{rid}"], recomputed[0].numpy())
        assert {h: robot["nmse"][str(h)] for h in (1, 5, 6)} == {h: float(recomputed[0, h - 1]) for h in (1, 5, 6)}
        assert robot["mean_nmse"] == pytest.approx(float(recomputed[0].mean()), rel=1e-6)
        for g, group in enumerate(groups):
            lo, hi = obs_channels(group)
            part = robot_nmse(pred[..., lo:hi], true[..., lo:hi])
            assert np.array_equal(arrays[f"nmse_groups_{rid}"][g], part)
            assert robot["nmse_by_group"][group]["6"] == float(part[5])
    table = (out / "open_loop.md").read_text()
    assert "| a1 | yes |" in table and f"{data['robots']['a1']['nmse']['6']:.3f}" in table


def test_the_saved_true_trajectories_are_what_the_env_produced(small_run, qwm_ckpt):
    from qwm_newton.eval.evaluate import evaluation_env, load_policy

    out, _ = small_run
    arrays = _npz(out / "open_loop.npz")
    policy, ckpt = load_policy(qwm_ckpt)
    env, _ = evaluation_env(ckpt, ROBOTS, 3 * 2, 0, "cpu", True)  # the study's env: 2 sequences per robot, seed 0
    recorded = []
    obs = env.get_observations()
    with torch.inference_mode():
        for _ in range(2 + 6):
            recorded.append(obs["policy"].clone())
            obs, _, _, _ = env.step(policy(obs, env.is_first.clone()))
    env.close()
    recorded = torch.stack(recorded, 1).numpy()
    for rid in ROBOTS:
        envs = arrays[f"env_{rid}"]
        assert (env.robot_index.numpy()[envs] == ROBOTS.index(rid)).all()
        np.testing.assert_allclose(arrays[f"obs_true_{rid}"][:, 0], recorded[envs, 2], rtol=0, atol=1e-6)  # after the context
        np.testing.assert_allclose(arrays[f"obs_true_{rid}"], recorded[envs, 2:], rtol=0, atol=1e-6)
        np.testing.assert_allclose(arrays[f"context_{rid}"], recorded[envs, :2][..., arrays["channel_index"]], rtol=0, atol=1e-6)


def test_the_default_protocol_agrees_with_qwm_open_loops_report(qwm_ckpt):
    from qwm_newton.eval.fidelity import open_loop_fidelity

    (report,), _ = open_loop_fidelity(qwm_ckpt, ("a1",), num_envs=2, seed=0, progress=False)  # context 5, horizon 85
    results, arrays = open_loop(qwm_ckpt, ("a1",), OpenLoopConfig(num_envs=2), progress=False)
    assert results["robots"]["a1"]["sequences"] == report.trajectories
    assert len(report.nmse) == len(arrays["nmse_a1"]) == 85
    assert arrays["nmse_a1"].tolist() == pytest.approx(report.nmse, abs=1e-5)  # the report rounds to 5 decimals
    assert results["horizons"] == [1, 5, 15, 45, 85]


def _one_line_error(args: list[str], *expected: str):
    result = invoke_qwm(["study", "open-loop", *args])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.output, result.output
    for text in expected:
        assert text in lines[0], lines[0]


def test_cli_bad_inputs_are_one_line_errors(tmp_path):
    from qwm_newton.learning.checkpoint import Checkpoint, save_checkpoint

    ppo = save_checkpoint(tmp_path / "ppo.safetensors", Checkpoint("pme-ppo", ["go1"], [], {}, {}, {}, {"w": torch.zeros(2)}))
    foreign = tmp_path / "foreign.safetensors"
    foreign.write_text("not a checkpoint")
    out = ["-o", str(tmp_path / "out")]
    _one_line_error([str(ppo), *out], "needs a QWM checkpoint (a world model)", "'pme-ppo', which has none")
    _one_line_error([str(tmp_path / "missing.safetensors"), *out], "no such checkpoint")
    _one_line_error([str(foreign), *out], "foreign.safetensors", "not a readable checkpoint")
    for option in ("--context", "--horizon", "--num-envs"):
        _one_line_error([str(ppo), *out, option, "0"], "must be positive")
    _one_line_error([str(ppo), *out, "--context", "900", "--horizon", "101"], "(1001 steps) must fit in one episode (1000 steps)")
    _one_line_error([str(ppo), *out, "--channels", "lin_vel_x,FL_knee"], "unknown channel 'FL_knee'", "joint_pos_<joint>")
    _one_line_error([str(ppo), *out, "--robots", "nosuch"], "unknown robot 'nosuch'")
    assert not (tmp_path / "out").exists()
