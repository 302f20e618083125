"""PG's and QVAC's hyperparameters with their defaults, once: :class:`PGConfig`, :class:`QVACConfig`.

Both methods have two faces, an SB3 algorithm (:class:`pg_ext.sb3.PG`,
:class:`pg_ext.sb3.QVAC`) and TorchRL parts (``PGLoss``/``PGTrainer``,
``QVACLoss``/``QVACTrainer``/``QVACOptimizationStepper``). Each face takes its defaults
from the config here and restates none, so the two cannot drift apart (they did: QVAC's
consistency penalty was off with 8 samples on SB3 and 0.1 with 4 on TorchRL; PG weighed
steps alike with the reward-to-go on SB3 and by gamma^k with the whole-trajectory form
on TorchRL). The defaults are the SB3 classes' (the committed benchmark records were
made with them).

A config's fields carry SB3's names. TorchRL spells some quantities its own way
(``entropy_coeff``, ``clip_epsilon``) or splits them over a loss and a trainer;
:data:`PG_TORCHRL_NAMES` and :data:`QVAC_TORCHRL_NAMES` map each field to the TorchRL
argument that takes its default from it. Fields at the end of each config are TorchRL
arguments that the SB3 class does not expose: SB3 fixes them at these defaults (it uses
core's semi-gradient TD target, weighs q's and v's TD losses alike, lets the consistency
penalty move both critics).

Some settings look shared and are not, so they are not mapped: SB3's ``n_steps`` counts
VecEnv steps per env (PG's and QVAC's ``"episodes"`` rollouts then run each episode to its
end), TorchRL's ``frames_per_batch`` counts the frames of all envs, cut where the batch
ends; SB3's ``critic`` names a parameterisation, TorchRL takes the critic networks; SB3
fits PG's v critic in ``n_critic_epochs`` minibatch passes, ``PGTrainer`` takes one step on
``loss_value`` with the actor's; SB3's QVAC minibatches its critics (``critic_batch_size``)
and its actor (``actor_batch_size``) separately, ``QVACTrainer`` has one ``minibatch_size``
for both (None: whole-batch steps, the chapter's form).

Each config checks every field at construction with the rules of
:mod:`pg_ext.core.validation` (:func:`~pg_ext.core.validation.pg_rules`,
:func:`~pg_ext.core.validation.qvac_rules`), the rules the faces apply to the values they
are given, and stores them as plain Python values.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any
from collections.abc import Callable

from pg_ext.core.validation import validate_pg_hyperparameters, validate_qvac_hyperparameters

__all__ = [
    "FORM_OF_RETURNS",
    "PG_DEFAULTS",
    "PG_TORCHRL_NAMES",
    "QVAC_DEFAULTS",
    "QVAC_TORCHRL_NAMES",
    "PGConfig",
    "QVACConfig",
]

# SB3 PG's ``returns`` as core's (and PGLoss's) ``form`` of policy_gradient: (8.11)/(8.12) or (8.8)
FORM_OF_RETURNS = {"reward_to_go": "reward_to_go", "trajectory": "whole"}


def _validated(config, validate: Callable[..., dict[str, Any]], owner: str) -> None:
    """Check every field of a frozen config with core's rules and store the normalised values."""
    values = validate(owner, **{f.name: getattr(config, f.name) for f in fields(config)})
    for name, value in values.items():
        object.__setattr__(config, name, value)


@dataclass(frozen=True)
class PGConfig:
    """REINFORCE's hyperparameters (8.8)-(8.12), 8.3.1, with their defaults; see the module docstring.

    The meaning of each is documented on :class:`pg_ext.sb3.PG` (SB3 names) and
    :class:`pg_ext.torchrl.PGLoss` (TorchRL names, :data:`PG_TORCHRL_NAMES`).
    """

    # with 4 episodes per update the suite's 200k steps are 50 updates: Adam at 1e-2 with an
    # unbounded Gaussian drove the mean actions past the bounds (60-96% of them on HalfCheetah
    # and Swimmer), where clipped samples tell the gradient nothing; 3e-3 with the smaller
    # initial std below learns further and saturates 3-25% (python -m benchmarks.pg_saturation; issue #20)
    learning_rate: float | Callable[[float], float] = 3e-3
    # the Gaussian policy's initial log standard deviation (SB3's policy_kwargs log_std_init): at
    # 0 (std 1 on a [-1, 1] action box) a third of the samples land beyond the bounds from the start
    log_std_init: float = -1.0
    n_steps: int = 1000
    gamma: float = 0.99
    baseline: str = "optimal"
    returns: str = "reward_to_go"
    # from the earlier updates' episodes: at 4 episodes per update an in-batch b_i is too noisy
    # (python -m benchmarks.gradients --suite; issue #20)
    baseline_estimate: str = "running"
    # the running estimate's memory: earlier batches' moments weigh decay^age (about 1 / (1 - decay) batches)
    baseline_decay: float = 0.9
    # every step weighs alike (the usual practice), not by the gamma^k of (8.11)'s discounted visitation
    state_discount: bool = False
    ent_coef: float = 0.0
    max_grad_norm: float | None = None
    critic: str = "mlp"
    critic_learning_rate: float = 1e-3
    n_critic_epochs: int = 5
    critic_batch_size: int = 256
    # TorchRL only (SB3 fixes these)
    td_target: str = "semi_gradient"
    value_coeff: float = 1.0
    samples_mc_entropy: int = 1
    allow_partial_trajectories: bool = False

    def __post_init__(self) -> None:
        _validated(self, validate_pg_hyperparameters, "PG")

    @property
    def form(self) -> str:
        """``returns`` as the ``form`` of :func:`pg_ext.core.score.policy_gradient` (and of ``PGLoss``)."""
        return FORM_OF_RETURNS[self.returns]


@dataclass(frozen=True)
class QVACConfig:
    """QVAC's hyperparameters (8.13)-(8.18) with their defaults; see the module docstring.

    The meaning of each is documented on :class:`pg_ext.sb3.QVAC` (SB3 names) and
    :class:`pg_ext.torchrl.QVACLoss` / :class:`pg_ext.torchrl.QVACTrainer` (TorchRL names,
    :data:`QVAC_TORCHRL_NAMES`).
    """

    learning_rate: float | Callable[[float], float] = 1e-3
    n_steps: int = 200
    rollout: str = "episodes"
    gamma: float = 0.99
    critic: str = "mlp"
    critic_learning_rate: float = 1e-3
    n_critic_epochs: int = 10
    critic_batch_size: int = 256
    normalize_advantage: bool = False
    critic_target: str = "td"
    gae_lambda: float = 0.95
    n_actor_epochs: int = 1
    actor_batch_size: int | None = None
    clip_range: float | None = None
    # the consistency penalty of (8.15): off by default
    consistency_coef: float = 0.0
    n_consistency_samples: int = 8
    ent_coef: float = 0.0
    max_grad_norm: float | None = None
    # TorchRL only (SB3 fixes these)
    consistency_detach: str | None = None
    qvalue_coeff: float = 1.0
    value_coeff: float = 1.0
    td_target: str = "semi_gradient"
    samples_mc_entropy: int = 1
    minibatch_size: int | None = None

    def __post_init__(self) -> None:
        _validated(self, validate_qvac_hyperparameters, "QVAC")


# the defaults, checked once at import; the faces' signatures read them
PG_DEFAULTS = PGConfig()
QVAC_DEFAULTS = QVACConfig()

# SB3 name -> the TorchRL argument(s) that take its default ("Class.argument"); unlisted
# fields keep their name on TorchRL where they exist there (gamma, baseline, td_target, ...)
PG_TORCHRL_NAMES: dict[str, tuple[str, ...]] = {
    "learning_rate": ("PGTrainer.from_env.learning_rate",),
    "gamma": ("PGLoss.gamma",),
    "baseline": ("PGLoss.baseline", "PGTrainer.from_env.baseline"),
    "returns": ("PGLoss.form",),  # values through FORM_OF_RETURNS: "trajectory" is "whole"
    "baseline_estimate": ("PGLoss.optimal_estimate", "PGLoss.mean_estimate"),
    "baseline_decay": ("PGLoss.baseline_decay",),
    "state_discount": ("PGLoss.state_discount",),
    "ent_coef": ("PGLoss.entropy_coeff",),
    "max_grad_norm": ("OnPolicyTrainer.clip_norm",),  # TorchRL's own default, None, is the same
    "critic_learning_rate": ("PGTrainer.from_env.value_learning_rate",),
    "td_target": ("PGLoss.td_target",),
    "value_coeff": ("PGLoss.value_coeff",),
    "samples_mc_entropy": ("PGLoss.samples_mc_entropy",),
    "allow_partial_trajectories": ("PGLoss.allow_partial_trajectories",),
}

QVAC_TORCHRL_NAMES: dict[str, tuple[str, ...]] = {
    "learning_rate": ("QVACTrainer.from_env.actor_learning_rate",),
    "gamma": ("QVACLoss.gamma",),
    "critic_learning_rate": ("QVACTrainer.from_env.critic_learning_rate",),
    "n_critic_epochs": ("QVACTrainer.critic_steps", "QVACTrainer.from_env.critic_steps",
                        "QVACOptimizationStepper.critic_steps"),
    "n_actor_epochs": ("QVACTrainer.actor_steps", "QVACTrainer.from_env.actor_steps",
                       "QVACOptimizationStepper.actor_steps"),
    "normalize_advantage": ("QVACLoss.normalize_advantage",),
    "critic_target": ("QVACLoss.critic_target",),
    "gae_lambda": ("QVACLoss.lmbda",),
    "clip_range": ("QVACLoss.clip_epsilon",),
    "consistency_coef": ("QVACLoss.consistency_coeff",),
    "n_consistency_samples": ("QVACLoss.consistency_samples",),
    "ent_coef": ("QVACLoss.entropy_coeff",),
    "max_grad_norm": ("OnPolicyTrainer.clip_norm",),  # TorchRL's own default, None, is the same
    "consistency_detach": ("QVACLoss.consistency_detach",),
    "qvalue_coeff": ("QVACLoss.qvalue_coeff",),
    "value_coeff": ("QVACLoss.value_coeff",),
    "td_target": ("QVACLoss.td_target",),
    "samples_mc_entropy": ("QVACLoss.samples_mc_entropy",),
    "minibatch_size": ("QVACTrainer.minibatch_size", "QVACTrainer.from_env.minibatch_size",
                       "QVACOptimizationStepper.minibatch_size"),
}
