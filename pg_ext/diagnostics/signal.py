"""Signal fraction of policy-gradient estimates at a training batch size (issue #20's measurement).

At frozen parameters theta, each of B independent batches of n trajectories gives one
estimate g_b of grad J per estimator (all estimators on the same batches, so their
differences are paired). The *signal fraction* of an estimator is

    ``||E g||^2 / E ||g||^2 = ||E g||^2 / (||E g||^2 + tr Cov g)``,

the share of an estimate's squared length that points along its expectation: 1 for a
noiseless estimate, near 0 when noise dominates. It is invariant to the estimate's scale (the
batch mean baseline's estimate is (1 - 1/n) grad J in expectation, the leave-one-out one's
grad J: the same signal fraction), so estimators with different scales compare fairly. The
chapter's claim for the optimal baseline b_i (8.3.1, example 2) is a smaller tr Cov at the
same expectation, i.e. a larger signal fraction.

Estimated without bias by :func:`signal_fraction`: the numerator from the pairs b != b'
(sum_{b != b'} <g_b, g_b'> / (B (B - 1)), unbiased for ``||E g||^2`` since the batches are
independent; with a running baseline the rows are a martingale-difference sequence and it
stays unbiased), the denominator from the mean squared norm. Confidence intervals by the
jackknife over blocks of consecutive batches (a running baseline correlates its rows over
about 1 / (1 - decay) batches) (:func:`signal_fraction_interval`), also for the paired ratio of two
estimators' signal fractions (:func:`signal_ratio_interval`), which is much tighter than
either estimator's own interval when they share most of their noise.

Estimators with a ``"running"`` baseline read earlier batches (:class:`pg_ext.core.score.BaselineHistory`);
at frozen parameters the earlier batches are independent draws, so this measures what the
baseline's history buys without the drift of training. :func:`estimator_rows` feeds the
batches in order and drops the first ``warmup`` batches of every estimator alike.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from pg_ext.core.configs import PG_DEFAULTS
from pg_ext.core.score import BaselineHistory, TrajectoryBatch, per_step_optimal_gradient, policy_gradient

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
    # b_i on top of the per-step mean estimated alike (core's optimal_offset="mean", PG's baseline="optimal")
    "optimal (batch)": {"baseline": "optimal", "optimal_estimate": "batch"},
    "optimal (running)": {"baseline": "optimal", "optimal_estimate": "running"},
    # the plain per-parameter constant of example 2, no per-step offset (PG's "optimal" until issue #20's
    # change; the leave-one-out estimate always keeps it)
    "constant b_i (leave-one-out)": {"baseline": "optimal", "optimal_estimate": "leave_one_out"},
    "constant b_i (batch)": {"baseline": "optimal", "optimal_estimate": "batch", "optimal_offset": "none"},
    "constant b_i (running)": {"baseline": "optimal", "optimal_estimate": "running", "optimal_offset": "none"},
    # example 2 term by term: b_ik = E[psi_ik^2 w_k] / E[psi_ik^2] per parameter i and step k, the
    # per-step mean a special case (b_ik = b_k); diagnostics only (core's :func:`~pg_ext.core.score.per_step_optimal_gradient`)
    "optimal per step (running)": {"per_step_optimal": True},
}


def _rows(G) -> np.ndarray:
    G = np.asarray(G, np.float64)
    if G.ndim != 2 or G.shape[0] < 3:
        raise ValueError(f"estimates must have shape (B, p) with B >= 3 batches; got {G.shape}")
    return G


def _fraction_of_sums(total: np.ndarray, squares: float, B: int) -> float:
    """The signal fraction from the rows' sum, their summed squared norms and their count."""
    if squares == 0:
        raise ValueError("every estimate is zero: the signal fraction is undefined")
    return float((total @ total - squares) / (B * (B - 1)) / (squares / B))


def signal_fraction(G) -> float:
    """``||E g||^2 / E ||g||^2`` from ``G`` ``(B, p)``, one row per independent batch; unbiased numerator (pairs b != b')."""
    G = _rows(G)
    return _fraction_of_sums(G.sum(0), float((G * G).sum()), len(G))


def _block_fractions(G: np.ndarray, block: int) -> tuple[float, np.ndarray]:
    """The signal fraction of all rows and of all rows but each contiguous block of ``block`` rows."""
    B = len(G)
    total, row_squares = G.sum(0), (G * G).sum(1)
    starts = range(0, B - B % block if B % block else B, block)
    loo = []
    for a in starts:
        part = G[a:a + block]
        loo.append(_fraction_of_sums(total - part.sum(0), float(row_squares.sum() - row_squares[a:a + block].sum()),
                                     B - len(part)))
    return _fraction_of_sums(total, float(row_squares.sum()), B), np.array(loo)


def _half_width(leave_out: np.ndarray) -> float:
    g = len(leave_out)
    return 1.96 * float(np.sqrt((g - 1) / g * ((leave_out - leave_out.mean()) ** 2).sum()))


def _check_block(B: int, block: int) -> None:
    if not 1 <= block <= B // 3:
        raise ValueError(f"the jackknife needs at least 3 blocks: block must be in [1, {B // 3}] for {B} rows; "
                         f"got {block}")


def signal_fraction_interval(G, block: int = 1) -> tuple[float, float]:
    """The signal fraction and the half-width of its 95% jackknife interval, leaving out ``block``
    consecutive rows at a time (a running baseline's rows are correlated over about
    1 / (1 - decay) batches: leave out blocks at least that long)."""
    G = _rows(G)
    _check_block(len(G), block)
    value, loo = _block_fractions(G, block)
    return value, _half_width(loo)


def signal_ratio_interval(G, G_reference, block: int = 1) -> tuple[float, float]:
    """signal_fraction(G) / signal_fraction(G_reference) on the same batches, and its 95% block-jackknife
    half-width. ``ValueError`` if the reference's fraction is not positive (the ratio means nothing)."""
    G, R = _rows(G), _rows(G_reference)
    if len(G) != len(R):
        raise ValueError(f"paired estimates need the same batches; got {len(G)} and {len(R)} rows")
    _check_block(len(G), block)
    (g, g_loo), (r, r_loo) = _block_fractions(G, block), _block_fractions(R, block)
    if r <= 0 or (r_loo <= 0).any():
        raise ValueError(f"the reference's signal fraction is not positive ({r:.3g}): too few batches for a ratio")
    return g / r, _half_width(g_loo / r_loo)


def estimator_rows(batches: Iterable[TrajectoryBatch], log_prob_fn, params, *, gamma: float,
                   state_discount: bool = False, estimators: Mapping[str, dict] = SIGNAL_ESTIMATORS,
                   history_decay: float = PG_DEFAULTS.baseline_decay, warmup: int = 10) -> dict[str, np.ndarray]:
    """Each estimator's reward-to-go estimate (8.11) on each batch, at the given parameters: name -> ``(B, p)``.

    Batches are taken in order; a ``"running"`` estimator carries its
    :class:`~pg_ext.core.score.BaselineHistory` from batch to batch (``history_decay``).
    The first ``warmup`` batches are dropped from every estimator (a running baseline has
    no or little history there).
    """
    histories: dict[str, BaselineHistory | None] = dict.fromkeys(estimators)
    rows: dict[str, list[np.ndarray]] = {name: [] for name in estimators}
    common = dict(form="reward_to_go", gamma=gamma, state_discount=state_discount, history_decay=history_decay)
    for index, batch in enumerate(batches):
        for name, options in estimators.items():
            options = dict(options)
            if options.pop("per_step_optimal", False):
                g, histories[name] = per_step_optimal_gradient(log_prob_fn, params, batch, history=histories[name],
                                                               decay=history_decay, gamma=gamma,
                                                               state_discount=state_discount)
                if index >= warmup:
                    rows[name].append(g.detach().double().cpu().numpy())
                continue
            pg = policy_gradient(log_prob_fn, params, batch, history=histories[name], **common, **options)
            histories[name] = pg.history
            if index >= warmup:
                rows[name].append(pg.grad.detach().double().cpu().numpy())
    return {name: np.stack(r) if r else np.zeros((0, 0)) for name, r in rows.items()}


@dataclass(frozen=True)
class SignalRow:
    """One estimator's signal fraction with its 95% half-width, and its paired ratio to the reference's."""

    estimator: str
    fraction: float
    fraction_ci: float
    # None where the reference's fraction is not positive (no signal to compare with)
    ratio: float | None
    ratio_ci: float | None


def signal_rows(estimates: Mapping[str, np.ndarray], reference: str = "mean (batch)", block: int = 1) -> list[SignalRow]:
    """:class:`SignalRow` per estimator of :func:`estimator_rows`' output, ratios to ``reference``,
    intervals from the jackknife over blocks of ``block`` batches; the ratios are None where the
    reference's signal fraction (or one of its leave-a-block-out values) is not positive."""
    if reference not in estimates:
        raise ValueError(f"the reference estimator {reference!r} is not among {sorted(estimates)}")
    out = []
    for name, G in estimates.items():
        f, f_ci = signal_fraction_interval(G, block)
        try:
            r, r_ci = signal_ratio_interval(G, estimates[reference], block)
        except ValueError as err:
            if "not positive" not in str(err):
                raise
            r = r_ci = None
        out.append(SignalRow(name, f, f_ci, r, r_ci))
    return out
