"""The TorchRL population search's fast path gives what its generic TensorDict path gives.

``_PopulationSearch.evaluate`` steps the sub-envs of a gymnasium ``SyncVectorEnv`` (a
``GymWrapper`` with only ``DoubleToFloat``/``StepCounter`` on top, as ``make_batched_env``
builds) with the core pool, :func:`pg_ext.core.population.evaluate_jobs`; every other env
runs the generic rollout (``_rollout``). Setting ``search._fast_path = False`` forces the
generic path, so two searches with the same seed, one on each path, must agree population
after population: returns, lengths, divergences and state statistics.
"""

from __future__ import annotations

import functools

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import Compose, DoubleToFloat, GymWrapper, RewardScaling, StepCounter, TransformedEnv

from pg_ext.envs import make_torchrl_env
from pg_ext.torchrl import CEM, LSRS, make_batched_env
from pg_ext.torchrl.search import _BatchedPolicy, _gym_pool

from helpers_envs import CountdownEnv


def _linear(env, bias=False, seed=0):
    obs = env.observation_spec["observation"].shape[-1]
    act = env.full_action_spec[env.action_key].shape[-1]
    torch.manual_seed(seed)
    return TensorDictModule(nn.Linear(obs, act, bias=bias), ["observation"], ["action"])


def _twins(cls, make_env, make_policy, **kw):
    """A search on the fast path and one forced onto the generic path, same seed, same initial policy."""
    fast_env, generic_env = make_env(), make_env()
    fast = cls(make_policy(fast_env), fast_env, seed=0, progress_bar=False, zero_policy=False, **kw)
    generic = cls(make_policy(generic_env), generic_env, seed=0, progress_bar=False, zero_policy=False, **kw)
    generic._fast_path = False
    assert _gym_pool(fast) is not None
    return fast, generic


def _assert_same(a, b):
    np.testing.assert_array_equal(a.lengths, b.lengths)
    np.testing.assert_array_equal(a.diverged, b.diverged)
    assert a.divergence == b.divergence
    assert a.obs_stats.count == b.obs_stats.count
    np.testing.assert_allclose(a.returns, b.returns, rtol=1e-6)
    np.testing.assert_allclose(a.episode_returns, b.episode_returns, rtol=1e-6)
    np.testing.assert_allclose(a.obs_stats.mean, b.obs_stats.mean, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(a.obs_stats.var, b.obs_stats.var, rtol=1e-6, atol=1e-9)
    assert a.timesteps == b.timesteps


def _lockstep(fast, generic, iterations):
    """Ask both searchers, evaluate each on its path, compare, tell both; the searchers stay equal."""
    results = []
    for _ in range(iterations):
        population, seeds = fast.searcher.ask()
        population_g, seeds_g = generic.searcher.ask()
        np.testing.assert_array_equal(seeds, seeds_g)
        a = fast.evaluate(population, seeds, fast.searcher.normalizer(), fast.searcher.config.reward_offset)
        b = generic.evaluate(population_g, seeds_g, generic.searcher.normalizer(),
                             generic.searcher.config.reward_offset)
        _assert_same(a, b)
        fast.searcher.tell(a)
        generic.searcher.tell(b)
        results.append(a)
    np.testing.assert_array_equal(fast.solution, generic.solution)
    return results


@pytest.mark.parametrize("task,n_envs,kw", [
    # HalfCheetah cut at 150 steps (max_episode_steps under the StepCounter's 1000), population 8 on 4 envs
    ("mujoco/HalfCheetah-v5", 4, dict(n_directions=4, noise_std=0.5, max_episode_steps=150)),
    # Hopper: terminations, episodes of different lengths; ARS V2 normalisation from the second population
    ("mujoco/Hopper-v5", 8, dict(n_directions=5, noise_std=0.5, normalize_observations=True)),
    # Pendulum's 200-step horizon from the StepCounter, an odd number of envs
    ("classic/Pendulum-v1", 3, dict(n_directions=4, noise_std=0.5, normalize_observations=True)),
])
def test_lsrs_fast_path_gives_the_generic_paths_results(task, n_envs, kw):
    fast, generic = _twins(LSRS, functools.partial(make_batched_env, task, n_envs, 0), _linear, **kw)
    results = _lockstep(fast, generic, 2)
    assert len(set(np.round(results[0].returns, 8))) > 1  # the candidates act differently


def test_cem_fast_path_with_a_bias_and_diverging_candidates():
    """lqr/dean at init std 0.5 blows up: rows whose state turns non-finite end there as diverged, with
    the same messages, lengths and (finite) statistics on both paths; the linear policy has a bias."""
    fast, generic = _twins(CEM, functools.partial(make_batched_env, "lqr/dean", 8, 0),
                           functools.partial(_linear, bias=True), population_size=12, init_std=0.5,
                           normalize_observations=True)
    results = _lockstep(fast, generic, 2)
    assert any(r.diverged.any() for r in results)
    assert any("non-finite" in m for r in results for m in r.divergence.values())


def test_fast_path_with_an_mlp_policy_runs_it_vmapped():
    """A policy other than one nn.Linear is called vmapped on a one-entry TensorDict: the same results."""
    def mlp(env):
        torch.manual_seed(0)
        obs = env.observation_spec["observation"].shape[-1]
        act = env.full_action_spec[env.action_key].shape[-1]
        return TensorDictModule(nn.Sequential(nn.Linear(obs, 8), nn.Tanh(), nn.Linear(8, act)), ["observation"],
                                ["action"])

    fast, generic = _twins(LSRS, functools.partial(make_batched_env, "classic/Pendulum-v1", 4, 0), mlp,
                           n_directions=2, noise_std=0.3)
    _lockstep(fast, generic, 1)
    assert not _gym_pool(fast)[1].linear


class _ObsAndCount(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(3, 1, bias=False)

    def forward(self, obs, count):
        return self.lin(obs) + 0.0 * count


class _NanForSomeSeeds(CountdownEnv):
    """CountdownEnv whose reward is NaN at step 3 in the episodes whose first noise draw is positive."""

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        self.nan_at = 3 if obs[1] > 0 else None
        return obs, info


def _countdown_env(nan=False, n=4):
    vec = gym.vector.SyncVectorEnv([functools.partial(_NanForSomeSeeds if nan else CountdownEnv, 6) for _ in range(n)],
                                   autoreset_mode=gym.vector.AutoresetMode.DISABLED)
    return TransformedEnv(GymWrapper(vec), Compose(DoubleToFloat(), StepCounter(max_steps=20)))


def test_fast_path_ends_a_row_with_a_nan_reward_as_the_generic_path_does():
    fast, generic = _twins(LSRS, functools.partial(_countdown_env, True), _linear, n_directions=3)
    population, seeds = fast.searcher.ask()
    a, b = fast.evaluate(population, seeds), generic.evaluate(population, seeds)
    _assert_same(a, b)
    assert 0 < a.n_diverged < 6 and set(a.lengths[a.diverged].ravel()) == {3}
    assert set(a.lengths[~a.diverged].ravel()) == {6}
    c = int(np.flatnonzero(a.diverged)[0])
    assert f"non-finite reward nan at step 2 of candidate {c} (seed" in a.divergence[c]


def test_the_fast_path_applies_only_where_stepping_the_sub_envs_is_what_the_env_does():
    def search(env, policy=None):
        return LSRS(policy or _linear(env), env, n_directions=1, seed=0, progress_bar=False)

    assert _gym_pool(search(make_batched_env("classic/Pendulum-v1", 2))) is not None
    assert _gym_pool(search(_countdown_env())) is not None
    # another transform: its effect is unknown to the pool
    assert _gym_pool(search(make_batched_env("classic/Pendulum-v1", 2).append_transform(
        RewardScaling(loc=0.0, scale=2.0)))) is None
    # an unbatched env, a discrete action spec
    assert _gym_pool(search(make_torchrl_env("classic/Pendulum-v1"))) is None
    assert _gym_pool(search(make_batched_env("classic/CartPole-v1", 2))) is None
    # a policy that reads more than the observation
    env = make_batched_env("classic/Pendulum-v1", 2)
    assert _gym_pool(search(env, TensorDictModule(_ObsAndCount(), ["observation", "step_count"], ["action"]))) is None


def test_the_linear_shortcut_is_bit_for_bit_the_vmapped_policy():
    """What the fast path assumes (and checks once per batch size at run time, falling back to vmap):
    torch.bmm of (1, d) rows by the transposed weights is what vmap of F.linear computes."""
    from tensordict import TensorDict

    torch.manual_seed(0)
    for bias in (False, True):
        policy = _BatchedPolicy(TensorDictModule(nn.Linear(17, 6, bias=bias), ["observation"], ["action"]))
        for m in (1, 3, 8, 16, 33):
            rows = np.random.default_rng(m).standard_normal((m, policy.layout.size))
            params = policy.stacked(rows)
            x = torch.randn(m, 17)
            vmapped = policy(params, TensorDict({"observation": x}, [m]), True)["action"]
            module = params.get("module")
            out = torch.bmm(x[:, None], module.get("weight").transpose(1, 2))[:, 0]
            if bias:
                out = out + module.get("bias")
            assert torch.equal(out, vmapped), (bias, m)


def test_the_framework_rates_benchmark_prints_both_rates_and_their_ratio(capsys):
    from benchmarks.framework_rates import main

    main(["--task", "classic/Pendulum-v1", "--n-envs", "2", "--n-directions", "1", "--iterations", "1"])
    out = capsys.readouterr().out
    assert "SB3 LSRS" in out and "TorchRL LSRS" in out and "ratio TorchRL/SB3" in out
