"""The piece PG and QVAC share on Stable-Baselines3: :class:`EpisodicOnPolicyAlgorithm`, an
``OnPolicyAlgorithm`` whose rollouts are whole episodes, with its buffer
(:class:`EpisodeBuffer` of :class:`Segment` s) and its random stream (:class:`TorchRNG`).
``pg.py`` (:class:`~pg_ext.sb3.pg.PG`) and ``qvac.py`` (:class:`~pg_ext.sb3.qvac.QVAC`) build on it.

Why whole episodes, and not SB3's ``RolloutBuffer``: the buffer of A2C/PPO holds a fixed
``n_steps`` per env, cut wherever the rollout happens to stop, with episode starts in
between. The likelihood-ratio estimators need trajectories: R(tau) of (8.8) and the
summed score g(tau) of (8.9) are sums over one whole episode, and the optimal baseline
of 8.3.1 (example 2) weighs each trajectory by its own g_i(tau)^2. So each update here

1. reseeds and resets the VecEnv (seeds drawn from the algorithm's own generator), so
   every trajectory starts at x_0;
2. steps it ``n_steps`` times; every episode that *starts* within those steps is
   *counted*, and the rollout goes on until each counted episode has ended (a
   termination or the time limit), however long that takes;
3. hands the counted episodes to the update as a padded
   :class:`pg_ext.core.score.TrajectoryBatch` ``(n, T)`` with a mask.

Episodes that start after step ``n_steps`` (an env that finished early while another
completes its episode) are not counted: waiting for them would favour short episodes.
Their transitions are kept as uncounted segments, which TD fits (QVAC's critics, PG's
``"value"`` baseline) may use. Every env step is counted in ``num_timesteps`` and seen by
the callbacks (one ``on_step`` per VecEnv step), the discarded ones too.

The reset abandons the uncounted episodes still running, so a ``Monitor`` must allow
early resets (its default; SB3's ``make_vec_env`` keeps it).

The reset at each update is also what makes ``save``/``load`` exact: an update depends
only on the parameters, the optimizer states and the generator state, all of which are
saved, so training continued after ``load`` equals uninterrupted training for the same
seed. Actions are sampled with that generator (not torch's global one) for the same reason.

The price: an update holds at least one whole episode per env, so the update rate is
bounded by the episode length (one update per 200 steps per env on Pendulum), where A2C
updates every few steps.

Estimators that need no whole trajectories (QVAC's TD critics and its advantage q - v)
may instead set ``whole_episodes = False``: each rollout is then exactly ``n_steps``
VecEnv steps, episodes run on across updates as in A2C, no reset between updates, and
the pieces of episodes are segments that bootstrap at the cut. The env's state is not
part of a saved model, so in that mode (as with SB3's own algorithms) training continued
after ``load`` is not bit-identical to uninterrupted training.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.utils import get_device, obs_as_tensor
from stable_baselines3.common.vec_env import VecEnv

from pg_ext.core.critics import batch_next_actions
from pg_ext.core.score import (
    ParamLayout,
    TrajectoryBatch,
    set_ascent_grad,
)
from pg_ext.core.validation import keyword_arguments, validate_pg_hyperparameters

from ._env import (
    SB3_ARGUMENT_DEFAULTS,
    TaskIdsAndSavedBy,
    attach_env,
    base_algorithm_arguments,
    check_options,
)
from .ac_policies import (
    GAUSSIAN,
    ActorPolicy,
    CnnActorPolicy,
    LinearActorPolicy,
    MlpActorPolicy,
    MultiInputActorPolicy,
    check_policy_spaces,
)

__all__ = ["EpisodeBuffer", "EpisodicOnPolicyAlgorithm", "Segment", "TorchRNG"]

SelfEpisodic = TypeVar("SelfEpisodic", bound="EpisodicOnPolicyAlgorithm")

# the docs of PG's and QVAC's spaces and of SB3's own arguments (one text for both classes)
ACTOR_SPACES_DOC = """Spaces: those of SB3's A2C and PPO -- actions ``Box`` (any shape), ``Discrete``,
    ``MultiDiscrete``, ``MultiBinary``; observations the same and ``Dict`` (the docs'
    "Can I use?" table).
    ``Box`` of any shape (the actor's Gaussian is over the flattened action, reshaped for the
    env); ``MultiBinary`` actions of one dimension only (SB3's refusal: flatten a
    multi-dimensional one); ``Dict`` observations with ``"MultiInputPolicy"`` (or
    ``"LinearPolicy"``), not nested; ``Tuple`` spaces are refused. ``"LinearPolicy"`` takes
    every space in the table: it is linear in the flat observation"""

# SB3's own arguments, as PG and QVAC take them
ACTOR_SB3_PARAMS_DOC = """:param stats_window_size: episodes averaged in ``rollout/ep_rew_mean``
    :param tensorboard_log: the tensorboard log directory (None: no tensorboard)
    :param policy_kwargs: passed to the policy (``net_arch``, ``activation_fn``,
        ``log_std_init``, ``ortho_init``, ``features_extractor_class``, ``features_extractor_kwargs``,
        ``normalize_images``, ``optimizer_class``, ``optimizer_kwargs``)
    :param verbose: 0 silent, 1 info, 2 debug
    :param seed: seed of the initialisation and of the algorithm's generator
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks at construction"""

# an episode in progress that has not ended this many VecEnv steps after the cut-off is
# taken to have no time limit
_MAX_WAIT_STEPS = 100_000

#: the hyperparameters of PG's and QVAC's constructors that :class:`EpisodicOnPolicyAlgorithm` handles itself
SHARED_HYPERPARAMETERS = ("learning_rate", "n_steps", "gamma", "ent_coef", "max_grad_norm", "n_critic_epochs",
                          "critic_batch_size")
# those of them SB3's OnPolicyAlgorithm.__init__ takes (and sets)
_ON_POLICY_HYPERPARAMETERS = ("learning_rate", "n_steps", "gamma", "ent_coef", "max_grad_norm")


def _entry(obs, i: int):
    """Env ``i``'s observation in a VecEnv's batch (an array, or a dict of arrays for a Dict space)."""
    return {k: v[i] for k, v in obs.items()} if isinstance(obs, dict) else obs[i]


def _finite(obs) -> bool:
    """Every entry of an observation (an array, a number, or a dict of them) is finite."""
    if isinstance(obs, dict):
        return all(_finite(v) for v in obs.values())
    return bool(np.isfinite(np.asarray(obs, dtype=np.float64)).all())


# --------------------------------------------------------------------------- random stream


class TorchRNG:
    """A CPU ``torch.Generator`` with ``state_dict``/``load_state_dict``, so that SB3's
    ``save``/``load`` and ``get_parameters``/``set_parameters`` carry its state.

    Its state dict behaves as a module's does in SB3's ``set_parameters``: one entry,
    ``"state"`` (the generator's state, a uint8 tensor on ``device``); ``load_state_dict``
    with ``strict=True`` raises ``RuntimeError`` on a missing or unexpected key, with
    ``strict=False`` (SB3's ``exact_match=False``) it loads what is there and leaves the
    state as it is if ``"state"`` is missing.

    :param seed: initial seed; None draws one from the OS
    :param device: where :meth:`state_dict` puts the state (the generator stays on the CPU),
        the algorithm's device, as for its other saved tensors
    """

    _KEYS = ("state",)

    def __init__(self, seed: int | None = None, device: th.device | str = "cpu"):
        self.generator = th.Generator(device="cpu")
        self.device = th.device(device)
        if seed is None:
            seed = int(np.random.SeedSequence().generate_state(1, dtype=np.uint64)[0] >> 1)
        self.generator.manual_seed(int(seed))

    def state_dict(self) -> dict[str, th.Tensor]:
        return {"state": self.generator.get_state().to(self.device)}

    def load_state_dict(self, state_dict: dict[str, th.Tensor], strict: bool = True) -> None:
        missing = [k for k in self._KEYS if k not in state_dict]
        unexpected = [k for k in state_dict if k not in self._KEYS]
        if strict and (missing or unexpected):
            raise RuntimeError(f"Error(s) in loading state_dict for TorchRNG: missing keys {missing}, "
                               f"unexpected keys {unexpected}")
        if "state" in state_dict:
            self.generator.set_state(state_dict["state"].detach().cpu().to(th.uint8))

    def randint(self, high: int) -> int:
        return int(th.randint(0, int(high), (1,), generator=self.generator))

    def permutation(self, n: int) -> th.Tensor:
        return th.randperm(int(n), generator=self.generator)


# --------------------------------------------------------------------------- buffer


@dataclass
class Segment:
    """One env's stretch of one episode within a rollout.

    :param obs: ``(T, d)`` observations x_0 .. x_{T-1}, flat (the policy's
        :meth:`~pg_ext.sb3.ac_policies.ActorPolicy.flat_obs`: preprocessed, flattened, a
        ``Dict``'s entries concatenated)
    :param actions: ``(T, m)`` the sampled (unclipped, flattened) actions; Discrete: the index as
        a float; MultiDiscrete: the indices; MultiBinary: the bits
    :param rewards: ``(T,)``
    :param final_obs: ``(d,)`` the flat observation after the last action: the terminal
        observation if the episode ended, else where the rollout stopped
    :param terminated: the episode ended in a termination (no bootstrap after it)
    :param complete: the episode ended (termination or time limit) in this rollout
    :param counted: the episode started before the cut-off (see the module docstring)
    :param env_index: which env of the VecEnv
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    final_obs: np.ndarray
    terminated: bool
    complete: bool
    counted: bool
    env_index: int

    def __len__(self) -> int:
        return len(self.rewards)


class EpisodeBuffer:
    """The segments of one rollout of :class:`EpisodicOnPolicyAlgorithm`.

    Unlike SB3's ``RolloutBuffer`` it has no fixed size: it holds whole episodes of any
    length, and builds the padded ``(n, T)`` batch of :class:`TrajectoryBatch` or the flat
    transitions of the TD losses from them.

    :param device: where batches are built
    """

    def __init__(self, device: th.device | str = "auto"):
        self.device = get_device(device)
        self.segments: list[Segment] = []

    def reset(self) -> None:
        self.segments = []

    def add_segment(self, segment: Segment) -> None:
        if len(segment):
            self.segments.append(segment)

    def size(self) -> int:
        return sum(len(s) for s in self.segments)

    def select(self, counted_only: bool) -> list[Segment]:
        return [s for s in self.segments if s.counted] if counted_only else list(self.segments)

    @property
    def n_episodes(self) -> int:
        """Number of counted (whole) episodes."""
        return len(self.select(True))

    def padded(self, counted_only: bool = True, dtype: th.dtype = th.float32) -> dict[str, th.Tensor]:
        """Segments as padded tensors: ``obs`` (n, T, d), ``actions`` (n, T, m), ``rewards`` (n, T),
        ``mask`` (n, T), ``final_obs`` (n, d), ``terminated`` (n,) bool, ``lengths`` (n,) long."""
        segs = self.select(counted_only)
        if not segs:
            raise ValueError("the rollout holds no episode")
        n, T = len(segs), max(len(s) for s in segs)
        d, m = segs[0].obs.shape[1], segs[0].actions.shape[1]
        obs = np.zeros((n, T, d), np.float64)
        actions = np.zeros((n, T, m), np.float64)
        rewards = np.zeros((n, T), np.float64)
        mask = np.zeros((n, T), np.float64)
        for i, s in enumerate(segs):
            L = len(s)
            obs[i, :L], actions[i, :L], rewards[i, :L], mask[i, :L] = s.obs, s.actions, s.rewards, 1.0
        as_t = lambda x: th.as_tensor(x, dtype=dtype, device=self.device)  # noqa: E731
        return dict(
            obs=as_t(obs), actions=as_t(actions), rewards=as_t(rewards), mask=as_t(mask),
            final_obs=as_t(np.stack([s.final_obs for s in segs])),
            terminated=th.as_tensor([s.terminated for s in segs], dtype=th.bool, device=self.device),
            lengths=th.as_tensor([len(s) for s in segs], dtype=th.long, device=self.device),
        )

    def trajectory_batch(self, values: th.Tensor | None = None, dtype: th.dtype = th.float32) -> TrajectoryBatch:
        """The counted episodes as a :class:`TrajectoryBatch` ``(n, T)`` with its padding mask."""
        p = self.padded(True, dtype)
        return TrajectoryBatch(p["obs"], p["actions"], p["rewards"], p["mask"], values, dtype=dtype, device=self.device)


# --------------------------------------------------------------------------- base algorithm


class EpisodicOnPolicyAlgorithm(TaskIdsAndSavedBy, OnPolicyAlgorithm):
    """An ``OnPolicyAlgorithm`` that collects whole episodes (see the module docstring) and
    trains a stochastic actor (:class:`pg_ext.sb3.ac_policies.ActorPolicy`).

    ``OnPolicyAlgorithm``, not ``BaseAlgorithm``: its ``learn`` loop (collect, log, train),
    ``dump_logs`` and callback handling fit as they are; only its ``RolloutBuffer`` does
    not, so :meth:`_setup_model` builds an :class:`EpisodeBuffer` instead and
    :meth:`collect_rollouts` fills it with whole episodes.

    Subclasses implement :meth:`train` and may add critics (:meth:`_setup_critics`). Their
    constructor takes the arguments below (with these meanings) and its method's own
    hyperparameters, and hands them all to :meth:`_init_method`.

    :param policy: the policy (``"MlpPolicy"``, ``"MultiInputPolicy"`` for Dict observations,
        ``"CnnPolicy"``, ``"LinearPolicy"`` or an ``ActorPolicy`` class)
    :param env: the environment: a VecEnv, a gym env, a gymnasium id or a pg_ext task id
    :param learning_rate: the actor's learning rate, or a schedule of the progress remaining
    :param n_steps: VecEnv steps per update after which no new episode is counted; the
        episodes in progress are then run to their end, so an update holds at least
        ``n_steps * n_envs`` env steps, in whole episodes
    :param gamma: discount factor
    :param ent_coef: weight of the policy's entropy, added to the ascent direction
    :param max_grad_norm: clip the actor's gradient to this norm (None: no clipping)
    :param n_critic_epochs: passes of SGD over the rollout's transitions per update, for
        each critic (warm-started from the previous update)
    :param critic_batch_size: minibatch size of the critics' SGD
    :param stats_window_size: episodes averaged in ``rollout/ep_rew_mean``
    :param tensorboard_log: the tensorboard log directory (None: no tensorboard)
    :param policy_kwargs: passed to the policy: ``net_arch``, ``activation_fn``,
        ``log_std_init``, ``ortho_init``, ``features_extractor_class``, ``features_extractor_kwargs``,
        ``normalize_images``, ``optimizer_class``, ``optimizer_kwargs``
    :param verbose: 0 silent, 1 info, 2 debug
    :param seed: seed of the policy's initialisation and of the algorithm's generator
        (action sampling, env reset seeds, critic minibatches)
    :param device: ``"cpu"``, ``"cuda"`` or ``"auto"``
    :param _init_setup_model: build the networks at construction
    """

    policy: ActorPolicy
    rollout_buffer: EpisodeBuffer  # type: ignore[assignment]
    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpActorPolicy,
        "CnnPolicy": CnnActorPolicy,
        "MultiInputPolicy": MultiInputActorPolicy,
        "LinearPolicy": LinearActorPolicy,
    }
    _algorithm_name: ClassVar[str] = "PG"  # what save() records and load() checks
    # core's checks of the hyperparameters (pg_ext.core.validation); QVAC has its own table
    _validate: ClassVar = staticmethod(validate_pg_hyperparameters)

    def _init_method(self, arguments: dict[str, Any], sb3_arguments: dict[str, Any]) -> dict[str, Any]:
        """The constructor body PG and QVAC share, from the arguments of their ``__init__`` (its ``locals()``)
        and the keywords it took in ``**sb3_arguments`` (:class:`~pg_ext.sb3._env.SB3Arguments`, defaults
        :data:`~pg_ext.sb3._env.SB3_ARGUMENT_DEFAULTS`); returns all of them, defaults filled in.

        Invalid hyperparameters fail before any env is built: core checks the method's own
        (those not in :data:`SHARED_HYPERPARAMETERS`; :attr:`_validate`, then
        :meth:`_check_combinations`), then the shared ones, then
        :func:`pg_ext.sb3._env.check_options` the SB3 side's. Each hyperparameter becomes an
        attribute, its value as core checked it; ``critic_kwargs`` a copy. The caller builds the
        networks.
        """
        owner = type(self).__name__
        not_own = {*SHARED_HYPERPARAMETERS, "self", "__class__", "policy", "env", "critic_kwargs", "sb3_arguments"}
        own_given = {k: v for k, v in arguments.items() if k not in not_own}
        # an unknown keyword first, as Python itself would refuse it before the body runs
        arguments = {**arguments, **keyword_arguments(type(self), sb3_arguments, SB3_ARGUMENT_DEFAULTS)}
        own = self._validate(owner, **own_given)
        self._check_combinations(own)
        hp = self._validate(owner, **{name: arguments[name] for name in SHARED_HYPERPARAMETERS})
        check_options(owner, **{name: arguments[name] for name in ("stats_window_size", "seed", "verbose")})
        # The env is attached below, not by BaseAlgorithm, which asserts finite Box bounds:
        # lqr/dean's controls are unbounded (a Gaussian policy needs no bounds; clipping to
        # infinite bounds leaves the action as it is), and the space check must name the
        # algorithm in a ValueError.
        super().__init__(
            arguments["policy"],
            None,  # type: ignore[arg-type]
            **{name: hp[name] for name in _ON_POLICY_HYPERPARAMETERS},
            # A2C's pieces that whole-episode estimators do not use
            gae_lambda=1.0,
            vf_coef=0.0,
            use_sde=False,
            sde_sample_freq=-1,
            _init_setup_model=False,
            **base_algorithm_arguments(arguments),
        )
        if arguments["env"] is not None:
            self._attach_env(arguments["env"])
        self.n_critic_epochs = hp["n_critic_epochs"]
        self.critic_batch_size = hp["critic_batch_size"]
        self._n_updates = 0
        # whole-episode rollouts with a reset per update (see the module docstring);
        # False: fixed n_steps rollouts that carry episodes over, for transition-based updates
        self.whole_episodes = True
        for name, value in own.items():
            setattr(self, name, value)
        self.critic_kwargs = dict(arguments["critic_kwargs"] or {})
        return arguments

    def _check_combinations(self, hyperparameters: dict[str, Any]) -> None:
        """Raise ``ValueError`` for own hyperparameters (each valid) that do not go together (none here)."""

    # ---- set-up ------------------------------------------------------------------------

    def _attach_env(self, env: GymEnv | str) -> None:
        """What ``BaseAlgorithm.__init__`` does with an env, less its finite-bounds assertion."""
        attach_env(self, env)

    def _setup_model(self) -> None:
        check_policy_spaces(type(self).__name__, self.policy_class, self.observation_space, self.action_space)
        self._setup_lr_schedule()
        self.set_random_seed(self.seed)
        self.rng = TorchRNG(self.seed, device=self.device)
        self.rollout_buffer = EpisodeBuffer(device=self.device)
        if not (isinstance(self.policy_class, type) and issubclass(self.policy_class, ActorPolicy)):
            raise ValueError(f"{type(self).__name__} needs an ActorPolicy (a stochastic actor whose forward returns "
                             f"a torch distribution); got {getattr(self.policy_class, '__name__', self.policy_class)}")
        self.policy = self.policy_class(  # type: ignore[assignment]
            self.observation_space, self.action_space, self.lr_schedule, **self._policy_arguments()
        )
        self.policy = self.policy.to(self.device)
        self._setup_critics()

    def _policy_arguments(self) -> dict[str, Any]:
        """The policy's keyword arguments: ``policy_kwargs`` as given (a method may add its defaults here, not
        in ``policy_kwargs``, which SB3 saves and compares with the ``policy_kwargs`` given to ``load``)."""
        return dict(self.policy_kwargs)

    def _setup_critics(self) -> None:
        """Build the critics and their optimizers (none here)."""

    def set_random_seed(self, seed: int | None = None) -> None:
        """Seed python, numpy, torch, the action space, the env, and the algorithm's generator.

        :param seed: the seed (None: leave everything as it is)
        """
        super().set_random_seed(seed)
        if seed is not None and getattr(self, "rng", None) is not None:
            self.rng = TorchRNG(seed, device=self.device)

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer", "rng"], []

    def _make_critic(self, make, *dims: int) -> tuple[th.nn.Module, th.optim.Optimizer]:
        """A critic of kind ``critic`` on ``dims`` from core's ``make`` (``make_v_critic``, ``make_q_critic``)
        with its Adam optimizer (``critic_learning_rate``). Hidden sizes: ``critic_kwargs``'s, else the
        policy's :attr:`~pg_ext.sb3.ac_policies.ActorPolicy.critic_arch`, else [64, 64]."""
        arch = getattr(self.policy, "critic_arch", None)
        kw = {"hidden_sizes": [64, 64] if arch is None else list(arch), **self.critic_kwargs}
        critic = make(self.critic, *dims, **kw).to(self.device)
        return critic, th.optim.Adam(critic.parameters(), lr=self.critic_learning_rate)

    # ---- rollouts ----------------------------------------------------------------------

    def _env_label(self, env: VecEnv, index: int) -> str:
        try:
            spec = env.get_attr("spec", [index])[0]
            if spec is not None:
                return str(spec.id)
        except Exception:  # noqa: BLE001 - a label only
            pass
        return type(env.unwrapped).__name__ if hasattr(env, "unwrapped") else type(env).__name__

    def _check_finite(self, env: VecEnv, new_obs: np.ndarray, rewards: np.ndarray, infos: list[dict],
                      dones: np.ndarray, seed: int | None, rollout_step: int,
                      episode_steps: list[int]) -> None:
        if np.isfinite(rewards).all() and _finite(new_obs) and not any(
                dones[i] and not _finite(infos[i].get("terminal_observation", 0.0))
                for i in range(len(rewards))):
            return
        bad_r = ~np.isfinite(np.asarray(rewards, dtype=np.float64))
        obs = [infos[i].get("terminal_observation", _entry(new_obs, i)) if dones[i] else _entry(new_obs, i)
               for i in range(len(rewards))]
        bad_o = np.array([not _finite(o) for o in obs])
        if not (bad_r.any() or bad_o.any()):
            return
        i = int(np.flatnonzero(bad_r | bad_o)[0])
        what = f"reward {float(rewards[i])!r}" if bad_r[i] else "observation"
        raise ValueError(
            f"{type(self).__name__}: non-finite {what} from env {i} (task {self._env_label(env, i)}, reset seed "
            f"{'not reset this rollout' if seed is None else seed + i}) at step {episode_steps[i] + 1} of its "
            f"{'episode' if seed is not None else 'segment'} (rollout step {rollout_step}, "
            f"num_timesteps {self.num_timesteps})")

    def _flat_obs(self, obs) -> np.ndarray:
        """One env's observation (an array, or a dict of arrays) as the policy's flat observation ``(d,)``."""
        batch = {k: np.asarray(v)[None] for k, v in obs.items()} if isinstance(obs, dict) else np.asarray(obs)[None]
        with th.no_grad():
            return self.policy.flat_obs(obs_as_tensor(batch, self.device))[0].cpu().numpy()

    def collect_rollouts(  # type: ignore[override]
        self, env: VecEnv, callback: BaseCallback, rollout_buffer: EpisodeBuffer, n_rollout_steps: int
    ) -> bool:
        """Collect episodes with the current policy into ``rollout_buffer``.

        With ``whole_episodes`` (the default): reseeds and resets ``env``, steps it
        ``n_rollout_steps`` times, then until every episode started within those steps has
        ended (see the module docstring). Without: steps it exactly ``n_rollout_steps``
        times from where the last rollout stopped; an episode counts only if it both
        starts and ends within the rollout.

        :param env: the training VecEnv
        :param callback: called once per VecEnv step (``on_step``), and at the rollout's
            start and end
        :param rollout_buffer: the buffer to fill
        :param n_rollout_steps: VecEnv steps after which no new episode is counted
        :return: False if a callback stopped training (the partial rollout is then unused)
        """
        self.policy.set_training_mode(False)
        rollout_buffer.reset()
        n_envs = env.num_envs
        open_obs: list[list[np.ndarray]] = [[] for _ in range(n_envs)]
        open_act: list[list[np.ndarray]] = [[] for _ in range(n_envs)]
        open_rew: list[list[float]] = [[] for _ in range(n_envs)]
        if self.whole_episodes or self._last_obs is None:
            seed = self.rng.randint(2**31 - 1 - n_envs)
            env.seed(seed)
            obs = env.reset()
            counted = [True] * n_envs
        else:  # carry on: only envs at an episode's start begin a countable episode
            seed = None
            obs = self._last_obs
            counted = [bool(s) for s in self._last_episode_starts]
        gen = self.rng.generator
        clip = isinstance(self.action_space, spaces.Box)
        callback.on_rollout_start()

        n_steps = 0
        dones = np.ones(n_envs, dtype=bool)
        while n_steps < n_rollout_steps or (self.whole_episodes and any(counted)):
            if n_steps >= n_rollout_steps + _MAX_WAIT_STEPS:
                raise RuntimeError(
                    f"{type(self).__name__}: an episode has not ended {_MAX_WAIT_STEPS} VecEnv steps after the "
                    "rollout's cut-off; whole-episode rollouts need episodes that end (wrap the env in a TimeLimit)")
            with th.no_grad():
                flat_t = self.policy.flat_obs(obs_as_tensor(obs, self.device))
                actions_t = self.policy.sample(flat_t, gen)
            flat = flat_t.cpu().numpy()
            actions = actions_t.cpu().numpy()
            env_actions = self.policy.env_actions(actions)
            if clip:
                # the Gaussian is unbounded: clip for the env, keep the sample for the likelihood
                env_actions = np.clip(env_actions, self.action_space.low, self.action_space.high)
            new_obs, rewards, dones, infos = env.step(env_actions)
            self._check_finite(env, new_obs, rewards, infos, dones, seed, n_steps + 1,
                               [len(r) for r in open_rew])

            self.num_timesteps += n_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1

            # a batch's action row: the flattened Box action, the index (Discrete), the indices, the bits
            stored = actions.reshape(n_envs, -1)
            if not np.issubdtype(stored.dtype, np.floating):
                stored = stored.astype(np.float64)
            for i in range(n_envs):
                open_obs[i].append(flat[i])
                open_act[i].append(np.asarray(stored[i]))
                open_rew[i].append(float(rewards[i]))
                if dones[i]:
                    truncated = bool(infos[i].get("TimeLimit.truncated", False))
                    final = self._flat_obs(infos[i].get("terminal_observation", _entry(new_obs, i)))
                    rollout_buffer.add_segment(Segment(
                        np.stack(open_obs[i]), np.stack(open_act[i]), np.asarray(open_rew[i]), final,
                        terminated=not truncated, complete=True, counted=counted[i], env_index=i))
                    open_obs[i], open_act[i], open_rew[i] = [], [], []
                    counted[i] = n_steps < n_rollout_steps
            obs = new_obs

        for i in range(n_envs):  # episodes still running at the end: uncounted segments
            if open_rew[i]:
                rollout_buffer.add_segment(Segment(
                    np.stack(open_obs[i]), np.stack(open_act[i]), np.asarray(open_rew[i]),
                    self._flat_obs(_entry(obs, i)),
                    terminated=False, complete=False, counted=False, env_index=i))
        self._last_obs = obs  # type: ignore[assignment]
        self._last_episode_starts = dones
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    # ---- shared pieces of train() -------------------------------------------------------

    def _transitions(self, counted_only: bool = False, next_actions: bool = False) -> dict[str, th.Tensor]:
        """The rollout's transitions, flat: ``obs``, ``actions``, ``rewards``, ``next_obs``,
        ``terminated``, ``ends`` (a segment's last step; segments follow each other in order),
        (and ``next_actions`` when asked: u_{k+1} from the batch, (8.14), and for
        a segment's last transition a fresh sample of the policy at its final observation).

        A segment that ends by the time limit or by the rollout's end bootstraps from its
        final observation; only a termination stops the bootstrap.
        """
        p = self.rollout_buffer.padded(counted_only)
        mask, L = p["mask"] > 0, p["lengths"]
        n, T = mask.shape
        rows = th.arange(n, device=mask.device)
        next_obs = th.cat([p["obs"][:, 1:], th.zeros_like(p["obs"][:, :1])], dim=1)
        next_obs[rows, L - 1] = p["final_obs"]
        terminated = th.zeros(n, T, dtype=th.bool, device=mask.device)
        terminated[rows, L - 1] = p["terminated"]
        ends = th.zeros(n, T, dtype=th.bool, device=mask.device)
        ends[rows, L - 1] = True
        out = dict(obs=p["obs"][mask], actions=p["actions"][mask], rewards=p["rewards"][mask],
                   next_obs=next_obs[mask], terminated=terminated[mask], ends=ends[mask])
        if next_actions:
            final_u = self.policy.sample(p["final_obs"], self.rng.generator)
            final_u = final_u.reshape(n, -1).to(p["actions"].dtype)
            nxt, _ = batch_next_actions(p["actions"], final_u, lengths=L)
            out["next_actions"] = nxt[mask]
        return out

    def _sgd_epochs(self, n_items: int, step_fn, epochs: int | None = None,
                    batch_size: int | None = None) -> dict[str, float]:
        """``epochs`` (default ``n_critic_epochs``) shuffled passes over ``n_items`` in minibatches of
        ``batch_size`` (default ``critic_batch_size``); ``step_fn(idx)`` takes one SGD step on
        minibatch ``idx`` and returns its losses. Returns the mean losses."""
        epochs = self.n_critic_epochs if epochs is None else epochs
        batch_size = self.critic_batch_size if batch_size is None else batch_size
        sums: dict[str, float] = {}
        count = 0
        for _ in range(epochs):
            perm = self.rng.permutation(n_items).to(self.device)
            for start in range(0, n_items, batch_size):
                losses = step_fn(perm[start:start + batch_size])
                for k, v in losses.items():
                    sums[k] = sums.get(k, 0.0) + float(v)
                count += 1
        return {k: v / max(count, 1) for k, v in sums.items()}

    def _ascent_step(self, grad_J: th.Tensor, layout: ParamLayout, obs: th.Tensor) -> dict[str, float]:
        """Add the entropy bonus to the estimate grad_J, write -direction into ``.grad``
        (:func:`set_ascent_grad`), clip, and step the actor's optimizer. ``obs``: the batch's
        real observations (N, d), for the entropy."""
        params = [p for p in self.policy.parameters() if p.requires_grad]
        with th.set_grad_enabled(bool(self.ent_coef)):
            entropy = self.policy(obs).entropy().mean()
        direction = grad_J
        if self.ent_coef:
            # a Gaussian's entropy depends on log_std only: the other gradients are zero
            g_ent = th.autograd.grad(entropy, params, allow_unused=True)
            g_ent = [th.zeros_like(p) if g is None else g for p, g in zip(params, g_ent)]
            direction = grad_J + self.ent_coef * layout.flatten(dict(zip(layout.names, g_ent)))
        set_ascent_grad(self.policy, direction)
        grad_norm = float(direction.norm())
        if self.max_grad_norm is not None:
            th.nn.utils.clip_grad_norm_(params, self.max_grad_norm)
        self.policy.optimizer.step()
        info = {"entropy": float(entropy.detach()), "policy_grad_norm": grad_norm}
        if self.policy.kind == GAUSSIAN:
            info["std"] = float(self.policy.log_std.exp().mean().detach())
        return info

    def _record(self, values: dict[str, float]) -> None:
        for k, v in values.items():
            self.logger.record(f"train/{k}", v)

    def learn(
        self: SelfEpisodic,
        total_timesteps: int,
        callback=None,
        log_interval: int = 1,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfEpisodic:
        """Train for ``total_timesteps`` env steps (counted per env step, all envs).

        :param total_timesteps: env steps to train for (a rollout in progress completes)
        :param callback: a callback, a list of them, or None
        :param log_interval: dump the logs every this many updates
        :param tb_log_name: the run's name in tensorboard (default: the class name)
        :param reset_num_timesteps: start ``num_timesteps`` (and the logger) from 0
        :param progress_bar: show a progress bar (needs tqdm and rich)
        """
        return super().learn(total_timesteps=total_timesteps, callback=callback, log_interval=log_interval,
                             tb_log_name=tb_log_name or type(self).__name__, reset_num_timesteps=reset_num_timesteps,
                             progress_bar=progress_bar)
