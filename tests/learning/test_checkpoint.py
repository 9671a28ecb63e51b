"""The checkpoint file: tensors and metadata round-trip, a digest of the tensor data, foreign and damaged files."""

from __future__ import annotations

import json

import pytest
import torch

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import Checkpoint, load_checkpoint, save_checkpoint, tensor_digest


def _ckpt() -> Checkpoint:
    state = {
        "weights": torch.arange(12, dtype=torch.float32).reshape(3, 4),
        "half": torch.tensor([1.5, -2.0], dtype=torch.bfloat16),
        "flags": torch.tensor([True, False, True]),
        "scalar": torch.tensor(7, dtype=torch.int64),
        "empty": torch.zeros(0, 5),
        "nested": [{"x": torch.ones(2)}, (3, "three")],
    }
    return Checkpoint(algo="qwm", cohort=["go1"], holdout=[], mu_normalizer={}, config={"k": 1}, counters={"env_steps": 8}, state=state)


def test_every_dtype_round_trips_with_its_digest(tmp_path):
    path = save_checkpoint(tmp_path / "ckpt_8.safetensors", _ckpt())
    loaded = load_checkpoint(path)
    for key in ("weights", "half", "flags", "scalar", "empty"):
        assert torch.equal(loaded.state[key], _ckpt().state[key]) and loaded.state[key].dtype == _ckpt().state[key].dtype
    assert loaded.state["nested"][1] == (3, "three")


def test_the_digest_sees_values_names_dtypes_and_shapes():
    base = {"a": torch.zeros(4), "b": torch.ones(2, 2)}
    digest = tensor_digest(base)
    assert digest.startswith("sha256:") and digest == tensor_digest(dict(reversed(base.items())))
    for changed in (
        {"a": torch.tensor([0.0, 0.0, 0.0, 1e-30]), "b": torch.ones(2, 2)},  # one value
        {"a": torch.ones(2, 2), "b": torch.zeros(4)},  # names swapped
        {"a": torch.zeros(4, dtype=torch.int32), "b": torch.ones(2, 2)},  # same bytes, another dtype
        {"a": torch.zeros(2, 2), "b": torch.ones(2, 2)},  # same bytes, another shape
    ):
        assert tensor_digest(changed) != digest


def test_overwritten_tensor_bytes_are_refused_in_one_line(tmp_path):
    path = save_checkpoint(tmp_path / "ckpt_8.safetensors", _ckpt())
    data = bytearray(path.read_bytes())
    header = 8 + int.from_bytes(data[:8], "little")
    data[header + 3] ^= 0xFF  # one byte of tensor data; safetensors itself reads the file happily
    path.write_bytes(bytes(data))
    with pytest.raises(QwmInputError, match=r"ckpt_8.safetensors: tensor data does not match the checkpoint's digest") as err:
        load_checkpoint(path)
    assert "\n" not in str(err.value)


def test_a_checkpoint_written_before_the_digest_still_loads(tmp_path):
    from safetensors.torch import load_file, save_file

    path = save_checkpoint(tmp_path / "ckpt_8.safetensors", _ckpt())
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as fh:
        meta = dict(fh.metadata())
    assert meta.pop("tensor_digest").startswith("sha256:")
    old = tmp_path / "old.safetensors"
    save_file(load_file(str(path)), str(old), metadata=meta)
    loaded = load_checkpoint(old)
    assert loaded.counters == {"env_steps": 8} and json.dumps(loaded.config) == '{"k": 1}'


def test_a_resume_needs_the_same_reward_weights_however_they_are_spelt():
    from qwm_newton.learning.checkpoint import check_same_run
    from qwm_newton.sim.reward_config import parse_reward_overrides

    ckpt = Checkpoint("qwm", ["go1"], [], {}, {"reward_overrides": ["unitree_small_flat.feet_air_time=0"]}, {}, {})
    check_same_run(ckpt, "qwm", ["go1"], reward_overrides=parse_reward_overrides(["unitree_small_flat.feet_air_time=0.0"]))
    for other in ([], ["unitree_small_flat.feet_air_time=0.1"], ["b2_flat.feet_air_time=0"]):
        with pytest.raises(QwmInputError, match="reward weights"):
            check_same_run(ckpt, "qwm", ["go1"], reward_overrides=parse_reward_overrides(other))
    with pytest.raises(QwmInputError, match="reward weights"):  # a checkpoint of the paper tables, a reweighted run
        check_same_run(Checkpoint("qwm", ["go1"], [], {}, {}, {}, {}), "qwm", ["go1"],
                       reward_overrides=parse_reward_overrides(["unitree_small_flat.feet_air_time=0"]))
