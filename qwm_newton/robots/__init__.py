"""Robots: the joint template, reading and authoring OpenUSD stages, spatial algebra, the robot registry
(one typed profile per robot id) and the cohort's shipped stages (``qwm_newton/robots/usd_assets/``)."""
