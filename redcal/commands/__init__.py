"""One module per ``redcal`` command: each has ``register(subparsers)`` and a ``run(args)``."""

NAMES = (
    "demo",
    "simulate",
    "calibrate",
    "online",
    "report",
    "study",
    "identify",
    "design",
    "validate",
    "compare",
    "export",
)
