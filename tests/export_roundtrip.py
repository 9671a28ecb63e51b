"""Export round trips shared by the export tests: an observation sequence recorded in the env with the training
policy's deterministic actions (:func:`record_episode`), the exported file run in a fresh Python process that has
only ONNX Runtime or only torch (:func:`run_in_fresh_process`), and the comparisons of actions and metadata."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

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
    if "gait_shape" in meta["inputs"]:
        feed["gait_shape"] = data["gait_shape"][t : t + 1]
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


def run_in_fresh_process(runner: str, policy_file, data_file, tmp_path) -> tuple[np.ndarray, dict]:
    """Run ``runner`` on the exported file in a new isolated interpreter (no cwd on the path); its actions and report."""
    out = tmp_path / f"{policy_file.name}.actions.npy"
    proc = subprocess.run(
        [sys.executable, "-I", "-c", runner, str(policy_file), str(data_file), str(out)],
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    return np.load(out), json.loads(proc.stdout.strip().splitlines()[-1])


def record_episode(checkpoint, tmp_path, name: str, robot: str = "go1"):
    """One env of ``robot`` run closed loop by the training code's deterministic policy (:func:`load_policy`) for
    ``STEPS`` steps, with a forced episode start at ``RESET_AT``: the recorded observations, mu, gait shape and
    is_first (an .npz) and the policy's actions."""
    from qwm_newton.eval.evaluate import evaluation_env, load_policy

    policy, ckpt = load_policy(checkpoint)
    env, _ = evaluation_env(ckpt, (robot,), 1, 3, "cpu", False)
    obs = env.get_observations()
    rows = {"obs": [], "mu": [], "gait_shape": [], "is_first": []}
    actions = []
    with torch.inference_mode():
        for t in range(STEPS):
            first = env.is_first.clone() | (t == RESET_AT)
            action = policy(obs, first)
            rows["obs"].append(obs["policy"][0].numpy().copy())
            rows["mu"].append(obs["morphology"][0].numpy().copy())
            rows["gait_shape"].append(obs["gait_shape"][0].numpy().copy())
            rows["is_first"].append(bool(first[0]))
            actions.append(action[0].numpy().copy())
            obs, *_ = env.step(action)
    data = {key: np.stack(value).astype(np.float32 if key != "is_first" else bool) for key, value in rows.items()}
    assert data["is_first"].tolist() == [t in (0, RESET_AT) for t in range(STEPS)]
    path = tmp_path / f"{name}_sequence.npz"
    np.savez(path, **data)
    return path, data, np.stack(actions)


def replay_live(checkpoint, data, is_first) -> np.ndarray:
    """The training code's deterministic actions on the recorded observations with another is_first pattern."""
    from tensordict import TensorDict

    from qwm_newton.eval.evaluate import load_policy

    policy, _ = load_policy(checkpoint)
    actions = []
    with torch.inference_mode():
        for t in range(len(data["obs"])):
            obs = TensorDict({"policy": torch.from_numpy(data["obs"][t : t + 1]), "morphology": torch.from_numpy(data["mu"][t : t + 1]),
                              "gait_shape": torch.from_numpy(data["gait_shape"][t : t + 1])}, [1])
            actions.append(policy(obs, torch.tensor([bool(is_first[t])]))[0].numpy())
    return np.stack(actions)


def assert_close(actual, expected, what):
    np.testing.assert_allclose(actual, expected, rtol=RTOL, atol=ATOL, err_msg=what)


def check_metadata(onnx_report, ts_report, checkpoint, algo):
    from qwm_newton.learning.checkpoint import load_checkpoint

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
