"""PGLoss in a TorchRL loop: REINFORCE with the optimal baseline on Pendulum (docs/torchrl.rst)."""

import torch
from tensordict.nn import AddStateIndependentNormalScale, TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.collectors import Collector
from torchrl.modules import MLP, ProbabilisticActor

from pg_ext.core.configs import PG_DEFAULTS
from pg_ext.torchrl import PGLoss, make_batched_env

torch.manual_seed(0)
num_envs, horizon = 4, 200  # Pendulum's episodes are 200 steps
env = make_batched_env("classic/Pendulum-v1", num_envs, seed=0)
obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]

actor = ProbabilisticActor(
    TensorDictModule(nn.Sequential(MLP(in_features=obs_dim, out_features=act_dim, num_cells=[64, 64]),
                                   # log std starts at PGConfig's, as SB3 PG's Gaussian does
                                   AddStateIndependentNormalScale(act_dim, scale_mapping="exp",
                                                                  init_value=PG_DEFAULTS.log_std_init)),
                     in_keys=["observation"], out_keys=["loc", "scale"]),
    in_keys=["loc", "scale"], distribution_class=Normal, spec=env.full_action_spec[env.action_key])

# whole episodes, one per row: reset at every batch, frames_per_batch = num_envs x the episode length
collector = Collector(env, actor, frames_per_batch=num_envs * horizon, total_frames=8 * num_envs * horizon,
                      reset_at_each_iter=True)
loss_module = PGLoss(actor, baseline="optimal", form="reward_to_go", gamma=0.99)
optimizer = torch.optim.Adam(loss_module.parameters(), lr=PG_DEFAULTS.learning_rate)  # SB3 PG's default too

for i, batch in enumerate(collector):  # batch: (num_envs, horizon)
    losses = loss_module(batch)
    optimizer.zero_grad()
    losses["loss_objective"].backward()  # its gradient is minus core's estimate of grad J
    optimizer.step()
    collector.update_policy_weights_()
    print(f"batch {i}: mean discounted return {losses['return_mean'].item():.1f}")
collector.shutdown()
