"""Small numerically careful linear-algebra helpers shared by the dynamics and GMM code.

All functions are pure, jit/vmap friendly and batch over leading axes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def symmetrise(a: jax.Array) -> jax.Array:
    """``(a + a^T) / 2`` over the last two axes. ``a: [..., D, D]``."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def rel_jitter_scale(dim: int, dtype) -> float:
    """Relative diagonal jitter ``4 * D * eps(dtype)`` used before every Cholesky.

    Adding ``delta * diag(S)`` to ``S`` turns its correlation matrix ``R`` into
    ``R + delta I``, so the condition number of ``R`` is at most ``~D / delta``, which keeps
    the Cholesky of a rank-deficient covariance (four samples in 70 dimensions) stable in
    float32, while it is invisible (about 1e-13 relative) in float64. Being relative
    per coordinate it is invariant to the units of each coordinate.
    """
    return 4.0 * dim * float(jnp.finfo(dtype).eps)


def add_jitter(s: jax.Array) -> jax.Array:
    """``S + diag(delta * diag(S) + tiny)`` with ``delta = rel_jitter_scale(D)``.

    ``s: [..., D, D]`` symmetric PSD (up to rounding). ``tiny = sqrt(finfo.tiny)`` keeps an
    exactly-zero-variance coordinate (a constant state entry) from giving a zero pivot.
    """
    d = s.shape[-1]
    delta = rel_jitter_scale(d, s.dtype)
    tiny = float(jnp.finfo(s.dtype).tiny) ** 0.5
    diag = jnp.diagonal(s, axis1=-2, axis2=-1)
    return s + (delta * jnp.abs(diag) + tiny)[..., None] * jnp.eye(d, dtype=s.dtype)


def eig_floor(s: jax.Array, rel: float | None = None) -> jax.Array:
    """Symmetric ``s: [..., D, D]`` with eigenvalues floored at ``rel * max(|eig|)`` (PD).

    ``rel`` defaults to ``rel_jitter_scale(D)``. Used only as a fallback (eigh is slower
    than Cholesky on every backend).
    """
    d = s.shape[-1]
    rel = rel_jitter_scale(d, s.dtype) if rel is None else rel
    lam, v = jnp.linalg.eigh(symmetrise(s))
    top = jnp.max(jnp.abs(lam), axis=-1, keepdims=True)
    floor = rel * top + float(jnp.finfo(s.dtype).tiny) ** 0.5
    lam = jnp.maximum(lam, floor)
    return symmetrise(jnp.einsum("...ij,...j,...kj->...ik", v, lam, v))


def robust_cholesky(s: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Lower Cholesky factor of a batch of symmetric PSD matrices, PD guaranteed.

    ``s: [..., D, D]``. First tries ``cholesky(add_jitter(symmetrise(s)))``; if any factor
    in the batch is non-finite (the matrix was not PD even after the jitter), the whole
    batch is re-factored after an eigenvalue floor (``eig_floor``). The fallback runs
    under ``lax.cond``, so it costs nothing when it is not needed (outside ``vmap``).

    Returns:
      ``(chol [..., D, D], matrix [..., D, D])``: the factor and the (regularised)
      matrix it factors, so that ``chol @ chol^T == matrix`` up to rounding.
    """
    a = add_jitter(symmetrise(s))
    chol = jnp.linalg.cholesky(a)
    ok = jnp.all(jnp.isfinite(chol))

    def fallback(_):
        b = add_jitter(eig_floor(jnp.where(jnp.isfinite(a), a, 0.0)))
        return jnp.linalg.cholesky(b), b

    return jax.lax.cond(ok, lambda _: (chol, a), fallback, None)
