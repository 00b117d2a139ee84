"""labkit.geometry: the CPU-independent small geometry agrees with numpy's BLAS versions to rounding."""

from __future__ import annotations

import math

import numpy as np
import pytest

from labkit import geometry


def test_matmul_matches_numpy_for_matrices_and_vectors():
    rng = np.random.default_rng(0)
    a, b, v = rng.normal(size=(4, 4)), rng.normal(size=(4, 3)), rng.normal(size=4)
    np.testing.assert_allclose(geometry.matmul(a, b), a @ b, rtol=0, atol=1e-14)
    np.testing.assert_allclose(geometry.matmul(a, v), a @ v, rtol=0, atol=1e-14)
    with pytest.raises(ValueError, match=r"\(n, k\) matrix"):
        geometry.matmul(a, rng.normal(size=(3, 3)))


def test_norm_dot_cross():
    assert geometry.norm([3.0, 4.0]) == 5.0
    assert geometry.dot([1, 2, 3], [4, 5, 6]) == 32.0
    np.testing.assert_array_equal(geometry.cross([1, 0, 0], [0, 1, 0]), [0, 0, 1])


def test_solve_matches_numpy_and_refuses_a_singular_matrix():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(6, 6))
    a = a @ a.T + 0.01 * np.eye(6)  # the IK's damped normal matrix is of this kind
    b = rng.normal(size=6)
    np.testing.assert_allclose(geometry.solve(a, b), np.linalg.solve(a, b), rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="singular"):
        geometry.solve(np.zeros((2, 2)), np.ones(2))


def test_cos_sin_are_maths():
    cos, sin = geometry.cos_sin([0.0, math.pi / 2])
    assert cos[0] == 1.0 and sin[1] == 1.0 and cos.dtype == np.float64
