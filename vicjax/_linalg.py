"""Small numerically careful linear-algebra helpers shared by the dynamics and GMM code.

All functions are pure, jit/vmap friendly and batch over leading axes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def symmetrise(a: jax.Array) -> jax.Array:
    """``(a + a^T) / 2`` over the last two axes. ``a: [..., D, D]``."""
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def rel_jitter_scale(dim: int, dtype) -> float:
    """Relative diagonal jitter ``4 * D * eps(dtype)`` for a Cholesky that failed without.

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


def _all_finite(c: jax.Array) -> jax.Array:
    return jnp.all(jnp.isfinite(c), axis=(-2, -1))


def _pick(ok: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.where(ok[..., None, None], a, b)


def gershgorin_shift(s: jax.Array) -> jax.Array:
    """``s + c I`` with ``c`` from Gershgorin's theorem, so that the result is PD.

    ``s: [..., D, D]`` symmetric. Every eigenvalue of ``s`` is at least
    ``min_i (s_ii - sum_{j != i} |s_ij|)``; shifting by the negative part of that bound
    plus ``rel_jitter_scale(D) * mean |diag|`` floors all eigenvalues at the latter. Cheap
    (no eigendecomposition), and heavy-handed: the last resort for a matrix that is
    indefinite well beyond rounding.
    """
    d = s.shape[-1]
    diag = jnp.diagonal(s, axis1=-2, axis2=-1)
    radius = jnp.sum(jnp.abs(s), axis=-1) - jnp.abs(diag)
    lower = jnp.min(diag - radius, axis=-1)
    floor = rel_jitter_scale(d, s.dtype) * jnp.mean(jnp.abs(diag), axis=-1) + float(jnp.finfo(s.dtype).tiny) ** 0.5
    shift = jnp.maximum(-lower, 0.0) + floor
    return s + shift[..., None, None] * jnp.eye(d, dtype=s.dtype)


def _cholesky(a: jax.Array) -> jax.Array:
    """Lower factor of an exactly symmetric ``a`` (no second symmetrisation pass)."""
    return jax.lax.linalg.cholesky(a, symmetrize_input=False)


def robust_cholesky(s: jax.Array, *, symmetric: bool = False) -> tuple[jax.Array, jax.Array]:
    """Lower Cholesky factor of a batch of symmetric PSD matrices, PD guaranteed.

    ``s: [..., D, D]``. A cascade, each level run only if some matrix of the batch
    failed the previous one (``lax.cond``; under ``vmap`` the levels all run, which is
    why none of them needs an eigendecomposition), and each matrix keeps the first level
    that factored it:

    1. ``cholesky(symmetrise(s) + tiny I)`` (``tiny = sqrt(finfo.tiny)``): exact when
       the matrix is numerically PD;
    2. with a relative per-coordinate jitter (``add_jitter``), for PSD matrices that
       rounding made slightly indefinite (float32, rank-deficient scatter);
    3. after a Gershgorin shift (``gershgorin_shift``), for anything else (non-finite
       entries are zeroed first).

    ``symmetric=True`` promises that ``s`` is exactly symmetric already (the caller
    symmetrised it) and skips the symmetrisation pass (~0.2 ms at [99, 70, 70] on the CPU).

    Returns:
      ``(chol [..., D, D], matrix [..., D, D])``: the factor and the (possibly
      regularised) matrix it factors, ``chol @ chol^T == matrix`` up to rounding.
    """
    d = s.shape[-1]
    tiny = float(jnp.finfo(s.dtype).tiny) ** 0.5
    a0 = (s if symmetric else symmetrise(s)) + tiny * jnp.eye(d, dtype=s.dtype)
    c0 = _cholesky(a0)
    ok0 = _all_finite(c0)

    def level3(a1):
        a2 = gershgorin_shift(add_jitter(jnp.where(jnp.isfinite(a1), a1, 0.0)))
        return _cholesky(a2), a2

    def level2(_):
        a1 = add_jitter(a0)
        c1 = _cholesky(a1)
        ok1 = _all_finite(c1)
        c2, a2 = jax.lax.cond(jnp.all(ok1), lambda a: (c1, a1), level3, a1)
        return _pick(ok0, c0, _pick(ok1, c1, c2)), _pick(ok0, a0, _pick(ok1, a1, a2))

    return jax.lax.cond(jnp.all(ok0), lambda _: (c0, a0), level2, None)


def full_precision(fn):
    """Trace ``fn`` with ``jax.default_matmul_precision("highest")``.

    On NVIDIA GPUs JAX's default float32 matmul precision is TF32 (10-bit mantissa),
    which broke the float32 dynamics fit on an H100 (relative error 0.8 in ``Fm`` vs
    the float64 reference, measured). Regression and Riccati recursions need full
    float32 products; on the CPU this changes nothing. The context is applied at trace
    time, so it holds inside an enclosing ``jax.jit``.
    """

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision("highest"):
            return fn(*args, **kwargs)

    return wrapped


def sample_mean(a: jax.Array, weights: jax.Array | None = None) -> jax.Array:
    """Mean of ``a [N, ...]`` over its first axis, optionally with sample ``weights [N]``
    (``sum_n w_n a_n / sum_n w_n``; rows of weight 0 are left out whatever they hold, NaN too)."""
    if weights is None:
        return jnp.mean(a, 0)
    w = weights.astype(a.dtype).reshape((-1,) + (1,) * (a.ndim - 1))
    return jnp.sum(w * jnp.where(w > 0, a, 0.0), 0) / jnp.sum(w)
