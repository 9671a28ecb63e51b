"""One checkpoint format for every algorithm: safetensors + JSON metadata, written atomically.

A checkpoint is a single ``.safetensors`` file. Its tensors are every tensor of the saved state
(model and optimiser states, RNG states, replay slices, ...); its metadata holds:

* ``format`` = ``"qwm-newton-checkpoint"`` and ``format_version``;
* ``algo`` (``qwm``, ``ppo``, ``pme-ppo``, ``specialist``, ``bot-ppo``), ``cohort`` and ``holdout`` robot ids;
* ``mu_normalizer``: the morphology normaliser fitted on the training cohort (reused at evaluation);
* ``config``: the run configuration; ``counters``: step counters;
* ``state``: the JSON skeleton of the nested state, with each tensor replaced by a reference;
* ``tensor_digest``: ``sha256:<hex>`` of every tensor's name, dtype, shape and bytes (:func:`tensor_digest`),
  checked on load, so that tensor bytes overwritten in place (which safetensors cannot notice) are refused.
  A checkpoint written before the digest existed has none and loads unchecked.

Loading never unpickles: safetensors holds raw tensors and the rest is JSON. A file that is not
such a checkpoint (corrupted, truncated, foreign) raises :class:`QwmInputError` with one line.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qwm_newton.errors import QwmInputError

FORMAT = "qwm-newton-checkpoint"
FORMAT_VERSION = 1
_TENSOR = "__tensor__"
_TUPLE = "__tuple__"


@dataclass
class Checkpoint:
    """Everything a run needs to resume or to be evaluated/exported."""

    algo: str
    """Algorithm that wrote it: ``qwm``, ``ppo``, ``pme-ppo``, ``specialist`` or ``bot-ppo``."""
    cohort: list[str]
    """Robot ids trained on, in robot-index order."""
    holdout: list[str]
    """Robot ids held out of training."""
    mu_normalizer: dict
    """``MorphologyNormalizer.to_dict()`` of the training cohort."""
    config: dict
    """The run configuration (JSON-able)."""
    counters: dict
    """Step counters (env steps, updates, ...)."""
    state: dict = field(default_factory=dict)
    """Nested dicts/lists of tensors and JSON values (state_dicts, optimiser states, RNG)."""


def _flatten(obj: Any, tensors: dict, prefix: str):
    import torch

    if isinstance(obj, torch.Tensor):
        key = prefix or "root"
        tensors[key] = obj.detach().cpu().contiguous()
        return {_TENSOR: key}
    if isinstance(obj, dict):
        for k in obj:
            if not isinstance(k, (str, int)):
                raise TypeError(f"checkpoint keys must be str or int, got {type(k).__name__} at {prefix}")
        return {
            "__dict__": [[k, _flatten(v, tensors, f"{prefix}.{k}" if prefix else str(k))] for k, v in obj.items()]
        }
    if isinstance(obj, (list, tuple)):
        items = [_flatten(v, tensors, f"{prefix}.{i}") for i, v in enumerate(obj)]
        return {_TUPLE: items} if isinstance(obj, tuple) else items
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"cannot checkpoint a {type(obj).__name__} at {prefix}")


def _unflatten(obj: Any, tensors: dict):
    if isinstance(obj, dict):
        if _TENSOR in obj:
            return tensors[obj[_TENSOR]]
        if _TUPLE in obj:
            return tuple(_unflatten(v, tensors) for v in obj[_TUPLE])
        if "__dict__" in obj:
            return {k: _unflatten(v, tensors) for k, v in obj["__dict__"]}
        raise ValueError("malformed state skeleton")
    if isinstance(obj, list):
        return [_unflatten(v, tensors) for v in obj]
    return obj


def tensor_digest(tensors: dict) -> str:
    """``sha256:<hex>`` over the tensors in name order: each one's name, dtype, shape and raw bytes."""
    import hashlib

    import torch

    h = hashlib.sha256()
    for key in sorted(tensors):
        t = tensors[key].detach().cpu().contiguous()
        h.update(json.dumps([key, str(t.dtype), list(t.shape)]).encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy().data)
    return f"sha256:{h.hexdigest()}"


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> Path:
    """Write ``ckpt`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors: dict = {}
    skeleton = _flatten(ckpt.state, tensors, "")
    meta = {
        "format": FORMAT,
        "format_version": str(FORMAT_VERSION),
        "algo": ckpt.algo,
        "cohort": json.dumps(list(ckpt.cohort)),
        "holdout": json.dumps(list(ckpt.holdout)),
        "mu_normalizer": json.dumps(ckpt.mu_normalizer),
        "config": json.dumps(ckpt.config),
        "counters": json.dumps(ckpt.counters),
        "state": json.dumps(skeleton),
        "tensor_digest": tensor_digest(tensors),
    }
    tmp = path.with_name(f".{path.name}.tmp")
    save_file(tensors, str(tmp), metadata=meta)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, device: str = "cpu") -> Checkpoint:
    """Read a checkpoint; a missing, corrupted or foreign file raises :class:`QwmInputError`."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise QwmInputError("no such checkpoint", path=str(path))
    try:
        with safe_open(str(path), framework="pt", device=device) as fh:
            meta = fh.metadata() or {}
            if meta.get("format") != FORMAT:
                raise QwmInputError("not a qwm-newton checkpoint (foreign safetensors file)", path=str(path))
            tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    except QwmInputError:
        raise
    except Exception as exc:  # safetensors raises on truncated/corrupted headers
        raise QwmInputError(f"not a readable checkpoint ({type(exc).__name__})", path=str(path)) from exc
    if int(meta.get("format_version", "0")) > FORMAT_VERSION:
        raise QwmInputError(f"checkpoint format version {meta['format_version']} is newer than this qwm-newton", path=str(path))
    if "tensor_digest" in meta and tensor_digest(tensors) != meta["tensor_digest"]:
        raise QwmInputError("tensor data does not match the checkpoint's digest (the file was modified or corrupted)", path=str(path))
    try:
        return Checkpoint(
            algo=meta["algo"],
            cohort=json.loads(meta["cohort"]),
            holdout=json.loads(meta["holdout"]),
            mu_normalizer=json.loads(meta["mu_normalizer"]),
            config=json.loads(meta["config"]),
            counters=json.loads(meta["counters"]),
            state=_unflatten(json.loads(meta["state"]), tensors),
        )
    except (KeyError, ValueError, TypeError) as exc:
        raise QwmInputError(f"checkpoint metadata is malformed ({exc})", path=str(path)) from exc


def check_same_run(ckpt: Checkpoint, algo: str, cohort, path: str | Path | None = None, reward_overrides=()) -> None:
    """Refuse to resume ``ckpt`` into a run of another algorithm, cohort or reward weights (:class:`QwmInputError`).

    ``reward_overrides``: the run's :class:`~qwm_newton.sim.reward_config.RewardOverride` s, against the checkpoint's
    ``config["reward_overrides"]`` (their texts, parsed, so the weights are compared and not their spelling; a
    checkpoint without the key had none), in any order.
    """
    from qwm_newton.sim.reward_config import parse_reward_overrides

    where = None if path is None else str(path)
    if ckpt.algo != algo:
        raise QwmInputError(f"checkpoint was written by --algo {ckpt.algo}, not {algo}", path=where)
    if list(ckpt.cohort) != list(cohort):
        raise QwmInputError(
            f"checkpoint cohort {','.join(ckpt.cohort)} differs from the requested {','.join(cohort)}", path=where
        )
    saved = sorted(str(o) for o in parse_reward_overrides(ckpt.config.get("reward_overrides", [])))
    asked = sorted(str(o) for o in reward_overrides)
    if saved != asked:
        raise QwmInputError(
            f"checkpoint reward weights ({' '.join(saved) or 'the paper tables'}) differ from the requested "
            f"--reward-weight ({' '.join(asked) or 'none'})",
            path=where,
        )


def _by_step(folder: str | Path, pattern: str) -> list[Path]:
    """Checkpoints in ``folder`` ordered by the step number that ends their name (``ckpt_<step>``); a name
    without one (a user's ``ckpt_best.safetensors``) is not a run checkpoint: never returned nor rotated."""
    steps = {p: p.stem.rsplit("_", 1)[-1] for p in Path(folder).glob(pattern)}
    return sorted((p for p, step in steps.items() if step.isdigit()), key=lambda p: int(steps[p]))


def rotate_checkpoints(folder: str | Path, keep_last: int, pattern: str = "ckpt_*.safetensors") -> list[Path]:
    """Delete all but the ``keep_last`` newest checkpoints (by step number in the name); returns the kept."""
    files = _by_step(folder, pattern)
    for old in files[:-keep_last] if keep_last > 0 else []:
        old.unlink(missing_ok=True)
    return files[-keep_last:] if keep_last > 0 else files


def latest_checkpoint(folder: str | Path, pattern: str = "ckpt_*.safetensors") -> Path | None:
    """The checkpoint with the highest step number in ``folder``, or None."""
    files = _by_step(folder, pattern)
    return files[-1] if files else None
