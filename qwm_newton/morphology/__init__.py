"""Physical Morphology Encoder (PME): robot stage -> raw morphology features -> normalised mu.

The paper's map ``Phi`` (description -> ``mu_raw``) is :func:`compute_mu_raw` (:mod:`.features`, which also
defines every feature); its min-max normalisation ``Psi`` (``mu_raw`` -> ``mu`` in [-1, 1]) is
:class:`MorphologyNormalizer` (:mod:`.normalizer`); the per-feature leave-one-out z-scores of the
"Morphological Diversity Analysis" are :func:`leave_one_out_zscores` (:mod:`.loo`).
"""

from qwm_newton.morphology.features import (
    CONTINUOUS_FEATURES,
    FEATURE_NAMES,
    FEATURE_UNITS,
    FEATURES,
    FeatureSpec,
    MorphologyFeatures,
    compute_mu_raw,
    knee_config_flag,
    knee_directions,
)
from qwm_newton.morphology.loo import LooResult, LooSummary, leave_one_out_zscores
from qwm_newton.morphology.normalizer import MorphologyNormalizer, cohort_features, default_cohort_normalizer

__all__ = [
    "CONTINUOUS_FEATURES",
    "FEATURES",
    "FEATURE_NAMES",
    "FEATURE_UNITS",
    "FeatureSpec",
    "LooResult",
    "LooSummary",
    "MorphologyFeatures",
    "MorphologyNormalizer",
    "cohort_features",
    "compute_mu_raw",
    "default_cohort_normalizer",
    "knee_config_flag",
    "knee_directions",
    "leave_one_out_zscores",
]
