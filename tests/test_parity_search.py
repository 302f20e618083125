"""SB3 and TorchRL LSRS/CEM are one method (issue #19): same defaults, same parameters after every iteration.

Both faces are shells around :mod:`pg_ext.core.searchers`; the defaults of their method
hyperparameters are the fields of core's ``LSRSConfig``/``CEMConfig``. With the same seed,
the SB3 class (in-process ``"envs"`` path, each episode reset with its job's seed) and the
TorchRL class (``make_batched_env``, each sub-env reset with its job's seed by
``_SeededReset``) roll out the same populations under the same env seeds, so they must
end every iteration with the same parameter vector -- up to float rounding: SB3's linear
head runs in float64 numpy, TorchRL's policy in float32 torch.

Flat parameter layouts: SB3's ``SearchPolicy`` flattens ``self.actor.parameters()``
(``create_mlp``: Linear, Tanh, ..., Linear; weight then bias of each layer), TorchRL the
module's ``named_parameters`` in order, so an ``nn.Sequential`` built like ``create_mlp``
has the same layout. ``LinearPolicy`` has no bias. With ``zero_policy`` (the default)
both start at 0; with ``zero_policy=False`` the TorchRL module is given the SB3 policy's
initial parameters.

Run ``pytest tests/test_parity_search.py -s`` to see the relative differences
(||theta_sb3 - theta_torchrl|| / ||theta_sb3||, the largest over the iterations).
"""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback
from tensordict.nn import TensorDictModule
from torch import nn

from pg_ext.core.searchers import CEMConfig, LSRSConfig
from pg_ext.sb3 import CEM as SB3CEM
from pg_ext.sb3 import LSRS as SB3LSRS
from pg_ext.torchrl import CEM as TorchRLCEM
from pg_ext.torchrl import LSRS as TorchRLLSRS
from pg_ext.torchrl import make_batched_env

torch.set_num_threads(1)

RTOL = 1e-5  # different code paths (float64 numpy vs float32 torch), the same arithmetic
ITERATIONS = 4
HORIZON = {"lqr/dean": 100, "classic/Pendulum-v1": 200}
SIZES = {"lqr/dean": (3, 3), "classic/Pendulum-v1": (3, 1)}  # (obs_dim, act_dim)
MLP_ARCH = [16, 16]  # net_arch of the MLP cases (tanh), built the same on both sides

FACES = {"LSRS": (SB3LSRS, TorchRLLSRS, LSRSConfig), "CEM": (SB3CEM, TorchRLCEM, CEMConfig)}

# every setting given, none of them a default (zero_policy=False: TorchRL gets SB3's initial weights)
EXPLICIT = {
    "LSRS": dict(n_directions=4, n_top=2, noise_std=0.05, step_size=0.05, antithetic=True, directions="gaussian",
                 update="ars", scale_by_return_std=True, normalize_observations=False, common_random_numbers=True,
                 episodes_per_candidate=2, reward_offset=0.5, zero_policy=False),
    "CEM": dict(population_size=8, elite=0.5, init_std=0.1, extra_noise=1e-3, extra_noise_decay=1e-4,
                extra_noise_schedule="linear", normalize_observations=False, common_random_numbers=True,
                episodes_per_candidate=2, reward_offset=0.5, zero_policy=False),
}


def _population(method: str, kw: dict) -> int:
    """Candidates per iteration (one env row each on the TorchRL side)."""
    cfg = FACES[method][2](**{k: v for k, v in kw.items()})
    if method == "LSRS":
        return 2 * cfg.n_directions
    return cfg.population_size + (1 if isinstance(cfg.elite, str) else 0)


class _SolutionAfterEachIteration(BaseCallback):
    """The searcher's float64 solution at every population start: after 0, 1, ..., k - 1 iterations."""

    def __init__(self):
        super().__init__()
        self.solutions: list[np.ndarray] = []

    def _on_rollout_start(self) -> None:
        searcher = self.model.searcher
        self.solutions.append(np.array(searcher.theta if hasattr(searcher, "theta") else searcher.mean))

    def _on_step(self) -> bool:
        return True


def _sb3_run(method: str, task: str, arch, kw: dict, seed: int):
    sb3_cls = FACES[method][0]
    policy = "LinearPolicy" if arch is None else "MlpPolicy"
    policy_kwargs = None if arch is None else dict(net_arch=list(arch), activation_fn=nn.Tanh)
    model = sb3_cls(policy, task, seed=seed, policy_kwargs=policy_kwargs, **kw)
    initial = model.policy.get_flat_parameters()
    callback = _SolutionAfterEachIteration()
    episodes = model.episodes_per_candidate
    # a budget of ITERATIONS populations of whole episodes; diverged candidates end early, so it may buy more
    model.learn(ITERATIONS * _population(method, kw) * episodes * HORIZON[task], callback=callback)
    assert model.searcher.iteration >= ITERATIONS
    solution = model.searcher.theta if method == "LSRS" else model.searcher.mean
    after_each = [*callback.solutions[1:], np.array(solution)]
    return initial, after_each[:ITERATIONS], callback.solutions[0]


def _torchrl_module(task: str, arch) -> nn.Module:
    obs_dim, act_dim = SIZES[task]
    if arch is None:
        return nn.Linear(obs_dim, act_dim, bias=False)  # SB3's LinearPolicy: no bias
    layers, last = [], obs_dim
    for width in arch:  # stable_baselines3's create_mlp
        layers += [nn.Linear(last, width), nn.Tanh()]
        last = width
    return nn.Sequential(*layers, nn.Linear(last, act_dim))


def _torchrl_run(method: str, task: str, arch, kw: dict, seed: int, initial: np.ndarray):
    module = _torchrl_module(task, arch)
    with torch.no_grad():  # the SB3 policy's initial parameters, in the same flat layout
        torch.nn.utils.vector_to_parameters(torch.as_tensor(initial, dtype=torch.float32), module.parameters())
    policy = TensorDictModule(module, in_keys=["observation"], out_keys=["action"])
    env = make_batched_env(task, _population(method, kw))
    search = FACES[method][1](policy, env, seed=seed, progress_bar=False, **kw)
    start = np.array(search.solution)
    solutions = []
    for _ in range(ITERATIONS):
        search.iteration()
        solutions.append(np.array(search.solution))
    env.close()
    return solutions, start


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    scale = max(np.linalg.norm(a), np.linalg.norm(b))
    return float(np.linalg.norm(a - b) / scale) if scale > 0 else 0.0


# the defaults but ARS's online state filter, per episode (issue #24)
PER_EPISODE = {"observation_statistics": "episode"}


@pytest.mark.parametrize("settings", ["defaults", "explicit", "per-episode-statistics"])
@pytest.mark.parametrize("arch", [None, MLP_ARCH], ids=["linear", "mlp"])
@pytest.mark.parametrize("task", ["lqr/dean", "classic/Pendulum-v1"])
@pytest.mark.parametrize("method", ["LSRS", "CEM"])
def test_sb3_and_torchrl_give_the_same_parameters_after_every_iteration(method, task, arch, settings):
    kw = {"defaults": {}, "explicit": EXPLICIT[method], "per-episode-statistics": PER_EPISODE}[settings].copy()
    seed = 3
    initial, sb3, sb3_start = _sb3_run(method, task, arch, kw, seed)
    torchrl, torchrl_start = _torchrl_run(method, task, arch, kw, seed, initial)
    zero_policy = kw.get("zero_policy", FACES[method][2].zero_policy)
    if zero_policy:
        assert not sb3_start.any() and not torchrl_start.any()
    else:  # the same start: SB3's initial weights, as float32 on both sides
        np.testing.assert_array_equal(sb3_start.astype(np.float32), torchrl_start.astype(np.float32))
    diffs = [_relative(a, b) for a, b in zip(sb3, torchrl)]
    name = "linear" if arch is None else f"mlp{arch}"
    print(f"\n{method} {task} {name} {settings}: relative difference per iteration "
          + " ".join(f"{d:.2e}" for d in diffs) + f" (|theta| {np.linalg.norm(sb3[-1]):.3g})")
    assert len(sb3) == len(torchrl) == ITERATIONS
    for k, (a, b) in enumerate(zip(sb3, torchrl), start=1):
        assert _relative(a, b) < RTOL, f"iteration {k}: relative difference {_relative(a, b):.3g}"
    assert not np.allclose(sb3[-1], sb3_start)  # the search moved


@pytest.mark.parametrize("method", ["LSRS", "CEM"])
def test_both_faces_take_every_default_from_the_core_config(method):
    """Each method hyperparameter of the SB3 and the TorchRL signature defaults to the config's field:
    no face restates (or drifts from) a default."""
    sb3_cls, torchrl_cls, config_cls = FACES[method]
    for face in (sb3_cls, torchrl_cls):
        params = inspect.signature(face.__init__).parameters
        for field in dataclasses.fields(config_cls):
            assert field.name in params, f"{face.__module__}.{face.__name__} has no {field.name}"
            assert params[field.name].default == field.default, (
                f"{face.__module__}.{face.__name__}({field.name}={params[field.name].default!r}); "
                f"core's {config_cls.__name__} says {field.default!r}")
        if face is torchrl_cls:
            assert params[dataclasses.fields(config_cls)[0].name].kind is inspect.Parameter.KEYWORD_ONLY
