"""Runnable experiments: each runs as ``python -m studies.NAME`` and ``redcal study NAME``."""
