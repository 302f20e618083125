"""Ask/tell drivers of the search methods: least-squares random search (8.6) and CEM (8.7).

A searcher holds theta (and CEM's std, the observation statistics) and knows nothing of
environments: :meth:`ask` names the next population and the env seed of every episode,
an evaluator from :mod:`pg_ext.core.population` rolls it out, and :meth:`tell` turns the
returns into the update. The SB3 and TorchRL classes are thin shells around these, so
the math of an iteration lives here once.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .normalization import RunningObservationStats
from .population import Candidate, Normalizer, Population, PopulationResult
from .search import (SharedNoise, antithetic_least_squares_gradient, ars_update_direction, cem_elite_update,
                     cem_improvement_update, central_difference_gradient, extra_noise_schedule, least_squares_gradient,
                     paired_env_seeds)
from .validation import check_bool, check_choice, check_float, check_int

_SEED_LIMIT = 2**31 - 1


def episode_seeds(seed: int, iteration: int, n_candidates: int, episodes: int) -> np.ndarray:
    """Independent env seeds, shape (n_candidates, episodes), the same in every process."""
    state = np.random.SeedSequence([seed, iteration, 1]).generate_state(n_candidates * episodes, dtype=np.uint32)
    return (state.astype(np.int64) % _SEED_LIMIT).reshape(n_candidates, episodes)


def common_episode_seeds(seed: int, iteration: int, n_directions: int, episodes: int) -> np.ndarray:
    """Common random numbers: candidates 2k (theta + xi_k) and 2k + 1 (theta - xi_k) share seeds.

    Built on :func:`pg_ext.core.search.paired_env_seeds`, one draw per episode.
    """
    seeds = np.empty((2 * n_directions, episodes), dtype=np.int64)
    for e in range(episodes):
        pair = paired_env_seeds(seed, iteration * episodes + e, n_directions, common=True) % _SEED_LIMIT
        seeds[0::2, e], seeds[1::2, e] = pair[:, 0], pair[:, 1]
    return seeds


class _ObservationNormalization:
    """ARS V2's state normalisation: statistics of every state visited so far, applied as the
    searcher's config says (read at every use, so a config changed after load applies)."""

    def __init__(self, obs_dim: int):
        self.stats = RunningObservationStats(obs_dim)

    def normalizer(self, config: _RolloutConfig) -> Normalizer | None:
        if not config.normalize_observations:
            return None
        return Normalizer.from_stats(self.stats, per_episode=config.observation_statistics == "episode")

    def absorb(self, result: PopulationResult, config: _RolloutConfig) -> None:
        if config.normalize_observations:
            self.stats = self.stats.merge(result.obs_stats)


class _Searcher:
    """What both searchers hold besides their parameters: the config, the seed, the iteration
    count, ARS V2's observation statistics and the population asked and not yet told."""

    def __init__(self, obs_dim: int, config: LSRSConfig | CEMConfig, seed: int):
        self.config = config
        self.seed = int(seed)
        self.iteration = 0
        self.obs_norm = _ObservationNormalization(obs_dim)
        self._asked: Population | None = None

    def normalizer(self) -> Normalizer | None:
        """The observation statistics the policies of this iteration see (None: not normalised)."""
        return self.obs_norm.normalizer(self.config)


@dataclass
class _RolloutConfig:
    """The fields LSRSConfig and CEMConfig share: how candidates are rolled out and where the
    search starts. Every field of a config is checked when it is built, once for the
    SB3 and TorchRL faces (:mod:`pg_ext.core.validation`).

    ``observation_statistics`` says which states the normaliser's mu and sigma hold while
    an episode runs: ``"iteration"``, all states of the iterations before (ARS V2 with
    statistics frozen per iteration); ``"episode"``, those merged with the episode's own
    states up to the current one (ARS's online filter, which in the authors' code runs per
    worker; kept per episode here so that every episode depends on its own job alone and
    results stay the same for any number of workers; see
    :class:`pg_ext.core.jobs.Normalizer`). The statistics carried to the next iteration
    are those of every state visited either way."""

    normalize_observations: bool = True
    observation_statistics: str = "iteration"
    common_random_numbers: bool = False
    episodes_per_candidate: int = 1
    reward_offset: float = 0.0
    zero_policy: bool = True

    def _check_rollout_fields(self, owner: str) -> None:
        self.normalize_observations = check_bool("normalize_observations", self.normalize_observations, owner=owner)
        check_choice("observation_statistics", self.observation_statistics, ("iteration", "episode"), owner=owner)
        self.common_random_numbers = check_bool("common_random_numbers", self.common_random_numbers, owner=owner)
        self.episodes_per_candidate = check_int("episodes_per_candidate", self.episodes_per_candidate, 1, owner=owner)
        self.reward_offset = check_float("reward_offset", self.reward_offset, owner=owner)
        self.zero_policy = check_bool("zero_policy", self.zero_policy, owner=owner)


@dataclass
class LSRSConfig(_RolloutConfig):
    """Hyperparameters of least-squares random search; see :class:`LSRSSearcher`.

    The defaults are defined here once: the SB3 class (:class:`pg_ext.sb3.LSRS`) and the
    TorchRL one (:class:`pg_ext.torchrl.LSRS`) take theirs from these fields
    (``n_directions: int = LSRSConfig.n_directions``), so with the same seed both run the
    same search. ``zero_policy`` is read by the faces when they build the searcher: the
    search starts at theta = 0 (as ARS does) rather than at the policy's initial
    parameters. ``normalize_observations``, ``common_random_numbers``,
    ``episodes_per_candidate``, ``reward_offset`` and ``zero_policy`` are the fields both
    configs share (``_RolloutConfig``), before the method's own.
    """

    n_directions: int = 8
    noise_std: float = 0.03
    step_size: float = 0.02
    n_top: int | None = None
    antithetic: bool = True
    directions: str = "gaussian"
    update: str = "ars"
    scale_by_return_std: bool = True

    def __post_init__(self) -> None:
        owner = "LSRS"
        self.n_directions = check_int("n_directions", self.n_directions, 1, owner=owner)
        self.noise_std = check_float("noise_std", self.noise_std, 0, low_open=True, owner=owner)
        self.step_size = check_float("step_size", self.step_size, 0, low_open=True, owner=owner)
        self.n_top = check_int("n_top", self.n_top, optional=True, owner=owner)
        if self.n_top is not None and not 1 <= self.n_top <= self.n_directions:
            raise ValueError(f"{owner}: n_top must be in [1, n_directions={self.n_directions}] or None; got {self.n_top}")
        self.antithetic = check_bool("antithetic", self.antithetic, owner=owner)
        check_choice("directions", self.directions, ("gaussian", "coordinate"), owner=owner)
        check_choice("update", self.update, ("ars", "least_squares"), owner=owner)
        self.scale_by_return_std = check_bool("scale_by_return_std", self.scale_by_return_std, owner=owner)
        self._check_rollout_fields(owner)
        if self.update == "ars" and not self.antithetic and self.directions == "gaussian":
            raise ValueError(f"{owner}: the ARS update needs antithetic pairs; use update='least_squares' for one-sided "
                             "(8.6)")


class LSRSSearcher(_Searcher):
    """Least-squares random search, (8.6), with the refinements of ARS and coordinate differences.

    Each iteration perturbs theta along directions named by the shared noise source and
    estimates the gradient from the returns:

    - ``directions="gaussian"``, ``antithetic=True``: pairs theta +/- sigma delta_k;
      ``update="ars"`` takes ARS's step theta += alpha sum (J+ - J-) delta / (b sigma_R)
      (Mania et al. 2018), ``update="least_squares"`` solves (8.6) in its antithetic form
      and steps theta += alpha g;
    - ``antithetic=False``: one-sided (8.6), J(theta + xi^i) - J(theta) = <g, xi^i>,
      with J(theta) estimated by rolling out theta too;
    - ``directions="coordinate"``: the chapter's central differences along each
      coordinate (2 p candidates per iteration; ``n_directions`` is ignored).

    ``n_top`` keeps the b best directions, ``scale_by_return_std`` divides by the std of
    the returns used; ``normalize_observations`` feeds the policy (x - mu) / sigma with
    the statistics of all states seen before the iteration (ARS V2);
    ``common_random_numbers`` rolls theta + xi and theta - xi out under the same env seed.

    A perturbed candidate whose rollout diverges (a non-finite observation, reward or
    return) has no finite J, so its direction pair (or its row of the one-sided system,
    or its coordinate) is dropped: the estimate is formed from the remaining pairs, with
    b = min(n_top, pairs left), and with none left theta stays. ``tell`` reports the
    count as ``diverged``. A diverging theta itself raises (see
    :func:`pg_ext.core.population.check_divergence`).
    """

    def __init__(self, theta: np.ndarray, obs_dim: int, config: LSRSConfig, seed: int = 0):
        self.theta = np.asarray(theta, dtype=np.float64).copy()
        super().__init__(obs_dim, config, seed)

    @property
    def n_params(self) -> int:
        return self.theta.shape[0]

    def _direction_indices(self) -> np.ndarray:
        n = self.config.n_directions
        return self.iteration * n + np.arange(n)

    def ask(self) -> tuple[Population, np.ndarray]:
        """The next population and its env seeds, shape (n_candidates, episodes)."""
        cfg, episodes = self.config, self.config.episodes_per_candidate
        if cfg.directions == "coordinate":
            # theta +/- eps e_i: a "population" of explicit points; scale carries eps
            p = self.n_params
            candidates = [Candidate(None, 0.0)] * (2 * p)
            population = _CoordinatePopulation(self.theta.copy(), cfg.noise_std, self.seed, candidates)
            seeds = (common_episode_seeds(self.seed, self.iteration, p, episodes) if cfg.common_random_numbers
                     else episode_seeds(self.seed, self.iteration, 2 * p, episodes))
        elif cfg.antithetic:
            idx = self._direction_indices()
            candidates = [Candidate(int(i), s) for i in idx for s in (1.0, -1.0)]
            population = Population(self.theta.copy(), cfg.noise_std, self.seed, candidates)
            seeds = (common_episode_seeds(self.seed, self.iteration, len(idx), episodes) if cfg.common_random_numbers
                     else episode_seeds(self.seed, self.iteration, 2 * len(idx), episodes))
        else:
            idx = self._direction_indices()
            candidates = [Candidate(None, 0.0)] + [Candidate(int(i), 1.0) for i in idx]
            population = Population(self.theta.copy(), cfg.noise_std, self.seed, candidates)
            seeds = episode_seeds(self.seed, self.iteration, len(candidates), episodes)
            if cfg.common_random_numbers:  # every candidate sees theta's episodes
                seeds[:] = seeds[0]
        self._asked = population
        return population, seeds

    def gradient(self, returns: np.ndarray, diverged: np.ndarray | None = None) -> np.ndarray:
        """The search direction from the returns of the population last asked for.

        ``diverged`` marks candidates without a finite return; their pairs (rows,
        coordinates) are left out, and with none left the direction is zero.
        """
        cfg = self.config
        diverged = np.zeros(returns.shape[0], dtype=bool) if diverged is None else np.asarray(diverged, dtype=bool)
        if cfg.directions == "coordinate":
            p = self.n_params
            ok = ~(diverged[0::2][:p] | diverged[1::2][:p])
            g = np.zeros(p)
            if ok.any():
                g[ok] = central_difference_gradient(returns[0::2][:p][ok], returns[1::2][:p][ok], cfg.noise_std)
            return g
        noise = SharedNoise(self.seed, self.n_params)
        deltas = noise.directions(self._direction_indices())
        if not cfg.antithetic:
            ok = ~diverged[1:]
            if not ok.any():
                return np.zeros(self.n_params)
            return least_squares_gradient(cfg.noise_std * deltas[ok], returns[1:][ok], returns[0])
        ok = ~(diverged[0::2] | diverged[1::2])
        if not ok.any():
            return np.zeros(self.n_params)
        plus, minus, deltas = returns[0::2][ok], returns[1::2][ok], deltas[ok]
        n_top = None if cfg.n_top is None else min(cfg.n_top, int(ok.sum()))
        if cfg.update == "ars":
            return ars_update_direction(deltas, plus, minus, n_top, cfg.scale_by_return_std)
        return antithetic_least_squares_gradient(cfg.noise_std * deltas, plus, minus, n_top, cfg.scale_by_return_std)

    def tell(self, result: PopulationResult) -> dict[str, float]:
        """Update theta from the population's returns; absorb its observation statistics."""
        if self._asked is None:
            raise RuntimeError("tell() called without a matching ask()")
        if result.returns.shape != (len(self._asked.candidates),):
            raise ValueError(
                f"result has {result.returns.shape[0]} returns for a population of {len(self._asked.candidates)}"
            )
        step = self.config.step_size * self.gradient(result.returns, result.diverged)
        self.theta = self.theta + step
        self.obs_norm.absorb(result, self.config)
        self.iteration += 1
        self._asked = None
        return {
            **_return_summary(result),
            "step_norm": float(np.linalg.norm(step)),
            "theta_norm": float(np.linalg.norm(self.theta)),
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "theta": self.theta.copy(), "iteration": self.iteration, "seed": self.seed,
            "config": asdict(self.config), "obs_stats": self.obs_norm.stats.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        theta = np.asarray(state["theta"], dtype=np.float64)
        if theta.shape != self.theta.shape:
            raise ValueError(f"state theta has shape {theta.shape}; this searcher has {self.theta.shape}")
        self.theta = theta.copy()
        self.iteration = int(state["iteration"])
        self.seed = int(state["seed"])
        self.config = LSRSConfig(**state["config"])
        self.obs_norm.stats.load_state_dict(state["obs_stats"])


def _return_summary(result: PopulationResult) -> dict[str, float]:
    """Mean and max return over the candidates that did not diverge, and how many did."""
    finite = result.finite_returns
    return {
        "return_mean": float(finite.mean()) if finite.size else float("nan"),
        "return_max": float(finite.max()) if finite.size else float("nan"),
        "diverged": float(result.n_diverged),
    }


class _CoordinatePopulation(Population):
    """theta +/- eps e_i for i = 1..p, in the order (+e_1, -e_1, +e_2, -e_2, ...)."""

    def is_unperturbed(self, i: int) -> bool:
        return False  # every point is theta moved along a coordinate

    def parameters(self, which=None) -> np.ndarray:
        p = self.base.shape[0]
        eye = np.eye(p) * float(self.scale)
        points = np.empty((2 * p, p))
        points[0::2] = self.base + eye
        points[1::2] = self.base - eye
        return points if which is None else points[list(which)]


@dataclass
class CEMConfig(_RolloutConfig):
    """Hyperparameters of the cross-entropy method; see :class:`CEMSearcher`.

    As for :class:`LSRSConfig`, the defaults live here once and the SB3 and TorchRL
    classes take theirs from these fields; ``zero_policy`` starts the mean at 0.
    ``learning_rate`` is the smoothing a in (0, 1] of the update (Rubinstein & Kroese):
    1 is (8.7) exactly; below 1 the mean and std move only part of the way
    (see :func:`smoothed_update`).
    """

    population_size: int = 16
    init_std: float = 0.5
    elite: str | float = 0.25
    extra_noise: float = 0.0
    extra_noise_decay: float = 0.0
    extra_noise_schedule: str = "linear"
    learning_rate: float = 1.0

    def __post_init__(self) -> None:
        owner = "CEM"
        self.population_size = check_int("population_size", self.population_size, 1, owner=owner)
        self.init_std = check_float("init_std", self.init_std, 0, low_open=True, owner=owner)
        if isinstance(self.elite, str):
            if self.elite != "improvement":
                raise ValueError(f"{owner}: elite must be 'improvement' (the rule of (8.7)) or a fraction in (0, 1]; "
                                 f"got {self.elite!r}")
        else:
            try:
                self.elite = check_float("elite", self.elite, 0, 1, low_open=True, owner=owner)
            except ValueError:
                raise ValueError(f"{owner}: elite must be 'improvement' (the rule of (8.7)) or a fraction in (0, 1]; "
                                 f"got {self.elite!r}") from None
        self.extra_noise = check_float("extra_noise", self.extra_noise, 0, owner=owner)
        # the schedules of pg_ext.core.search.extra_noise_schedule
        check_choice("extra_noise_schedule", self.extra_noise_schedule, ("linear", "geometric", "constant"), owner=owner)
        if self.extra_noise_schedule == "geometric":
            self.extra_noise_decay = check_float("extra_noise_decay", self.extra_noise_decay, 0, 1, low_open=True,
                                                 owner=f"{owner} (extra_noise_schedule='geometric')")
        else:
            self.extra_noise_decay = check_float("extra_noise_decay", self.extra_noise_decay, 0, owner=owner)
        self.learning_rate = check_float("learning_rate", self.learning_rate, 0, 1, low_open=True, owner=owner)
        self._check_rollout_fields(owner)


def smoothed_update(old: np.ndarray, new: np.ndarray, learning_rate: float) -> np.ndarray:
    """The smoothed CEM update, (1 - a) old + a new, a in (0, 1]: the smoothed updating of
    Rubinstein & Kroese (*The Cross-Entropy Method*, Springer 2004; De Boer, Kroese, Mannor &
    Rubinstein, "A Tutorial on the Cross-Entropy Method", Annals of Operations Research 134,
    2005). a = 1 returns ``new`` itself (no arithmetic), so (8.7) stays bit for bit the
    unsmoothed update."""
    if learning_rate == 1.0:
        return new
    return (1.0 - learning_rate) * old + learning_rate * new


class CEMSearcher(_Searcher):
    """The cross-entropy method, (8.7), in its two forms.

    Samples theta^i = mean + std * delta_i (delta_i from the shared noise source). With
    ``elite="improvement"`` the new mean is the mean of the samples whose J beats
    J(theta^k), the chapter's rule (so theta^k itself is rolled out too, as candidate 0),
    and std stays at ``init_std``. With a fraction, the new mean and diagonal std are
    those of the elite fraction, plus the noisy-CEM extra variance Z_t
    (``extra_noise``, decaying per ``extra_noise_schedule``). With
    ``common_random_numbers`` every candidate of a population is rolled out under the same
    env seeds, so the ranking compares policies, not noise draws. With ``learning_rate``
    a < 1 the update is smoothed: mean <- (1 - a) mean + a new_mean, and the same for the
    elite rule's std (:func:`smoothed_update`); a = 1 (the default) is the update above
    exactly.

    A sample whose rollout diverges (a non-finite observation, reward or return) ranks
    worst: its return counts as -inf, below every finite one, so it never improves on
    J(theta^k) and enters the elite only when fewer samples than elites stayed finite.
    ``tell`` reports the count as ``diverged``; a diverging mean (candidate 0 of the
    improvement rule) raises.
    """

    def __init__(self, mean: np.ndarray, obs_dim: int, config: CEMConfig, seed: int = 0):
        self.mean = np.asarray(mean, dtype=np.float64).copy()
        self.std = np.full_like(self.mean, config.init_std)
        super().__init__(obs_dim, config, seed)

    @property
    def uses_improvement_rule(self) -> bool:
        return isinstance(self.config.elite, str)

    def ask(self) -> tuple[Population, np.ndarray]:
        n = self.config.population_size
        idx = self.iteration * n + np.arange(n)
        samples = [Candidate(int(i), 1.0) for i in idx]
        candidates = ([Candidate(None, 0.0)] if self.uses_improvement_rule else []) + samples
        population = Population(self.mean.copy(), self.std.copy(), self.seed, candidates)
        self._asked = population
        seeds = episode_seeds(self.seed, self.iteration, len(candidates), self.config.episodes_per_candidate)
        if self.config.common_random_numbers:
            seeds[:] = seeds[0]
        return population, seeds

    def tell(self, result: PopulationResult) -> dict[str, float]:
        if self._asked is None:
            raise RuntimeError("tell() called without a matching ask()")
        population, self._asked = self._asked, None
        if result.returns.shape != (len(population.candidates),):
            raise ValueError(f"result has {result.returns.shape[0]} returns for a population of {len(population.candidates)}")
        ranked = np.where(result.diverged, -np.inf, result.returns)  # a diverged sample ranks worst
        cfg = self.config
        if self.uses_improvement_rule:  # the std stays init_std: only the mean moves
            samples = population.parameters(range(1, len(population.candidates)))
            mean, self.std = cem_improvement_update(samples, ranked[1:], self.mean, ranked[0], self.std)
        else:
            z = extra_noise_schedule(self.iteration, cfg.extra_noise, cfg.extra_noise_decay, cfg.extra_noise_schedule)
            mean, std = cem_elite_update(population.parameters(), ranked, float(cfg.elite), z)
            self.std = smoothed_update(self.std, std, cfg.learning_rate)
        self.mean = smoothed_update(self.mean, mean, cfg.learning_rate)
        self.obs_norm.absorb(result, self.config)
        self.iteration += 1
        return {**_return_summary(result), "std_mean": float(self.std.mean())}

    def state_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean.copy(), "std": self.std.copy(), "iteration": self.iteration, "seed": self.seed,
            "config": asdict(self.config), "obs_stats": self.obs_norm.stats.state_dict(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        mean = np.asarray(state["mean"], dtype=np.float64)
        if mean.shape != self.mean.shape:
            raise ValueError(f"state mean has shape {mean.shape}; this searcher has {self.mean.shape}")
        self.mean, self.std = mean.copy(), np.asarray(state["std"], dtype=np.float64).copy()
        self.iteration, self.seed = int(state["iteration"]), int(state["seed"])
        self.config = CEMConfig(**state["config"])
        self.obs_norm.stats.load_state_dict(state["obs_stats"])
