"""Signal fraction of policy-gradient estimates at a training batch size (issue #20's measurement).

At frozen parameters theta, each of B independent batches of n trajectories gives one
estimate g_b of grad J per estimator (all estimators on the same batches, so their
differences are paired). The *signal fraction* of an estimator is

    |E g|^2 / E |g|^2 = |E g|^2 / (|E g|^2 + tr Cov g),

the share of an estimate's squared length that points along its expectation: 1 for a
noiseless estimate, near 0 when noise dominates. It is invariant to the estimate's scale (the
batch mean baseline's estimate is (1 - 1/n) grad J in expectation, the leave-one-out one's
grad J: the same signal fraction), so estimators with different scales compare fairly. The
chapter's claim for the optimal baseline b_i (8.3.1, example 2) is a smaller tr Cov at the
same expectation, i.e. a larger signal fraction.

Estimated without bias by :func:`signal_fraction`: the numerator from the pairs b != b'
(sum_{b != b'} <g_b, g_b'> / (B (B - 1)), unbiased for |E g|^2 since the batches are
independent), the denominator from the mean squared norm. Confidence intervals by the
jackknife over batches (:func:`signal_fraction_interval`), also for the paired ratio of two
estimators' signal fractions (:func:`signal_ratio_interval`), which is much tighter than
either estimator's own interval when they share most of their noise.

Estimators with a ``"running"`` baseline read earlier batches (:class:`pg_ext.core.score.BaselineHistory`);
at frozen parameters the earlier batches are independent draws, so this measures what the
baseline's history buys without the drift of training. :func:`estimator_rows` feeds the
batches in order and drops the first ``warmup`` batches of every estimator alike.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from pg_ext.core.score import BaselineHistory, TrajectoryBatch, policy_gradient

__all__ = [
    "SIGNAL_ESTIMATORS",
    "SignalRow",
    "estimator_rows",
    "signal_fraction",
    "signal_fraction_interval",
    "signal_ratio_interval",
    "signal_rows",
]

# name -> policy_gradient's baseline options (reward-to-go, the suite's PG form)
SIGNAL_ESTIMATORS: dict[str, dict] = {
    "mean (batch)": {"baseline": "mean", "mean_estimate": "batch"},
    "mean (running)": {"baseline": "mean", "mean_estimate": "running"},
    "optimal (batch)": {"baseline": "optimal", "optimal_estimate": "batch"},
    "optimal (leave-one-out)": {"baseline": "optimal", "optimal_estimate": "leave_one_out"},
    "optimal (running)": {"baseline": "optimal", "optimal_estimate": "running"},
}


def _rows(G) -> np.ndarray:
    G = np.asarray(G, np.float64)
    if G.ndim != 2 or G.shape[0] < 3:
        raise ValueError(f"estimates must have shape (B, p) with B >= 3 batches; got {G.shape}")
    return G


def signal_fraction(G) -> float:
    """|E g|^2 / E|g|^2 from ``G`` ``(B, p)``, one row per independent batch; unbiased numerator (pairs b != b')."""
    G = _rows(G)
    B = len(G)
    total = G.sum(0)
    squares = float((G * G).sum())
    if squares == 0:
        raise ValueError("every estimate is zero: the signal fraction is undefined")
    return float((total @ total - squares) / (B * (B - 1)) / (squares / B))


def _jackknife(stat: Callable[..., float], *arrays: np.ndarray) -> tuple[float, float]:
    """``stat(*arrays)`` and the half-width of its 95% jackknife interval (rows left out one at a time)."""
    value = stat(*arrays)
    B = len(arrays[0])
    loo = np.array([stat(*(np.delete(a, i, 0) for a in arrays)) for i in range(B)])
    se = float(np.sqrt((B - 1) / B * ((loo - loo.mean()) ** 2).sum()))
    return value, 1.96 * se


def signal_fraction_interval(G) -> tuple[float, float]:
    """The signal fraction and the half-width of its 95% jackknife interval."""
    return _jackknife(signal_fraction, _rows(G))


def signal_ratio_interval(G, G_reference) -> tuple[float, float]:
    """signal_fraction(G) / signal_fraction(G_reference) on the same batches, and its 95% jackknife half-width."""
    G, R = _rows(G), _rows(G_reference)
    if len(G) != len(R):
        raise ValueError(f"paired estimates need the same batches; got {len(G)} and {len(R)} rows")
    return _jackknife(lambda a, b: signal_fraction(a) / signal_fraction(b), G, R)


def estimator_rows(batches: Iterable[TrajectoryBatch], log_prob_fn, params, *, gamma: float,
                   state_discount: bool = False, estimators: Mapping[str, dict] = SIGNAL_ESTIMATORS,
                   history_decay: float = 0.9, warmup: int = 10) -> dict[str, np.ndarray]:
    """Each estimator's reward-to-go estimate (8.11) on each batch, at the given parameters: name -> ``(B, p)``.

    Batches are taken in order; a ``"running"`` estimator carries its
    :class:`~pg_ext.core.score.BaselineHistory` from batch to batch (``history_decay``).
    The first ``warmup`` batches are dropped from every estimator (a running baseline has
    no or little history there).
    """
    histories: dict[str, BaselineHistory | None] = dict.fromkeys(estimators)
    rows: dict[str, list[np.ndarray]] = {name: [] for name in estimators}
    for index, batch in enumerate(batches):
        for name, options in estimators.items():
            pg = policy_gradient(log_prob_fn, params, batch, form="reward_to_go", gamma=gamma,
                                 state_discount=state_discount, history=histories[name],
                                 history_decay=history_decay, **options)
            histories[name] = pg.history
            if index >= warmup:
                rows[name].append(pg.grad.detach().double().numpy())
    return {name: np.stack(r) if r else np.zeros((0, 0)) for name, r in rows.items()}


@dataclass(frozen=True)
class SignalRow:
    """One estimator's signal fraction with its 95% half-width, and its paired ratio to the reference's."""

    estimator: str
    fraction: float
    fraction_ci: float
    ratio: float
    ratio_ci: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def signal_rows(estimates: Mapping[str, np.ndarray], reference: str = "mean (batch)") -> list[SignalRow]:
    """:class:`SignalRow` per estimator of :func:`estimator_rows`' output, ratios to ``reference``."""
    if reference not in estimates:
        raise ValueError(f"the reference estimator {reference!r} is not among {sorted(estimates)}")
    out = []
    for name, G in estimates.items():
        f, f_ci = signal_fraction_interval(G)
        r, r_ci = signal_ratio_interval(G, estimates[reference])
        out.append(SignalRow(name, f, f_ci, r, r_ci))
    return out
