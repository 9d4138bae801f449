"""Built-in mechanisms, each one short file with a ``build()`` returning a Mechanism."""

from functools import cache
from importlib import import_module

from redcal.estimation.errors import UnknownNameError
from redcal.estimation.mechanism import Mechanism

BUILTIN = ("tetra2dof", "planar2r", "hexapod", "tripod", "fivebar", "delta", "ur5dh")


@cache
def get(name: str) -> Mechanism:
    """The mechanism registered under ``name``, built (and later compiled) once per process,
    or read from the user's model cache (``cache.cached_build``: no sympy) where a run
    before built it."""
    from redcal.estimation.cache import cached_build

    if name not in BUILTIN:
        raise UnknownNameError(f"unknown model {name!r}; known models: {', '.join(BUILTIN)}")
    module = f"redcal.estimation.mechanisms.{name}"  # imported where built: it imports sympy
    model = cached_build(("builtin", name), lambda: import_module(module).build())
    model.spec = name
    return model
