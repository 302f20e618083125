"""What CEM and LSRS share on Stable-Baselines3: env handling, the learn loop, the evaluation paths, save/load.

The math of an iteration lives in :mod:`pg_ext.core.searchers` (ask/tell); this module
only runs populations on the user's envs and speaks SB3 (callbacks, logger, buffers).

Evaluation paths, chosen per ``learn`` call (``evaluation="auto"``):

- ``"envs"`` -- the VecEnv is a plain ``DummyVecEnv`` with no ``VecEnvWrapper`` on top:
  its sub-envs (``vec_env.envs``, with all their gymnasium wrappers, Monitor included)
  are stepped directly by :func:`pg_ext.core.population.evaluate_jobs`, the fast pool
  that resets each (candidate, episode) job with its own seed. Results then depend only
  on (seed, iteration, theta): not on the number of envs, and the same as with worker
  processes. ``callback.on_step()`` is called once per env step (``num_timesteps`` + 1
  each time), with that step's real locals (see :class:`PopulationAlgorithm`).
- ``"vec_env"`` -- anything else (``VecNormalize``, ``VecFrameStack``, ``VecMonitor``,
  ``SubprocVecEnv``, ...): :class:`VecEnvEvaluator` steps the VecEnv as it is, all
  sub-envs together; each sub-env takes the next job when its episode ends, and sub-envs
  with no job left keep stepping (acting with the current solution) until the
  population is done. A VecEnv cannot reset one sub-env with a chosen seed, so
  determinism comes from seeding the whole VecEnv at the start of every population with
  a seed drawn from (seed, iteration) -- sub-env i gets ``s + i`` at the
  ``vec_env.reset()`` that starts the population -- and from auto-resets continuing
  each sub-env's random stream. Same seed, same machine: the same learning curve, also
  across save/load. Common random numbers cannot be imposed here.
  ``callback.on_step()`` is called once per ``vec_env.step`` (``num_timesteps`` +
  ``n_envs``, idle sub-envs included), with that step's locals, as SB3's own algorithms do.
- ``"processes"`` (``n_workers > 1``) -- :class:`pg_ext.core.population.ProcessPoolEvaluator`
  on envs the workers build from a task id, gymnasium id or picklable factory; the
  population's results are identical to the ``"envs"`` path for the same seed. The
  callback is called once per env step after the population is back, episode by episode,
  with locals rebuilt from what the workers send back (see :class:`PopulationAlgorithm`).

A callback returning False stops training at once; the population in flight is dropped
(the searcher is not told), so the policy stays at the last complete iteration.
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings
from abc import abstractmethod
from typing import Any, ClassVar, TypeVar
from collections.abc import Callable

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    ConvertCallback,
    ProgressBarCallback,
)
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import safe_mean
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, unwrap_vec_normalize

from pg_ext.core.evaluators import ENVS_PER_WORKER, PoolSteps
from pg_ext.core.jobs import EPISODE_STEP_LIMIT, never_ends, representable
from pg_ext.core.ray_backend import BACKENDS, RayEvaluator, check_address, require_ray
from pg_ext.core.validation import keyword_arguments
from pg_ext.core.spaces import ACTION_SPACES, observation_encoder
from pg_ext.core.population import (
    EpisodeAccumulator,
    EvaluationError,
    JobResult,
    EvaluationStopped,
    InProcessEvaluator,
    Normalizer,
    Population,
    PopulationResult,
    ProcessPoolEvaluator,
    assemble,
    make_jobs,
    run_iteration,
    solution_of,
)

from ._env import (
    SB3_ARGUMENT_DEFAULTS,
    SB3Arguments,
    TaskIdsAndSavedBy,
    algorithm_name,
    attach_env,
    base_algorithm_arguments,
    check_options,
)
from .policies import LinearPolicy, MlpPolicy, SearchPolicy

EVALUATION_MODES = ("auto", "envs", "vec_env")

SelfPopulationAlgorithm = TypeVar("SelfPopulationAlgorithm", bound="PopulationAlgorithm")

# the SB3-side options of CEM's and LSRS's constructors that say how populations are evaluated, with their
# defaults (EVALUATION_PARAMS_DOC says what each means); each becomes an attribute
EVALUATION_OPTION_DEFAULTS: dict[str, Any] = {"n_workers": 1, "envs_per_worker": ENVS_PER_WORKER, "worker_env": None,
                                              "worker_timeout": None, "backend": "local", "ray_address": None,
                                              "evaluation": "auto"}
_EVALUATION_OPTIONS = tuple(EVALUATION_OPTION_DEFAULTS)
# every keyword CEM and LSRS take after the method's hyperparameters; device "cpu": populations run there
SEARCH_ARGUMENT_DEFAULTS: dict[str, Any] = {**SB3_ARGUMENT_DEFAULTS, "device": "cpu", **EVALUATION_OPTION_DEFAULTS}


class SearchArguments(SB3Arguments, total=False):
    """CEM's and LSRS's keywords after the method's hyperparameters (``**options``): SB3's own arguments and
    how populations are evaluated; their defaults are :data:`SEARCH_ARGUMENT_DEFAULTS`."""

    n_workers: int
    envs_per_worker: int
    worker_env: str | Callable[[], Any] | None
    worker_timeout: float | None
    backend: str
    ray_address: str | None
    evaluation: str
# the SB3-side options _env.check_options checks
_CHECKED_OPTIONS = ("n_workers", "envs_per_worker", "worker_timeout", "stats_window_size", "seed", "verbose")

# the docs of the SB3 search classes' evaluation options (CEM's and LSRS's, one text)
EVALUATION_PARAMS_DOC = """:param n_workers: 0 or 1: evaluate in this process; > 1: in that many worker
        processes (:class:`pg_ext.core.population.ProcessPoolEvaluator`), which need
        ``env`` given as an id or ``worker_env``
    :param envs_per_worker: envs each worker steps together
    :param worker_env: what the workers build their envs from: a task id, gymnasium id or
        picklable factory (default: ``env`` when it is an id)
    :param worker_timeout: seconds a worker process may take for its share of one population
        before it counts as stuck, is killed and the search raises ``EvaluationError`` naming
        it; None: ``max(60, 10 x`` the slowest population so far``)``, 600 s for the first
    :param backend: ``"local"``: this process or ``n_workers`` worker processes;
        ``"ray"``: ``n_workers`` Ray actors (:class:`pg_ext.core.ray_backend.RayEvaluator`,
        ``pip install 'pg-ext[ray]'``) on the cluster at ``ray_address``, each building
        ``envs_per_worker`` envs from ``worker_env``; only seeds, returns and state
        statistics travel, and the same seed gives the same parameters as the local paths.
        Logged: ``train/bytes_sent``, ``train/bytes_received`` per iteration
    :param ray_address: the Ray cluster for ``backend="ray"``: None starts (or joins) a
        Ray on this machine; ``"auto"``, ``"host:port"`` or ``"ray://host:port"`` connect
    :param evaluation: ``"auto"`` (step the sub-envs of a plain DummyVecEnv directly,
        seeding each episode; otherwise the VecEnv as it is), ``"envs"`` or ``"vec_env"``"""

# and of SB3's own arguments, as the search classes take them
SEARCH_SB3_PARAMS_DOC = """:param stats_window_size: episodes averaged for ``rollout/ep_rew_mean``
    :param tensorboard_log: directory for TensorBoard logs (None: none)
    :param seed: seed of the search (its random draws and env seeds) and of the envs
    :param verbose: 0 none, 1 training information, 2 debug
    :param device: must be the CPU (populations are evaluated there); kept for SB3's signature
    :param _init_setup_model: whether to build the policy and searcher now"""


def _batch_of_one(obs: Any) -> Any:
    """One env's observation in a VecEnv's layout (a leading axis of 1; per key for a Dict), without a copy."""
    if isinstance(obs, np.ndarray):
        return obs[None]
    if isinstance(obs, dict):
        return {key: np.asarray(value)[None] for key, value in obs.items()}
    return np.asarray(obs)[None]


# ------------------------------------------------------------------------------------
# Running a population on an SB3 VecEnv
# ------------------------------------------------------------------------------------


class VecEnvEvaluator:
    """Evaluate populations on an SB3 ``VecEnv`` stepped as it is (wrappers, VecNormalize, subprocesses).

    Each sub-env takes the next (candidate, episode) job, in job order, when its episode
    ends (the VecEnv auto-resets it); sub-envs with no job left step on with the
    population's base parameters, and their steps are counted. Every population starts
    with ``vec_env.seed(s)`` and ``vec_env.reset()``, ``s`` the first of the population's
    episode seeds, so the evaluation is a function of (seed, iteration, theta).

    Returns are sums of the rewards ``step`` returns, except under a reward-normalising
    ``VecNormalize``, whose ``get_original_reward()`` is used: the search maximises the
    env's return, and ``reward_offset`` stays in env units.

    :param vec_env: the VecEnv
    :param head: the batched policy (``actions(params (n, p), obs (n, d))``)
    :param task: a name for error messages
    """

    def __init__(self, vec_env: VecEnv, head, task: str = "env"):
        self.vec_env = vec_env
        self.head = head
        self.task = task
        vec_normalize = unwrap_vec_normalize(vec_env)
        self._original_reward = vec_normalize if vec_normalize is not None and vec_normalize.norm_reward else None

    def evaluate(  # noqa: C901 - the VecEnv's step loop stays one function
        self,
        population: Population,
        episodes: int,
        seeds: np.ndarray,
        normalizer: Normalizer | None = None,
        reward_offset: float = 0.0,
        on_step: Callable[[dict[str, Any]], bool] | None = None,
    ) -> PopulationResult:
        """Run every job of ``population``; ``on_step(step_locals)`` after each ``vec_env.step``.

        ``step_locals`` holds ``n_envs``, ``actions`` (and ``clipped_actions``, the same: they
        are clipped already), ``new_obs``, ``rewards``, ``dones`` and ``infos``; ``on_step``
        returning False raises :class:`EvaluationStopped`.
        """
        env, n = self.vec_env, self.vec_env.num_envs
        n_cand = len(population.candidates)
        jobs = make_jobs(n_cand, episodes, seeds)
        params = population.parameters()
        encoder = observation_encoder(env.observation_space)
        obs_dim = encoder.dim
        vec_seed = int(np.asarray(seeds).flat[0])
        env.seed(vec_seed)
        obs = env.reset()

        pending = list(reversed(jobs))  # pop() takes jobs in order
        pool_params = np.repeat(population.base[None, :], n, axis=0)  # idle sub-envs act with the base
        ep_steps = [0] * n  # steps into each sub-env's current episode (job or not)

        def where(i: int) -> str:
            job = acc.jobs[i]
            what = f"candidate {job.candidate}, episode {job.episode}" if job is not None else "no job (idle)"
            return (f"step {ep_steps[i]} of sub-env {i} ({what}); the VecEnv was seeded with {vec_seed} "
                    f"(sub-env i gets {vec_seed} + i) at the start of this population")

        acc = EpisodeAccumulator(n, obs_dim, self.task, reward_offset, where=lambda i: "at " + where(i),
                                 where_reset=lambda i: "at reset, " + where(i))
        job_of = acc.jobs

        def start(i: int, first_obs: np.ndarray) -> None:
            """Sub-env i, at the start of an episode, takes the next job, or idles with the base."""
            if pending:
                job = pending.pop()
                pool_params[i] = params[job.candidate]
                acc.start(i, job, first_obs)
            else:
                job_of[i] = None
                pool_params[i] = population.base

        def finish(i: int, diverged: str | None = None) -> None:
            """Record sub-env i's job; a diverged one leaves the sub-env idle until its episode ends."""
            acc.finish(i, diverged)
            pool_params[i] = population.base

        x = encoder.batch(obs, n)
        for i in range(n):
            start(i, x[i])
        busy = [i for i in range(n) if job_of[i] is not None]
        while busy or pending:
            ok = representable(x)
            finite = ok.all(axis=1)
            if not finite.all():
                for i in busy:
                    if not finite[i]:  # the last step blew this candidate up
                        finish(i, "non-finite observation")
                busy = [i for i in busy if finite[i]]
                x = np.where(ok, x, 0.0)  # diverged or idle sub-envs: any finite input will do, their steps are unused
            if busy:
                rows = slice(None) if len(busy) == n else busy
                acc.add_states(rows, x[rows])
            if normalizer is not None:
                x = normalizer.normalize(x, acc)
            actions = self.head.actions(pool_params, x)
            try:
                obs, rewards, dones, infos = env.step(actions)
            except Exception as err:
                raise EvaluationError(f"{self.task}: vec_env.step failed: {err!r}; seed {vec_seed}") from err
            raw_rewards = self._original_reward.get_original_reward() if self._original_reward is not None else rewards
            raw_rewards = np.asarray(raw_rewards, dtype=np.float64).reshape(n)
            x = encoder.batch(obs, n)
            for i in range(n):
                if job_of[i] is not None and not acc.step(i, raw_rewards[i]):
                    finish(i)  # a non-finite reward: the step counts, the job diverged there
                ep_steps[i] += 1
                if not dones[i] and ep_steps[i] >= EPISODE_STEP_LIMIT and job_of[i] is not None:
                    raise never_ends(self.task, job_of[i], ep_steps[i])
                if dones[i]:
                    if job_of[i] is not None:
                        finish(i)
                    start(i, x[i])  # the VecEnv has reset sub-env i: obs holds its first observation
                    ep_steps[i] = 0
            busy = [i for i in range(n) if job_of[i] is not None]
            if on_step is not None and not on_step(
                {"n_envs": n, "actions": actions, "clipped_actions": actions, "new_obs": obs, "rewards": rewards,
                 "dones": dones, "infos": infos}
            ):
                raise EvaluationStopped(len(acc.finished))
        return assemble(acc.finished, n_cand, episodes, obs_dim, population)

    def close(self) -> None:
        """Nothing to release: the VecEnv belongs to the algorithm (the :class:`PopulationEvaluator` contract)."""


# ------------------------------------------------------------------------------------
# Progress bar counting timesteps, not calls
# ------------------------------------------------------------------------------------


class _TimestepProgressBar(ProgressBarCallback):
    """SB3's progress bar advanced by ``num_timesteps``, which is not ``n_envs`` per call on every path."""

    def _on_training_start(self) -> None:
        super()._on_training_start()
        self._shown = self.model.num_timesteps

    def _on_step(self) -> bool:
        self.pbar.update(self.model.num_timesteps - self._shown)
        self._shown = self.model.num_timesteps
        return True


# ------------------------------------------------------------------------------------
# The algorithm base class
# ------------------------------------------------------------------------------------


class PopulationAlgorithm(TaskIdsAndSavedBy, BaseAlgorithm):
    """Base of :class:`pg_ext.sb3.CEM` and :class:`pg_ext.sb3.LSRS`: an ask/tell searcher on SB3 envs.

    Subclasses name their core config, searcher and its solution (:attr:`_config_class`,
    :attr:`_searcher_class`, :attr:`_solution_name`; :attr:`_schedules`) and log what an
    iteration did (:meth:`_record`); their constructor hands its arguments to :meth:`_init_search`.

    Spaces: those of :func:`pg_ext.sb3._env.check_spaces` (SB3's A2C/PPO set), on every
    evaluation path and in ``predict``. The policy (:mod:`pg_ext.sb3.policies`) reads the
    flat observation (:mod:`pg_ext.core.spaces`: one-hot ``Discrete`` and ``MultiDiscrete``
    entries, a ``Dict``'s entries concatenated in the space's order, images scaled to
    [0, 1]) and decodes its outputs into the action: a ``Box`` of any shape (clipped to its
    bounds), argmax for ``Discrete`` and per dimension for ``MultiDiscrete``, one output per
    bit for ``MultiBinary`` (1 when positive; one dimension only, as SB3). There is no
    ``"CnnPolicy"``: the policies are linear maps or small MLPs of the flat observation.
    Episodes must end (a ``TimeLimit``): an episode still running after 100,000 steps
    raises ``EvaluationError``.

    Callback ``locals`` at each ``on_step`` (SB3's names; arrays with a leading env axis):

    - ``"vec_env"`` path: the VecEnv step's own ``new_obs``, ``rewards``, ``dones``,
      ``infos``, ``actions`` and ``clipped_actions``, all ``n_envs`` rows, as SB3's
      algorithms give them;
    - ``"envs"`` path: one env step, one row, all real: ``new_obs`` (after an episode's
      end the observation its env acts on next -- the next job's first one, or the
      terminal one if it has no job left -- with the terminal one in
      ``infos[0]["terminal_observation"]``, as a ``DummyVecEnv`` does), ``rewards``,
      ``dones`` (the episode ended: terminated, truncated or a divergence),
      ``infos`` (the env's own, with ``"TimeLimit.truncated"``), ``actions`` and
      ``clipped_actions`` (the same: the actions the env took, already clipped). Not
      copied: hold on to them past the call at your own risk. An episode ended by a
      non-finite observation ends without a ``done`` (no step ended it);
    - ``"processes"`` path: the steps ran in the workers, which send back per episode
      its return, length, last observation and whether a time limit ended it -- not its
      steps -- so the calls come after the population, episode by episode in job order:
      ``dones`` exact (True at each episode's last step), ``infos`` ``{}`` but at the last
      step, where it holds Monitor's ``"episode"`` (``r``, ``l``, ``t``),
      ``"terminal_observation"`` and ``"TimeLimit.truncated"``; ``rewards`` *approximate*:
      the episode's mean reward at each of its steps (they sum to its return);
      ``new_obs`` a *stand-in* before the last step: the episode's last observation at
      every step (in the observation space, but not the state of that step); no
      ``actions`` (absent: the parent never sees them).

    Counters: ``num_timesteps`` + 1 per call on the ``"envs"`` and ``"processes"`` paths
    (so ``n_calls == num_timesteps`` there), + ``n_envs`` per call on ``"vec_env"``.
    ``StopTrainingOnMaxEpisodes`` counts ``dones`` and stops at the episode that reaches
    its limit on every path (the population in flight is then dropped).
    """

    # "MultiInputPolicy" is SB3's name for Dict observations; every policy here reads a Dict as its flat x
    policy_aliases: ClassVar[dict[str, type[SearchPolicy]]] = {"LinearPolicy": LinearPolicy, "MlpPolicy": MlpPolicy,
                                                               "MultiInputPolicy": MlpPolicy}
    supported_action_spaces: ClassVar[tuple[type[spaces.Space], ...]] = ACTION_SPACES
    policy: SearchPolicy
    #: the core config of the method's hyperparameters (``CEMConfig``, ``LSRSConfig``)
    _config_class: ClassVar[type]
    #: the core ask/tell searcher (``CEMSearcher``, ``LSRSSearcher``) and its attribute holding the current solution
    _searcher_class: ClassVar[type]
    _solution_name: ClassVar[str]
    #: the hyperparameters that may be a schedule of the progress remaining (the config holds their value)
    _schedules: ClassVar[tuple[str, ...]] = ()
    #: the hyperparameter that is SB3's ``learning_rate`` (logged, scheduled); None: 0
    _learning_rate_name: ClassVar[str | None] = None

    def _init_search(self, arguments: dict[str, Any], options: dict[str, Any]) -> None:
        """The constructor of CEM and LSRS, from the arguments of their ``__init__`` (its ``locals()``) and
        the keywords it took in ``**options`` (:class:`SearchArguments`, defaults :data:`SEARCH_ARGUMENT_DEFAULTS`).

        Invalid hyperparameters fail before any env is built: :func:`pg_ext.sb3._env.check_options`
        checks the SB3 side's, the core config (:meth:`_config`, a schedule at its start value)
        the method's, then the evaluation options are checked. Each of the method's hyperparameters
        becomes an attribute, its value as the config checked it (a schedule stays the schedule
        given), and so does each evaluation option; then the policy and searcher are built unless
        ``_init_setup_model=False``.
        """
        arguments = {**arguments, **keyword_arguments(type(self), options, SEARCH_ARGUMENT_DEFAULTS)}
        check_options(type(self).__name__, **{name: arguments[name] for name in _CHECKED_OPTIONS})
        config = self._config(1.0, arguments)
        fields = {f.name for f in dataclasses.fields(config)}
        hyperparameters = {name: (value if name in self._schedules and callable(value) else getattr(config, name))
                           for name, value in arguments.items() if name in fields}
        # The env is attached below, not by BaseAlgorithm: SB3 asserts finite Box bounds,
        # and the LQR task's controls are unbounded (clipping is skipped where bounds are infinite).
        super().__init__(
            arguments["policy"],
            None,
            learning_rate=hyperparameters[self._learning_rate_name] if self._learning_rate_name else 0.0,
            support_multi_env=True,
            **base_algorithm_arguments(arguments),
        )
        if self.device.type != "cpu":
            if str(arguments["device"]) != "auto":
                warnings.warn(f"{type(self).__name__} evaluates populations on the CPU; "
                              f"device={arguments['device']!r} is ignored")
            self.device = th.device("cpu")
        self._check_evaluation_options(**{name: arguments[name] for name in _EVALUATION_OPTIONS})
        for name, value in hyperparameters.items():
            setattr(self, name, value)
        for name in _EVALUATION_OPTIONS:
            setattr(self, name, arguments[name])
        self._searcher = None
        self._search_state: dict[str, Any] | None = None  # only set while saving / loading
        if arguments["env"] is not None:
            self._attach_env(arguments["env"])
            self._check_workers()
        if arguments["_init_setup_model"]:
            self._setup_model()

    @staticmethod
    def _check_evaluation_options(n_workers: int, envs_per_worker: int, worker_env, worker_timeout: float | None,
                                  backend: str, ray_address: str | None, evaluation: str) -> None:
        if evaluation not in EVALUATION_MODES:
            raise ValueError(f"evaluation must be one of {EVALUATION_MODES}; got {evaluation!r}")
        if n_workers < 0 or envs_per_worker < 1:
            raise ValueError(f"n_workers must be >= 0 and envs_per_worker >= 1; got {n_workers}, {envs_per_worker}")
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}; got {backend!r}")
        if backend == "ray":
            require_ray()
            check_address(ray_address)
        elif ray_address is not None:
            raise ValueError(f"ray_address={ray_address!r} is for backend='ray'; this model's backend is {backend!r}")

    def _config(self, progress_remaining: float = 1.0, values: dict[str, Any] | None = None):
        """The core config (:attr:`_config_class`) of the hyperparameters in ``values`` (default: this
        model's attributes), the schedules among them evaluated at ``progress_remaining``."""
        values = vars(self) if values is None else values
        fields = {f.name: values[f.name] for f in dataclasses.fields(self._config_class)}
        for name in self._schedules:
            if callable(fields[name]):
                fields[name] = fields[name](progress_remaining)
        return self._config_class(**fields)

    # ---- env -------------------------------------------------------------------------

    def _attach_env(self, env: GymEnv | str) -> None:
        if isinstance(env, str) and self.worker_env is None:
            self.worker_env = env  # workers build their envs from the same id
        attach_env(self, env)

    def _uses_workers(self) -> bool:
        """Whether populations go to workers that build their own envs (processes or Ray actors)."""
        return self.n_workers > 1 or getattr(self, "backend", "local") == "ray"

    def _check_workers(self) -> None:
        if self._uses_workers():
            name = type(self).__name__
            if self.worker_env is None:
                raise ValueError(
                    f"{name}(n_workers={self.n_workers}, backend={getattr(self, 'backend', 'local')!r}) evaluates in "
                    "workers, which build "
                    "their own envs, "
                    "and a VecEnv instance cannot be sent to them: pass env as a pg_ext task id or gymnasium id "
                    "(e.g. 'mujoco/Swimmer-v5'), or give worker_env=<id or picklable env factory>; "
                    "or use n_workers=1 to evaluate on this VecEnv"
                )
            if self._vec_normalize_env is not None:
                raise ValueError(
                    f"{name}(n_workers={self.n_workers}): worker processes cannot apply the VecNormalize of this env; "
                    "use normalize_observations=True (ARS's state normalisation) or n_workers=1"
                )

    @classmethod
    def load(cls, path, env: GymEnv | str | None = None, device: th.device | str = "auto", custom_objects=None,
             print_system_info: bool = False, force_reset: bool = True, **kwargs):
        """SB3's ``load`` (task and gymnasium ids too, another algorithm's file refused); the search state comes back."""
        model = super().load(path, env=env, device=device, custom_objects=custom_objects,
                             print_system_info=print_system_info, force_reset=force_reset, **kwargs)
        if isinstance(env, str) and model.worker_env is None:
            model.worker_env = env  # workers build their envs from the id, as in the constructor
        return model

    def _task_name(self) -> str:
        if isinstance(self.worker_env, str):
            return self.worker_env
        try:
            spec = self.env.get_attr("spec", indices=[0])[0]
            if spec is not None:
                return spec.id
        except Exception:  # noqa: BLE001 - a name for messages only
            pass
        return type(self.env).__name__

    # ---- model -----------------------------------------------------------------------

    def _make_searcher(self, theta: np.ndarray, obs_dim: int, seed: int):
        """The core searcher (:attr:`_searcher_class`: ``LSRSSearcher`` or ``CEMSearcher``) starting at ``theta``."""
        return self._searcher_class(theta, obs_dim, self._config(1.0), seed=seed)

    def _set_solution(self, theta: np.ndarray) -> None:
        """Move the search to ``theta`` (after ``set_parameters``)."""
        setattr(self._searcher, self._solution_name, np.asarray(theta, dtype=np.float64).copy())

    def _before_ask(self) -> None:
        """Refresh the searcher's config: the hyperparameters (schedules evaluated now) are the attributes',
        so changes after ``load()`` apply."""
        self._searcher.config = self._config(self._current_progress_remaining)

    @abstractmethod
    def _record(self, info: dict[str, float], result: PopulationResult) -> None:
        """Log one population's ``train/*`` keys."""

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.policy = self.policy_class(self.observation_space, self.action_space, **self.policy_kwargs)
        if not isinstance(self.policy, SearchPolicy):
            raise ValueError(f"{type(self).__name__} needs a pg_ext.sb3.policies.SearchPolicy; got {self.policy_class}")
        self.policy = self.policy.to(self.device)
        theta = np.zeros(self.policy.n_params) if self.zero_policy else self.policy.get_flat_parameters()
        # with seed=None the searcher's seed comes from numpy's global generator, as SB3 seeds its envs
        search_seed = self.seed if self.seed is not None else int(np.random.randint(0, 2**31 - 1))
        self._searcher = self._make_searcher(theta, self.policy.observation_encoder.dim, search_seed)
        if self._search_state is not None:  # load(): the saved theta / mean, std, iteration, statistics
            self._searcher.load_state_dict(self._search_state)
            self._search_state = None
        self._sync_policy()

    def _sync_policy(self) -> None:
        """Make the SB3 policy the current solution, with the normalisation the next population uses."""
        self.policy.set_flat_parameters(solution_of(self._searcher))
        normalizer = self._searcher.normalizer()
        if normalizer is None:
            self.policy.set_observation_normalization(None, None)
        else:
            self.policy.set_observation_normalization(normalizer.mean, normalizer.std)

    @property
    def searcher(self):
        """The core ask/tell searcher (:mod:`pg_ext.core.searchers`) holding the search state."""
        return self._searcher

    # ---- save / load -----------------------------------------------------------------

    def set_parameters(self, load_path_or_dict, exact_match: bool = True, device: th.device | str = "auto") -> None:
        """SB3's ``set_parameters``; the search then continues from the policy's new parameters.

        When the policy's parameters are the current solution already (as in ``load``), the
        searcher keeps its float64 copy, so continued training stays exact.
        """
        super().set_parameters(load_path_or_dict, exact_match=exact_match, device=device)
        theta = self.policy.get_flat_parameters()
        if not np.array_equal(theta, solution_of(self._searcher).astype(np.float32).astype(np.float64)):
            self._set_solution(theta)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_searcher"]

    def save(self, path, exclude=None, include=None) -> None:
        """SB3's ``save``; the searcher's state (theta or mean and std, iteration, observation statistics) goes with it,
        and the name of the algorithm, which ``load`` checks."""
        self._search_state = self._searcher.state_dict()
        try:
            super().save(path, exclude=exclude, include=include)
        finally:
            self._search_state = None

    # ---- learning --------------------------------------------------------------------

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, _TimestepProgressBar()])
        callback.init_callback(self)
        return callback

    def _evaluation_path(self) -> str:
        if self._uses_workers():
            return "processes"
        plain = type(self.env) is DummyVecEnv
        if self.evaluation == "auto":
            return "envs" if plain else "vec_env"
        if self.evaluation == "envs" and not plain:
            raise ValueError(
                f"evaluation='envs' steps the sub-envs of a plain DummyVecEnv; this env is {type(self.env).__name__}"
                " (use evaluation='vec_env' or 'auto')"
            )
        return self.evaluation

    def learn(
        self: SelfPopulationAlgorithm,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfPopulationAlgorithm:
        """Search for ``total_timesteps`` env steps (finishing the population in progress), as SB3's ``learn``.

        :param total_timesteps: env steps to train on (a lower bound: the last population is completed)
        :param callback: callback(s) called at every step; returning False stops training
        :param log_interval: iterations (populations) between two logger dumps
        :param tb_log_name: the name of the run for TensorBoard (None: the algorithm's, ``"CEM"`` or ``"LSRS"``)
        :param reset_num_timesteps: whether to reset ``num_timesteps`` (and the episode buffers)
        :param progress_bar: display a tqdm/rich progress bar
        :return: the trained model
        """
        self._check_workers()
        if tb_log_name is None:
            tb_log_name = algorithm_name(type(self))
        total_timesteps, callback = self._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name,
                                                      progress_bar)
        callback.on_training_start(locals(), globals())
        path = self._evaluation_path()
        head = self.policy.make_head()
        task = self._task_name()
        pool = None
        if path == "processes":
            pool = self._make_pool(head, task)
            evaluator = pool
        elif path == "envs":
            evaluator = InProcessEvaluator(self.env.envs, head, task)
        else:
            evaluator = VecEnvEvaluator(self.env, head, task)
        try:
            while self.num_timesteps < total_timesteps:
                self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
                if not self._iteration(path, evaluator, callback):
                    break
                if log_interval is not None and self._n_updates % log_interval == 0:
                    self.dump_logs()
        finally:
            if pool is not None:
                pool.close()
        callback.on_training_end()
        return self

    def _make_pool(self, head, task: str):
        """The workers of the ``"processes"`` path: local processes or, with ``backend="ray"``, Ray actors."""
        spaces_ = (self.observation_space, self.action_space)
        if getattr(self, "backend", "local") == "ray":
            return RayEvaluator(self.worker_env, head, max(self.n_workers, 1), self.envs_per_worker, task,
                                address=self.ray_address, timeout=self.worker_timeout, spaces=spaces_)
        return ProcessPoolEvaluator(self.worker_env, head, self.n_workers, self.envs_per_worker, task,
                                    timeout=self.worker_timeout, spaces=spaces_)

    def _iteration(self, path: str, evaluator, callback: BaseCallback) -> bool:
        """One population through core's :func:`~pg_ext.core.population.run_iteration`: ask, evaluate
        (calling the callback: ``on_rollout_start``, ``on_step`` with its ``locals`` per env step or
        VecEnv step, ``on_rollout_end``), tell. False: a callback asked to stop (the searcher stays
        at the last complete population)."""
        episodes = self.episodes_per_candidate

        def on_pool_steps(steps: PoolSteps) -> bool:
            # "envs": one call per env step, its locals that step's, as a VecEnv of one env would give them
            # row k of these is a view of shape (1, ...): cheaper than slicing per step
            rewards, dones = np.asarray(steps.rewards)[:, None], np.asarray(steps.dones)[:, None]
            all_actions, observations, infos = steps.actions[:, None], steps.observations, steps.infos
            for k in range(len(steps)):
                self.num_timesteps += 1
                actions = all_actions[k]
                callback.update_locals({"new_obs": _batch_of_one(observations[k]), "rewards": rewards[k],
                                        "dones": dones[k], "infos": infos[k:k + 1], "actions": actions,
                                        "clipped_actions": actions})
                if not callback.on_step():
                    return False
            return True

        def on_vec_step(step_locals: dict[str, Any]) -> bool:
            self.num_timesteps += step_locals["n_envs"]
            self._update_info_buffer(step_locals["infos"], step_locals["dones"])
            callback.update_locals(step_locals)
            return callback.on_step()

        def evaluate(population: Population, seeds: np.ndarray, normalizer: Normalizer | None) -> PopulationResult:
            callback.on_rollout_start()
            if path == "vec_env":
                result = evaluator.evaluate(population, episodes, seeds, normalizer, self.reward_offset, on_vec_step)
            elif path == "envs":
                result = evaluator.evaluate(population, episodes, seeds, normalizer, self.reward_offset, None,
                                            on_pool_steps)
            else:
                result = evaluator.evaluate(population, episodes, seeds, normalizer, self.reward_offset)
            episode_infos = [self._episode_info(job) for job in result.job_results] if path != "vec_env" else []
            # the workers ran the steps; the callback sees them now, one call per env step, episode by episode
            if path == "processes" and not self._replay_episodes(result, episode_infos, callback):
                raise EvaluationStopped(0)
            if path != "vec_env":
                # as Monitor would report them (also episodes a time limit of the search or a divergence cut short)
                self._update_info_buffer([{"episode": info} for info in episode_infos])
            callback.on_rollout_end()
            return result

        try:
            outcome = run_iteration(self._searcher, evaluate, before_ask=self._before_ask)
        except EvaluationStopped:
            return False
        info, result = outcome.info, outcome.result
        self._n_updates += 1
        self._sync_policy()
        self.logger.record("train/iteration", self._searcher.iteration)
        self.logger.record("train/return_std", float(result.finite_returns.std()))
        self.logger.record("train/diverged", info["diverged"])  # candidates whose rollout blew up
        if isinstance(evaluator, RayEvaluator):  # what crossed the network for this population
            self.logger.record("train/bytes_sent", evaluator.last_bytes_sent)
            self.logger.record("train/bytes_received", evaluator.last_bytes_received)
        self._record(info, result)
        return True

    def _episode_info(self, job: JobResult) -> dict[str, float]:
        """A finished episode as Monitor's ``info["episode"]`` (return, length, seconds since ``learn`` began)."""
        return {"r": round(float(job.episode_return), 6), "l": int(job.length),
                "t": round(time.time() - self.start_time / 1e9, 6)}

    def _replay_episodes(self, result: PopulationResult, episode_infos: list[dict[str, float]],
                         callback: BaseCallback) -> bool:
        """The "processes" path: ``on_step`` once per env step the workers took, episode by episode in job order.

        The workers send back each episode's return, length and last observation, not its
        steps, so the locals are what those tell (see :class:`PopulationAlgorithm`):
        ``dones`` exact, ``infos`` empty but at an episode's last step (its Monitor-style
        ``"episode"``, ``"terminal_observation"``, ``"TimeLimit.truncated"``), ``rewards`` the
        episode's mean reward at every step (they sum to its return), ``new_obs`` the episode's
        last observation at every step (a stand-in before the last), no ``actions``. False: a
        callback asked to stop.
        """
        not_done, done = np.zeros(1, dtype=bool), np.ones(1, dtype=bool)
        for job, episode in zip(result.job_results, episode_infos):
            length = int(job.length)
            if length == 0:
                continue
            new_obs = _batch_of_one(job.final_obs)
            rewards = np.array([job.episode_return / length])
            step_locals = {"new_obs": new_obs, "rewards": rewards, "dones": not_done, "infos": [{}]}
            callback.update_locals(step_locals)
            for t in range(length):
                self.num_timesteps += 1
                if t == length - 1:
                    last = {"episode": episode, "terminal_observation": job.final_obs,
                            "TimeLimit.truncated": bool(job.truncated)}
                    callback.update_locals({"dones": done, "infos": [last]})
                if not callback.on_step():
                    return False
        return True

    def dump_logs(self) -> None:
        """Write rollout/*, train/* and time/* to the logger."""
        elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        fps = int((self.num_timesteps - self._num_timesteps_at_start) / elapsed)
        self.logger.record("time/iterations", self._n_updates, exclude="tensorboard")
        if self.ep_info_buffer is not None and len(self.ep_info_buffer) > 0:
            self.logger.record("rollout/ep_rew_mean", safe_mean([ep["r"] for ep in self.ep_info_buffer]))
            self.logger.record("rollout/ep_len_mean", safe_mean([ep["l"] for ep in self.ep_info_buffer]))
        self.logger.record("time/fps", fps)
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)
