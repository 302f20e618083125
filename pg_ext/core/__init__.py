"""The chapter's math: returns, search gradients, score-function gradients, critics.

Imports numpy and torch only, never Stable-Baselines3 or TorchRL.
"""
