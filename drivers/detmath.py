"""Linear algebra that gives the same bits on every CPU.

numpy hands ``@``, ``dot`` and ``linalg`` to BLAS and LAPACK (OpenBLAS), whose
kernels are chosen at run time by the CPU (Haswell, SkylakeX, Neoverse...)
and sum in different orders, with or without fused multiply-adds: the last
bits differ between machines, so a recording made on one would not replay bit
for bit on another, nor a simulated run give the same result on a cluster's
worker as on a laptop. The step's numerics go through these helpers instead:
elementwise products (one rounding each, the same everywhere) and sums that
are correctly rounded (``math.fsum``) or in a fixed order.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]


class SingularMatrix(ValueError):
    """The matrix has no inverse (its determinant is 0 or not finite)."""


def _sum(values: F64) -> float:
    """Correctly rounded; with an infinity or NaN among the values (or an overflow)
    what numpy's sum gives: inf or nan, never an exception."""
    try:
        return math.fsum(values.tolist())
    except (ValueError, OverflowError):
        with np.errstate(over="ignore", invalid="ignore"):
            return float(np.sum(values))


def dot(a: F64, b: F64) -> float:
    """The dot product of two vectors, correctly rounded."""
    with np.errstate(over="ignore", invalid="ignore"):
        return _sum(np.asarray(a, np.float64) * np.asarray(b, np.float64))


def matmul(a: F64, b: F64) -> F64:
    """``a @ b`` for small matrices (2-D, or a vector on either side), each element
    correctly rounded."""
    A = np.asarray(a, np.float64)
    B = np.asarray(b, np.float64)
    a2 = A.reshape(1, -1) if A.ndim == 1 else A
    b2 = B.reshape(-1, 1) if B.ndim == 1 else B
    if a2.shape[1] != b2.shape[0]:
        raise ValueError(f"matmul: shapes {A.shape} and {B.shape} do not fit")
    with np.errstate(over="ignore", invalid="ignore"):
        prod = a2[:, :, None] * b2[None, :, :]  # (n, k, m): every product, one rounding
    out = np.array([[_sum(prod[i, :, j]) for j in range(prod.shape[2])]
                    for i in range(prod.shape[0])], dtype=np.float64).reshape(
                        a2.shape[0], b2.shape[1])
    if A.ndim == 1 and B.ndim == 1:
        return out.reshape(())
    return out.reshape(-1) if 1 in (A.ndim, B.ndim) else out


def chain(*ms: F64) -> F64:
    """``m0 @ m1 @ ...``, left to right, with :func:`matmul`."""
    out = ms[0]
    for m in ms[1:]:
        out = matmul(out, m)
    return out


def rotate_rows(points: F64, R: F64) -> F64:
    """``points @ R.T`` for any number of 3-vectors (shape ``(..., 3)``): each row
    turned by the 3x3 ``R``, summed in a fixed order (x, then y, then z)."""
    p = np.asarray(points, np.float64)
    r = np.asarray(R, np.float64)
    return p[..., 0:1] * r[:, 0] + p[..., 1:2] * r[:, 1] + p[..., 2:3] * r[:, 2]


def inv(m: F64) -> F64:
    """The inverse of a 1x1, 2x2 or 3x3 matrix (adjugate over determinant).

    :raises SingularMatrix: a determinant of 0 or not finite.
    """
    a = np.asarray(m, np.float64)
    n = a.shape[0]
    if a.shape != (n, n) or n not in (1, 2, 3):
        raise ValueError(f"inv: {a.shape} is not 1x1, 2x2 or 3x3")
    if n == 1:
        d = float(a[0, 0])
        if d == 0 or not math.isfinite(d) or not math.isfinite(1.0 / d):
            raise SingularMatrix("1x1 matrix is 0, too small or not finite")
        return np.array([[1.0 / d]])
    if n == 2:
        (p, q), (r, s) = a.tolist()
        d = _sum(np.array([p * s, -q * r]))
        if d == 0 or not math.isfinite(d):
            raise SingularMatrix("determinant is 0 or not finite")
        out2 = np.array([[s / d, -q / d], [-r / d, p / d]])
        if not np.isfinite(out2).all():
            raise SingularMatrix("the inverse is not finite")
        return out2
    x = a.tolist()

    def cof(i: int, j: int) -> float:
        rows = [k for k in range(3) if k != i]
        cols = [k for k in range(3) if k != j]
        (p, q), (r, s) = ([x[rr][cc] for cc in cols] for rr in rows)
        return (-1.0) ** (i + j) * _sum(np.array([p * s, -q * r]))

    c = [[cof(i, j) for j in range(3)] for i in range(3)]
    d = _sum(np.array([x[0][j] * c[0][j] for j in range(3)]))
    if d == 0 or not math.isfinite(d):
        raise SingularMatrix("determinant is 0 or not finite")
    out3 = np.array([[c[j][i] / d for j in range(3)] for i in range(3)])
    if not np.isfinite(out3).all():
        raise SingularMatrix("the inverse is not finite")
    return out3


def smallest_eigvec_sym2(sxx: float, sxy: float, syy: float) -> tuple[float, float]:
    """The unit eigenvector of the symmetric 2x2 ``[[sxx, sxy], [sxy, syy]]`` with the
    smallest eigenvalue (its sign is arbitrary, as LAPACK's is)."""
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)  # the largest eigenvalue's axis
    return -math.sin(theta), math.cos(theta)
