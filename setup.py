"""The optional C extension (the compiled per-pose kernel); everything else is in pyproject.toml.

``optional=True``: where no compiler is found the install still succeeds and redcal runs on
its numpy path, saying so once."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "redcal.estimation._kernel",
            sources=["estimation/_kernel.c"],
            extra_compile_args=["-O3", "-funroll-loops", "-pthread"],
            extra_link_args=["-pthread"],
            optional=True,
        )
    ]
)
