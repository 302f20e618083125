"""QVACTrainer.from_env on Pendulum: the chapter's actor-critic loop as a TorchRL trainer (docs/torchrl.rst)."""

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator

from pg_ext.torchrl import QVACTrainer, make_batched_env

torch.manual_seed(0)
env = make_batched_env("classic/Pendulum-v1", 4, seed=0)
obs_dim, act_dim = env.observation_spec["observation"].shape[-1], env.action_spec.shape[-1]

# the actor's scale depends on the state here (NormalParamExtractor splits the MLP's 2 x act_dim outputs
# into loc and a softplus scale); docs/examples/torchrl_pg.py shows a state-independent one
policy_net = nn.Sequential(MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=[64, 64]),
                           NormalParamExtractor())
actor = ProbabilisticActor(TensorDictModule(policy_net, in_keys=["observation"], out_keys=["loc", "scale"]),
                           in_keys=["loc", "scale"], distribution_class=Normal,
                           spec=env.full_action_spec[env.action_key])
q = ValueOperator(MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=[64, 64]),
                  in_keys=["observation", "action"])  # q(x, u) reads the action
v = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[64, 64]), in_keys=["observation"])

trainer = QVACTrainer.from_env(env, actor=actor, qvalue=q, value=v, total_frames=8_192, frames_per_batch=4096,
                               actor_learning_rate=1e-3, critic_learning_rate=1e-3, critic_steps=10,
                               actor_steps=10, minibatch_size=64, clip_norm=0.5, progress_bar=False,
                               loss_kwargs={"gamma": 0.9, "normalize_advantage": True, "clip_epsilon": 0.2})
trainer.train()
print("QVACTrainer: trained on", trainer.collected_frames, "frames")
