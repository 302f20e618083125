"""Evaluating a population of parameter vectors on a pool of environments: the hot loop.

CEM (8.7) and least-squares random search (8.6) need J-hat(theta^i) (8.5) for many
parameter vectors theta^i at once. This module runs those rollouts:

- a *population* is a list of :class:`Candidate` s, each named by integers (a noise
  index and a sign) on top of a base vector, so a worker rebuilds theta^i from
  :class:`~pg_ext.core.search.SharedNoise` without receiving it;
- a *job* is one episode of one candidate under a fixed env seed; the results of a job
  depend on nothing else, so the population's results are the same whatever the number
  of envs, workers or backends that ran it;
- :func:`evaluate_jobs` runs jobs on a pool of gymnasium envs in one process: each step
  computes the actions of every live env in one batched call (one numpy matmul for a
  linear policy, one vmapped torch forward for an MLP) and then steps the envs;
- :class:`ProcessPoolEvaluator` splits jobs over worker processes that build their own
  envs; ``pg_ext.core.ray_backend`` does the same over Ray actors.

One evaluation contract. Every evaluator -- :class:`InProcessEvaluator`,
:class:`ProcessPoolEvaluator`, ``ray_backend.RayEvaluator``, the SB3 ``VecEnvEvaluator``
-- is a :class:`PopulationEvaluator` (``evaluate(population, episodes, seeds, normalizer,
reward_offset, ...) -> PopulationResult`` and ``close()``), and every rollout loop keeps
its per-episode books (returns, lengths, state moments, finite checks, divergence
messages, :class:`JobResult` s) with one :class:`EpisodeAccumulator`. One iteration of a
search -- ask, evaluate, tell -- is :func:`run_iteration`, with :func:`solution_of`
naming the searcher's current solution (LSRS's theta, CEM's mean).

Observation statistics (for ARS V2's state normalisation) are gathered per job as sums
and merged in job order, so they too do not depend on how the jobs were spread.

The code lives in three modules of one concern each, and this module re-exports their
names (the import path callers use): :mod:`pg_ext.core.heads` (the batched policies),
:mod:`pg_ext.core.jobs` (candidates, jobs, results and the per-episode books) and
:mod:`pg_ext.core.evaluators` (the hot loop, the evaluators, worker processes and the
iteration driver).
"""

# the facade: every public name of the three modules, as each module's __all__ lists it
from . import evaluators as _evaluators
from . import heads as _heads
from . import jobs as _jobs
from .evaluators import *  # noqa: F403
from .heads import *  # noqa: F403
from .jobs import *  # noqa: F403

__all__ = [*_heads.__all__, *_jobs.__all__, *_evaluators.__all__]
