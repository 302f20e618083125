"""Least-squares random search (LSRS) as a Stable-Baselines3 algorithm."""

from __future__ import annotations

from typing import Any, ClassVar, TypeVar

import torch as th
from typing_extensions import Unpack
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from pg_ext.core.population import PopulationResult
from pg_ext.core.searchers import LSRSConfig, LSRSSearcher

from ._names import LSRS_ALIASES, Alias, accepts_aliases, ars_policy_kwargs, rename_aliases
from ._env import _read_data
from ._population_glue import EVALUATION_PARAMS_DOC, SEARCH_SB3_PARAMS_DOC, PopulationAlgorithm, SearchArguments
from .policies import SearchPolicy

SelfLSRS = TypeVar("SelfLSRS", bound="LSRS")


class LSRS(PopulationAlgorithm):
    __doc__ = """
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
    so with the same seed both give the same parameters after every iteration. The step
    size is SB3's ``learning_rate`` here (core's ``LSRSConfig.step_size``).

    A script for sb3-contrib's ``ARS`` runs with its keyword arguments unchanged: ARS's
    names ``n_delta``, ``delta_std``, ``alive_bonus_offset`` and ``n_eval_episodes`` are
    aliases of ``n_directions``, ``noise_std``, ``reward_offset`` and
    ``episodes_per_candidate`` with the same meaning (``learning_rate``, ``n_top``,
    ``zero_policy`` and the rest are ARS's names already), and ``step_size`` (this class's
    name for the step before issue #23) is an alias of ``learning_rate``. An alias is
    taken by the constructor, by ``load`` (keyword arguments and ``custom_objects``) and as
    an attribute; the model stores and saves the primary names. An alias given with its
    primary name is a ``TypeError``. Where ARS differs:

    - ``learn(async_eval=...)``: LSRS runs its own worker processes; ``async_eval`` is
      refused with a message saying so (give ``n_workers`` and an env id instead);
    - ``n_top > n_delta``: ARS warns and uses ``n_delta``; LSRS raises ``ValueError``;
    - ``"MlpPolicy"``: ARS's is a ReLU MLP squashed with tanh into the action bounds,
      pg_ext's a tanh MLP clipped to them; ``policy_kwargs=dict(activation_fn=nn.ReLU,
      squash_output=True)`` builds ARS's network. ``policy_kwargs``'s ``with_bias`` (ARS's
      policies' name) is taken as ``bias``. ``"LinearPolicy"`` is ARS's (no bias, clipped);
    - ARS's defaults differ in ``delta_std`` (0.05; here ``noise_std=0.03``) and in
      ARS V2's state normalisation (on here, ``normalize_observations=True``; ARS scripts
      get it from a ``VecNormalize``).

    Spaces: those of SB3's A2C and PPO -- actions ``Box`` (any shape), ``Discrete``,
    ``MultiDiscrete``, ``MultiBinary``; observations the same and ``Dict`` (the docs'
    "Can I use?" table); how they are read and decoded, that there is no ``"CnnPolicy"``, and
    which callback ``locals`` each evaluation path gives:
    :class:`~pg_ext.sb3._population_glue.PopulationAlgorithm`.

    :param policy: the policy: ``"LinearPolicy"``, ``"MlpPolicy"`` or a
        :class:`pg_ext.sb3.policies.SearchPolicy` subclass
    :param env: the env to learn on: a VecEnv, a gymnasium env, or a pg_ext task id
        (``"lqr/dean"``) or gymnasium id, built in this process (and in each worker when
        ``n_workers > 1``)
    :param n_directions: perturbation directions per iteration; the population is
        ``2 n_directions`` with antithetic pairs. ARS's ``n_delta`` (an alias)
    :param n_top: directions kept for the update, the best by max(J+, J-) (the paper's
        ``b``); None keeps all. ARS's ``n_top``
    :param noise_std: perturbation scale sigma, a float or a schedule of the progress
        remaining (1 -> 0). ARS's ``delta_std`` (an alias)
    :param learning_rate: step size alpha, a float or a schedule; core's
        ``LSRSConfig.step_size``, logged as ``train/learning_rate``. ARS's ``learning_rate``;
        ``step_size`` is an alias
    :param antithetic: evaluate theta +/- sigma delta; False is one-sided (8.6) with
        J(theta) rolled out too (needs ``update="least_squares"``)
    :param directions: ``"gaussian"`` or ``"coordinate"`` (central differences along each
        parameter, 2 p candidates; ``n_directions`` is then ignored)
    :param update: ``"ars"`` (theta += alpha / (b sigma_R) sum (J+ - J-) delta) or
        ``"least_squares"`` (theta += alpha g, g solving (8.6))
    :param scale_by_return_std: divide the step by the std of the returns used (ARS)
    :param common_random_numbers: roll theta + xi and theta - xi out under the same env
        seed (seeded paths only; a VecEnv cannot be seeded per episode)
    :param episodes_per_candidate: episodes averaged per candidate. ARS's
        ``n_eval_episodes`` (an alias)
    :param normalize_observations: ARS V2's state normalisation: the policy sees
        (x - mu) / sigma with the statistics of all states seen before the iteration;
        they are part of the policy and saved with it
    :param observation_statistics: with ``normalize_observations``, which states
        sigma and mu hold while an episode runs: ``"iteration"``, those of all states seen
        before the iteration (fixed during it); ``"episode"``, those and the episode's own
        states so far, x_t included (ARS's online filter, kept per episode so results do
        not depend on the workers); the next iteration's statistics are the same either way
    :param reward_offset: added to every reward in the search objective (e.g. -1 on
        Hopper); logged episode returns stay raw. ARS's ``alive_bonus_offset`` (an alias)
    """ + EVALUATION_PARAMS_DOC + """
    :param zero_policy: start from theta = 0 (as ARS does) instead of the policy's initial
        weights. ARS's ``zero_policy``
    :param policy_kwargs: keyword arguments for the policy (``net_arch``, ``activation_fn``,
        ``bias``, ``squash_output``; ARS's ``with_bias`` is taken as ``bias``)
    """ + SEARCH_SB3_PARAMS_DOC

    _algorithm_name: ClassVar[str] = "LSRS"  # what save() records and load() checks
    _config_class: ClassVar[type] = LSRSConfig
    _searcher_class: ClassVar[type] = LSRSSearcher
    _solution_name: ClassVar[str] = "theta"
    # names of core's LSRSConfig fields; its step_size is SB3's learning_rate (logged, scheduled)
    _schedules: ClassVar[tuple[str, ...]] = ("noise_std", "step_size")
    _learning_rate_name: ClassVar[str | None] = "step_size"

    # the aliases as attributes (the model stores only the primary names)
    n_delta = Alias("n_directions")
    delta_std = Alias("noise_std")
    alive_bonus_offset = Alias("reward_offset")
    n_eval_episodes = Alias("episodes_per_candidate")
    step_size = Alias("learning_rate")

    @accepts_aliases(LSRS_ALIASES)
    def __init__(
        self,
        policy: str | type[SearchPolicy],
        env: GymEnv | str | None,
        # the method's hyperparameters: their defaults are core's LSRSConfig's (shared with pg_ext.torchrl.LSRS)
        n_directions: int = LSRSConfig.n_directions,
        n_top: int | None = LSRSConfig.n_top,
        # ARS's order (n_delta, n_top, learning_rate, delta_std), so positional ARS calls mean the same
        learning_rate: float | Schedule = LSRSConfig.step_size,
        noise_std: float | Schedule = LSRSConfig.noise_std,
        antithetic: bool = LSRSConfig.antithetic,
        directions: str = LSRSConfig.directions,
        update: str = LSRSConfig.update,
        scale_by_return_std: bool = LSRSConfig.scale_by_return_std,
        common_random_numbers: bool = LSRSConfig.common_random_numbers,
        episodes_per_candidate: int = LSRSConfig.episodes_per_candidate,
        normalize_observations: bool = LSRSConfig.normalize_observations,
        observation_statistics: str = LSRSConfig.observation_statistics,
        reward_offset: float = LSRSConfig.reward_offset,
        zero_policy: bool = LSRSConfig.zero_policy,
        # SB3's side: how the populations are evaluated and SB3's own arguments (defaults: SEARCH_ARGUMENT_DEFAULTS)
        **options: Unpack[SearchArguments],
    ):
        arguments = dict(locals())
        arguments["step_size"] = learning_rate  # core's name of SB3's learning_rate
        options = {**options, "policy_kwargs": ars_policy_kwargs(type(self).__name__, options.get("policy_kwargs"))}
        # checked (core's LSRSConfig the method's, a schedule at its start value; _env.check_options the
        # SB3 side's) before any env is built
        self._init_search(arguments, options)

    def _config(self, progress_remaining: float = 1.0, values: dict[str, Any] | None = None):
        """Core's LSRSConfig, its ``step_size`` from ``learning_rate`` (the attribute, or the argument)."""
        values = vars(self) if values is None else values
        try:
            return super()._config(progress_remaining, {**values, "step_size": values["learning_rate"]})
        except ValueError as err:
            if type(err) is not ValueError or " step_size must" not in str(err):
                raise
            # core's message names its field; this class's keyword is learning_rate
            raise ValueError(str(err).replace(" step_size must", " learning_rate (core's LSRSConfig.step_size) must",
                                              1)) from None

    def _setup_model(self) -> None:
        # a model saved before issue #23 also holds a step_size attribute (its learning_rate, or stale after
        # custom_objects={"learning_rate": ...}): learning_rate is the setting, the Alias reads it
        for alias in LSRS_ALIASES:
            self.__dict__.pop(alias, None)
        super()._setup_model()

    @classmethod
    def load(cls, path, env: GymEnv | str | None = None, device: th.device | str = "auto", custom_objects=None,
             print_system_info: bool = False, force_reset: bool = True, **kwargs):
        """SB3's ``load``; ``kwargs`` and ``custom_objects`` may use the aliases (``n_delta``, ``step_size``, ...)."""
        owner = f"{cls.__name__}.load()"
        kwargs = rename_aliases(owner, LSRS_ALIASES, kwargs)
        if "policy_kwargs" in kwargs:
            kwargs["policy_kwargs"] = ars_policy_kwargs(owner, kwargs["policy_kwargs"])
        if custom_objects is not None:
            custom_objects = rename_aliases(f"{owner} custom_objects", LSRS_ALIASES, custom_objects)
        given = {**kwargs, **(custom_objects or {})}
        if "learning_rate" not in given:
            # a file saved before issue #23: its step_size attribute was the setting (learning_rate only a copy
            # made at construction, stale after a load(step_size=...)); a plain number carries over
            saved_step = (_read_data(path) or {}).get("step_size")
            if isinstance(saved_step, (int, float)) and not isinstance(saved_step, bool):
                custom_objects = {**(custom_objects or {}), "learning_rate": float(saved_step)}
        return super().load(path, env=env, device=device, custom_objects=custom_objects,
                            print_system_info=print_system_info, force_reset=force_reset, **kwargs)

    def learn(
        self: SelfLSRS,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        async_eval: Any = None,  # where sb3-contrib ARS has it, so positional ARS calls mean the same
        progress_bar: bool = False,
    ) -> SelfLSRS:
        """SB3's ``learn`` (see :meth:`PopulationAlgorithm.learn`) in sb3-contrib ARS's order, with its ``async_eval``.

        :param async_eval: must be None: LSRS evaluates populations in its own worker
            processes; for ARS's ``AsyncEval`` give the constructor ``n_workers`` and ``env``
            as an id (or ``worker_env``)
        """
        if async_eval is not None:
            n = len(getattr(async_eval, "remotes", ())) or "N"
            raise ValueError(
                f"{type(self).__name__}.learn(async_eval=...): sb3-contrib ARS's AsyncEval is not used; LSRS runs "
                f"its own worker processes: construct it with n_workers={n} and env as a task or gymnasium id (or "
                "worker_env=<id or picklable env factory>) and call learn() without async_eval"
            )
        return super().learn(total_timesteps, callback=callback, log_interval=log_interval, tb_log_name=tb_log_name,
                             reset_num_timesteps=reset_num_timesteps, progress_bar=progress_bar)

    def _record(self, info: dict[str, float], result: PopulationResult) -> None:
        cfg = self._searcher.config
        self.logger.record("train/noise_std", cfg.noise_std)
        self.logger.record("train/learning_rate", cfg.step_size)
        for key in ("step_norm", "theta_norm", "return_mean", "return_max"):
            self.logger.record(f"train/{key}", info[key])
