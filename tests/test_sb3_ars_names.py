"""sb3-contrib ARS's keyword arguments run through ``pg_ext.sb3.LSRS`` unchanged; CEM's ``learning_rate`` (issue #23).

An ARS script swaps ``ARS`` for ``LSRS`` and keeps its arguments: ``n_delta``,
``delta_std``, ``alive_bonus_offset`` and ``n_eval_episodes`` are aliases of LSRS's
``n_directions``, ``noise_std``, ``reward_offset`` and ``episodes_per_candidate``;
``learning_rate`` is LSRS's step (core's ``LSRSConfig.step_size``), ``step_size`` its old
name. The core tests of CEM's smoothed update are in ``tests/test_searchers.py``.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import zipfile

import numpy as np
import pytest
import torch
from stable_baselines3.common.callbacks import BaseCallback
from sb3_contrib import ARS
from stable_baselines3.common.logger import KVWriter, Logger
from tensordict.nn import TensorDictModule
from torch import nn

from pg_ext.core.searchers import CEMConfig, LSRSConfig
from pg_ext.sb3 import CEM, LSRS
from pg_ext.sb3._names import LSRS_ALIASES
from pg_ext.torchrl import CEM as TorchRLCEM
from pg_ext.torchrl import LSRS as TorchRLLSRS
from pg_ext.torchrl import make_batched_env

ZOO_OWN_KEYS = ("n_envs", "n_timesteps", "normalize", "env_wrapper")  # the zoo's, not the algorithm's

# one search written with ARS's names and with ours (both spellings of the step)
ARS_KW = dict(n_delta=4, n_top=2, learning_rate=0.05, delta_std=0.02, zero_policy=True, alive_bonus_offset=-0.5,
              n_eval_episodes=2)
OURS = dict(n_directions=4, n_top=2, learning_rate=0.05, noise_std=0.02, zero_policy=True, reward_offset=-0.5,
            episodes_per_candidate=2)
OURS_OLD = {**{k: v for k, v in OURS.items() if k != "learning_rate"}, "step_size": 0.05}
# a value for each alias (and its primary name)
ALIAS_VALUES = {"n_delta": 4, "delta_std": 0.02, "alive_bonus_offset": -1.0, "n_eval_episodes": 2, "step_size": 0.03}


class _Rows(KVWriter):
    """The logger's dumps."""

    def __init__(self):
        self.rows = []

    def write(self, key_values, key_excluded, step=0):
        self.rows.append(dict(key_values))

    def close(self):
        pass


class _Solutions(BaseCallback):
    """The searcher's solution at the start of every population, and the config it was asked with."""

    def __init__(self):
        super().__init__()
        self.solutions, self.configs = [], []

    def _on_rollout_start(self) -> None:
        self.solutions.append(_solution(self.model.searcher))

    def _on_rollout_end(self) -> None:
        self.configs.append(self.model.searcher.config)

    def _on_step(self) -> bool:
        return True


def _sb3_solutions(model, total_timesteps: int, iterations: int) -> list[np.ndarray]:
    """``model``'s (an SB3 CEM or LSRS) solution after each of the ``iterations`` iterations of ``learn``."""
    callback = _Solutions()
    model.learn(total_timesteps, callback=callback)
    assert model.searcher.iteration == iterations
    return [*callback.solutions[1:], _solution(model.searcher)]


def _solution(searcher) -> np.ndarray:
    return np.array(searcher.theta if hasattr(searcher, "theta") else searcher.mean)


def _torchrl_solutions(search_class, task: str, n_envs: int, iterations: int, config, **kw) -> list[np.ndarray]:
    """The solution after each of ``iterations`` iterations of the TorchRL ``search_class`` (a linear policy
    without bias on ``task``'s batched env) built with ``kw``, whose config must be ``config``."""
    env = make_batched_env(task, n_envs)
    policy = TensorDictModule(nn.Linear(3, 3, bias=False), in_keys=["observation"], out_keys=["action"])
    search = search_class(policy, env, progress_bar=False, **kw)
    assert search.config == config
    solutions = []
    for _ in range(iterations):
        search.iteration()
        solutions.append(np.array(search.solution))
    env.close()
    return solutions


def _assert_same_solutions(sb3: list[np.ndarray], torchrl: list[np.ndarray]) -> None:
    """SB3's float64 numpy head and TorchRL's float32 torch policy: equal to float32 precision."""
    assert len(sb3) == len(torchrl)
    for a, b in zip(sb3, torchrl):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-8)


# ------------------------------------------------------------------------------------
# the names: same search, same parameters
# ------------------------------------------------------------------------------------


def test_ars_names_and_ours_give_the_same_search_and_parameters():
    task, horizon, iterations = "classic/Pendulum-v1", 200, 2
    models = [LSRS("LinearPolicy", task, seed=1, **kw) for kw in (ARS_KW, OURS, OURS_OLD)]
    ars = models[0]
    assert ars.searcher.config == LSRSConfig(n_directions=4, n_top=2, step_size=0.05, noise_std=0.02, zero_policy=True,
                                             reward_offset=-0.5, episodes_per_candidate=2)
    for other in models[1:]:
        assert other.searcher.config == ars.searcher.config
    for model in models:
        model.learn(iterations * 2 * 4 * 2 * horizon)
        assert model.searcher.iteration == iterations
    assert np.any(ars.searcher.theta != 0)  # it moved
    for other in models[1:]:
        np.testing.assert_array_equal(other.searcher.theta, ars.searcher.theta)  # the same code path: exact


def test_ars_names_on_sb3_give_the_parameters_of_our_names_on_torchrl():
    """Two code paths (SB3's float64 numpy head, TorchRL's float32 torch policy), the same search."""
    task, horizon, iterations = "lqr/dean", 100, 3
    kw = dict(n_delta=4, n_top=2, learning_rate=0.02, delta_std=0.05, alive_bonus_offset=0.5, n_eval_episodes=2)
    model = LSRS("LinearPolicy", task, seed=3, **kw)
    sb3 = _sb3_solutions(model, iterations * 8 * 2 * horizon, iterations)
    torchrl = _torchrl_solutions(TorchRLLSRS, task, 8, iterations, model.searcher.config, seed=3, n_directions=4,
                                 n_top=2, step_size=0.02, noise_std=0.05, reward_offset=0.5, episodes_per_candidate=2)
    _assert_same_solutions(sb3, torchrl)
    assert np.linalg.norm(sb3[-1]) > 0


def test_the_model_stores_the_primary_names_and_reads_the_aliases(tmp_path):
    model = LSRS("LinearPolicy", "lqr/dean", seed=0, **ARS_KW)
    for alias, (primary, _) in LSRS_ALIASES.items():
        assert alias not in vars(model) and primary in vars(model)
        assert getattr(model, alias) == getattr(model, primary)
    assert (model.n_directions, model.noise_std, model.learning_rate, model.reward_offset,
            model.episodes_per_candidate) == (4, 0.02, 0.05, -0.5, 2)
    model.n_delta = 6  # an alias writes its primary name; the next population uses it
    assert model.n_directions == 6 and model._config().n_directions == 6
    model.save(tmp_path / "m.zip")
    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        data = json.loads(archive.read("data"))
    assert not set(LSRS_ALIASES) & set(data)
    assert {"n_directions", "noise_std", "learning_rate", "reward_offset", "episodes_per_candidate"} <= set(data)


def test_signature_and_docstring_name_the_ars_keywords():
    params = inspect.signature(LSRS).parameters
    assert "learning_rate" in params and params["learning_rate"].default == LSRSConfig.step_size
    doc = inspect.getdoc(LSRS)
    for alias, (primary, _) in LSRS_ALIASES.items():
        assert params[alias].kind is inspect.Parameter.KEYWORD_ONLY
        assert params[alias].default == params[primary].default  # not giving it leaves the primary's default
        entry = doc.split(f":param {primary}:")[1].split(":param ")[0]
        assert f"``{alias}``" in entry, f":param {primary}: does not name {alias}"
    assert "ARS's ``learning_rate``" in doc.split(":param learning_rate:")[1].split(":param ")[0]


# ------------------------------------------------------------------------------------
# conflicts, unknown names, bad values
# ------------------------------------------------------------------------------------


@pytest.mark.parametrize("alias", list(LSRS_ALIASES))
def test_an_alias_with_its_primary_name_is_refused_naming_both(alias):
    primary = LSRS_ALIASES[alias][0]
    value = ALIAS_VALUES[alias]
    with pytest.raises(TypeError, match=rf"both {alias}=.* and {primary}="):
        LSRS("LinearPolicy", "lqr/dean", **{alias: value, primary: value})


def test_an_alias_with_its_primary_name_given_positionally_is_refused():
    with pytest.raises(TypeError, match=r"both n_delta=4 and n_directions \(positionally\)"):
        LSRS("LinearPolicy", "lqr/dean", 4, n_delta=4)


def test_unknown_keywords_are_pythons_type_error():
    with pytest.raises(TypeError, match="unexpected keyword argument 'n_deltas'"):
        LSRS("LinearPolicy", "lqr/dean", n_deltas=4)
    with pytest.raises(TypeError, match="unexpected keyword argument 'population_size'"):
        LSRS("LinearPolicy", "lqr/dean", population_size=4)


@pytest.mark.parametrize("kw, names", [
    (dict(delta_std=-0.1), ("noise_std", "delta_std=-0.1")),
    (dict(n_eval_episodes=0), ("episodes_per_candidate", "n_eval_episodes=0")),
    (dict(n_delta=2, n_top=4), ("n_top", "n_delta=2")),
    (dict(learning_rate=0.0), ("learning_rate",)),
    (dict(step_size=-1.0), ("learning_rate", "step_size=-1.0")),
])
def test_a_bad_value_given_by_an_ars_name_says_so(kw, names):
    with pytest.raises(ValueError) as err:
        LSRS("LinearPolicy", "lqr/dean", **kw)
    for name in names:
        assert name in str(err.value), str(err.value)


# ------------------------------------------------------------------------------------
# load: aliases in kwargs and custom_objects; files saved before the names changed
# ------------------------------------------------------------------------------------


def test_load_takes_aliases_in_kwargs_and_custom_objects(tmp_path):
    model = LSRS("LinearPolicy", "lqr/dean", seed=0, **ARS_KW)
    model.learn(100)
    model.save(tmp_path / "m.zip")
    loaded = LSRS.load(tmp_path / "m.zip", custom_objects={"step_size": 0.3})
    assert loaded.learning_rate == 0.3 and loaded._config().step_size == 0.3
    loaded = LSRS.load(tmp_path / "m.zip", env="lqr/dean", n_delta=6, delta_std=0.01)
    assert (loaded.n_directions, loaded.noise_std) == (6, 0.01)
    loaded.learn(100)
    assert loaded.searcher.config.n_directions == 6 and loaded.searcher.config.noise_std == 0.01
    with pytest.raises(TypeError, match="both n_delta=6 and n_directions=6"):
        LSRS.load(tmp_path / "m.zip", n_delta=6, n_directions=6)


def test_a_model_saved_with_a_step_size_attribute_still_loads(tmp_path):
    """Files saved before issue #23 hold ``step_size`` next to ``learning_rate`` (the same value)."""
    model = LSRS("LinearPolicy", "lqr/dean", n_directions=2, learning_rate=0.07, seed=0)
    model.learn(500)
    model.__dict__["step_size"] = model.learning_rate  # what the old class stored
    model.save(tmp_path / "old.zip")
    with zipfile.ZipFile(tmp_path / "old.zip") as archive:
        assert "step_size" in json.loads(archive.read("data"))
    loaded = LSRS.load(tmp_path / "old.zip", env="lqr/dean")
    assert "step_size" not in vars(loaded) and loaded.learning_rate == 0.07 and loaded.step_size == 0.07
    np.testing.assert_array_equal(loaded.searcher.theta, model.searcher.theta)
    loaded.learn(400, reset_num_timesteps=False)
    assert loaded.searcher.config.step_size == 0.07
    # SB3's custom_objects={"learning_rate": ...} wins over the stale attribute
    relearnt = LSRS.load(tmp_path / "old.zip", custom_objects={"learning_rate": 0.01})
    assert relearnt._config().step_size == 0.01


def test_an_old_files_own_step_size_is_its_setting(tmp_path):
    """Before issue #23, ``step_size`` was the setting and ``learning_rate`` a copy made at construction,
    stale after ``load(step_size=...)``: such a file's step_size is what it trains with."""
    model = LSRS("LinearPolicy", "lqr/dean", n_directions=2, learning_rate=0.02, seed=0)
    model.__dict__["step_size"] = 0.07  # the old class after load(..., step_size=0.07)
    model.save(tmp_path / "old.zip")
    loaded = LSRS.load(tmp_path / "old.zip", env="lqr/dean")
    assert loaded.learning_rate == 0.07 and loaded._config().step_size == 0.07


# ------------------------------------------------------------------------------------
# ARS's other arguments: learn(async_eval=...), the policies
# ------------------------------------------------------------------------------------


def test_learn_refuses_async_eval_and_says_what_to_do_instead():
    model = LSRS("LinearPolicy", "lqr/dean", n_delta=2, seed=0)

    class FakeAsyncEval:  # sb3-contrib's AsyncEval holds one remote per worker
        remotes = (None, None, None)

    with pytest.raises(ValueError, match=r"async_eval.*n_workers=3"):
        model.learn(100, async_eval=FakeAsyncEval())
    assert model.num_timesteps == 0
    model.learn(100, async_eval=None)  # ARS's default
    assert model.num_timesteps >= 100


@pytest.mark.parametrize("ars_policy, policy_kwargs, ours", [
    ("LinearPolicy", None, None),
    ("LinearPolicy", dict(with_bias=True), dict(with_bias=True)),
    ("MlpPolicy", dict(net_arch=[16]), dict(net_arch=[16], activation_fn=nn.ReLU, squash_output=True)),
])
def test_ars_policies_are_built_by_the_policy_kwargs_the_docstring_gives(ars_policy, policy_kwargs, ours):
    """sb3-contrib's ARS policy and LSRS's, with the same flat parameters, predict the same actions."""
    ars = ARS(ars_policy, "Pendulum-v1", policy_kwargs=policy_kwargs, zero_policy=False, seed=0)
    model = LSRS(ars_policy, "classic/Pendulum-v1", policy_kwargs=ours, normalize_observations=False, seed=0)
    theta = torch.nn.utils.parameters_to_vector(ars.policy.parameters()).detach().numpy()
    assert model.policy.n_params == theta.size
    model.policy.set_flat_parameters(theta)
    obs = np.stack([model.observation_space.sample() for _ in range(64)]) * 3.0
    expected, _ = ars.policy.predict(obs, deterministic=True)
    actual, _ = model.policy.predict(obs, deterministic=True)
    np.testing.assert_allclose(actual, expected, rtol=1e-5, atol=1e-6)
    assert np.ptp(expected) > 0.1  # not all clipped to one value


def test_with_bias_and_bias_together_are_refused():
    with pytest.raises(TypeError, match="both with_bias=True and bias=False"):
        LSRS("LinearPolicy", "lqr/dean", policy_kwargs=dict(with_bias=True, bias=False))


# ------------------------------------------------------------------------------------
# the zoo's ARS settings, unchanged
# ------------------------------------------------------------------------------------


@pytest.mark.parametrize("zoo_name, task", [("HalfCheetah-v4", "mujoco/HalfCheetah-v5"),
                                            ("Hopper-v4", "mujoco/Hopper-v5")])
def test_the_zoos_ars_settings_run_through_lsrs_unchanged(zoo_name, task):
    from benchmarks.zoo_settings import zoo_entry

    entry, env_id = zoo_entry("ars", task)  # the installed rl_zoo3's hyperparams/ars.yml
    assert env_id == zoo_name
    hyperparams = {k: v for k, v in entry.items() if k not in ZOO_OWN_KEYS}
    policy = hyperparams.pop("policy")
    model = LSRS(policy, task, seed=0, **hyperparams)
    cfg = model.searcher.config
    assert (cfg.n_directions, cfg.n_top, cfg.step_size, cfg.noise_std, cfg.reward_offset) == (
        hyperparams["n_delta"], hyperparams["n_top"], hyperparams["learning_rate"], hyperparams["delta_std"],
        hyperparams["alive_bonus_offset"])
    model.learn(1)  # one population
    assert model.searcher.iteration == 1
    assert model.num_timesteps >= 2 * hyperparams["n_delta"]
    assert np.any(model.searcher.theta != 0)


# ------------------------------------------------------------------------------------
# CEM's learning_rate on both faces
# ------------------------------------------------------------------------------------


def test_sb3_cem_learning_rate_is_sb3s_attribute_and_the_searchers(tmp_path):
    model = CEM("LinearPolicy", "lqr/dean", population_size=4, init_std=0.05, learning_rate=1e-3, seed=0)
    assert model.learning_rate == 1e-3 and model.lr_schedule(1.0) == 1e-3
    assert model.searcher.config.learning_rate == 1e-3
    capture = _Rows()
    model.set_logger(Logger(None, [capture]))
    model.learn(400)
    assert capture.rows and all(row["train/learning_rate"] == 1e-3 for row in capture.rows)
    model.save(tmp_path / "c.zip")
    loaded = CEM.load(tmp_path / "c.zip", custom_objects={"learning_rate": 2e-5})
    assert loaded.learning_rate == 2e-5 and loaded._config().learning_rate == 2e-5


def test_sb3_cem_learning_rate_may_be_a_schedule():
    model = CEM("LinearPolicy", "lqr/dean", population_size=4, init_std=0.05,
                learning_rate=lambda progress: 0.5 * progress, seed=0)
    callback = _Solutions()
    model.learn(4 * 4 * 100, callback=callback)
    rates = [cfg.learning_rate for cfg in callback.configs]
    assert rates[0] == 0.5 and np.all(np.diff(rates) < 0)


def test_sb3_and_torchrl_cem_give_the_same_smoothed_means():
    task, horizon, iterations, n = "lqr/dean", 100, 3, 8
    kw = dict(population_size=n, elite=0.5, init_std=0.1, learning_rate=0.3)
    model = CEM("LinearPolicy", task, seed=2, **kw)
    assert model.searcher.config.learning_rate == 0.3
    sb3 = _sb3_solutions(model, iterations * n * horizon, iterations)
    torchrl = _torchrl_solutions(TorchRLCEM, task, n, iterations, model.searcher.config, seed=2, **kw)
    _assert_same_solutions(sb3, torchrl)
    unsmoothed = CEM("LinearPolicy", task, seed=2, **{**kw, "learning_rate": 1.0})
    unsmoothed.learn(n * horizon)
    assert not np.allclose(unsmoothed.searcher.mean, sb3[0])  # the smoothing changed the step


def test_torchrl_cem_learning_rate_is_keyword_only_with_the_configs_default():
    params = inspect.signature(TorchRLCEM).parameters
    assert params["learning_rate"].kind is inspect.Parameter.KEYWORD_ONLY
    assert params["learning_rate"].default == CEMConfig.learning_rate == 1.0
    assert {f.name for f in dataclasses.fields(CEMConfig)} <= set(inspect.signature(CEM).parameters)


def test_positional_arguments_follow_ars_order():
    """ARS(policy, env, n_delta, n_top, learning_rate, delta_std): the same positions mean the same in LSRS."""
    model = LSRS("LinearPolicy", "lqr/dean", 8, 4, 0.02, 0.05, seed=0)
    assert (model.n_directions, model.n_top, model.learning_rate, model.noise_std) == (8, 4, 0.02, 0.05)
