"""Simulation: the heterogeneous Newton scene, the locomotion env (the ``VecEnv`` contract), the reward
configuration, the observation layout and the Warp kernels they launch (``qwm_newton/sim/kernels/``)."""
