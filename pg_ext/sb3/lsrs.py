"""Least-squares random search (LSRS) as a Stable-Baselines3 algorithm."""

from __future__ import annotations

from typing import Any, ClassVar
from collections.abc import Callable

import gymnasium as gym
import torch as th
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from pg_ext.core.population import PopulationResult
from pg_ext.core.searchers import LSRSConfig, LSRSSearcher

from ._population_glue import PopulationAlgorithm
from .policies import SearchPolicy

class LSRS(PopulationAlgorithm):
    """
    Least-squares random search: the chapter's section 8.2, the gradient of (8.6), with the
    refinements of Augmented Random Search (Mania, Guy & Recht 2018, https://arxiv.org/abs/1803.07055).

    Each iteration rolls out theta perturbed along ``n_directions`` Gaussian directions
    (antithetic pairs theta +/- sigma delta by default) and steps along the gradient
    estimated from the returns: ARS's update (top ``n_top`` directions, divided by the
    std of their returns) or the least-squares solution of (8.6). ``directions="coordinate"``
    gives the chapter's central finite differences instead. The math is
    :class:`pg_ext.core.searchers.LSRSSearcher`'s; this class runs its populations on
    SB3 envs (see :mod:`pg_ext.sb3._population_glue` for which evaluation path is used
    when) and speaks SB3: callbacks, logger, ``save``/``load``.

    With ``LinearPolicy`` and ``normalize_observations=False``, theta is the gain matrix
    ``W.ravel()`` of u = W x.

    The method's hyperparameters (``n_directions`` to ``reward_offset``, and ``zero_policy``)
    and their defaults are :class:`pg_ext.core.searchers.LSRSConfig`'s, checked there; the
    TorchRL class :class:`pg_ext.torchrl.LSRS` takes the same ones with the same defaults,
    so with the same seed both give the same parameters after every iteration.

    :param policy: the policy: ``"LinearPolicy"``, ``"MlpPolicy"`` or a
        :class:`pg_ext.sb3.policies.SearchPolicy` subclass
    :param env: the env to learn on: a VecEnv, a gymnasium env, or a pg_ext task id
        (``"lqr/dean"``) or gymnasium id, built in this process (and in each worker when
        ``n_workers > 1``)
    :param n_directions: perturbation directions per iteration (ARS's ``n_delta``); the
        population is ``2 n_directions`` with antithetic pairs
    :param n_top: directions kept for the update, the best by max(J+, J-) (ARS's ``b``);
        None keeps all
    :param noise_std: perturbation scale sigma (ARS's ``delta_std``), a float or a
        schedule of the progress remaining (1 -> 0)
    :param step_size: step size alpha (ARS's ``learning_rate``), a float or a schedule
    :param antithetic: evaluate theta +/- sigma delta; False is one-sided (8.6) with
        J(theta) rolled out too (needs ``update="least_squares"``)
    :param directions: ``"gaussian"`` or ``"coordinate"`` (central differences along each
        parameter, 2 p candidates; ``n_directions`` is then ignored)
    :param update: ``"ars"`` (theta += alpha / (b sigma_R) sum (J+ - J-) delta) or
        ``"least_squares"`` (theta += alpha g, g solving (8.6))
    :param scale_by_return_std: divide the step by the std of the returns used (ARS)
    :param common_random_numbers: roll theta + xi and theta - xi out under the same env
        seed (seeded paths only; a VecEnv cannot be seeded per episode)
    :param episodes_per_candidate: episodes averaged per candidate (ARS's ``n_eval_episodes``)
    :param normalize_observations: ARS V2's state normalisation: the policy sees
        (x - mu) / sigma with the statistics of all states seen before the iteration;
        they are part of the policy and saved with it
    :param reward_offset: added to every reward in the search objective (ARS's
        ``alive_bonus_offset``, e.g. -1 on Hopper); logged episode returns stay raw
    :param n_workers: 0 or 1: evaluate in this process; > 1: in that many worker
        processes (:class:`pg_ext.core.population.ProcessPoolEvaluator`), which need
        ``env`` given as an id or ``worker_env``
    :param envs_per_worker: envs each worker steps together
    :param worker_env: what the workers build their envs from: a task id, gymnasium id or
        picklable factory (default: ``env`` when it is an id)
    :param worker_timeout: seconds a worker process may take for its share of one population
        before it counts as stuck, is killed and the search raises ``EvaluationError`` naming
        it; None: ``max(60, 10 x`` the slowest population so far``)``, 600 s for the first
    :param evaluation: ``"auto"`` (step the sub-envs of a plain DummyVecEnv directly,
        seeding each episode; otherwise the VecEnv as it is), ``"envs"`` or ``"vec_env"``
    :param zero_policy: start from theta = 0 (ARS) instead of the policy's initial weights
    :param policy_kwargs: keyword arguments for the policy (``net_arch``, ``activation_fn``,
        ``bias``, ``squash_output``)
    :param stats_window_size: episodes averaged for ``rollout/ep_rew_mean``
    :param tensorboard_log: directory for TensorBoard logs (None: none)
    :param seed: seed of the search (directions and env seeds) and of the envs
    :param verbose: 0 none, 1 training information, 2 debug
    :param device: must be the CPU (populations are evaluated there); kept for SB3's signature
    :param _init_setup_model: whether to build the policy and searcher now
    """

    _algorithm_name: ClassVar[str] = "LSRS"  # what save() records and load() checks
    _config_class: ClassVar[type] = LSRSConfig
    _searcher_class: ClassVar[type] = LSRSSearcher
    _solution_name: ClassVar[str] = "theta"
    _schedules: ClassVar[tuple[str, ...]] = ("noise_std", "step_size")
    _learning_rate_name: ClassVar[str | None] = "step_size"  # SB3's learning_rate: logged, scheduled

    def __init__(
        self,
        policy: str | type[SearchPolicy],
        env: GymEnv | str | None,
        # the method's hyperparameters: their defaults are core's LSRSConfig's (shared with pg_ext.torchrl.LSRS)
        n_directions: int = LSRSConfig.n_directions,
        n_top: int | None = LSRSConfig.n_top,
        noise_std: float | Schedule = LSRSConfig.noise_std,
        step_size: float | Schedule = LSRSConfig.step_size,
        antithetic: bool = LSRSConfig.antithetic,
        directions: str = LSRSConfig.directions,
        update: str = LSRSConfig.update,
        scale_by_return_std: bool = LSRSConfig.scale_by_return_std,
        common_random_numbers: bool = LSRSConfig.common_random_numbers,
        episodes_per_candidate: int = LSRSConfig.episodes_per_candidate,
        normalize_observations: bool = LSRSConfig.normalize_observations,
        reward_offset: float = LSRSConfig.reward_offset,
        # SB3's side: how the populations are evaluated
        n_workers: int = 1,
        envs_per_worker: int = 4,
        worker_env: str | Callable[[], gym.Env] | None = None,
        worker_timeout: float | None = None,
        evaluation: str = "auto",
        zero_policy: bool = LSRSConfig.zero_policy,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        seed: int | None = None,
        verbose: int = 0,
        device: th.device | str = "cpu",
        _init_setup_model: bool = True,
    ):
        # checked (core's LSRSConfig the method's, a schedule at its start value; _env.check_options the
        # SB3 side's) before any env is built
        self._init_search(locals())

    def _record(self, info: dict[str, float], result: PopulationResult) -> None:
        cfg = self._searcher.config
        self.logger.record("train/noise_std", cfg.noise_std)
        self.logger.record("train/learning_rate", cfg.step_size)
        for key in ("step_norm", "theta_norm", "return_mean", "return_max"):
            self.logger.record(f"train/{key}", info[key])
