"""How close QVAC's advantage estimate q - v comes to the true advantage, on Pendulum.

    python -m benchmarks.qvac_advantage [--epochs 30 100] [--consistency 0 1] [--lam 0.95]
                                        [--transitions 20000]

A diagnostic for QVAC (8.17), whose one-step form does not learn Pendulum. For one
fixed Gaussian policy u ~ N(-0.5 sin(theta) - 0.2 theta_dot, 0.37^2) it

1. collects ``--transitions`` on-policy steps (rounded down to whole 200-step episodes
   from random starts),
2. fits MLP critics q(x, u) and v(x) to them with the TD losses of (8.14) and (8.16)
   (:func:`pg_ext.core.critics.q_td_loss`, :func:`~pg_ext.core.critics.v_td_loss`, Adam,
   ``--epochs`` passes), as QVAC does, with ``--consistency`` times QVAC's consistency
   penalty (v(x) - mean_j q(x, u_j))^2 (8 sampled actions) added to the fit; with
   ``--lam`` both critics regress on TD(lambda) targets instead, QVAC's
   ``critic_target="lambda"``,
3. computes the true q(x, u_j) at 200 of the visited states for 6 sampled actions each
   by Monte-Carlo rollouts of the same policy (24 per pair, 60 steps: gamma^60 < 0.002),
   the true v(x) = E_u[q(x, u)] (8.15) the same way (48 first actions from the policy x
   12 rollouts), and the true advantage A = q - v (8.18),
4. prints the correlation with A of the estimates: q - v (8.17), q - mean_j q(x, u_j)
   ((8.18)'s right-hand side, the constraint E_u[a] = 0 imposed on the fitted q), and
   A2C's TD error r + gamma v(x') - v(x) (Pendulum is deterministic, so with an exact v
   it would equal q - v: it measures v alone).

The penalty's gradient (both critics move, as in QVAC) includes Var_u[q] / M, which
also flattens q across actions: the very dependence measured here. The rollouts are cut
at 60 steps (gamma^60 < 0.002; up to ~0.3 in absolute terms where |v| ~ 160, mostly
cancelling in q - v).

The dynamics are gymnasium's Pendulum-v1, vectorised in numpy so that the rollouts can
start from given states; they are checked against ``gymnasium.make("Pendulum-v1")`` first.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

GRAVITY, DT, MAX_SPEED, MAX_TORQUE = 10.0, 0.05, 8.0, 2.0  # gymnasium's Pendulum-v1 (m = l = 1)
GAMMA, POLICY_STD, EPISODE = 0.9, 0.37, 200


def angle_normalize(theta: np.ndarray) -> np.ndarray:
    return ((theta + np.pi) % (2 * np.pi)) - np.pi


def pendulum_step(theta: np.ndarray, theta_dot: np.ndarray, u: np.ndarray):
    """One step of Pendulum-v1 on arrays of states: (theta', theta_dot', reward)."""
    u = np.clip(u, -MAX_TORQUE, MAX_TORQUE)
    reward = -(angle_normalize(theta) ** 2 + 0.1 * theta_dot ** 2 + 0.001 * u ** 2)
    theta_dot = np.clip(theta_dot + (1.5 * GRAVITY * np.sin(theta) + 3.0 * u) * DT, -MAX_SPEED, MAX_SPEED)
    return theta + theta_dot * DT, theta_dot, reward


def observe(theta: np.ndarray, theta_dot: np.ndarray) -> np.ndarray:
    return np.stack([np.cos(theta), np.sin(theta), theta_dot], axis=-1)


def check_against_gymnasium(steps: int = 100) -> None:
    """Raise if the numpy dynamics differ from gymnasium's Pendulum-v1."""
    import gymnasium as gym

    env = gym.make("Pendulum-v1")
    env.reset(seed=0)
    theta, theta_dot = (float(s) for s in env.unwrapped.state)
    rng = np.random.default_rng(0)
    for k in range(steps):
        u = rng.uniform(-3, 3) if k < steps // 2 else 3.0  # then one way, past the torque and speed clips
        obs, reward, *_ = env.step(np.array([u], dtype=np.float32))
        theta, theta_dot, r = pendulum_step(np.array(theta), np.array(theta_dot), np.array(u))
        if not (np.allclose(obs, observe(theta, theta_dot), atol=1e-4) and abs(reward - r) < 1e-4):
            raise RuntimeError("the numpy Pendulum dynamics differ from gymnasium's Pendulum-v1")
    env.close()


class FixedPolicy:
    """u ~ N(-0.5 sin(theta) - 0.2 theta_dot, POLICY_STD^2): a weak damping controller."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def mean(self, theta, theta_dot):
        return -0.5 * np.sin(theta) - 0.2 * theta_dot

    def __call__(self, theta, theta_dot):
        return self.mean(theta, theta_dot) + POLICY_STD * self.rng.standard_normal(np.shape(theta))


def collect(policy: FixedPolicy, n_transitions: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """On-policy episodes; arrays (n_episodes, EPISODE, ...) with the batch's next action."""
    n = max(1, n_transitions // EPISODE)
    theta, theta_dot = rng.uniform(-np.pi, np.pi, n), rng.uniform(-1, 1, n)
    data = {k: [] for k in ("obs", "u", "r", "next_obs", "theta", "theta_dot")}
    for _ in range(EPISODE):
        u = policy(theta, theta_dot)
        data["obs"].append(observe(theta, theta_dot))
        data["theta"].append(theta)
        data["theta_dot"].append(theta_dot)
        theta, theta_dot, r = pendulum_step(theta, theta_dot, u)
        data["u"].append(u)
        data["r"].append(r)
        data["next_obs"].append(observe(theta, theta_dot))
    out = {k: np.stack(v, axis=1) for k, v in data.items()}
    # u_{k+1} from the batch (8.14); at the time limit, a fresh sample of the policy
    out["next_u"] = np.concatenate([out["u"][:, 1:], policy(theta, theta_dot)[:, None]], axis=1)
    return out


def true_q(policy: FixedPolicy, theta, theta_dot, actions, rollouts: int = 24, horizon: int = 60
           ) -> tuple[np.ndarray, np.ndarray]:
    """Monte-Carlo q(x, u_j) for states (S,) and actions (S, J), and its standard error: (S, J) each."""
    shape = (*actions.shape, rollouts)
    th_ = np.broadcast_to(theta[:, None, None], shape).copy()
    thd = np.broadcast_to(theta_dot[:, None, None], shape).copy()
    th_, thd, ret = pendulum_step(th_, thd, np.broadcast_to(actions[..., None], shape))
    discount = 1.0
    for _ in range(horizon - 1):
        discount *= GAMMA
        th_, thd, r = pendulum_step(th_, thd, policy(th_, thd))
        ret = ret + discount * r
    return ret.mean(-1), ret.std(-1, ddof=1) / np.sqrt(rollouts)


def true_v(policy: FixedPolicy, theta, theta_dot, first_actions: int = 48, rollouts: int = 12
           ) -> tuple[np.ndarray, np.ndarray]:
    """Monte-Carlo v(x) = E_u[q(x, u)] (8.15) for states (S,), first actions from the policy, and its
    standard error (from the spread over the first actions and the rollouts)."""
    actions = policy(np.repeat(theta[:, None], first_actions, 1), np.repeat(theta_dot[:, None], first_actions, 1))
    q, _ = true_q(policy, theta, theta_dot, actions, rollouts)
    # the spread of the estimated q over first actions holds the rollout noise already
    return q.mean(1), np.sqrt(q.var(1, ddof=1) / first_actions)


def fit_critics(data: dict[str, np.ndarray], epochs: int, seed: int, policy: FixedPolicy, consistency: float = 0.0,
                lam: float | None = None):
    """MLP q and v fitted by (8.14) and (8.16), semi-gradient TD, Adam 1e-3, minibatches of 256,
    plus ``consistency`` times :func:`pg_ext.core.critics.consistency_penalty`. With ``lam``
    both regress instead on TD(lambda) targets (:func:`pg_ext.core.returns.lambda_returns`,
    bootstrapped with v, recomputed at the start of every epoch), as QVAC's
    ``critic_target="lambda"`` does once per update."""
    import torch

    from pg_ext.core.critics import consistency_penalty, make_q_critic, make_v_critic, q_target_loss, q_td_loss, \
        v_target_loss, v_td_loss
    from pg_ext.core.returns import lambda_returns

    torch.manual_seed(seed)
    flat = {k: torch.as_tensor(v.reshape(-1, *v.shape[2:]), dtype=torch.float32) for k, v in data.items()}
    u, next_u = flat["u"][:, None], flat["next_u"][:, None]
    q = make_q_critic("mlp", 3, 1, hidden_sizes=[64, 64])
    v = make_v_critic("mlp", 3, hidden_sizes=[64, 64])
    optimizer = torch.optim.Adam([*q.parameters(), *v.parameters()], lr=1e-3)
    n = len(flat["r"])
    rewards = torch.as_tensor(data["r"], dtype=torch.float32)
    ends = torch.zeros(rewards.shape, dtype=torch.bool)
    ends[:, -1] = True  # each episode is cut by the time limit: bootstrap there
    for _ in range(epochs):
        if lam is not None:
            with torch.no_grad():
                next_v = v(flat["next_obs"]).reshape(rewards.shape)
            targets = lambda_returns(rewards, next_v, ends, torch.zeros_like(ends), GAMMA, lam).reshape(-1)
        for idx in torch.randperm(n).split(256):
            if lam is None:
                loss = (q_td_loss(q, flat["obs"][idx], u[idx], flat["r"][idx], flat["next_obs"][idx], next_u[idx],
                                  None, GAMMA)
                        + v_td_loss(v, flat["obs"][idx], flat["r"][idx], flat["next_obs"][idx], None, GAMMA))
            else:
                loss = q_target_loss(q, flat["obs"][idx], u[idx], targets[idx]) + v_target_loss(
                    v, flat["obs"][idx], targets[idx])
            if consistency > 0:
                theta, theta_dot = flat["theta"][idx].numpy(), flat["theta_dot"][idx].numpy()
                sampled = np.stack([policy(theta, theta_dot) for _ in range(8)])[..., None]
                loss = loss + consistency * consistency_penalty(
                    q, v, flat["obs"][idx], torch.as_tensor(sampled, dtype=torch.float32))
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
    return q, v


def correlation(estimate: np.ndarray, truth: np.ndarray) -> float:
    return float(np.corrcoef(estimate.ravel(), truth.ravel())[0, 1])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, nargs="+", default=[30, 100])
    parser.add_argument("--consistency", type=float, nargs="+", default=[0.0])
    parser.add_argument("--lam", type=float, nargs="+", default=None,
                        help="fit the critics to TD(lambda) targets with these lambdas (default: one-step TD)")
    parser.add_argument("--transitions", type=int, default=20_000)
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--actions", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.transitions < EPISODE:
        parser.error(f"--transitions must be at least one {EPISODE}-step episode; got {args.transitions}")
    if not 1 <= args.states <= args.transitions // EPISODE * EPISODE:
        parser.error(f"--states must be between 1 and the {args.transitions // EPISODE * EPISODE} transitions "
                     f"collected; got {args.states}")
    if args.actions < 2 or min(args.epochs) < 1 or min(args.consistency) < 0:
        parser.error("--actions must be >= 2, --epochs >= 1 and --consistency >= 0")
    if args.lam is not None and not all(0 <= lam <= 1 for lam in args.lam):
        parser.error(f"--lam must be in [0, 1]; got {args.lam}")

    import torch

    torch.set_num_threads(1)
    check_against_gymnasium()
    rng = np.random.default_rng(args.seed)
    policy = FixedPolicy(rng)
    data = collect(policy, args.transitions, rng)
    pick = rng.choice(data["r"].size, args.states, replace=False)
    theta, theta_dot = data["theta"].reshape(-1)[pick], data["theta_dot"].reshape(-1)[pick]
    actions = policy(np.repeat(theta[:, None], args.actions, 1), np.repeat(theta_dot[:, None], args.actions, 1))
    q_true, q_se = true_q(policy, theta, theta_dot, actions)
    v_true, v_se = true_v(policy, theta, theta_dot)
    a_true = q_true - v_true[:, None]
    # the Monte-Carlo noise in a_true caps the correlation even a perfect estimate could reach
    noise = (q_se ** 2).mean() + (v_se ** 2).mean()
    ceiling = np.sqrt(max(0.0, 1.0 - noise / a_true.var()))
    next_theta, next_theta_dot, reward = pendulum_step(theta[:, None], theta_dot[:, None], actions)

    print(f"Pendulum-v1, fixed policy, gamma {GAMMA}: {data['r'].size:,} transitions, {args.states} states x "
          f"{args.actions} actions; std over states of the true v: {v_true.std():.2f}; std of the true "
          f"advantage: {a_true.std():.3f}; correlation the Monte-Carlo noise leaves to a perfect estimate: "
          f"{ceiling:.3f}")
    print()
    print("| critic fit | estimate of the advantage | correlation with the true advantage | std of the estimate |")
    print("|---|---|---:|---:|")
    obs = torch.as_tensor(observe(theta, theta_dot), dtype=torch.float32)
    obs_j = obs[:, None].expand(-1, args.actions, -1)
    u_j = torch.as_tensor(actions, dtype=torch.float32)[..., None]
    next_obs = torch.as_tensor(observe(next_theta, next_theta_dot), dtype=torch.float32)
    for lam in args.lam or [None]:
        for consistency in args.consistency:
            for epochs in args.epochs:
                start = time.perf_counter()
                q, v = fit_critics(data, epochs, args.seed, policy, consistency, lam)
                with torch.no_grad():
                    qs, vs, v_next = q(obs_j, u_j).numpy(), v(obs).numpy(), v(next_obs).numpy()
                target = "TD" if lam is None else f"TD({lam:g})"
                label = (f"{target}, {epochs} epochs, consistency {consistency:g} "
                         f"({time.perf_counter() - start:.0f} s)")
                print_estimates(label, qs, vs, v_next, reward, a_true)


def print_estimates(label: str, qs: np.ndarray, vs: np.ndarray, v_next: np.ndarray, reward: np.ndarray,
                    a_true: np.ndarray) -> None:
    """One table row per advantage estimate: its correlation with the true advantage, its std."""
    estimates = {
        "q - v (8.17)": qs - vs[:, None],
        "q - mean_j q(x, u_j) (8.18)": qs - qs.mean(1, keepdims=True),
        "r + gamma v(x') - v(x) (A2C's TD error)": reward + GAMMA * v_next - vs[:, None],
    }
    for name, a in estimates.items():
        print(f"| {label} | {name} | {correlation(a, a_true):.3f} | {a.std():.3f} |")


if __name__ == "__main__":
    main()
