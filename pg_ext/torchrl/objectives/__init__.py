"""TorchRL losses for the chapter's policy gradients: :class:`PGLoss` (8.8)-(8.12) and :class:`QVACLoss` (8.13)-(8.18).

One module per loss on one shared base:

- ``_common.py`` -- :class:`~pg_ext.torchrl.objectives._common._ChapterLoss` (the keys, the
  hyperparameters as attributes, no TorchRL value estimator), the batch checks both losses
  run first (``_check_batch``), the reshaping into trajectories, and the network wrappers;
- ``pg.py`` -- :class:`PGLoss`;
- ``qvac.py`` -- :class:`QVACLoss`.

Both are :class:`torchrl.objectives.LossModule` s: keys declared in one ``_AcceptedKeys``
dataclass (renamed with ``set_keys``), outputs named ``loss_*``, a
:class:`~torchrl.modules.ProbabilisticActor` for the policy and
:class:`~torchrl.modules.ValueOperator` s for the critics, built the usual way (the q
critic's ``in_keys`` include the action key).

None of the math lives here. The gradient of :class:`PGLoss` is
:func:`pg_ext.core.score.policy_gradient`'s estimate; the TD losses, the advantage and
the consistency penalty of :class:`QVACLoss` are :mod:`pg_ext.core.critics`'. These modules
only move tensors between TensorDicts and those functions: they reshape a batch into
trajectories, check that it has the layout the estimator needs, and wrap the TorchRL
networks as plain tensor functions.
"""

from ._common import TrajectoryLayoutError
from .pg import PGLoss
from .qvac import QVACLoss

__all__ = ["PGLoss", "QVACLoss", "TrajectoryLayoutError"]
