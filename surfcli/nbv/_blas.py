"""One BLAS thread for the planning step's many small matrix products (:mod:`surfcli.blas`)."""

from __future__ import annotations

from surfcli.blas import controller, one_blas_thread

__all__ = ["controller", "one_blas_thread"]
