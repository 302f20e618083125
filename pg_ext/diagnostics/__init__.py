"""Gradient-quality diagnostics: how close each gradient estimator gets to the true gradient.

The measurements of arXiv 1811.02553 ("Are Deep Policy Gradient Algorithms Truly Policy
Gradient Algorithms?") for the chapter's estimators, at equal cost in env steps:

>>> from pg_ext.diagnostics import estimate_gradients, format_quality_table, gradient_quality
>>> from pg_ext.envs import DEAN
>>> K = 0.5 * DEAN.optimal_gain()
>>> G = estimate_gradients("pg-optimal", "lqr/dean", K, n_samples=3600, repeats=10)  # (10, 9)
>>> q = gradient_quality("lqr/dean", K, sample_counts=[1800, 7200], repeats=10)  # doctest: +SKIP
>>> print(format_quality_table(q))  # doctest: +SKIP

``python -m benchmarks.gradients`` runs it on ``lqr/dean`` and on a MuJoCo task at a
checkpoint of ARS (:func:`ars_checkpoint`). See :mod:`pg_ext.diagnostics.estimators` for the
methods, the target and the common random numbers, and :mod:`pg_ext.diagnostics.rollouts`
for the simulators.
"""

from . import gradients
from .checkpoints import ars_checkpoint
from .gradients import *  # noqa: F403 - the gradient-quality API, listed once in gradients.__all__
from .rollouts import GymSimulator, LQRSimulator, exact_lqr_values, time_to_go_features

__all__ = [  # gradients.__all__ plus what this package adds
    *gradients.__all__,
    "GymSimulator",
    "LQRSimulator",
    "ars_checkpoint",
    "exact_lqr_values",
    "time_to_go_features",
]
