"""LZF decompression (Marc Lehmann's liblzf format, used by PCD's ``binary_compressed``),
compiled with numba.

A block is a sequence of literal runs (control byte < 32: that many plus one bytes follow)
and back references (control byte ``LLLooooo``: length ``L + 2``, or ``7 + next byte + 2``
when ``L`` is 7, from ``(ooooo << 8) + next byte + 1`` bytes back in the output).
"""

from __future__ import annotations

import numpy as np

from surfcli.geometry.jit import njit


def lzf_decompress(data: np.ndarray, size: int) -> np.ndarray | None:
    """The ``size`` bytes (uint8) that LZF block ``data`` (uint8) expands to; None where the
    block is malformed or does not expand to exactly ``size`` bytes."""
    out = np.empty(int(size), np.uint8)
    n = _lzf(np.ascontiguousarray(data, np.uint8), out)
    return out if n == size else None


@njit(cache=True, nogil=True, aot="i8(u1[::1], u1[::1])")
def _lzf(src, dst):
    """Decode ``src`` into ``dst``; the number of bytes written, or -1 (malformed block or
    ``dst`` too small)."""
    ip = 0
    op = 0
    n_in = len(src)
    n_out = len(dst)
    while ip < n_in:
        ctrl = np.int64(src[ip])
        ip += 1
        if ctrl < 32:
            ln = ctrl + 1
            if ip + ln > n_in or op + ln > n_out:
                return -1
            for t in range(ln):
                dst[op + t] = src[ip + t]
            ip += ln
            op += ln
        else:
            ln = ctrl >> 5
            ref = op - ((ctrl & 0x1F) << 8) - 1
            if ln == 7:
                if ip >= n_in:
                    return -1
                ln += np.int64(src[ip])
                ip += 1
            if ip >= n_in:
                return -1
            ref -= np.int64(src[ip])
            ip += 1
            ln += 2
            if ref < 0 or op + ln > n_out:
                return -1
            for t in range(ln):  # byte by byte: the reference may overlap the output
                dst[op + t] = dst[ref + t]
            op += ln
    return op
