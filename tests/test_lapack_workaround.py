"""The CPU Cholesky / triangular-solve lowering that avoids jaxlib 0.10's LAPACK deadlock."""

import numpy as np
import jax
import jax.numpy as jnp
import pytest

from vicjax import _lapack


pytestmark = pytest.mark.skipif(not _lapack.needed(), reason="workaround only for jaxlib <= 0.10")


def test_no_lapack_custom_call_and_same_results(x64):
    rng = np.random.default_rng(0)
    a = rng.standard_normal((5, 9, 12))
    spd = a @ np.swapaxes(a, -1, -2) / 12 + 0.1 * np.eye(9)
    b = rng.standard_normal((5, 9, 3))

    def f(s, r):
        c = jnp.linalg.cholesky(s)
        return c, jax.scipy.linalg.cho_solve((c, True), r)

    text = jax.jit(f).lower(spd, b).as_text()
    assert "potrf" not in text and "trsm" not in text
    c, x = jax.jit(f)(spd, b)
    np.testing.assert_allclose(c, np.linalg.cholesky(spd), rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(x, np.linalg.solve(spd, b), rtol=1e-10, atol=1e-11)


def test_not_positive_definite_gives_nan():
    bad = -jnp.eye(4, dtype=jnp.float32)[None].repeat(3, 0)
    c = jax.jit(jnp.linalg.cholesky)(bad)
    assert bool(jnp.isnan(c).any(axis=(-1, -2)).all())
