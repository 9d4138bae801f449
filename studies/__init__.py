"""Runnable experiments: each runs as ``python -m redcal.studies.NAME`` and as
``redcal study NAME``."""
