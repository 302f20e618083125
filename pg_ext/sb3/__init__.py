"""Stable-Baselines3 algorithms (CEM, LSRS, PG, QVAC): not built yet, see issue 4."""
