"""Gradient quality: how close each of the chapter's gradient estimators gets to the true gradient.

The measurements of Ilyas et al., "Are Deep Policy Gradient Algorithms Truly Policy
Gradient Algorithms?" (arXiv 1811.02553), for the chapter's estimators, at equal cost:

- :func:`estimate_gradients` draws ``repeats`` independent estimates of grad J(theta) with
  one method, each from ``n_samples`` env steps;
- :func:`true_gradient` is the target: exact on ``lqr/dean`` (the LQR oracle), elsewhere a
  many-sample estimate with its own standard error;
- :func:`gradient_quality` runs several methods over several sample counts and reports,
  per method and count, the mean cosine to the true gradient, the mean pairwise cosine
  between independent estimates (:func:`pairwise_cosine`), the relative variance
  tr Cov[g_hat] / |grad J|^2 and the relative bias |E g_hat - grad J| / |grad J|, with
  confidence intervals; :func:`format_quality_table` and :func:`plot_gradient_quality`
  print and draw it.

What is estimated. The policy is linear-Gaussian, u = K x + sigma eps, eps ~ N(0, I), and
theta = K.ravel() (row-major, K of shape (act_dim, obs_dim): the parameter order of
:class:`~pg_ext.core.score.LinearGaussianPolicy` and of the population evaluator's linear
head). J(theta) is the expected undiscounted return of a ``horizon``-step episode of that
*stochastic* policy. Every method estimates the gradient of this same J, so all of them are
held against one target, ``DEAN.exact_gradient(K, sigma)`` on the LQR: the search methods
roll out the perturbed *stochastic* policies (they do not switch to the deterministic
u = K x, whose J is J(K, 0), a different function).

The methods (:data:`METHODS`); n_samples counts env steps, so with horizon T a method gets
N = n_samples // T episodes:

- ``"fd"``: central finite differences along each coordinate (section 8.2), step
  ``fd_step``; N // (2 p) episodes per point;
- ``"lsrs"``: one-sided least-squares random search (8.6), N // 2 directions
  xi ~ N(0, search_std^2 I), each rollout of theta + xi paired with a rollout of theta;
- ``"lsrs-antithetic"``: (8.6) from N // 2 antithetic pairs theta +/- xi;
- ``"pg-none"``: the likelihood-ratio gradient (8.8) with the whole return, no baseline;
- ``"pg-mean"``: (8.8) minus the mean return (8.3.1, example 1), leave-one-out (each
  trajectory's baseline averages the others: unbiased, unlike the batch mean);
- ``"pg-optimal"``: (8.8) minus the per-parameter optimal constant baseline (8.3.1,
  example 2), leave-one-out;
- ``"pg-value"``: reward-to-go (8.11, 8.12) minus a fitted value baseline: a quadratic
  v(x, time-to-go) fitted by LSTD, the fixed point of (8.16), on the same batch (slightly
  biased: the baseline has seen the batch's own actions);
- ``"qvac"``: (8.17), E_x E_u[(q(x, u) - v(x)) grad log u_theta(u | x)], with quadratic
  q(x, u, time-to-go) (8.14) and v(x, time-to-go) (8.16) fitted by LSTD on the same batch;
  biased through the critics (a stationary quadratic in [x, u, time-to-go] cannot hold the
  finite-horizon q exactly).

Extra, ``lqr/dean`` only: ``"pg-value-exact"``, reward-to-go minus the oracle's exact
finite-horizon value v_k(x) (the perfectly fitted critic).

Common random numbers: the search methods' paired rollouts (theta + eps e_i and
theta - eps e_i; theta + xi and theta - xi; theta + xi and theta) share the initial state,
the action noise and the dynamics noise (see :mod:`pg_ext.diagnostics.rollouts`); different
pairs get independent noise. Repeat r of a method at n_samples draws from
``SeedSequence([seed, n_samples, r, stream])``, where all likelihood-ratio methods share
one stream: at the same seed they see the same batches, so their differences are paired
(:func:`estimate_gradients_paired` rolls each batch out once for all of them and returns
exactly what separate :func:`estimate_gradients` calls return). The truth on a sampled task
uses its own stream, independent of every estimate.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import torch

from pg_ext.core.critics import batch_next_actions, lstd_q, lstd_v, make_q_critic, make_v_critic
from pg_ext.core.score import (
    LinearGaussianPolicy,
    TrajectoryBatch,
    make_log_prob_fn,
    policy_gradient,
    policy_parameters,
    weighted_trajectory_scores,
)
from pg_ext.core.search import (
    antithetic_least_squares_gradient,
    central_difference_gradient,
    coordinate_perturbations,
    least_squares_gradient,
)
from pg_ext.envs import DEAN, get_task, make_gym_env

from .rollouts import GymSimulator, LQRSimulator, exact_lqr_values, time_to_go_features

__all__ = [
    "METHODS",
    "SCORE_METHODS",
    "SEARCH_METHODS",
    "UNBIASED_METHODS",
    "GradientQuality",
    "GradientSetting",
    "QualityRow",
    "TrueGradient",
    "cosine_similarity",
    "cosine_to",
    "estimate_gradients",
    "estimate_gradients_paired",
    "format_quality_table",
    "gradient_quality",
    "gradient_setting",
    "min_samples",
    "pairwise_cosine",
    "plot_gradient_quality",
    "quality_row",
    "true_gradient",
]

F64 = torch.float64

METHODS: dict[str, str] = {
    "fd": "central finite differences per coordinate (8.2), CRN per pair",
    "lsrs": "least-squares random search (8.6), one-sided, CRN with theta",
    "lsrs-antithetic": "least-squares random search (8.6), antithetic pairs, CRN",
    "pg-none": "likelihood ratio (8.8), no baseline",
    "pg-mean": "(8.8) - mean return (8.3.1 ex. 1), leave-one-out",
    "pg-optimal": "(8.8) - optimal constant baseline (8.3.1 ex. 2), leave-one-out",
    "pg-value": "reward-to-go (8.11) - v(x, t) fitted by LSTD (8.16), same batch",
    "qvac": "(8.17), q (8.14) and v (8.16) fitted by LSTD, same batch",
}
_EXTRA_METHODS = {"pg-value-exact": "reward-to-go (8.11) - the oracle's exact v_k(x) (lqr/dean only)"}
SEARCH_METHODS = ("fd", "lsrs", "lsrs-antithetic")
SCORE_METHODS = ("pg-none", "pg-mean", "pg-optimal", "pg-value", "qvac", "pg-value-exact")
#: the methods whose expectation is grad J exactly (the search methods up to O(step^2) smoothing)
UNBIASED_METHODS = ("pg-none", "pg-mean", "pg-optimal", "pg-value-exact")

_STREAMS = {"score": 0, "fd": 1, "lsrs": 2, "lsrs-antithetic": 3, "truth": 4}


# --------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class GradientSetting:
    """Where the gradient is taken and how the estimators are tuned.

    :param task_id: a task of :func:`pg_ext.envs.list_tasks` (``lqr/dean`` or a gymnasium
        task without terminations, e.g. ``mujoco/Swimmer-v5``).
    :param sigma: the policy's action-noise std (J is the return of u = K x + sigma eps).
    :param horizon: episode length T (the return sums T rewards).
    :param search_std: the std of the perturbations xi of ``lsrs`` and ``lsrs-antithetic``.
    :param fd_step: the step eps of ``fd``.
    :param critic_ridge: ridge per transition of the LSTD fits (``pg-value``, ``qvac``).
    :param n_envs: gymnasium envs stepped in lockstep (gymnasium tasks).
    """

    task_id: str
    sigma: float
    horizon: int
    search_std: float
    fd_step: float
    critic_ridge: float = 1e-6
    n_envs: int = 8


_DEFAULTS = {
    "lqr": dict(sigma=0.3, horizon=100, search_std=0.002, fd_step=0.002),
    "other": dict(sigma=0.3, horizon=100, search_std=0.05, fd_step=0.05),
}


def gradient_setting(task_id: str, **overrides) -> GradientSetting:
    """The default :class:`GradientSetting` of a task, with ``overrides`` (``sigma``, ``horizon``, ...).

    Defaults: ``lqr/dean`` sigma 0.3, horizon 100, search_std = fd_step = 0.002 (the entries of
    K* are about 0.01-0.04); other tasks sigma 0.3, horizon min(100, the task's), search_std =
    fd_step = 0.05. ``setting=GradientSetting(...)`` passes a whole setting through unchanged.
    """
    spec = get_task(task_id)
    if "setting" in overrides:  # a whole GradientSetting, passed through
        setting = overrides.pop("setting")
        if not isinstance(setting, GradientSetting) or setting.task_id != task_id or overrides:
            raise ValueError(f"setting= must be a GradientSetting for {task_id} and come alone")
        return setting
    known = {f.name for f in dataclasses.fields(GradientSetting)} - {"task_id"}
    unknown = set(overrides) - known
    if unknown:
        raise ValueError(f"unknown setting(s) {sorted(unknown)}; known: {sorted(known)}")
    values = dict(_DEFAULTS["lqr" if spec.source == "lqr" else "other"])
    values["horizon"] = min(values["horizon"], spec.horizon)
    values.update({k: v for k, v in overrides.items() if v is not None})
    setting = GradientSetting(task_id, **values)
    if not setting.sigma > 0:
        raise ValueError("sigma must be positive (the likelihood-ratio methods need a stochastic policy); "
                         f"got {setting.sigma}")
    if not 1 <= setting.horizon <= spec.horizon:
        raise ValueError(f"horizon must be in [1, {spec.horizon}] for {task_id}; got {setting.horizon}")
    if not (setting.search_std > 0 and setting.fd_step > 0):
        raise ValueError("search_std and fd_step must be positive")
    return setting


def _as_gain(theta, m: int, d: int, task_id: str) -> np.ndarray:
    theta = np.asarray(theta, dtype=np.float64)
    if theta.shape == (m * d,):
        theta = theta.reshape(m, d)
    if theta.shape != (m, d):
        raise ValueError(f"theta must be the gain K of shape (act_dim, obs_dim) = ({m}, {d}) or its flat "
                         f"({m * d},) row-major form on {task_id}; got shape {theta.shape}")
    if not np.isfinite(theta).all():
        raise ValueError("theta must be finite")
    return theta


class _Problem:
    """A task's simulator and dimensions for one :class:`GradientSetting`."""

    def __init__(self, setting: GradientSetting):
        self.setting = setting
        spec = get_task(setting.task_id)
        self.system = None
        if spec.source == "lqr":
            if spec.name != "dean":
                raise ValueError(f"only lqr/dean has an LQR oracle here; got {setting.task_id}")
            self.system = dataclasses.replace(DEAN, horizon=setting.horizon)
            self.sim = LQRSimulator(self.system, setting.sigma)
        else:
            envs = [make_gym_env(setting.task_id) for _ in range(max(1, setting.n_envs))]
            self.sim = GymSimulator(envs, setting.sigma, setting.horizon, setting.task_id)
        self.d, self.m, self.T = self.sim.obs_dim, self.sim.act_dim, setting.horizon
        self.p = self.d * self.m

    def gain(self, theta) -> np.ndarray:
        return _as_gain(theta, self.m, self.d, self.setting.task_id)

    def close(self) -> None:
        if isinstance(self.sim, GymSimulator):
            self.sim.close()


def _check_method(method: str, problem: _Problem) -> None:
    if method in _EXTRA_METHODS:
        if problem.system is None:
            raise ValueError(f"{method!r} needs the LQR oracle (lqr/dean); {problem.setting.task_id} has none")
        return
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {list(METHODS) + list(_EXTRA_METHODS)}")


def min_samples(method: str, p: int, horizon: int) -> int:
    """The fewest env steps one estimate of ``method`` can use: 2 p episodes for ``fd``, 2 for the
    others (a pair, or two trajectories for the leave-one-out baselines)."""
    return (2 * p if method == "fd" else 2) * horizon


def _steps_used(method: str, n_samples: int, p: int, T: int) -> int:
    N = n_samples // T
    if method == "fd":
        return 2 * p * (N // (2 * p)) * T
    if method in SEARCH_METHODS:
        return 2 * (N // 2) * T
    return N * T


def _rng(seed: int, n_samples: int, repeat: int, stream: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(n_samples), int(repeat), _STREAMS[stream]]))


def _take(noise, index):
    return noise.take(index) if hasattr(noise, "take") and not isinstance(noise, np.ndarray) else noise[index]


# --------------------------------------------------------------------------- search methods (8.2, 8.6)


def _fd(problem: _Problem, K: np.ndarray, n_samples: int, rng: np.random.Generator) -> np.ndarray:
    """Central finite differences, section 8.2: e episodes at each theta +/- eps e_i, CRN within a pair."""
    p, sim = problem.p, problem.sim
    e = (n_samples // problem.T) // (2 * p)
    plus, minus = coordinate_perturbations(K.ravel(), problem.setting.fd_step)
    noise = sim.draw(p * e, rng)  # coordinate i owns items i e .. (i + 1) e - 1, for both signs
    gains = np.concatenate([np.repeat(plus, e, axis=0), np.repeat(minus, e, axis=0)]).reshape(-1, problem.m, problem.d)
    ret = sim.rollouts(gains, _take(noise, np.tile(np.arange(p * e), 2)))["returns"].reshape(2, p, e).mean(-1)
    return central_difference_gradient(ret[0], ret[1], problem.setting.fd_step)


def _lsrs(problem: _Problem, K: np.ndarray, n_samples: int, rng: np.random.Generator, antithetic: bool) -> np.ndarray:
    """(8.6): M = N // 2 directions; one-sided pairs (theta + xi, theta) or antithetic (theta + xi, theta - xi)."""
    p, sim = problem.p, problem.sim
    M = (n_samples // problem.T) // 2
    theta = K.ravel()
    xi = problem.setting.search_std * rng.standard_normal((M, p))
    noise = sim.draw(M, rng)
    other = theta - xi if antithetic else np.broadcast_to(theta, xi.shape)
    gains = np.concatenate([theta + xi, other]).reshape(-1, problem.m, problem.d)
    ret = sim.rollouts(gains, _take(noise, np.tile(np.arange(M), 2)))["returns"].reshape(2, M)
    if antithetic:
        return antithetic_least_squares_gradient(xi, ret[0], ret[1])
    # each equation of (8.6) uses its own CRN twin of J(theta): <g, xi_i> = J(theta + xi_i) - J(theta)
    return least_squares_gradient(xi, ret[0] - ret[1], 0.0)


_SEARCH = {
    "fd": _fd,
    "lsrs": lambda pr, K, n, rng: _lsrs(pr, K, n, rng, antithetic=False),
    "lsrs-antithetic": lambda pr, K, n, rng: _lsrs(pr, K, n, rng, antithetic=True),
}


# --------------------------------------------------------------------------- likelihood-ratio methods (8.8-8.17)


def _critic_inputs(problem: _Problem, traj: Mapping[str, np.ndarray]):
    T = problem.T
    z = torch.as_tensor(time_to_go_features(traj["obs"], T))
    z_next = torch.as_tensor(time_to_go_features(traj["next_obs"], T, offset=1))
    terminated = torch.zeros(traj["rewards"].shape, dtype=torch.bool)
    terminated[:, -1] = True  # the finite-horizon value after the last step is 0
    return z, z_next, terminated


def _fitted_value(problem: _Problem, traj, inputs) -> tuple[torch.Tensor, object]:
    """v(x, time-to-go), quadratic, fitted by LSTD (the fixed point of (8.16)), gamma = 1."""
    z, z_next, terminated = inputs
    rewards = torch.as_tensor(traj["rewards"])
    v = make_v_critic("quadratic", problem.d + 1, dtype=F64)
    lstd_v(v, z, rewards, z_next, terminated, gamma=1.0, ridge=problem.setting.critic_ridge * rewards.numel())
    with torch.no_grad():
        return v(z), v


def _fitted_advantage(problem: _Problem, traj, inputs, v) -> torch.Tensor:
    """a = q - v (8.17, 8.18): q(x, u, time-to-go) quadratic, LSTD (8.14) with the batch's next action."""
    z, z_next, terminated = inputs
    rewards = torch.as_tensor(traj["rewards"])
    actions = torch.as_tensor(traj["actions"])
    next_actions, _ = batch_next_actions(actions, torch.zeros_like(actions[:, 0]))  # last one: terminal, unused
    q = make_q_critic("quadratic", problem.d + 1, problem.m, dtype=F64)
    lstd_q(q, z, actions, rewards, z_next, next_actions, terminated, gamma=1.0,
           ridge=problem.setting.critic_ridge * rewards.numel())
    with torch.no_grad():
        return q(z, actions) - v(z)


def _score_gradients(problem: _Problem, K: np.ndarray, traj: Mapping[str, np.ndarray],
                     methods: Sequence[str]) -> dict[str, np.ndarray]:
    policy = LinearGaussianPolicy(problem.d, problem.m, problem.setting.sigma, gain=K, dtype=F64)
    log_prob_fn, params = make_log_prob_fn(policy), policy_parameters(policy)
    obs, actions, rewards = traj["obs"], traj["actions"], traj["rewards"]
    batch = TrajectoryBatch(obs, actions, rewards, dtype=F64)
    out: dict[str, np.ndarray] = {}
    inputs = v_values = v_critic = None
    for name in methods:
        if name == "pg-none":
            g = policy_gradient(log_prob_fn, params, batch, baseline="none").grad
        elif name == "pg-mean":
            g = policy_gradient(log_prob_fn, params, batch, baseline="mean", mean_estimate="leave_one_out").grad
        elif name == "pg-optimal":
            g = policy_gradient(log_prob_fn, params, batch, baseline="optimal", optimal_estimate="leave_one_out").grad
        elif name in ("pg-value", "pg-value-exact", "qvac"):
            if name == "pg-value-exact":
                values = exact_lqr_values(problem.system, K, problem.setting.sigma)(obs)
            else:
                if v_critic is None:
                    inputs = _critic_inputs(problem, traj)
                    v_values, v_critic = _fitted_value(problem, traj, inputs)
                values = v_values
            if name == "qvac":
                adv = _fitted_advantage(problem, traj, inputs, v_critic)
                g = weighted_trajectory_scores(log_prob_fn, params, batch.obs, batch.actions, adv).mean(0)
            else:
                vbatch = TrajectoryBatch(obs, actions, rewards, values=values, dtype=F64)
                g = policy_gradient(log_prob_fn, params, vbatch, baseline="value", form="reward_to_go").grad
        else:  # pragma: no cover - guarded by _check_method
            raise ValueError(name)
        out[name] = g.detach().numpy().copy()
    return out


# --------------------------------------------------------------------------- estimates


def _estimate(problem: _Problem, methods: Sequence[str], K: np.ndarray, n_samples: int, repeats: int,
              seed: int) -> dict[str, np.ndarray]:
    for m in methods:
        _check_method(m, problem)
    if isinstance(n_samples, bool) or int(n_samples) != n_samples:
        raise ValueError(f"n_samples must be an integer number of env steps; got {n_samples!r}")
    n_samples, repeats = int(n_samples), int(repeats)
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1; got {repeats}")
    for m in methods:
        need = min_samples(m, problem.p, problem.T)
        if n_samples < need:
            raise ValueError(f"{m!r} needs at least {need} env steps per estimate on {problem.setting.task_id} "
                             f"(p = {problem.p}, horizon {problem.T}); got n_samples = {n_samples}")
    score = [m for m in methods if m in SCORE_METHODS]
    out = {m: np.empty((repeats, problem.p)) for m in methods}
    for r in range(repeats):
        if score:
            rng = _rng(seed, n_samples, r, "score")
            traj = problem.sim.rollouts(K, problem.sim.draw(n_samples // problem.T, rng), record=True)
            for m, g in _score_gradients(problem, K, traj, score).items():
                out[m][r] = g
        for m in methods:
            if m in _SEARCH:
                out[m][r] = _SEARCH[m](problem, K, n_samples, _rng(seed, n_samples, r, m))
    return out


def estimate_gradients_paired(methods: Iterable[str], task_id: str, theta, n_samples: int, repeats: int,
                              seed: int = 0, **setting) -> dict[str, np.ndarray]:
    """:func:`estimate_gradients` for several methods at once: method -> ``(repeats, p)``.

    The likelihood-ratio methods share each batch of trajectories (rolled out once), exactly
    as separate calls with the same seed would; the search methods draw their own rollouts.
    """
    methods = list(dict.fromkeys(methods))
    problem = _Problem(gradient_setting(task_id, **setting))
    try:
        return _estimate(problem, methods, problem.gain(theta), n_samples, repeats, seed)
    finally:
        problem.close()


def estimate_gradients(method: str, task_id: str, theta, n_samples: int, repeats: int, seed: int = 0,
                       **setting) -> np.ndarray:
    """``repeats`` independent estimates of grad J(theta) by ``method``, each from ``n_samples`` env steps.

    :param method: one of :data:`METHODS` (``"fd"``, ``"lsrs"``, ``"lsrs-antithetic"``,
        ``"pg-none"``, ``"pg-mean"``, ``"pg-optimal"``, ``"pg-value"``, ``"qvac"``), or
        ``"pg-value-exact"`` on ``lqr/dean``; see the module docstring.
    :param task_id: ``"lqr/dean"`` or a gymnasium task without terminations.
    :param theta: the gain K of the linear-Gaussian policy u = K x + sigma eps, shape
        ``(act_dim, obs_dim)`` or flat ``(p,)`` (row-major).
    :param n_samples: env steps per estimate (N = n_samples // horizon episodes).
    :param repeats: number of independent estimates.
    :param seed: estimates with the same seed are reproducible; see the module docstring.
    :param setting: :class:`GradientSetting` fields (``sigma``, ``horizon``, ``search_std``,
        ``fd_step``, ``critic_ridge``, ``n_envs``); defaults from :func:`gradient_setting`.
    :return: ``(repeats, p)``, rows in the flat (row-major) order of K.
    """
    return estimate_gradients_paired([method], task_id, theta, n_samples, repeats, seed, **setting)[method]


# --------------------------------------------------------------------------- the truth


@dataclass
class TrueGradient:
    """The target gradient: exact (``se`` = 0) or the mean of ``repeats`` estimates with standard errors ``se``."""

    grad: np.ndarray
    se: np.ndarray
    exact: bool
    method: str
    n_samples: int
    repeats: int = 1

    @property
    def norm(self) -> float:
        return float(np.linalg.norm(self.grad))

    @property
    def relative_error(self) -> float:
        """|se| / |grad|: the norm of the truth's standard error relative to its size (0 when exact)."""
        return float(np.linalg.norm(self.se) / np.linalg.norm(self.grad))

    @property
    def cosine_ceiling(self) -> float:
        """About the cosine between this estimate and the real gradient, 1 / sqrt(1 + relative_error^2):
        the attenuation every cosine to it carries."""
        return 1.0 / math.sqrt(1.0 + self.relative_error**2)


def true_gradient(task_id: str, theta, *, method: str = "pg-optimal", n_samples: int | None = None,
                  repeats: int = 16, seed: int = 0, **setting) -> TrueGradient:
    """The gradient the estimates are held against.

    ``lqr/dean``: exact, ``DEAN.exact_gradient(K, sigma)`` (for the setting's horizon). Elsewhere:
    the mean of ``repeats`` independent estimates by ``method`` (default ``"pg-optimal"``, unbiased),
    each of ``n_samples`` env steps (default 64 episodes), from a random stream of its own
    (independent of every :func:`estimate_gradients` draw at any seed), with per-coordinate
    standard errors from their spread.
    """
    s = gradient_setting(task_id, **setting)
    if get_task(task_id).source == "lqr":
        K = _as_gain(theta, DEAN.action_dim, DEAN.state_dim, task_id)
        system = dataclasses.replace(DEAN, horizon=s.horizon)
        g = system.exact_gradient(K, s.sigma).ravel()
        return TrueGradient(g, np.zeros_like(g), True, "exact (LQR oracle)", 0)
    if repeats < 2:
        raise ValueError("a sampled true gradient needs repeats >= 2 (its error bar comes from their spread)")
    problem = _Problem(s)
    try:
        n = int(n_samples) if n_samples is not None else 64 * problem.T
        _check_method(method, problem)
        if n < min_samples(method, problem.p, problem.T):
            raise ValueError(f"{method!r} needs at least {min_samples(method, problem.p, problem.T)} env steps per "
                             f"estimate on {task_id}; got n_samples = {n}")
        K = problem.gain(theta)
        est = _truth_estimates(problem, method, K, n, repeats, seed)
    finally:
        problem.close()
    return TrueGradient(est.mean(0), est.std(0, ddof=1) / math.sqrt(repeats), False, method, n * repeats, repeats)


def _truth_estimates(problem: _Problem, method: str, K: np.ndarray, n: int, repeats: int, seed: int) -> np.ndarray:
    out = np.empty((repeats, problem.p))
    for r in range(repeats):
        rng = _rng(seed, n, r, "truth")
        if method in _SEARCH:
            out[r] = _SEARCH[method](problem, K, n, rng)
        else:
            traj = problem.sim.rollouts(K, problem.sim.draw(n // problem.T, rng), record=True)
            out[r] = _score_gradients(problem, K, traj, [method])[method]
    return out


# --------------------------------------------------------------------------- statistics


def cosine_similarity(a, b) -> float:
    """<a, b> / (|a| |b|); ``ValueError`` for a zero vector (its direction is undefined)."""
    a, b = np.asarray(a, np.float64).ravel(), np.asarray(b, np.float64).ravel()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0 or nb == 0:
        raise ValueError("cosine similarity of a zero vector is undefined")
    return float(np.clip(a @ b / (na * nb), -1.0, 1.0))


def _unit_rows(estimates) -> np.ndarray:
    E = np.asarray(estimates, np.float64)
    if E.ndim != 2:
        raise ValueError(f"estimates must be a 2-d array (repeats, p); got shape {E.shape}")
    norms = np.linalg.norm(E, axis=1)
    if (norms == 0).any():
        raise ValueError(f"estimate {int(np.flatnonzero(norms == 0)[0])} is zero: its direction is undefined")
    return E / norms[:, None]


def cosine_to(estimates, target) -> np.ndarray:
    """cos(g_r, target) for every row g_r of ``estimates`` ``(R, p)``: shape ``(R,)``."""
    U = _unit_rows(estimates)
    t = np.asarray(target, np.float64).ravel()
    if t.shape != (U.shape[1],):
        raise ValueError(f"target must have shape ({U.shape[1]},); got {t.shape}")
    if np.linalg.norm(t) == 0:
        raise ValueError("the target is zero: its direction is undefined")
    return np.clip(U @ (t / np.linalg.norm(t)), -1.0, 1.0)


def pairwise_cosine(estimates) -> float:
    """Mean cosine over all pairs of distinct rows, (2 / (R (R - 1))) sum_{r < s} cos(g_r, g_s) (the
    "pairwise cosine" of arXiv 1811.02553: how well independent estimates agree with each other)."""
    U = _unit_rows(estimates)
    R = U.shape[0]
    if R < 2:
        raise ValueError("the pairwise cosine needs at least 2 estimates")
    C = np.clip(U @ U.T, -1.0, 1.0)
    return float(C[np.triu_indices(R, 1)].mean())


def _jackknife_se(stat, E: np.ndarray) -> float:
    R = E.shape[0]
    if R < 3:
        return float("nan")
    vals = np.array([stat(np.delete(E, i, axis=0)) for i in range(R)])
    return float(math.sqrt((R - 1) / R * ((vals - vals.mean()) ** 2).sum()))


def _relative_variance(E: np.ndarray, g2: float) -> float:
    return float(E.var(axis=0, ddof=1).sum() / g2)


@dataclass
class QualityRow:
    """One method at one sample count. ``*_ci`` are 95% half-widths (1.96 standard errors: the
    cosine to the truth's from the repeats' spread, the others by the jackknife over repeats);
    ``bias_se`` is the norm of the standard error of the mean estimate (and of the truth, if
    sampled) relative to |grad J|: a ``bias`` below about 2 ``bias_se`` is not told apart from 0."""

    method: str
    n_samples: int
    steps: int
    repeats: int
    cos_true: float
    cos_true_ci: float
    cos_pair: float
    cos_pair_ci: float
    rel_var: float
    rel_var_ci: float
    bias: float
    bias_se: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def quality_row(method: str, n_samples: int, estimates: np.ndarray, truth: TrueGradient,
                steps: int | None = None) -> QualityRow:
    """The statistics of :class:`QualityRow` for ``estimates`` ``(R, p)`` against ``truth``."""
    E = np.asarray(estimates, np.float64)
    R = E.shape[0]
    g = truth.grad
    g2 = float(g @ g)
    cos = cosine_to(E, g)
    cos_ci = 1.96 * float(cos.std(ddof=1)) / math.sqrt(R) if R > 1 else float("nan")
    pair = pairwise_cosine(E) if R > 1 else float("nan")
    pair_ci = 1.96 * _jackknife_se(pairwise_cosine, E) if R > 2 else float("nan")
    rv = _relative_variance(E, g2) if R > 1 else float("nan")
    rv_ci = 1.96 * _jackknife_se(lambda X: _relative_variance(X, g2), E) if R > 2 else float("nan")
    bias = float(np.linalg.norm(E.mean(0) - g) / math.sqrt(g2))
    var_mean = E.var(axis=0, ddof=1).sum() / R if R > 1 else float("nan")
    bias_se = float(math.sqrt(var_mean + (truth.se**2).sum()) / math.sqrt(g2))
    return QualityRow(method, int(n_samples), int(n_samples if steps is None else steps), R, float(cos.mean()),
                      cos_ci, pair, pair_ci, rv, rv_ci, bias, bias_se)


@dataclass
class GradientQuality:
    """The result of :func:`gradient_quality`: the setting, the truth, one row per (method, count)."""

    setting: GradientSetting
    theta: np.ndarray
    truth: TrueGradient
    rows: list[QualityRow]
    skipped: list[tuple[str, int]] = field(default_factory=list)
    estimates: dict[tuple[str, int], np.ndarray] = field(default_factory=dict, repr=False)

    def row(self, method: str, n_samples: int) -> QualityRow:
        for r in self.rows:
            if r.method == method and r.n_samples == n_samples:
                return r
        raise KeyError((method, n_samples))

    def methods(self) -> list[str]:
        return list(dict.fromkeys(r.method for r in self.rows))


def gradient_quality(task_id: str, theta, methods: Iterable[str] = tuple(METHODS),
                     sample_counts: Sequence[int] | None = None, repeats: int = 20, seed: int = 0,
                     truth: TrueGradient | None = None, truth_samples: int | None = None, truth_repeats: int = 16,
                     keep_estimates: bool = False, **setting) -> GradientQuality:
    """Cosine to the true gradient, pairwise cosine, relative variance and bias, per method and sample count.

    :param task_id: ``lqr/dean`` (exact truth) or a gymnasium task without terminations.
    :param theta: the policy gain (see :func:`estimate_gradients`).
    :param methods: names from :data:`METHODS`.
    :param sample_counts: env steps per estimate (default: 1, 2, 4, ..., 32 times the cost of
        one ``fd`` estimate, 2 p episodes); a method is skipped (listed in ``skipped``) at a count
        below its :func:`min_samples`.
    :param repeats: independent estimates per (method, count).
    :param truth: a :class:`TrueGradient` to reuse; else :func:`true_gradient` with
        ``truth_samples`` per estimate and ``truth_repeats`` estimates.
    :param keep_estimates: keep the raw ``(repeats, p)`` arrays in ``estimates``.
    """
    s = gradient_setting(task_id, **setting)
    methods = list(dict.fromkeys(methods))
    problem = _Problem(s)
    try:
        for m in methods:
            _check_method(m, problem)
        K = problem.gain(theta)
        if truth is None:
            truth = true_gradient(task_id, K, n_samples=truth_samples, repeats=truth_repeats, seed=seed, setting=s)
        if sample_counts is None:
            base = 2 * problem.p * problem.T
            sample_counts = [base * 2**i for i in range(6)]
        rows, skipped, kept = [], [], {}
        for n in sample_counts:
            todo = [m for m in methods if n >= min_samples(m, problem.p, problem.T)]
            skipped += [(m, int(n)) for m in methods if m not in todo]
            if not todo:
                continue
            est = _estimate(problem, todo, K, n, repeats, seed)
            for m in todo:
                rows.append(quality_row(m, n, est[m], truth, _steps_used(m, n, problem.p, problem.T)))
                if keep_estimates:
                    kept[(m, int(n))] = est[m]
    finally:
        problem.close()
    order = {m: i for i, m in enumerate(methods)}
    rows.sort(key=lambda r: (order[r.method], r.n_samples))
    return GradientQuality(s, K.ravel().copy(), truth, rows, skipped, kept)


# --------------------------------------------------------------------------- output


def _pm(x: float, ci: float, fmt: str = "{:.3f}") -> str:
    if math.isnan(ci):
        return fmt.format(x)
    return f"{fmt.format(x)} ± {fmt.format(ci)}"


def format_quality_table(quality: GradientQuality) -> str:
    """The rows as a fixed-width text table (95% CIs; bias ± its noise level)."""
    head = (f"{'method':16s} {'steps':>7s}  {'cos(g, true)':>15s}  {'pairwise cos':>15s}  "
            f"{'tr Cov / |g|^2':>19s}  {'|bias| / |g|':>15s}")
    lines = [head, "-" * len(head)]
    last = None
    for r in quality.rows:
        if last is not None and r.method != last:
            lines.append("")
        last = r.method
        rv = _pm(r.rel_var, r.rel_var_ci, "{:.3g}")
        lines.append(f"{r.method:16s} {r.steps:7d}  {_pm(r.cos_true, r.cos_true_ci):>15s}  "
                     f"{_pm(r.cos_pair, r.cos_pair_ci):>15s}  {rv:>19s}  {_pm(r.bias, r.bias_se):>15s}")
    return "\n".join(lines)


def plot_gradient_quality(quality: GradientQuality, path=None, title: str | None = None):
    """Cosine to the true gradient (left) and pairwise cosine (right) against env steps per
    estimate, one line per method, 95% CIs as error bars; saved to ``path`` if given. Returns the figure."""
    import matplotlib

    if path is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    from matplotlib.ticker import FixedLocator, NullLocator

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4), sharey=True)
    styles = {m: ("--" if m in SEARCH_METHODS else "-") for m in quality.methods()}
    for method in quality.methods():
        rows = [r for r in quality.rows if r.method == method]
        x = [r.steps for r in rows]
        for ax, key in zip(axes, ("cos_true", "cos_pair")):
            y = [getattr(r, key) for r in rows]
            err = [0.0 if math.isnan(getattr(r, key + "_ci")) else getattr(r, key + "_ci") for r in rows]
            ax.errorbar(x, y, yerr=err, marker="o", ms=3.5, lw=1.4, ls=styles[method], capsize=2, label=method)
    t = quality.truth
    truth = "exact" if t.exact else f"{t.method}, {t.n_samples:,} steps, rel. error {t.relative_error:.2f}"
    axes[0].set_title(f"cosine to the true gradient ({truth})", fontsize=10)
    axes[1].set_title("pairwise cosine of independent estimates", fontsize=10)
    ticks = sorted({r.n_samples for r in quality.rows})
    for ax in axes:
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(FixedLocator(ticks))
        ax.xaxis.set_minor_locator(NullLocator())
        ax.set_xticklabels([f"{v / 1000:g}k" if v >= 1000 else str(v) for v in ticks])
        ax.set_xlabel("env steps per estimate")
        ax.axhline(0.0, color="0.6", lw=0.8)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("cosine")
    axes[0].set_ylim(-0.15, 1.02)
    axes[1].legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    s = quality.setting
    fig.suptitle(title or f"{s.task_id}: linear-Gaussian policy, sigma = {s.sigma}, horizon {s.horizon}", fontsize=11)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=100, bbox_inches="tight")
        plt.close(fig)
    return fig
