"""The cross-entropy method (CEM) as a Stable-Baselines3 algorithm."""

from __future__ import annotations

from typing import ClassVar

import numpy as np
from typing_extensions import Unpack
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from pg_ext.core.population import PopulationResult
from pg_ext.core.search import extra_noise_schedule
from pg_ext.core.searchers import CEMConfig, CEMSearcher

from ._population_glue import EVALUATION_PARAMS_DOC, SEARCH_SB3_PARAMS_DOC, PopulationAlgorithm, SearchArguments
from .policies import SearchPolicy

class CEM(PopulationAlgorithm):
    __doc__ = """
    The cross-entropy method: the chapter's section 8.2 and its update (8.7), with the
    noisy-CEM extra variance of Szita & Lorincz 2006 ("Learning Tetris using the noisy
    cross-entropy method", Neural Computation 18(12)).

    Each iteration samples ``population_size`` parameter vectors theta^i = mean + std *
    delta_i, rolls them out and moves the sampling distribution:

    - ``elite="improvement"``: the chapter's rule (8.7): the new mean is the mean of the
      samples whose return beats J(theta^k) (the mean itself is rolled out too, as one
      more candidate); std stays ``init_std``;
    - ``elite=<fraction>``: the usual rule: mean and diagonal std of the best fraction,
      plus the extra variance Z_t (``extra_noise``, decaying by ``extra_noise_decay`` per
      iteration under ``extra_noise_schedule``).

    ``learning_rate`` a smooths either update (Rubinstein & Kroese's smoothed updating):
    mean <- (1 - a) mean + a new_mean and std <- (1 - a) std + a new_std; a = 1, the
    default, is the update above exactly.

    Spaces: those of SB3's A2C and PPO -- actions ``Box`` (any shape), ``Discrete``,
    ``MultiDiscrete``, ``MultiBinary``; observations the same and ``Dict`` (the docs'
    "Can I use?" table); how they are read and decoded, that there is no ``"CnnPolicy"``, and
    which callback ``locals`` each evaluation path gives:
    :class:`~pg_ext.sb3._population_glue.PopulationAlgorithm`.

    The math is :class:`pg_ext.core.searchers.CEMSearcher`'s; this class runs its
    populations on SB3 envs (see :mod:`pg_ext.sb3._population_glue` for which evaluation
    path is used when). Between iterations the policy holds the mean.

    The method's hyperparameters (``population_size`` to ``reward_offset``, and
    ``zero_policy``) and their defaults are :class:`pg_ext.core.searchers.CEMConfig`'s,
    checked there; the TorchRL class :class:`pg_ext.torchrl.CEM` takes the same ones with
    the same defaults, so with the same seed both give the same mean after every iteration.

    :param policy: the policy: ``"LinearPolicy"``, ``"MlpPolicy"`` or a
        :class:`pg_ext.sb3.policies.SearchPolicy` subclass
    :param env: the env to learn on: a VecEnv, a gymnasium env, or a pg_ext task id
        (``"lqr/dean"``) or gymnasium id
    :param population_size: samples per iteration
    :param elite: ``"improvement"`` (the rule of (8.7)) or the elite fraction in (0, 1]
    :param init_std: initial (and, with ``"improvement"``, constant) std of the samples
    :param extra_noise: Z_0, the extra variance added to the elite variance
    :param extra_noise_decay: its decay per iteration (a rate for ``"geometric"``)
    :param extra_noise_schedule: ``"linear"`` (Z_t = max(Z_0 - decay t, 0)),
        ``"geometric"`` (Z_0 decay^t) or ``"constant"``
    :param learning_rate: the smoothing a in (0, 1] of the mean and std updates, a float or a
        schedule of the progress remaining (1 -> 0); 1 is the unsmoothed update. SB3's
        ``learning_rate`` attribute (logged as ``train/learning_rate``)
    :param common_random_numbers: evaluate every candidate of a population under the
        same env seeds (episode e of each candidate uses one seed), so the elite is chosen
        on differences between policies, not between noise draws; seeded paths only (a
        VecEnv cannot be seeded per episode)
    :param episodes_per_candidate: episodes averaged per candidate
    :param normalize_observations: ARS V2's state normalisation, (x - mu) / sigma with the
        statistics of all states seen before the iteration; part of the saved policy
    :param observation_statistics: with ``normalize_observations``, which states
        sigma and mu hold while an episode runs: ``"iteration"``, those of all states seen
        before the iteration (fixed during it); ``"episode"``, those and the episode's own
        states so far, x_t included (ARS's online filter, kept per episode so results do
        not depend on the workers); the next iteration's statistics are the same either way
    :param reward_offset: added to every reward in the search objective (e.g. -1 to
        cancel Hopper's alive bonus); logged episode returns stay raw
    """ + EVALUATION_PARAMS_DOC + """
    :param zero_policy: start the mean at 0 instead of the policy's initial weights
    :param policy_kwargs: keyword arguments for the policy (``net_arch``, ``activation_fn``,
        ``bias``, ``squash_output``)
    """ + SEARCH_SB3_PARAMS_DOC

    _algorithm_name: ClassVar[str] = "CEM"  # what save() records and load() checks
    _config_class: ClassVar[type] = CEMConfig
    _searcher_class: ClassVar[type] = CEMSearcher
    _solution_name: ClassVar[str] = "mean"
    _schedules: ClassVar[tuple[str, ...]] = ("learning_rate",)
    _learning_rate_name: ClassVar[str | None] = "learning_rate"  # SB3's learning_rate: logged, scheduled

    def __init__(
        self,
        policy: str | type[SearchPolicy],
        env: GymEnv | str | None,
        # the method's hyperparameters: their defaults are core's CEMConfig's (shared with pg_ext.torchrl.CEM)
        population_size: int = CEMConfig.population_size,
        elite: str | float = CEMConfig.elite,
        init_std: float = CEMConfig.init_std,
        extra_noise: float = CEMConfig.extra_noise,
        extra_noise_decay: float = CEMConfig.extra_noise_decay,
        extra_noise_schedule: str = CEMConfig.extra_noise_schedule,
        learning_rate: float | Schedule = CEMConfig.learning_rate,
        common_random_numbers: bool = CEMConfig.common_random_numbers,
        episodes_per_candidate: int = CEMConfig.episodes_per_candidate,
        normalize_observations: bool = CEMConfig.normalize_observations,
        observation_statistics: str = CEMConfig.observation_statistics,
        reward_offset: float = CEMConfig.reward_offset,
        zero_policy: bool = CEMConfig.zero_policy,
        # SB3's side: how the populations are evaluated and SB3's own arguments (defaults: SEARCH_ARGUMENT_DEFAULTS)
        **options: Unpack[SearchArguments],
    ):
        # checked (core's CEMConfig the method's, a schedule at its start value; _env.check_options the SB3
        # side's) before any env is built
        self._init_search(locals(), options)

    def _record(self, info: dict[str, float], result: PopulationResult) -> None:
        searcher = self._searcher
        self.logger.record("train/learning_rate", searcher.config.learning_rate)
        for key in ("std_mean", "return_mean", "return_max"):
            self.logger.record(f"train/{key}", info[key])
        self.logger.record("train/mean_norm", float(np.linalg.norm(searcher.mean)))
        if not searcher.uses_improvement_rule:
            self.logger.record("train/extra_noise", extra_noise_schedule_fn(searcher.iteration - 1, searcher.config))


def extra_noise_schedule_fn(iteration: int, config: CEMConfig) -> float:
    """Z_t of noisy CEM for ``config`` at ``iteration`` (core's schedule; raises on a bad schedule)."""
    return extra_noise_schedule(iteration, config.extra_noise, config.extra_noise_decay, config.extra_noise_schedule)
