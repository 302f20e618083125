"""Cost of the optimal baseline: one PG update with it over one with the mean baseline.

    python -m benchmarks.overhead [--n-traj 64] [--horizon 200] [--repeats 15]

One update = per-trajectory scores (or the surrogate's backward pass) + the estimator +
``set_ascent_grad`` + an Adam step, for a Gaussian MLP policy (a plain ``nn.Sequential`` mean,
2 hidden layers x 64, tanh, unit std through ``make_log_prob_fn``'s ``dist_fn``) with obs dim 17
and act dim 6 (HalfCheetah's sizes), on 64
trajectories of 200 steps. The data are synthetic (standard-normal observations, actions
sampled from the policy, standard-normal rewards): the cost does not depend on where the
numbers come from. One thread; configurations are timed round-robin, so drift on a shared
machine hits them alike; median over repeats. Target: optimal / mean <= 1.5.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from torch import nn

from pg_ext.core.score import (
    TrajectoryBatch,
    make_log_prob_fn,
    policy_gradient,
    policy_parameters,
    set_ascent_grad,
)

TARGET = 1.5

CONFIGS = [
    # (label, form, policy_gradient keywords)
    ("mean (batch)", "whole", dict(baseline="mean")),
    ("optimal (batch)", "whole", dict(baseline="optimal")),
    ("optimal (leave-one-out)", "whole", dict(baseline="optimal", optimal_estimate="leave_one_out")),
    ("mean (batch)", "reward_to_go", dict(baseline="mean")),
    ("optimal (batch)", "reward_to_go", dict(baseline="optimal")),
    ("optimal (leave-one-out)", "reward_to_go", dict(baseline="optimal", optimal_estimate="leave_one_out")),
]


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-traj", type=int, default=64)
    parser.add_argument("--horizon", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--warmup", type=int, default=3)
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    torch.manual_seed(0)
    obs_dim, act_dim = 17, 6
    policy = nn.Sequential(nn.Linear(obs_dim, 64), nn.Tanh(), nn.Linear(64, 64), nn.Tanh(), nn.Linear(64, act_dim))
    optimizer = torch.optim.Adam(policy.parameters(), lr=1e-4)

    def distribution(mean):
        return torch.distributions.Independent(torch.distributions.Normal(mean, torch.ones_like(mean)), 1)

    log_prob_fn = make_log_prob_fn(policy, dist_fn=distribution)

    # synthetic batch (see the module docstring)
    obs = torch.randn(args.n_traj, args.horizon, obs_dim)
    with torch.no_grad():
        actions = distribution(policy(obs)).sample()
    rewards = torch.randn(args.n_traj, args.horizon)
    batch = TrajectoryBatch(obs, actions, rewards)

    def update(form, kw):
        grad = policy_gradient(log_prob_fn, policy_parameters(policy), batch, form=form, **kw)
        set_ascent_grad(policy, grad)
        optimizer.step()

    times = {i: [] for i in range(len(CONFIGS))}
    for rep in range(args.warmup + args.repeats):
        for i, (_, form, kw) in enumerate(CONFIGS):
            t0 = time.perf_counter()
            update(form, kw)
            if rep >= args.warmup:
                times[i].append(time.perf_counter() - t0)

    n_params = sum(p.numel() for p in policy.parameters())
    print(f"PG update cost, Gaussian MLP 17-64-64-6 (tanh), {n_params} parameters, "
          f"{args.n_traj} trajectories x {args.horizon} steps, synthetic data, 1 thread, "
          f"median of {args.repeats}")
    print(f"{'form':14s} {'baseline':26s} {'median ms':>10s} {'IQR ms':>14s} {'/ mean':>7s}")
    medians = {}
    for i, (label, form, _) in enumerate(CONFIGS):
        t = np.array(times[i]) * 1e3
        medians[form, label] = float(np.median(t))
    ratios = {}
    for i, (label, form, _) in enumerate(CONFIGS):
        t = np.array(times[i]) * 1e3
        ratio = medians[form, label] / medians[form, "mean (batch)"]
        ratios[form, label] = ratio
        q1, q3 = np.percentile(t, [25, 75])
        print(f"{form:14s} {label:26s} {medians[form, label]:10.1f} {q1:6.1f} - {q3:5.1f} {ratio:7.2f}")
    for form in ("whole", "reward_to_go"):
        r = ratios[form, "optimal (batch)"]
        verdict = "within" if r <= TARGET else "ABOVE"
        print(f"ratio optimal / mean, {form}: {r:.2f}x ({verdict} the {TARGET}x target)")
    return {"medians_ms": medians, "ratios": ratios}


if __name__ == "__main__":
    main()
