"""Mechanism models in the paper's form (eq. 1) and their compiled Jacobians (eq. 2).

A mechanism is declared once as sympy expressions:

    f_c(p, q_a, q_c, g) = 0      loop closure
    f_s(p, g) = q_s              metrology

The six Jacobians of eq. 2 (A_c, B_a, B_c, L_c, A_s, L_s) are derived symbolically and
compiled into vectorised numpy functions. Arrays over poses have the pose axis first:
values of shape (K, n), Jacobians of shape (K, rows, cols). The geometry g may be one
vector for all poses, shape (n_g,), or one per pose, shape (K, n_g).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from redcal.estimation.errors import InputError, UnknownNameError

if TYPE_CHECKING:  # sympy is imported where a model is built or compiled, not with this module
    import sympy as sp


@dataclass(frozen=True)
class Parameter:
    """One geometry parameter: its name, nominal value, unit and manufacturing tolerance.

    The tolerance is one standard deviation of the parameter's spread between machines;
    it sets the prior (``--prior tolerances``) and the column scaling of identifiability.
    """

    name: str
    nominal: float
    unit: str = "mm"
    tolerance: float = 0.1
    description: str = ""
    extra: bool = False  # optional parameter, not in the default set


CORE = ("f_c", "f_s", "A_c", "B_a", "B_c", "A_s")  # the blocks of Compiled.core, in order
PARAM = ("L_c", "L_s")


@dataclass
class Compiled:
    """Vectorised evaluators of the model and its Jacobians."""

    core: Callable  # (p, q_a, q_c, g) -> f_c, f_s, A_c, B_a, B_c, A_s
    param: Callable  # (p, q_a, q_c, g) -> L_c, L_s


class Evaluator:
    """Vectorised evaluator of a list of matrices (blocks of eq. 1-2) over poses, from code
    sympy's ``lambdify`` generated (common subexpressions shared), held as data (``spec``:
    the source, where each name it uses comes from, the constant entries, the shapes), so
    that a model cache can store it and make it again without sympy. The scalar (math
    module) code for one pose is generated where first needed (``lambdify``: module ->
    code) unless the spec holds it."""

    def __init__(self, spec: dict, lambdify: Callable[[str], dict] | None = None) -> None:
        self.spec = spec
        self._lambdify = lambdify
        self._template = np.array(spec["template"], float)
        self._varying = list(spec["varying"])
        self._functions: dict[str, Callable] = {}

    def code(self, module: str) -> dict:
        """The generated code for ``module`` (numpy or math), generated now if not yet."""
        if module not in self.spec["code"]:
            if self._lambdify is None:
                raise RuntimeError(f"no {module} code in this evaluator's spec")
            self.spec["code"][module] = self._lambdify(module)
        return self.spec["code"][module]

    def function(self, module: str) -> Callable:
        if module not in self._functions:
            self._functions[module] = _function(self.code(module))
        return self._functions[module]

    def __call__(self, columns: list, K: int) -> list[np.ndarray]:
        """``columns``: one array (K,) or scalar per argument; plain floats for K = 1 (the
        same code on floats, math module: one pose costs ~10x less)."""
        varying = self._varying
        if K == 1:
            stacked = self._template.copy()[None, :]
            try:
                stacked[0, varying] = self.function("math")(*columns)
            except (ValueError, OverflowError, ZeroDivisionError):  # math raises, numpy: nan
                stacked[0, varying] = np.nan
        else:
            stacked = np.repeat(self._template[None, :], K, axis=0)  # constant entries, once
            for j, e in zip(varying, self.function("numpy")(*columns), strict=True):
                stacked[:, j] = e
        out, start = [], 0
        for rows, cols in self.spec["shapes"]:
            out.append(stacked[:, start : start + rows * cols].reshape(K, rows, cols))
            start += rows * cols
        return out


def _generated(fn: Callable) -> dict:
    """A lambdified function as data: its source and, per global name it uses, the module
    (numpy, math, functools, builtins) that name is taken from; TypeError where a name
    comes from elsewhere (then it cannot be made again from the data)."""
    import builtins
    import functools
    import inspect
    import math

    names = {}
    for name in fn.__code__.co_names:
        if name not in fn.__globals__:
            continue  # an attribute, or a builtin (found again without help)
        value = fn.__globals__[name]
        module = next(
            (m for m in (np, math, functools, builtins) if getattr(m, name, None) is value),
            None,
        )
        if module is None:
            raise TypeError(f"generated code uses {name!r}, not from numpy or math")
        names[name] = module.__name__
    return dict(source=inspect.getsource(fn), names=names, function=fn.__name__)


def _function(code: dict) -> Callable:
    """The function of ``_generated`` data, made again: its source run in a namespace of
    the names it uses, taken from the modules recorded."""
    import importlib

    if "callable" in code:
        return code["callable"]
    namespace = {n: getattr(importlib.import_module(m), n) for n, m in code["names"].items()}
    exec(compile(code["source"], f"<redcal generated {code['function']}>", "exec"), namespace)
    return namespace[code["function"]]


def _jacobian(f: sp.Matrix, v: Sequence[sp.Symbol]) -> sp.Matrix:
    """df/dv, differentiated by symengine (C++; ~11x sympy's time on tetra2dof's blocks,
    the bulk of a model's first use) and given back as sympy; sympy's own where symengine
    cannot take f or leaves a derivative unevaluated (an undefined function, a function
    it does not know). An empty v gives the (rows, 0) matrix."""
    import sympy as sp

    if not v:
        return sp.zeros(f.shape[0], 0)
    try:
        import symengine as se

        J = se.Matrix(f).jacobian(se.Matrix(list(v)))
        out = sp.Matrix(J.rows, J.cols, [sp.sympify(e) for e in J])
    except (ImportError, RuntimeError, TypeError, ValueError, NotImplementedError):
        return f.jacobian(sp.Matrix(v))
    return f.jacobian(sp.Matrix(v)) if out.has(sp.Derivative, sp.Subs) else out


def _undefined(*matrices: sp.Matrix) -> bool:
    """Whether any of ``matrices`` holds an undefined function (e.g. sympy's
    ``implemented_function``, which lambdify then looks up)."""
    from sympy.core.function import AppliedUndef

    return any(m.atoms(AppliedUndef) for m in matrices)


def _compile(
    args: Sequence[sp.Symbol], blocks: Sequence[sp.Matrix], functions: bool = True
) -> Evaluator:
    """Lambdify a list of matrices with common subexpressions shared, broadcast over poses.
    ``functions``: whether the blocks may hold undefined functions (``_undefined`` of what
    they derive from); where not, lambdify is spared its walk over every node of every
    expression looking for implemented functions (~0.2 s per block list of tetra2dof)."""
    import sympy as sp

    flat = [sp.sympify(e) for b in blocks for e in b]
    varying = [j for j, e in enumerate(flat) if not e.is_number]
    exprs = [flat[j] for j in varying]

    shared: list = []  # sympy's cse of exprs, once for both modules (numpy, math)

    def cse(e: list) -> tuple:
        if not shared:
            shared.append(sp.cse(e, list=False))
        return shared[0]

    def lambdify(module: str) -> dict:
        fn = sp.lambdify(list(args), exprs, modules=module, cse=cse, use_imps=functions)
        try:
            return _generated(fn)
        except (TypeError, OSError):  # not data: kept as the function itself
            return dict(function=fn.__name__, callable=fn)

    spec = dict(
        template=[float(e) if e.is_number else 0.0 for e in flat],
        varying=varying,
        shapes=[list(b.shape) for b in blocks],
        code={},
    )
    spec["code"]["numpy"] = lambdify("numpy")
    return Evaluator(spec, lambdify)


@dataclass
class Mechanism:
    """A mechanism in the paper's form (eq. 1), with everything the estimators need.

    Parameters
    ----------
    name: registry name, e.g. ``"tetra2dof"``.
    p, q_a, q_c: sympy symbols of the pose, actuated and non-actuated joints.
    parameters: geometry parameters g, in order (default set and optional extras).
    g: sympy symbols of all parameters, in the order of ``parameters``.
    f_c: loop closure, a column Matrix in (p, q_a, q_c, g).
    f_s: metrology, a column Matrix in (p, g).
    actuator_names, sensor_names: reading (CSV column) names, q_a then q_s.
    actuator_ranges: (n_a, 2) reference range of each actuator (grids, designs).
    actuator_limits: (n_a, 2) travel limits: readings outside are not reachable.
    p0, q_c0: nominal pose and non-actuated joints, where the Newton iterations start from
        (the forward transform from a first-order prediction about them).
    length_unit: the unit of lengths in readings and parameters (``mm``, or ``m`` for URDF
        models); readings files are in this unit.
    reading_units: the unit of each reading (``length_unit`` or ``rad``), in reading order;
        declared, it lets a measurement file in another length unit be converted on load.
    groups: reading groups of the noise model, name -> reading names (variance components,
        one sigma each); default: ``actuators`` and ``sensors``.
    tracked_points: name -> the 2 or 3 sensor readings that are one point's
        coordinates (a tracker's target, a marker, a camera's image point): their errors are
        reported as distances (``redcal.estimation.pointerror``); default none.
    spec: how the model was loaded (``load_model``), so that a result file can re-open it.
    gauges: name -> function of g giving an (n_g, k) basis of parameter directions that no
        reading can see because they only re-choose a frame (e.g. the hexapod's platform
        frame); the identifiability report names null directions that lie in them.
    parameter_sets: named candidate free-parameter sets (model selection), name -> names.
    start: readings (K, n_q) -> a starting geometry (e.g. a base frame found by rigid
        registration), used where no start is given.
    pose_start: actuator readings q_a (K, n_a) -> the forward transform's starting poses
        (K, n_p), e.g. the joints themselves for a serial chain whose pose is its joint
        configuration (default: the first-order prediction from p0, see
        ``transforms.start``).
    """

    name: str
    p: tuple[sp.Symbol, ...]
    q_a: tuple[sp.Symbol, ...]
    q_c: tuple[sp.Symbol, ...]
    parameters: tuple[Parameter, ...]
    g: tuple[sp.Symbol, ...]
    f_c: sp.Matrix
    f_s: sp.Matrix
    actuator_names: tuple[str, ...]
    sensor_names: tuple[str, ...]
    actuator_ranges: np.ndarray
    actuator_limits: np.ndarray
    p0: np.ndarray
    q_c0: np.ndarray
    description: str = ""
    tool: sp.Matrix | None = None  # a point of interest in W, in (p, g): the task of design
    scenario: dict | None = None  # reference experiment: deviation, sigma_a, sigma_s, grid
    length_unit: str = "mm"
    reading_units: tuple[str, ...] | None = None
    groups: dict[str, tuple[str, ...]] | None = None
    tracked_points: dict[str, tuple[str, ...]] | None = None
    spec: str | None = None
    gauges: dict[str, Callable[[np.ndarray], np.ndarray]] | None = None
    parameter_sets: dict[str, tuple[str, ...]] | None = None
    start: Callable[[np.ndarray], np.ndarray] | None = None
    pose_start: Callable[[np.ndarray], np.ndarray] | None = None
    _compiled: Compiled | None = field(default=None, repr=False)
    _tool: Callable | None = field(default=None, repr=False)
    _fingerprint: str | None = field(default=None, repr=False)
    _start: tuple | None = field(default=None, repr=False)  # transforms.start's map
    # derived from the definition, per object (init=False: dataclasses.replace starts afresh)
    _symbolic: tuple | None = field(default=None, init=False, repr=False)  # symbolic_blocks
    _kernel: dict = field(default_factory=dict, init=False, repr=False)  # kernel.py's state
    _texts: dict = field(default_factory=dict, init=False, repr=False)  # _srepr's

    def __post_init__(self) -> None:
        self.actuator_ranges = np.asarray(self.actuator_ranges, float).reshape(-1, 2)
        self.actuator_limits = np.asarray(self.actuator_limits, float).reshape(-1, 2)
        self.p0 = np.asarray(self.p0, float)
        self.q_c0 = np.asarray(self.q_c0, float)
        self._check_equations()
        if self.actuator_ranges.shape[0] != self.n_a:
            raise InputError(
                f"mechanism {self.name}: actuator_ranges sizes disagree "
                f"({self.n_a} vs {self.actuator_ranges.shape[0]})"
            )
        if self.reading_units is not None and len(self.reading_units) != len(self.reading_names):
            raise InputError(
                f"mechanism {self.name}: reading_units names {len(self.reading_units)} units "
                f"for {len(self.reading_names)} readings"
            )
        if self.groups is not None:
            named = [r for names in self.groups.values() for r in names]
            if sorted(named) != sorted(self.reading_names):
                raise InputError(
                    f"mechanism {self.name}: groups must name every reading once, got {named}"
                )
        for point, names in (self.tracked_points or {}).items():
            if len(names) not in (2, 3) or not set(names) <= set(self.sensor_names):
                raise InputError(
                    f"mechanism {self.name}: point {point} must name 2 or 3 of the sensor "
                    f"readings ({', '.join(self.sensor_names)}), got {list(names)}"
                )
        if self.n_fc < self.n_p + self.n_c:
            raise InputError(
                f"mechanism {self.name}: f_c has {self.n_fc} loop-closure equation(s) for "
                f"{self.n_p + self.n_c} unknowns ({self.n_p} of the pose p, {self.n_c} of the "
                "passive joints q_c): the pose of a given actuator setting is not determined; "
                "f_c needs at least one equation per unknown"
            )
        if self.dof < 1:
            raise InputError(f"mechanism {self.name}: loop closure leaves {self.dof} DoF")

    def _check_equations(self) -> None:
        """The symbols and expressions agree with the names and start values (sizes), and
        f_s depends on p and g only (eq. 1)."""
        sizes = {
            "p": (len(self.p), self.p0.size),
            "q_c": (len(self.q_c), self.q_c0.size),
            "q_a": (len(self.q_a), len(self.actuator_names)),
            "g": (len(self.g), len(self.parameters)),
            "f_s": (self.f_s.shape[0], len(self.sensor_names)),
        }
        for what, (a, b) in sizes.items():
            if a != b:
                raise InputError(f"mechanism {self.name}: {what} sizes disagree ({a} vs {b})")
        free = self.f_s.free_symbols - set(self.p) - set(self.g)
        if free:
            raise InputError(f"mechanism {self.name}: f_s depends on {sorted(map(str, free))}")

    # sizes -------------------------------------------------------------------------
    @property
    def n_p(self) -> int:
        return self.p0.size

    @property
    def n_a(self) -> int:
        return len(self.actuator_names)

    @property
    def n_c(self) -> int:
        return self.q_c0.size

    @property
    def n_s(self) -> int:
        return len(self.sensor_names)

    @property
    def n_g(self) -> int:
        return len(self.parameters)

    @property
    def n_fc(self) -> int:
        return self.f_c.shape[0]

    @property
    def n_q(self) -> int:
        """Readings per pose, n_a + n_s."""
        return self.n_a + self.n_s

    @property
    def dof(self) -> int:
        """Degrees of freedom of the motion: unknowns (p, q_a, q_c) less loop closures."""
        return self.n_p + self.n_a + self.n_c - self.n_fc

    @property
    def redundancy(self) -> int:
        """Redundant equations per pose: readings less DoF."""
        return self.n_q - self.dof

    @property
    def reading_names(self) -> tuple[str, ...]:
        return self.actuator_names + self.sensor_names

    @property
    def reading_groups(self) -> dict[str, tuple[str, ...]]:
        """Reading groups of the noise model (name -> reading names), in reading order."""
        if self.groups is not None:
            return {k: tuple(v) for k, v in self.groups.items()}
        return {"actuators": self.actuator_names, "sensors": self.sensor_names}

    @property
    def point_columns(self) -> dict[str, np.ndarray]:
        """Tracked points (``tracked_points``), name -> the indices of their readings in q_s."""
        index = {s: i for i, s in enumerate(self.sensor_names)}
        return {k: np.array([index[s] for s in v]) for k, v in (self.tracked_points or {}).items()}

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(par.name for par in self.parameters)

    @property
    def default_names(self) -> tuple[str, ...]:
        """The default parameter set: all but the optional extras."""
        return tuple(par.name for par in self.parameters if not par.extra)

    @property
    def nominal(self) -> np.ndarray:
        return np.array([par.nominal for par in self.parameters])

    @property
    def tolerances(self) -> np.ndarray:
        return np.array([par.tolerance for par in self.parameters])

    def index(self, names: Sequence[str]) -> np.ndarray:
        """Positions of parameter names in g; unknown names raise KeyError naming them."""
        lookup = {n: i for i, n in enumerate(self.parameter_names)}
        unknown = [n for n in names if n not in lookup]
        if unknown:
            raise UnknownNameError(
                f"unknown parameter(s) {', '.join(unknown)} for model {self.name}; "
                f"known: {', '.join(self.parameter_names)}"
            )
        return np.array([lookup[n] for n in names], dtype=int)

    @property
    def fingerprint(self) -> str:
        """SHA-256 of what defines the model: its symbols, expressions (f_c, f_s, tool),
        parameters (name, nominal, unit, tolerance) and reading names. Result and state
        files record it, so that they are re-opened only with the model they came from."""
        if self._fingerprint is None:
            import hashlib

            import sympy as sp

            parts = [
                self.name,
                *(sp.srepr(s) for s in (*self.p, *self.q_a, *self.q_c, *self.g)),
                self._srepr("f_c"),
                self._srepr("f_s"),
                "" if self.tool is None else self._srepr("tool"),
                *(
                    f"{q.name}|{q.nominal!r}|{q.unit}|{q.tolerance!r}|{q.extra}"
                    for q in self.parameters
                ),
                *self.reading_names,
            ]
            self._fingerprint = hashlib.sha256("\n".join(parts).encode()).hexdigest()
        return self._fingerprint

    def block_definition(self) -> str:
        """What the blocks of eq. 1-2 are a function of, as text: the arguments (p, q_a,
        q_c, g) and f_c, f_s (the compiled kernel's cache key; not ``fingerprint``, which a
        changed copy of a model may carry over)."""
        import sympy as sp

        if "definition" not in self._texts:
            definition = "|".join(sp.srepr(e) for e in (self.p, self.q_a, self.q_c, self.g))
            definition += f"|{self._srepr('f_c')}|{self._srepr('f_s')}"
            self._texts["definition"] = definition
        return self._texts["definition"]

    def _srepr(self, name: str) -> str:
        """``sp.srepr`` of the expression field ``name`` (f_c, f_s, tool), printed once per
        object and once per matrix (a tool point may be f_s itself): the fingerprint and the
        kernel's key both hold f_c and f_s (~0.1 s each for tetra2dof's)."""
        if name not in self._texts:
            import sympy as sp

            value = getattr(self, name)
            same = [
                k for k in ("f_c", "f_s", "tool") if k in self._texts and getattr(self, k) is value
            ]
            self._texts[name] = self._texts[same[0]] if same else sp.srepr(value)
        return self._texts[name]

    def undefined_functions(self) -> bool:
        """Whether f_c or f_s holds undefined functions (blocks evaluated numerically)."""
        return _undefined(self.f_c, self.f_s)

    # compiled model (eq. 1-2) ------------------------------------------------------
    def symbolic_blocks(self) -> tuple[tuple[sp.Symbol, ...], list[sp.Matrix], list[sp.Matrix]]:
        """The arguments (p, q_a, q_c, g) and the blocks of eq. 1-2 as sympy matrices: CORE
        (f_c, f_s, A_c, B_a, B_c, A_s) and PARAM (L_c, L_s), in order (derived once: the
        numpy evaluators and the compiled kernel's both start from them)."""
        if self._symbolic is not None:
            return self._symbolic
        args = (*self.p, *self.q_a, *self.q_c, *self.g)
        core = [
            self.f_c,
            self.f_s,
            _jacobian(self.f_c, self.p),
            _jacobian(self.f_c, self.q_a),
            _jacobian(self.f_c, self.q_c),
            _jacobian(self.f_s, self.p),
        ]
        self._symbolic = (args, core, [_jacobian(self.f_c, self.g), _jacobian(self.f_s, self.g)])
        return self._symbolic

    @property
    def compiled(self) -> Compiled:
        if self._compiled is None:
            args, core, param = self.symbolic_blocks()
            functions = self.undefined_functions()
            self._compiled = Compiled(
                _compile(args, core, functions), _compile(args, param, functions)
            )
        return self._compiled

    def _columns(self, p, q_a, q_c, g) -> tuple[list[np.ndarray], int]:
        p, q_a, q_c = (np.atleast_2d(np.asarray(v, float)) for v in (p, q_a, q_c))
        K = p.shape[0]
        g = np.asarray(g, float)
        if g.shape[-1] != self.n_g:
            raise InputError(f"g has {g.shape[-1]} entries, model {self.name} has {self.n_g}")
        if K == 1 and g.size == self.n_g:  # one pose: plain floats, as the scalar code takes
            return [*p.ravel().tolist(), *q_a.ravel().tolist(), *q_c.ravel().tolist()] + (
                g.ravel().tolist()
            ), 1
        gcols = list(g.T) if g.ndim == 2 else list(g)
        cols = [*p.T, *q_a.reshape(K, -1).T, *q_c.reshape(K, -1).T, *gcols]
        return cols, K

    @staticmethod
    def _named(blocks: list[np.ndarray], names: tuple[str, ...]) -> dict[str, np.ndarray]:
        out = dict(zip(names, blocks, strict=True))
        for f in ("f_c", "f_s"):  # column blocks -> (K, rows)
            if f in out:
                out[f] = out[f][..., 0]
        return out

    def evaluate(self, p, q_a, q_c, g) -> dict[str, np.ndarray]:
        """f_c (K, n_fc), f_s (K, n_s), A_c, B_a, B_c, A_s (K, rows, cols) of eq. 1-2."""
        return self._named(self.compiled.core(*self._columns(p, q_a, q_c, g)), CORE)

    def evaluate_param(self, p, q_a, q_c, g) -> dict[str, np.ndarray]:
        """L_c (K, n_fc, n_g) and L_s (K, n_s, n_g) of eq. 2."""
        return self._named(self.compiled.param(*self._columns(p, q_a, q_c, g)), PARAM)

    def evaluate_all(self, p, q_a, q_c, g) -> dict[str, np.ndarray]:
        """``evaluate`` and ``evaluate_param`` at one point (a model whose blocks share work
        overrides this: a URDF chain is walked once)."""
        return dict(self.evaluate(p, q_a, q_c, g), **self.evaluate_param(p, q_a, q_c, g))

    def evaluate_tool(self, p, g) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tool point t(p, g) (K, n_t) and its Jacobians dt/dp, dt/dg (K, n_t, .)."""
        if self._tool is None:
            if self.tool is None:
                raise InputError(f"model {self.name} declares no tool point")
            t = self.tool
            blocks = [t, _jacobian(t, self.p), _jacobian(t, self.g)]
            args = (*self.p, *self.q_a, *self.q_c, *self.g)
            self._tool = _compile(args, blocks, _undefined(t))
        p = np.atleast_2d(np.asarray(p, float))
        K = p.shape[0]
        cols, K = self._columns(p, np.zeros((K, self.n_a)), np.zeros((K, self.n_c)), g)
        t, T_p, T_g = self._tool(cols, K)
        return t[..., 0], T_p, T_g

    def true_geometry(self) -> np.ndarray:
        """Nominal plus the reference scenario's deviations (the demo's true geometry)."""
        dev = (self.scenario or {}).get("deviation", {})
        g = self.nominal.copy()
        if dev:
            g[self.index(list(dev))] += list(dev.values())
        return g

    def geometry(self, values: dict[str, float] | None = None) -> np.ndarray:
        """Full g vector: nominal values overridden by ``values`` (names checked)."""
        g = self.nominal.copy()
        if values:
            g[self.index(list(values))] = list(values.values())
        return g


# the model cache's entries ------------------------------------------------------------------
SYMBOLIC = ("p", "q_a", "q_c", "g", "f_c", "f_s", "tool")  # sympy fields, made on first use
DATA = (  # the fields a cache entry holds as they are (JSON)
    "name",
    "actuator_names",
    "sensor_names",
    "description",
    "scenario",
    "length_unit",
    "reading_units",
    "groups",
    "tracked_points",
    "spec",
    "parameter_sets",
)


CALLABLES = ("start", "pose_start")  # functions of g or q: not data


def cache_entry(model: Mechanism) -> dict | None:
    """What ``cached_mechanism`` needs of ``model`` as JSON data: the names, sizes, nominal
    values, tolerances, reference scenario, fingerprint, the kernel's key text and the
    generated code of the blocks of eq. 1-2 (numpy and math) and of the tool point. None
    where the model holds what data cannot carry: functions (start, pose_start, a gauge
    that is not a ``gauges.Gauge``), a subclass's own evaluation, or generated code using
    names not from numpy or math."""
    from redcal.estimation.gauges import Gauge

    if type(model) is not Mechanism or any(getattr(model, c) is not None for c in CALLABLES):
        return None
    gauges = model.gauges or {}
    if not all(isinstance(gauge, Gauge) for gauge in gauges.values()):
        return None
    evaluators = {"core": model.compiled.core, "param": model.compiled.param}
    if model.tool is not None:
        model.evaluate_tool(model.p0[None, :], model.nominal)  # makes model._tool
        evaluators["tool"] = model._tool
    specs = {}
    for key, ev in evaluators.items():
        for module in ("numpy", "math"):
            if "callable" in ev.code(module):
                return None
        specs[key] = ev.spec
    return dict(
        fields={k: getattr(model, k) for k in DATA if k != "scenario"}
        | {"scenario": _data(model.scenario)},
        parameters=[asdict(q) for q in model.parameters],
        arrays={
            k: getattr(model, k).tolist()
            for k in ("actuator_ranges", "actuator_limits", "p0", "q_c0")
        },
        gauges={name: gauge.to_dict() for name, gauge in gauges.items()},
        n_fc=model.n_fc,
        fingerprint=model.fingerprint,
        definition=model.block_definition(),
        undefined=model.undefined_functions(),
        evaluators=specs,
    )


def _data(value: object) -> object:
    """``value`` (a scenario: dicts, lists, numbers, arrays) as JSON data, an array tagged
    (``_value`` makes it again); TypeError for what JSON would not give back as it was
    (a tuple, a key that is not a string: then the model is not cached)."""
    if isinstance(value, np.ndarray):
        return {"ndarray": value.tolist(), "dtype": value.dtype.str}
    if isinstance(value, tuple) or (
        isinstance(value, dict) and not all(isinstance(k, str) for k in value)
    ):
        raise TypeError(f"{value!r} does not come back from JSON as it was")
    if isinstance(value, dict):
        return {k: _data(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_data(v) for v in value]
    return value


def _value(data: object) -> object:
    if isinstance(data, dict) and set(data) == {"ndarray", "dtype"}:
        return np.array(data["ndarray"], dtype=data["dtype"])
    if isinstance(data, dict):
        return {k: _value(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_value(v) for v in data]
    return data


def _tuples(value: dict | None) -> dict | None:
    return None if value is None else {k: tuple(v) for k, v in value.items()}


def cached_mechanism(entry: dict, rebuild: Callable[[], Mechanism]) -> CachedMechanism:
    """The Mechanism of a cache entry (``cache_entry``, with the forward transform's start
    map ``cache.cached_build`` adds), its generated code made into functions at once (so
    that a damaged entry fails here, not in a fit); ``rebuild`` builds the model anew (with
    sympy) where its symbolic fields are asked for."""
    from redcal.estimation.gauges import Gauge

    f = entry["fields"]
    model = CachedMechanism(
        name=f["name"],
        p=None,
        q_a=None,
        q_c=None,
        parameters=tuple(Parameter(**q) for q in entry["parameters"]),
        g=None,
        f_c=None,
        f_s=None,
        actuator_names=tuple(f["actuator_names"]),
        sensor_names=tuple(f["sensor_names"]),
        **entry["arrays"],
        description=f["description"],
        scenario=_value(f["scenario"]),
        length_unit=f["length_unit"],
        reading_units=None if f["reading_units"] is None else tuple(f["reading_units"]),
        groups=_tuples(f["groups"]),
        tracked_points=_tuples(f["tracked_points"]),
        spec=f["spec"],
        parameter_sets=_tuples(f["parameter_sets"]),
        gauges={k: Gauge(**v) for k, v in entry.get("gauges", {}).items()} or None,
        _start=tuple(np.array(a, float) for a in entry["start"]) if "start" in entry else None,
        rebuild=rebuild,
        entry=entry,
    )
    for ev in (model._compiled.core, model._compiled.param, model._tool):
        if ev is not None:
            ev.function("numpy"), ev.function("math")
    return model


@dataclass
class CachedMechanism(Mechanism):
    """A Mechanism from the model cache (``cached_mechanism``), made without sympy: its
    names, sizes, nominal values, tolerances and the numeric evaluators of eq. 1-2 (and of
    the tool point) come from the entry, so a run that evaluates the model numerically
    gives the numbers the freshly built model gives (the same generated code). The sympy
    fields (``SYMBOLIC``) are those of ``rebuild()``, the model built anew where they are
    first asked for (a symbolic output, a sensor subset, a kernel cache miss)."""

    rebuild: Callable[[], Mechanism] | None = field(default=None, repr=False, compare=False)
    entry: dict | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.__dict__.get("f_c") is not None:  # given its equations (dataclasses.replace,
            self.entry = self.rebuild = None  # maybe changed): a Mechanism like any other
        if self.entry is None:
            super().__post_init__()
            return
        for name in SYMBOLIC:  # made on first use (__getattr__)
            self.__dict__.pop(name, None)
        super().__post_init__()
        evaluators = self.entry["evaluators"]
        self._fingerprint = self.entry["fingerprint"]
        self._compiled = Compiled(Evaluator(evaluators["core"]), Evaluator(evaluators["param"]))
        if "tool" in evaluators:
            self._tool = Evaluator(evaluators["tool"])

    def __getattr__(self, name: str):
        """The symbolic fields (SYMBOLIC), from the model built anew; called only where an
        attribute is not found (so never again for them once made)."""
        if name not in SYMBOLIC or self.__dict__.get("rebuild") is None:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        model = self.rebuild()
        if model.fingerprint != self.fingerprint:  # the cache's key missed a change
            raise RuntimeError(f"model {self.name}: the cached model is not the model built")
        self.__dict__.update({k: getattr(model, k) for k in SYMBOLIC})
        return self.__dict__[name]

    def _check_equations(self) -> None:
        """Checked where the entry was made (else as any Mechanism's)."""
        if self.entry is None:
            super()._check_equations()

    @property
    def n_fc(self) -> int:
        return super().n_fc if self.entry is None else self.entry["n_fc"]

    def block_definition(self) -> str:
        return super().block_definition() if self.entry is None else self.entry["definition"]

    def undefined_functions(self) -> bool:
        return super().undefined_functions() if self.entry is None else self.entry["undefined"]
