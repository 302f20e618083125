"""Hyperparameters: one YAML file per algorithm under ``benchmarks/hyperparams/``.

Each file has ``default:`` and ``tasks:`` (per-task overrides). :func:`hyperparameters`
merges them (a file with ``zoo: <algorithm>`` reads the task's settings from the
installed rl-baselines3-zoo instead, :mod:`benchmarks.zoo_settings`; :func:`settings_source`
says which); strings like ``"relu"`` in ``policy_kwargs.activation_fn`` become torch
modules here, so the YAML stays plain data.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import yaml

HYPERPARAMS_DIR = Path(__file__).parent / "hyperparams"

_ACTIVATIONS = {"relu": "ReLU", "tanh": "Tanh", "elu": "ELU", "leaky_relu": "LeakyReLU", "silu": "SiLU"}


def hyperparameter_file(algorithm: str) -> Path:
    """``sb3/PPO`` -> ``hyperparams/sb3_ppo.yaml``; ``sb3/PG-mean`` shares ``sb3_pg.yaml``."""
    base = algorithm.split("-")[0]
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
    zoo has no entry for."""
    path, data = _load(algorithm)
    merged = copy.deepcopy(data.get("default") or {})
    zoo = _zoo_settings(path, data, task_id)
    overrides = zoo[0] if zoo is not None else ((data.get("tasks") or {}).get(task_id) or {})
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


def settings_source(algorithm: str, task_id: str) -> str:
    """Where ``hyperparameters(algorithm, task_id)`` come from, in words (each run record keeps it)."""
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
