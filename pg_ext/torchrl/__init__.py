"""TorchRL parts: the chapter's losses, population methods and trainers for TorchRL users.

- :class:`PGLoss` -- REINFORCE with the chapter's baselines, (8.8)-(8.12), 8.3.1 (``objectives/pg.py``)
- :class:`QVACLoss` -- Q-plus-V advantage actor-critic, (8.13)-(8.18) (``objectives/qvac.py``)
- :class:`CEM`, :class:`LSRS` -- the cross-entropy method (8.7) and least-squares random
  search (8.6) on a TorchRL ``EnvBase`` with a ``TensorDictModule`` policy (``search.py``)
- :class:`PGTrainer`, :class:`QVACTrainer` -- ``OnPolicyTrainer`` s with ``from_env`` builders (``trainers.py``)

Supports torchrl 0.15.x (``torchrl.collectors.Collector``, ``torchrl.trainers.algorithms.OnPolicyTrainer``).
"""

from .objectives import PGLoss, QVACLoss, TrajectoryLayoutError
from .search import CEM, LSRS, make_batched_env
from .trainers import PGTrainer, QVACOptimizationStepper, QVACTrainer

__all__ = ["CEM", "LSRS", "PGLoss", "PGTrainer", "QVACLoss", "QVACOptimizationStepper", "QVACTrainer",
           "TrajectoryLayoutError", "make_batched_env"]
