"""Population evaluation rate of the SB3 and the TorchRL LSRS at equal settings, from one run.

    python -m benchmarks.framework_rates --task mujoco/HalfCheetah-v5 --n-envs 8 --iterations 6
    python -m benchmarks.framework_rates --method cem   # CEM, population 2 x n_directions

Both sides search the same task with a linear policy (no bias), ``n_directions``
antithetic pairs, the same seed, one process:

- SB3: ``pg_ext.sb3.LSRS("LinearPolicy", make_vec_env(task, n_envs, seed=0), ...)``, whose
  populations run on the VecEnv's sub-envs through :func:`pg_ext.core.population.evaluate_jobs`
  (the ``"envs"`` path of ``learn``);
- TorchRL: ``pg_ext.torchrl.LSRS(TensorDictModule(nn.Linear(obs, act, bias=False)),
  make_batched_env(task, n_envs, seed=0), ...)``.

Each iteration asks both searchers for a population, times its evaluation alone (frames
per second of wall clock), and tells the searcher the result. The two are interleaved
(SB3, TorchRL, SB3, ...) so the machine's load hits both alike; the first iteration of each
is a warm-up and is not counted. Prints the median rate of each and their ratio
(TorchRL / SB3); only the ratio means much on a shared machine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _settings(method: str, n_directions: int) -> dict:
    """LSRS: n_directions antithetic pairs; CEM: a population of the same size, 2 x n_directions."""
    return {"n_directions": n_directions} if method == "lsrs" else {"population_size": 2 * n_directions}


def build_sb3(task: str, n_envs: int, n_directions: int, seed: int, method: str = "lsrs"):
    from pg_ext.core.population import InProcessEvaluator
    from pg_ext.envs import make_vec_env
    from pg_ext.sb3 import CEM, LSRS

    cls = LSRS if method == "lsrs" else CEM
    model = cls("LinearPolicy", make_vec_env(task, n_envs, seed=seed), seed=seed, **_settings(method, n_directions))
    evaluator = InProcessEvaluator(model.env.envs, model.policy.make_head(), task)  # what learn() builds

    def evaluate():
        searcher = model.searcher
        population, seeds = searcher.ask()
        start = time.perf_counter()
        result = evaluator.evaluate(population, seeds.shape[1], seeds, searcher.normalizer(), model.reward_offset)
        elapsed = time.perf_counter() - start
        searcher.tell(result)
        return result, elapsed

    return model, evaluate


def build_torchrl(task: str, n_envs: int, n_directions: int, seed: int, method: str = "lsrs"):
    import torch
    from tensordict.nn import TensorDictModule

    from pg_ext.torchrl import CEM, LSRS, make_batched_env

    env = make_batched_env(task, n_envs, seed=seed)
    obs = env.observation_spec["observation"].shape[-1]
    act = env.full_action_spec[env.action_key].shape[-1]
    torch.manual_seed(seed)
    policy = TensorDictModule(torch.nn.Linear(obs, act, bias=False), ["observation"], ["action"])
    cls = LSRS if method == "lsrs" else CEM
    search = cls(policy, env, seed=seed, progress_bar=False, **_settings(method, n_directions))

    def evaluate():
        searcher = search.searcher
        population, seeds = searcher.ask()
        start = time.perf_counter()
        result = search.evaluate(population, seeds, searcher.normalizer(), searcher.config.reward_offset)
        elapsed = time.perf_counter() - start
        searcher.tell(result)
        return result, elapsed

    return search, evaluate


def measure(task: str, n_envs: int, n_directions: int, iterations: int, seed: int = 0,
            method: str = "lsrs") -> dict[str, float]:
    """Interleaved population evaluations; median frames/s of each after one warm-up iteration."""
    _, sb3 = build_sb3(task, n_envs, n_directions, seed, method)
    _, trl = build_torchrl(task, n_envs, n_directions, seed, method)
    rates = {"sb3": [], "torchrl": []}
    for it in range(iterations + 1):
        for name, evaluate in (("sb3", sb3), ("torchrl", trl)) if it % 2 == 0 else (("torchrl", trl), ("sb3", sb3)):
            result, elapsed = evaluate()
            if it > 0:
                rates[name].append(result.timesteps / elapsed)
    out = {name: float(np.median(r)) for name, r in rates.items()}
    out["ratio"] = out["torchrl"] / out["sb3"]
    out["per_iteration_ratio"] = float(np.median(np.array(rates["torchrl"]) / np.array(rates["sb3"])))
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="mujoco/HalfCheetah-v5")
    parser.add_argument("--n-envs", type=int, default=8)
    parser.add_argument("--n-directions", type=int, default=8)
    parser.add_argument("--iterations", type=int, default=6, help="timed iterations of each (after one warm-up)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", choices=("lsrs", "cem"), default="lsrs",
                        help="cem: a population of 2 x n_directions samples")
    args = parser.parse_args(argv)
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one process, one thread: the SB3 path's numpy matmul is single-threaded too
    try:
        out = measure(args.task, args.n_envs, args.n_directions, args.iterations, args.seed, args.method)
    finally:
        torch.set_num_threads(threads)
    name = args.method.upper()
    print(f"{name} on {args.task}, linear policy, {args.n_envs} envs, population {2 * args.n_directions}, "
          f"one process, {args.iterations} timed iterations each (interleaved)")
    print(f"SB3 {name}      {out['sb3']:10.0f} frames/s")
    print(f"TorchRL {name}  {out['torchrl']:10.0f} frames/s")
    print(f"ratio TorchRL/SB3 {out['ratio']:.2f} (median of per-iteration ratios {out['per_iteration_ratio']:.2f})")


if __name__ == "__main__":
    main()
