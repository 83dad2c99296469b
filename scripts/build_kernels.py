"""Compile the kernels with an ``aot`` signature into surfcli/geometry/_kernels*.so.

numba's ``pycc`` compiles each such kernel's Python function (the one numba's JIT compiles,
with its ``njit`` callees) into a plain CPython extension that needs only numpy at run time,
and records the hash of the sources (:func:`surfcli.geometry.jit.kernels_hash`) that
:func:`surfcli.geometry.jit.compiled_module` checks before using it. Nothing is done when the
extension is already built from the current sources. The extension is written beside the
module in one rename. A failure prints one line (the compiler's output is in the log it
names) and exits 1; the kernels then stay numba's.

    python scripts/build_kernels.py [--force]
"""

from __future__ import annotations

import importlib
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str]) -> int:
    force = "--force" in argv
    t0 = time.perf_counter()
    sys.path.insert(0, str(ROOT))
    os.environ["SURFCLI_KERNELS"] = "aot"  # the check below must see an existing extension
    from surfcli.geometry import jit

    want = jit.kernels_hash()
    if not force and jit.compiled_module() is not None:
        print("build_kernels: surfcli/geometry/_kernels is up to date", file=sys.stderr)
        return 0
    log = Path(tempfile.gettempdir()) / "surfcli-build-kernels.log"
    with tempfile.TemporaryDirectory(prefix="surfcli-kernels-") as tmp:
        # numba's own cache stays out: the callees are compiled here, in this process
        os.environ["NUMBA_CACHE_DIR"] = str(Path(tmp) / "numba-cache")
        try:
            with open(log, "w") as fh, _redirected(fh):
                n, out = _build(jit, want, Path(tmp))
        except Exception as exc:  # noqa: BLE001 - any failure: one line, numba's JIT remains
            why = " ".join(str(exc).split())[:200]
            print(f"build_kernels: not built ({type(exc).__name__}: {why}; log "
                  f"{log}); numba compiles the kernels instead", file=sys.stderr)
            return 1
        if jit.kernels_hash() != want:
            print("build_kernels: not built (the kernel sources changed during the build)",
                  file=sys.stderr)
            return 1
        dest = ROOT / "surfcli" / "geometry" / out.name
        os.replace(out, dest)
    print(f"build_kernels: {n} kernels compiled into {dest.relative_to(ROOT)} in "
          f"{time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


def _build(jit, want: int, tmp: Path) -> tuple[int, Path]:
    for name in jit.AOT_MODULES:
        importlib.import_module(name)
    kernels = [k for k in jit._kernels if k.aot is not None]
    if not kernels:
        raise RuntimeError("no kernel has an aot signature")
    opts = {tuple(sorted(k.options.items())) for k in kernels}
    if opts != {(("cache", True), ("nogil", True))}:
        raise RuntimeError(f"the aot kernels need njit(cache=True, nogil=True), got {opts}")
    jit._use_numba()  # numba types each kernel's callees through its module's globals

    import numba.pycc.compiler as pycc_compiler
    from numba.pycc import CC

    base_flags = pycc_compiler.Flags

    def flags():  # pycc compiles one set of flags for all: njit's nogil=True
        f = base_flags()
        f.release_gil = True
        return f

    pycc_compiler.Flags = flags
    try:
        cc = CC("_kernels", source_module="surfcli.geometry.jit")
        cc.output_dir = str(tmp)
        cc.target_cpu = "host"  # as numba's JIT; the hash includes the CPU
        for k in kernels:
            cc.export(jit._symbol(k), k.aot)(k.py_func)

        h = int(want)

        def source_hash():  # numba freezes the closure's h as a constant
            return h

        cc.export("source_hash", "i8()")(source_hash)
        cc.compile()
    finally:
        pycc_compiler.Flags = base_flags
    return len(kernels), tmp / cc.output_file


class _redirected:
    """File descriptors 1 and 2 to ``fh`` (the C compiler and distutils print there)."""

    def __init__(self, fh):
        self.fh = fh

    def __enter__(self):
        sys.stdout.flush()
        sys.stderr.flush()
        self.saved = (os.dup(1), os.dup(2))
        os.dup2(self.fh.fileno(), 1)
        os.dup2(self.fh.fileno(), 2)

    def __exit__(self, *exc):
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(self.saved[0], 1)
        os.dup2(self.saved[1], 2)
        os.close(self.saved[0])
        os.close(self.saved[1])


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
