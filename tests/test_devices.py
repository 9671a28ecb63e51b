"""``--device`` names are checked against the machine before anything is built."""

from __future__ import annotations

import pytest
import torch
from qwm_cli import invoke_qwm

from qwm_newton.devices import resolve_device
from qwm_newton.errors import QwmInputError


def _gpus(monkeypatch, count: int) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: count > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)


@pytest.mark.parametrize("count, name, full", [(0, None, "cpu"), (2, None, "cuda:0"), (0, "cpu", "cpu"),
                                                (1, "cuda", "cuda:0"), (2, "cuda:1", "cuda:1"), (1, "cpu:0", "cpu")])
def test_known_devices_resolve_in_full(monkeypatch, count, name, full):
    _gpus(monkeypatch, count)
    assert resolve_device(name) == full


@pytest.mark.parametrize("count, name, message", [
    (0, "cuda:0", "has no CUDA GPU"),
    (0, "cuda", "has no CUDA GPU"),
    (2, "cuda:2", "has 2 CUDA GPU(s)"),
    (1, "gpu", "must be cpu, cuda or cuda:N"),
    (1, "cuda:-1", "must be cpu, cuda or cuda:N"),
    (1, "cpu:1", "one CPU device"),
])
def test_unknown_devices_are_input_errors(monkeypatch, count, name, message):
    _gpus(monkeypatch, count)
    with pytest.raises(QwmInputError, match=message.replace("(", r"\(").replace(")", r"\)")):
        resolve_device(name)


@pytest.mark.parametrize("command", [["train", "--steps", "10"], ["eval", "missing.safetensors"]])
def test_cli_names_a_missing_gpu_in_one_line_exit_2(monkeypatch, tmp_path, command):
    _gpus(monkeypatch, 0)
    result = invoke_qwm([*command, "--device", "cuda:0", *(["--out", str(tmp_path)] if command[0] == "train" else [])])
    assert result.exit_code == 2
    assert "--device cuda:0: this machine has no CUDA GPU" in result.output
    assert "Traceback" not in result.output
    assert not any(tmp_path.iterdir())  # nothing was written


def test_no_missing_cuda_driver_line_where_no_gpu_is_used(tmp_path):
    """Warp's native library prints "Could not find or load the NVIDIA CUDA driver" on every CPU machine;
    a command that uses no GPU must not (a fresh process, as Warp initialises once)."""
    import subprocess
    import sys

    code = "from qwm_newton.sim.warp_runtime import import_warp; wp = import_warp(); print(wp.get_device('cpu'))"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "cpu"
    assert "NVIDIA CUDA driver" not in done.stderr


def test_a_first_run_says_once_that_kernels_compile_and_a_warm_cache_says_nothing(tmp_path):
    """An empty Warp kernel cache (WARP_CACHE_PATH) gets one line on stderr; a cache with compiled modules none."""
    import os
    import subprocess
    import sys

    code = "from qwm_newton.sim.warp_runtime import import_warp; import_warp(); import_warp()"
    env = {**os.environ, "WARP_CACHE_PATH": str(tmp_path / "cache")}
    cold = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert cold.returncode == 0, cold.stderr
    assert cold.stderr.count("note: compiling Warp kernels on this first run") == 1
    module = next((tmp_path / "cache").glob("*"), None) or tmp_path / "cache" / "1.19.0"
    (module / "wp_kernel_abc").mkdir(parents=True, exist_ok=True)
    (module / "wp_kernel_abc" / "wp_kernel_abc.meta").write_text("{}")
    warm = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, env=env)
    assert warm.returncode == 0 and "compiling Warp kernels" not in warm.stderr
