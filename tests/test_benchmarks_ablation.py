"""An ablation row: ``<algorithm>[<setting>=<value>,...]`` runs its base algorithm with those settings."""

from __future__ import annotations

import pytest

from benchmarks.algorithms import get_runner, run_sb3
from benchmarks.config import hyperparameters, settings_source, split_variant
from benchmarks.suites import FULL, QUICK


def test_a_plain_id_changes_nothing():
    assert split_variant("sb3/QVAC") == ("sb3/QVAC", {})


def test_one_spelling_per_ablation():
    from benchmarks.config import canonical_variant

    assert canonical_variant("sb3/QVAC[ gamma=9.5e-1 , n_steps=1e3, normalize=False]") == \
        "sb3/QVAC[gamma=0.95,n_steps=1000,normalize=false]"
    for algorithm in ("sb3/QVAC", "sb3/QVAC[critic_target=lambda]", "torchrl/QVAC[loss_kwargs={critic_target: lambda}]",
                      "sb3/QVAC[critic_kwargs={hidden_sizes: [256, 256]}]", "sb3/QVAC[consistency_coef=1.0]"):
        assert canonical_variant(algorithm) == algorithm
    assert type(split_variant("sb3/QVAC[n_steps=1e3]")[1]["n_steps"]) is int
    assert split_variant("sb3/QVAC[x=inf]")[1] == {"x": "inf"}  # not a number a setting could take


def test_the_command_line_runs_the_one_spelling(tmp_path):
    from benchmarks.__main__ import parse_args

    args = parse_args(["--algos", "sb3/QVAC[ critic_target=lambda ]", "--out", str(tmp_path), "--dry-run"])
    assert args.algos == ["sb3/QVAC[critic_target=lambda]"]


def test_values_are_read_as_yaml_with_exponents_as_numbers():
    base, changed = split_variant("sb3/QVAC[critic_target=lambda, critic_learning_rate=3e-4, normalize=false, "
                                  "policy_kwargs={net_arch: {qf: [256, 256], vf: [256, 256]}}]")
    assert base == "sb3/QVAC"
    assert changed == {"critic_target": "lambda", "critic_learning_rate": 3e-4, "normalize": False,
                       "policy_kwargs": {"net_arch": {"qf": [256, 256], "vf": [256, 256]}}}


def test_the_settings_go_over_the_files_on_every_task():
    plain = hyperparameters("sb3/QVAC", "classic/Pendulum-v1")
    changed = hyperparameters("sb3/QVAC[critic_target=td,gamma=0.95]", "classic/Pendulum-v1")
    assert plain["gamma"] == 0.9  # the file's task entry ...
    assert changed == {**plain, "critic_target": "td", "gamma": 0.95}  # ... and the ablation over it
    assert hyperparameters("sb3/QVAC[n_steps=256]", "dmc/cheetah-run")["n_steps"] == 256


def test_the_record_says_what_the_ablation_changed():
    source = settings_source("sb3/PG-mean[learning_rate=3e-4]", "mujoco/Hopper-v5")
    assert source == "benchmarks/hyperparams/sb3_pg.yaml default; ablation: learning_rate=0.0003 over it"


def test_an_ablation_runs_on_its_base_algorithms_runner_and_budget():
    assert get_runner("sb3/QVAC[critic_target=lambda]") is run_sb3
    for suite in (QUICK, FULL):
        for algorithm in suite.algorithms:
            for task in suite.tasks:
                assert suite.budget(f"{algorithm}[seed=1]" if algorithm != "random" else algorithm, task) == \
                    suite.budget(algorithm, task)


@pytest.mark.parametrize("algorithm, message", [
    ("sb3/QVAC[critic_targt=lambda]", "sb3/QVAC has no setting 'critic_targt'; did you mean 'critic_target'?"),
    ("torchrl/PPO[lambda=0.9]", "torchrl/PPO has no setting 'lambda'; did you mean 'lmbda'?"),
    ("sb3/QVAC[", "an ablation is written <algorithm>[<setting>=<value>,...]"),
    ("sb3/QVAC]", "an ablation is written"),
    ("[gamma=0.9]", "an ablation is written"),
    ("sb3/QVAC[gamma]", "'gamma' is not <setting>=<value>"),
    ("sb3/QVAC[gamma=]", "'gamma=' is not <setting>=<value>"),
    ("sb3/QVAC[gamma=0.9,gamma=0.8]", "gamma is set twice"),
    ("sb3/QVAC[hidden=[64]", "an ablation is written"),
    ("sb3/QVAC[gamma=@x]", "the value of gamma is not YAML"),
    ("sb3/QVACC[gamma=0.9]", "unknown algorithm 'sb3/QVACC'"),
    ("sb3/QVAC[gamma=0.9][n_steps=256]", "an ablation is written"),
    ("sb3/QVAC[gamma=0.9]n_steps=256]", "an ablation is written"),
    ("torchrl/QVAC[loss_kwargs={critic_target:lambda}]", "'critic_target:lambda' is not a setting's name"),
    # what the row fixes, or the runner sets, cannot be ablated: the run would not change, or would fail
    ("sb3/PG-mean[baseline=value]", "sb3/PG-mean fixes baseline='mean'; ablate PG through a row that does not fix it"),
    ("sb3/QVAC[seed=3]", "seed is set by the runner"),
    # a TorchRL PG/QVAC row's loss settings go through its loss_kwargs, checked against the loss
    ("torchrl/QVAC[critic_target=lambda]", "critic_target is a setting of QVACLoss: write loss_kwargs={critic_target"),
    ("torchrl/QVAC[loss_kwargs={critic_targt: lambda}]",
     "torchrl/QVAC's loss_kwargs (QVACLoss) has no setting 'critic_targt'; did you mean 'critic_target'?"),
])
def test_a_bad_ablation_is_refused_naming_what_is_wrong(algorithm, message):
    with pytest.raises(ValueError) as caught:
        get_runner(algorithm)
    assert message in str(caught.value)


def test_the_command_line_refuses_it_before_any_run(capsys):
    from benchmarks.__main__ import parse_args

    with pytest.raises(SystemExit):
        parse_args(["--algos", "sb3/QVAC[critic_targt=lambda]", "--dry-run"])
    assert "did you mean 'critic_target'?" in capsys.readouterr().err


def _record(algo, seed, at_100k, final, budget=200_000):
    return {"algorithm": algo, "seed": seed, "budget": budget, "final_return": final,
            "curve": [[0, 0.0], [100_000, at_100k], [budget, final]]}


def test_the_ablation_table_sets_each_ablation_beside_its_base_at_the_same_budget():
    from benchmarks.report import ablation_table

    lam = "sb3/QVAC[critic_target=lambda]"
    grouped = {
        "dmc/cartpole-swingup": {
            "sb3/QVAC": [_record("sb3/QVAC", s, 50.0 + s, 150.0 + s) for s in range(3)],
            lam: [_record(lam, s, 80.0 + s, 400.0 + s) for s in range(3)],
            "sb3/PPO": [_record("sb3/PPO", s, 0.0, 800.0, 100_000) for s in range(3)],  # sets equal steps: 100k
        },
        "mujoco/Hopper-v5": {lam: [_record(lam, 0, 1.0, 1.0)]},  # no base on the task: no row
        "mujoco/Swimmer-v5": {"sb3/QVAC": [_record("sb3/QVAC", 0, 1.0, 1.0, 400_000)],
                              lam: [_record(lam, 0, 1.0, 1.0)]},  # the base at another budget: no row
    }
    rows = [line for line in ablation_table(grouped).splitlines() if line.startswith("| dmc") or
            line.startswith("| mujoco")]
    assert rows == ["| dmc/cartpole-swingup | sb3/QVAC | critic_target=lambda | 151.0 [150.0, 152.0] (3) | "
                    "401.0 [400.0, 402.0] (3) | 1.00 [1.00, 1.00] | 100,000 | 51.0 [50.0, 52.0] (3) | "
                    "81.0 [80.0, 82.0] (3) |"]
    assert ablation_table({"dmc/cartpole-swingup": {"sb3/QVAC": grouped["dmc/cartpole-swingup"]["sb3/QVAC"]}}) == ""


def test_an_ablation_does_not_set_a_tasks_best_or_last_in_the_rankings():
    from benchmarks.report import normalised_scores, separation

    lam, bad = "sb3/QVAC[critic_target=lambda]", "sb3/QVAC[n_steps=8]"
    by_algo = {"random": [_record("random", s, 0.0, 0.0) for s in range(2)],
               "sb3/QVAC": [_record("sb3/QVAC", s, 0.0, 100.0 + s) for s in range(2)],
               "sb3/PPO": [_record("sb3/PPO", s, 0.0, 50.0 + s) for s in range(2)],
               lam: [_record(lam, s, 0.0, 900.0 + s) for s in range(2)],
               bad: [_record(bad, s, 0.0, -50.0 + s) for s in range(2)]}
    scores = normalised_scores({"t": by_algo})
    assert set(scores) == {"sb3/QVAC", "sb3/PPO"} and scores["sb3/QVAC"].mean() == pytest.approx(1.0)
    found = separation(by_algo)
    assert (found["leader"][0], found["last"][0]) == ("sb3/QVAC", "sb3/PPO")


def test_the_ablations_section_holds_the_task_tables_and_the_ablation_table_only(tmp_path):
    import json

    from benchmarks.report import README_SECTIONS, main

    start, end = README_SECTIONS["ablations"]
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{start}\nthe old tables\n{end}\noutro\n")
    results = tmp_path / "ablations"
    results.mkdir()
    lam = "sb3/QVAC[critic_target=lambda]"
    records = [{**_record(algo, s, 0.0, value + s), "key": f"{algo}|t|{s}", "task": "dmc/cartpole-swingup",
                "status": "ok", "timesteps": 200_000, "wall_seconds": 1.0}
               for algo, value in (("sb3/QVAC", 150.0), (lam, 400.0)) for s in range(2)]
    (results / "runs.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    main(["--results", str(results), "--readme", str(readme), "--section", "ablations", "--no-plots"])
    text = readme.read_text()
    assert text.startswith(f"intro\n{start}\n_Rebuilt by `python -m benchmarks.report --results {results} "
                           "--section ablations`._") and text.endswith(f"{end}\noutro\n") and "the old tables" not in text
    assert f"| {lam} | 2 | 400.5 [400.0, 401.0] |" in text
    assert "| dmc/cartpole-swingup | sb3/QVAC | critic_target=lambda | 150.5 [150.0, 151.0] (2) |" in text
    assert "Does the ranking separate?" not in text and "Across tasks" not in text
