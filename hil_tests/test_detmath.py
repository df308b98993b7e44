"""The CPU-independent linear algebra (``drivers/detmath.py``): the same values as
numpy's BLAS/LAPACK to rounding, and no BLAS or LAPACK on the step's path (their
kernels, chosen by the CPU at run time, made a committed recording stop
replaying bit for bit on another machine)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers import detmath


def test_matmul_dot_and_rotate_agree_with_numpy() -> None:
    rng = np.random.default_rng(3)
    for n, k, m in ((3, 3, 3), (1, 3, 3), (2, 3, 1), (3, 2, 2)):
        a, b = rng.normal(size=(n, k)), rng.normal(size=(k, m))
        assert np.allclose(detmath.matmul(a, b), a @ b, rtol=1e-14, atol=1e-15)
    v = rng.normal(size=3)
    M = rng.normal(size=(3, 3))
    assert np.allclose(detmath.matmul(M, v), M @ v, rtol=1e-14)
    assert np.allclose(detmath.matmul(v, M), v @ M, rtol=1e-14)
    assert float(detmath.matmul(v, v)) == pytest.approx(float(v @ v), rel=1e-15)
    x = rng.normal(size=1000)
    assert detmath.dot(x, x) == math.fsum((x * x).tolist())
    pts = rng.normal(size=(40, 50, 3))
    assert np.allclose(detmath.rotate_rows(pts, M), pts @ M.T, rtol=1e-13, atol=1e-14)
    with pytest.raises(ValueError):
        detmath.matmul(np.ones((2, 3)), np.ones((2, 3)))


def test_inverse_and_eigenvector() -> None:
    rng = np.random.default_rng(4)
    for n in (1, 2, 3):
        a = rng.normal(size=(n, n)) + n * np.eye(n)
        assert np.allclose(detmath.inv(a) @ a, np.eye(n), atol=1e-12)
    for bad in (np.zeros((2, 2)), np.array([[1.0, 2.0], [2.0, 4.0]]), np.array([[math.nan]]),
                np.zeros((3, 3))):
        with pytest.raises(detmath.SingularMatrix):
            detmath.inv(bad)
    for _ in range(50):
        s = rng.normal(size=(2, 2))
        c = s @ s.T
        a, b = detmath.smallest_eigvec_sym2(c[0, 0], c[0, 1], c[1, 1])
        _w, vecs = np.linalg.eigh(c)
        assert abs(abs(a * vecs[0, 0] + b * vecs[1, 0]) - 1.0) < 1e-9


def test_non_finite_and_huge_values_give_inf_or_nan_never_an_exception() -> None:
    inf = math.inf
    assert math.isnan(detmath.dot(np.array([inf, -inf]), np.array([1.0, 1.0])))
    assert detmath.dot(np.array([1e308, 1e308]), np.array([1.0, 1.0])) == inf
    assert detmath.dot(np.array([1e200]), np.array([1e200])) == inf
    assert np.isnan(detmath.matmul(np.array([[inf, -inf]]), np.ones(2))).all()
    for bad in (np.full((2, 2), 1e200) + np.eye(2), np.array([[1e-320]]),
                np.array([[inf, 0.0], [0.0, 1.0]])):
        with pytest.raises(detmath.SingularMatrix):
            detmath.inv(bad)


def test_the_step_path_calls_no_blas() -> None:
    """The perception, guidance, control and geometry modules use no ``@``, no
    ``np.dot``/``np.matmul``/``np.einsum``/``np.inner`` and no ``np.linalg``
    (measure_track is an offline tool and may)."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    files = [*root.glob("pipeline/perception/*.py"), *root.glob("pipeline/guidance/*.py"),
             root / "pipeline/control.py", root / "pipeline/step.py",
             root / "pipeline/safety.py", root / "drivers/geometry.py"]
    banned = {"dot", "matmul", "einsum", "inner", "vdot", "tensordot"}
    bad = []
    for f in files:
        for node in ast.walk(ast.parse(f.read_text())):
            where = f"{f.relative_to(root)}:{getattr(node, 'lineno', '?')}"
            if isinstance(node, ast.BinOp | ast.AugAssign) and isinstance(node.op, ast.MatMult):
                bad.append(f"{where}: @")
            if isinstance(node, ast.Attribute):
                base = node.value
                if isinstance(base, ast.Name) and base.id == "np" and (
                        node.attr in banned or node.attr == "linalg"):
                    bad.append(f"{where}: np.{node.attr}")
                elif node.attr == "dot" and not (isinstance(base, ast.Name)
                                                 and base.id == "detmath"):
                    bad.append(f"{where}: .dot")
    assert not bad, "\n".join(bad)
