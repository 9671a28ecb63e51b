"""How the studies name the checkpoints they compare, in their tables, legends and JSON."""

from __future__ import annotations

from pathlib import Path


def checkpoint_labels(paths: list[Path], checkpoints: list) -> list[str]:
    """``algo (file name)`` per checkpoint, with a QWM run's ablation after its algorithm (``qwm --ablation
    dreamerv3 (x.safetensors)``: the paper's plain-DreamerV3 baseline is a QWM checkpoint too), and ``#2``, ``#3``
    appended to a repeated label. ``checkpoints`` are the loaded :class:`~qwm_newton.learning.checkpoint.Checkpoint`
    of ``paths``, in order."""
    labels, seen = [], {}
    for path, ckpt in zip(paths, checkpoints, strict=True):
        ablation = ckpt.config.get("train", {}).get("ablation", "full") if ckpt.algo == "qwm" else "full"
        label = f"{ckpt.algo}{'' if ablation == 'full' else f' --ablation {ablation}'} ({Path(path).name})"
        seen[label] = seen.get(label, 0) + 1
        labels.append(label if seen[label] == 1 else f"{label} #{seen[label]}")
    return labels
