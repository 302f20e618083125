"""Hyperparameters: one YAML file per algorithm under ``benchmarks/hyperparams/``.

Each file has ``default:`` and ``tasks:`` (per-task overrides). :func:`hyperparameters`
merges them (a file with ``zoo: <algorithm>`` reads the task's settings from the
installed rl-baselines3-zoo instead, :mod:`benchmarks.zoo_settings`; :func:`settings_source`
says which); strings like ``"relu"`` in ``policy_kwargs.activation_fn`` become torch
modules here, so the YAML stays plain data.

An ablation is an algorithm id with settings in brackets, ``sb3/QVAC[critic_target=lambda]``
(:func:`split_variant`): the base algorithm's file, then those settings over it on every
task. Its runs are rows of their own in the records and the report.
"""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import yaml

HYPERPARAMS_DIR = Path(__file__).parent / "hyperparams"

_ACTIVATIONS = {"relu": "ReLU", "tanh": "Tanh", "elu": "ELU", "leaky_relu": "LeakyReLU", "silu": "SiLU"}


def _split_entries(inner: str) -> list[str] | None:
    """``a=1,b=[2, 3]`` -> ``["a=1", "b=[2, 3]"]``: commas inside brackets or braces belong to a value;
    None where the brackets do not pair up (``a=1][b=2``)."""
    entries, depth, start = [], 0, 0
    for i, char in enumerate(inner):
        depth += {"[": 1, "{": 1, "]": -1, "}": -1}.get(char, 0)
        if depth < 0:
            return None
        if char == "," and depth == 0:
            entries.append(inner[start:i])
            start = i + 1
    entries.append(inner[start:])
    return [entry.strip() for entry in entries] if depth == 0 else None


def _setting_value(text: str) -> Any:
    """A setting's value as YAML reads it, with ``3e-4`` a number (YAML 1.1 wants ``3.0e-4``) and ``1e6``
    an integer; a mapping's keys must be names (``{critic_target:lambda}``, without the space YAML needs
    after the colon, reads as one key)."""
    value = yaml.safe_load(text)
    if isinstance(value, str):
        try:
            number = float(value)
        except ValueError:
            return value
        if not math.isfinite(number):
            return value
        return int(number) if number.is_integer() and "." not in value else number
    if isinstance(value, dict):
        for key in value:
            if not (isinstance(key, str) and key.isidentifier()):
                raise ValueError(f"{key!r} is not a setting's name (write {{name: value}}, a space after the colon)")
    return value


def setting_text(value: Any) -> str:
    """A setting's value written back in the form :func:`_setting_value` reads, one spelling per value."""
    if isinstance(value, dict):
        return "{" + ", ".join(f"{key}: {setting_text(item)}" for key, item in value.items()) + "}"
    if isinstance(value, list):
        return "[" + ", ".join(setting_text(item) for item in value) + "]"
    if isinstance(value, bool) or value is None:
        return {True: "true", False: "false", None: "null"}[value]
    return repr(value) if isinstance(value, float) else str(value)


def canonical_variant(algorithm: str) -> str:
    """The one spelling of an ablation's id (its settings in the order given, values written alike):
    ``sb3/QVAC[ gamma=9.5e-1 ]`` -> ``sb3/QVAC[gamma=0.95]``, so resuming and merging find its records."""
    base, changed = split_variant(algorithm)
    if not changed:
        return algorithm
    return base + "[" + ",".join(f"{name}={setting_text(value)}" for name, value in changed.items()) + "]"


def split_variant(algorithm: str) -> tuple[str, dict[str, Any]]:
    """An ablation's id -> (its base algorithm, the settings it changes):
    ``sb3/QVAC[critic_target=lambda,gae_lambda=0.9]`` -> ``("sb3/QVAC", {"critic_target": "lambda",
    "gae_lambda": 0.9})``; a plain id -> (itself, {}). Values are YAML (numbers, true/false, lists)."""
    if "[" not in algorithm and "]" not in algorithm:
        return algorithm, {}
    base, bracket, rest = algorithm.partition("[")
    entries = _split_entries(rest[:-1]) if rest.endswith("]") else None
    if not base or not bracket or entries is None:
        raise ValueError(f"{algorithm!r}: an ablation is written <algorithm>[<setting>=<value>,...]")
    settings: dict[str, Any] = {}
    for entry in entries:
        name, equals, text = entry.partition("=")
        name = name.strip()
        if not equals or not name.isidentifier() or not text.strip():
            raise ValueError(f"{algorithm!r}: {entry!r} is not <setting>=<value>")
        if name in settings:
            raise ValueError(f"{algorithm!r}: {name} is set twice")
        try:
            settings[name] = _setting_value(text)
        except yaml.YAMLError as err:
            problem = getattr(err, "problem", None) or str(err).splitlines()[0]
            raise ValueError(f"{algorithm!r}: the value of {name} is not YAML ({problem})") from err
        except ValueError as err:
            raise ValueError(f"{algorithm!r}: the value of {name}: {err}") from err
    return base, settings


def _merge(merged: dict[str, Any], overrides: dict[str, Any]) -> None:
    """Settings over settings; a mapping over a mapping merges key by key."""
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value


def hyperparameter_file(algorithm: str) -> Path:
    """``sb3/PPO`` -> ``hyperparams/sb3_ppo.yaml``; ``sb3/PG-mean`` and ``sb3/PG[...]`` share ``sb3_pg.yaml``."""
    base = split_variant(algorithm)[0].split("-")[0]
    return HYPERPARAMS_DIR / (base.replace("/", "_").lower() + ".yaml")


def _load(algorithm: str) -> tuple[Path, dict[str, Any]]:
    path = hyperparameter_file(algorithm)
    if not path.exists():
        raise ValueError(f"no hyperparameter file {path.name} for algorithm {algorithm!r}")
    return path, yaml.safe_load(path.read_text()) or {}


def _zoo_settings(path: Path, data: dict[str, Any], task_id: str) -> tuple[dict[str, Any], str] | None:
    """The zoo's settings when the file says ``zoo: <algorithm>`` and the zoo has the task; a task entry
    of the file's own beside the zoo's would be a hand copy: refused."""
    if not data.get("zoo"):
        return None
    from .zoo_settings import zoo_settings

    found = zoo_settings(data["zoo"], task_id)
    if found is not None and task_id in (data.get("tasks") or {}):
        raise ValueError(f"{path.name} has an entry for {task_id}, which rl_zoo3's {data['zoo']}.yml has too: "
                         "the zoo's settings are the ones used; remove the file's copy")
    return found


def hyperparameters(algorithm: str, task_id: str) -> dict[str, Any]:
    """The merged hyperparameters of ``algorithm`` on ``task_id`` (plain data, no torch objects).

    A file with ``zoo: <algorithm>`` takes the task's settings from the installed rl_zoo3
    (:mod:`benchmarks.zoo_settings`) over its ``default:``; its ``tasks:`` serve the tasks the
    zoo has no entry for. An ablation's settings (:func:`split_variant`) come last."""
    path, data = _load(algorithm)
    merged = copy.deepcopy(data.get("default") or {})
    zoo = _zoo_settings(path, data, task_id)
    _merge(merged, zoo[0] if zoo is not None else ((data.get("tasks") or {}).get(task_id) or {}))
    _merge(merged, split_variant(algorithm)[1])
    return merged


def settings_source(algorithm: str, task_id: str) -> str:
    """Where ``hyperparameters(algorithm, task_id)`` come from, in words (each run record keeps it)."""
    base, changed = split_variant(algorithm)
    if changed:
        settings = ", ".join(f"{name}={value!r}" for name, value in changed.items())
        return f"{settings_source(base, task_id)}; ablation: {settings} over it"
    try:
        path, data = _load(algorithm)
    except ValueError:
        return "no hyperparameter file: the runner's defaults"
    zoo = _zoo_settings(path, data, task_id)
    if zoo is not None:
        return zoo[1]
    own = f"benchmarks/hyperparams/{path.name}" + (f" tasks: {task_id}" if task_id in (data.get("tasks") or {})
                                                   else " default")
    if data.get("zoo"):
        own += f" (rl_zoo3's {data['zoo']}.yml has no entry for {task_id})"
    if data.get("source"):
        own += f": {data['source']}"
    return own


def resolve_policy_kwargs(policy_kwargs: dict[str, Any] | None) -> dict[str, Any] | None:
    """Turn YAML names (``activation_fn: relu``) into the torch objects SB3 expects."""
    if not policy_kwargs:
        return policy_kwargs
    import torch

    out = dict(policy_kwargs)
    name = out.get("activation_fn")
    if isinstance(name, str):
        if name not in _ACTIVATIONS:
            raise ValueError(f"unknown activation_fn {name!r}; known: {sorted(_ACTIVATIONS)}")
        out["activation_fn"] = getattr(torch.nn, _ACTIVATIONS[name])
    return out
