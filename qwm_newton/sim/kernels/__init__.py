"""Warp kernels for rewards, observations and domain randomisation (installed as ``qwm_newton.sim.kernels``)."""
