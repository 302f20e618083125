"""Policy checkpoints to take gradients at: a linear policy part-way through ARS training."""

from __future__ import annotations

import numpy as np

from pg_ext.core.population import InProcessEvaluator, make_linear_head
from pg_ext.core.searchers import LSRSConfig, LSRSSearcher
from pg_ext.envs import make_gym_env

__all__ = ["ars_checkpoint"]


def ars_checkpoint(task_id: str, iterations: int = 30, *, n_directions: int = 1, n_top: int | None = 1,
                   noise_std: float = 0.01, step_size: float = 0.02, episodes_per_candidate: int = 1,
                   n_envs: int = 2, seed: int = 0) -> tuple[np.ndarray, list[dict[str, float]]]:
    """A linear gain K (flat, row-major, u = K x) after ``iterations`` of ARS V1-t (no observation
    normalisation, so K acts on raw observations and a linear-Gaussian policy can reuse it).

    Runs :class:`~pg_ext.core.searchers.LSRSSearcher` (ARS step) from K = 0 with an
    :class:`~pg_ext.core.population.InProcessEvaluator`; the defaults are rl-zoo's Swimmer
    settings (1 direction, top 1, noise 0.01, step 0.02). Returns ``(theta, log)``, ``log``
    one dict per iteration (``return_mean``, ``return_max``, ``step_norm``, ``theta_norm``,
    ``timesteps``).
    """
    envs = [make_gym_env(task_id) for _ in range(n_envs)]
    head = make_linear_head(envs[0].observation_space, envs[0].action_space)
    evaluator = InProcessEvaluator(envs, head, task_id)
    config = LSRSConfig(n_directions=n_directions, n_top=n_top, noise_std=noise_std, step_size=step_size,
                        normalize_observations=False, episodes_per_candidate=episodes_per_candidate)
    searcher = LSRSSearcher(np.zeros(head.n_params), head.obs_dim, config, seed=seed)
    log = []
    try:
        for _ in range(iterations):
            population, seeds = searcher.ask()
            result = evaluator.evaluate(population, episodes_per_candidate, seeds, normalizer=searcher.normalizer())
            info = searcher.tell(result)
            info["timesteps"] = int(result.timesteps)
            log.append(info)
    finally:
        evaluator.close()
    return searcher.theta.copy(), log
