"""Import Warp (and Newton) quietly, once, for the whole package."""

from __future__ import annotations

MISSING_DRIVER = "Could not find or load the NVIDIA CUDA driver"
"""Warp's start-up line on a machine without a CUDA driver. It is dropped: such a machine runs on the CPU,
and a CUDA device asked for there is refused first by :func:`~qwm_newton.devices.resolve_device`."""


def import_warp():
    """Return the ``warp`` module with its start-up banner (and the missing-driver line) silenced."""
    import warp as wp

    wp.config.quiet = True  # older Warp
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING  # Warp 1.19+: no start-up banner
    _init_without_driver_warning(wp)
    _announce_first_compile(wp)
    return wp


def _announce_first_compile(wp) -> None:
    """Say once, on stderr, when Warp's kernel cache holds no compiled module yet: the scene's kernels then
    compile for a minute or two (3 min cold on two CPU cores, against 30 s warm), and later runs reuse them."""
    import sys
    from pathlib import Path

    cache = Path(str(wp.config.kernel_cache_dir or ""))
    if not cache.name or getattr(_announce_first_compile, "done", False):
        return
    _announce_first_compile.done = True
    if not cache.is_dir() or not any(cache.glob("*/*.meta")):
        sys.stderr.write(
            f"note: compiling Warp kernels on this first run (a few minutes); later runs reuse them from {cache}\n"
        )


def _init_without_driver_warning(wp) -> None:
    """``wp.init()`` with the native library's stderr captured; everything but :data:`MISSING_DRIVER` is passed on."""
    import os
    import sys
    import tempfile

    from warp._src import context

    if getattr(context, "runtime", None) is not None:
        return
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no usable stderr: nothing to silence
        wp.init()
        return
    with tempfile.TemporaryFile() as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        text = captured.read().decode(errors="replace")
    for line in text.splitlines(keepends=True):
        if MISSING_DRIVER not in line:
            sys.stderr.write(line)


def import_newton():
    """Return the ``newton`` module, Warp initialised quietly first."""
    import_warp()
    import newton

    return newton
