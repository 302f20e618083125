"""Gradient-quality diagnostics: not built yet, see issue 8."""
