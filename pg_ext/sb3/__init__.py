"""Stable-Baselines3 algorithms: swap ``PPO`` for one of these in an SB3 script.

- :class:`CEM` -- the cross-entropy method, (8.7) (``cem.py``)
- :class:`LSRS` -- least-squares random search, (8.6), with ARS's refinements (``lsrs.py``)
- :class:`LinearPolicy`, :class:`MlpPolicy` -- their deterministic policies (``policies.py``)

PG and QVAC (issue 4, part B) go in ``pg.py`` and ``qvac.py`` and are exported here too.
"""

from .cem import CEM
from .lsrs import LSRS
from .policies import LinearPolicy, MlpPolicy, SearchPolicy

__all__ = ["CEM", "LSRS", "LinearPolicy", "MlpPolicy", "SearchPolicy"]
