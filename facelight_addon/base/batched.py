"""Many small linear systems at once, in numpy alone.

np.linalg.solve / inv on a (G, n, n) stack make one LAPACK call per matrix. For n <= 10 each
call is dominated by the BLAS library's threading: measured on a loaded 2-core machine, a
stack of 384 8x8 systems took 63 ms with OpenBLAS's 2 threads against 0.26 ms with one, and the
outline stage spent 72 % of its time there. Elimination vectorized over the stack has no such
cost."""

from __future__ import annotations

import numpy as np


def solve_spd_batch(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x = A^-1 b for symmetric positive definite A (G, n, n) and b (G, n): Gaussian elimination
    without pivoting (SPD needs none), vectorized over the stack; returns (G, n)."""
    n = A.shape[-1]
    M = np.empty((n, n + 1, len(A)))  # [A | b], stack last
    M[:, :n] = A.transpose(1, 2, 0)
    M[:, n] = b.T
    for k in range(n):
        M[k, k:] /= M[k, k].copy()
        M[k + 1:, k + 1:] -= M[k + 1:, k:k + 1] * M[k, k + 1:]
    x = np.empty((n, len(A)))
    for k in range(n - 1, -1, -1):
        x[k] = M[k, n] - (M[k, k + 1:n] * x[k + 1:]).sum(axis=0)
    return x.T


def inv_spd_batch(A: np.ndarray) -> np.ndarray:
    """A^-1 for symmetric positive definite A (G, n, n), column by column of the identity."""
    G, n, _ = A.shape
    out = np.empty((G, n, n))
    for j in range(n):
        e = np.zeros((G, n))
        e[:, j] = 1.0
        out[:, :, j] = solve_spd_batch(A, e)
    return out
