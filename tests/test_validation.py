"""Bad hyperparameters and bad input fail at construction with a ValueError naming the parameter,
its value and what it accepts (issue #18, item 5); ``load``/``set_env`` take task ids and
refuse another algorithm's file.

The rules live once in core (:mod:`pg_ext.core.validation`, the search configs of
:mod:`pg_ext.core.searchers`); these tests go through every face that takes them.
"""

from __future__ import annotations

import json
import re
import zipfile

import numpy as np
import pytest
import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.modules import ProbabilisticActor, ValueOperator

from pg_ext.core import validation
from pg_ext.core.searchers import CEMConfig, LSRSConfig
from pg_ext.sb3 import CEM, LSRS, PG, QVAC
from pg_ext.sb3._env import SAVED_BY
from pg_ext.torchrl import CEM as TorchRLCEM
from pg_ext.torchrl import LSRS as TorchRLLSRS
from pg_ext.torchrl import PGLoss, PGTrainer, QVACLoss, QVACOptimizationStepper, QVACTrainer

torch.set_num_threads(1)
pytestmark = pytest.mark.filterwarnings("ignore:.*experimental/prototype feature:UserWarning")

NAN, INF = float("nan"), float("inf")
LQR, PENDULUM = "lqr/dean", "classic/Pendulum-v1"


def _shown(value) -> str:
    return repr(value.item() if isinstance(value, np.generic) else value)


def _raises_naming(name: str, value, call) -> str:
    """``call()`` raises a ValueError whose message names ``name`` and shows ``value``; the message."""
    with pytest.raises(ValueError, match=re.escape(name)) as err:
        call()
    message = str(err.value)
    assert _shown(value) in message, message
    assert "must be" in message, message  # ... and says what is accepted
    return message


# ------------------------------------------------------------------------------------
# the helpers
# ------------------------------------------------------------------------------------


@pytest.mark.parametrize("value", [2.5, 8.0, True, "8", None, np.float64(3.0)])
def test_check_int_refuses_what_is_not_an_integer(value):
    msg = _raises_naming("n", value, lambda: validation.check_int("n", value, 1))
    assert "must be an integer >= 1" in msg


def test_check_int_accepts_numpy_integers_and_returns_an_int():
    out = validation.check_int("n", np.int64(4), 1)
    assert out == 4 and type(out) is int
    assert validation.check_int("n", None, 1, optional=True) is None
    with pytest.raises(ValueError, match=r"n must be in \[1, 3\]; got 4"):
        validation.check_int("n", 4, 1, 3)


@pytest.mark.parametrize("value", [NAN, INF, -INF])
def test_check_float_refuses_non_finite_values_whatever_the_range(value):
    msg = _raises_naming("x", value, lambda: validation.check_float("x", value))
    assert "finite" in msg


def test_check_float_ranges_and_types():
    assert validation.check_float("x", np.float32(0.5), 0, 1) == 0.5
    assert type(validation.check_float("x", 1, 0)) is float
    with pytest.raises(ValueError, match=r"x must be in \(0, 1\]; got 0.0"):
        validation.check_float("x", 0.0, 0, 1, low_open=True)
    with pytest.raises(ValueError, match=r"x must be a real number >= 0; got True"):
        validation.check_float("x", True, 0)
    with pytest.raises(ValueError, match=r"x must be a real number >= 0; got 'a'"):
        validation.check_float("x", "a", 0)
    with pytest.raises(ValueError, match=r"x must be > 0 or None; got -1.0"):
        validation.check_float("x", -1.0, 0, low_open=True, optional=True)


def test_check_choice_and_bool():
    with pytest.raises(ValueError, match=r"unknown mode 'c'; mode must be 'a' or 'b'"):
        validation.check_choice("mode", "c", ("a", "b"))
    with pytest.raises(ValueError, match=r"flag must be True or False; got 1"):
        validation.check_bool("flag", 1)
    assert validation.check_bool("flag", np.bool_(True)) is True


def test_an_unknown_parameter_name_is_a_programming_error():
    with pytest.raises(TypeError, match="no validation rule"):
        validation.validate_pg_hyperparameters("PG", n_stpes=10)


# ------------------------------------------------------------------------------------
# LSRS and CEM: core's configs, and every face that builds them
# ------------------------------------------------------------------------------------

BAD_LSRS = [
    ("step_size", -0.02), ("step_size", 0.0), ("step_size", NAN), ("step_size", INF),
    ("noise_std", NAN), ("noise_std", INF), ("noise_std", 0.0), ("noise_std", -0.03),
    ("n_directions", 2.5), ("n_directions", 0), ("n_directions", True), ("n_directions", "8"),
    ("n_top", 2.5), ("n_top", 0), ("n_top", 9),
    ("episodes_per_candidate", 1.5), ("episodes_per_candidate", 0),
    ("reward_offset", NAN), ("reward_offset", INF),
    ("antithetic", "yes"), ("scale_by_return_std", None), ("normalize_observations", 1),
    ("common_random_numbers", "no"), ("directions", "sobol"), ("update", "sgd"),
]
BAD_CEM = [
    ("init_std", INF), ("init_std", NAN), ("init_std", 0.0), ("init_std", -0.5),
    ("population_size", 2.5), ("population_size", 0), ("population_size", False),
    ("elite", 0.0), ("elite", 1.5), ("elite", NAN), ("elite", True), ("elite", "best"),
    ("extra_noise", -1.0), ("extra_noise", NAN), ("extra_noise", INF),
    ("extra_noise_decay", -0.1), ("extra_noise_decay", INF), ("extra_noise_schedule", "cosine"),
    ("episodes_per_candidate", 0), ("episodes_per_candidate", 2.0), ("reward_offset", NAN),
    ("normalize_observations", "yes"), ("common_random_numbers", 0),
    ("learning_rate", 0.0), ("learning_rate", 1.5), ("learning_rate", -0.1), ("learning_rate", NAN),
]


@pytest.mark.parametrize("name, value", BAD_LSRS)
def test_lsrs_config_names_each_bad_field(name, value):
    _raises_naming(name, value, lambda: LSRSConfig(**{name: value}))


@pytest.mark.parametrize("name, value", BAD_CEM)
def test_cem_config_names_each_bad_field(name, value):
    _raises_naming(name, value, lambda: CEMConfig(**{name: value}))


@pytest.mark.parametrize("decay", [0.0, 1.5, NAN])
def test_cem_geometric_decay_must_be_a_rate(decay):
    msg = _raises_naming("extra_noise_decay", decay,
                         lambda: CEMConfig(extra_noise=1.0, extra_noise_decay=decay, extra_noise_schedule="geometric"))
    assert "geometric" in msg


def test_configs_accept_numpy_scalars_and_store_plain_values():
    cfg = LSRSConfig(n_directions=np.int64(4), n_top=np.int32(2), step_size=np.float32(0.5), noise_std=1)
    assert (cfg.n_directions, cfg.n_top, cfg.step_size, cfg.noise_std) == (4, 2, 0.5, 1.0)
    assert type(cfg.n_directions) is int and type(cfg.noise_std) is float
    cem = CEMConfig(population_size=np.int64(8), elite=1, extra_noise_schedule="geometric", extra_noise_decay=0.9)
    assert (cem.population_size, cem.elite) == (8, 1.0)


@pytest.mark.parametrize("name", ["learning_rate", "step_size", "noise_std", "delta_std"])
def test_sb3_lsrs_checks_a_schedule_at_its_start(name):
    _raises_naming(name, -0.02, lambda: LSRS("LinearPolicy", LQR, **{name: lambda progress: -0.02}))


@pytest.mark.parametrize("cls", [LSRS, CEM])
@pytest.mark.parametrize("name, value", [
    ("n_workers", 1.5), ("n_workers", -1), ("envs_per_worker", 0), ("envs_per_worker", 2.5),
    ("stats_window_size", 0), ("seed", -1), ("seed", 1.5), ("zero_policy", "yes"), ("verbose", 0.5),
])
def test_sb3_search_refuses_bad_sb3_options(cls, name, value):
    _raises_naming(name, value, lambda: cls("LinearPolicy", LQR, **{name: value}))


def test_sb3_cem_checks_a_learning_rate_schedule_at_its_start():
    _raises_naming("learning_rate", 1.5, lambda: CEM("LinearPolicy", LQR, learning_rate=lambda progress: 1.5))


# SB3's LSRS: its step is learning_rate (core's step_size); sb3-contrib ARS's names are aliases (issue #23)
@pytest.mark.parametrize("name, value", [
    ("learning_rate", -0.02), ("learning_rate", NAN), ("n_delta", 0), ("n_delta", 2.5), ("delta_std", INF),
    ("alive_bonus_offset", NAN), ("n_eval_episodes", 0),
])
def test_sb3_lsrs_names_the_keyword_given(name, value):
    _raises_naming(name, value, lambda: LSRS("LinearPolicy", LQR, **{name: value}))


@pytest.mark.parametrize("name, value", [("step_size", -0.02), ("n_directions", 2.5), ("noise_std", NAN)])
def test_torchrl_lsrs_refuses_bad_hyperparameters(name, value):
    # the config is checked before the policy and the env are even looked at
    _raises_naming(name, value, lambda: TorchRLLSRS(None, None, **{name: value}))


@pytest.mark.parametrize("name, value", [("init_std", INF), ("population_size", 2.5), ("elite", 0.0),
                                         ("learning_rate", 1.5)])
def test_torchrl_cem_refuses_bad_hyperparameters(name, value):
    _raises_naming(name, value, lambda: TorchRLCEM(None, None, **{name: value}))


# ------------------------------------------------------------------------------------
# PG and QVAC on SB3
# ------------------------------------------------------------------------------------

BAD_SHARED = [
    ("gamma", 1.5), ("gamma", -0.1), ("gamma", NAN),
    ("max_grad_norm", -0.5), ("max_grad_norm", 0.0), ("max_grad_norm", NAN),
    ("learning_rate", NAN), ("learning_rate", INF), ("learning_rate", 0.0), ("learning_rate", -1e-3),
    ("n_steps", 2.5), ("n_steps", 0), ("ent_coef", -0.01), ("ent_coef", NAN),
    ("n_critic_epochs", -1), ("n_critic_epochs", 1.5), ("critic_batch_size", 0), ("critic_batch_size", 64.0),
    ("critic_learning_rate", 0.0), ("critic_learning_rate", NAN), ("critic", "cubic"),
    ("stats_window_size", 0), ("seed", -1),
]
BAD_PG = [*BAD_SHARED, ("baseline", "median"), ("returns", "discounted"), ("baseline_estimate", "independent"),
          ("state_discount", "yes")]
BAD_QVAC = [
    *BAD_SHARED, ("gae_lambda", 1.5), ("gae_lambda", NAN), ("n_actor_epochs", 0), ("n_actor_epochs", 2.5),
    ("actor_batch_size", 0), ("actor_batch_size", 16.5), ("clip_range", 0.0), ("clip_range", -0.2), ("clip_range", NAN),
    ("consistency_coef", -1.0), ("consistency_coef", INF), ("n_consistency_samples", 0), ("rollout", "segments"),
    ("critic_target", "mc"), ("normalize_advantage", "yes"),
]


# each SB3 algorithm with its policy and task, and the hyperparameters it must refuse
SB3_BAD = {(LSRS, "LinearPolicy", LQR): BAD_LSRS, (CEM, "LinearPolicy", LQR): BAD_CEM,
           (PG, "MlpPolicy", PENDULUM): BAD_PG, (QVAC, "MlpPolicy", PENDULUM): BAD_QVAC}


@pytest.mark.parametrize("cls, policy, env, name, value", [
    pytest.param(cls, policy, env, name, value, id=f"{cls.__name__}-{name}-{value!r}")
    for (cls, policy, env), bad in SB3_BAD.items() for name, value in bad
])
def test_sb3_refuses_bad_hyperparameters(cls, policy, env, name, value):
    _raises_naming(name, value, lambda: cls(policy, env, **{name: value}))


@pytest.mark.parametrize("cls", [PG, QVAC])
def test_sb3_actor_critic_checks_a_learning_rate_schedule_at_its_start(cls):
    _raises_naming("learning_rate", -1.0, lambda: cls("MlpPolicy", PENDULUM, learning_rate=lambda p: -1.0))


@pytest.mark.parametrize("cls, kwargs", [
    (LSRS, dict(step_size=-0.02)), (CEM, dict(init_std=INF)), (PG, dict(gamma=1.5)), (QVAC, dict(max_grad_norm=-0.5)),
])
def test_hyperparameters_are_checked_before_the_env_is_built(cls, kwargs):
    # the env id does not exist: a check after building the env would fail on it instead
    policy = "LinearPolicy" if cls in (LSRS, CEM) else "MlpPolicy"
    _raises_naming(next(iter(kwargs)), next(iter(kwargs.values())), lambda: cls(policy, "NoSuchEnv-v0", **kwargs))


# ------------------------------------------------------------------------------------
# PG and QVAC on TorchRL: the losses and the trainers
# ------------------------------------------------------------------------------------


def _actor():
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, 4))
    module = TensorDictModule(nn.Sequential(net, NormalParamExtractor()), in_keys=["observation"],
                              out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=Normal, out_keys=["action"])


def _value():
    return ValueOperator(nn.Linear(3, 1), in_keys=["observation"])


def _qvalue():
    return ValueOperator(nn.Linear(5, 1), in_keys=["observation", "action"], out_keys=["state_action_value"])


@pytest.mark.parametrize("name, value", [
    ("gamma", 1.5), ("gamma", NAN), ("baseline", "median"), ("form", "discounted"), ("optimal_estimate", "x"),
    ("mean_estimate", "x"), ("state_discount", "yes"), ("value_coeff", -1.0), ("value_coeff", NAN),
    ("td_target", "monte_carlo"), ("allow_partial_trajectories", 1), ("entropy_coeff", -0.1),
    ("entropy_coeff", NAN), ("samples_mc_entropy", 0), ("samples_mc_entropy", 1.5),
])
def test_pg_loss_refuses_bad_hyperparameters(name, value):
    _raises_naming(name, value, lambda: PGLoss(_actor(), **{name: value}))


@pytest.mark.parametrize("name, value", [
    ("gamma", 1.5), ("gamma", -0.5), ("consistency_coeff", -1.0), ("consistency_coeff", NAN),
    ("consistency_samples", 0), ("consistency_samples", 2.5), ("consistency_detach", "both"),
    ("qvalue_coeff", -1.0), ("value_coeff", INF), ("td_target", "x"), ("normalize_advantage", "yes"),
    ("clip_epsilon", 0.0), ("clip_epsilon", -0.2), ("clip_epsilon", NAN), ("entropy_coeff", -1.0),
    ("samples_mc_entropy", 0),
])
def test_qvac_loss_refuses_bad_hyperparameters(name, value):
    _raises_naming(name, value, lambda: QVACLoss(_actor(), _qvalue(), _value(), **{name: value}))


@pytest.mark.parametrize("make", [lambda: PGLoss(_actor()), lambda: QVACLoss(_actor(), _qvalue(), _value())])
def test_make_value_estimator_checks_gamma_as_the_constructor_does(make):
    loss = make()
    _raises_naming("gamma", 1.5, lambda: loss.make_value_estimator(gamma=1.5))
    assert loss.make_value_estimator(gamma=0.5).gamma == 0.5


@pytest.mark.parametrize("name, value", [
    ("total_frames", 0), ("total_frames", 1e6), ("optim_steps_per_batch", 0), ("clip_norm", -0.5),
    ("clip_norm", NAN), ("clip_grad_norm", "yes"),
])
def test_pg_trainer_refuses_bad_hyperparameters(name, value):
    kwargs = dict(collector=None, total_frames=1000, loss_module=None, optimizer=None)
    kwargs[name] = value
    _raises_naming(name, value, lambda: PGTrainer(**kwargs))


@pytest.mark.parametrize("name, value", [
    ("total_frames", 2.5), ("frames_per_batch", 0), ("learning_rate", NAN), ("learning_rate", -1e-3),
    ("value_learning_rate", 0.0), ("split_trajs", "yes"), ("clip_norm", -0.5),
])
def test_pg_trainer_from_env_checks_before_building_anything(name, value):
    kwargs = dict(total_frames=1000, frames_per_batch=100)
    kwargs[name] = value
    _raises_naming(name, value, lambda: PGTrainer.from_env(None, actor=None, **kwargs))


@pytest.mark.parametrize("name, value", [
    ("critic_steps", -1), ("critic_steps", 2.5), ("actor_steps", -1), ("minibatch_size", 0), ("minibatch_size", 1.5),
])
def test_qvac_stepper_refuses_bad_hyperparameters(name, value):
    _raises_naming(name, value, lambda: QVACOptimizationStepper(None, None, **{name: value}))


def test_qvac_stepper_refuses_an_iteration_that_does_nothing():
    with pytest.raises(ValueError, match="critic_steps and actor_steps must be >= 0, not both 0"):
        QVACOptimizationStepper(None, None, critic_steps=0, actor_steps=0)


@pytest.mark.parametrize("name, value", [
    ("total_frames", 0), ("critic_steps", 1.5), ("minibatch_size", 0), ("clip_norm", -0.5),
])
def test_qvac_trainer_refuses_bad_hyperparameters(name, value):
    kwargs = dict(collector=None, total_frames=1000, loss_module=None, actor_optimizer=None, critic_optimizer=None)
    kwargs[name] = value
    _raises_naming(name, value, lambda: QVACTrainer(**kwargs))


@pytest.mark.parametrize("name, value", [
    ("frames_per_batch", 2.5), ("actor_learning_rate", NAN), ("critic_learning_rate", 0.0), ("actor_steps", -1),
    ("clip_norm", -0.5),
])
def test_qvac_trainer_from_env_checks_before_building_anything(name, value):
    kwargs = dict(total_frames=1000)
    kwargs[name] = value
    _raises_naming(name, value, lambda: QVACTrainer.from_env(None, actor=None, qvalue=None, value=None, **kwargs))


# ------------------------------------------------------------------------------------
# load and set_env: task ids, and another algorithm's file
# ------------------------------------------------------------------------------------

_FACTORIES = {
    "LSRS": (LSRS, lambda: LSRS("LinearPolicy", LQR, seed=0), LQR),
    "CEM": (CEM, lambda: CEM("LinearPolicy", LQR, seed=0), LQR),
    "PG": (PG, lambda: PG("MlpPolicy", PENDULUM, n_steps=200, seed=0), PENDULUM),
    "QVAC": (QVAC, lambda: QVAC("MlpPolicy", PENDULUM, seed=0), PENDULUM),
}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """One saved file per algorithm, and the same files without the saved algorithm name (older saves)."""
    root = tmp_path_factory.mktemp("saved")
    files, unmarked = {}, {}
    for name, (_, make, _) in _FACTORIES.items():
        files[name] = root / f"{name}.zip"
        make().save(files[name])
        unmarked[name] = root / f"{name}_unmarked.zip"
        with zipfile.ZipFile(files[name]) as src, zipfile.ZipFile(unmarked[name], "w") as dst:
            for item in src.namelist():
                content = src.read(item)
                if item == "data":
                    data = json.loads(content)
                    assert SAVED_BY in data
                    del data[SAVED_BY]
                    content = json.dumps(data).encode()
                dst.writestr(item, content)
    return files, unmarked


PAIRS = [(saver, loader) for saver in _FACTORIES for loader in _FACTORIES if saver != loader]


@pytest.mark.parametrize("saver, loader", PAIRS)
@pytest.mark.parametrize("marked", [True, False], ids=["named", "recognised"])
def test_load_refuses_another_algorithms_file(saved, saver, loader, marked):
    path = (saved[0] if marked else saved[1])[saver]
    cls = _FACTORIES[loader][0]
    with pytest.raises(ValueError, match=rf"{loader}\.load: .* was saved by .*{saver}.* not by {loader}") as err:
        cls.load(path)
    assert f"{saver}.load" in str(err.value)


@pytest.mark.parametrize("name", list(_FACTORIES))
@pytest.mark.parametrize("marked", [True, False], ids=["named", "recognised"])
def test_load_takes_a_task_id_and_its_own_file(saved, name, marked):
    cls, _, env_id = _FACTORIES[name]
    path = (saved[0] if marked else saved[1])[name]
    model = cls.load(path, env=env_id)
    assert type(model) is cls and model.get_env() is not None and model.n_envs == 1
    assert not hasattr(model, SAVED_BY)  # the name is read from the file, not kept on the model


@pytest.mark.parametrize("name", list(_FACTORIES))
def test_set_env_takes_a_task_id(saved, name):
    cls, _, env_id = _FACTORIES[name]
    model = cls.load(saved[0][name])
    model.set_env(env_id)
    assert model.get_env() is not None and model.get_env().num_envs == 1


def test_pg_load_and_set_env_take_a_gymnasium_id(saved):
    model = PG.load(saved[0]["PG"], env="Pendulum-v1")
    model.set_env("Pendulum-v1")
    assert model.get_env().num_envs == 1


def test_load_from_a_file_object_leaves_it_readable(saved):
    with open(saved[0]["CEM"], "rb") as f:
        with pytest.raises(ValueError, match=r"saved by pg_ext.sb3.cem.CEM"):
            LSRS.load(f)
        assert f.tell() == 0
        assert isinstance(CEM.load(f), CEM)



# ---- the keywords after the method's hyperparameters: defaults set once, unknown names refused (issue #19)

def _torchrl_search(cls, **options):
    from pg_ext.torchrl import make_batched_env

    env = make_batched_env(PENDULUM, 2, seed=0)
    policy = TensorDictModule(nn.Linear(3, 1), in_keys=["observation"], out_keys=["action"])
    return cls(policy, env, progress_bar=False, **options)


@pytest.mark.parametrize("build, typo, hint", [
    (lambda **kw: CEM("LinearPolicy", PENDULUM, **kw), "n_wrkers", "n_workers"),
    (lambda **kw: LSRS("LinearPolicy", PENDULUM, **kw), "tensorboard_logs", "tensorboard_log"),
    (lambda **kw: PG("MlpPolicy", PENDULUM, **kw), "sed", "seed"),
    (lambda **kw: QVAC("MlpPolicy", PENDULUM, **kw), "critic_learnig_rate", "critic_learning_rate"),
    (lambda **kw: _torchrl_search(TorchRLLSRS, **kw), "backnd", "backend"),
    (lambda **kw: _torchrl_search(TorchRLCEM, **kw), "observation_keys", "observation_key"),
], ids=["sb3-CEM", "sb3-LSRS", "sb3-PG", "sb3-QVAC", "torchrl-LSRS", "torchrl-CEM"])
def test_an_unknown_keyword_is_a_type_error_naming_the_closest_argument(build, typo, hint):
    with pytest.raises(TypeError, match=rf"__init__\(\) got an unexpected keyword argument '{typo}'; did you mean "
                                        rf"'{hint}'\?"):
        build(**{typo: 1})


def test_the_keywords_after_the_hyperparameters_take_their_defaults_from_one_table():
    """SB3's own arguments and the evaluation options are defaulted once (a table per face), not per class,
    and those tables hold SB3's and the project's documented values."""
    from pg_ext.sb3._env import SB3_ARGUMENT_DEFAULTS
    from pg_ext.sb3._population_glue import SEARCH_ARGUMENT_DEFAULTS
    from pg_ext.torchrl.search import SEARCH_OPTION_DEFAULTS

    assert SB3_ARGUMENT_DEFAULTS == {"policy_kwargs": None, "stats_window_size": 100, "tensorboard_log": None,
                                     "verbose": 0, "seed": None, "device": "auto", "_init_setup_model": True}
    for model in (CEM("LinearPolicy", PENDULUM), LSRS("LinearPolicy", PENDULUM)):
        assert (model.n_workers, model.envs_per_worker, model.backend, model.evaluation, model.worker_timeout,
                model.ray_address) == (1, 8, "local", "auto", None, None)
        assert model.device.type == SEARCH_ARGUMENT_DEFAULTS["device"] == "cpu"
        assert model._stats_window_size == 100 and model.seed is None and model.verbose == 0
    for model in (PG("MlpPolicy", PENDULUM), QVAC("MlpPolicy", PENDULUM)):
        assert (model.seed, model.verbose, model.tensorboard_log, model._stats_window_size) == (None, 0, None, 100)
    given = PG("MlpPolicy", PENDULUM, seed=7, stats_window_size=5, _init_setup_model=False)
    assert (given.seed, given._stats_window_size) == (7, 5) and not hasattr(given, "policy")  # not set up
    assert SEARCH_OPTION_DEFAULTS["envs_per_worker"] == 8
    for cls in (TorchRLLSRS, TorchRLCEM):
        search = _torchrl_search(cls)
        assert (search.seed, search.observation_key, search.log_interval, search.max_episode_steps) == (
            0, "observation", 1, None)
        assert _torchrl_search(cls, seed=5).seed == 5
