"""A mechanism from anywhere: ``load_model(spec)`` turns what the user names into a Mechanism.

A spec is one of:

- a built-in name (``tetra2dof``, ``planar2r``, ``hexapod``, ``delta``, ``ur5dh``: the registry
  ``redcal.estimation.mechanisms``);
- a Python file ``path/to/mech.py`` defining ``build() -> Mechanism`` (the user's own code,
  run as a module loaded from that path);
- ``package.module:function``, a function returning a Mechanism;
- the name of an installed plugin, registered under the entry-point group
  ``redcal.mechanisms`` (name = ``module:function``); ``entry-point:NAME`` names one
  explicitly;
- a model file ``path/to/model.toml`` (standard-library ``tomllib``) whose ``kind`` names a
  machine family (``FAMILIES``); relative paths inside it are relative to the file.

Every model is built once per process per spec (a file: per absolute path and
modification time, so an edited file is loaded again). ``load_model`` records the canonical
spec on the Mechanism (``Mechanism.spec``) so that result files can re-open their model;
``model_of_record`` does that and checks the model's hash (``Mechanism.fingerprint``).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
import tomllib
import traceback
from collections.abc import Callable
from importlib import metadata
from pathlib import Path

from redcal.estimation.cache import cached_build
from redcal.estimation.errors import InputError
from redcal.estimation.mechanism import Mechanism
from redcal.estimation.mechanisms import BUILTIN, get

GROUP = "redcal.mechanisms"  # the entry-point group of plugins
FAMILIES = {
    "hexapod": "redcal.estimation.hexapod:from_config",
    "tripod": "redcal.estimation.tripod:from_config",
    "fivebar": "redcal.estimation.fivebar:from_config",
    "delta": "redcal.estimation.delta:from_config",
    "dh": "redcal.estimation.dh:from_config",
    "urdf": "redcal.estimation.urdf:from_config",
}
_CACHE: dict[tuple, Mechanism] = {}


def load_model(spec: str) -> Mechanism:
    """The Mechanism that ``spec`` names (see the module docstring), built once per process.

    Bad specs raise InputError naming the file, module or key and the reason."""
    spec = str(spec).strip()
    if not spec:
        raise InputError("empty model name")
    if spec in BUILTIN:
        return _named(get(spec), spec)
    path = Path(spec).expanduser()
    if path.suffix in (".py", ".toml") or path.is_file():
        return _from_file(path)
    if spec.startswith("entry-point:"):
        return _from_entry_point(spec.removeprefix("entry-point:"))
    if ":" in spec:
        key = ("function", spec)
        if key not in _CACHE:
            _CACHE[key] = _named(_call(_function(spec), spec), spec)
        return _CACHE[key]
    if spec in _plugins():
        return _from_entry_point(spec)
    plugins = sorted(_plugins())
    raise InputError(
        f"unknown model {spec!r}: not a built-in ({', '.join(BUILTIN)})"
        + (f", nor an installed plugin ({', '.join(plugins)})" if plugins else "")
        + ", a file (.py, .toml) or module:function"
    )


def known_models() -> tuple[str, ...]:
    """Built-in names and installed plugins' names (for help texts and messages)."""
    return (*BUILTIN, *sorted(set(_plugins()) - set(BUILTIN)))


def model_of_record(
    data: dict, source: str | Path = "result", model: Mechanism | None = None
) -> Mechanism:
    """The model a result (or geometry, design, state) file came from: re-opened from the
    spec it records (``provenance.model_spec``, or a top-level ``model_spec``), else from
    its built-in ``model`` name (older files), and refused when the model's hash differs
    from the recorded ``model_hash``.

    A file is data: it re-opens built-in names, TOML model files and installed plugins, never
    Python code (a ``.py`` file or ``module:function``) on its own. Such a model is used only
    when the caller names the same spec itself (``model``, the user's ``--model``) and its hash
    matches the recorded one."""
    prov = data.get("provenance") if isinstance(data.get("provenance"), dict) else {}
    spec = prov.get("model_spec") or data.get("model_spec") or data.get("model")
    digest = prov.get("model_hash") or data.get("model_hash")
    if not isinstance(spec, str):
        raise InputError(f"{source}: records no model")
    if runs_code(spec):
        if model is None or not _same_spec(model.spec, spec):
            raise InputError(
                f"{source}: its model {spec} is Python code, which redcal never runs because a "
                f"data file names it; name the model yourself to re-open it (--model {spec})"
            )
    elif model is None or not _same_spec(model.spec, spec):
        try:
            model = load_model(spec)
        except InputError as exc:
            raise InputError(f"{source}: cannot re-open its model: {exc}") from None
    check_hash(model, digest, source)
    return model


def runs_code(spec: str) -> bool:
    """Whether loading ``spec`` runs Python code that is not installed: a Python file or
    ``module:function`` (built-in names, TOML model files and installed plugins do not)."""
    from redcal.estimation.mechanisms import BUILTIN

    spec = str(spec).strip()
    if spec in BUILTIN or spec.startswith("entry-point:"):
        return False
    suffix = Path(spec).suffix
    if suffix == ".toml":
        return False
    if suffix == ".py" or ":" in spec:
        return True
    return spec not in _plugins()


def _same_spec(a: str | None, b: str) -> bool:
    """Two specs name the same model (files compared by resolved path)."""
    if a is None:
        return False
    if a == b:
        return True
    return Path(a).suffix in (".py", ".toml") and Path(a).resolve() == Path(b).resolve()


def check_hash(model: Mechanism, digest: object, source: str | Path) -> None:
    """InputError when a file's recorded model hash is not ``model``'s (None: not recorded)."""
    if digest is not None and digest != model.fingerprint:
        raise InputError(
            f"{source}: made with another version of model {model.spec or model.name} "
            f"(model hash {str(digest)[:12]}, the model now has {model.fingerprint[:12]}); "
            "the model file changed since"
        )


# ways of loading ----------------------------------------------------------------------
def _named(model: object, spec: str) -> Mechanism:
    model.spec = spec
    return model


def _from_file(path: Path) -> Mechanism:
    if not path.is_file():
        raise InputError(f"{path}: no such model file")
    path = path.resolve()
    key = ("file", str(path), path.stat().st_mtime_ns)
    if key not in _CACHE:
        build = _from_python if path.suffix == ".py" else _from_toml
        _CACHE[key] = _named(build(path), str(path))
    return _CACHE[key]


def _from_python(path: Path) -> Mechanism:
    name = "redcal_user_model_" + hashlib.sha1(str(path).encode()).hexdigest()[:12]
    try:
        module_spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(module_spec)
        sys.modules[name] = module  # dataclasses and pickling look their module up here
        module_spec.loader.exec_module(module)
    except Exception as exc:  # the user's code: any failure is an input error
        sys.modules.pop(name, None)
        raise InputError(f"{path}: cannot import the model: {_reason(exc, path)}") from None
    build = getattr(module, "build", None)
    if not callable(build):
        raise InputError(f"{path}: defines no function build() returning a Mechanism")
    return _call(build, str(path), path)


def _from_toml(path: Path) -> Mechanism:
    try:
        with path.open("rb") as f:
            config = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: not valid TOML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the model file ({exc})") from None
    kind = config.get("kind")
    if kind is None:
        raise InputError(f"{path}: missing key 'kind' (one of {', '.join(FAMILIES)})")
    if kind not in FAMILIES:
        raise InputError(f"{path}: unknown kind {kind!r} (known kinds: {', '.join(FAMILIES)})")
    module, _, attr = FAMILIES[kind].partition(":")
    try:
        from_config = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as exc:
        raise InputError(f"{path}: kind {kind!r} is not available ({exc})") from None

    def build() -> Mechanism:
        model = from_config(config, path)
        if not isinstance(model, Mechanism):
            raise InputError(f"{path}: kind {kind!r} did not give a Mechanism")
        return model

    if kind == "urdf":  # a chain evaluates numerically: nothing compiled to keep
        return build()
    return cached_build(("file", str(path), path.read_bytes()), build)


def _function(spec: str) -> Callable:
    module, _, attr = spec.partition(":")
    try:
        obj = importlib.import_module(module)
    except Exception as exc:  # the user's module: any failure is an input error
        raise InputError(f"{spec}: cannot import module {module!r}: {_reason(exc)}") from None
    for part in attr.split("."):
        obj = getattr(obj, part, None)
    if not callable(obj):
        raise InputError(f"{spec}: module {module!r} has no function {attr!r}")
    return obj


def _call(build: Callable, spec: str, path: Path | None = None) -> Mechanism:
    try:
        model = build()
    except InputError:
        raise
    except Exception as exc:  # the user's code: any failure is an input error
        raise InputError(f"{spec}: building the model failed: {_reason(exc, path)}") from None
    if not isinstance(model, Mechanism):
        raise InputError(f"{spec}: returned {type(model).__name__}, not a Mechanism")
    return model


def _plugins() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=GROUP)}


def _from_entry_point(name: str) -> Mechanism:
    key = ("entry-point", name)
    if key not in _CACHE:
        ep = _plugins().get(name)
        if ep is None:
            raise InputError(f"no installed plugin {name!r} in entry-point group {GROUP}")
        spec = f"entry-point:{name}"
        try:
            build = ep.load()
        except Exception as exc:  # the plugin's code
            raise InputError(f"{spec} ({ep.value}): cannot load: {_reason(exc)}") from None
        _CACHE[key] = _named(_call(build, f"{spec} ({ep.value})"), spec)
    return _CACHE[key]


def _reason(exc: BaseException, path: Path | None = None) -> str:
    """The exception's type and message, and the line of ``path`` where it arose."""
    text = f"{type(exc).__name__}: {exc}"
    if isinstance(exc, SyntaxError):
        return f"{type(exc).__name__}: {exc.msg} (line {exc.lineno})"
    frames = traceback.extract_tb(exc.__traceback__)
    if path is not None:
        frames = [f for f in frames if Path(f.filename) == path]
    if frames:
        text += f" (line {frames[-1].lineno}: {(frames[-1].line or '').strip()})"
    return text
