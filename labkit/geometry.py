"""Small fixed-size geometry that gives the same bits on every CPU.

Why: "same seed, same episode, bit for bit" must hold on a student's laptop as on the machine
that recorded the notebooks. numpy's ``@``, ``np.linalg`` and ``np.dot`` hand small matrices to
BLAS/LAPACK, whose kernel (and so the order and fusing of its multiply-adds) is picked per CPU;
numpy's float64 ``sin``, ``cos``, ``arctan2``, ``arccos`` and ``hypot`` are dispatched to SIMD
kernels on some CPUs and to the C library on others. Both change the last bits of poses and
waypoints, and the physics carries such bits into a different episode now and then.

So the simulator's own geometry (kinematics, poses, waypoints, meshes) uses these instead:
elementwise float64 products and sums in a fixed index order (IEEE arithmetic, which SIMD width
does not change, and never fused), and Python's :mod:`math` for scalar functions (CPython's own
code, or the C library's, on every x86-64 CPU with FMA alike). Sums are written out term by
term rather than with :func:`sum` (whose float algorithm changed in Python 3.12) or ``np.sum``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np


def matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for a small matrix ``a`` and a matrix or vector ``b``: terms added in index order."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.ndim != 2 or b.ndim not in (1, 2) or a.shape[1] != b.shape[0]:
        raise ValueError(f"matmul needs an (n, k) matrix and a (k,) or (k, m) array; got {a.shape} and {b.shape}")
    column = (lambda k: a[:, k:k + 1]) if b.ndim == 2 else (lambda k: a[:, k])
    out = column(0) * b[0]
    for k in range(1, a.shape[1]):
        out = out + column(k) * b[k]
    return out


def dot(u: Iterable[float], v: Iterable[float]) -> float:
    """The dot product of two short vectors, added in index order."""
    total = 0.0
    for x, y in zip(u, v, strict=True):
        total = total + float(x) * float(y)
    return total


def norm(v: Iterable[float]) -> float:
    """The Euclidean length of a short vector."""
    v = [float(x) for x in v]
    return math.sqrt(dot(v, v))


def cross(u: Sequence[float], v: Sequence[float]) -> np.ndarray:
    """The cross product of two 3-vectors."""
    return np.array([u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]],
                    dtype=np.float64)


def solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``x`` with ``a @ x = b`` for a small square ``a``: Gaussian elimination with partial pivoting."""
    m = [[float(x) for x in row] for row in np.asarray(a, dtype=np.float64)]
    y = [float(x) for x in np.asarray(b, dtype=np.float64)]
    n = len(y)
    if len(m) != n or any(len(row) != n for row in m):
        raise ValueError(f"solve needs an (n, n) matrix and an (n,) vector; got {np.shape(a)} and {np.shape(b)}")
    for col in range(n):
        pivot = max(range(col, n), key=lambda r: abs(m[r][col]))  # the first of equal magnitudes
        if m[pivot][col] == 0.0:
            raise ValueError("solve: the matrix is singular")
        m[col], m[pivot] = m[pivot], m[col]
        y[col], y[pivot] = y[pivot], y[col]
        for r in range(col + 1, n):
            factor = m[r][col] / m[col][col]
            if factor != 0.0:
                for c in range(col, n):
                    m[r][c] = m[r][c] - factor * m[col][c]
                y[r] = y[r] - factor * y[col]
    x = [0.0] * n
    for r in range(n - 1, -1, -1):
        total = y[r]
        for c in range(r + 1, n):
            total = total - m[r][c] * x[c]
        x[r] = total / m[r][r]
    return np.array(x, dtype=np.float64)


def cos_sin(angles_rad: Iterable[float]) -> tuple[np.ndarray, np.ndarray]:
    """``(cos, sin)`` of each angle, by :mod:`math`."""
    angles = [float(a) for a in angles_rad]
    return (np.array([math.cos(a) for a in angles], dtype=np.float64),
            np.array([math.sin(a) for a in angles], dtype=np.float64))
