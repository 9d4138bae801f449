"""Runnable experiments: each module runs as ``python -m studies.NAME`` and ``redcal study NAME``."""
