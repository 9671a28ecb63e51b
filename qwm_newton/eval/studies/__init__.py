"""The paper's studies as functions that run on any checkpoint and write JSON, a Markdown table and figures
into an output folder (``qwm study ...``). Light: each study imports torch, the simulator and matplotlib on use.

* :mod:`qwm_newton.eval.studies.mu_perturbation`: multiplicative noise on the morphology vector the policy is
  shown, the robot itself unchanged (the paper's robustness to mu errors).
* :mod:`qwm_newton.eval.studies.zero_shot`: several checkpoints on held-out robots over seeds, reward as a
  percentage of a specialist's (the paper's zero-shot table).
* :mod:`qwm_newton.eval.studies.latents`: PCA, t-SNE, silhouette by robot and between-robot variance fraction
  of the world model's posterior (h, z) on every robot (the paper's latent analysis; needs ``qwm-newton[analysis]``).
"""
