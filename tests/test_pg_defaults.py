"""PG's defaults that keep it learning on the suite's tasks (issue #20, item 2): one set, in core.

PGConfig's learning rate and the Gaussian's initial log std reach SB3 PG (its signature and its
policy's ``log_std_init``) and TorchRL (``PGTrainer.from_env``'s learning rate, the suite's actor
scale); a user's ``policy_kwargs`` wins and survives save/load; the saturation probe of
``python -m benchmarks.pg_saturation`` counts what it says.
"""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest
import torch

from benchmarks import pg_saturation
from pg_ext.core.configs import PG_DEFAULTS, PGConfig
from pg_ext.sb3 import PG
from pg_ext.torchrl import PGTrainer


def test_sb3_pg_gaussian_starts_at_the_configs_log_std_and_a_users_value_wins(tmp_path):
    model = PG("MlpPolicy", "classic/Pendulum-v1", seed=0)
    assert model.learning_rate == PG_DEFAULTS.learning_rate
    torch.testing.assert_close(model.policy.log_std.detach(), torch.full((1,), PG_DEFAULTS.log_std_init))
    mine = PG("MlpPolicy", "classic/Pendulum-v1", seed=0, policy_kwargs={"log_std_init": 0.5, "net_arch": [8]})
    torch.testing.assert_close(mine.policy.log_std.detach(), torch.full((1,), 0.5))
    mine.save(tmp_path / "pg")
    loaded = PG.load(tmp_path / "pg")
    assert loaded.policy_kwargs == {"log_std_init": 0.5, "net_arch": [8]}
    torch.testing.assert_close(loaded.policy.log_std.detach(), torch.full((1,), 0.5))


def test_torchrl_pg_trainer_takes_the_same_learning_rate():
    default = inspect.signature(PGTrainer.from_env).parameters["learning_rate"].default
    assert default == PG_DEFAULTS.learning_rate == inspect.signature(PG.__init__).parameters["learning_rate"].default


def test_the_suites_torchrl_pg_actor_starts_at_the_configs_std():
    from benchmarks.algorithms import _torchrl_actor_critic
    from pg_ext.envs import make_torchrl_env

    env = make_torchrl_env("classic/Pendulum-v1", seed=0)
    actor, _ = _torchrl_actor_critic(env, [4], math.exp(PG_DEFAULTS.log_std_init))
    module = actor.module[0].module  # the MLP and its NormalParamExtractor
    _, scale = module[1](torch.zeros(1, 2))
    torch.testing.assert_close(scale, torch.full((1, 1), math.exp(PG_DEFAULTS.log_std_init)), rtol=1e-4, atol=1e-6)
    env.close()


@pytest.mark.parametrize("bad, message", [(float("nan"), "PG: log_std_init must be finite; got nan"),
                                          ("low", "PG: log_std_init must be a real number; got 'low'")])
def test_a_bad_log_std_init_is_refused_by_name(bad, message):
    with pytest.raises(ValueError, match=message):
        PGConfig(log_std_init=bad)


def test_saturated_share_counts_the_components_beyond_the_bounds():
    means = np.array([[0.0, 1.5], [-1.0, -2.0], [0.99, 1.0]])
    assert pg_saturation.saturated_share(means, -np.ones(2), np.ones(2)) == pytest.approx(2 / 6)


def test_the_probe_trains_reports_and_refuses_a_row_it_cannot_probe(tmp_path, capsys):
    records = pg_saturation.main(["--algos", "sb3/PG-mean", "--tasks", "classic/Pendulum-v1", "--seeds", "0",
                                  "--steps", "800", "--episodes", "1", "--workers", "1", "--out-dir", str(tmp_path)])
    (record,) = records
    assert record["steps"] >= 800 and 0.0 <= record["saturated"] <= 1.0 and math.isfinite(record["final_return"])
    assert f"| sb3/PG-mean | classic/Pendulum-v1 | {PG_DEFAULTS.learning_rate:g} | {PG_DEFAULTS.log_std_init:g} | 1 |" \
        in capsys.readouterr().out
    assert (tmp_path / "pg_saturation.json").exists()
    with pytest.raises(SystemExit):
        pg_saturation.main(["--algos", "sb3/PPO", "--out-dir", str(tmp_path)])
    assert "is not an SB3 PG row" in capsys.readouterr().err


def test_the_table_goes_into_a_readme_between_its_markers_and_nowhere_else(tmp_path):
    (tmp_path / "pg_saturation.md").write_text("| row |\n|---|\n| sb3/PG-mean |\n")
    readme = tmp_path / "README.md"
    readme.write_text(f"before\n{pg_saturation.README_START}\nold\n{pg_saturation.README_END}\nafter\n")
    assert pg_saturation.main(["--readme", str(readme), "--out-dir", str(tmp_path)]) == []
    text = readme.read_text()
    assert "| sb3/PG-mean |" in text and "old" not in text
    assert text.startswith("before\n") and text.endswith(f"{pg_saturation.README_END}\nafter\n")
    readme.write_text("no markers\n")
    with pytest.raises(ValueError, match="has no results markers"):
        pg_saturation.main(["--readme", str(readme), "--out-dir", str(tmp_path)])
