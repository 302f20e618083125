"""PG's defaults that keep it learning on the suite's tasks (issue #20, item 2): one set, in core.

PGConfig's learning rate and the Gaussian's initial log std reach SB3 PG (its signature and its
policy's ``log_std_init``) and TorchRL (``PGTrainer.from_env``'s learning rate, the suite's actor
scale); a user's ``policy_kwargs`` wins and survives save/load; the saturation probe of
``python -m benchmarks.pg_saturation`` counts what it says.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from benchmarks import pg_saturation
from pg_ext.core.configs import PG_DEFAULTS, PGConfig
from pg_ext.sb3 import PG


def test_sb3_pg_gaussian_starts_at_the_configs_log_std_and_a_users_value_wins(tmp_path):
    model = PG("MlpPolicy", "classic/Pendulum-v1", seed=0)
    torch.testing.assert_close(model.policy.log_std.detach(), torch.full((1,), PG_DEFAULTS.log_std_init))
    assert model.policy_kwargs == {}  # the default is not written into what SB3 saves and load compares
    model.save(tmp_path / "default")
    torch.testing.assert_close(PG.load(tmp_path / "default").policy.log_std.detach(), model.policy.log_std.detach())
    mine = PG("MlpPolicy", "classic/Pendulum-v1", seed=0, policy_kwargs={"log_std_init": 0.5, "net_arch": [8]})
    torch.testing.assert_close(mine.policy.log_std.detach(), torch.full((1,), 0.5))
    mine.save(tmp_path / "pg")
    # SB3's load compares the policy_kwargs it is given with the saved ones (its test_save_load_env_cnn does so)
    loaded = PG.load(tmp_path / "pg", policy_kwargs={"log_std_init": 0.5, "net_arch": [8]})
    assert loaded.policy.log_std_init == 0.5 and loaded.policy_kwargs == {"log_std_init": 0.5, "net_arch": [8]}
    # a fresh build from the loaded model's arguments, not the restored weights, says where the std starts
    loaded._setup_model()
    torch.testing.assert_close(loaded.policy.log_std.detach(), torch.full((1,), 0.5))


def test_a_policy_that_does_not_take_log_std_init_is_built_without_it():
    from pg_ext.sb3 import MlpActorPolicy

    class FixedStd(MlpActorPolicy):
        def __init__(self, observation_space, action_space, lr_schedule, net_arch=None):
            super().__init__(observation_space, action_space, lr_schedule, net_arch=net_arch)

    model = PG(FixedStd, "classic/Pendulum-v1", seed=0)
    torch.testing.assert_close(model.policy.log_std.detach(), torch.zeros(1))
    assert "log_std_init" not in model._policy_arguments()
    discrete = PG("MlpPolicy", "classic/CartPole-v1", seed=0)  # a categorical has no std to start
    assert "log_std_init" not in discrete._policy_arguments()


def test_a_bad_log_std_init_in_policy_kwargs_is_refused_by_name():
    with pytest.raises(ValueError, match="PG: log_std_init must be finite; got nan"):
        PG("MlpPolicy", "classic/Pendulum-v1", policy_kwargs={"log_std_init": float("nan")})


def test_the_suites_torchrl_pg_rows_start_at_the_configs_std_and_a_rows_log_std_init_sets_it():
    from benchmarks.algorithms import EvalSchedule, check_variant, run_torchrl_pg_qvac

    schedule = EvalSchedule(every=1600, episodes=1, final_episodes=1)
    for algorithm, log_std in (("torchrl/PG", PG_DEFAULTS.log_std_init), ("torchrl/PG[log_std_init=0.0]", 0.0)):
        outcome = run_torchrl_pg_qvac(algorithm, "classic/Pendulum-v1", 0, 1600, schedule)
        assert outcome.config["initial_scale"] == pytest.approx(math.exp(log_std))
        assert outcome.config["learning_rate"] == PG_DEFAULTS.learning_rate
    check_variant("torchrl/PG[learning_rate=0.001]")  # from_env's keywords are a row's settings
    with pytest.raises(ValueError, match="has no setting 'log_std_int'; did you mean 'log_std_init'"):
        check_variant("torchrl/PG[log_std_int=0]")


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
    assert record["steps"] >= 800 and math.isfinite(record["final_return"])
    assert record["learning_rate"] == PG_DEFAULTS.learning_rate and record["log_std_init"] == PG_DEFAULTS.log_std_init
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
