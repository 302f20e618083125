"""Env steps and learning seconds until a deterministic evaluation reaches a return (issue #24).

    python -m benchmarks.time_to_threshold [--tasks mujoco/HalfCheetah-v5 mujoco/Hopper-v5]
        [--methods lsrs cem] [--threshold 3000] [--seeds 5] [--workers 2]
        [--max-steps 3000000] [--max-seconds S] [--eval-every 128000] [--anchors]
        [--set KEY=VALUE ...] [--json PATH]
    python -m benchmarks.time_to_threshold --compare RUNS.json ...   # earlier runs side by side

The protocol: for each task, method and seed s, ``pg_ext.sb3.LSRS("LinearPolicy", task,
n_workers=..., seed=s, **settings)`` (or ``CEM``) learns, the env given as its task id so
the workers build it; the settings are the task's in ``benchmarks/hyperparams/sb3_lsrs.yaml``
(``sb3_cem.yaml``), read with :func:`benchmarks.config.hyperparameters` (the YAML's
``n_envs``, the one-process pool of the suite runner, is not used: the workers have their
own). Every ``--eval-every`` env steps (``model.num_timesteps``) the policy is evaluated
deterministically for 3 episodes with SB3's ``evaluate_policy`` on a separate env (seed
s + 10000), at the start of a population (or rollout), so the policy evaluated is the one
those steps produced. The clock (``time.perf_counter``) runs around ``learn`` only and the
evaluations made inside it are taken off, so the learning seconds exclude evaluation
(reported on its own). A seed reaches the threshold at its first evaluation whose mean is
>= the threshold, within ``--max-steps`` (and ``--max-seconds`` of learning if given); the
run stops there. Seeds that do not: "not reached", with their best evaluation (a last
evaluation is made when the run ends at a cap).

``--anchors`` adds, on the same tasks and seeds, sb3-contrib ARS with rl-baselines3-zoo's
settings (the installed rl_zoo3's ``hyperparams/ars.yml``, read by :mod:`benchmarks.zoo_settings`;
VecNormalize of the observations as the zoo does; ``--ars-envs`` envs, 8 by default where
the zoo's file says 1 -- sb3-contrib counts every sub-env's steps, see
``python -m benchmarks.ars_steps``) and SB3 PPO with the zoo's ``ppo.yml`` settings (as
``benchmarks/hyperparams/sb3_ppo.yaml`` reads them from the installed rl_zoo3; VecNormalize of observations and
rewards), each capped by wall-clock learning time only (``--anchor-seconds``), evaluated
the same way.

Output: the machine, then per (task, method) a markdown table (seed | reached | steps |
learning s | eval s | best eval | steps/s) and the line ``median learning s to 3000: X
(n of 5 seeds reached)``. The median counts a seed that did not reach the threshold as
slower than every seed that did (its time is censored), so it is "not reached" when
half the seeds or more did not.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from .algorithms import sb3_setup
from .config import hyperparameters, resolve_policy_kwargs
from .runner import processor, versions
from .zoo_settings import is_linear_schedule, parse_zoo_value, with_schedules, zoo_settings

DEFAULT_TASKS = ("mujoco/HalfCheetah-v5", "mujoco/Hopper-v5")
#: --methods name -> (the hyperparameter file's algorithm, the pg_ext.sb3 class)
METHODS = {"lsrs": ("sb3/LSRS", "LSRS"), "cem": ("sb3/CEM", "CEM")}
ANCHOR_ARS, ANCHOR_PPO = "sb3-contrib ARS (zoo)", "SB3 PPO (zoo)"
#: where rl-baselines3-zoo's ARS entries are held as data (read, not imported: no test dependencies)
EVAL_SEED_OFFSET = 10_000
_CLOCK_EVERY = 64  # on_step calls between two looks at the clock (the wall-clock caps)


# --------------------------------------------------------------------------------------
# records and their summary
# --------------------------------------------------------------------------------------


@dataclass
class Evaluation:
    """One deterministic evaluation: at ``steps`` env steps, after ``learning_s`` seconds of learning."""

    steps: int
    mean: float
    std: float
    learning_s: float


@dataclass
class RunRecord:
    """One (task, method, seed) run of the protocol."""

    task: str
    method: str
    seed: int
    threshold: float
    reached: bool
    steps: int  # at the evaluation that reached the threshold; else at the end of the run
    learning_s: float  # the same
    eval_s: float  # all evaluations of the run
    best_eval: float
    best_eval_steps: int
    final_steps: int
    total_learning_s: float
    stopped_by: str  # "threshold", "max_steps", "max_seconds"
    settings: dict[str, Any] = field(default_factory=dict)
    curve: list[Evaluation] = field(default_factory=list)


def median_time(records: Sequence[RunRecord], key: str = "learning_s") -> float:
    """The median of ``key`` over the seeds, a seed that did not reach the threshold counted as +inf.

    :param records: the runs of one (task, method)
    :param key: ``"learning_s"`` or ``"steps"``
    :return: the median; ``inf`` when half the seeds or more did not reach the threshold
    """
    if not records:
        raise ValueError("median_time: no records")
    values = sorted(float(getattr(r, key)) if r.reached else math.inf for r in records)
    n = len(values)
    if n % 2:
        return values[n // 2]
    low, high = values[n // 2 - 1], values[n // 2]
    return math.inf if math.isinf(high) else (low + high) / 2


def _fmt_steps(steps: int) -> str:
    return f"{steps / 1e6:.2f}M" if steps >= 100_000 else f"{steps:,}"


def _fmt_threshold(threshold: float) -> str:
    return f"{threshold:g}"


def summary_line(records: Sequence[RunRecord]) -> str:
    """``median learning s to 3000: X (n of 5 seeds reached)``."""
    reached = sum(r.reached for r in records)
    median = median_time(records)
    shown = "not reached" if math.isinf(median) else f"{median:.1f}"
    line = f"median learning s to {_fmt_threshold(records[0].threshold)}: {shown} ({reached} of {len(records)} seeds reached)"
    steps = median_time(records, "steps")
    if not math.isinf(steps):
        line += f"; median steps {steps:,.0f}"
    return line


def table(records: Sequence[RunRecord]) -> str:
    """The markdown table of one (task, method) and its summary line."""
    lines = ["| seed | reached | steps | learning s | eval s | best eval | steps/s |",
             "|---:|---|---:|---:|---:|---:|---:|"]
    for r in records:
        if r.reached:
            reached = "yes"
        else:
            cap = {"max_steps": "step cap", "max_seconds": "time cap"}.get(r.stopped_by, r.stopped_by)
            reached = f"not reached ({cap})"
        rate = r.steps / r.learning_s if r.learning_s > 0 else math.nan
        lines.append(f"| {r.seed} | {reached} | {r.steps:,} | {r.learning_s:.1f} | {r.eval_s:.1f} | "
                     f"{round(r.best_eval):.0f} @ {_fmt_steps(r.best_eval_steps)} | {rate:,.0f} |")
    lines += ["", summary_line(records)]
    return "\n".join(lines)


def machine() -> dict[str, Any]:
    """The machine the numbers come from."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"processor": processor(), "machine": platform.machine(), "cpu_count": os.cpu_count(),
            "usable_cpus": usable, "platform": platform.platform(), "python": platform.python_version()}


# --------------------------------------------------------------------------------------
# the evaluation protocol: one callback for every SB3-style learner
# --------------------------------------------------------------------------------------


class _StopLearning(Exception):
    """Raised to stop a learner that ignores a callback's False (sb3-contrib ARS's evaluation steps)."""


class _Clock:
    """Learning time: wall time since ``learn`` was called, less the evaluations made inside it."""

    def __init__(self):
        self.start = time.perf_counter()
        self.eval_s = 0.0

    def learning(self) -> float:
        return time.perf_counter() - self.start - self.eval_s


def _protocol_callback(run: _Run):
    from stable_baselines3.common.callbacks import BaseCallback

    class ThresholdCallback(BaseCallback):
        """Evaluate at the start of a population/rollout once ``every`` more steps are done; stop at the
        threshold or a wall-clock cap."""

        def _on_rollout_start(self) -> None:
            if self.model.num_timesteps >= run.next_eval and not run.done:
                run.evaluate(self.model)

        def on_step(self) -> bool:
            # called once per env step: BaseCallback's bookkeeping (num_timesteps, locals) is skipped, so
            # the protocol costs the learner as little as it can
            if run.max_seconds is not None and not run.done:
                self.n_calls += 1
                if self.n_calls % _CLOCK_EVERY == 0 and run.clock.learning() > run.max_seconds:
                    run.stopped_by, run.done = "max_seconds", True
            if run.done and run.stop_by_raising:
                raise _StopLearning
            return not run.done

        def _on_step(self) -> bool:
            return True

    return ThresholdCallback()


class _Run:
    """The state of one run: the evaluations so far, the next evaluation, the caps."""

    def __init__(self, eval_env, threshold: float, every: int, episodes: int, max_steps: int,
                 max_seconds: float | None, stop_by_raising: bool = False):
        self.eval_env, self.threshold, self.every, self.episodes = eval_env, threshold, every, episodes
        self.max_steps, self.max_seconds, self.stop_by_raising = max_steps, max_seconds, stop_by_raising
        self.next_eval = every
        self.curve: list[Evaluation] = []
        self.reached: Evaluation | None = None
        self.done = False
        self.stopped_by = "max_steps"
        self.clock = _Clock()

    def within_caps(self, steps: int, learning_s: float) -> bool:
        return steps <= self.max_steps and (self.max_seconds is None or learning_s <= self.max_seconds)

    def evaluate(self, model) -> Evaluation:
        from stable_baselines3.common.evaluation import evaluate_policy
        from stable_baselines3.common.vec_env import sync_envs_normalization

        learning_s = self.clock.learning()
        start = time.perf_counter()
        if model.get_vec_normalize_env() is not None:
            sync_envs_normalization(model.get_env(), self.eval_env)
        mean, std = evaluate_policy(model, self.eval_env, n_eval_episodes=self.episodes, deterministic=True)
        self.clock.eval_s += time.perf_counter() - start
        evaluation = Evaluation(int(model.num_timesteps), float(mean), float(std), learning_s)
        self.curve.append(evaluation)
        while self.next_eval <= model.num_timesteps:
            self.next_eval += self.every
        if self.reached is None and evaluation.mean >= self.threshold and self.within_caps(evaluation.steps,
                                                                                          learning_s):
            self.reached, self.done, self.stopped_by = evaluation, True, "threshold"
        return evaluation


def run_protocol(model, eval_env, *, task: str, method: str, seed: int, threshold: float, eval_every: int,
                 max_steps: int, max_seconds: float | None = None, eval_episodes: int = 3,
                 settings: dict[str, Any] | None = None, stop_by_raising: bool = False) -> RunRecord:
    """Train ``model`` (any SB3-style learner) under the protocol and return its record.

    :param model: the learner, built, not yet trained
    :param eval_env: a separate VecEnv for the deterministic evaluations (a VecNormalize with
        ``training=False`` where the model's env is normalised: its statistics are synced before each)
    :param task: the task id (for the record)
    :param method: the method's name (for the record)
    :param seed: the seed (for the record)
    :param threshold: the return to reach
    :param eval_every: env steps between two evaluations
    :param max_steps: the step cap (``learn``'s ``total_timesteps``)
    :param max_seconds: the learning-time cap (None: none)
    :param eval_episodes: episodes per evaluation
    :param settings: the learner's settings (for the record)
    :param stop_by_raising: stop by raising from the callback (for learners that ignore its False)
    :return: the run's record
    """
    if eval_every <= 0:
        raise ValueError(f"eval_every must be a positive number of env steps, got {eval_every}")
    if max_steps <= 0:
        raise ValueError(f"max_steps must be positive, got {max_steps}")
    if max_seconds is not None and max_seconds <= 0:
        raise ValueError(f"max_seconds must be positive (or None), got {max_seconds}")
    run = _Run(eval_env, threshold, eval_every, eval_episodes, max_steps, max_seconds, stop_by_raising)
    callback = _protocol_callback(run)
    run.clock = _Clock()  # starts now: learn only
    try:
        model.learn(total_timesteps=max_steps, callback=callback)
    except _StopLearning:
        pass
    total_learning_s = run.clock.learning()
    if run.reached is None and (not run.curve or run.curve[-1].steps < model.num_timesteps):
        run.clock.start = time.perf_counter() - total_learning_s - run.clock.eval_s  # the clock stands still
        run.evaluate(model)
    best = max(run.curve, key=lambda e: e.mean)
    at = run.reached or Evaluation(int(model.num_timesteps), math.nan, math.nan, total_learning_s)
    return RunRecord(task=task, method=method, seed=seed, threshold=threshold, reached=run.reached is not None,
                     steps=at.steps, learning_s=at.learning_s, eval_s=run.clock.eval_s, best_eval=best.mean,
                     best_eval_steps=best.steps, final_steps=int(model.num_timesteps),
                     total_learning_s=total_learning_s, stopped_by=run.stopped_by, settings=settings or {},
                     curve=run.curve)


# --------------------------------------------------------------------------------------
# the learners
# --------------------------------------------------------------------------------------


def method_settings(method: str, task: str) -> dict[str, Any]:
    """The keyword arguments of ``pg_ext.sb3.LSRS``/``CEM`` on ``task``: the hyperparameter file's,
    less its ``policy`` (the first argument) and ``n_envs`` (the suite runner's one-process pool)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; known: {sorted(METHODS)}")
    settings = hyperparameters(METHODS[method][0], task)
    settings.pop("n_envs", None)
    return settings


def run_method(method: str, task: str, seed: int, *, threshold: float, eval_every: int, max_steps: int,
               workers: int, max_seconds: float | None = None, eval_episodes: int = 3,
               envs_per_worker: int | None = None, overrides: dict[str, Any] | None = None) -> RunRecord:
    """One seed of ``pg_ext.sb3.LSRS``/``CEM`` under the protocol; ``overrides`` replace the YAML's settings."""
    import pg_ext.sb3
    from pg_ext.envs import make_vec_env

    settings = {**method_settings(method, task), **(overrides or {})}
    policy = settings.pop("policy", "LinearPolicy")
    if "policy_kwargs" in settings:
        settings["policy_kwargs"] = resolve_policy_kwargs(settings["policy_kwargs"])
    if envs_per_worker is not None:
        settings["envs_per_worker"] = envs_per_worker
    cls = getattr(pg_ext.sb3, METHODS[method][1])
    # the zoo's "lin_<x>" (a --set value) as its schedule, x times the progress remaining over the step cap
    model = cls(policy, task, n_workers=workers, seed=seed, **with_schedules(settings))
    eval_env = make_vec_env(task, n_envs=1, seed=seed + EVAL_SEED_OFFSET)
    try:
        return run_protocol(model, eval_env, task=task, method=METHODS[method][1], seed=seed, threshold=threshold,
                            eval_every=eval_every, max_steps=max_steps, max_seconds=max_seconds,
                            eval_episodes=eval_episodes,
                            settings={"policy": policy, "n_workers": workers, **_plain(settings)})
    finally:
        eval_env.close()
        if model.env is not None:
            model.env.close()


def zoo_ars_settings(task: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """(ARS's keyword arguments, the VecNormalize keywords) of the installed rl_zoo3's ars.yml entry for ``task``."""
    found = zoo_settings("ars", task)
    if found is None:
        raise ValueError(f"no rl-baselines3-zoo ARS entry for {task!r} (rl_zoo3's hyperparams/ars.yml)")
    kwargs = {k: v for k, v in found[0].items() if k not in ("n_envs", "normalize", "normalize_gamma")}
    normalize = found[0].get("normalize", False)
    return kwargs, ({"norm_obs": True, "norm_reward": normalize is True} if normalize else {})


def run_ars_anchor(task: str, seed: int, *, threshold: float, eval_every: int, max_seconds: float,
                   n_envs: int = 8, eval_episodes: int = 3, max_steps: int = 10**12) -> RunRecord:
    """sb3-contrib ARS with the zoo's settings on ``n_envs`` envs (VecNormalize as the zoo), time-capped."""
    from sb3_contrib import ARS
    from stable_baselines3.common.vec_env import VecNormalize

    from pg_ext.envs import make_vec_env

    kwargs, normalize = zoo_ars_settings(task)
    policy = kwargs.pop("policy", "LinearPolicy")
    env = make_vec_env(task, n_envs=n_envs, seed=seed)
    eval_env = make_vec_env(task, n_envs=1, seed=seed + EVAL_SEED_OFFSET)
    if normalize:
        env = VecNormalize(env, **normalize)
        eval_env = VecNormalize(eval_env, norm_obs=normalize.get("norm_obs", True), norm_reward=False,
                                training=False)
    model = ARS(policy, env, seed=seed, verbose=0, **kwargs)
    try:
        # ARS's evaluation ignores a callback's False: the callback raises to stop it at the cap
        return run_protocol(model, eval_env, task=task, method=ANCHOR_ARS, seed=seed, threshold=threshold,
                            eval_every=eval_every, max_steps=max_steps, max_seconds=max_seconds,
                            eval_episodes=eval_episodes, stop_by_raising=True,
                            settings={"policy": policy, "n_envs": n_envs, "normalize": normalize, **kwargs})
    finally:
        env.close()
        eval_env.close()


def run_ppo_anchor(task: str, seed: int, *, threshold: float, eval_every: int, max_seconds: float,
                   eval_episodes: int = 3, max_steps: int = 10**12) -> RunRecord:
    """SB3 PPO with ``benchmarks/hyperparams/sb3_ppo.yaml``'s settings for ``task`` (the zoo's), time-capped."""
    from stable_baselines3 import PPO

    hp = hyperparameters("sb3/PPO", task)
    settings = dict(hp)
    env, eval_env, policy, hp = sb3_setup(task, hp, seed, seed + EVAL_SEED_OFFSET)
    model = PPO(policy, env, seed=seed, verbose=0, **hp)
    try:
        return run_protocol(model, eval_env, task=task, method=ANCHOR_PPO, seed=seed, threshold=threshold,
                            eval_every=eval_every, max_steps=max_steps, max_seconds=max_seconds,
                            eval_episodes=eval_episodes, settings=settings)
    finally:
        env.close()
        eval_env.close()


def _plain(settings: dict[str, Any]) -> dict[str, Any]:
    """Settings as JSON can hold them (torch classes by name)."""
    return json.loads(json.dumps(settings, default=lambda v: getattr(v, "__name__", repr(v))))


# --------------------------------------------------------------------------------------
# the command
# --------------------------------------------------------------------------------------


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.time_to_threshold", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(DEFAULT_TASKS))
    parser.add_argument("--methods", nargs="*", default=list(METHODS), choices=list(METHODS),
                        help="(none: the anchors only, with --anchors)")
    parser.add_argument("--threshold", type=float, default=3000.0)
    parser.add_argument("--seeds", type=int, default=5, help="number of seeds (first-seed, first-seed + 1, ...)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2, help="the SB3 class's n_workers")
    parser.add_argument("--envs-per-worker", type=int, default=None, help="(default: the class's)")
    parser.add_argument("--max-steps", type=int, default=3_000_000, help="step cap per run")
    parser.add_argument("--max-seconds", type=float, default=None, help="learning-time cap per run (default none)")
    parser.add_argument("--eval-every", type=int, default=128_000, help="env steps between two evaluations")
    parser.add_argument("--eval-episodes", type=int, default=3)
    parser.add_argument("--anchors", action="store_true",
                        help="also sb3-contrib ARS and SB3 PPO with the zoo's settings, time-capped")
    parser.add_argument("--anchor-seconds", type=float, default=720.0, help="learning-time cap of an anchor run")
    parser.add_argument("--anchor-seeds", type=int, default=None, help="seeds of the anchors (default: --seeds)")
    parser.add_argument("--ars-envs", type=int, default=8, help="sb3-contrib ARS's n_envs (the zoo's file: 1)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="replace one of the YAML's settings of every method run (a Python literal, e.g. "
                             "--set update='least_squares' --set common_random_numbers=True; the zoo's lin_<x>, "
                             "--set noise_std=lin_0.03, is x times the progress remaining over --max-steps); repeatable")
    parser.add_argument("--json", type=Path, default=None, help="write the per-seed records here")
    args = parser.parse_args(argv)
    try:
        args.overrides = parse_overrides(args.overrides)
    except ValueError as err:
        parser.error(str(err))
    for name in ("seeds", "workers", "max_steps", "eval_every", "eval_episodes", "ars_envs"):
        if getattr(args, name) <= 0:
            parser.error(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("max_seconds", "anchor_seconds"):
        if getattr(args, name) is not None and getattr(args, name) <= 0:
            parser.error(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    return args


#: what the protocol itself sets: its own options say these, --set may not
_PROTOCOL_KEYS = ("seed", "n_workers", "envs_per_worker", "env", "policy")


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """``["n_top=8", "update='least_squares'"]`` -> ``{"n_top": 8, "update": "least_squares"}``; a bare word
    is a string, ``dict(...)`` a dict (as the zoo writes keyword sets)."""
    overrides: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key.isidentifier():
            raise ValueError(f"--set takes KEY=VALUE with KEY a keyword argument's name; got {item!r}")
        if key in _PROTOCOL_KEYS:
            raise ValueError(f"--set {key}=...: the protocol sets {key} (use --seeds/--first-seed, --workers, "
                             "--envs-per-worker, --tasks)")
        try:
            value = parse_zoo_value(text.strip(), f"--set {key}")
        except (ValueError, SyntaxError):
            word = text.strip()
            if not (word.isidentifier() or is_linear_schedule(word)):
                raise ValueError(f"--set {key}={text!r}: not a Python literal") from None
            value = word  # update=least_squares, noise_std=lin_0.03: a string without quotes
        if isinstance(value, str) and value.startswith("lin_") and not is_linear_schedule(value):
            raise ValueError(f"--set {key}={value!r}: lin_ takes a number (the zoo's linear schedule, e.g. lin_0.03)")
        overrides[key] = value
    return overrides


def _progress(record: RunRecord) -> None:
    if record.reached:
        what = f"reached {_fmt_threshold(record.threshold)} at {record.steps:,} steps, {record.learning_s:.1f} s"
    else:
        what = (f"not reached ({record.stopped_by}); best {record.best_eval:.0f} at {record.best_eval_steps:,}; "
                f"{record.final_steps:,} steps, {record.total_learning_s:.1f} s")
    print(f"[{record.task} {record.method} seed {record.seed}] {what} (eval {record.eval_s:.1f} s)", flush=True)


def main(argv: Sequence[str] | None = None) -> list[RunRecord]:
    """Run the protocol, print the tables; return the records. ``--compare FILE...``: only the table of
    earlier ``--json`` files side by side (:func:`compare_table`)."""
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "--compare":
        if len(argv) < 2:
            raise SystemExit("--compare needs one or more --json files of earlier runs")
        print(compare_table([Path(p) for p in argv[1:]]))
        return []
    args = parse_args(argv)
    import torch

    torch.set_num_threads(1)
    info = machine()
    print(f"machine: {info['processor']} ({info['machine']}), {info['cpu_count']} CPUs "
          f"({info['usable_cpus']} usable), {info['platform']}, Python {info['python']}")
    print("versions: " + ", ".join(f"{k} {v}" for k, v in versions().items()))
    print(f"protocol: threshold {_fmt_threshold(args.threshold)}, deterministic evaluation of {args.eval_episodes} "
          f"episodes every {args.eval_every:,} steps (not counted), step cap {args.max_steps:,}"
          + (f", learning-time cap {args.max_seconds:g} s" if args.max_seconds else "")
          + f", n_workers={args.workers}"
          + (f", settings replaced: {args.overrides}" if args.overrides else "")
          + (f"; anchors: learning-time cap {args.anchor_seconds:g} s, no step cap, sb3-contrib ARS on "
             f"{args.ars_envs} envs" if args.anchors else ""), flush=True)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    anchor_seeds = range(args.first_seed, args.first_seed + (args.anchor_seeds or args.seeds))
    common = dict(threshold=args.threshold, eval_every=args.eval_every, eval_episodes=args.eval_episodes)
    jobs: list[tuple[str, str, int, Callable[[], RunRecord]]] = []
    for task in args.tasks:
        for method in args.methods:
            for seed in seeds:
                jobs.append((task, METHODS[method][1], seed, lambda t=task, m=method, s=seed: run_method(
                    m, t, s, workers=args.workers, max_steps=args.max_steps, max_seconds=args.max_seconds,
                    envs_per_worker=args.envs_per_worker, overrides=args.overrides, **common)))
        if args.anchors:
            for seed in anchor_seeds:
                jobs.append((task, ANCHOR_ARS, seed, lambda t=task, s=seed: run_ars_anchor(
                    t, s, max_seconds=args.anchor_seconds, n_envs=args.ars_envs, **common)))
            for seed in anchor_seeds:
                jobs.append((task, ANCHOR_PPO, seed, lambda t=task, s=seed: run_ppo_anchor(
                    t, s, max_seconds=args.anchor_seconds, **common)))
    records: list[RunRecord] = []
    for _, _, _, job in jobs:
        record = job()
        records.append(record)
        _progress(record)
        if args.json is not None:  # after every run: a long protocol keeps what it has
            _write_json(args.json, records, info, args)
    groups: dict[tuple[str, str], list[RunRecord]] = {}
    for record in records:
        groups.setdefault((record.task, record.method), []).append(record)
    for (task, method), group in groups.items():
        print(f"\n### {task}, {method}\n")
        print(f"settings: {json.dumps(group[0].settings, default=str)}\n")
        print(table(group))
    sys.stdout.flush()
    return records


def load_records(path: Path) -> tuple[list[RunRecord], dict[str, Any]]:
    """The records a ``--json`` file holds, and the settings its runs replaced (``--set``)."""
    data = json.loads(Path(path).read_text())
    records = []
    for raw in data["records"]:
        raw = dict(raw)
        raw["curve"] = [Evaluation(**e) for e in raw.get("curve", [])]
        records.append(RunRecord(**raw))
    return records, dict(data.get("arguments", {}).get("overrides") or {})


def compare_table(paths: Sequence[Path]) -> str:
    """One row per (task, method, settings replaced) across ``--json`` files: the seeds that reached the
    threshold, each seed's steps to it and their censored median. Steps only: they are the same for a
    seed on any machine and any number of workers, where seconds depend on how busy the machine was.
    Files holding other seeds of the same variant (a protocol split over several runs) are pooled;
    rows go by task, then by how many settings they replace."""
    groups: dict[tuple[str, str, int, str, float], dict[int, RunRecord]] = {}
    for path in paths:
        records, overrides = load_records(path)
        label = ", ".join(f"{k}={v!r}" for k, v in sorted(overrides.items())) or "(the YAML's settings)"
        for r in records:
            if r.method not in {cls for _, cls in METHODS.values()}:
                continue  # an anchor: --set did not reach it
            key = (r.task, r.method, len(overrides), label, r.threshold)
            if r.seed in groups.get(key, {}):
                raise ValueError(f"{path}: seed {r.seed} of {r.task} {r.method} ({label}) is in an earlier file too")
            groups.setdefault(key, {})[r.seed] = r
    lines = ["| task | method | settings replaced | threshold | reached | steps to the threshold per seed | median steps |",
             "|---|---|---|---:|---:|---|---:|"]
    # per task, the fewest settings replaced first
    for (task, method, _, label, threshold), by_seed in sorted(groups.items(), key=lambda item: item[0]):
        runs = [by_seed[s] for s in sorted(by_seed)]
        per_seed = ", ".join(f"{r.seed}: {_fmt_steps(r.steps)}" if r.reached else f"{r.seed}: -" for r in runs)
        steps = median_time(runs, "steps")
        lines.append(f"| {task} | {method} | {label} | {_fmt_threshold(threshold)} | "
                     f"{sum(r.reached for r in runs)} of {len(runs)} | {per_seed} | "
                     + ("not reached" if math.isinf(steps) else f"{steps:,.0f}") + " |")
    return "\n".join(lines)


def _write_json(path: Path, records: Sequence[RunRecord], info: dict[str, Any], args: argparse.Namespace) -> None:
    data = {"machine": info, "versions": versions(),
            "arguments": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
            "records": [asdict(r) for r in records]}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1, default=str))


if __name__ == "__main__":
    main()
