"""The frameworks' PPO and A2C at their reference's settings: read from the installed rl-baselines3-zoo.

A hyperparameter file of ours that says ``zoo: ppo`` (``benchmarks/hyperparams/sb3_ppo.yaml``)
takes its settings for a task from ``rl_zoo3/hyperparams/ppo.yml`` where the zoo has an
entry for it, not from a hand copy:

- task ids map to the zoo's env ids: ``mujoco/<Name>-v5`` -> ``<Name>-v4`` (the zoo has no v5
  entries; its MuJoCo entries are tuned on v4, and v5 changes some details, e.g. Walker2d's foot
  friction and the healthy reward of Hopper and Walker2d), ``classic/<id>`` -> ``<id>``; dm-control
  and the LQR have no zoo entry, and the file's own ``tasks:`` entry is used (it must say why);
- the zoo's value syntax becomes our plain data: ``policy_kwargs: "dict(log_std_init=-2,
  activation_fn=nn.ReLU, ...)"`` is parsed (not evaluated) into a dict with ``activation_fn:
  relu``; ``normalize: true`` or ``"dict(norm_obs=True, norm_reward=False)"`` becomes the
  runner's ``True`` / ``"obs"`` / ``False``; ``lin_<x>`` (a linear schedule from x to 0 over
  training, the zoo's) stays a string until :func:`schedule_of` builds it; with ``normalize``
  and a ``gamma``, ``normalize_gamma`` is that gamma (the zoo's VecNormalize discounts the
  rewards it normalises by it);
  ``n_timesteps`` (the zoo's budget; ours is the suite's) is dropped;
- a zoo key the runner cannot honour (an env wrapper, frame stacking, a callback) is an error
  rather than silently dropped.

:func:`settings_source` names where a run's settings came from; every run record keeps it.
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Any

# zoo keys that are not the algorithm's keywords: how the runner builds the env and the policy
_RUNNER_KEYS = ("n_envs", "normalize", "normalize_gamma", "policy", "policy_kwargs")
_DROPPED = ("n_timesteps",)  # the zoo's training budget: the suite sets its own
_UNSUPPORTED = ("env_wrapper", "frame_stack", "callback", "vec_env_wrapper", "normalize_kwargs", "env_kwargs")
_ACTIVATION_NAMES = {"ReLU": "relu", "Tanh": "tanh", "ELU": "elu", "LeakyReLU": "leaky_relu", "SiLU": "silu"}


def zoo_env_id(task_id: str) -> str | None:
    """The zoo's env id for one of our task ids, or None where the zoo has none of its kind."""
    kind, _, name = task_id.partition("/")
    if kind == "mujoco" and name.endswith("-v5"):
        return name[: -len("-v5")] + "-v4"
    if kind == "classic":
        return name
    return None


def zoo_file(zoo_algorithm: str) -> Path:
    """``rl_zoo3/hyperparams/<algorithm>.yml`` of the installed rl-baselines3-zoo."""
    try:
        import rl_zoo3
    except ImportError as err:
        raise RuntimeError(
            f"the frameworks' {zoo_algorithm.upper()} takes its settings from rl-baselines3-zoo's hyperparameter "
            "files, and rl_zoo3 is not installed: pip install '.[bench]'") from err
    path = Path(rl_zoo3.__file__).parent / "hyperparams" / f"{zoo_algorithm}.yml"
    if not path.exists():
        raise RuntimeError(f"rl_zoo3 {_zoo_version()} has no hyperparams/{zoo_algorithm}.yml")
    return path


def _zoo_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("rl_zoo3")
    except PackageNotFoundError:
        return "(unknown version)"


def zoo_entry(zoo_algorithm: str, task_id: str) -> tuple[dict[str, Any], str] | None:
    """The zoo's raw entry for ``task_id`` and its env id, or None where the zoo has no entry."""
    import yaml

    env_id = zoo_env_id(task_id)
    if env_id is None:
        return None
    entries = yaml.safe_load(zoo_file(zoo_algorithm).read_text()) or {}
    return (dict(entries[env_id]), env_id) if env_id in entries else None


def _literal(node: ast.AST, where: str) -> Any:
    """A zoo value written as Python source: literals, ``dict(...)``, ``nn.<Activation>``."""
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict" and not node.args:
        return {kw.arg: _literal(kw.value, where) for kw in node.keywords}
    if isinstance(node, ast.Dict):
        return {_literal(k, where): _literal(v, where) for k, v in zip(node.keys, node.values)}
    if isinstance(node, ast.List):
        return [_literal(v, where) for v in node.elts]
    if isinstance(node, ast.Tuple):
        return tuple(_literal(v, where) for v in node.elts)
    if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "nn"
            and node.attr in _ACTIVATION_NAMES):
        return _ACTIVATION_NAMES[node.attr]
    try:
        return ast.literal_eval(node)
    except ValueError:
        raise ValueError(f"{where}: cannot read {ast.unparse(node)!r} (literals, dict(...) and nn.<activation> "
                         "only)") from None


def parse_zoo_value(text: str, where: str) -> Any:
    """``"dict(log_std_init=-2, activation_fn=nn.ReLU)"`` -> ``{"log_std_init": -2, "activation_fn": "relu"}``."""
    return _literal(ast.parse(text, mode="eval").body, where)


def _normalize(value: Any, where: str) -> bool | str:
    """The zoo's ``normalize`` as the runner's: True (observations and rewards), "obs", or False."""
    if isinstance(value, str):
        value = parse_zoo_value(value, where)
    if isinstance(value, bool):
        return value
    if isinstance(value, dict) and set(value) <= {"norm_obs", "norm_reward"}:
        obs, reward = value.get("norm_obs", True), value.get("norm_reward", True)
        if obs and reward:
            return True
        if obs:
            return "obs"
        if not reward:
            return False
    raise ValueError(f"{where}: normalize={value!r} is not one the runner can build (observations and rewards, or "
                     "observations only)")


def zoo_settings(zoo_algorithm: str, task_id: str) -> tuple[dict[str, Any], str] | None:
    """The zoo's settings for ``task_id`` as the runner's plain data, and their source; None: no entry."""
    found = zoo_entry(zoo_algorithm, task_id)
    if found is None:
        return None
    entry, env_id = found
    where = f"rl_zoo3 {_zoo_version()} hyperparams/{zoo_algorithm}.yml: {env_id}"
    bad = sorted(set(entry) & set(_UNSUPPORTED))
    if bad:
        raise ValueError(f"{where} sets {', '.join(bad)}, which the benchmark runner does not build")
    settings: dict[str, Any] = {}
    for key, value in entry.items():
        if key in _DROPPED:
            continue
        if key == "normalize":
            settings[key] = _normalize(value, f"{where} normalize")
        elif key == "policy_kwargs" and isinstance(value, str):
            settings[key] = parse_zoo_value(value, f"{where} policy_kwargs")
        elif isinstance(value, str) and value.startswith("lin_"):
            float(value[len("lin_"):])  # the zoo's linear schedule: a number after lin_
            settings[key] = value
        else:
            settings[key] = value
    if settings.get("normalize") and "gamma" in settings:
        # the zoo's VecNormalize discounts the rewards it normalises by the algorithm's gamma
        settings["normalize_gamma"] = settings["gamma"]
    return settings, f"{where} (for {task_id})"


def is_linear_schedule(value: Any) -> bool:
    """``lin_0.03``: the zoo's linear schedule, a number after ``lin_``."""
    if not (isinstance(value, str) and value.startswith("lin_")):
        return False
    try:
        float(value[len("lin_"):])
    except ValueError:
        return False
    return True


def schedule_of(value: Any) -> Any:
    """A ``lin_<x>`` string as the zoo builds it (x times the progress remaining, 1 -> 0); anything else as it is."""
    if isinstance(value, str) and value.startswith("lin_"):
        initial = float(value[len("lin_"):])

        def linear(progress_remaining: float) -> float:
            return progress_remaining * initial

        return linear
    return value


def with_schedules(hyperparameters: dict[str, Any]) -> dict[str, Any]:
    """Every ``lin_<x>`` value of the algorithm's keywords turned into its schedule."""
    return {key: (value if key in _RUNNER_KEYS else schedule_of(value)) for key, value in hyperparameters.items()}
