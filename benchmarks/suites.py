"""The suites: which algorithms, tasks, seeds and budgets a benchmark run covers."""

from __future__ import annotations

from dataclasses import dataclass, field

from .algorithms import EvalSchedule
from .runner import RunSpec

OURS_SB3 = ["sb3/LSRS", "sb3/CEM", "sb3/PG-none", "sb3/PG-mean", "sb3/PG-optimal", "sb3/PG-value", "sb3/QVAC"]
OURS_TORCHRL = ["torchrl/LSRS", "torchrl/CEM", "torchrl/PG", "torchrl/QVAC"]
BUILTINS = ["sb3/PPO", "sb3/A2C", "torchrl/PPO", "torchrl/A2C"]


@dataclass(frozen=True)
class Suite:
    """A named grid; ``budgets`` maps a task to env steps (``"*"`` for the rest)."""

    name: str
    algorithms: list[str]
    tasks: list[str]
    seeds: int
    budgets: dict[str, int]
    evaluations: int = 5  # evaluation points along the budget
    eval_episodes: int = 3
    final_episodes: int = 5
    algorithm_budgets: dict[str, float] = field(default_factory=dict)  # a multiple of the task budget
    run_budgets: dict[tuple[str, str], int] = field(default_factory=dict)  # (algorithm, task): env steps

    def budget(self, algorithm: str, task: str) -> int:
        if (algorithm, task) in self.run_budgets:
            return int(self.run_budgets[(algorithm, task)])
        base = self.budgets.get(task, self.budgets.get("*"))
        return int(base * self.algorithm_budgets.get(algorithm, 1))

    def specs(self) -> list[RunSpec]:
        out = []
        for task in self.tasks:
            for algorithm in self.algorithms:
                budget = self.budget(algorithm, task)
                schedule = EvalSchedule(every=max(1, budget // self.evaluations), episodes=self.eval_episodes,
                                        final_episodes=self.final_episodes)
                for seed in range(self.seeds):
                    out.append(RunSpec(algorithm, task, seed, budget, schedule))
        return out


QUICK = Suite(
    name="quick",
    algorithms=["random", *BUILTINS, *OURS_SB3, *OURS_TORCHRL],
    tasks=["classic/Pendulum-v1", "dmc/cartpole-swingup", "mujoco/Swimmer-v5"],
    seeds=2,
    # a smoke comparison: budgets far below what any method needs to converge, sized so the
    # whole suite (96 runs) finishes in under 10 minutes on 2 cores
    budgets={"classic/Pendulum-v1": 4_000, "*": 5_000},
    evaluations=1,  # the curve is the start and the end
    eval_episodes=1,
    final_episodes=2,
)

FULL = Suite(
    name="full",
    algorithms=["random", *BUILTINS, *OURS_SB3, *OURS_TORCHRL],
    tasks=["mujoco/HalfCheetah-v5", "mujoco/Hopper-v5", "mujoco/Swimmer-v5", "dmc/cartpole-swingup",
           "dmc/cheetah-run"],
    seeds=5,
    # Sized for the 2-core machine this project runs on: 200k env steps for the gradient
    # methods (SB3 PPO with the zoo's HalfCheetah settings runs ~400 steps/s here, so 1M
    # steps x 5 tasks x 5 seeds of it alone would take ~17 hours); `--budget 1000000`
    # gives the published-paper scale on a bigger machine.
    budgets={"*": 200_000},
    evaluations=10,
    eval_episodes=5,
    final_episodes=10,
    # the random-search methods are cheap per step and need more of them (ARS: 2-12M). Their
    # TorchRL twins run the same core searchers but at fewer env steps/s here (TorchRL's
    # batched env steps every sub-env until the slowest episode has ended; the report's
    # steps/s column gives each run's rate), so they get 500k and are compared with the SB3
    # twins through the report's equal-steps column.
    algorithm_budgets={"sb3/LSRS": 10, "sb3/CEM": 10, "torchrl/LSRS": 2.5, "torchrl/CEM": 2.5},
    # the random-search paper's HalfCheetah target (3000 within 3M steps, issue #4)
    run_budgets={("sb3/LSRS", "mujoco/HalfCheetah-v5"): 3_000_000},
)

SUITES = {"quick": QUICK, "full": FULL}
