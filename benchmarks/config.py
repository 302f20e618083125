"""Hyperparameters: one YAML file per algorithm under ``benchmarks/hyperparams/``.

Each file has ``default:`` and ``tasks:`` (per-task overrides). :func:`hyperparameters`
merges them; strings like ``"relu"`` in ``policy_kwargs.activation_fn`` become torch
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


def hyperparameters(algorithm: str, task_id: str) -> dict[str, Any]:
    """The merged hyperparameters of ``algorithm`` on ``task_id`` (plain data, no torch objects)."""
    path = hyperparameter_file(algorithm)
    if not path.exists():
        raise ValueError(f"no hyperparameter file {path.name} for algorithm {algorithm!r}")
    data = yaml.safe_load(path.read_text()) or {}
    merged = copy.deepcopy(data.get("default") or {})
    for key, value in ((data.get("tasks") or {}).get(task_id) or {}).items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **value}
        else:
            merged[key] = value
    return merged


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
