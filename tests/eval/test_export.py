"""``qwm export`` to ONNX beside TorchScript: each file, loaded in a fresh Python process that has only ONNX Runtime
(or only torch) and numpy, gives the training code's deterministic actions on an observation sequence recorded in
the env, step by step with the recurrent state fed back, and carries the same ``qwm.json`` metadata."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from export_roundtrip import (
    ATOL,
    ORT_RUNNER,
    RESET_AT,
    STEPS,
    TORCHSCRIPT_RUNNER,
    assert_close,
    check_metadata,
    record_episode,
    replay_live,
    run_in_fresh_process,
)
from qwm_cli import invoke_qwm

from qwm_newton.eval.export import export_policy


@pytest.fixture(scope="module")
def plain_ppo_ckpt(tmp_path_factory):
    """A tiny-preset plain PPO checkpoint (no mu in the actor: the exported mu input is there and unused)."""
    from qwm_newton.learning.ppo import PRESETS, train_ppo

    return train_ppo("ppo", ("go1", "spot"), ("a1",), 4, 32, 0, "cpu", tmp_path_factory.mktemp("plain_ppo"), False, None, PRESETS["tiny"])


def _round_trip(checkpoint, tmp_path, name: str, robot: str = "go1"):
    """Record an episode of ``robot`` with the training code, export the checkpoint to ONNX and TorchScript, run both
    in fresh processes on the recording and check their actions against the training code's and each other's; the
    recording (data, live actions) and the two reports."""
    data_file, data, live = record_episode(checkpoint, tmp_path, name, robot)
    onnx_file = export_policy(checkpoint, tmp_path / "policy.onnx")
    ts_file = export_policy(checkpoint, tmp_path / "policy.pt")
    onnx_actions, onnx_report = run_in_fresh_process(ORT_RUNNER, onnx_file, data_file, tmp_path)
    ts_actions, ts_report = run_in_fresh_process(TORCHSCRIPT_RUNNER, ts_file, data_file, tmp_path)
    assert_close(onnx_actions, live, "ONNX Runtime vs the training code")
    assert_close(ts_actions, live, "TorchScript vs the training code")
    assert_close(onnx_actions, ts_actions, "ONNX Runtime vs TorchScript")
    return data, live, onnx_report, ts_report


def test_qwm_onnx_and_torchscript_match_the_training_policy_with_the_state_fed_back(qwm_ckpt, tmp_path):
    data, live, onnx_report, ts_report = _round_trip(qwm_ckpt, tmp_path, "qwm")
    # the sequence does exercise the recurrent state: without it (every step an episode start) the actions are
    # far outside the tolerance everywhere but at the two episode starts
    stateless = replay_live(qwm_ckpt, data, np.ones(STEPS, bool))
    gap = np.abs(stateless - live).max(axis=1)
    carried = [t for t in range(STEPS) if t not in (0, RESET_AT)]
    assert gap[[0, RESET_AT]].max() < ATOL and gap[carried].min() > 20 * ATOL, gap
    check_metadata(onnx_report, ts_report, qwm_ckpt, "qwm")
    meta = onnx_report["meta"]
    assert meta["inputs"] == ["obs", "mu", "deter", "stoch", "prev_action", "is_first"]
    assert meta["outputs"] == ["action", "deter_out", "stoch_out"]
    assert meta["feedback"] == {"deter": "deter_out", "stoch": "stoch_out", "prev_action": "action"}
    inputs, outputs = onnx_report["io"]["inputs"], onnx_report["io"]["outputs"]
    deter, stoch = meta["state_shapes"]["deter"], meta["state_shapes"]["stoch"]
    assert inputs["deter"] == [[1, *deter], "tensor(float)"] and inputs["stoch"] == [[1, *stoch], "tensor(float)"]
    assert inputs["prev_action"] == [[1, 12], "tensor(float)"] and inputs["is_first"] == [[1], "tensor(bool)"]
    assert outputs["deter_out"] == [1, *deter] and outputs["stoch_out"] == [1, *stoch]


@pytest.fixture(scope="module")
def qwm_gait_ckpt(tmp_path_factory):
    """The conftest's ``qwm_ckpt`` run with the policy's trot generator (``gait.kind=trot``)."""
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer

    cfg = QWMTrainConfig(preset="debug", num_envs=4, steps=200, seed=2, train_ratio=8.0, overrides=("gait.kind=trot",))
    tr = QWMTrainer(("go1", "spot"), ("a1",), cfg, tmp_path_factory.mktemp("qwm_gait"))
    for _ in range(12):
        tr.collect()
    tr.run_updates(2)
    return tr.save()


def test_a_gait_policy_exports_its_phase_as_one_more_recurrent_state_and_its_shape_as_an_input(qwm_gait_ckpt, tmp_path):
    # on Spot, whose gait shape is not Go1's all ones (2.5: its action unit is 0.025 rad against Go1's 0.0625; on the
    # hips times 0.977 for its servo's lag)
    data, live, onnx_report, ts_report = _round_trip(qwm_gait_ckpt, tmp_path, "qwm_gait", robot="spot")
    check_metadata(onnx_report, ts_report, qwm_gait_ckpt, "qwm")
    meta = onnx_report["meta"]
    assert meta["inputs"] == ["obs", "mu", "deter", "stoch", "prev_action", "gait_phase", "gait_shape", "is_first"]
    assert meta["outputs"] == ["action", "deter_out", "stoch_out", "gait_phase_out"]
    assert meta["feedback"]["gait_phase"] == "gait_phase_out" and meta["state_shapes"]["gait_phase"] == []
    assert "gait_shape" not in meta["feedback"] and onnx_report["io"]["inputs"]["gait_shape"] == [[1, 12], "tensor(float)"]
    # what a deployment feeds is in the metadata: Spot's shape, the one the env gave the training code
    assert np.allclose(meta["control"]["spot"]["gait_shape"], data["gait_shape"][0]) and np.allclose(data["gait_shape"][:, 2::3], 2.5)
    assert np.allclose(meta["control"]["go1"]["gait_shape"], 1.0)
    # the trot is in the actions: the FL knee target swings with the generator's amplitude in Spot's units
    # (2.5 x 2.5 action units: over the first 6 steps' 3 rad of phase the sine spans ~1.9, so ~12 less the actor's share)
    assert np.ptp(live[:RESET_AT, 2]) > 2.5 * 2.0


@pytest.mark.parametrize("which", ["pme-ppo", "ppo"])
def test_ppo_onnx_and_torchscript_match_the_training_policy(which, ppo_ckpt, plain_ppo_ckpt, tmp_path):
    checkpoint = ppo_ckpt if which == "pme-ppo" else plain_ppo_ckpt
    data_file, data, live = record_episode(checkpoint, tmp_path, which)
    onnx_actions, onnx_report = run_in_fresh_process(ORT_RUNNER, export_policy(checkpoint, tmp_path / "p.onnx"), data_file, tmp_path)
    ts_actions, ts_report = run_in_fresh_process(TORCHSCRIPT_RUNNER, export_policy(checkpoint, tmp_path / "p.pt"), data_file, tmp_path)
    assert_close(onnx_actions, live, "ONNX Runtime vs the training code")
    assert_close(ts_actions, live, "TorchScript vs the training code")
    assert_close(onnx_actions, ts_actions, "ONNX Runtime vs TorchScript")
    assert np.abs(live).max() > 100 * ATOL  # the actions are not all within the tolerance of zero
    check_metadata(onnx_report, ts_report, checkpoint, which)
    assert onnx_report["meta"]["inputs"] == ["obs", "mu"] and onnx_report["meta"]["outputs"] == ["action"]
    assert "feedback" not in onnx_report["meta"]
    # pme-ppo's actor reads mu; plain PPO's ignores it (the input stays, so every export has the same signature)
    flipped = dict(data, mu=-data["mu"])
    np.savez(data_file, **flipped)
    flipped_actions, _ = run_in_fresh_process(ORT_RUNNER, tmp_path / "p.onnx", data_file, tmp_path)
    assert (np.abs(flipped_actions - onnx_actions).max() > 100 * ATOL) == (which == "pme-ppo")


def test_the_export_module_loads_onnx_only_when_it_writes_onnx():
    code = (
        "import sys, qwm_newton\n"
        "assert callable(qwm_newton.export_policy)\n"
        "from qwm_newton.eval.evaluate import export_policy\n"
        "assert export_policy is qwm_newton.export_policy\n"
        "print(sorted(m for m in ('onnx', 'onnxruntime', 'onnxscript') if m in sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def test_cli_format_from_the_suffix_or_the_option(ppo_ckpt, tmp_path):
    import onnx

    for out, args in (("p.onnx", []), ("p.bin", ["--format", "onnx"]), ("p.model", ["--format", "TorchScript"])):
        result = invoke_qwm(["export", str(ppo_ckpt), "-o", str(tmp_path / out), *args])
        assert result.exit_code == 0, result.output
        assert result.output.strip() == f"wrote {tmp_path / out}"  # nothing of the exporter's own chatter
    model = onnx.load(str(tmp_path / "p.bin"))
    assert {p.key for p in model.metadata_props} == {"qwm.json"}
    assert json.loads(model.metadata_props[0].value)["algo"] == "pme-ppo"
    extra = {"qwm.json": ""}
    torch.jit.load(str(tmp_path / "p.model"), _extra_files=extra)
    assert json.loads(extra["qwm.json"])["algo"] == "pme-ppo"
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize(
    "out, args, message",
    [
        ("p.onnx", ["--format", "tflite"], "unknown export format 'tflite' (choose torchscript or onnx)"),
        ("p.bin", [], "p.bin: cannot tell the export format from the suffix '.bin' (.pt for torchscript, .onnx for onnx)"),
        ("policy", [], "policy: cannot tell the export format from a file name without a suffix"),
        ("plain.txt/p.onnx", [], "p.onnx: cannot write the policy"),
    ],
)
def test_cli_bad_format_suffix_or_path_is_one_line_exit_2(ppo_ckpt, tmp_path, out, args, message):
    (tmp_path / "plain.txt").write_text("not a folder")
    result = invoke_qwm(["export", str(ppo_ckpt), "-o", str(tmp_path / out), *args])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.txt"]


def test_play_feeds_a_shaped_gait_export_its_robot_s_shape(qwm_gait_ckpt, tmp_path):
    """``qwm play`` drives the exported gait policy in the Newton scene on Spot with Spot's gait shape from the
    metadata: the barely trained actor leaves the generator's trot on, and at Spot's shape (2.5, Go1's joint angles) it
    walks Spot forward, where Go1's pattern in Spot's own units moved it at +0.08 m/s (docs/notes.md, 2026-12-22)."""
    exported = export_policy(qwm_gait_ckpt, tmp_path / "gait.pt")
    result = invoke_qwm(["play", str(exported), "--robot", "spot", "--engine", "newton", "--seconds", "3", "--json"])
    assert result.exit_code == 0, result.output
    (run,) = json.loads(result.output)["runs"]
    (segment,) = run["segments"]
    assert run["falls"] == 0 and segment["mean_velocity"][0] > 0.3, segment
