"""The paper's studies as functions that run on any checkpoint and write JSON, a Markdown table and figures
into an output folder (``qwm study ...``). Light: each study imports torch, the simulator and matplotlib on use.

* :mod:`qwm_newton.eval.studies.mu_perturbation`: multiplicative noise on the morphology vector the policy is
  shown, the robot itself unchanged (the paper's robustness to mu errors).
* :mod:`qwm_newton.eval.studies.zero_shot`: several checkpoints on held-out robots over seeds, reward as a
  percentage of a specialist's (the paper's zero-shot table).
* :mod:`qwm_newton.eval.studies.latents`: PCA, t-SNE, silhouette by robot and between-robot variance fraction
  of the world model's posterior (h, z) on every robot (the paper's latent analysis; needs ``qwm-newton[analysis]``).
* :mod:`qwm_newton.eval.studies.open_loop`: the world model's open-loop prediction (``qwm open-loop``'s protocol):
  predicted vs true trajectories of a few channels and NMSE against horizon per robot (the paper's open-loop figures).
* :mod:`qwm_newton.eval.studies.unmodeled_dynamics`: torque attenuation and trunk payload on the true robot with mu
  nominal: closed-loop episode length, and the world model's open-loop NMSE beside the Analytical-mu predictor's
  (:mod:`qwm_newton.eval.analytical_mu`, the nominal robot simulated from the true state; the paper's crossover table).
"""
