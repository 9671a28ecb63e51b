"""Which compute device a command may name: ``cpu``, ``cuda`` or ``cuda:N`` of a GPU this machine has."""

from __future__ import annotations

import re

from qwm_newton.errors import QwmInputError

_DEVICE = re.compile(r"^(cpu|cuda)(?::(\d+))?$")


def resolve_device(device: str | None) -> str:
    """Check ``device`` against this machine and return it in full (``cuda`` → ``cuda:0``).

    None picks ``cuda:0`` where CUDA is available, else ``cpu``. A malformed name, or a CUDA device
    this machine lacks, is a :class:`QwmInputError` (one line, exit code 2 from the CLI) before any
    simulator or network is built; Warp and torch would otherwise fail later with a traceback.
    """
    import torch

    if device is None:
        return "cuda:0" if torch.cuda.is_available() else "cpu"
    match = _DEVICE.match(device.strip())
    if match is None:
        raise QwmInputError(f"--device must be cpu, cuda or cuda:N, not '{device}'")
    kind, index = match.group(1), match.group(2)
    if kind == "cpu":
        if index not in (None, "0"):
            raise QwmInputError(f"--device {device}: there is one CPU device, cpu")
        return "cpu"
    available = torch.cuda.device_count() if torch.cuda.is_available() else 0
    index = int(index or 0)
    if index >= available:
        have = f"{available} CUDA GPU(s)" if available else "no CUDA GPU"
        raise QwmInputError(f"--device {device}: this machine has {have} (use --device cpu)")
    return f"cuda:{index}"
