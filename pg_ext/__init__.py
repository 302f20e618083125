"""pg_ext: the policy-gradient chapter's methods for Stable-Baselines3 and TorchRL.

``pg_ext.core`` holds the math (numpy and torch only), ``pg_ext.envs`` the shared task
suite, ``pg_ext.sb3`` and ``pg_ext.torchrl`` the framework glue.
"""

# The one place the version is written: pyproject.toml reads it ([tool.setuptools.dynamic]).
__version__ = "0.1.0"
