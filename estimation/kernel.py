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

A call of many poses is shared among threads (``threads``: REDCAL_THREADS, else the CPUs the
process may use, one per 1024 poses at most); each pose is computed exactly as in one thread,
so the results do not depend on the count.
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
from redcal.estimation import FORMS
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
        ("lc_zero", ctypes.c_int),
    ]


_P = ctypes.c_void_p


@dataclass
class _Library:
    fn: ctypes._CFuncPtr | None  # rc_redundancy
    reason: str  # why it cannot be had ("" when it can)
    chain: ctypes._CFuncPtr | None = None  # rc_chain_eval
    gram: ctypes._CFuncPtr | None = None  # rc_gram
    dense: ctypes._CFuncPtr | None = None  # rc_dense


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
        so = ctypes.CDLL(_kernel.__file__)
        fn = so.rc_redundancy
        fn.restype = ctypes.c_int
        fn.argtypes = [ctypes.POINTER(_Spec), ctypes.c_long, _P, _P, ctypes.c_long, _P]
        fn.argtypes += [ctypes.c_int, _P, _P, ctypes.c_int]
        gram = so.rc_gram
        gram.restype = ctypes.c_int
        gram.argtypes = [ctypes.c_long, ctypes.c_int, ctypes.c_int, _P, _P, _P, _P, _P]
        gram.argtypes += [ctypes.c_int, _P, _P, _P]
        dense = so.rc_dense
        dense.restype = ctypes.c_int
        dense.argtypes = [ctypes.c_int] + [_P] * 11
        lib = _Library(fn, "", so.rc_chain_eval, gram, dense)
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


POSES_PER_THREAD = 1024  # fewer poses a thread than this: its start-up (~30 us) is not worth it


def threads(K: int) -> int:
    """How many threads share K poses: REDCAL_THREADS, else the CPUs this process may run
    on, at most one per POSES_PER_THREAD poses. Every pose is computed as in one thread."""
    if K < 2 * POSES_PER_THREAD:
        return 1
    text = os.environ.get("REDCAL_THREADS", "")
    if text:
        try:
            n = int(text)
        except ValueError:
            n = 0
        if n < 1:
            raise InputError(f"REDCAL_THREADS={text!r}: give a positive number of threads")
    else:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(n or 1, K // POSES_PER_THREAD))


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
    ref: object  # ctypes.byref(spec), made once
    sizes: tuple[int, int, int, bool]  # n_q, n_g, n_x, jacobians (the spec's, as Python ints)
    fn: ctypes._CFuncPtr  # rc_redundancy


_addressof, _from_buffer = ctypes.addressof, ctypes.c_char.from_buffer


def _address(a: np.ndarray) -> int:
    """The data address of a C-contiguous array. ctypes' ``from_buffer`` takes a fifth of the
    time of ``a.ctypes.data`` (which builds an object per call: ~2 us, five per call were a
    fifth of a one-pose call); ``a.ctypes.data`` where the buffer is not exported writable
    (a read-only or empty array)."""
    try:
        return _addressof(_from_buffer(a))
    except (TypeError, ValueError):
        return a.ctypes.data


def _ptr(a: np.ndarray | None) -> int | None:
    return None if a is None else _address(a)


def plan(
    model: Mechanism,
    Sigma_as: np.ndarray,
    form: str,
    M_c: np.ndarray | None,
    jacobians: bool,
    max_iter: int = 50,
    xtol: float = 1e-9,
) -> Plan:
    """The kernel's setup for one model, noise model and form, kept per model and keyed by
    the values of Sigma_as and M_c (a one-pose call looks it up every time; a caller that
    holds its plan, as ``OnlineCalibrator`` does, passes it to ``solve``)."""
    Sigma_as = np.asarray(Sigma_as, float)
    M_c = None if M_c is None else np.asarray(M_c, float)
    mc = None if M_c is None else (M_c.tobytes(), M_c.shape)
    key = (Sigma_as.tobytes(), Sigma_as.shape, form, mc, jacobians, max_iter, xtol)
    plans = model._kernel.get("plans")
    if plans is None:
        plans = model._kernel["plans"] = {}
    found = plans.get(key)
    if found is not None:
        return found
    from redcal.estimation.transforms import ETOL, whitener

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
    lc_zero = _chain(model) is not None  # a chain's L_c is zero: only L_s's columns are needed
    if lc_zero:
        E_c, E_r = None if E_c is None else E_c[:, n_fc:], E_r[:, n_fc:]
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
        int(lc_zero),
    )
    if len(plans) > 64:
        plans.clear()
    n_x = model.n_p + model.n_c + (n_a if ml else 0)
    sizes = (n_q, model.n_g, n_x, bool(jacobians))
    out = Plan(spec, (arrays, b), ctypes.byref(spec), sizes, _library().fn)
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


class Result:
    """The kernel's output for K poses (see rc_redundancy in _kernel.c): views into its
    output buffer, made when read (a one-pose online update reads three of the eight)."""

    __slots__ = ("_buf", "_flags", "_dims")

    def __init__(self, buf: np.ndarray, flags: np.ndarray, dims: tuple[int, ...]):
        self._buf, self._flags, self._dims = buf, flags, dims

    @property
    def x(self) -> np.ndarray:
        """(K, n_x) the forward transform's state."""
        K, n_q, n_g, n_x, jac, e_x, *_ = self._dims
        return self._buf[:e_x].reshape(K, n_x)

    @property
    def delta_q(self) -> np.ndarray:
        """(K, n_q), eq. 16."""
        K, n_q, n_g, n_x, jac, e_x, e_dq, *_ = self._dims
        return self._buf[e_x:e_dq].reshape(K, n_q)

    @property
    def h(self) -> np.ndarray:
        """(K, n_q), eq. 15."""
        K, n_q, n_g, n_x, jac, e_x, e_dq, e_h, *_ = self._dims
        return self._buf[e_dq:e_h].reshape(K, n_q)

    @property
    def H(self) -> np.ndarray | None:
        """(K, n_q, n_g), eq. 20 (None without jacobians)."""
        K, n_q, n_g, n_x, jac, e_x, e_dq, e_h, e_H, e_dx = self._dims
        return self._buf[e_h:e_H].reshape(K, n_q, n_g) if jac else None

    @property
    def dx_dg(self) -> np.ndarray | None:
        """(K, n_x, n_g), eq. 14's sensitivity of the whole state (None without jacobians)."""
        K, n_q, n_g, n_x, jac, e_x, e_dq, e_h, e_H, e_dx = self._dims
        return self._buf[e_H:e_dx].reshape(K, n_x, n_g) if jac else None

    @property
    def fwd_converged(self) -> np.ndarray:
        """(K,) the forward transform converged."""
        return self._flags[0].astype(bool)

    @property
    def converged(self) -> np.ndarray:
        """(K,) both transforms converged (and H is finite)."""
        return self._flags[1].astype(bool)

    @property
    def iterations(self) -> np.ndarray:
        """(K,) forward Newton iterations."""
        return self._flags[2]


def run(pl: Plan, q: np.ndarray, g: np.ndarray, x0: np.ndarray | None) -> Result:
    """The kernel on readings q (K, n_q) at g ((n_g,) or (K, n_g)) from the states x0 (None:
    the default start, which the plan holds). One buffer holds the outputs (x, Delta_q, h,
    H, dx/dg): one address to take, the others' offsets computed (in a one-pose call the
    Python around the kernel is what costs)."""
    K, (n_q, n_g, n_x, jac) = len(q), pl.sizes
    q = np.ascontiguousarray(q, float)
    g = np.ascontiguousarray(g, float)
    # where x, Delta_q, h, H and dx/dg end in the buffer
    e_x = K * n_x
    e_dq = e_x + K * n_q
    e_h = e_dq + K * n_q
    e_H = e_h + K * n_q * n_g if jac else e_h
    e_dx = e_H + K * n_x * n_g if jac else e_h
    buf, flags = np.empty(e_dx), np.empty((3, K), np.int_)
    if x0 is not None:
        buf[:e_x] = np.reshape(x0, -1)
    base = _address(buf)
    status = pl.fn(
        pl.ref,
        K,
        _address(q),
        _address(g),
        0 if g.ndim == 1 else n_g,
        base,
        x0 is None,
        base + 8 * e_x,
        _address(flags),
        threads(K),
    )
    if status:
        raise MemoryError("the compiled kernel could not allocate its workspace")
    return Result(buf, flags, (K, n_q, n_g, n_x, jac, e_x, e_dq, e_h, e_H, e_dx))


def solve(
    model: Mechanism,
    q: np.ndarray,
    g: np.ndarray,
    Sigma_as: np.ndarray | Plan,
    form: str,
    M_c: np.ndarray | None,
    x0: np.ndarray | None,
    jacobians: bool,
) -> Result:
    """The kernel for ``redundancy.redundancy``: readings q (K, n_q), starting from x0 (the
    warm prediction) or, for None, ``transforms.start``'s. ``Sigma_as`` may be the problem's
    ``plan`` (then ``M_c`` and ``jacobians`` are the plan's)."""
    if form not in FORMS:
        raise ValueError(f"unknown form {form!r}; choose one of {', '.join(FORMS)}")
    g = np.asarray(g, float)
    if g.shape[-1] != model.n_g or g.ndim > 2 or (g.ndim == 2 and len(g) != len(q)):
        raise ValueError(f"g has shape {g.shape}, model {model.name} has {model.n_g} entries")
    pl = Sigma_as if isinstance(Sigma_as, Plan) else plan(model, Sigma_as, form, M_c, jacobians)
    if x0 is None and not pl.spec.start:  # the model's pose_start, in Python
        x0 = _pose_start(model, q, form)
    return run(pl, q, g, x0)


def _pose_start(model: Mechanism, q: np.ndarray, form: str) -> np.ndarray:
    """The forward transform's start from the model's ``pose_start`` (computed in Python),
    as the kernel's state x0 (K, n_x)."""
    from redcal.estimation.transforms import start

    q_a = q[:, : model.n_a]
    return np.hstack([*start(model, q_a)] + ([q_a] if form == "ml" else []))


class Gram:
    """The normal equations of poses, formed by the kernel: G = sum_k M_k' M_k ((n + 1, n +
    1)) of the whitened rows M_k = s_k W [H_k[:, free] | Delta_q_k] (eq. 20's H on the free
    columns, eq. 16's Delta_q; rc_gram after rc_redundancy), that is J'J, J'e and e'e,
    without the rows ever stored; g is ``g_base`` with the free entries given per call. A
    call of up to SMALL poses (an online update's) runs on buffers made once, their
    addresses taken once: in a one-pose call the Python around the kernel is what costs
    (measured: 31 us through ``solve`` and a numpy product, 10 us so). Not to be shared
    between threads."""

    SMALL = 64

    def __init__(
        self,
        model: Mechanism,
        pl: Plan,
        form: str,
        W: np.ndarray,
        free: np.ndarray,
        g_base: np.ndarray,
    ):
        self.model, self.pl, self.form = model, pl, form
        self.W = np.ascontiguousarray(W, float)
        self.free = np.ascontiguousarray(free, np.int64)
        n = len(self.free)
        self._G, self._d = np.empty((n + 1, n + 1)), np.empty(n)
        self._g = np.array(g_base, float)
        self._fixed = tuple(map(_address, (self.W, self.free, self._G, self._d, self._g)))
        self._cold = bool(pl.spec.start)
        self._small = self._buffers(self.SMALL)

    def _buffers(self, K: int) -> tuple:
        n_q, n_g, n_x, _ = self.pl.sizes
        buf = np.empty(K * (n_x + 2 * n_q + n_q * n_g + n_x * n_g))
        q, s, flags = np.empty((K, n_q)), np.empty(K), np.empty(3 * K, np.int_)
        return (buf, q, s, flags), tuple(map(_address, (buf, q, s, flags)))

    def __call__(
        self,
        q: np.ndarray,
        x: np.ndarray,
        scale: np.ndarray | None = None,
        shift: np.ndarray | None = None,
    ) -> np.ndarray | None:
        """G of readings q (K, n_q) at the free parameters x with per-pose scales (K,)
        (None: 1); with ``shift`` d (n,), of the rows [J | e + J d] (to first order, the
        rows at x + d). None where a pose did not converge or a row is not finite (the
        caller finds which from ``redundancy``)."""
        K, pl = len(q), self.pl
        n_q, n_g, n_x, _ = pl.sizes
        (buf, qb, sb, flags), (a_buf, a_q, a_s, a_flags) = (
            self._small if K <= self.SMALL else self._buffers(K)
        )
        qb[:K] = q
        self._g[self.free] = x
        a_W, a_free, a_G, a_d, a_g = self._fixed
        cold = self._cold
        if not cold:
            buf[: K * n_x] = _pose_start(self.model, q, self.form).reshape(-1)
        if scale is not None:
            sb[:K] = scale
        if shift is not None:
            self._d[:] = shift
        a_dq = a_buf + 8 * K * n_x
        status = pl.fn(pl.ref, K, a_q, a_g, 0, a_buf, cold, a_dq, a_flags, threads(K))
        if not status:
            a_H = a_dq + 16 * K * n_q
            status = _library().gram(
                K,
                n_q,
                n_g,
                a_H,
                a_dq,
                a_flags + flags.itemsize * K,  # the call's (3, K) flags: both converged
                a_W,
                a_free,
                len(self.free),
                None if scale is None else a_s,
                None if shift is None else a_d,
                a_G,
            )
        if status < 0:
            raise MemoryError("the compiled kernel could not allocate its workspace")
        return None if status else self._G.copy()


class Dense:
    """A summary's estimate x, covariance factor F (covariance F F') and std in the
    coordinates y of x = c + T y (rc_dense: ``OnlineCalibrator._dense``'s algebra in one
    call), for one size n, on a workspace made once: the arguments are copied in (c, T and
    the prior only when they are other arrays than last time) and the outputs are views
    into it, overwritten by the next call (measured: 9.9 us a call with the arrays' own
    addresses taken, 24 us in numpy and LAPACK). Also the summary's terms at x, ``quad`` =
    (u'Lambda u, u'eta) for u = x - g_lin: its chi2 f - 2 u'eta + u'Lambda u and distance
    from g_lin. Not to be shared between threads."""

    def __init__(self, n: int):
        self.n = n
        ws = np.empty(5 * n * n + 6 * n + 2)
        cut = np.cumsum([0, n * n, n, n, n, n * n, n * n, n, n, n * n, n, 2])
        parts = [ws[a:b] for a, b in zip(cut[:-1], cut[1:], strict=True)]
        self._Lam, self._eta, self._g_lin, self._c, self._T, self._A_p, self._b_p = parts[:7]
        self.x, F, self.std, self.quad = parts[7:]
        self.F = F.reshape(n, n)
        self._addresses = [_address(a) for a in parts]
        self._coordinates: tuple = ()
        self._ws = ws

    def __call__(
        self,
        Lam: np.ndarray,
        eta: np.ndarray,
        g_lin: np.ndarray,
        c: np.ndarray,
        T: np.ndarray,
        prior: tuple[np.ndarray, np.ndarray] | None,
    ) -> bool:
        """Solve; False (nothing written) where the system is not positive definite.
        ``prior``: the prior's normal equations in y (A_p, b_p), or None."""
        self._Lam[:] = Lam.reshape(-1)
        self._eta[:] = eta
        self._g_lin[:] = g_lin
        if len(self._coordinates) != 3 or any(
            a is not b for a, b in zip(self._coordinates, (c, T, prior), strict=True)
        ):
            self._c[:], self._T[:] = c, T.reshape(-1)
            if prior is not None:
                self._A_p[:], self._b_p[:] = prior[0].reshape(-1), prior[1]
            self._coordinates = (c, T, prior)
        a = self._addresses
        A_p, b_p = (None, None) if prior is None else (a[5], a[6])
        status = _library().dense(self.n, *a[:5], A_p, b_p, *a[7:])
        if status < 0:
            raise MemoryError("the compiled kernel could not allocate its workspace")
        return not status
