"""Variance (and, on LQR, bias) of the likelihood-ratio gradient with each baseline, at fixed parameters.

    python -m benchmarks.baselines [--lqr-repeats 600] [--mujoco-repeats 24] [--skip-mujoco]

Part 1, ``lqr/dean``: linear-Gaussian policy u = K x + sigma eps with K = 0.5 K* (K* the
Riccati gain) and sigma = 0.3; each estimate uses n = 32 trajectories of 100 steps; the
estimate is repeated on fresh trajectories. Reported per estimator: the total variance
tr Cov[g_hat] over repeats, the same relative to the batch-mean baseline, the bias
|E g_hat - grad J| / |grad J| against the oracle's exact gradient (with the standard error
of that norm from the spread), the largest per-coordinate z-score of the bias, and the
mean squared error E|g_hat - grad J|^2 relative to the batch-mean one. "value" is the
*exact* finite-horizon, time-dependent value v_k(x) = -(x^T P_k x + c_k) of the episode
from the oracle (the LQR stand-in for a perfectly fitted critic); "independent" takes b
from a separate batch of the same size n (e.g. the previous iteration's).

Part 2, MuJoCo ``HalfCheetah-v5`` (gymnasium), 200-step episodes (truncated), a random
linear-Gaussian policy (K ~ N(0, 0.1^2), sigma = 0.5), n = 16 trajectories per estimate,
a few repeats (the variance estimates themselves are then only good to about
sqrt(2 / repeats)). No exact gradient exists here, so only variances are reported;
"independent" pairs each batch with the next one; "value" is a quadratic critic on
[x, time-to-go], least-squares-fitted to Monte-Carlo reward-to-go on 64 separate trajectories.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pg_ext.core.critics import least_squares_fit, make_v_critic
from pg_ext.core.returns import reward_to_go
from pg_ext.core.score import (
    LinearGaussianPolicy,
    TrajectoryBatch,
    make_log_prob_fn,
    policy_gradient,
    policy_parameters,
)
from pg_ext.diagnostics.rollouts import exact_lqr_values, time_to_go_features
from pg_ext.envs.lqr import DEAN

F64 = torch.float64

ESTIMATORS = [
    # (label, policy_gradient keywords, needs a reference batch, needs values)
    ("none", dict(baseline="none"), False, False),
    ("mean (batch)", dict(baseline="mean"), False, False),
    ("mean (leave-one-out)", dict(baseline="mean", mean_estimate="leave_one_out"), False, False),
    ("optimal (batch)", dict(baseline="optimal"), False, False),
    ("optimal (leave-one-out)", dict(baseline="optimal", optimal_estimate="leave_one_out"), False, False),
    ("optimal (independent)", dict(baseline="optimal", optimal_estimate="independent"), True, False),
    ("rtg: none", dict(baseline="none", form="reward_to_go"), False, False),
    ("rtg: mean (leave-one-out)", dict(baseline="mean", form="reward_to_go", mean_estimate="leave_one_out"),
     False, False),
    ("rtg: optimal (leave-one-out)", dict(baseline="optimal", form="reward_to_go",
                                          optimal_estimate="leave_one_out"), False, False),
    ("rtg: value", dict(baseline="value", form="reward_to_go"), False, True),
    ("rtg: value + optimal (l-o-o)", dict(baseline="optimal", form="reward_to_go",
                                          optimal_estimate="leave_one_out"), False, True),
]


def run_estimators(log_prob_fn, params, batches, references, values_fn, estimators):
    """Every estimator on every batch (paired: the same draws for all); ``references[r]`` is
    batch r's independent partner. Returns label -> (R, p) array of estimates."""
    out = {label: [] for label, *_ in estimators}
    for (obs, actions, rewards), (ref_obs, ref_act, ref_rew) in zip(batches, references):
        reference = TrajectoryBatch(ref_obs, ref_act, ref_rew, dtype=F64)
        plain = TrajectoryBatch(obs, actions, rewards, dtype=F64)
        with_values = TrajectoryBatch(obs, actions, rewards, values=values_fn(obs), dtype=F64)
        for label, kw, needs_ref, needs_values in estimators:
            batch = with_values if needs_values else plain
            g = policy_gradient(log_prob_fn, params, batch, reference=reference if needs_ref else None, **kw)
            out[label].append(g.grad.numpy())
    return {k: np.stack(v) for k, v in out.items()}


def summarize(est, exact=None, ref_label="mean (batch)"):
    rows = {}
    for label, e in est.items():
        R = len(e)
        tv = float(np.var(e, axis=0, ddof=1).sum())
        row = {"totvar": tv, "coordvar": tv / e.shape[1]}
        if exact is not None:
            mean = e.mean(0)
            se = e.std(0, ddof=1) / np.sqrt(R)
            row["bias"] = float(np.linalg.norm(mean - exact) / np.linalg.norm(exact))
            row["bias_se"] = float(np.sqrt((se**2).sum()) / np.linalg.norm(exact))
            row["max_z"] = float(np.max(np.abs(mean - exact) / se))
            row["mse"] = float(np.mean(((e - exact) ** 2).sum(1)))
        rows[label] = row
    for row in rows.values():
        row["var_ratio"] = row["totvar"] / rows[ref_label]["totvar"]
        if "mse" in row:
            row["mse_ratio"] = row["mse"] / rows[ref_label]["mse"]
    return rows


def print_table(rows, with_bias):
    head = f"{'estimator':30s} {'tr Cov':>11s} {'var/coord':>10s} {'/ mean':>7s}"
    if with_bias:
        head += f" {'|bias|/|g|':>11s} {'+- SE':>6s} {'max|z|':>7s} {'MSE/mean':>9s}"
    print(head)
    for label, r in rows.items():
        line = f"{label:30s} {r['totvar']:11.4g} {r['coordvar']:10.4g} {r['var_ratio']:7.3f}"
        if with_bias:
            line += f" {r['bias']:11.3f} {r['bias_se']:6.3f} {r['max_z']:7.2f} {r['mse_ratio']:9.3f}"
        print(line)


def paired_bias(est, biased, unbiased, exact):
    """E[g_biased - g_unbiased] from paired estimates (same draws): the biased one's bias, with a
    far smaller standard error than comparing either with grad J directly."""
    diff = est[biased] - est[unbiased]
    bias = diff.mean(0)
    se = np.sqrt((diff.var(0, ddof=1) / len(diff)).sum())
    return float(np.linalg.norm(bias) / np.linalg.norm(exact)), float(se / np.linalg.norm(exact))


def leave_one_out_gain(rows, est, exact=None):
    b, loo = rows["optimal (batch)"], rows["optimal (leave-one-out)"]
    msg = f"leave-one-out vs batch optimal: variance x{loo['totvar'] / b['totvar']:.3f}"
    if exact is not None:
        msg += f", MSE x{loo['mse'] / b['mse']:.3f}"
        bias, se = paired_bias(est, "optimal (batch)", "optimal (leave-one-out)", exact)
        msg += (f"; bias of batch optimal (paired against leave-one-out): |E[g_batch - g_loo]| / |grad J| = "
                f"{bias:.4f} +- {se:.4f}")
        mb, mse_ = paired_bias(est, "mean (batch)", "mean (leave-one-out)", exact)
        msg += f"\n(batch mean, same way: {mb:.4f} +- {mse_:.4f}; theory 1/n = {1 / 32:.4f})"
    print(msg)


# --------------------------------------------------------------------------- part 1: LQR


def lqr_part(repeats: int, n: int = 32, sigma: float = 0.3, seed: int = 0):
    K = 0.5 * DEAN.optimal_gain()
    exact = DEAN.exact_gradient(K, sigma).reshape(-1)
    policy = LinearGaussianPolicy(3, 3, sigma, gain=K, dtype=F64)
    log_prob_fn, params = make_log_prob_fn(policy), policy_parameters(policy)
    values_fn = exact_lqr_values(DEAN, K, sigma)

    rng = np.random.default_rng(seed)

    def draw():
        d = DEAN.simulate(K, sigma, n, rng)
        return d["obs"], d["actions"], d["rewards"]

    batches = [draw() for _ in range(repeats)]
    references = [draw() for _ in range(repeats)]  # fresh, independent partners for "independent"
    est = run_estimators(log_prob_fn, params, batches, references, values_fn, ESTIMATORS)
    return summarize(est, exact), est, exact


# --------------------------------------------------------------------------- part 2: MuJoCo


def rollout(env, K, sigma, n, horizon, rng, seed):
    """n trajectories of ``horizon`` steps of u = K x + sigma eps on one env, one after the other."""
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    obs = np.empty((n, horizon, obs_dim))
    actions = np.empty((n, horizon, act_dim))
    rewards = np.empty((n, horizon))
    for i in range(n):
        x, _ = env.reset(seed=seed + i)
        eps = rng.standard_normal((horizon, act_dim))
        for k in range(horizon):
            u = K @ x + sigma * eps[k]
            obs[i, k], actions[i, k] = x, u
            x, rewards[i, k], terminated, _, _ = env.step(u)
            if terminated:
                raise RuntimeError(f"{env.spec.id} terminated at step {k} (it should not)")
    return obs, actions, rewards


def mujoco_part(repeats: int, n: int = 16, horizon: int = 200, sigma: float = 0.5, seed: int = 0,
                env_id: str = "HalfCheetah-v5"):
    import gymnasium as gym

    env = gym.make(env_id)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    rng = np.random.default_rng(seed)
    K = 0.1 * rng.standard_normal((act_dim, obs_dim))
    policy = LinearGaussianPolicy(obs_dim, act_dim, sigma, gain=K, dtype=F64)
    log_prob_fn, params = make_log_prob_fn(policy), policy_parameters(policy)

    def with_time(obs):
        return time_to_go_features(obs, horizon)

    # fit the value baseline on separate data: Monte-Carlo reward-to-go (8.12) as targets
    fit_obs, fit_rew = [], []
    for b in range(64 // n):
        o, _, r = rollout(env, K, sigma, n, horizon, rng, seed=10_000 + 100 * b)
        fit_obs.append(with_time(o))
        fit_rew.append(r)
    fit_obs, fit_rew = np.concatenate(fit_obs), np.concatenate(fit_rew)
    critic = make_v_critic("quadratic", obs_dim + 1, dtype=F64)
    least_squares_fit(critic, reward_to_go(torch.as_tensor(fit_rew), 1.0), torch.as_tensor(fit_obs), ridge=1e-3)

    def values_fn(obs):
        with torch.no_grad():
            return critic(torch.as_tensor(with_time(obs)))

    batches = [rollout(env, K, sigma, n, horizon, rng, seed=1000 * (r + 1)) for r in range(repeats)]
    references = batches[1:] + batches[:1]  # each batch's partner is the next one
    est = run_estimators(log_prob_fn, params, batches, references, values_fn, ESTIMATORS)
    env.close()
    return summarize(est), est, (obs_dim, act_dim)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lqr-repeats", type=int, default=600)
    parser.add_argument("--mujoco-repeats", type=int, default=40)
    parser.add_argument("--skip-mujoco", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    t0 = time.perf_counter()
    rows, est, exact = lqr_part(args.lqr_repeats)
    print(f"lqr/dean, K = 0.5 K*, sigma = 0.3, n = 32 trajectories x 100 steps per estimate, "
          f"{args.lqr_repeats} repeats, |grad J| = {np.linalg.norm(exact):.1f} "
          f"('value' = the oracle's exact finite-horizon v_k(x)); {time.perf_counter() - t0:.0f} s")
    print_table(rows, with_bias=True)
    leave_one_out_gain(rows, est, exact)
    result = {"lqr": rows}

    if not args.skip_mujoco:
        t0 = time.perf_counter()
        mrows, mest, (d, m) = mujoco_part(args.mujoco_repeats)
        print()
        print(f"mujoco/HalfCheetah-v5, random linear-Gaussian policy (obs {d}, act {m}, sigma 0.5), "
              f"n = 16 trajectories x 200 steps per estimate, {args.mujoco_repeats} repeats "
              f"(variances +- ~{100 * np.sqrt(2 / args.mujoco_repeats):.0f}%; 'value' = fitted quadratic "
              f"critic on [x, time-to-go]); {time.perf_counter() - t0:.0f} s")
        print_table(mrows, with_bias=False)
        leave_one_out_gain(mrows, mest)
        result["mujoco"] = mrows
    return result


if __name__ == "__main__":
    main()
