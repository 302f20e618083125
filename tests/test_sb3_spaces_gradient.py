"""PG and QVAC on the spaces of SB3's A2C/PPO (issue #23): Box of any shape (float32 and float64),
Discrete, MultiDiscrete, MultiBinary and Dict observations; Box of any shape, Discrete,
MultiDiscrete and MultiBinary(n) actions.

What is checked: the actor's distributions are SB3's (log-probabilities, entropies, modes
against ``make_proba_distribution``'s; samples against the probabilities), the flat
observations give the features SB3's own preprocessing and extractors give, the vmapped
per-trajectory scores of core equal a loop of autograd calls on every space, an update is
core's gradient; then each space learns, predicts in the env's shape and dtype, saves and
loads; a Discrete-observation task runs; what is refused says so; and the generator's state
in ``get_parameters`` takes SB3's partial-dict manipulations.
"""

from collections import OrderedDict
from copy import deepcopy

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.distributions import make_proba_distribution
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.preprocessing import preprocess_obs
from stable_baselines3.common.torch_layers import CombinedExtractor, FlattenExtractor, NatureCNN
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import DummyVecEnv

from pg_ext.core.spaces import observation_encoder
from pg_ext.core.score import ParamLayout, make_log_prob_fn, policy_gradient, policy_parameters, trajectory_scores
from pg_ext.sb3 import PG, QVAC
from pg_ext.sb3.ac_policies import LinearActorPolicy, MlpActorPolicy, MultiInputActorPolicy

torch.set_num_threads(1)

B2 = spaces.Box(-1, 1, (2,), np.float32)
ACTIONS = {
    "Box(2,2)": spaces.Box(-1, 1, (2, 2), np.float32),
    "Box64": spaces.Box(-1, 1, (2,), np.float64),
    "Discrete": spaces.Discrete(3),
    "MultiDiscrete": spaces.MultiDiscrete([3, 2]),
    "MultiBinary": spaces.MultiBinary(3),
}
OBSERVATIONS = {
    "Box(2,3)": spaces.Box(-1, 1, (2, 3), np.float32),
    "Box64": spaces.Box(-1, 1, (2,), np.float64),
    "Discrete": spaces.Discrete(5),
    "MultiDiscrete": spaces.MultiDiscrete([4, 3]),
    "MultiBinary(3,2)": spaces.MultiBinary((3, 2)),
    "Dict": spaces.Dict({"a": B2, "b": spaces.Discrete(3), "c": spaces.MultiBinary(2),
                         "d": spaces.Box(-1, 1, (2,), np.float64)}),
}
# each observation space with an action space, so every space of both lists is run
PAIRS = [("Box(2,3)", "MultiBinary"), ("Box64", "Box(2,2)"), ("Discrete", "MultiDiscrete"),
         ("MultiDiscrete", "Discrete"), ("MultiBinary(3,2)", "Box64"), ("Dict", "MultiDiscrete"),
         ("Dict", "Box(2,2)")]
TINY = dict(n_steps=20, n_critic_epochs=1, critic_batch_size=32)


def _best(space):
    """The action of the highest reward in :class:`SpacesEnv`."""
    if isinstance(space, spaces.Box):
        return np.full(space.shape, 0.5)
    if isinstance(space, spaces.Discrete):
        return np.array(space.n - 1)
    if isinstance(space, spaces.MultiDiscrete):
        return space.nvec - 1
    return np.ones(space.shape)


class SpacesEnv(gym.Env):
    """Any observation and action space; 10-step episodes of observations sampled from the space
    (seeded at reset). The reward is a bandit's, -||u - u*||^2 with u* = :func:`_best`, whatever
    the observation. ``step`` checks that the action is in the space."""

    def __init__(self, observation_space, action_space, horizon=10):
        self.observation_space, self.action_space, self.horizon = observation_space, action_space, horizon
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.observation_space.seed(seed)
        self.t = 0
        return self.observation_space.sample(), {}

    def step(self, action):
        assert self.action_space.contains(action), (action, self.action_space)
        self.t += 1
        diff = np.asarray(action, dtype=np.float64) - _best(self.action_space)
        return self.observation_space.sample(), -float(np.sum(diff ** 2)), False, self.t >= self.horizon, {}


def _vec(obs_key, act_key, n_envs=2):
    return DummyVecEnv([lambda: SpacesEnv(OBSERVATIONS[obs_key], ACTIONS[act_key]) for _ in range(n_envs)])


def _policy_name(obs_key):
    return "MultiInputPolicy" if obs_key == "Dict" else "MlpPolicy"


def _model(cls, obs_key, act_key, seed=0, **kwargs):
    extra = dict(consistency_coef=0.1) if cls is QVAC else {}
    return cls(_policy_name(obs_key), _vec(obs_key, act_key), seed=seed,
               **{"policy_kwargs": dict(net_arch=[16]), **TINY, **extra, **kwargs})


def _obs_batch(space, n, seed=0):
    """``n`` observations of ``space`` stacked as a VecEnv gives them."""
    space.seed(seed)
    samples = [space.sample() for _ in range(n)]
    if isinstance(space, spaces.Dict):
        return OrderedDict((k, np.stack([s[k] for s in samples])) for k in space.spaces)
    return np.stack(samples)


def _flat(model):
    return torch.cat([p.detach().reshape(-1) for p in model.policy.parameters()]).clone()


def _state_equal(a, b):
    return all(torch.equal(a[k].cpu(), b[k].cpu()) for k in a) and a.keys() == b.keys()


# --------------------------------------------------------------------------- the actor is SB3's


@pytest.mark.parametrize("act_key", list(ACTIONS))
def test_distributions_are_sb3s(act_key):
    """log_prob, entropy and mode of the actor equal those of SB3's make_proba_distribution on the
    same network output, for actions as a batch stores them (SB3's layout for the comparison)."""
    space = ACTIONS[act_key]
    policy = MlpActorPolicy(B2, space, lambda _: 1e-3, net_arch=[8], log_std_init=-0.3)
    obs = torch.randn(64, 2)
    with torch.no_grad():
        out = policy.mean_net(policy.features(obs))
        ours = policy(obs)
        sb3 = make_proba_distribution(space)
        if policy.kind == "gaussian":
            sb3.proba_distribution(out, policy.log_std)
        else:
            sb3.proba_distribution(out)
        stored = policy.sample(obs, torch.Generator().manual_seed(1)).reshape(64, -1).float()
        sb3_actions = stored.squeeze(-1).long() if act_key == "Discrete" else stored
        if act_key == "MultiDiscrete":
            sb3_actions = stored.long()
        torch.testing.assert_close(ours.log_prob(stored), sb3.log_prob(sb3_actions))
        torch.testing.assert_close(ours.entropy(), sb3.entropy())
        torch.testing.assert_close(policy.mode(obs).reshape(64, -1).float(), sb3.mode().reshape(64, -1).float())
    assert stored.shape[1] == policy.action_dim


@pytest.mark.parametrize("act_key", ["Discrete", "MultiDiscrete", "MultiBinary"])
def test_sampling_follows_the_probabilities(act_key):
    """The generator-driven samplers (inverse CDF per dimension, uniform < sigmoid per bit) draw
    each choice with the distribution's probability."""
    space = ACTIONS[act_key]
    policy = MlpActorPolicy(B2, space, lambda _: 1e-3, net_arch=[], ortho_init=False)
    with torch.no_grad():
        policy.mean_net[0].weight.normal_()
        policy.mean_net[0].bias.normal_()
    obs = torch.randn(3, 2)
    draws = policy.sample(obs, torch.Generator().manual_seed(0), n_samples=40_000)  # (N, 3, ...)
    dist = policy(obs)
    if act_key == "Discrete":
        freq = torch.nn.functional.one_hot(draws, 3).double().mean(0)
        torch.testing.assert_close(freq, dist.probs.double(), atol=0.015, rtol=0)
    elif act_key == "MultiDiscrete":
        for j, part in enumerate(dist.parts):
            freq = torch.nn.functional.one_hot(draws[..., j], space.nvec[j]).double().mean(0)
            torch.testing.assert_close(freq, part.probs.double(), atol=0.015, rtol=0)
    else:
        torch.testing.assert_close(draws.double().mean(0), dist.base_dist.probs.double(), atol=0.015, rtol=0)


@pytest.mark.parametrize("obs_key", list(OBSERVATIONS))
def test_flat_observations_give_sb3s_features(obs_key):
    """features(flat_obs(x)) equals SB3's own path, preprocess_obs then the features extractor on
    the env's observations (BaseModel.extract_features), for the Mlp/MultiInput and the linear
    policy; flat_obs(x) is core's observation encoding."""
    space = OBSERVATIONS[obs_key]
    cls = MultiInputActorPolicy if obs_key == "Dict" else MlpActorPolicy
    for policy in (cls(space, ACTIONS["Discrete"], lambda _: 1e-3),
                   LinearActorPolicy(space, ACTIONS["Discrete"], lambda _: 1e-3)):
        obs = obs_as_tensor(_obs_batch(space, 7), "cpu")
        flat = policy.flat_obs(obs)
        assert flat.shape == (7, policy.obs_dim) and flat.dtype == torch.float32
        # the same x as core's encoder of the searches (CEM, LSRS), to float32 rounding
        np.testing.assert_allclose(flat.numpy(), observation_encoder(space).batch(_obs_batch(space, 7), 7),
                                   rtol=1e-6, atol=1e-7)
        extractor = policy.features_extractor
        if obs_key == "Dict" and isinstance(extractor, FlattenExtractor):
            # SB3's FlattenExtractor takes no dict: the linear policy's input is CombinedExtractor's
            # output on a Dict of non-image entries (each entry flattened, concatenated)
            expected = CombinedExtractor(space)(preprocess_obs(obs, space))
        else:
            expected = policy.extract_features(obs, extractor)
        torch.testing.assert_close(policy.features(flat), expected, rtol=0, atol=0)
        # the leading shape is free: (n, T, d) trajectories give (n, T, features)
        torch.testing.assert_close(policy.features(flat.reshape(1, 7, -1))[0], expected, rtol=0, atol=0)
    assert isinstance(extractor, FlattenExtractor)
    if obs_key == "Dict":
        assert isinstance(cls(space, B2, lambda _: 1e-3).features_extractor, CombinedExtractor)


def test_a_cnn_extractor_reads_the_images_back_from_the_flat_observation():
    """A NatureCNN (CnnPolicy; a Dict's image entry in MultiInputPolicy) sees the images preprocess_obs
    gives, reshaped from the flat observation: the same features as SB3's path."""
    image = spaces.Box(0, 255, (1, 36, 36), np.uint8)
    for space, cls in ((image, "CnnPolicy"), (spaces.Dict({"img": image, "v": B2}), "MultiInputPolicy")):
        model = PG(cls, DummyVecEnv([lambda s=space: SpacesEnv(s, B2)]), seed=0, n_steps=10, baseline="none",
                   policy_kwargs=dict(net_arch=[8]))
        policy = model.policy
        assert any(isinstance(m, NatureCNN) for m in policy.features_extractor.modules())
        obs = obs_as_tensor(_obs_batch(space, 4), "cpu")
        with torch.no_grad():
            torch.testing.assert_close(policy.features(policy.flat_obs(obs)),
                                       policy.extract_features(obs, policy.features_extractor))
        cnn = [p for n, p in policy.named_parameters() if n.startswith("features_extractor")]
        before = [p.detach().clone() for p in cnn]
        model.learn(20)  # the scores reach the CNN's weights through torch.func
        assert all(torch.isfinite(p).all() for p in policy.parameters())
        assert not any(torch.equal(a, b) for a, b in zip(before, cnn))


# --------------------------------------------------------------------------- the gradients


@pytest.mark.parametrize("obs_key,act_key", PAIRS)
def test_vmapped_scores_equal_per_trajectory_autograd(obs_key, act_key):
    """core's trajectory_scores (torch.func: vmap of grad through the policy's forward, features
    extractor and distribution) equals one autograd call per trajectory on the stored rollout."""
    model = _model(PG, obs_key, act_key, baseline="mean")
    model.learn(1)
    batch = model.rollout_buffer.trajectory_batch()
    params = policy_parameters(model.policy)
    scores = trajectory_scores(make_log_prob_fn(model.policy), params, batch.obs, batch.actions, batch.mask)
    layout = ParamLayout.of(params)
    names = list(params)
    for i in range(batch.n):
        logp = (model.policy(batch.obs[i]).log_prob(batch.actions[i]) * batch.mask[i]).sum()
        grads = torch.autograd.grad(logp, [dict(model.policy.named_parameters())[n] for n in names],
                                    allow_unused=True)
        expected = layout.flatten({n: torch.zeros_like(params[n]) if g is None else g for n, g in zip(names, grads)})
        torch.testing.assert_close(scores[i], expected, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("obs_key,act_key", [("Dict", "MultiDiscrete"), ("Box(2,3)", "MultiBinary"),
                                             ("Box64", "Box(2,2)")])
def test_pg_update_is_core_policy_gradient_on_other_spaces(obs_key, act_key):
    """One PG update (SGD) moves the parameters by lr times core's policy_gradient on the stored episodes."""
    lr = 0.01
    model = _model(PG, obs_key, act_key, baseline="optimal", learning_rate=lr,
                   policy_kwargs=dict(net_arch=[16], optimizer_class=torch.optim.SGD))
    model.learn(40)
    model._setup_learn(0, None)
    assert model.collect_rollouts(model.env, model._init_callback(None), model.rollout_buffer, model.n_steps)
    batch = model.rollout_buffer.trajectory_batch()
    expected = policy_gradient(make_log_prob_fn(model.policy), policy_parameters(model.policy), batch,
                               baseline="optimal", form="reward_to_go", gamma=model.gamma, state_discount=False,
                               optimal_estimate=model.baseline_estimate, history=model.baseline_history,
                               history_decay=model.baseline_decay)
    before = _flat(model)
    model.train()
    torch.testing.assert_close(_flat(model) - before, lr * expected.grad, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("act_key,width", [("Box(2,2)", 4), ("Box64", 2), ("Discrete", 3), ("MultiDiscrete", 5),
                                           ("MultiBinary", 3)])
def test_qvac_critic_reads_each_action_encoding(act_key, width):
    """q(x, u) reads the flattened Box action, one-hot Discrete, one one-hot per MultiDiscrete dimension,
    the MultiBinary bits; stored actions and fresh samples encode alike."""
    model = _model(QVAC, "Dict", act_key)
    policy = model.policy
    assert policy.critic_action_dim == width and model.q_critic.act_dim == width
    assert model.q_critic.obs_dim == model.v_critic.obs_dim == policy.obs_dim == 2 + 3 + 2 + 2
    model.learn(30)
    stored = model.rollout_buffer.padded(False)["actions"].reshape(-1, policy.action_dim)
    enc = policy.encode_actions(stored)
    assert enc.shape == (len(stored), width)
    if act_key == "MultiDiscrete":
        expected = torch.cat([torch.nn.functional.one_hot(stored[:, 0].long(), 3),
                              torch.nn.functional.one_hot(stored[:, 1].long(), 2)], -1).float()
        torch.testing.assert_close(enc, expected)
    elif act_key == "Discrete":
        torch.testing.assert_close(enc, torch.nn.functional.one_hot(stored[:, 0].long(), 3).float())
    else:
        torch.testing.assert_close(enc, stored)
    flat = policy.flat_obs(obs_as_tensor(_obs_batch(OBSERVATIONS["Dict"], 5), "cpu"))
    sampled = policy.encode_actions(policy.sample(flat, torch.Generator().manual_seed(0), n_samples=2))
    assert sampled.shape == (2, 5, width)


# --------------------------------------------------------------------------- learn, predict, save, load


@pytest.mark.parametrize("cls", [PG, QVAC], ids=lambda c: c.__name__)
@pytest.mark.parametrize("obs_key,act_key", PAIRS)
def test_each_space_learns_predicts_and_round_trips(cls, obs_key, act_key, tmp_path):
    env = _vec(obs_key, act_key)
    model = _model(cls, obs_key, act_key, learning_rate=0.01)
    before = _flat(model)
    model.learn(300)
    assert model.num_timesteps >= 300 and model._n_updates >= 7
    after = _flat(model)
    assert torch.isfinite(after).all() and not torch.equal(before, after)

    obs = env.reset()
    space = ACTIONS[act_key]
    for deterministic in (True, False):
        batched, _ = model.predict(obs, deterministic=deterministic)
        assert batched.shape == (2, *space.shape) and batched.dtype == space.dtype
        single, _ = model.predict(SpacesEnv(OBSERVATIONS[obs_key], space).reset(seed=3)[0],
                                  deterministic=deterministic)
        assert single.shape == space.shape and single.dtype == space.dtype and space.contains(single)

    model.save(tmp_path / "model.zip")
    loaded = cls.load(tmp_path / "model.zip", env=_vec(obs_key, act_key))
    for name, state in model.get_parameters().items():
        if "optim" not in name:
            assert _state_equal(state, loaded.get_parameters()[name]), name
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    loaded.learn(40, reset_num_timesteps=False)
    assert loaded.num_timesteps >= model.num_timesteps + 40


@pytest.mark.parametrize("cls", [PG, QVAC], ids=lambda c: c.__name__)
def test_continued_training_equals_uninterrupted_on_dict_and_multidiscrete(cls, tmp_path):
    """The generator's state is saved: training continued after load is bit-identical, on the flat
    observations of a Dict space and MultiDiscrete actions too."""
    first = _model(cls, "Dict", "MultiDiscrete", seed=7)
    first.learn(1)
    first.save(tmp_path / "half.zip")
    straight = _model(cls, "Dict", "MultiDiscrete", seed=7)
    straight.learn(first.num_timesteps + 1)
    resumed = cls.load(tmp_path / "half.zip", env=_vec("Dict", "MultiDiscrete"))
    resumed.learn(1, reset_num_timesteps=False)
    assert straight._n_updates == resumed._n_updates == 2
    for name, state in straight.get_parameters().items():
        if "optim" not in name:
            assert _state_equal(state, resumed.get_parameters()[name]), name


def _expected_reward(model, act_key):
    """E[r] of the bandit reward of SpacesEnv under the policy at one fixed observation."""
    policy, space = model.policy, ACTIONS[act_key]
    flat = policy.flat_obs(obs_as_tensor(_obs_batch(model.observation_space, 1), "cpu"))
    with torch.no_grad():
        dist = policy(flat)
        if policy.kind == "gaussian":  # E||u - u*||^2 = ||mu - u*||^2 + sum sigma^2 (unclipped)
            mu, var = dist.mean.double(), dist.variance.double()
            return -float(((mu - torch.as_tensor(_best(space)).reshape(1, -1)) ** 2).sum() + var.sum())
        if policy.kind == "categorical":
            k = torch.arange(space.n, dtype=torch.float64)
            return -float((dist.probs.double() * (k - space.n + 1) ** 2).sum())
        if policy.kind == "multi_categorical":
            return -sum(float((part.probs.double() * (torch.arange(n, dtype=torch.float64) - n + 1) ** 2).sum())
                        for part, n in zip(dist.parts, space.nvec))
        return -float((1 - dist.base_dist.probs.double()).sum())


@pytest.mark.parametrize("cls", [PG, QVAC], ids=lambda c: c.__name__)
@pytest.mark.parametrize("act_key", ["Box(2,2)", "Discrete", "MultiDiscrete", "MultiBinary"])
def test_each_action_space_improves_the_bandit(cls, act_key):
    """The reward of SpacesEnv depends on the action only (a bandit: gamma = 0); a few hundred
    steps raise the policy's exact expected reward (the gradient's sign is right on every
    action space)."""
    # QVAC's quadratic critics hold this reward exactly (it is quadratic in each encoded action);
    # they start at zero, and at the default critic rate their first fits lag (Adam moves every
    # weight of the non-negative bits the same way at first), so a faster one
    kwargs = dict(baseline="mean") if cls is PG else dict(n_critic_epochs=10, normalize_advantage=True,
                                                          critic="quadratic", critic_learning_rate=0.05)
    model = _model(cls, "Box64", act_key, learning_rate=0.03, gamma=0.0, **kwargs)
    start = _expected_reward(model, act_key)
    model.learn(400)
    end = _expected_reward(model, act_key)
    assert end > start + 0.1 * abs(start), (start, end)


@pytest.mark.parametrize("cls", [PG, QVAC], ids=lambda c: c.__name__)
def test_a_discrete_observation_task_runs(cls):
    """FrozenLake (Discrete(16) observations, one-hot for the actor and the critics) as SB3's
    test_discrete_obs_space runs Taxi."""
    env = make_vec_env("FrozenLake-v1", n_envs=2, seed=0)
    model = cls("MlpPolicy", env, seed=0, n_steps=64, n_critic_epochs=1)
    assert model.policy.obs_dim == 16
    model.learn(500)
    assert model.num_timesteps >= 500 and len(model.ep_info_buffer) > 0
    flat = model.rollout_buffer.padded(False)["obs"]
    real = model.rollout_buffer.padded(False)["mask"] > 0
    torch.testing.assert_close(flat[real].sum(-1), torch.ones(int(real.sum())))  # one-hot rows
    action, _ = model.predict(np.array(5))
    assert action.shape == () and 0 <= int(action) < 4


# --------------------------------------------------------------------------- refused, with why


@pytest.mark.parametrize("cls", [PG, QVAC], ids=lambda c: c.__name__)
def test_what_is_refused_says_so(cls):
    def make(obs, act, policy="MlpPolicy", **kwargs):
        return cls(policy, DummyVecEnv([lambda: SpacesEnv(obs, act)]), **kwargs)

    with pytest.raises(ValueError, match=rf"{cls.__name__}.*Multi-dimensional MultiBinary"):
        make(B2, spaces.MultiBinary([2, 3]))
    with pytest.raises(ValueError, match=rf"{cls.__name__}.*MultiInputPolicy.*Dict"):
        make(OBSERVATIONS["Dict"], B2)
    with pytest.raises(ValueError, match=rf"{cls.__name__}.*MultiInputPolicy takes Dict observation spaces only"):
        make(B2, B2, "MultiInputPolicy")
    with pytest.raises(ValueError, match=rf"{cls.__name__}.*Tuple"):
        make(spaces.Tuple((B2, B2)), B2)
    with pytest.raises(ValueError, match=r"LinearActorPolicy.*no features extractor.*CombinedExtractor"):
        make(OBSERVATIONS["Dict"], B2, "LinearPolicy", policy_kwargs=dict(features_extractor_class=CombinedExtractor))
    make(OBSERVATIONS["Dict"], B2, "LinearPolicy")  # linear in the flat observation: taken


# --------------------------------------------------------------------------- get/set_parameters


@pytest.mark.parametrize("cls", [PG, QVAC], ids=lambda c: c.__name__)
def test_generator_state_takes_sb3s_partial_dicts(cls):
    """SB3's test_save_load manipulations on get_parameters(): each state dict less its last key
    fails with exact_match=True (RuntimeError) and loads with exact_match=False, leaving the
    generator's state (the only key of "rng") as it was."""
    model = _model(cls, "Box64", "Discrete")
    model.learn(30)
    original = deepcopy(model.get_parameters())
    assert set(original["rng"]) == {"state"} and original["rng"]["state"].device == model.device
    partial = {name: OrderedDict(list(sd.items())[:-1]) for name, sd in original.items()}
    with pytest.raises(RuntimeError):
        model.set_parameters(partial, exact_match=True)
    with pytest.raises(RuntimeError, match=r"TorchRNG: missing keys \['state'\]"):
        model.rng.load_state_dict(partial["rng"], strict=True)
    randomised = {name: sd if "optim" in name else OrderedDict((k, torch.rand_like(v)) for k, v in list(sd.items())[:-1])
                  for name, sd in original.items()}
    model.set_parameters(randomised, exact_match=False)
    now = model.get_parameters()
    assert torch.equal(now["rng"]["state"], original["rng"]["state"])
    first, *_, last = list(original["policy"])
    assert torch.equal(now["policy"][last], original["policy"][last])
    assert not torch.equal(now["policy"][first], original["policy"][first])
    model.set_parameters(original, exact_match=True)  # and back, whole
    assert all(_state_equal(sd, model.get_parameters()[n]) for n, sd in original.items() if "optim" not in n)
    with pytest.raises(RuntimeError, match="unexpected keys"):
        model.rng.load_state_dict({"state": original["rng"]["state"], "extra": torch.zeros(1)})


@pytest.mark.parametrize("cls", [PG, QVAC])
@pytest.mark.parametrize("where", ["observation", "action", "dict entry"])
def test_a_discrete_space_that_does_not_start_at_0_is_refused(cls, where):
    box = spaces.Box(-1, 1, (2,), np.float32)
    shifted = spaces.MultiDiscrete([2, 3], start=[4, 1]) if where == "observation" else spaces.Discrete(3, start=2)
    if where == "observation":
        obs, act, policy = shifted, box, "MlpPolicy"
    elif where == "action":
        obs, act, policy = box, shifted, "MlpPolicy"
    else:
        obs, act, policy = spaces.Dict({"a": box, "b": shifted}), box, "MultiInputPolicy"
    env = DummyVecEnv([lambda: SpacesEnv(obs, act)])
    kind = "action" if where == "action" else "observation"
    with pytest.raises(ValueError, match=rf"{cls.__name__}: a \w+ {kind} space.* must start at 0"):
        cls(policy, env)
