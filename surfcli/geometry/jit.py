"""The compiled loops' decorator: numba's ``njit``, or the same functions compiled ahead of time.

``@njit(...)`` returns a :class:`Kernel`, a stand-in that imports nothing. A kernel given an
``aot`` signature (``"i8(u1[::1], u1[::1])"``, numba's notation) is also compiled by
``scripts/build_kernels.py`` (numba's ``pycc``, run by scripts/setup.sh) into the plain
CPython extension :mod:`surfcli.geometry._kernels`, which needs only numpy at run time; its
internal ``njit`` callees are compiled into it. On its first call such a kernel uses that
extension when it imports and was built from the current sources (a hash of the files of
``AOT_MODULES`` and of this one, recorded in the extension) and the arguments have the
signature's dtypes, dimensions and C order. Otherwise, and for every other kernel, numba
compiles (or loads from its cache beside the module) the same Python function: the first
such call replaces every kernel of the loaded modules by its numba dispatcher (numba types
a kernel's callees through the module's globals), so from then on the process runs numba's
code throughout. The two give the same arrays (tests/test_kernels_aot.py): the same LLVM
from the same source, without fast-math, so without reassociation or contraction.
``SURFCLI_KERNELS=jit`` skips the extension.

numba is a dependency, so there is no fallback decorator. Each compiled loop keeps a numpy path
with the same results, chosen by its own switch (``use_kernels``, ``compiled``) so the two can
be compared; ``HAVE_NUMBA`` stays True and is what those switches default from.
"""

from __future__ import annotations

import hashlib
import logging
import os
import sys
import threading
from pathlib import Path

import numpy as np

HAVE_NUMBA = True

__all__ = ["AOT_MODULES", "HAVE_NUMBA", "Kernel", "bucket_order", "compiled_module",
           "kernels_hash", "njit"]

#: The modules whose kernels carry ``aot`` signatures (the ``localize`` path); their
#: sources and this file make the hash the extension is checked against.
AOT_MODULES = ("surfcli.geometry.jit", "surfcli.geometry.curvature_jit",
               "surfcli.geometry.hull", "surfcli.geometry.knn_grid", "surfcli.geometry.plane_jit", "surfcli.runs.lzf",
               "surfcli.rus.region_growing_jit")

_log = logging.getLogger(__name__)
_lock = threading.RLock()
_kernels: list[Kernel] = []
_state = {"jit": False, "aot": None}  # numba in use; the extension (False: unusable)

# numba's scalar and dtype names in signatures -> numpy dtypes
_DTYPES = {"b1": np.bool_, "u1": np.uint8, "i4": np.int32, "i8": np.int64,
           "f4": np.float32, "f8": np.float64}


def njit(**options):
    """``numba.njit(**options)``, deferred (see the module docstring); ``aot``: the
    signature to compile ahead of time, or None."""
    aot = options.pop("aot", None)

    def deco(fn):
        k = Kernel(fn, options, aot)
        _kernels.append(k)  # every kernel, for the build and the checks
        if _state["jit"]:  # numba in use already: its dispatcher directly
            k.dispatcher = _numba_njit(fn, options)
            return k.dispatcher
        return k

    return deco


def _numba_njit(fn, options):
    from numba import njit as numba_njit

    return numba_njit(**options)(fn)


class Kernel:
    """A compiled loop not yet bound: calling it binds it (the extension's function or numba's
    dispatcher) and calls that."""

    def __init__(self, fn, options: dict, aot: str | None):
        self.py_func = fn
        self.options = options
        self.aot = aot
        self.dispatcher = None
        self._aot_fn = None
        self._checks = None
        self.__name__ = fn.__name__
        self.__qualname__ = fn.__qualname__
        self.__module__ = fn.__module__
        self.__doc__ = fn.__doc__
        self.__wrapped__ = fn

    def __repr__(self) -> str:
        return f"<compiled loop {self.__module__}.{self.__name__}>"

    def __call__(self, *args):
        if self.dispatcher is None:
            if self._aot_fn is None and self.aot is not None and not _state["jit"]:
                self._bind_aot()
            if self._aot_fn is not None and _args_match(self._checks, args):
                return self._aot_fn(*args)
            if self._aot_fn is not None:
                _log.debug("%s: arguments %s do not match the compiled signature %s; numba",
                           self.__name__, _describe(args), self.aot)
            _use_numba()
        return self.dispatcher(*args)

    def _bind_aot(self) -> None:
        mod = compiled_module()
        if mod is not None:
            with _lock:
                self._checks = _parse_args(self.aot)
                self._aot_fn = getattr(mod, _symbol(self), None)


def _symbol(k: Kernel) -> str:
    """The extension's name for kernel ``k``."""
    return f"{k.__module__.rsplit('.', 1)[-1]}__{k.__name__}"


def kernels_hash() -> int:
    """A 60-bit hash of the sources of ``AOT_MODULES`` (paths and contents) and of this
    machine's CPU (the extension is compiled for the host's instruction set, as numba's JIT
    compiles)."""
    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha256(_cpu_id().encode() + b"\0")
    for name in AOT_MODULES:
        rel = name.replace(".", "/") + ".py"
        h.update(rel.encode() + b"\0" + (root / rel).read_bytes() + b"\0")
    return int(h.hexdigest()[:15], 16)


def _cpu_id() -> str:
    """The CPU model and instruction-set flags (Linux's /proc/cpuinfo, first processor), or
    the machine type where that file is absent."""
    try:
        with open("/proc/cpuinfo") as fh:
            text = fh.read(1 << 16)
    except OSError:
        import platform

        return platform.machine()
    keep = {"vendor_id", "model name", "flags"}
    lines = [ln for ln in text.split("\n\n", 1)[0].splitlines()
             if ln.split(":", 1)[0].strip() in keep]
    return "\n".join(lines)


def compiled_module():
    """:mod:`surfcli.geometry._kernels` when it imports and was built from the current
    sources (else None, and the reason in the debug log); ``SURFCLI_KERNELS=jit``: None."""
    with _lock:
        if _state["aot"] is None:
            _state["aot"] = _load_aot() or False
        return _state["aot"] or None


def _load_aot():
    if os.environ.get("SURFCLI_KERNELS", "") == "jit":
        return None
    try:
        from surfcli.geometry import _kernels  # type: ignore[attr-defined]
    except ImportError as exc:
        _log.debug("no ahead-of-time kernels (%s); numba compiles them", exc)
        return None
    try:
        built, now = int(_kernels.source_hash()), kernels_hash()
    except (AttributeError, OSError) as exc:
        _log.debug("ahead-of-time kernels unusable (%s); numba compiles them", exc)
        return None
    if built != now:
        _log.debug("ahead-of-time kernels built from other sources (%x, now %x); numba "
                   "compiles them (scripts/build_kernels.py rebuilds them)", built, now)
        return None
    return _kernels


def _use_numba() -> None:
    """Bind every kernel to its numba dispatcher and put the dispatchers in place of the
    kernels in the loaded surfcli modules, so that numba resolves a kernel's callees."""
    with _lock:
        if _state["jit"]:
            return
        for k in _kernels:
            k.dispatcher = _numba_njit(k.py_func, k.options)
        for name, mod in list(sys.modules.items()):
            if name.startswith("surfcli") and mod is not None:
                d = vars(mod)
                for attr, val in list(d.items()):
                    if isinstance(val, Kernel):
                        d[attr] = val.dispatcher
        _state["jit"] = True


def _parse_args(sig: str) -> list[tuple]:
    """The argument types of a numba signature ``ret(a, b, ...)`` as (dtype, ndim) for an
    array (C order: the last axis ``::1``) and (kind, None) for a scalar."""
    end = sig.rindex(")")
    depth, start = 0, end
    for start in range(end, -1, -1):  # the "(" that matches the last ")"
        depth += {")": 1, "(": -1}.get(sig[start], 0)
        if depth == 0:
            break
    inner = sig[start + 1:end]
    out, depth, cur = [], 0, ""
    for ch in inner + ",":
        if ch == "," and depth == 0:
            t = cur.strip()
            cur = ""
            if not t:
                continue
            if "[" in t:
                name, dims = t[:t.index("[")], t[t.index("[") + 1:t.rindex("]")]
                if not dims.replace(" ", "").endswith("::1"):
                    raise ValueError(f"{sig}: arrays must be C-contiguous ('::1' last)")
                out.append((np.dtype(_DTYPES[name]), dims.count(",") + 1))
            else:
                out.append((_DTYPES[t], None))
            continue
        depth += ch == "["
        depth -= ch == "]"
        cur += ch
    return out


def _args_match(checks, args) -> bool:
    """Whether ``args`` have the types ``checks`` (:func:`_parse_args`) describe: the
    extension reads an array's memory as the signature's dtype without checking it."""
    if len(args) != len(checks):
        return False
    for a, (t, nd) in zip(args, checks):
        if nd is not None:
            if not (isinstance(a, np.ndarray) and a.dtype == t and a.ndim == nd
                    and a.flags.c_contiguous and a.flags.aligned):
                return False
        elif t is np.float64 or t is np.float32:
            if not isinstance(a, (float, int, np.floating, np.integer)):
                return False
        elif not isinstance(a, (int, np.integer, bool, np.bool_)):
            return False
    return True


def _describe(args) -> str:
    return ", ".join(f"{a.dtype}[{a.ndim}d{'' if a.flags.c_contiguous else ' strided'}]"
                     if isinstance(a, np.ndarray) else type(a).__name__ for a in args)


@njit(cache=True, nogil=True)
def bucket_order(key, n_keys):
    """Counting sort of the integer keys ``key`` (n,) in [0, ``n_keys``): ``start``
    (n_keys + 1,), where bucket b's members are ``order[start[b]:start[b + 1]]``, and
    ``order`` (n,), the indices grouped by key, ascending within each bucket."""
    n = len(key)
    start = np.zeros(n_keys + 1, np.int64)
    for i in range(n):
        start[key[i] + 1] += 1
    for b in range(n_keys):
        start[b + 1] += start[b]
    fill = start[:-1].copy()
    order = np.empty(n, np.int64)
    for i in range(n):
        order[fill[key[i]]] = i
        fill[key[i]] += 1
    return start, order
