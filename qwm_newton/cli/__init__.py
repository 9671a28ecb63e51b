"""The ``qwm`` command-line interface (installed as ``qwm_newton.cli``)."""
