"""The suites: which algorithms, tasks, seeds and budgets a benchmark run covers."""

from __future__ import annotations

from dataclasses import dataclass, field

from .algorithms import EvalSchedule
from .config import split_variant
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
        """Env steps of ``algorithm`` on ``task``; an ablation (``sb3/QVAC[...]``) gets its base algorithm's."""
        algorithm = split_variant(algorithm)[0]
        if (algorithm, task) in self.run_budgets:
            return int(self.run_budgets[(algorithm, task)])
        return int(self.base_budget(task) * self.algorithm_budgets.get(algorithm, 1))

    def base_budget(self, task: str) -> int:
        """The task's env steps before any algorithm's multiple: where the report compares at equal steps."""
        return int(self.budgets.get(task, self.budgets.get("*")))

    def specs(self) -> list[RunSpec]:
        out = []
        for task in self.tasks:
            for algorithm in self.algorithms:
                budget = self.budget(algorithm, task)
                # ``evaluations`` points along the budget, but at least one at the task's base budget,
                # where the report compares algorithms at equal steps (a run with 8x the steps and 4
                # evaluations would otherwise be read there at its untrained start)
                every = max(1, min(budget // self.evaluations, self.base_budget(task)))
                schedule = EvalSchedule(every=every, episodes=self.eval_episodes, final_episodes=self.final_episodes)
                for seed in range(self.seeds):
                    out.append(RunSpec(algorithm, task, seed, budget, schedule))
        return out


QUICK = Suite(
    name="quick",
    # One of each of our methods (SB3 faces: the TorchRL twins run the same core code, parity-tested,
    # and the full suite has them) and SB3's PPO. SB3's A2C is left to the full suite: at the zoo's
    # settings it learns neither task within these budgets (its Pendulum entry trains 1M steps) and
    # is the costliest per step here (a trial with it: IQM -1279 on Pendulum at 40k, below random
    # actions; 24 on Swimmer at 40k, at 56 s of learning a seed).
    algorithms=["random", "sb3/PPO", "sb3/LSRS", "sb3/CEM", "sb3/PG-optimal", "sb3/QVAC"],
    # Two tasks where different families win within minutes: on Pendulum the actor-critics
    # (PPO, QVAC) swing up within 40k steps and a linear policy cannot; on Swimmer a linear
    # policy found by CEM leads (as in the full suite) while the gradient methods sit on Swimmer's
    # 20-50 plateau, where all but PPO (at the zoo's settings) still are at 200k in the full suite.
    tasks=["classic/Pendulum-v1", "mujoco/Swimmer-v5"],
    seeds=3,
    budgets={"classic/Pendulum-v1": 40_000, "mujoco/Swimmer-v5": 20_000},
    # The search methods' steps are several times cheaper (the full suite gives them 10x), PG's
    # 2-5x cheaper than PPO's and QVAC's: the extra steps bring their learning seconds nearer.
    algorithm_budgets={"sb3/LSRS": 8, "sb3/CEM": 8, "sb3/PG-optimal": 2},
    # PPO on Swimmer: 40k (10 of the zoo's 4-env x 1024-step rollouts), so that the equal-time
    # table, read at the built-in's learning seconds, gets about as many seconds as the search
    # methods take; the equal-steps column reads it at 20k like the others
    run_budgets={("sb3/PPO", "mujoco/Swimmer-v5"): 40_000},
    evaluations=4,
    eval_episodes=2,
    final_episodes=3,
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
