"""Running observation statistics: mean and variance, mergeable across workers.

ARS V2 (Mania, Guy & Recht 2018, arXiv:1803.07055) feeds its linear policy the states
(x - mu) / sigma, with mu and sigma the mean and std of *all* states visited so far
during training. Each worker accumulates the states of its own rollouts in a
:class:`RunningObservationStats`; at the end of an iteration the learner merges them
(:meth:`RunningObservationStats.merge`, the parallel-variance formula of Chan, Golub &
LeVeque 1979), and the next iteration's policies use the merged, frozen statistics.
Merging is exact: stats of a split batch merged equal the stats of the whole batch.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np


def merge_moments(
    count_a: int, mean_a: np.ndarray, var_a: np.ndarray, count_b: int, mean_b: np.ndarray, var_b: np.ndarray
) -> tuple[int, np.ndarray, np.ndarray]:
    """Count, mean and (population, ddof = 0) variance of the union of two samples (Chan et al. 1979).

    With n = n_a + n_b and delta = mean_b - mean_a:
    mean = mean_a + delta n_b / n and M2 = M2_a + M2_b + delta^2 n_a n_b / n, where
    M2 = n var is the sum of squared deviations. Welford's one-observation update is the
    case n_b = 1, var_b = 0. A side with count 0 contributes nothing, whatever its
    mean and var hold.
    """
    count_a, count_b = int(count_a), int(count_b)
    if count_a < 0 or count_b < 0:
        raise ValueError(f"counts must be >= 0; got {count_a} and {count_b}")
    mean_a, var_a = np.asarray(mean_a, dtype=np.float64), np.asarray(var_a, dtype=np.float64)
    mean_b, var_b = np.asarray(mean_b, dtype=np.float64), np.asarray(var_b, dtype=np.float64)
    count = count_a + count_b
    if count == 0:
        return 0, mean_a.copy(), var_a.copy()
    if count_a == 0:
        return count, mean_b.copy(), var_b.copy()
    if count_b == 0:
        return count, mean_a.copy(), var_a.copy()
    delta = mean_b - mean_a
    mean = mean_a + delta * (count_b / count)
    m2 = var_a * count_a + var_b * count_b + delta**2 * (count_a * count_b / count)
    return count, mean, m2 / count


class RunningObservationStats:
    """Running mean and variance of observations of a fixed shape, with a count.

    :param shape: the shape of one observation, e.g. ``(obs_dim,)``.
    :param std_floor: :attr:`std` is ``max(sqrt(var), std_floor)``, so a coordinate
        that never varied (var = 0) does not divide by zero.

    Before any update the statistics are mean 0, var 1 (count 0), so :meth:`normalize`
    is the identity; a count-0 object contributes nothing to a merge.
    """

    def __init__(self, shape: int | tuple[int, ...], std_floor: float = 1e-8):
        self.shape = (int(shape),) if np.isscalar(shape) else tuple(int(s) for s in shape)
        std_floor = float(std_floor)
        if not (std_floor > 0 and np.isfinite(std_floor)):
            raise ValueError(f"std_floor must be positive and finite; got {std_floor}")
        self.std_floor = std_floor
        self.count = 0
        self.mean = np.zeros(self.shape)
        self.var = np.ones(self.shape)

    @property
    def std(self) -> np.ndarray:
        """Per-coordinate std, floored at ``std_floor``."""
        return np.maximum(np.sqrt(self.var), self.std_floor)

    def _as_batch(self, observations) -> np.ndarray:
        obs = np.asarray(observations, dtype=np.float64)
        if obs.shape == self.shape:
            obs = obs[None]  # one observation
        if obs.shape[1:] != self.shape:
            raise ValueError(
                f"observations must have shape (n, {', '.join(map(str, self.shape))}) or {self.shape}; "
                f"got {obs.shape}"
            )
        bad = np.flatnonzero(~np.isfinite(obs).reshape(obs.shape[0], -1).all(axis=1))
        if bad.size:
            raise ValueError(f"observations must be finite; observation {int(bad[0])} of the batch is not")
        return obs

    def update(self, observations) -> RunningObservationStats:
        """Add a batch ``(n, *shape)`` (or one observation ``shape``) to the statistics, in place.

        The batch's own mean and variance are computed in two passes and merged with
        :func:`merge_moments`, which is exact and stable for any batch size. Returns self.
        """
        obs = self._as_batch(observations)
        if obs.shape[0] == 0:
            return self
        self.count, self.mean, self.var = merge_moments(
            self.count, self.mean, self.var, obs.shape[0], obs.mean(axis=0), obs.var(axis=0)
        )
        return self

    def merge(self, other: RunningObservationStats) -> RunningObservationStats:
        """The statistics of both samples together, as a new object (neither input changes)."""
        if not isinstance(other, RunningObservationStats):
            raise ValueError(f"can only merge RunningObservationStats; got {type(other).__name__}")
        if other.shape != self.shape:
            raise ValueError(f"cannot merge statistics of shape {self.shape} and {other.shape}")
        merged = RunningObservationStats(self.shape, self.std_floor)
        merged.count, merged.mean, merged.var = merge_moments(
            self.count, self.mean, self.var, other.count, other.mean, other.var
        )
        return merged

    def normalize(self, observations: Any, clip: float | None = None):
        """(obs - mean) / std, optionally clipped to [-clip, clip]; numpy (float64) or torch (its dtype).

        ``observations`` has shape ``(..., *shape)``. The statistics are not updated.
        """
        if clip is not None and not float(clip) > 0:
            raise ValueError(f"clip must be positive or None; got {clip}")
        # Tensors exist only once torch is imported; looking it up keeps numpy workers torch-free.
        torch = sys.modules.get("torch")
        is_tensor = torch is not None and isinstance(observations, torch.Tensor)
        obs = observations if is_tensor else np.asarray(observations, dtype=np.float64)
        n = len(self.shape)
        if obs.ndim < n or tuple(obs.shape[obs.ndim - n :]) != self.shape:
            raise ValueError(f"observations must end with shape {self.shape}; got {tuple(obs.shape)}")
        if is_tensor:
            mean = torch.as_tensor(self.mean, dtype=obs.dtype, device=obs.device)
            std = torch.as_tensor(self.std, dtype=obs.dtype, device=obs.device)
            out = (obs - mean) / std
            return out if clip is None else out.clamp(-float(clip), float(clip))
        out = (obs - self.mean) / self.std
        return out if clip is None else np.clip(out, -float(clip), float(clip))

    def state_dict(self) -> dict[str, np.ndarray]:
        """The statistics as plain numpy arrays (copies): count, mean, var, std_floor."""
        return {
            "count": np.asarray(self.count, dtype=np.int64),
            "mean": self.mean.copy(),
            "var": self.var.copy(),
            "std_floor": np.asarray(self.std_floor, dtype=np.float64),
        }

    def load_state_dict(self, state: dict[str, Any]) -> RunningObservationStats:
        """Restore statistics written by :meth:`state_dict` (shapes must match). Returns self."""
        missing = {"count", "mean", "var"} - set(state)
        if missing:
            raise ValueError(f"state is missing {sorted(missing)}")
        mean = np.asarray(state["mean"], dtype=np.float64)
        var = np.asarray(state["var"], dtype=np.float64)
        if mean.shape != self.shape or var.shape != self.shape:
            raise ValueError(f"state mean/var must have shape {self.shape}; got {mean.shape} and {var.shape}")
        count = int(np.asarray(state["count"]))
        if count < 0 or np.any(var < 0):
            raise ValueError("state has a negative count or variance")
        self.count, self.mean, self.var = count, mean.copy(), var.copy()
        if "std_floor" in state:
            self.std_floor = float(np.asarray(state["std_floor"]))
        return self

    def __repr__(self) -> str:
        return f"RunningObservationStats(shape={self.shape}, count={self.count})"
