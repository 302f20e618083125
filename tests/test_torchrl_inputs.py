"""Bad batches given to the TorchRL losses (PGLoss, QVACLoss): each is refused with an error naming its cause.

Modeled on TorchRL's own loss tests (``test/objectives``): one class per loss with
``_create_mock_*`` builders and a sequential mock batch ``(batch, T)``; the checks live in one
place (``pg_ext.torchrl.objectives._common._check_batch``) and both classes run the same cases.
"""

from __future__ import annotations

import re

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torch.distributions import Normal
from torchrl.modules import MLP, ProbabilisticActor, ValueOperator

from pg_ext.torchrl import PGLoss, QVACLoss

torch.set_num_threads(1)


class _LossInputsBase:
    seed = 0
    obs_dim = 3
    action_dim = 2

    def _create_mock_actor(self, action_key="action"):
        torch.manual_seed(self.seed)
        net = nn.Sequential(nn.Linear(self.obs_dim, 2 * self.action_dim), NormalParamExtractor())
        module = TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"])
        return ProbabilisticActor(module, in_keys=["loc", "scale"], distribution_class=Normal, out_keys=[action_key])

    def _create_mock_value(self, in_features=None, in_keys=("observation",), out_key="state_value"):
        torch.manual_seed(self.seed + 1)
        return ValueOperator(MLP(in_features=in_features or self.obs_dim, out_features=1, num_cells=[4]),
                             in_keys=list(in_keys), out_keys=[out_key])

    def _create_seq_mock_data(self, batch=4, T=5, lengths=None, keys=None):
        """(batch, T) trajectories, one episode per row, terminated at its last valid step;
        ``keys`` renames entries (as a loss's set_keys would)."""
        k = {"action": "action", "reward": "reward", "done": "done", "terminated": "terminated", **(keys or {})}
        g = torch.Generator().manual_seed(self.seed)
        lengths = torch.full((batch,), T) if lengths is None else torch.as_tensor(lengths)
        done = torch.zeros(batch, T, 1, dtype=torch.bool)
        done[torch.arange(batch), lengths - 1] = True
        return TensorDict({
            "observation": torch.randn(batch, T, self.obs_dim, generator=g),
            k["action"]: torch.randn(batch, T, self.action_dim, generator=g),
            "step_count": torch.arange(T).expand(batch, T)[..., None].clone(),
            ("collector", "mask"): torch.arange(T)[None, :] < lengths[:, None],
            "next": {"observation": torch.randn(batch, T, self.obs_dim, generator=g),
                     k["reward"]: torch.randn(batch, T, 1, generator=g),
                     k["done"]: done, k["terminated"]: done.clone()},
        }, batch_size=[batch, T])

    def _create_loss(self, variant):
        raise NotImplementedError

    # the cases both losses share ------------------------------------------------------------

    @pytest.mark.parametrize("key", ["observation", "action", ("next", "reward")])
    def test_non_finite_entry_on_a_valid_step_is_refused(self, key, variant):
        name = ".".join(key) if isinstance(key, tuple) else key
        loss = self._create_loss(variant)
        td = self._create_seq_mock_data()
        td[key][1, 3, 0] = float("nan")
        with pytest.raises(ValueError, match=rf"{type(loss).__name__}: non-finite [^']*'{name}' in row 1 at step 3 "
                                             r"\(a valid step\)"):
            loss(td)
        td[key][1, 3, 0] = float("inf")
        with pytest.raises(ValueError, match="non-finite"):
            loss(td)

    def test_non_finite_values_on_padding_are_refused_where_a_critic_reads_them(self, variant):
        """The policy gradient zeroes padding; the critics' TD losses mask it by multiplication (0 x NaN = NaN)."""
        loss = self._create_loss(variant)
        td = self._create_seq_mock_data(lengths=[5, 2, 5, 4])
        td["next", "reward"][1, 3:] = float("nan")
        if not self._bootstraps(variant):
            out = loss(td)
            assert all(bool(torch.isfinite(out[k]).all()) for k in out.keys() if k.startswith("loss_"))
            return
        with pytest.raises(ValueError, match=r"non-finite reward 'next.reward' in row 1 at step 3 \(a padding step"):
            loss(td)

    @pytest.mark.parametrize("flag", ["done", "terminated"])
    def test_a_batch_without_episode_flags_is_refused(self, flag, variant):
        loss = self._create_loss(variant)
        td = self._create_seq_mock_data()
        del td["next", flag]
        if flag == "terminated" and not self._bootstraps(variant):
            loss(td)  # nothing bootstraps: the terminated flag is not read
            return
        with pytest.raises(KeyError, match=rf"no 'next.{flag}' \({flag} flag.*set_keys\({flag}=\.\.\.\)"):
            loss(td)

    @pytest.mark.parametrize("key,name", [("action", "action"), (("next", "reward"), "next.reward")])
    def test_a_missing_entry_is_named(self, key, name, variant):
        loss = self._create_loss(variant)
        td = self._create_seq_mock_data()
        del td[key]
        with pytest.raises(KeyError, match=rf"{type(loss).__name__}: the batch has no '{name}'"):
            loss(td)

    def test_a_missing_entry_is_named_under_its_configured_key(self, variant):
        loss = self._create_loss(variant)
        loss.set_keys(reward="rew", done="fin")
        td = self._create_seq_mock_data(keys={"reward": "rew", "done": "fin"})
        loss(td)  # the renamed batch is accepted
        del td["next", "rew"]
        with pytest.raises(KeyError, match=r"no 'next.rew' \(reward, set_keys\(reward=\.\.\.\)\)"):
            loss(td)
        td = self._create_seq_mock_data(keys={"reward": "rew"})  # done under its default name only
        with pytest.raises(KeyError, match=r"no 'next.fin' \(done flag"):
            loss(td)

    def test_a_missing_next_observation_is_named_where_it_is_read(self, variant):
        loss = self._create_loss(variant)
        td = self._create_seq_mock_data()
        del td["next", "observation"]
        if not self._bootstraps(variant):
            loss(td)
            return
        with pytest.raises(KeyError, match=r"no 'next.observation' \(next"):
            loss(td)

    @pytest.mark.parametrize("shape", [(4, 0), (0, 5)])
    def test_an_empty_batch_is_refused(self, shape, variant):
        loss = self._create_loss(variant)
        td = self._create_seq_mock_data()[: shape[0], : shape[1]]
        with pytest.raises(ValueError, match=re.escape(f"empty batch (batch_size {shape})")):
            loss(td)

    def test_a_batch_of_padding_only_is_refused(self, variant):
        loss = self._create_loss(variant)
        td = self._create_seq_mock_data()
        td["collector", "mask"][:] = False
        with pytest.raises(ValueError, match="no valid step"):
            loss(td)

    @pytest.mark.parametrize("width", [1, 3])
    def test_an_action_of_another_width_than_the_actor_is_refused(self, width, variant):
        """A (.., 1) action against a 2-d Gaussian broadcasts in log_prob (PGLoss's gradient came
        out exactly 2x); both shapes are named."""
        loss = self._create_loss(variant)
        td = self._create_seq_mock_data()
        td["action"] = torch.randn(4, 5, width)
        with pytest.raises(ValueError, match=rf"'action' has shape \({width},\) per step \(batch \(4, 5, "
                                             rf"{width}\)\), but the actor's actions have shape \(2,\)"):
            loss(td)


class TestPGLossInputs(_LossInputsBase):
    @pytest.fixture(params=["optimal", "value"])
    def variant(self, request):
        """Without a critic (the policy gradient alone) and with one (its TD loss reads x_{k+1})."""
        return request.param

    def _create_loss(self, variant):
        if variant == "value":
            return PGLoss(self._create_mock_actor(), self._create_mock_value(), baseline="value", form="reward_to_go")
        return PGLoss(self._create_mock_actor(), baseline=variant)

    @staticmethod
    def _bootstraps(variant) -> bool:
        return variant == "value"  # only the critic's TD loss reads x_{k+1} and the terminated flag

    def test_the_checks_leave_the_rng_as_it_was(self):
        """The action-shape check draws one action, with the RNG state restored: PGLoss itself
        samples nothing, so a call leaves the generator where it was (no later draw moves)."""
        loss = self._create_loss("optimal")
        td = self._create_seq_mock_data()
        torch.manual_seed(7)
        before = torch.get_rng_state()
        loss(td)
        assert torch.equal(torch.get_rng_state(), before)


class TestQVACLossInputs(_LossInputsBase):
    @pytest.fixture
    def variant(self):
        return "default"

    def _create_loss(self, variant):
        q = self._create_mock_value(in_features=self.obs_dim + self.action_dim, in_keys=("observation", "action"),
                                    out_key="state_action_value")
        return QVACLoss(self._create_mock_actor(), q, self._create_mock_value())

    @staticmethod
    def _bootstraps(variant) -> bool:
        return True

    def test_the_minibatch_losses_check_their_transitions(self):
        loss = self._create_loss("default")
        flat = loss.transitions(self._create_seq_mock_data())
        loss.minibatch_critic_loss(flat)
        bad = flat.clone()
        bad["next", "reward"][3] = float("nan")
        with pytest.raises(ValueError, match=r"QVACLoss: non-finite reward 'next.reward' at batch index \(3,\)"):
            loss.minibatch_critic_loss(bad)
        with pytest.raises(ValueError, match="non-finite reward"):
            loss.add_advantage(bad)
        del bad["next", "terminated"]
        with pytest.raises(KeyError, match=r"no 'next.terminated'"):
            loss.minibatch_critic_loss(bad)
