"""pg_ext: the policy-gradient chapter's methods for Stable-Baselines3 and TorchRL.

``pg_ext.core`` holds the math (numpy and torch only), ``pg_ext.envs`` the shared task
suite, ``pg_ext.sb3`` and ``pg_ext.torchrl`` the framework glue.
"""

from pkgutil import extend_path

# ``pg_ext.envs`` lives in the repository's top-level ``envs/`` folder and is installed into
# the package (pyproject's package-dir). From the root of a clone, ``python -m ...`` finds
# this source ``pg_ext/`` first, which has no ``envs``; extending the package path to every
# ``pg_ext`` on sys.path lets the installed copy provide it. With an editable install, or
# from any other folder, this changes nothing.
__path__ = extend_path(__path__, __name__)

__version__ = "0.1.0"
