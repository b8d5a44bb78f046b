"""The CPU LAPACK lowering that avoids jaxlib 0.10's batch-thread-pool deadlock (vicjax._lapack).

Checked against NumPy / SciPy in float64 on random batches, and structurally: every LAPACK
call left in the compiled program must be small enough that jaxlib runs it inline (never
through ``ParallelBatchMap``), which is what makes it deadlock-free.
"""

import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from vicjax import _lapack

pytestmark = pytest.mark.skipif(not _lapack.needed(), reason="workaround only for jaxlib <= 0.10")

_CALL = re.compile(r'custom_call_target="(lapack_\w+)", operand_layout_constraints=\{(.*?\})\}')
_SHAPE = re.compile(r"\w+\[([\d,]*)\]")


def _lapack_calls(fn, *args):
    """``[(target, [operand shapes])]`` of the LAPACK custom calls in ``jit(fn)``'s compiled HLO."""
    text = jax.jit(fn).lower(*args).compile().as_text()
    out = []
    for target, operands in _CALL.findall(text):
        shapes = [tuple(int(d) for d in s.split(",") if d) for s in _SHAPE.findall(operands)]
        out.append((target, shapes))
    return out


def _inline_cost(target, shapes):
    """The batch cost jaxlib 0.10.2's heuristic computes for one call (see vicjax._lapack)."""
    if "potrf" in target:
        *batch, n, _ = shapes[0]
        per = n**3 // 3
    elif "trsm" in target:
        *batch, m, n = shapes[1]
        k = shapes[0][-1]
        per = m * n * k
    elif "getrf" in target:
        *batch, m, n = shapes[0]
        per = m * n * min(m, n)
    else:
        *batch, _, _ = shapes[0]
        return int(np.prod(batch, dtype=np.int64)), True  # chunks of one matrix
    return int(np.prod(batch, dtype=np.int64)) * per, False


def _spd(rng, shape, n, dtype=np.float64):
    a = rng.standard_normal(shape + (n, n + 3))
    return (a @ np.swapaxes(a, -1, -2) / n + 0.1 * np.eye(n)).astype(dtype)


def test_installed_lowering_and_chunk_sizes():
    assert _lapack._applied is True
    assert _lapack.chunk_size(70**3 // 3) == 1
    assert _lapack.chunk_size(6**3 // 3) == (_lapack.PARALLEL_COST - 1) // 72
    assert _lapack.chunk_size(0) == _lapack.PARALLEL_COST - 1


# Batch shapes: looped with a remainder ([99] of 70 x 70: chunks of 1; [7, 30] of 20 x 20:
# chunks of 74 with a remainder), small enough for one direct call ([5] of 9 x 9), and
# 2 000 tiny matrices (chunks of 2777, one call).
CASES = [((99,), 70), ((7, 30), 20), ((5,), 9), ((2000,), 6)]


@pytest.mark.parametrize("shape,n", CASES)
def test_cholesky_and_triangular_solves_match_numpy_float64(x64, shape, n):
    rng = np.random.default_rng(n)
    s = _spd(rng, shape, n)
    b = rng.standard_normal(shape + (n, 4))

    def f(s, b):
        c = jnp.linalg.cholesky(s)
        lt = jnp.swapaxes(c, -1, -2)
        tri = jax.lax.linalg.triangular_solve
        return (
            c,
            tri(c, b, left_side=True, lower=True),  # L x = b
            tri(c, b, left_side=True, lower=True, transpose_a=True),  # L^T x = b
            tri(lt, jnp.swapaxes(b, -1, -2), left_side=False, lower=False),  # x U = b^T
            jax.scipy.linalg.cho_solve((c, True), b),
        )

    c, x1, x2, x3, x4 = (np.asarray(a) for a in jax.jit(f)(s, b))
    c_ref = np.linalg.cholesky(s)
    np.testing.assert_allclose(c, c_ref, rtol=1e-12, atol=1e-13)
    flat = lambda a: a.reshape((-1,) + a.shape[-2:])  # noqa: E731
    for i, (ci, bi) in enumerate(zip(flat(c_ref), flat(b))):
        np.testing.assert_allclose(flat(x1)[i], scipy.linalg.solve_triangular(ci, bi, lower=True), rtol=1e-10, atol=1e-11)
        np.testing.assert_allclose(
            flat(x2)[i], scipy.linalg.solve_triangular(ci, bi, lower=True, trans="T"), rtol=1e-10, atol=1e-11
        )
        np.testing.assert_allclose(
            flat(x3)[i], scipy.linalg.solve_triangular(ci, bi, lower=True).T, rtol=1e-10, atol=1e-11
        )
    np.testing.assert_allclose(x4, np.linalg.solve(s, b), rtol=1e-9, atol=1e-10)
    # Every LAPACK call is one jaxlib runs inline (never via the pool).
    calls = _lapack_calls(f, s, b)
    assert {t for t, _ in calls} >= {"lapack_dpotrf_ffi", "lapack_dtrsm_ffi"}
    for target, shapes in calls:
        cost, _ = _inline_cost(target, shapes)
        assert cost < _lapack.PARALLEL_COST, (target, shapes)


def test_big_batch_is_a_loop_of_unbatched_calls(x64):
    s = _spd(np.random.default_rng(0), (99,), 70)
    calls = _lapack_calls(jnp.linalg.cholesky, s)
    assert calls == [("lapack_dpotrf_ffi", [(70, 70)])]  # one matrix per call, inside a while loop
    small = _lapack_calls(jnp.linalg.cholesky, s[:1])
    assert small == [("lapack_dpotrf_ffi", [(1, 70, 70)])]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("shape,n", [((50,), 70), ((40,), 8)])
def test_not_positive_definite_gives_nan_in_exactly_those_factors(x64, dtype, shape, n):
    # What callers test (vicjax.ilqg: isfinite(L); _linalg.robust_cholesky: all finite per
    # matrix): a non-PD matrix gives a factor with NaN, the others are exact.
    rng = np.random.default_rng(1)
    s = _spd(rng, shape, n)
    bad = [3, 17, shape[0] - 1]
    s[bad] -= 10.0 * np.eye(n)
    s = s.astype(dtype)
    c = np.asarray(jax.jit(jnp.linalg.cholesky)(s))
    finite = np.isfinite(c).all(axis=(-2, -1))
    assert np.flatnonzero(~finite).tolist() == bad
    assert np.isnan(c[bad]).any(axis=(-2, -1)).all()
    ok = np.flatnonzero(finite)
    tol = 1e-12 if dtype == np.float64 else 2e-5
    np.testing.assert_allclose(c[ok], np.linalg.cholesky(s[ok].astype(np.float64)), rtol=tol, atol=tol)


def test_lu_solve_and_eigh_on_looped_batches(x64):
    rng = np.random.default_rng(2)
    a = rng.standard_normal((64, 30, 30)) + 5.0 * np.eye(30)
    b = rng.standard_normal((64, 30, 3))
    x = np.asarray(jax.jit(jnp.linalg.solve)(a, b))
    np.testing.assert_allclose(x, np.linalg.solve(a, b), rtol=1e-10, atol=1e-11)
    for target, shapes in _lapack_calls(jnp.linalg.solve, a, b):
        cost, _ = _inline_cost(target, shapes)
        assert cost < _lapack.PARALLEL_COST, (target, shapes)
    s = _spd(rng, (12,), 16)
    w, v = jax.jit(jnp.linalg.eigh)(s)
    np.testing.assert_allclose(np.asarray(w), np.linalg.eigvalsh(s), rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(np.asarray(v @ (w[..., None] * jnp.swapaxes(v, -1, -2))), s, atol=1e-11)
    assert all(len(shapes[0]) == 2 for _, shapes in _lapack_calls(jnp.linalg.eigh, s))  # one matrix per call


def test_vmap_and_gradient_through_the_looped_cholesky(x64):
    rng = np.random.default_rng(3)
    s = _spd(rng, (4, 9), 12)
    loss = lambda s: jnp.sum(jnp.linalg.cholesky(s) ** 2)  # noqa: E731
    g = jax.jit(jax.vmap(jax.grad(loss)))(s)
    eps = 1e-6
    d = rng.standard_normal((12, 12))
    d = d + d.T
    fd = (loss(s[1] + eps * d) - loss(s[1] - eps * d)) / (2 * eps)
    np.testing.assert_allclose(float(jnp.sum(g[1] * d)), float(fd), rtol=1e-6)


def _run(env_extra: dict, code: str) -> str:
    env = {**os.environ, **env_extra}
    return subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True, timeout=120
    ).stdout


def test_opt_out_by_environment():
    code = (
        "import re, vicjax, jax, jax.numpy as jnp\n"
        "from vicjax import _lapack\n"
        "t = jax.jit(jnp.linalg.cholesky).lower(jnp.ones((99, 70, 70))).compile().as_text()\n"
        "m = re.search(r'lapack_spotrf_ffi\", operand_layout_constraints=.f32.([0-9,]+)', t)\n"
        "print(_lapack._applied, m.group(1) if m else 'none')\n"
    )
    assert _run({"VICJAX_KEEP_LAPACK": "1"}, code).split() == ["False", "99,70,70"]  # the deadlock-prone call
    assert _run({}, code).split() == ["True", "70,70"]  # one unbatched matrix per call
