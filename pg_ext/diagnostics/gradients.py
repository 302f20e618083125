"""Gradient quality: how close each of the chapter's gradient estimators gets to the true gradient.

The names of the diagnostics, under one import path; the code lives in modules of one
concern each: :mod:`pg_ext.diagnostics.estimators` (the settings and the estimators, with
the methods, the target and the common random numbers described),
:mod:`pg_ext.diagnostics.truth` (the true gradient), :mod:`pg_ext.diagnostics.statistics`
(cosines, variance, bias, the sweep) and :mod:`pg_ext.diagnostics.report` (table and plot).
"""

from .estimators import (
    METHODS,
    SCORE_METHODS,
    SEARCH_METHODS,
    UNBIASED_METHODS,
    GradientSetting,
    estimate_gradients,
    estimate_gradients_paired,
    gradient_setting,
    min_samples,
)
from .report import format_quality_table, plot_gradient_quality
from .statistics import (
    GradientQuality,
    QualityRow,
    cosine_similarity,
    cosine_to,
    gradient_quality,
    pairwise_cosine,
    quality_row,
)
from .truth import TrueGradient, true_gradient

__all__ = [
    "METHODS",
    "SCORE_METHODS",
    "SEARCH_METHODS",
    "UNBIASED_METHODS",
    "GradientQuality",
    "GradientSetting",
    "QualityRow",
    "TrueGradient",
    "cosine_similarity",
    "cosine_to",
    "estimate_gradients",
    "estimate_gradients_paired",
    "format_quality_table",
    "gradient_quality",
    "gradient_setting",
    "min_samples",
    "pairwise_cosine",
    "plot_gradient_quality",
    "quality_row",
    "true_gradient",
]
