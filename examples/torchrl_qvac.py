"""QVAC (Q-plus-V advantage actor-critic, chapter section 8.5) with a TorchRL Collector loop.

Written the way TorchRL's own examples are: build the env, the actor and the critics as
TensorDictModules, a Collector, the loss and its optimizers, then loop over the
collector's batches. Each batch is the chapter's iteration:

1. the collector samples trajectories with the current policy;
2. q and v are fitted a few warm-started steps on their TD losses (8.14), (8.16), with
   the consistency penalty v(x) = E_u[q(x, u)] (8.15);
3. the actor takes a step along (8.17), with the advantage q - v of the critics just fitted.

The default budget is tiny (a smoke run); for a real run, e.g.::

    python examples/torchrl_qvac.py --total-frames 200000 --num-envs 16 --critic-steps 10
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.collectors import Collector
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator
from tqdm.auto import tqdm

from pg_ext.envs import get_task
from pg_ext.torchrl import QVACLoss, make_batched_env


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="classic/Pendulum-v1", help="a pg_ext task id (continuous actions)")
    parser.add_argument("--num-envs", type=int, default=4, help="env copies stepped together")
    parser.add_argument("--total-frames", type=int, default=2_000, help="env transitions to collect")
    parser.add_argument("--frames-per-batch", type=int, default=500, help="transitions per iteration")
    parser.add_argument("--critic-steps", type=int, default=5, help="critic SGD steps per batch (warm-started)")
    parser.add_argument("--gamma", type=float, default=0.95)
    parser.add_argument("--actor-lr", type=float, default=3e-4)
    parser.add_argument("--critic-lr", type=float, default=1e-3)
    parser.add_argument("--consistency-coeff", type=float, default=0.1, help="weight of the (8.15) penalty")
    parser.add_argument("--hidden", type=int, default=64, help="width of the two hidden layers")
    parser.add_argument("--max-grad-norm", type=float, default=1.0)
    parser.add_argument("--seed", type=int, default=0)
    return parser.parse_args(argv)


def main(argv=None) -> None:
    args = parse_args(argv)
    torch.manual_seed(args.seed)

    # Environment: num_envs copies in one process, observations under "observation".
    env = make_batched_env(args.env, args.num_envs, seed=args.seed)
    obs_dim = env.observation_spec["observation"].shape[-1]
    act_dim = env.action_spec.shape[-1]

    # Actor: a Gaussian policy with a state-independent scale.
    actor_net = nn.Sequential(
        MLP(in_features=obs_dim, out_features=act_dim, num_cells=[args.hidden, args.hidden], activation_class=nn.Tanh),
        AddStateIndependentNormalScale(act_dim, scale_mapping="exp", init_value=0.0),
    )
    actor = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        distribution_class=Normal,
        spec=env.full_action_spec[env.action_key],
    )

    # Critics: q(x, u) reads the action too; v(x) the observation only.
    qvalue = ValueOperator(
        MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[args.hidden, args.hidden]),
        in_keys=["observation", "action"],
    )
    value = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[args.hidden, args.hidden]),
                          in_keys=["observation"])

    # Loss and optimizers: one for the actor, one for both critics.
    loss_module = QVACLoss(actor, qvalue, value, consistency_coeff=args.consistency_coeff, gamma=args.gamma)
    actor_optim = torch.optim.Adam(actor.parameters(), lr=args.actor_lr)
    critic_optim = torch.optim.Adam([*qvalue.parameters(), *value.parameters()], lr=args.critic_lr)

    # Collector: batches of shape (num_envs, frames_per_batch / num_envs), in time order.
    collector = Collector(env, actor, frames_per_batch=args.frames_per_batch, total_frames=args.total_frames,
                          auto_register_policy_transforms=True)

    pbar = tqdm(total=args.total_frames)
    start = time.time()
    for data in collector:
        # 2. fit the critics (8.14), (8.16), (8.15)
        for _ in range(args.critic_steps):
            critic_losses = loss_module.critic_loss(data)
            loss = sum(v for k, v in critic_losses.items() if k.startswith("loss_"))
            critic_optim.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_([*qvalue.parameters(), *value.parameters()], args.max_grad_norm)
            critic_optim.step()
        # 3. one actor step along (8.17)
        actor_losses = loss_module.actor_loss(data)
        actor_optim.zero_grad()
        actor_losses["loss_objective"].backward()
        torch.nn.utils.clip_grad_norm_(actor.parameters(), args.max_grad_norm)
        actor_optim.step()
        collector.update_policy_weights_()

        reward = data["next", "reward"].mean().item()
        pbar.update(data.numel())
        pbar.set_description(f"reward/step {reward:.3f} q {critic_losses['loss_qvalue'].item():.3f}")
    pbar.close()
    collector.shutdown()

    # Evaluate the deterministic policy on fresh episodes.
    eval_env = make_batched_env(args.env, 4)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        rollout = eval_env.rollout(get_task(args.env).horizon, actor, break_when_any_done=False, auto_reset=False,
                                   tensordict=eval_env.reset(seed=[10_000 + k for k in range(4)]))
    episode_return = rollout["next", "reward"].sum(-2).mean().item()
    eval_env.close()
    print(f"{args.env}: {args.total_frames} frames in {time.time() - start:.1f} s, "
          f"deterministic return {episode_return:.1f} (mean of 4 episodes of {rollout.shape[-1]} steps)")


if __name__ == "__main__":
    main()
