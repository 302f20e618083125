"""Returns (8.2), finite-horizon returns, reward-to-go (8.12) and TD targets, on hand-computed arrays."""

import numpy as np
import pytest
import torch

from pg_ext.core.returns import discounted_return, finite_horizon_return, lambda_returns, reward_to_go, \
    td_targets

REWARDS = [[1.0, 2.0, 3.0], [0.0, 0.0, 4.0]]
# gamma = 0.5: 1 + 0.5 * 2 + 0.25 * 3 = 2.75 and 0.25 * 4 = 1.0
DISCOUNTED = [2.75, 1.0]

# A flat concatenated batch of two episodes, [1, 2] and [3, 4, 5] (dones after steps 1 and 4).
FLAT_REWARDS = [1.0, 2.0, 3.0, 4.0, 5.0]
FLAT_DONES = [False, True, False, False, True]
# gamma = 0.5: episode 1: [1 + 0.5 * 2, 2]; episode 2: [3 + 0.5 * 4 + 0.25 * 5, 4 + 0.5 * 5, 5]
FLAT_REWARD_TO_GO = [2.0, 2.0, 6.25, 6.5, 5.0]


def test_discounted_return_numpy_hand_computed():
    out = discounted_return(np.array(REWARDS), gamma=0.5)
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, DISCOUNTED, rtol=0, atol=1e-12)


def test_discounted_return_torch_keeps_type_and_dtype():
    out = discounted_return(torch.tensor(REWARDS, dtype=torch.float32), gamma=0.5)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    torch.testing.assert_close(out, torch.tensor(DISCOUNTED), rtol=0, atol=1e-6)


def test_discounted_return_with_gamma_one_is_the_plain_sum():
    np.testing.assert_allclose(discounted_return(REWARDS, gamma=1.0), [6.0, 4.0], atol=1e-12)


def test_finite_horizon_return_sums_the_first_horizon_steps():
    np.testing.assert_allclose(finite_horizon_return(REWARDS), [6.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(finite_horizon_return(REWARDS, horizon=2), [3.0, 0.0], atol=1e-12)
    out = finite_horizon_return(torch.tensor(REWARDS, dtype=torch.float64), horizon=2)
    assert isinstance(out, torch.Tensor)
    torch.testing.assert_close(out, torch.tensor([3.0, 0.0], dtype=torch.float64))
    with pytest.raises(ValueError, match="horizon"):
        finite_horizon_return(REWARDS, horizon=4)


def test_reward_to_go_single_trajectory_hand_computed():
    # [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3]
    np.testing.assert_allclose(reward_to_go([1.0, 2.0, 3.0], gamma=0.5), [2.75, 3.5, 3.0], atol=1e-12)


def test_reward_to_go_at_step_zero_is_the_discounted_return():
    rng = np.random.default_rng(0)
    rewards = rng.standard_normal((4, 7))
    np.testing.assert_allclose(reward_to_go(rewards, 0.9)[:, 0], discounted_return(rewards, 0.9), atol=1e-12)


def test_reward_to_go_flat_batch_with_episode_boundaries_numpy():
    out = reward_to_go(np.array(FLAT_REWARDS), gamma=0.5, dones=np.array(FLAT_DONES))
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, FLAT_REWARD_TO_GO, atol=1e-12)


def test_reward_to_go_flat_batch_with_episode_boundaries_torch_and_gradient():
    rewards = torch.tensor(FLAT_REWARDS, dtype=torch.float64, requires_grad=True)
    out = reward_to_go(rewards, gamma=0.5, dones=torch.tensor(FLAT_DONES))
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
    torch.testing.assert_close(out.detach(), torch.tensor(FLAT_REWARD_TO_GO, dtype=torch.float64))
    # d(sum_k q_k)/d r_j = sum over earlier steps k of the same episode of 0.5^(j-k).
    out.sum().backward()
    torch.testing.assert_close(rewards.grad, torch.tensor([1.0, 1.5, 1.0, 1.5, 1.75], dtype=torch.float64))


def test_reward_to_go_batched_rows_with_a_boundary_inside_one_row():
    rewards = torch.tensor([[1.0, 2.0, 3.0], [1.0, 1.0, 1.0]])
    dones = torch.tensor([[False, False, False], [True, False, False]])
    out = reward_to_go(rewards, gamma=0.5, dones=dones)
    # row 1: one episode [1] then [1, 1]: [1, 1 + 0.5, 1]
    torch.testing.assert_close(out, torch.tensor([[2.75, 3.5, 3.0], [1.0, 1.5, 1.0]]))


def test_reward_to_go_numpy_dones_with_torch_rewards():
    out = reward_to_go(torch.tensor(FLAT_REWARDS), 0.5, dones=np.array(FLAT_DONES))
    torch.testing.assert_close(out, torch.tensor(FLAT_REWARD_TO_GO))


def test_reward_to_go_rejects_a_dones_mask_of_the_wrong_shape():
    with pytest.raises(ValueError, match="dones must have the shape of rewards"):
        reward_to_go(np.zeros((2, 3)), 0.9, dones=np.zeros(3, dtype=bool))
    with pytest.raises(ValueError, match="gamma"):
        reward_to_go(np.zeros(3), 1.5)


def test_td_targets_zero_the_bootstrap_only_on_termination():
    rewards = np.array([1.0, 2.0, 3.0])
    next_values = np.array([10.0, 20.0, 30.0])
    terminated = np.array([False, False, True])
    # 1 + 0.9 * 10, 2 + 0.9 * 20, 3 (terminal)
    np.testing.assert_allclose(td_targets(rewards, next_values, terminated, 0.9), [10.0, 20.0, 3.0], atol=1e-12)


def test_td_targets_torch():
    out = td_targets(
        torch.tensor([[1.0, 2.0]]), torch.tensor([[10.0, 20.0]]), torch.tensor([[True, False]]), gamma=0.5
    )
    assert isinstance(out, torch.Tensor)
    torch.testing.assert_close(out, torch.tensor([[1.0, 12.0]]))


def test_td_targets_reject_shape_mismatch():
    with pytest.raises(ValueError, match="next_values"):
        td_targets(np.zeros(3), np.zeros(2), np.zeros(3, dtype=bool), 0.9)
    with pytest.raises(ValueError, match="terminated"):
        td_targets(np.zeros(3), np.zeros(3), np.zeros(2, dtype=bool), 0.9)


def _n_step_mixture(rewards, next_values, gamma, lam):
    """G^lambda of one unterminated segment by its definition: (1 - lam) sum_n lam^(n-1) G^(n)
    over the n-step returns that fit, and lam^(L-k-1) times the longest one."""
    L = len(rewards)
    out = []
    for k in range(L):
        def n_step(n, k=k):
            return sum(gamma ** j * rewards[k + j] for j in range(n)) + gamma ** n * next_values[k + n - 1]
        longest = L - k
        g = sum((1 - lam) * lam ** (n - 1) * n_step(n) for n in range(1, longest))
        out.append(g + lam ** (longest - 1) * n_step(longest))
    return np.array(out)


def test_lambda_returns_are_the_mixture_of_n_step_returns():
    rng = np.random.default_rng(0)
    rewards, next_values = rng.normal(size=6), rng.normal(size=6)
    ends = np.array([0, 0, 0, 0, 0, 1], bool)
    no_term = np.zeros(6, bool)
    for lam in (0.0, 0.5, 0.95, 1.0):
        np.testing.assert_allclose(lambda_returns(rewards, next_values, ends, no_term, 0.9, lam),
                                   _n_step_mixture(rewards, next_values, 0.9, lam), atol=1e-12)
    # lam = 0 is the one-step target of (8.14)/(8.16); lam = 1 the reward-to-go plus a bootstrap
    np.testing.assert_allclose(lambda_returns(rewards, next_values, ends, no_term, 0.9, 0.0),
                               td_targets(rewards, next_values, no_term, 0.9), atol=1e-12)
    np.testing.assert_allclose(lambda_returns(rewards, next_values, ends, no_term, 0.9, 1.0),
                               reward_to_go(rewards, 0.9) + 0.9 ** np.arange(6, 0, -1) * next_values[-1], atol=1e-12)


def test_lambda_returns_restart_at_segment_ends_and_stop_at_terminations():
    """Two segments on one axis (ends after step 2 and 5): each is its own mixture; a terminated
    end drops the bootstrap, so its last target is r alone. Torch in, torch out."""
    rng = np.random.default_rng(1)
    rewards, next_values = rng.normal(size=6), rng.normal(size=6)
    ends = np.array([0, 0, 1, 0, 0, 1], bool)
    terminated = np.array([0, 0, 1, 0, 0, 0], bool)
    out = lambda_returns(torch.tensor(rewards), torch.tensor(next_values), torch.tensor(ends),
                         torch.tensor(terminated), 0.8, 0.7)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float64
    first_values = next_values[:3].copy()
    first_values[2] = 0.0  # terminated: no value after the end
    np.testing.assert_allclose(out[:3].numpy(), _n_step_mixture(rewards[:3], first_values, 0.8, 0.7), atol=1e-12)
    np.testing.assert_allclose(out[3:].numpy(), _n_step_mixture(rewards[3:], next_values[3:], 0.8, 0.7), atol=1e-12)
    assert out[2].item() == pytest.approx(rewards[2])


def test_lambda_returns_name_bad_input():
    r = np.zeros(3)
    with pytest.raises(ValueError, match="lam must be in"):
        lambda_returns(r, r, np.zeros(3, bool), np.zeros(3, bool), 0.9, 1.5)
    with pytest.raises(ValueError, match="next_values must have the shape"):
        lambda_returns(r, np.zeros(4), np.zeros(3, bool), np.zeros(3, bool), 0.9, 0.5)
