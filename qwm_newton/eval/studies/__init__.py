"""The paper's studies as functions that run on any checkpoint and write JSON, a Markdown table and figures
into an output folder (``qwm study ...``). Light: each study imports torch, the simulator and matplotlib on use.

* :mod:`qwm_newton.eval.studies.mu_perturbation`: multiplicative noise on the morphology vector the policy is
  shown, the robot itself unchanged (the paper's robustness to mu errors).
"""
