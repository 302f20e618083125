"""The benchmark harness: records written as runs finish, resume, report and plots."""

import json

import numpy as np
import pytest
from helpers_benchmarks import assert_main_refuses

from benchmarks.algorithms import EvalSchedule, get_runner
from benchmarks.config import hyperparameters
from benchmarks.report import build_report, normalised_scores, steps_to_threshold
from benchmarks.runner import RunSpec, load_records, run_suite


def _specs(budget=400):
    schedule = EvalSchedule(every=200, episodes=1, final_episodes=1)
    return [RunSpec(algo, "classic/Pendulum-v1", seed, budget, schedule)
            for algo in ("random", "sb3/A2C") for seed in (0, 1)]


def test_suite_writes_each_run_resumes_and_reports(tmp_path):
    records = run_suite(_specs(), tmp_path, workers=1, progress=False)
    assert [r["status"] for r in records] == ["ok"] * 4
    a2c = [r for r in records if r["algorithm"] == "sb3/A2C"]
    for rec in a2c:
        assert rec["timesteps"] >= 400 and rec["curve"][0][0] == 0 and rec["curve"][-1][0] == rec["timesteps"]
        assert rec["versions"]["stable-baselines3"].startswith("2.")
        assert rec["steps_per_second"] > 0 and rec["config"]["n_envs"] == 8  # the zoo's Pendulum A2C setting
    # a second call finds every run done and adds nothing
    lines_before = (tmp_path / "runs.jsonl").read_text().count("\n")
    run_suite(_specs(), tmp_path, workers=1, progress=False)
    assert (tmp_path / "runs.jsonl").read_text().count("\n") == lines_before
    text = build_report(tmp_path)
    assert "### classic/Pendulum-v1" in text and "| sb3/A2C | 2 |" in text and "| random | 2 |" in text
    assert (tmp_path / "plots" / "classic_Pendulum-v1.png").stat().st_size > 1000
    assert (tmp_path / "report.md").exists()


def test_a_torn_last_line_is_skipped_and_errors_are_recorded(tmp_path):
    path = tmp_path / "runs.jsonl"
    path.write_text(json.dumps({"key": "a", "status": "ok"}) + "\n" + '{"key": "b", "sta')
    assert [r["key"] for r in load_records(path)] == ["a"]
    # a run that fails is recorded with its error, and the suite goes on
    bad = RunSpec("torchrl/A2C", "classic/CartPole-v1", 0, 10, EvalSchedule(every=5))
    records = run_suite([bad], tmp_path / "other", workers=1, progress=False)
    assert records[0]["status"] == "error" and "continuous action space" in records[0]["error"]
    with pytest.raises(ValueError, match=r"unknown algorithm 'sb3/NoSuch'; known: .*sb3/PPO"):
        get_runner("sb3/NoSuch")


def test_steps_to_threshold_and_normalised_scores():
    assert steps_to_threshold([[0, -5.0], [100, 2.0], [200, 9.0]], 1.0) == 100
    assert steps_to_threshold([[0, -5.0]], 1.0) is None and steps_to_threshold([[0, 1.0]], None) is None
    rec = lambda algo, seed, ret: {"algorithm": algo, "seed": seed, "final_return": ret}  # noqa: E731
    grouped = {"t": {"random": [rec("random", 0, 0.0), rec("random", 1, 0.0)],
                     "a": [rec("a", 0, 10.0), rec("a", 1, 20.0)],
                     "b": [rec("b", 0, 5.0), rec("b", 1, 5.0)]}}
    scores = normalised_scores(grouped)
    np.testing.assert_allclose(scores["a"][:, 0], [10 / 15, 20 / 15])
    np.testing.assert_allclose(scores["b"][:, 0], [5 / 15, 5 / 15])


def _record(algo, seed, at_200k, final, budget=200_000):
    return {"algorithm": algo, "seed": seed, "budget": budget, "final_return": final,
            "curve": [[0, 0.0], [200_000, at_200k], [budget, final]]}


def test_the_head_to_head_table_sets_each_chapter_method_beside_its_rival_and_counts_the_tasks():
    from benchmarks.report import head_to_head_table

    grouped = {
        "dmc/cheetah-run": {  # the optimal baseline ahead on every seed
            "sb3/PG-optimal": [_record("sb3/PG-optimal", s, 0.0, 10.0 + s) for s in range(3)],
            "sb3/PG-mean": [_record("sb3/PG-mean", s, 0.0, 1.0 + s) for s in range(3)],
        },
        "mujoco/Hopper-v5": {  # behind on every seed
            "sb3/PG-optimal": [_record("sb3/PG-optimal", s, 0.0, 1.0 + s) for s in range(3)],
            "sb3/PG-mean": [_record("sb3/PG-mean", s, 0.0, 10.0 + s) for s in range(3)],
        },
        "mujoco/Swimmer-v5": {  # at another budget than its rival: not compared
            "sb3/PG-optimal": [_record("sb3/PG-optimal", 0, 0.0, 5.0, 400_000)],
            "sb3/PG-mean": [_record("sb3/PG-mean", 0, 0.0, 1.0)],
            "sb3/QVAC": [_record("sb3/QVAC", 0, 0.0, 5.0)],  # no A2C on the task: no row
        },
    }
    lines = head_to_head_table(grouped).splitlines()
    assert [line for line in lines if line.startswith("| sb3")] == [
        "| sb3/PG-optimal | sb3/PG-mean | dmc/cheetah-run | 11.0, 11.0 [10.0, 12.0] (3) | 2.0, 2.0 [1.0, 3.0] (3) | "
        "1.00 [1.00, 1.00] |",
        "| sb3/PG-optimal | sb3/PG-mean | mujoco/Hopper-v5 | 2.0, 2.0 [1.0, 3.0] (3) | 11.0, 11.0 [10.0, 12.0] (3) | "
        "0.00 [0.00, 0.00] |",
    ]
    assert lines[-1] == "sb3/PG-optimal >= sb3/PG-mean (mean final return) on 1 of 2 tasks."
    assert head_to_head_table({"mujoco/Swimmer-v5": grouped["mujoco/Swimmer-v5"]}) == ""


def test_ours_against_the_built_ins_compares_at_equal_steps_and_names_the_verdict():
    from benchmarks.report import comparison_table

    grouped = {
        "mujoco/Swimmer-v5": {  # ours ahead: CIs apart
            "sb3/PPO": [_record("sb3/PPO", s, 100.0 + s, 100.0 + s) for s in range(3)],
            "sb3/CEM": [_record("sb3/CEM", s, 300.0 + s, 350.0 + s, 2_000_000) for s in range(3)],
            "sb3/PG-none": [_record("sb3/PG-none", 0, 900.0, 900.0)],  # one seed: passed over for the 3-seed rows
        },
        "mujoco/Hopper-v5": {  # built-in ahead at 200k, ours better at its own budget
            "sb3/PPO": [_record("sb3/PPO", s, 1000.0 + s, 1000.0 + s) for s in range(3)],
            "sb3/LSRS": [_record("sb3/LSRS", s, 300.0 + s, 2800.0 + s, 2_000_000) for s in range(3)],
        },
        "dmc/cheetah-run": {"torchrl/A2C": [_record("torchrl/A2C", 0, 50.0, 50.0)],
                            "torchrl/PG": [_record("torchrl/PG", 0, 60.0, 60.0)]},
        "classic/Pendulum-v1": {"sb3/PPO": [_record("sb3/PPO", 0, -200.0, -200.0)]},  # no ours: no row
    }
    rows = {line.split(" | ")[0][2:]: line for line in comparison_table(grouped).splitlines() if line.startswith("| ")}
    assert "| sb3/PPO 101.0 [100.0, 102.0] (3) | sb3/CEM 301.0 [300.0, 302.0] (3) | ours ahead |" in rows[
        "mujoco/Swimmer-v5"]
    assert "sb3/CEM 351.0 [350.0, 352.0] (3) at 2,000,000" in rows["mujoco/Swimmer-v5"]
    assert "| ours ahead | 1.00 [1.00, 1.00] |" in rows["mujoco/Swimmer-v5"]
    assert "| built-in ahead | 0.00 [0.00, 0.00] | sb3/LSRS 2801.0 [2800.0, 2802.0] (3) at 2,000,000 |" in rows[
        "mujoco/Hopper-v5"]
    assert "| one seed: no interval | n/a |" in rows["dmc/cheetah-run"]
    assert "classic/Pendulum-v1" not in rows


def test_a_task_separates_only_when_the_leaders_interval_clears_random_and_the_last():
    from benchmarks.report import separation, separation_table

    floor = [_record("random", s, -1.0 + s, -1.0 + s) for s in range(3)]
    clear = {"random": floor, "sb3/CEM": [_record("sb3/CEM", s, 0.0, 300.0 + s) for s in range(3)],
             "sb3/QVAC": [_record("sb3/QVAC", s, 0.0, 280.0 + 20 * s) for s in range(3)],
             "sb3/A2C": [_record("sb3/A2C", s, 0.0, 20.0 + 10 * s) for s in range(3)],
             "sb3/PPO": [_record("sb3/PPO", 0, 0.0, 900.0)]}  # one seed: no interval, not ranked
    found = separation(clear)
    assert found["leader"][0] == "sb3/CEM" and found["last"][0] == "sb3/A2C" and found["separated"]
    assert found["leader"][1] == (301.0, 300.0, 302.0)
    assert found["runner-up"][0] == "sb3/QVAC" and not found["clear of the runner-up"]  # 300 < QVAC's 320
    # a leader whose interval reaches into the last's does not separate
    overlapping = {**clear, "sb3/A2C": [_record("sb3/A2C", s, 0.0, 250.0 + 30 * s) for s in range(3)]}
    assert not separation(overlapping)["separated"]
    assert separation({"sb3/CEM": clear["sb3/CEM"], "sb3/A2C": clear["sb3/A2C"]}) is None  # no floor
    assert separation({"random": floor, "sb3/CEM": clear["sb3/CEM"]}) is None  # nothing to rank it against
    # random rows at several budgets (a reused folder) are pooled into one floor
    pooled = {**clear, "random (budget 5)": [_record("random", s, 0.0, 299.5 + s, 5) for s in range(3)]}
    assert separation(pooled)["random"][1][2] > 299.0 and not separation(pooled)["separated"]
    table = separation_table({"mujoco/Swimmer-v5": clear, "mujoco/Hopper-v5": overlapping})
    assert "| mujoco/Swimmer-v5 | sb3/CEM 301.0 [300.0, 302.0] | random 0.0 [-1.0, 1.0] | sb3/A2C" in table
    assert table.count("| yes | sb3/QVAC") == 1 and table.count("| no | sb3/QVAC") == 1


def test_probability_of_improvement_is_the_share_of_seed_pairs_ours_wins():
    """rliable's P(X > Y): over all (ours, theirs) pairs of seeds, wins plus half the ties."""
    from benchmarks.report import probability_of_improvement

    # 3 > 1, 2 (not 3.5); 4 and 5 beat all three: 8 of 9 pairs
    p, lo, hi = probability_of_improvement([3.0, 4.0, 5.0], [1.0, 2.0, 3.5])
    assert p == pytest.approx(8 / 9) and 0.0 <= lo <= p <= hi <= 1.0
    assert probability_of_improvement([1.0, 2.0], [1.0, 2.0])[0] == pytest.approx(0.5)  # 1 win, 1 loss, 2 ties
    assert probability_of_improvement([10.0, 11.0], [1.0, 2.0, 3.0]) == (1.0, 1.0, 1.0)
    assert probability_of_improvement([3.0, 4.0, 5.0], [1.0, 2.0, 3.5]) == (p, lo, hi)  # the same bootstrap


def _timed(algo, seed, curve, train_seconds, timesteps):
    return {"algorithm": algo, "seed": seed, "budget": timesteps, "final_return": curve[-1][1], "curve": curve,
            "train_seconds": train_seconds, "timesteps": timesteps}


def test_at_equal_learning_time_each_run_is_read_at_its_own_rate():
    """A fast method that is behind at equal steps can be ahead at equal seconds. The task is read at
    the shortest built-in run's seconds (PPO: 100 s for 200k steps); ours (200 s for 2M) at 1M steps
    there; a run of ours that ended sooner (PG, 5 s) is read at its end, and marked so."""
    from benchmarks.report import equal_seconds, return_at_seconds, wall_clock_table

    slow = [_timed("sb3/PPO", s, [[0, 0.0], [40_000, 10.0 + s], [200_000, 300.0 + s]], 100.0 + s, 200_000)
            for s in range(3)]
    fast = [_timed("sb3/LSRS", s, [[0, 0.0], [1_000_000, 500.0 + s], [2_000_000, 800.0 + s]], 200.0, 2_000_000)
            for s in range(3)]
    short = [_timed("sb3/PG-mean", s, [[0, 0.0], [50_000, 50.0 + s]], 5.0, 50_000) for s in range(3)]
    assert return_at_seconds(slow[0], 20.0) == 10.0 and return_at_seconds(fast[0], 100.0) == 500.0
    assert return_at_seconds(short[0], 100.0) == 50.0  # past its end: its last evaluation
    by_algo = {"sb3/PPO": slow, "sb3/LSRS": fast, "sb3/PG-mean": short}
    assert equal_seconds(by_algo) == 100.0  # the built-ins' shortest run; PG's 5 s do not set it
    table = wall_clock_table({"mujoco/Hopper-v5": by_algo})
    assert ("| mujoco/Hopper-v5 | 100.0 | sb3/PPO 301.0 [300.0, 302.0] (3) | sb3/LSRS 501.0 [500.0, 502.0] (3) | "
            "ours ahead | 1.00 [1.00, 1.00] |") in table
    # ours ended before the built-in's time: read at its end and marked so; some of its seeds: counted
    table = wall_clock_table({"mujoco/Hopper-v5": {"sb3/PPO": slow, "sb3/PG-mean": short}})
    assert "| sb3/PG-mean 51.0 [50.0, 52.0] (3; ended by 5.0 s) | built-in ahead |" in table
    partly = [short[0], *({**r, "train_seconds": 500.0} for r in short[1:])]
    table = wall_clock_table({"mujoco/Hopper-v5": {"sb3/PPO": slow, "sb3/PG-mean": partly}})
    assert "(3; 1 of 3 ended by 5.0 s)" in table
    # records without learning seconds (old ones) leave the table out rather than guess
    untimed = [{**r, "train_seconds": None} for r in slow]
    assert wall_clock_table({"mujoco/Hopper-v5": {"sb3/PPO": untimed, "sb3/LSRS": fast}}) == ""


def test_every_suite_algorithm_has_a_look_of_its_own():
    """Colour by method, line style by framework: no two of the full suite's curves look alike."""
    from benchmarks.report import curve_style
    from benchmarks.suites import SUITES

    algorithms = SUITES["full"].algorithms
    looks = {(str(curve_style(a)["color"]), curve_style(a)["linestyle"]) for a in algorithms}
    assert len(looks) == len(algorithms)
    assert curve_style("sb3/QVAC")["color"] == curve_style("torchrl/QVAC")["color"]
    assert curve_style("sb3/QVAC")["linestyle"] != curve_style("torchrl/QVAC")["linestyle"]


def test_bootstrap_intervals_are_reproducible_and_leave_numpys_generator_alone():
    from benchmarks.report import _iqm_with_ci

    scores = np.array([[3897.7], [4493.4], [2402.0], [4100.0], [2582.0]])
    np.random.seed(123)
    expected_next = np.random.random()
    np.random.seed(123)
    first = _iqm_with_ci(scores)
    assert np.random.random() == expected_next  # the caller's stream goes on as if nothing was drawn
    assert _iqm_with_ci(scores) == first


def test_batched_evaluation_returns_the_first_episode_of_each_seeded_sub_env():
    """Hopper's episodes end early and at different steps: each sub-env's first episode, and only
    it, is counted, as sequential rollouts reset with the same seeds count them."""
    import torch
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from benchmarks.algorithms import BatchedEvaluation, _torchrl_actor_critic
    from pg_ext.envs import make_torchrl_env

    env = make_torchrl_env("mujoco/Hopper-v5")
    torch.manual_seed(0)
    actor, _ = _torchrl_actor_critic(env, [16])
    evaluation = BatchedEvaluation("mujoco/Hopper-v5", 500)
    mean, std = evaluation(actor, 4)
    sequential, lengths = [], []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in range(4):
            rollout = env.rollout(10_000, actor, break_when_any_done=True, auto_reset=False,
                                  tensordict=env.reset(seed=500 + i))
            sequential.append(float(rollout["next", "reward"].sum()))
            lengths.append(rollout.shape[0])
    evaluation.close()
    assert max(lengths) < 1000 and len(set(lengths)) > 1  # early, unequal terminations: the case being tested
    assert mean == pytest.approx(np.mean(sequential), rel=1e-5)
    assert std == pytest.approx(np.std(sequential), rel=1e-4)


def test_hyperparameters_merge_defaults_with_task_values():
    hp = hyperparameters("sb3/PPO", "mujoco/HalfCheetah-v5")
    assert hp["policy"] == "MlpPolicy" and hp["normalize"] is True and hp["n_steps"] == 512
    assert hyperparameters("sb3/PPO", "lqr/dean") == {"policy": "MlpPolicy", "n_envs": 1, "normalize": False}
    assert hyperparameters("sb3/PG-mean", "lqr/dean")["policy"] == "MlpPolicy"


# ---- the built-ins at their reference's settings, read from the installed rl_zoo3 (issue #21, item 1)

def _zoo_yml(name: str) -> dict:
    from importlib.resources import files

    import yaml

    return yaml.safe_load(files("rl_zoo3").joinpath(f"hyperparams/{name}.yml").read_text())


def test_sb3_ppo_and_a2c_take_the_zoos_settings_where_it_has_the_task():
    from benchmarks.config import settings_source

    swimmer = hyperparameters("sb3/PPO", "mujoco/Swimmer-v5")
    assert {k: swimmer[k] for k in ("n_envs", "n_steps", "batch_size", "learning_rate", "gae_lambda", "gamma")} == {
        "n_envs": 4, "n_steps": 1024, "batch_size": 256, "learning_rate": 6e-4, "gae_lambda": 0.98, "gamma": 0.9999}
    assert swimmer["normalize"] is True and swimmer["normalize_gamma"] == 0.9999  # the zoo's VecNormalize(gamma=)
    zoo = _zoo_yml("ppo")["Swimmer-v4"]
    assert {k: v for k, v in swimmer.items() if k not in ("normalize_gamma",)} == {
        k: v for k, v in zoo.items() if k != "n_timesteps"}
    assert settings_source("sb3/PPO", "mujoco/Swimmer-v5").endswith(
        "hyperparams/ppo.yml: Swimmer-v4 (for mujoco/Swimmer-v5)")
    pendulum = hyperparameters("sb3/A2C", "classic/Pendulum-v1")
    assert pendulum["gamma"] == 0.9 and pendulum["learning_rate"] == "lin_7e-4"  # not the hand copy's 0.99, 7e-4
    assert pendulum["policy_kwargs"] == {"log_std_init": -2, "ortho_init": False}
    cheetah = hyperparameters("sb3/PPO", "mujoco/HalfCheetah-v5")["policy_kwargs"]
    assert cheetah["activation_fn"] == "relu" and cheetah["net_arch"] == {"pi": [256, 256], "vf": [256, 256]}
    # no zoo entry: the file's own, and the source says so
    assert hyperparameters("sb3/A2C", "dmc/cheetah-run") == {"policy": "MlpPolicy", "n_envs": 1, "normalize": True}
    assert settings_source("sb3/A2C", "dmc/cheetah-run") == (
        "benchmarks/hyperparams/sb3_a2c.yaml tasks: dmc/cheetah-run (rl_zoo3's a2c.yml has no entry for "
        "dmc/cheetah-run)")
    assert settings_source("sb3/LSRS", "mujoco/Hopper-v5") == "benchmarks/hyperparams/sb3_lsrs.yaml tasks: mujoco/Hopper-v5"


def test_the_zoos_syntax_becomes_plain_data_and_what_the_runner_cannot_build_is_refused():
    from benchmarks.zoo_settings import parse_zoo_value, schedule_of, with_schedules

    assert parse_zoo_value("dict(log_std_init=-2, activation_fn=nn.ReLU, net_arch=dict(pi=[64], vf=[64]))", "x") == {
        "log_std_init": -2, "activation_fn": "relu", "net_arch": {"pi": [64], "vf": [64]}}
    with pytest.raises(ValueError, match=r"x: cannot read \"os\.system\('ls'\)\" \(literals"):
        parse_zoo_value("os.system('ls')", "x")  # parsed, never evaluated
    linear = schedule_of("lin_0.5")
    assert (linear(1.0), linear(0.5), linear(0.0)) == (0.5, 0.25, 0.0)  # x times the progress remaining
    kept = with_schedules({"learning_rate": "lin_1e-3", "policy": "MlpPolicy", "gamma": 0.9})
    assert callable(kept["learning_rate"]) and kept["policy"] == "MlpPolicy" and kept["gamma"] == 0.9


def test_a_hand_copy_of_a_zoo_entry_and_unbuildable_zoo_keys_are_refused(tmp_path, monkeypatch):
    import benchmarks.config as config
    import benchmarks.zoo_settings as zoo_settings

    (tmp_path / "sb3_ppo.yaml").write_text("zoo: ppo\ndefault: {policy: MlpPolicy}\n"
                                            "tasks:\n  mujoco/Swimmer-v5: {gamma: 0.99}\n")
    monkeypatch.setattr(config, "HYPERPARAMS_DIR", tmp_path)
    with pytest.raises(ValueError, match=r"sb3_ppo\.yaml has an entry for mujoco/Swimmer-v5, which rl_zoo3's "
                                         r"ppo\.yml has too"):
        config.hyperparameters("sb3/PPO", "mujoco/Swimmer-v5")
    monkeypatch.setattr(zoo_settings, "zoo_entry", lambda algo, task: ({"frame_stack": 4, "gamma": 0.9}, "X-v4"))
    with pytest.raises(ValueError, match="X-v4 sets frame_stack, which the benchmark runner does not build"):
        zoo_settings.zoo_settings("ppo", "mujoco/X-v5")


def test_every_run_record_names_its_settings_source():
    from benchmarks.runner import execute

    record = execute(RunSpec("sb3/PPO", "classic/Pendulum-v1", 0, 64, EvalSchedule(every=64, episodes=1,
                                                                                  final_episodes=1)))
    assert record["status"] == "ok", record.get("error")
    assert record["settings_source"].endswith("hyperparams/ppo.yml: Pendulum-v1 (for classic/Pendulum-v1)")
    assert record["config"]["use_sde"] is True and record["config"]["n_envs"] == 4


def test_the_main_job_starts_from_the_root_of_a_clone():
    """``python -m benchmarks`` from the repository root, as the README runs it (here: --list)."""
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    done = subprocess.run([sys.executable, "-m", "benchmarks", "--list"], cwd=root, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "sb3/LSRS" in done.stdout and "torchrl/QVAC" in done.stdout and "suite quick: 36 runs" in done.stdout


def test_full_suite_budgets_and_run_overrides():
    from benchmarks.suites import FULL

    assert FULL.budget("sb3/PPO", "dmc/cheetah-run") == 200_000
    assert FULL.budget("sb3/CEM", "mujoco/Hopper-v5") == 2_000_000
    assert FULL.budget("sb3/LSRS", "mujoco/HalfCheetah-v5") == 3_000_000  # the #4 target run
    assert FULL.budget("torchrl/LSRS", "mujoco/HalfCheetah-v5") == 500_000
    keys = {s.key for s in FULL.specs()}
    assert "sb3/LSRS|mujoco/HalfCheetah-v5|0|3000000" in keys  # the committed records are reused


def test_every_run_is_evaluated_at_or_before_its_tasks_base_budget():
    """The equal-steps column reads each run at the task's base budget: a run with more steps has an
    evaluation there (not only its untrained start), and the quick suite keeps its runs count."""
    from benchmarks.suites import FULL, QUICK

    for suite in (QUICK, FULL):
        for spec in suite.specs():
            base = suite.budgets.get(spec.task, suite.budgets.get("*"))
            assert spec.schedule.every <= min(base, spec.budget), spec.key
    assert len(QUICK.specs()) == 36 and QUICK.budget("sb3/CEM", "mujoco/Swimmer-v5") == 160_000
    assert {s.schedule.every for s in QUICK.specs() if s.algorithm == "sb3/CEM"} == {40_000, 20_000}


def test_numpy_ars_reference_matches_its_statistics_conventions():
    """The standalone ARS V2-t: RunningStat follows the authors' filter (sample variance,
    |mean| at n = 1), merging equals pushing, and a short run counts every training step."""
    from benchmarks.ars_reference import RunningStat, train

    rng = np.random.default_rng(0)
    xs = rng.normal(size=(50, 3))
    one, a, b = RunningStat(3), RunningStat(3), RunningStat(3)
    for i, x in enumerate(xs):
        one.push(x)
        (a if i < 20 else b).push(x)
    a.merge(b)
    np.testing.assert_allclose(one.mean, xs.mean(0))
    np.testing.assert_allclose(one.std(), xs.std(0, ddof=1) + 1e-8)
    np.testing.assert_allclose(a.mean, one.mean)
    np.testing.assert_allclose(a.std(), one.std())
    first = RunningStat(3)
    np.testing.assert_array_equal(first.std(), np.ones(3))  # nothing seen: the identity
    first.push(xs[0])
    np.testing.assert_allclose(first.std(), np.abs(xs[0]) + 1e-8)
    row = train("Pendulum-v1", 0, 800, directions=2, top=1, step_size=0.02, noise=0.03, stats="frozen",
                eval_every=800, eval_episodes=1)
    assert [s for s, _ in row["curve"]] == [0, 800]  # 4 candidates x 200 steps = 800 training steps


def test_return_at_equal_steps_takes_the_last_evaluation_before():
    from benchmarks.report import return_at

    curve = [[0, -5.0], [150_000, 10.0], [300_000, 20.0], [200_192, 30.0]]
    assert return_at([[0, -5.0], [150_000, 10.0], [300_000, 20.0]], 200_000) == 10.0
    assert return_at([*curve[:2], [200192, 30.0]], 200_000) == 30.0  # a small overshoot counts as the budget
    assert return_at([[0, -5.0]], 200_000) == -5.0


def test_dry_run_counts_the_runs_still_to_go(tmp_path):
    from benchmarks.__main__ import pending_table

    specs = _specs()
    (tmp_path / "runs.jsonl").write_text(json.dumps({"key": specs[0].key, "status": "ok"}) + "\n"
                                         + json.dumps({"key": specs[1].key, "status": "error"}) + "\n")
    text = pending_table(specs, tmp_path)
    assert text.startswith("3 of 4 runs to go")
    assert "| classic/Pendulum-v1 | random | 400 | 1 | ? |" in text
    assert "| classic/Pendulum-v1 | sb3/A2C | 400 | 2 | ? |" in text


def test_dry_run_estimates_hours_from_finished_records():
    from benchmarks.__main__ import estimated_seconds

    spec = RunSpec("sb3/A2C", "mujoco/Hopper-v5", 0, 200_000, EvalSchedule(every=20_000))
    rec = dict(status="ok", algorithm="sb3/A2C", task="mujoco/Swimmer-v5", budget=100_000, wall_seconds=50.0)
    assert estimated_seconds(spec, [rec]) == pytest.approx(100.0)  # the algorithm's seconds per step x budget
    same = dict(rec, task="mujoco/Hopper-v5", budget=200_000, wall_seconds=30.0)
    assert estimated_seconds(spec, [rec, same, dict(same, wall_seconds=50.0)]) == pytest.approx(40.0)
    assert estimated_seconds(spec, [dict(rec, algorithm="sb3/PPO")]) is None
    # wall_seconds is the whole run: its evaluations are in it, not added again
    assert estimated_seconds(spec, [dict(same, train_seconds=20.0, eval_seconds=10.0)]) == pytest.approx(30.0)


def test_qvac_advantage_diagnostic_uses_gymnasiums_pendulum_and_exact_q(monkeypatch):
    """benchmarks.qvac_advantage: its numpy dynamics are gymnasium's Pendulum-v1, and its
    Monte-Carlo q of a noise-free policy over two steps is r_0 + gamma r_1, with no error."""
    from benchmarks import qvac_advantage as qa

    qa.check_against_gymnasium()
    monkeypatch.setattr(qa, "POLICY_STD", 0.0)
    policy = qa.FixedPolicy(np.random.default_rng(0))
    theta, theta_dot = np.array([0.3, 2.0]), np.array([1.0, 7.9])
    actions = np.array([[0.5, -1.0], [2.5, 0.0]])
    th1, thd1, r0 = qa.pendulum_step(theta[:, None], theta_dot[:, None], actions)
    _, _, r1 = qa.pendulum_step(th1, thd1, policy.mean(th1, thd1))
    q, se = qa.true_q(policy, theta, theta_dot, actions, rollouts=3, horizon=2)
    np.testing.assert_allclose(q, r0 + qa.GAMMA * r1)
    np.testing.assert_allclose(se, 0.0, atol=1e-12)
    # the reward of the first step, by hand: torque clipped at 2
    np.testing.assert_allclose(r0[1, 0], -(2.0 ** 2 + 0.1 * 7.9 ** 2 + 0.001 * 2.0 ** 2))
    assert thd1[1, 0] == 8.0  # 7.9 + (15 sin(2) + 6) 0.05 > 8: the speed clip
    _v, v_se = qa.true_v(policy, theta, theta_dot, first_actions=4, rollouts=2)
    np.testing.assert_allclose(v_se, 0.0, atol=1e-12)


def test_merge_takes_new_ok_records_once_and_the_suite_then_skips_them(tmp_path):
    from benchmarks.merge import merge
    from benchmarks.runner import append_record

    def record(key, status="ok"):
        algo, task, seed, budget = key.split("|")
        return {"key": key, "algorithm": algo, "task": task, "seed": int(seed), "budget": int(budget), "status": status}

    into, a, b = tmp_path / "full", tmp_path / "a", tmp_path / "b"
    append_record(into / "runs.jsonl", record("random|lqr/dean|0|400"))
    append_record(a / "runs.jsonl", record("random|lqr/dean|0|400"))  # already there
    append_record(a / "runs.jsonl", record("random|lqr/dean|1|400"))
    append_record(b / "runs.jsonl", record("random|lqr/dean|1|400"))  # also in a: taken once
    append_record(b / "runs.jsonl", record("sb3/PPO|lqr/dean|0|400", status="error"))
    assert merge(into, [a, b]) == (1, 3)
    assert [r["key"] for r in load_records(into / "runs.jsonl")] == ["random|lqr/dean|0|400", "random|lqr/dean|1|400"]
    assert merge(into, [a, b]) == (0, 4)
    failed_here = tmp_path / "failed"
    append_record(failed_here / "runs.jsonl", record("random|lqr/dean|2|400", status="error"))
    append_record(a / "runs.jsonl", record("random|lqr/dean|2|400"))
    assert merge(failed_here, [a]) == (3, 0)  # the ok record replaces the failed one in the count
    with pytest.raises(FileNotFoundError, match="no run records"):
        merge(into, [tmp_path / "missing"])


def test_merge_replace_moves_the_superseded_records_aside(tmp_path):
    from benchmarks.merge import SUPERSEDED, merge
    from benchmarks.runner import append_record

    def record(key, value, status="ok"):
        algo, task, seed, budget = key.split("|")
        return {"key": key, "algorithm": algo, "task": task, "seed": int(seed), "budget": int(budget),
                "status": status, "final_return": value}

    into, rerun = tmp_path / "full", tmp_path / "rerun"
    for seed in (0, 1):
        append_record(into / "runs.jsonl", record(f"sb3/PG-mean|lqr/dean|{seed}|400", -10.0 - seed))
    append_record(into / "runs.jsonl", record("random|lqr/dean|0|400", -50.0))
    append_record(rerun / "runs.jsonl", record("sb3/PG-mean|lqr/dean|1|400", -5.0))
    append_record(rerun / "runs.jsonl", record("sb3/PG-mean|lqr/dean|2|400", -6.0))  # a new seed
    append_record(rerun / "runs.jsonl", record("sb3/PG-mean|lqr/dean|0|400", -1.0, status="error"))
    assert merge(into, [rerun], replace=True) == (2, 1)
    kept = {r["key"]: r["final_return"] for r in load_records(into / "runs.jsonl")}
    assert kept == {"sb3/PG-mean|lqr/dean|0|400": -10.0, "random|lqr/dean|0|400": -50.0,
                    "sb3/PG-mean|lqr/dean|1|400": -5.0, "sb3/PG-mean|lqr/dean|2|400": -6.0}
    old = load_records(into / SUPERSEDED)  # the failed rerun of seed 0 supersedes nothing
    assert [(r["key"], r["final_return"]) for r in old] == [("sb3/PG-mean|lqr/dean|1|400", -11.0)]
    assert old[0]["superseded_at"]
    # without --replace the same merge takes nothing new
    assert merge(into, [rerun]) == (0, 3)


def test_qvac_advantage_diagnostic_names_bad_arguments(capsys):
    from benchmarks import qvac_advantage as qa

    with pytest.raises(SystemExit):
        qa.main(["--transitions", "400", "--states", "1000"])
    assert "--states must be between 1 and the 400 transitions collected; got 1000" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        qa.main(["--lam", "0.5", "1.5"])
    assert "--lam must be in [0, 1]; got [0.5, 1.5]" in capsys.readouterr().err


def test_the_report_leaves_the_readme_alone_without_records(tmp_path, capsys):
    from benchmarks.report import README_END, README_START, main

    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{README_START}\nthe tables\n{README_END}\n")
    with pytest.raises(SystemExit):
        main(["--results", str(tmp_path / "empty"), "--readme", str(readme)])
    assert f"--results: no run records in {tmp_path / 'empty' / 'runs.jsonl'}" in capsys.readouterr().err
    assert readme.read_text() == f"intro\n{README_START}\nthe tables\n{README_END}\n"


def test_the_report_writes_the_section_it_is_told_and_leaves_the_other(tmp_path):
    from benchmarks.report import README_SECTIONS, main

    (full_start, full_end), (quick_start, quick_end) = README_SECTIONS["results"], README_SECTIONS["quick"]
    readme = tmp_path / "README.md"
    readme.write_text(f"{full_start}\nfull tables\n{full_end}\n{quick_start}\nold quick\n{quick_end}\n")
    results = tmp_path / "quick"
    results.mkdir()
    records = [{**_record(algo, s, 0.0, value + s), "key": f"{algo}|t|{s}", "task": "classic/Pendulum-v1",
                "status": "ok", "timesteps": 200_000, "wall_seconds": 1.0}
               for algo, value in (("random", -1000.0), ("sb3/PPO", -200.0)) for s in range(2)]
    (results / "runs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    main(["--results", str(results), "--readme", str(readme), "--section", "quick", "--no-plots"])
    text = readme.read_text()
    assert f"{full_start}\nfull tables\n{full_end}" in text and "old quick" not in text
    assert f"--results {results} --section quick`" in text and "| sb3/PPO | 2 |" in text


@pytest.mark.parametrize("argv, message", [
    (["--seeds", "0"], "argument --seeds: expected an integer >= 1; got 0"),
    (["--workers", "-2"], "argument --workers: expected an integer >= 1; got -2"),
    (["--budget", "1e5"], "argument --budget: expected an integer >= 1; got '1e5'"),
    (["--algos", "sb3/PPO", "sb3/PPPO"], "--algos: unknown algorithm 'sb3/PPPO'; known: sb3/PPO"),
    (["--tasks", "dmc/cartpole"], "--tasks: unknown task id 'dmc/cartpole'; known task ids:"),
])
def test_the_main_job_names_bad_arguments_before_running_anything(argv, message, capsys, tmp_path):
    assert_main_refuses(argv, message, tmp_path, capsys)


@pytest.mark.parametrize("algorithm, budget", [("torchrl/PG", 1600), ("torchrl/QVAC", 1000)])
def test_torchrl_pg_qvac_runners_on_batched_pendulum(algorithm, budget):
    """The suite runs TorchRL's PG and QVAC on batched sub-envs (8 and 4): Pendulum's bounds (+-2, not
    the +-1 TanhNormal treats as trivial) must reach the actor as one sub-env's, or the loss
    fails to broadcast them against (batch, time, act_dim) samples."""
    outcome = get_runner(algorithm)(algorithm, "classic/Pendulum-v1", 0, budget,
                                    EvalSchedule(every=budget, episodes=1, final_episodes=1))
    assert outcome.config["n_envs"] > 1 and outcome.timesteps >= budget  # batched sub-envs
    assert np.isfinite(outcome.final_return)


@pytest.mark.parametrize(("task", "ars"), [
    # Mania et al. 2018, Table 9 (V2-t) and github.com/modestyachts/ARS code/ars.py: N, b, alpha, nu, shift
    ("mujoco/Walker2d-v5", (40, 30, 0.03, 0.025, 1.0)),
    ("mujoco/Humanoid-v5", (230, 230, 0.02, 0.0075, 5.0)),
])
def test_the_random_search_papers_settings_build_both_lsrs_faces(task, ars):
    """The hyperparameter files hold ARS's published Walker2d and Humanoid settings, in keywords the
    SB3 and the TorchRL LSRS take, and both faces read them into the same core config."""
    from pg_ext.sb3 import LSRS
    from pg_ext.torchrl.search import LSRS as TorchRLLSRS

    n, b, alpha, nu, shift = ars
    for algorithm in ("sb3/LSRS", "torchrl/LSRS"):
        hp = hyperparameters(algorithm, task)
        assert (hp["n_directions"], hp["n_top"], hp["step_size"], hp["noise_std"], hp["reward_offset"]) == \
            (n, b, alpha, nu, -shift)
        assert hp["normalize_observations"] is True  # V2: states normalised
    sb3 = {k: v for k, v in hyperparameters("sb3/LSRS", task).items() if k not in ("n_envs", "policy")}
    model = LSRS("LinearPolicy", None, _init_setup_model=False, **sb3)
    assert (model.n_directions, model.n_top, model.learning_rate, model.noise_std, model.reward_offset) == \
        (n, b, alpha, nu, -shift)
    import inspect

    from pg_ext.torchrl.search import SEARCH_OPTION_DEFAULTS

    torchrl_keywords = set(inspect.signature(TorchRLLSRS).parameters) | set(SEARCH_OPTION_DEFAULTS)
    assert set(hyperparameters("torchrl/LSRS", task)) - {"n_envs"} <= torchrl_keywords


def test_ray_scaling_splits_an_iteration_and_projects_with_its_model():
    """benchmarks.ray_scaling: rollout = mean actor time, waiting = max - mean, overhead = the evaluation's
    wall time beyond the slowest actor; the projection deals 2 x 230 whole episodes over the CPUs."""
    from benchmarks.ray_scaling import fit_overhead, mean_times, project, split_iteration

    t = split_iteration(eval_seconds=1.5, actor_seconds=[1.0, 1.2], update_seconds=0.1, timesteps=2000, episodes=4,
                        bytes_sent=10, bytes_received=20)
    assert (t.rollout, t.waiting, t.overhead, t.update) == pytest.approx((1.1, 0.1, 0.3, 0.1))
    assert t.total == pytest.approx(1.6) and t.actor_seconds == pytest.approx(2.2)
    warm = split_iteration(9.0, [5.0], 1.0, 2000, 4, 10, 20)
    assert mean_times([warm, t, t]).total == pytest.approx(1.6)  # the first (warm-up) left out
    assert mean_times([warm]).total == pytest.approx(10.0)
    one, two = (split_iteration(e, [1.0] * a, 0.0, 1, 1, 0, 0) for e, a in ((1.01, 1), (1.03, 2)))
    # overheads 0.01 s and 0.03 s: 0.02 s per actor, the fixed part (-0.01) clipped at 0
    assert fit_overhead({1: one, 2: two}) == pytest.approx((0.0, 0.02), abs=1e-9)
    assert fit_overhead({2: two}) == pytest.approx((0.0, 0.015))
    step = 1e-4  # seconds per env step
    p48 = project(48, step, update_seconds=0.02, overhead=(0.0, 0.001))
    # 460 episodes on 48 actors: 10 for the slowest, 460 / 48 on average, each 1000 steps x 1e-4 s
    assert p48.rollout == pytest.approx(460 / 48 * 0.1) and p48.rollout + p48.waiting == pytest.approx(1.0)
    assert p48.overhead == pytest.approx(0.048) and p48.timesteps == 460_000
    assert project(460, step, 0.0, (0.0, 0.0)).total == pytest.approx(0.1)  # one episode each: one episode's time


def test_records_say_how_they_were_made_and_the_report_says_it():
    from benchmarks.report import how_made
    from benchmarks.runner import execute, processor

    record = execute(RunSpec("random", "lqr/dean", 0, 400, EvalSchedule(every=200, episodes=1, final_episodes=1)),
                     parallel_runs=2)
    assert record["made_with"]["parallel_runs"] == 2 and record["made_with"]["load_average_at_start"] >= 0
    old = {"status": "ok"}  # a record from before the runner kept this
    line = how_made([record, record, old])
    assert line.startswith("How the records were made: 2 with 2 run(s) at once, 1-min load at start median ")
    assert line.endswith("; 1 made before the runner recorded it. CPU: " + processor() + " (2 records).")
    assert record["made_with"]["processor"] == processor() != ""
    earlier = {"status": "ok", "made_with": {"parallel_runs": 1, "load_average_at_start": 0.5}}  # before the CPU
    assert how_made([record, earlier]).endswith(f" CPU: {processor()} (1 record); not recorded in 1.")
    assert "CPU" not in how_made([earlier])


def test_torchrl_ppo_and_a2c_run_as_torchrls_own_mujoco_examples():
    """VecNorm and a clip on the observations, the examples' actor and critic, statistics frozen for evaluation."""
    import torch
    from tensordict.nn import AddStateIndependentNormalScale
    from torchrl.envs import ClipTransform, TransformedEnv, VecNormV2
    from torchrl.modules import TanhNormal

    from benchmarks.algorithms import _annealed, _torchrl_setup
    from pg_ext.envs import make_torchrl_env
    from benchmarks.config import settings_source

    hp, env, actor, critic, eval_transform = _torchrl_setup("torchrl/PPO", "mujoco/Hopper-v5", 0)
    kinds = [type(t) for t in env.transform]
    assert kinds[-2:] == [VecNormV2, ClipTransform]
    assert (hp["frames_per_batch"], hp["minibatch_size"], hp["num_epochs"], hp["critic_coeff"]) == (2048, 64, 10, 0.25)
    assert actor[-1].distribution_class is TanhNormal and actor[-1].distribution_kwargs["tanh_loc"] is False
    assert any(isinstance(m, AddStateIndependentNormalScale) for m in actor.modules())
    critic_weights = [m.weight for m in critic.modules() if isinstance(m, torch.nn.Linear)]
    # orthogonal with gain 0.01: the output layer's one row has norm 0.01
    assert torch.linalg.norm(critic_weights[-1]).item() == pytest.approx(0.01, rel=1e-4)
    env.rollout(20, actor)  # the running statistics move
    stats = env.transform[-2]
    loc = stats.to_observation_norm().loc.clone()
    frozen = eval_transform()
    assert frozen[0].frozen and not stats.frozen
    TransformedEnv(make_torchrl_env("mujoco/Hopper-v5", seed=1), frozen).rollout(30, actor)
    assert torch.equal(stats.to_observation_norm().loc, loc)  # the evaluation's copy leaves them alone
    assert torch.equal(frozen[0].to_observation_norm().loc, loc)
    env.rollout(5, actor)
    assert not torch.equal(stats.to_observation_norm().loc, loc)  # while training moves them on
    assert "sota-implementations/ppo" in settings_source("torchrl/PPO", "mujoco/Hopper-v5")
    # anneal_lr: linear to 0 over the updates
    optimizer = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=3e-4)
    scheduler = _annealed(optimizer, 4)
    lrs = []
    for _ in range(4):
        optimizer.step()
        scheduler.step()
        lrs.append(optimizer.param_groups[0]["lr"])
    assert lrs == pytest.approx([2.25e-4, 1.5e-4, 0.75e-4, 0.0])
    a2c = _torchrl_setup("torchrl/A2C", "mujoco/Hopper-v5", 0)[0]
    assert (a2c["frames_per_batch"], a2c["learning_rate"], a2c["observation_norm"]["decay"]) == (64, 3e-4, 0.9999)


def test_throughput_rounds_take_every_measurement_in_turn():
    """benchmarks.throughput measures its rows in rounds (row 1, row 2, ..., then again), so a drift in
    the machine's speed reaches every row alike; a row with nothing to measure (None) stays empty."""
    from benchmarks.throughput import interleaved_rates

    order = []
    measures = {"limit": lambda: order.append("limit") or 10.0 + len(order),
                "workers": lambda: order.append("workers") or 20.0 + len(order), "ray": lambda: None}
    rates = interleaved_rates(measures, rounds=3)
    assert order == ["limit", "workers"] * 3
    assert rates == {"limit": [11.0, 13.0, 15.0], "workers": [22.0, 24.0, 26.0], "ray": []}


def test_the_gradients_suite_table_goes_into_the_readme_from_its_json(tmp_path):
    """``python -m benchmarks.gradients --suite-readme``: one row per estimate, one column per cell, the
    ratio "n/a" where the reference had no signal; written between the README's markers, the rest kept."""
    from benchmarks import gradients

    def row(name, fraction, ratio):
        return {"estimator": name, "fraction": fraction, "fraction_ci": 0.001, "ratio": ratio,
                "ratio_ci": None if ratio is None else 0.05}

    cells = [{"task": "mujoco/Swimmer-v5", "train_steps": steps, "rows": [row("mean (batch)", 0.5, ratio),
                                                                         row("optimal (running)", 0.6, ratio)]}
             for steps, ratio in ((0, 1.0), (100_000, None))]
    (tmp_path / "gradients_suite.json").write_text(json.dumps(cells))
    readme = tmp_path / "README.md"
    readme.write_text(f"before\n{gradients.SUITE_README_START}\nold table\n{gradients.SUITE_README_END}\nafter\n")
    gradients.main(["--out-dir", str(tmp_path), "--suite-readme", str(readme)])
    text = readme.read_text()
    assert "old table" not in text and text.startswith("before\n") and text.endswith("after\n")
    assert "| baseline (estimate) | Swimmer-v5, 0 steps | Swimmer-v5, 100,000 steps |" in text
    assert "| optimal (running) | 0.6000 ± 0.0010 (1.00 ± 0.05) | 0.6000 ± 0.0010 (n/a) |" in text


def test_the_report_names_built_in_rows_whose_records_predate_their_settings_source():
    from benchmarks.report import unsourced_builtins

    sourced = {"algorithm": "sb3/PPO", "settings_source": "rl-baselines3-zoo ppo.yml: HalfCheetah-v4"}
    old = {"algorithm": "sb3/PPO"}
    ours = {"algorithm": "sb3/LSRS"}  # our rows read our YAML files; only the built-ins are checked
    note = unsourced_builtins({"sb3/PPO": [sourced, old, old], "torchrl/A2C": [{"algorithm": "torchrl/A2C"}],
                               "sb3/LSRS": [ours]})
    assert note.startswith("Settings: the records of sb3/PPO (2 of 3), torchrl/A2C (1 of 1) name no settings source")
    assert "sb3/LSRS" not in note
    assert unsourced_builtins({"sb3/PPO": [sourced], "sb3/LSRS": [ours]}) is None


def test_throughput_says_how_busy_the_worker_processes_were():
    """The workers' CPU seconds over n_workers x wall, and the least busy over the busiest, per population."""
    import os

    from benchmarks.throughput import population, process_cpu_seconds, worker_busy_shares
    from pg_ext.core.population import ProcessPoolEvaluator, make_linear_head
    from pg_ext.envs import make_gym_env

    if process_cpu_seconds(os.getpid()) is None:
        pytest.skip("no /proc here")
    probe = make_gym_env("classic/Pendulum-v1")
    head = make_linear_head(probe.observation_space, probe.action_space)
    pop = population(head, 32)
    with ProcessPoolEvaluator("classic/Pendulum-v1", head, n_workers=2, envs_per_worker=2) as evaluator:
        pids = evaluator.worker_pids
        assert len(set(pids)) == 2 and os.getpid() not in pids
        shares = worker_busy_shares(evaluator, pop, rounds=2)
    assert len(shares) == 2
    for busy, balance in shares:
        # CPU time is counted in clock ticks (10 ms), so a fully busy worker may read a little above 1
        assert 0 < busy <= 1.2 and 0 < balance <= 1
