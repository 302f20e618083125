"""``python -m benchmarks.time_to_threshold`` (issue #24): the protocol's records, the median, the caps, the anchors."""

from __future__ import annotations

import itertools
import json
import math

import pytest
import yaml

from benchmarks import time_to_threshold as ttt
from benchmarks.time_to_threshold import RunRecord

PENDULUM = "classic/Pendulum-v1"
# LSRS's Pendulum settings (8 directions, antithetic, one 200-step episode each): 3,200 steps a population
PENDULUM_POPULATION = 2 * 8 * 200


def _record(seed: int, reached: bool, learning_s: float, steps: int = 1_000_000, best: float = 2500.0,
            stopped_by: str | None = None) -> RunRecord:
    return RunRecord(task="mujoco/HalfCheetah-v5", method="LSRS", seed=seed, threshold=3000.0, reached=reached,
                     steps=steps, learning_s=learning_s, eval_s=1.5, best_eval=3100.0 if reached else best,
                     best_eval_steps=steps, final_steps=steps, total_learning_s=learning_s,
                     stopped_by=stopped_by or ("threshold" if reached else "max_steps"))


def _check_record(record: dict, threshold: float, eval_every: int, max_steps: int) -> None:
    """What every record of the protocol must satisfy, whatever the run did."""
    curve = record["curve"]
    assert curve, "a run has at least one evaluation"
    steps = [e["steps"] for e in curve]
    assert steps == sorted(steps)
    # on a fixed grid: an evaluation at the first population (rollout) start at or past each multiple of
    # eval_every, one per multiple (the last one may be the evaluation at the end of the run)
    grid = [s // eval_every for s in steps[:-1]]
    assert all(k >= 1 for k in grid) and all(a < b for a, b in itertools.pairwise(grid))
    assert record["best_eval"] == max(e["mean"] for e in curve)
    assert record["eval_s"] > 0
    first = next((e for e in curve if e["mean"] >= threshold and e["steps"] <= max_steps), None)
    assert record["reached"] == (first is not None)
    if first is not None:
        assert record["stopped_by"] == "threshold"
        assert (record["steps"], record["learning_s"]) == (first["steps"], first["learning_s"])
        assert curve[-1] == first  # the run stopped at the evaluation that reached it
    else:
        assert record["steps"] == record["final_steps"] >= min(max_steps, curve[-1]["steps"])
        assert record["learning_s"] == record["total_learning_s"]
    assert 0 < record["learning_s"] <= record["total_learning_s"] + 1e-9


# --------------------------------------------------------------------------------------
# the median and the table, on synthetic records
# --------------------------------------------------------------------------------------


def test_median_of_all_seeds_reached_is_the_plain_median():
    records = [_record(s, True, t) for s, t in enumerate([65, 53, 52, 45, 46])]  # issue #24's HalfCheetah times
    assert ttt.median_time(records) == 52
    assert ttt.summary_line(records).startswith("median learning s to 3000: 52.0 (5 of 5 seeds reached)")


def test_a_seed_not_reached_counts_as_slower_than_every_seed_that_did():
    # issue #24's Hopper: seeds 1 and 4 reach (78 s, 129 s), 0, 2, 3 do not -> no median
    hopper = [_record(0, False, 300), _record(1, True, 78), _record(2, False, 310), _record(3, False, 305),
              _record(4, True, 129)]
    assert math.isinf(ttt.median_time(hopper))
    assert ttt.summary_line(hopper) == "median learning s to 3000: not reached (2 of 5 seeds reached)"
    # 3 of 5 reach: the median is the slowest of the three, not the median of the three; a not-reached
    # seed's (short) time is not used
    three = [_record(0, True, 10), _record(1, False, 1), _record(2, True, 30), _record(3, True, 20),
             _record(4, False, 2)]
    assert ttt.median_time(three) == 30
    assert "30.0 (3 of 5 seeds reached)" in ttt.summary_line(three)
    # even counts: the mean of the middle two, or not reached when the upper one is not
    assert ttt.median_time([_record(0, True, 10), _record(1, True, 20), _record(2, True, 40),
                            _record(3, False, 5)]) == 30
    assert math.isinf(ttt.median_time([_record(0, True, 10), _record(1, False, 5)]))
    assert ttt.median_time([_record(0, True, 10, steps=100), _record(1, True, 20, steps=300),
                            _record(2, True, 15, steps=200)], "steps") == 200
    with pytest.raises(ValueError, match="no records"):
        ttt.median_time([])


def test_table_rows_say_reached_or_which_cap_and_the_best_evaluation():
    records = [_record(0, True, 52.04, steps=1_536_000), _record(1, False, 80.0, steps=3_008_000, best=2554.4),
               _record(2, False, 720.0, steps=450_000, best=1900.0, stopped_by="max_seconds")]
    text = ttt.table(records)
    lines = text.splitlines()
    assert lines[0] == "| seed | reached | steps | learning s | eval s | best eval | steps/s |"
    assert lines[2] == "| 0 | yes | 1,536,000 | 52.0 | 1.5 | 3100 @ 1.54M | 29,516 |"
    assert lines[3].startswith("| 1 | not reached (step cap) | 3,008,000 | 80.0 | 1.5 | 2554 @ 3.01M |")
    assert lines[4].startswith("| 2 | not reached (time cap) | 450,000 | 720.0 |")
    assert lines[-1].startswith("median learning s to 3000: not reached (1 of 3 seeds reached)")


# --------------------------------------------------------------------------------------
# real runs, tiny: Pendulum with LSRS and CEM
# --------------------------------------------------------------------------------------


def test_the_command_runs_the_protocol_and_writes_the_records(tmp_path, capsys):
    path = tmp_path / "records.json"
    args = ["--tasks", PENDULUM, "--threshold", "-1000", "--seeds", "2", "--eval-every", "4000",
            "--max-steps", "16000", "--workers", "1", "--json", str(path)]
    records = ttt.main(args)
    out = capsys.readouterr().out
    assert out.startswith("machine: ") and " CPUs " in out.splitlines()[0]
    assert out.count("| seed | reached | steps | learning s | eval s | best eval | steps/s |") == 2
    assert out.count("median learning s to -1000: ") == 2 and out.count(" of 2 seeds reached)") == 2
    assert "### classic/Pendulum-v1, LSRS" in out and "### classic/Pendulum-v1, CEM" in out
    data = json.loads(path.read_text())
    assert data["machine"]["cpu_count"] >= 1 and data["arguments"]["threshold"] == -1000
    assert [(r["method"], r["seed"]) for r in data["records"]] == [("LSRS", 0), ("LSRS", 1), ("CEM", 0), ("CEM", 1)]
    assert [r.reached for r in records] == [r["reached"] for r in data["records"]]
    for record in data["records"]:
        _check_record(record, -1000, 4000, 16000)
    # the settings are the hyperparameter file's for the task, less its suite-runner keys
    lsrs = data["records"][0]["settings"]
    expected = ttt.hyperparameters("sb3/LSRS", PENDULUM)
    assert lsrs["n_workers"] == 1 and "n_envs" not in lsrs
    assert expected.pop("n_envs") == 8 and {k: lsrs[k] for k in expected} == expected


def test_reached_at_the_first_evaluation_stops_there():
    record = ttt.run_method("lsrs", PENDULUM, 0, threshold=-1e9, eval_every=PENDULUM_POPULATION,
                            max_steps=10 * PENDULUM_POPULATION, workers=1)
    assert record.reached and record.stopped_by == "threshold"
    assert record.steps == PENDULUM_POPULATION and len(record.curve) == 1
    assert record.final_steps <= PENDULUM_POPULATION + 1  # the population in flight is dropped at once
    assert 0 < record.learning_s <= record.total_learning_s


def test_not_reached_runs_to_the_step_cap_and_keeps_its_best_evaluation():
    record = ttt.run_method("cem", PENDULUM, 1, threshold=1e9, eval_every=4000, max_steps=12_000, workers=1)
    assert not record.reached and record.stopped_by == "max_steps"
    assert record.final_steps >= 12_000 and record.steps == record.final_steps
    assert record.curve[-1].steps == record.final_steps  # a last evaluation at the end of the run
    assert record.best_eval == max(e.mean for e in record.curve)
    assert "not reached (step cap)" in ttt.table([record])


def test_the_learning_time_cap_stops_a_run():
    record = ttt.run_method("lsrs", PENDULUM, 0, threshold=1e9, eval_every=10**9, max_steps=10**9, workers=1,
                            max_seconds=0.3)
    assert not record.reached and record.stopped_by == "max_seconds"
    assert 0.3 <= record.total_learning_s < 5
    assert len(record.curve) == 1 and record.curve[0].steps == record.final_steps  # the evaluation at the stop


def test_the_curve_is_the_same_for_one_and_two_workers():
    """Two code paths (the in-process pool, worker processes): the same evaluations at the same steps."""
    kw = dict(threshold=1e9, eval_every=PENDULUM_POPULATION, max_steps=3 * PENDULUM_POPULATION)
    one = ttt.run_method("lsrs", PENDULUM, 3, workers=1, **kw)
    two = ttt.run_method("lsrs", PENDULUM, 3, workers=2, **kw)
    assert [e.steps for e in one.curve] == [e.steps for e in two.curve] == [PENDULUM_POPULATION * k
                                                                            for k in (1, 2, 3)]
    for a, b in zip(one.curve, two.curve):
        assert a.mean == pytest.approx(b.mean, rel=1e-9, abs=1e-9)
    assert len({e.mean for e in one.curve}) > 1  # it learned something (the evaluations differ)


# --------------------------------------------------------------------------------------
# the anchors
# --------------------------------------------------------------------------------------


def test_zoo_ars_settings_are_the_zoos_own_file():
    """The anchor's settings are rl_zoo3's installed hyperparams/ars.yml entry, the zoo's keys taken out."""
    from importlib.resources import files

    zoo = yaml.safe_load(files("rl_zoo3").joinpath("hyperparams/ars.yml").read_text())
    for task, key in (("mujoco/HalfCheetah-v5", "HalfCheetah-v4"), ("mujoco/Hopper-v5", "Hopper-v4")):
        kwargs, normalize = ttt.zoo_ars_settings(task)
        assert normalize == {"norm_obs": True, "norm_reward": False}
        assert kwargs == {k: v for k, v in zoo[key].items() if k not in ("n_envs", "n_timesteps", "normalize")}
    assert ttt.zoo_ars_settings("mujoco/Hopper-v5")[0]["alive_bonus_offset"] == -1
    with pytest.raises(ValueError, match="no rl-baselines3-zoo ARS entry for 'dmc/cheetah-run'"):
        ttt.zoo_ars_settings("dmc/cheetah-run")


def test_the_anchors_run_time_capped_from_the_command(tmp_path):
    path = tmp_path / "anchors.json"
    ttt.main(["--tasks", "mujoco/Hopper-v5", "--methods", "--anchors", "--anchor-seconds", "1", "--seeds", "1",
              "--ars-envs", "2", "--eval-every", "1000", "--json", str(path)])
    records = json.loads(path.read_text())["records"]
    assert [r["method"] for r in records] == [ttt.ANCHOR_ARS, ttt.ANCHOR_PPO]
    for record in records:
        assert not record["reached"] and record["stopped_by"] == "max_seconds"
        assert 1 <= record["total_learning_s"] < 10
        _check_record(record, 3000, 1000, 10**12)
    ars, ppo = (r["settings"] for r in records)
    assert ars["n_envs"] == 2 and ars["n_delta"] == 8 and ars["normalize"] == {"norm_obs": True, "norm_reward": False}
    assert ppo == ttt.hyperparameters("sb3/PPO", "mujoco/Hopper-v5")


# --------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------


def test_set_replaces_a_setting_of_every_run_and_the_record_says_so():
    assert ttt.parse_overrides(["observation_statistics=episode", "n_top=None", "step_size=0.03",
                                "update='least_squares'"]) == {
        "observation_statistics": "episode", "n_top": None, "step_size": 0.03, "update": "least_squares"}
    record = ttt.run_method("lsrs", PENDULUM, 0, threshold=-1e9, eval_every=PENDULUM_POPULATION,
                            max_steps=PENDULUM_POPULATION, workers=1,
                            overrides={"observation_statistics": "episode", "noise_std": 0.04})
    assert record.settings["observation_statistics"] == "episode" and record.settings["noise_std"] == 0.04
    assert record.settings["step_size"] == ttt.hyperparameters("sb3/LSRS", PENDULUM)["step_size"]  # the rest stays


def test_set_takes_the_zoos_linear_schedule():
    """``lin_<x>`` becomes x times the progress remaining (the class refuses the bare string, so a run that
    learns got the schedule); the record keeps the text."""
    assert ttt.parse_overrides(["noise_std=lin_0.03"]) == {"noise_std": "lin_0.03"}
    with pytest.raises(ValueError, match=r"noise_std='lin_0\.0\.3': not a Python literal"):
        ttt.parse_overrides(["noise_std=lin_0.0.3"])
    with pytest.raises(ValueError, match=r"--set noise_std='lin_abc': lin_ takes a number"):
        ttt.parse_overrides(["noise_std=lin_abc"])
    with pytest.raises(ValueError, match="noise_std"):
        import pg_ext.sb3

        pg_ext.sb3.LSRS("LinearPolicy", PENDULUM, noise_std="lin_0.04")
    record = ttt.run_method("lsrs", PENDULUM, 0, threshold=-1e9, eval_every=PENDULUM_POPULATION,
                            max_steps=PENDULUM_POPULATION, workers=1, overrides={"noise_std": "lin_0.04"})
    assert record.settings["noise_std"] == "lin_0.04" and record.reached


def test_compare_puts_earlier_runs_side_by_side_in_steps(tmp_path, capsys):
    plain, varied = tmp_path / "plain.json", tmp_path / "varied.json"
    common = ["--tasks", PENDULUM, "--methods", "lsrs", "--threshold", "-1000", "--seeds", "2", "--eval-every", "4000",
              "--max-steps", "8000", "--workers", "1"]
    first = ttt.main([*common, "--json", str(plain)])
    second = ttt.main([*common, "--set", "observation_statistics=episode", "--json", str(varied)])
    capsys.readouterr()
    assert ttt.main(["--compare", str(plain), str(varied)]) == []
    rows = capsys.readouterr().out.strip().splitlines()
    assert rows[0].startswith("| task | method | settings replaced | threshold | reached |") and len(rows) == 4
    assert "(the YAML's settings)" in rows[2] and "observation_statistics='episode'" in rows[3]
    for row, records in zip(rows[2:], (first, second)):
        assert f"| {sum(r.reached for r in records)} of 2 |" in row
        median = ttt.median_time(records, "steps")
        assert row.endswith(" not reached |" if median == float("inf") else f" {median:,.0f} |")
    with pytest.raises(SystemExit, match="--compare needs"):
        ttt.main(["--compare"])


@pytest.mark.parametrize("args, message", [(["--set", "n_top"], "--set takes KEY=VALUE"),
                                           (["--set", "seed=3"], "the protocol sets seed"),
                                           (["--set", "noise_std=0.0 3"], "not a Python literal"),
                                           (["--set", "2x=1"], "--set takes KEY=VALUE"),
                                           (["--seeds", "0"], "--seeds must be positive"),
                                           (["--eval-every", "0"], "--eval-every must be positive"),
                                           (["--max-seconds", "-1"], "--max-seconds must be positive"),
                                           (["--methods", "ppo"], "invalid choice: 'ppo'")])
def test_bad_arguments_are_refused_by_name(args, message, capsys):
    with pytest.raises(SystemExit):
        ttt.parse_args(args)
    assert message in capsys.readouterr().err


def test_bad_protocol_values_are_refused_by_name():
    with pytest.raises(ValueError, match="unknown method 'ars'"):
        ttt.method_settings("ars", PENDULUM)
    with pytest.raises(ValueError, match="eval_every must be a positive"):
        ttt.run_protocol(None, None, task=PENDULUM, method="LSRS", seed=0, threshold=0, eval_every=0, max_steps=1)
