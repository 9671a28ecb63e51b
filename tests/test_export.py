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
from typer.testing import CliRunner

from qwm_newton.export import export_policy

STEPS = 10
RESET_AT = 6  # a forced episode start inside the sequence: the exported reset path runs too
ATOL, RTOL = 1e-5, 1e-4  # float32 round-off (the runtimes differ by ~1e-9 here); the actions are ~1e-3 to 1e-2

_LOOP = """
import json, sys
import numpy as np
path, data_path, out_path = sys.argv[1:4]
data = np.load(data_path)
{load}
state = {{}}
if "feedback" in meta:
    state = {{name: np.zeros([1, *shape], np.float32) for name, shape in meta["state_shapes"].items()}}
    state["prev_action"] = np.zeros((1, meta["dims"]["action"]), np.float32)
actions = []
for t in range(len(data["obs"])):
    feed = {{"obs": data["obs"][t : t + 1], "mu": data["mu"][t : t + 1]}}
    if state:
        feed.update(state, is_first=data["is_first"][t : t + 1])
    outs = run(feed)
    actions.append(outs["action"][0])
    state = {{name: outs[source] for name, source in meta.get("feedback", {{}}).items()}}
np.save(out_path, np.stack(actions))
print(json.dumps({{"meta": meta, "io": io, "modules": sorted(m for m in ("torch", "onnxruntime", "qwm_newton", "onnx") if m in sys.modules)}}))
"""

ORT_RUNNER = _LOOP.format(
    load="""import onnxruntime as ort
options = ort.SessionOptions()
options.intra_op_num_threads = 1
session = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
meta = json.loads(session.get_modelmeta().custom_metadata_map["qwm.json"])
names = [o.name for o in session.get_outputs()]
io = {"inputs": {i.name: [i.shape, i.type] for i in session.get_inputs()}, "outputs": {o.name: o.shape for o in session.get_outputs()}}
def run(feed):
    return dict(zip(names, session.run(None, feed)))"""
)

TORCHSCRIPT_RUNNER = _LOOP.format(
    load="""import torch
extra = {"qwm.json": ""}
module = torch.jit.load(path, _extra_files=extra)
meta = json.loads(extra["qwm.json"])
io = {}
def run(feed):
    args = [torch.from_numpy(feed[name]) for name in meta["inputs"]]
    with torch.no_grad():
        outs = module(*args)
    outs = outs if isinstance(outs, tuple) else (outs,)
    return {name: value.numpy() for name, value in zip(meta["outputs"], outs)}"""
)


def _fresh_run(runner: str, policy_file, data_file, tmp_path) -> tuple[np.ndarray, dict]:
    """Run ``runner`` on the exported file in a new isolated interpreter (no cwd on the path); its actions and report."""
    out = tmp_path / f"{policy_file.name}.actions.npy"
    proc = subprocess.run(
        [sys.executable, "-I", "-c", runner, str(policy_file), str(data_file), str(out)],
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return np.load(out), json.loads(proc.stdout.strip().splitlines()[-1])


def _record(checkpoint, tmp_path, name: str):
    """One go1 env run closed loop by the training code's deterministic policy (:func:`load_policy`) for ``STEPS``
    steps, with a forced episode start at ``RESET_AT``: the recorded observations, mu and is_first (an .npz) and the
    policy's actions."""
    from qwm_newton.evaluation import evaluation_env, load_policy

    policy, ckpt = load_policy(checkpoint)
    env, _ = evaluation_env(ckpt, ("go1",), 1, 3, "cpu", False)
    obs = env.get_observations()
    rows = {"obs": [], "mu": [], "is_first": []}
    actions = []
    with torch.inference_mode():
        for t in range(STEPS):
            first = env.is_first.clone() | (t == RESET_AT)
            action = policy(obs, first)
            rows["obs"].append(obs["policy"][0].numpy().copy())
            rows["mu"].append(obs["morphology"][0].numpy().copy())
            rows["is_first"].append(bool(first[0]))
            actions.append(action[0].numpy().copy())
            obs, *_ = env.step(action)
    data = {key: np.stack(value).astype(np.float32 if key != "is_first" else bool) for key, value in rows.items()}
    assert data["is_first"].tolist() == [t in (0, RESET_AT) for t in range(STEPS)]
    path = tmp_path / f"{name}_sequence.npz"
    np.savez(path, **data)
    return path, data, np.stack(actions)


def _replay_live(checkpoint, data, is_first) -> np.ndarray:
    """The training code's deterministic actions on the recorded observations with another is_first pattern."""
    from tensordict import TensorDict

    from qwm_newton.evaluation import load_policy

    policy, _ = load_policy(checkpoint)
    actions = []
    with torch.inference_mode():
        for t in range(len(data["obs"])):
            obs = TensorDict({"policy": torch.from_numpy(data["obs"][t : t + 1]), "morphology": torch.from_numpy(data["mu"][t : t + 1])}, [1])
            actions.append(policy(obs, torch.tensor([bool(is_first[t])]))[0].numpy())
    return np.stack(actions)


def _close(actual, expected, what):
    np.testing.assert_allclose(actual, expected, rtol=RTOL, atol=ATOL, err_msg=what)


@pytest.fixture(scope="module")
def plain_ppo_ckpt(tmp_path_factory):
    """A tiny-preset plain PPO checkpoint (no mu in the actor: the exported mu input is there and unused)."""
    from qwm_newton.ppo import PRESETS, train_ppo

    return train_ppo("ppo", ("go1", "spot"), ("a1",), 4, 32, 0, "cpu", tmp_path_factory.mktemp("plain_ppo"), False, None, PRESETS["tiny"])


def _check_metadata(onnx_report, ts_report, checkpoint, algo):
    from qwm_newton.checkpoint import load_checkpoint

    meta = onnx_report["meta"]
    assert meta == ts_report["meta"], "the ONNX and TorchScript exports carry different qwm.json"
    ckpt = load_checkpoint(checkpoint)
    assert meta["algo"] == algo and meta["cohort"] == ["go1", "spot"] and meta["holdout"] == ["a1"]
    assert meta["mu_normalizer"] == json.loads(json.dumps(ckpt.mu_normalizer))
    go1 = meta["control"]["go1"]
    assert go1["stiffness"][0] == pytest.approx(80.0, rel=1e-6) and go1["action_scale"] == pytest.approx(0.0625)
    assert set(meta["control"]) >= {"go1", "spot", "a1", "joint_target", "torque"}
    # the ONNX graph's I/O are the metadata's, at batch 1
    inputs, outputs = onnx_report["io"]["inputs"], onnx_report["io"]["outputs"]
    assert list(inputs) == meta["inputs"] and list(outputs) == meta["outputs"]
    assert inputs["obs"] == [[1, 48], "tensor(float)"] and inputs["mu"] == [[1, 10], "tensor(float)"]
    assert outputs["action"] == [1, 12]
    # the loaders ran without this package, and the ONNX one without torch
    assert "qwm_newton" not in onnx_report["modules"] and "torch" not in onnx_report["modules"]
    assert "qwm_newton" not in ts_report["modules"] and "onnxruntime" not in ts_report["modules"]


def test_qwm_onnx_and_torchscript_match_the_training_policy_with_the_state_fed_back(qwm_ckpt, tmp_path):
    data_file, data, live = _record(qwm_ckpt, tmp_path, "qwm")
    onnx_file = export_policy(qwm_ckpt, tmp_path / "policy.onnx")
    ts_file = export_policy(qwm_ckpt, tmp_path / "policy.pt")
    onnx_actions, onnx_report = _fresh_run(ORT_RUNNER, onnx_file, data_file, tmp_path)
    ts_actions, ts_report = _fresh_run(TORCHSCRIPT_RUNNER, ts_file, data_file, tmp_path)
    _close(onnx_actions, live, "ONNX Runtime vs the training code")
    _close(ts_actions, live, "TorchScript vs the training code")
    _close(onnx_actions, ts_actions, "ONNX Runtime vs TorchScript")
    # the sequence does exercise the recurrent state: without it (every step an episode start) the actions are
    # far outside the tolerance everywhere but at the two episode starts
    stateless = _replay_live(qwm_ckpt, data, np.ones(STEPS, bool))
    gap = np.abs(stateless - live).max(axis=1)
    carried = [t for t in range(STEPS) if t not in (0, RESET_AT)]
    assert gap[[0, RESET_AT]].max() < ATOL and gap[carried].min() > 20 * ATOL, gap
    _check_metadata(onnx_report, ts_report, qwm_ckpt, "qwm")
    meta = onnx_report["meta"]
    assert meta["inputs"] == ["obs", "mu", "deter", "stoch", "prev_action", "is_first"]
    assert meta["outputs"] == ["action", "deter_out", "stoch_out"]
    assert meta["feedback"] == {"deter": "deter_out", "stoch": "stoch_out", "prev_action": "action"}
    inputs, outputs = onnx_report["io"]["inputs"], onnx_report["io"]["outputs"]
    deter, stoch = meta["state_shapes"]["deter"], meta["state_shapes"]["stoch"]
    assert inputs["deter"] == [[1, *deter], "tensor(float)"] and inputs["stoch"] == [[1, *stoch], "tensor(float)"]
    assert inputs["prev_action"] == [[1, 12], "tensor(float)"] and inputs["is_first"] == [[1], "tensor(bool)"]
    assert outputs["deter_out"] == [1, *deter] and outputs["stoch_out"] == [1, *stoch]


@pytest.mark.parametrize("which", ["pme-ppo", "ppo"])
def test_ppo_onnx_and_torchscript_match_the_training_policy(which, ppo_ckpt, plain_ppo_ckpt, tmp_path):
    checkpoint = ppo_ckpt if which == "pme-ppo" else plain_ppo_ckpt
    data_file, data, live = _record(checkpoint, tmp_path, which)
    onnx_actions, onnx_report = _fresh_run(ORT_RUNNER, export_policy(checkpoint, tmp_path / "p.onnx"), data_file, tmp_path)
    ts_actions, ts_report = _fresh_run(TORCHSCRIPT_RUNNER, export_policy(checkpoint, tmp_path / "p.pt"), data_file, tmp_path)
    _close(onnx_actions, live, "ONNX Runtime vs the training code")
    _close(ts_actions, live, "TorchScript vs the training code")
    _close(onnx_actions, ts_actions, "ONNX Runtime vs TorchScript")
    assert np.abs(live).max() > 100 * ATOL  # the actions are not all within the tolerance of zero
    _check_metadata(onnx_report, ts_report, checkpoint, which)
    assert onnx_report["meta"]["inputs"] == ["obs", "mu"] and onnx_report["meta"]["outputs"] == ["action"]
    assert "feedback" not in onnx_report["meta"]
    # pme-ppo's actor reads mu; plain PPO's ignores it (the input stays, so every export has the same signature)
    flipped = dict(data, mu=-data["mu"])
    np.savez(data_file, **flipped)
    flipped_actions, _ = _fresh_run(ORT_RUNNER, tmp_path / "p.onnx", data_file, tmp_path)
    assert (np.abs(flipped_actions - onnx_actions).max() > 100 * ATOL) == (which == "pme-ppo")


def test_the_export_module_loads_onnx_only_when_it_writes_onnx():
    code = (
        "import sys, qwm_newton\n"
        "assert callable(qwm_newton.export_policy)\n"
        "from qwm_newton.evaluation import export_policy\n"
        "assert export_policy is qwm_newton.export_policy\n"
        "print(sorted(m for m in ('onnx', 'onnxruntime', 'onnxscript') if m in sys.modules))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"


def _app():
    from qwm_newton.cli.app import _register, app

    _register()
    return app


def test_cli_format_from_the_suffix_or_the_option(ppo_ckpt, tmp_path):
    import onnx

    runner = CliRunner()
    for out, args in (("p.onnx", []), ("p.bin", ["--format", "onnx"]), ("p.model", ["--format", "TorchScript"])):
        result = runner.invoke(_app(), ["export", str(ppo_ckpt), "-o", str(tmp_path / out), *args])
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
    result = CliRunner().invoke(_app(), ["export", str(ppo_ckpt), "-o", str(tmp_path / out), *args])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain.txt"]
