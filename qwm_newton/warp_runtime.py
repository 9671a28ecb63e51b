"""Import Warp (and Newton) quietly, once, for the whole package."""

from __future__ import annotations


def import_warp():
    """Return the ``warp`` module with its start-up banner silenced."""
    import warp as wp

    wp.config.quiet = True  # older Warp
    if hasattr(wp, "LOG_WARNING"):
        wp.config.log_level = wp.LOG_WARNING  # Warp 1.19+: no start-up banner
    return wp


def import_newton():
    """Return the ``newton`` module, Warp initialised quietly first."""
    import_warp()
    import newton

    return newton
