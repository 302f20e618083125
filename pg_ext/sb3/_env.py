"""What the four pg_ext SB3 algorithms share around SB3: attaching an env, their SB3-side options, saved files.

SB3's ``BaseAlgorithm.__init__`` asserts finite Box bounds, and ``lqr/dean``'s controls
are unbounded, so the classes attach their env here instead: the same wrapping
(``maybe_make_env``, ``_wrap_env`` with a Monitor) and the same space checks, and a
string may also be a pg_ext task id (``"lqr/dean"``), wherever an env is taken: the
constructor, ``set_env`` and ``load`` (:func:`as_env`).

:func:`check_options` checks the options of the SB3 side (workers, logging window,
seed); the methods' hyperparameters are checked in core (:mod:`pg_ext.core.validation`,
the search configs of :mod:`pg_ext.core.searchers`).

Saved files name the algorithm that saved them (:data:`SAVED_BY`, written by ``save``);
:func:`check_saved_algorithm` makes ``load`` refuse another algorithm's file with a
``ValueError`` naming both, instead of failing on a missing key. Files saved before the
name was written are recognised by what they hold.
"""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Mapping
from typing import Any, TypedDict

import gymnasium as gym
from gymnasium import spaces
from stable_baselines3.common.save_util import json_to_data, open_path
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize

from pg_ext.core.spaces import check_action_space, check_observation_space
from pg_ext.core.validation import Rule, validate_hyperparameters

# the attribute a pg_ext SB3 algorithm stores in its saved data: {"algorithm": "LSRS", "class": "pg_ext.sb3.lsrs.LSRS"}
SAVED_BY = "_pg_ext_saved_by"


def env_from_id(env_id: str) -> gym.Env:
    """A gymnasium env for a pg_ext task id (``"lqr/dean"``) or a gymnasium id (``"Pendulum-v1"``)."""
    from pg_ext.envs import TASKS, make_gym_env

    if env_id in TASKS:
        return make_gym_env(env_id)
    return gym.make(env_id)


def as_env(env):
    """``env``, or the env it names if it is a string (a pg_ext task id or a gymnasium id); None stays None."""
    return env_from_id(env) if isinstance(env, str) else env


_OPTIONS = {
    "n_workers": Rule("int", low=0),
    "envs_per_worker": Rule("int", low=1),
    "worker_timeout": Rule("float", low=0, low_open=True, optional=True),
    "zero_policy": Rule("bool"),
    "stats_window_size": Rule("int", low=1),
    "seed": Rule("int", low=0, high=2**32 - 1, optional=True),
    "verbose": Rule("int", low=0),
}


def check_options(owner: str, **values: Any) -> dict[str, Any]:
    """Check the SB3-side options of a pg_ext algorithm (``n_workers``, ``envs_per_worker``,
    ``zero_policy``, ``stats_window_size``, ``seed``, ``verbose``): ``ValueError`` naming the bad one."""
    return validate_hyperparameters(owner, _OPTIONS, values)


class SB3Arguments(TypedDict, total=False):
    """SB3's own constructor arguments, which every pg_ext algorithm takes as keywords after the method's
    hyperparameters (``**sb3_arguments``); their defaults are :data:`SB3_ARGUMENT_DEFAULTS`, set once here
    rather than in each class's signature."""

    policy_kwargs: dict[str, Any] | None
    stats_window_size: int
    tensorboard_log: str | None
    verbose: int
    seed: int | None
    device: Any  # th.device | str
    _init_setup_model: bool


SB3_ARGUMENT_DEFAULTS: dict[str, Any] = {"policy_kwargs": None, "stats_window_size": 100, "tensorboard_log": None,
                                         "verbose": 0, "seed": None, "device": "auto", "_init_setup_model": True}
# those SB3's BaseAlgorithm.__init__ takes as they are given (the set-up flag is the algorithm's own)
BASE_ALGORITHM_ARGUMENTS = tuple(name for name in SB3_ARGUMENT_DEFAULTS if name != "_init_setup_model")


def base_algorithm_arguments(arguments: Mapping[str, Any]) -> dict[str, Any]:
    """The entries of a pg_ext constructor's ``arguments`` (its ``locals()``) that go to SB3's
    ``BaseAlgorithm.__init__`` unchanged (:data:`BASE_ALGORITHM_ARGUMENTS`)."""
    return {name: arguments[name] for name in BASE_ALGORITHM_ARGUMENTS}


def check_spaces(owner: str, observation_space: spaces.Space, action_space: spaces.Space,
                 refused_observations: Mapping[type[spaces.Space], str] | None = None,
                 refused_actions: Mapping[type[spaces.Space], str] | None = None) -> None:
    """Raise ``ValueError`` naming the space and ``owner`` unless the spaces are ones SB3's A2C and PPO take.

    Observations: ``Box`` of any shape, ``Discrete``, ``MultiDiscrete``, ``MultiBinary``,
    or a (not nested) ``Dict`` of those. Actions: ``Box`` of any shape, ``Discrete``,
    ``MultiDiscrete``, ``MultiBinary(n)`` (a multi-dimensional one is refused, as SB3 does).
    The rules are core's (:func:`pg_ext.core.spaces.check_observation_space`,
    :func:`~pg_ext.core.spaces.check_action_space`).

    :param owner: the algorithm or policy checking, named in the message
    :param observation_space: the env's observation space
    :param action_space: the env's action space
    :param refused_observations: observation space types ``owner`` does not take (inside a
        ``Dict`` too), each with the reason, e.g. ``{spaces.Dict: "..."}``
    :param refused_actions: action space types ``owner`` does not take, each with the reason
    """
    check_observation_space(owner, observation_space, refused_observations)
    check_action_space(owner, action_space, refused_actions)


def check_algorithm_spaces(algorithm_or_class, observation_space: spaces.Space, action_space: spaces.Space) -> None:
    """:func:`check_spaces` for an algorithm (or policy) class, narrowed by its class attributes
    ``refused_observation_spaces`` and ``refused_action_spaces`` (space type -> why) where it has them."""
    cls = algorithm_or_class if isinstance(algorithm_or_class, type) else type(algorithm_or_class)
    check_spaces(cls.__name__, observation_space, action_space,
                 getattr(cls, "refused_observation_spaces", None), getattr(cls, "refused_action_spaces", None))


def attach_env(algorithm, env) -> VecEnv:
    """Wrap ``env`` as SB3 does, check its spaces, and set it on ``algorithm`` (spaces, n_envs, VecNormalize)."""
    if isinstance(env, str):
        env = env_from_id(env)
    env = algorithm._wrap_env(env, algorithm.verbose, monitor_wrapper=True)
    check_algorithm_spaces(algorithm, env.observation_space, env.action_space)
    algorithm.observation_space = env.observation_space
    algorithm.action_space = env.action_space
    algorithm.n_envs = env.num_envs
    algorithm.env = env
    algorithm._vec_normalize_env = unwrap_vec_normalize(env)
    return env


# ------------------------------------------------------------------------------ saved files


def saved_by(algorithm) -> dict[str, str]:
    """What :data:`SAVED_BY` holds for ``algorithm``: its pg_ext algorithm name and its class."""
    cls = type(algorithm)
    return {"algorithm": algorithm_name(cls), "class": f"{cls.__module__}.{cls.__qualname__}"}


def algorithm_name(cls) -> str:
    """The pg_ext algorithm ``cls`` is (``"CEM"``, ``"LSRS"``, ``"PG"``, ``"QVAC"``; a subclass keeps its base's)."""
    return getattr(cls, "_algorithm_name", cls.__name__)


def _read_data(path) -> dict[str, Any] | None:
    """The JSON ``data`` entry of a saved model, undeserialised; None if the file has none or is no zip
    (SB3's own load then reports it). A file object is read and put back where it was."""
    if isinstance(path, io.IOBase) or hasattr(path, "read"):
        position = path.tell()
        try:
            return _data_entry(path)
        finally:
            path.seek(position)
    try:
        file = open_path(path, "r", verbose=0, suffix="zip")
    except (OSError, ValueError):
        return None  # SB3's load raises its own error
    try:
        return _data_entry(file)
    finally:
        file.close()


def _data_entry(file) -> dict[str, Any] | None:
    """The JSON ``data`` entry of the zip archive ``file``; None if it has none or is no zip."""
    try:
        with zipfile.ZipFile(file) as archive:
            return json.loads(archive.read("data").decode()) if "data" in archive.namelist() else None
    except zipfile.BadZipFile:
        return None


def _recognise(data: dict[str, Any], custom_objects: dict[str, Any] | None) -> str | None:
    """The pg_ext algorithm a file without :data:`SAVED_BY` was saved by, from what it holds; None if unknown."""
    if "_search_state" in data:
        try:
            state = json_to_data(json.dumps({"_search_state": data["_search_state"]}), custom_objects)["_search_state"]
        except Exception:  # noqa: BLE001 - an unreadable state: let SB3's load report it
            return None
        if isinstance(state, dict):
            if "theta" in state:
                return "LSRS"
            if "mean" in state and "std" in state:
                return "CEM"
        return None
    if "critic_target" in data or "consistency_coef" in data:
        return "QVAC"
    if "baseline" in data and "returns" in data:
        return "PG"
    return None


def check_saved_algorithm(cls, path, custom_objects: dict[str, Any] | None = None) -> None:
    """Raise ``ValueError`` if the model saved at ``path`` was saved by another pg_ext algorithm than ``cls``'s.

    The algorithm is read from :data:`SAVED_BY`, or recognised from the saved attributes
    (LSRS's theta, CEM's mean and std, QVAC's and PG's own options); a file of none of
    the four is left to SB3's load.
    """
    data = _read_data(path)
    if not data:
        return
    saved = data.get(SAVED_BY)
    if isinstance(saved, dict) and isinstance(saved.get("algorithm"), str):
        algorithm, saver = saved["algorithm"], saved.get("class", saved["algorithm"])
    else:
        algorithm = _recognise(data, custom_objects)
        saver = algorithm
    expected = algorithm_name(cls)
    if algorithm is None or algorithm == expected:
        return
    raise ValueError(
        f"{cls.__name__}.load: {path} was saved by {saver} (a pg_ext {algorithm} model), not by {expected}; "
        f"load it with {algorithm}.load"
    )


class TaskIdsAndSavedBy:
    """What every pg_ext SB3 algorithm adds to SB3's ``set_env``, ``load`` and ``save`` (a mixin before the SB3 base).

    ``set_env`` and ``load`` take a pg_ext task id or gymnasium id wherever the constructor
    does; ``save`` records the algorithm's name, and ``load`` refuses another algorithm's
    file naming the one that saved it (:func:`check_saved_algorithm`).
    """

    def set_env(self, env, force_reset: bool = True) -> None:
        """Set the env to learn on (a VecEnv, a gymnasium env, or a task / gymnasium id), as SB3's ``set_env``."""
        env = self._wrap_env(as_env(env), self.verbose)
        check_algorithm_spaces(self, env.observation_space, env.action_space)
        super().set_env(env, force_reset=force_reset)

    @classmethod
    def load(cls, path, env=None, device="auto", custom_objects=None, print_system_info: bool = False,
             force_reset: bool = True, **kwargs):
        """SB3's ``load``, also accepting a pg_ext task id or gymnasium id as ``env``.

        A file saved by another pg_ext algorithm (a QVAC file given to ``PG.load``, an LSRS
        file given to ``CEM.load``) raises ``ValueError`` naming the algorithm that saved it.
        """
        check_saved_algorithm(cls, path, custom_objects)
        model = super().load(path, env=as_env(env), device=device, custom_objects=custom_objects,
                             print_system_info=print_system_info, force_reset=force_reset, **kwargs)
        model.__dict__.pop(SAVED_BY, None)
        return model

    def save(self, path, exclude=None, include=None) -> None:
        """SB3's ``save``, with the name of the algorithm, which ``load`` checks."""
        setattr(self, SAVED_BY, saved_by(self))
        try:
            super().save(path, exclude=exclude, include=include)
        finally:
            self.__dict__.pop(SAVED_BY, None)
