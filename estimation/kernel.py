"""The compiled per-pose kernel and the switch between it and the numpy path.

The kernel (``_kernel.c``, an optional C extension built at install) runs the whole per-pose
loop of ``redundancy.redundancy`` in one compiled routine: the forward transform's Newton
iterations (eq. 12-13), eq. 14's sensitivity from the last factorisation, the inverse
transform with a finite M_c (eq. 4-6), eq. 9's inverse Jacobians and H (eq. 20). The model
blocks of eq. 1-2 come from sympy through symengine's LLVM ``Lambdify``, compiled in-process
(no C compiler needed at run time) and handed to the kernel as C function pointers.

Which path runs: ``kernel=`` where the library takes it, else ``REDCAL_KERNEL`` in the
environment, ``auto`` (default: compiled where it can be had, numpy otherwise), ``compiled``
(an InputError saying why where it cannot) or ``numpy`` (the test oracle). One log line
(logger ``redcal.kernel``) says which is used: INFO, or WARNING where the compiled kernel was
not built or symengine has no LLVM (then everything runs on numpy).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import logging
import os
import pickle
import platform
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from redcal.estimation.errors import InputError
from redcal.estimation.mechanism import Mechanism

KERNELS = ("auto", "compiled", "numpy")
log = logging.getLogger("redcal.kernel")


class _Spec(ctypes.Structure):
    """rc_spec of _kernel.c."""

    _fields_ = [
        *((n, ctypes.c_int) for n in ("n_p", "n_a", "n_c", "n_s", "n_fc", "n_g")),
        *((n, ctypes.c_int) for n in ("ml", "finite_mc", "jacobians", "max_iter")),
        ("xtol", ctypes.c_double),
        ("etol", ctypes.c_double),
        *((n, ctypes.c_void_p) for n in ("core", "param", "core_user", "param_user")),
        *((n, ctypes.c_void_p) for n in ("W", "W_s", "W_c", "E_c", "E_r")),
        ("start", ctypes.c_int),
        *((n, ctypes.c_void_p) for n in ("st_qa0", "st_x0", "st_M")),
    ]


_P = ctypes.c_void_p


@dataclass
class _Library:
    fn: ctypes._CFuncPtr | None  # rc_redundancy
    reason: str  # why it cannot be had ("" when it can)
    chain: ctypes._CFuncPtr | None = None  # rc_chain_eval


_LIB: list[_Library] = []


def _library() -> _Library:
    """The C kernel's entry point, loaded once, or the reason it cannot be had."""
    if _LIB:
        return _LIB[0]
    try:
        from redcal.estimation import _kernel
    except ImportError as exc:
        lib = _Library(None, f"not built or not importable ({exc})")
    else:
        fn = ctypes.CDLL(_kernel.__file__).rc_redundancy
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.POINTER(_Spec), ctypes.c_long, _P, _P, ctypes.c_long, _P]
        fn.argtypes += [ctypes.c_int, _P, _P]
        lib = _Library(fn, "", ctypes.CDLL(_kernel.__file__).rc_chain_eval)
    _LIB.append(lib)
    return lib


@functools.cache
def _llvm_missing() -> str:
    """Why symengine's LLVM backend, which compiles a sympy model's blocks, cannot be had
    ("" when it can); asked only for such models: a URDF chain runs on the kernel's own
    chain evaluator and never imports symengine."""
    try:
        import symengine as se
    except ImportError as exc:
        return f"symengine not importable ({exc})"
    try:
        se.Lambdify([se.Symbol("x")], [se.Symbol("x")], backend="llvm")
    except (RuntimeError, ValueError):
        return "symengine was built without LLVM"
    return ""


def choice(kernel: str | None = None) -> str:
    """The kernel asked for: ``kernel`` if given, else REDCAL_KERNEL, else ``auto``."""
    source = "kernel"
    if kernel is None:
        kernel, source = os.environ.get("REDCAL_KERNEL", "auto") or "auto", "REDCAL_KERNEL"
    if kernel not in KERNELS:
        raise InputError(f"{source}={kernel!r}: choose one of {', '.join(KERNELS)}")
    return kernel


def _chain(model: Mechanism):
    """The model's ``urdf.Kinematics`` where it is a URDF chain, else None. A model is a
    ``SerialChain`` only where its module has been imported: it is not imported for the
    check (the URDF package, ~0.03 s of a cached sympy model's run)."""
    chain = sys.modules.get("redcal.estimation.urdf.chain")
    if type(model) is Mechanism or chain is None:
        return None
    return model.kinematics if isinstance(model, chain.SerialChain) else None


def unsupported(model: Mechanism) -> str:
    """Why the compiled kernel cannot run this model ("" when it can): models whose f_c and
    f_s are closed-form sympy (compiled from them, whatever evaluator the class has, e.g. a
    sensor subset's sliced parent) and URDF chains (points or the tip pose measured). Kept per model
    object, as the compiled blocks and the plans are (``Mechanism._kernel``)."""
    state = model._kernel
    if "unsupported" not in state:
        state["unsupported"] = _unsupported(model)
    return state["unsupported"]


def _compiles(model: Mechanism) -> str:
    """ "" where the model's blocks compile (they are then kept), else why not (e.g. a sympy
    function that symengine's LLVM backend does not take); asked once per model."""
    try:
        blocks(model)
    except (RuntimeError, NotImplementedError, TypeError, ValueError) as exc:
        model._kernel["unsupported"] = f"symengine could not compile model {model.name}: {exc}"
        return model._kernel["unsupported"]
    return ""


def _unsupported(model: Mechanism) -> str:
    if _chain(model) is not None:
        n_pts = len(model.kinematics.tool0)
        if (model.n_s, n_pts) != ((6, 1) if model.measure == "pose" else (3 * n_pts, n_pts)):
            return f"URDF chain {model.name} names {model.n_s} sensors for its measurement"
    elif model.undefined_functions():
        return f"model {model.name} evaluates its blocks numerically (f_c, f_s not closed-form)"
    if model.n_fc < model.n_a + model.n_c:
        return f"model {model.name} has fewer loop closures than joints"
    return ""


_SAID: set[str] = set()


def _say(line: str, level: int = logging.INFO) -> None:
    if line not in _SAID:
        _SAID.add(line)
        log.log(level, line)


def use_compiled(model: Mechanism, kernel: str | None = None) -> bool:
    """Whether the compiled kernel runs this model; ``compiled`` where it cannot be had
    raises InputError with the reason. Says once which kernel is used."""
    kernel = choice(kernel)
    if kernel == "numpy":
        _say("redcal: kernel numpy (asked for)")
        return False
    missing = _library().reason or (_llvm_missing() if _chain(model) is None else "")
    reason = missing or unsupported(model) or _compiles(model)
    if reason:
        if kernel == "compiled":
            raise InputError(f"the compiled kernel cannot be had: {reason}")
        _say(f"redcal: kernel numpy ({reason})", logging.WARNING if missing else logging.INFO)
        return False
    blocks = "symengine LLVM model blocks" if _chain(model) is None else "its URDF chain evaluator"
    _say(f"redcal: kernel compiled (C with {blocks})")
    return True


# the model blocks, compiled by LLVM ---------------------------------------------------
@dataclass
class Blocks:
    """The LLVM-compiled CORE and PARAM blocks of one model (kept alive with their pointers)."""

    core: object  # what the pointers point into: LLVM Lambdify objects or rc_chain structs
    param: object
    pointers: tuple[int, int, int, int]  # core fn, param fn, core user data, param user data


def _cpu() -> str:
    """What LLVM compiled for: the machine, and the CPU's model and flags where known."""
    info = ""
    try:
        text = Path("/proc/cpuinfo").read_text()
        info = "".join(
            line for line in text.splitlines(True) if line.startswith(("model name", "flags"))
        )
        info = "".join(dict.fromkeys(info.splitlines(True)))  # one CPU's lines
    except OSError:
        pass
    return f"{platform.machine()}|{platform.processor()}|{info}"


def cache_dir() -> Path | None:
    """The user's private cache folder for compiled blocks (0700, owned by the user), or
    None where it cannot be made so (then nothing is cached on disk)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    d = Path(base) / "redcal" / "kernel"
    try:
        d.mkdir(parents=True, exist_ok=True, mode=0o700)
        st = d.stat()
    except OSError:
        return None
    if st.st_uid != os.getuid() or st.st_mode & 0o077:
        return None
    return d


def _cache_key(model: Mechanism) -> str:
    import symengine as se

    versions = f"symengine {se.__version__}|python {platform.python_version()}"
    text = f"{model.block_definition()}|{_cpu()}|{versions}|{_code()}"
    return hashlib.sha256(text.encode()).hexdigest()


@functools.cache
def _code() -> str:
    """A hash of the code that lays the blocks out (this module and ``symbolic_blocks``):
    another redcal's entry for the same model is not this one's."""
    from redcal.estimation import mechanism

    h = hashlib.sha256()
    for module in (__file__, mechanism.__file__):
        h.update(Path(module).read_bytes())
    return h.hexdigest()


def _compile(model: Mechanism) -> tuple[object, object]:
    import symengine as se

    args, core, param = model.symbolic_blocks()
    sargs = [se.sympify(a) for a in args]

    def llvm(blocks):
        flat = [se.sympify(e) for b in blocks for e in b]
        return se.Lambdify(sargs, flat, backend="llvm", cse=True)

    return llvm(core), llvm(param)


def _load_or_compile(model: Mechanism) -> tuple[object, object]:
    """From the private disk cache where it holds this model for this CPU, else compiled
    and written there atomically (a temporary file renamed into place)."""
    d = cache_dir()
    path = None if d is None else d / f"{_cache_key(model)}.pickle"
    if path is not None and path.is_file():
        st = path.stat()
        if st.st_uid == os.getuid() and not st.st_mode & 0o077:
            try:
                with path.open("rb") as f:
                    return pickle.load(f)  # our own file in a folder only we can write
            except Exception as exc:  # a stale or truncated entry: compile again
                log.debug("redcal: kernel cache entry %s not used (%s)", path, exc)
    blocks = _compile(model)
    if path is not None:
        try:
            fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-")
            with os.fdopen(fd, "wb") as f:
                pickle.dump(blocks, f)
            os.replace(tmp, path)
        except (OSError, pickle.PicklingError) as exc:
            log.debug("redcal: kernel cache not written (%s)", exc)
    return blocks


class _Chain(ctypes.Structure):
    """rc_chain of _kernel.c: a URDF chain as the kernel's chain evaluator takes it."""

    _fields_ = [
        *((n, ctypes.c_int) for n in ("n_el", "n_pts", "n_a", "n_g", "which", "pose")),
        *((n, ctypes.c_void_p) for n in ("el_int", "el", "tool_idx", "tool0")),
    ]


_JOINT_TYPES = {"fixed": 0, "revolute": 1, "continuous": 1, "prismatic": 2}


def _chain_blocks(model: Mechanism, kin) -> Blocks:
    """The compiled chain evaluator (rc_chain_eval) set up for one URDF chain: its elements'
    types, columns in p and g (-1: a constant) and constants, and the measured points."""

    def cols(idx):
        return [-1, -1, -1] if idx is None else list(idx)

    ints = np.array(
        [
            [_JOINT_TYPES[e.type], -1 if e.q is None else e.q, -1 if e.offset is None else e.offset]
            + cols(e.xyz)
            + cols(e.rpy)
            for e in kin.elements
        ],
        np.intc,
    )
    dbl = np.array([[*e.xyz0, *e.rpy0, *e.axis] for e in kin.elements], float)
    tool_idx = np.array([cols(idx) for idx in kin.tool], np.intc).reshape(-1, 3)
    tool0 = np.ascontiguousarray(kin.tool0, float)
    arrays = (ints, dbl, tool_idx, tool0)
    n = (len(kin.elements), len(tool0), model.n_a, model.n_g)
    pose = int(model.measure == "pose")
    chains = [_Chain(*n, which, pose, *(a.ctypes.data for a in arrays)) for which in (0, 1)]
    fn = ctypes.cast(_library().chain, ctypes.c_void_p).value
    user = [ctypes.addressof(c) for c in chains]
    return Blocks(chains, arrays, (fn, fn, *user))


def blocks(model: Mechanism) -> Blocks:
    """The model's compiled blocks, once per model object (from the disk cache where it
    holds them)."""
    state = model._kernel
    if "blocks" not in state and _chain(model) is not None:
        state["blocks"] = _chain_blocks(model, _chain(model))
    if "blocks" not in state:
        core, param = _load_or_compile(model)
        (cf, cu), (pf, pu) = core.as_ctypes(), param.as_ctypes()
        ptr = [ctypes.cast(a, ctypes.c_void_p).value for a in (cf, pf, cu, pu)]
        state["blocks"] = Blocks(core, param, tuple(ptr))
    return state["blocks"]


# one call --------------------------------------------------------------------------------
@dataclass
class Plan:
    """Everything constant across calls of one problem: sizes, whiteners, eq. 14's constant
    right-hand sides, the block pointers, as the kernel takes them."""

    spec: _Spec
    keep: tuple  # arrays the spec points into
    n_x: int


def _ptr(a: np.ndarray | None) -> int | None:
    return None if a is None else a.ctypes.data


def plan(
    model: Mechanism,
    Sigma_as: np.ndarray,
    form: str,
    M_c: np.ndarray | None,
    jacobians: bool,
    max_iter: int = 50,
    xtol: float = 1e-9,
) -> Plan:
    """The kernel's setup for one model, noise model and form (cached: an online update
    calls it for every pose)."""
    from redcal.estimation.transforms import ETOL, whitener

    Sigma_as = np.asarray(Sigma_as, float)
    M_c = None if M_c is None else np.asarray(M_c, float)
    key = (
        Sigma_as.tobytes(),
        Sigma_as.shape,
        form,
        None if M_c is None else (M_c.tobytes(), M_c.shape),
        jacobians,
        max_iter,
        xtol,
    )
    plans = model._kernel.setdefault("plans", {})
    if key in plans:
        return plans[key]
    n_a, n_s, n_fc, n_q = model.n_a, model.n_s, model.n_fc, model.n_q
    W = whitener(Sigma_as, "Sigma_as")
    W_s = whitener(Sigma_as[n_a:, n_a:], "Sigma_s")
    W_c = None if M_c is None else np.ascontiguousarray(np.linalg.cholesky(M_c).T)
    ml = form == "ml"
    # eq. 14's right-hand sides for the columns of [L_c; L_s] (transforms._forward_parts)
    if ml:
        E_c = np.eye(n_fc, n_fc + n_s)
        E_r = np.hstack([np.zeros((n_q, n_fc)), W[:, n_a:]])
    elif W_c is None:
        E_c, E_r = np.eye(n_fc, n_fc + n_s), np.hstack([np.zeros((n_s, n_fc)), W_s])
    else:
        E_c = None
        E_r = np.block([[W_c, np.zeros((n_fc, n_s))], [np.zeros((n_s, n_fc)), W_s]])
    st = _start(model)
    arrays = [
        None if a is None else np.ascontiguousarray(a, float)
        for a in (W, W_s, W_c, E_c, E_r, *st[1:])
    ]
    b = blocks(model)
    spec = _Spec(
        model.n_p,
        n_a,
        model.n_c,
        n_s,
        n_fc,
        model.n_g,
        int(ml),
        int(M_c is not None),
        int(jacobians),
        max_iter,
        xtol,
        ETOL,
        *b.pointers,
        *(_ptr(a) for a in arrays[:5]),
        st[0],
        *(_ptr(a) for a in arrays[5:]),
    )
    if len(plans) > 64:
        plans.clear()
    out = Plan(spec, (arrays, b), model.n_p + model.n_c + (n_a if ml else 0))
    plans[key] = out
    return out


def _start(model: Mechanism) -> tuple:
    """``transforms.start`` for the kernel: (1, q_a0, x_0, M) for the first-order map,
    (2, None, (p0, q_c0), None) for a constant start, (0, None, None, None) where the model's
    ``pose_start`` gives it (computed in Python)."""
    from redcal.estimation.transforms import _start_map

    if model.pose_start is not None:
        return 0, None, None, None
    if model._start is None:
        model._start = _start_map(model)
    if not model._start:
        return 2, None, np.concatenate([model.p0, model.q_c0]), None
    return 1, *model._start


@dataclass
class Result:
    """The kernel's output for K poses (see rc_redundancy in _kernel.c)."""

    x: np.ndarray  # (K, n_x) the forward transform's state
    delta_q: np.ndarray  # (K, n_q)
    h: np.ndarray  # (K, n_q)
    H: np.ndarray | None  # (K, n_q, n_g)
    dx_dg: np.ndarray | None  # (K, n_x, n_g)
    fwd_converged: np.ndarray  # (K,)
    converged: np.ndarray  # (K,)
    iterations: np.ndarray  # (K,) forward Newton iterations


def run(pl: Plan, q: np.ndarray, g: np.ndarray, x0: np.ndarray | None) -> Result:
    """The kernel on readings q (K, n_q) at g ((n_g,) or (K, n_g)) from the states x0 (None:
    the default start, which the plan holds)."""
    s = pl.spec
    K, n_q, n_g, n_x = len(q), s.n_a + s.n_s, s.n_g, pl.n_x
    q = np.ascontiguousarray(q, float)
    g = np.ascontiguousarray(g, float)
    x = np.empty((K, n_x)) if x0 is None else np.array(x0, float, order="C").reshape(K, n_x)
    # one buffer for the outputs (one pointer to pass: the single-pose call is overhead)
    sizes = (K * n_q, K * n_q) + ((K * n_q * n_g, K * n_x * n_g) if s.jacobians else ())
    out = np.empty(sum(sizes))
    flags = np.empty((3, K), np.int_)
    status = _library().fn(
        ctypes.byref(s),
        K,
        q.ctypes.data,
        g.ctypes.data,
        0 if g.ndim == 1 else n_g,
        x.ctypes.data,
        x0 is None,
        out.ctypes.data,
        flags.ctypes.data,
    )
    if status:
        raise MemoryError("the compiled kernel could not allocate its workspace")
    dq, h = out[: K * n_q].reshape(K, n_q), out[K * n_q : 2 * K * n_q].reshape(K, n_q)
    H = dx_dg = None
    if s.jacobians:
        H = out[2 * K * n_q : sizes[0] + sizes[1] + sizes[2]].reshape(K, n_q, n_g)
        dx_dg = out[sizes[0] + sizes[1] + sizes[2] :].reshape(K, n_x, n_g)
    ok = flags[:2].astype(bool)
    return Result(x, dq, h, H, dx_dg, ok[0], ok[1], flags[2])


def solve(
    model: Mechanism,
    q: np.ndarray,
    g: np.ndarray,
    Sigma_as: np.ndarray,
    form: str,
    M_c: np.ndarray | None,
    x0: np.ndarray | None,
    jacobians: bool,
) -> Result:
    """The kernel for ``redundancy.redundancy``: readings q (K, n_q), starting from x0 (the
    warm prediction) or, for None, ``transforms.start``'s."""
    from redcal.estimation import FORMS
    from redcal.estimation.transforms import start

    if form not in FORMS:
        raise ValueError(f"unknown form {form!r}; choose one of {', '.join(FORMS)}")
    g = np.asarray(g, float)
    if g.shape[-1] != model.n_g or g.ndim > 2 or (g.ndim == 2 and len(g) != len(q)):
        raise ValueError(f"g has shape {g.shape}, model {model.name} has {model.n_g} entries")
    pl = plan(model, Sigma_as, form, M_c, jacobians)
    if x0 is None and not pl.spec.start:  # the model's pose_start, in Python
        q_a = q[:, : model.n_a]
        x0 = np.hstack([*start(model, q_a)] + ([q_a] if form == "ml" else []))
    return run(pl, q, g, x0)
