"""The whole sequential backward pass of one controller in one Pallas kernel (``method="pallas"``).

``vicjax.ilqg``'s ``"fused"`` pass launches about a dozen small kernels per time step
on a GPU (dots, the Gauss-Jordan eliminations, the value update): latency bound for
one controller, memory bound for large batches. Here one kernel program runs all
``T`` steps of one controller with its value function ``(Vxx [n, n], Vx [n])`` held in
registers / shared memory; under ``jax.vmap`` each problem of the batch is one program
of the grid. Per step (``t = T-1 .. 0``; ``A, B, f`` the transition, the augmented cost
blocks ``Cxx, Cux, Cuu, cx, cu``)::

    W = Vxx A,  Qxx = Cxx + A' W,  Qux = Cux + B' W,  Quu = Cuu + B' Vxx B,
    v = Vx + Vxx f,  Qx = cx + A' v,  Qu = cu + B' v,
    [K | k] = -Quu^-1 [Qux | Qu]   (dU Gauss-Jordan eliminations, pivots > 0 <=> PD),
    Vxx = sym(Qxx + Qux' K),  Vx = Qx + Qux' k,

exactly the recursion of ``backward_pass``; a non-PD step gets ``K = k = 0`` and
restarts from ``V = 0`` (as the other variants). Tiles are padded to powers of two
(``n = dX`` to >= 16, ``m = dU`` to 16, ``T`` to a power of two; padded action
coordinates have ``Cuu = I``, ``B = 0``), as Triton needs. On the CPU the kernel runs
in Pallas' interpret mode (tests only: slow). Covariances, their factors and the
overflow checks are computed after the kernel, vectorised over ``T``, by the caller.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

_HI = lax.Precision.HIGHEST


def _pow2(n: int, lo: int = 16) -> int:
    p = lo
    while p < n:
        p *= 2
    return p


def _kernel(T, dU, At_ref, A_ref, B_ref, Bt_ref, Cxx_ref, Cux_ref, Cuu_ref, cx_ref, cu_ref, fv_ref,
            K_ref, k_ref, Quu_ref, ok_ref):
    n = A_ref.shape[-1]
    m = B_ref.shape[-1]
    rows = jnp.arange(m)[:, None]  # [m, 1]
    cols = jnp.arange(m)[None, :]  # [1, m]
    vec = jnp.arange(m)  # [m]

    def dot(a, b, trans_a=False):
        # what pallas' (Triton) dot does; contracting a's first axis is a transposed load
        dims = (((0 if trans_a else 1,), (0,)), ((), ()))
        return lax.dot_general(a, b, dims, precision=_HI, preferred_element_type=jnp.float32)

    def step(i, carry):
        V, v = carry  # [n, n], [n]
        t = T - 1 - i
        A = A_ref[t]
        At = At_ref[t]
        Bm = B_ref[t]
        Bt = Bt_ref[t]
        fv = fv_ref[t]
        W = dot(V, A)  # [n, n]
        Qxx = Cxx_ref[t] + dot(At, W)
        Qux = Cux_ref[t] + dot(Bt, W)  # [m, n]
        Quu = Cuu_ref[t] + dot(Bt, dot(V, Bm))  # [m, m]
        Quu = 0.5 * (Quu + Quu.T)
        vv = v + jnp.sum(V * fv[None, :], axis=1)  # Vx + Vxx f  [n]
        Qx = cx_ref[t] + jnp.sum(At * vv[None, :], axis=1)  # [n]
        Qu = cu_ref[t] + jnp.sum(Bt * vv[None, :], axis=1)  # [m]
        # Gauss-Jordan on [Quu | Qux | Qu] (the padded block of Quu is I: pivots 1)
        M, R, r = Quu, Qux, Qu
        ok = jnp.ones((), jnp.float32)
        for j in range(dU):
            sel = rows == j
            rQ = jnp.sum(jnp.where(sel, M, 0.0), axis=0)  # row j: [m]
            piv = jnp.sum(jnp.where(vec == j, rQ, 0.0))
            good = piv > 0
            ok = jnp.where(good, ok, 0.0)
            inv = 1.0 / jnp.where(good, piv, 1.0)
            rQ = rQ * inv
            rR = jnp.sum(jnp.where(sel, R, 0.0), axis=0) * inv  # [n]
            rr = jnp.sum(jnp.where(vec == j, r, 0.0)) * inv
            c = jnp.sum(jnp.where(cols == j, M, 0.0), axis=1)  # column j: [m]
            M = jnp.where(sel, rQ[None, :], M - c[:, None] * rQ[None, :])
            R = jnp.where(sel, rR[None, :], R - c[:, None] * rR[None, :])
            r = jnp.where(vec == j, rr, r - c * rr)
        good = ok > 0
        K = jnp.where(good, -R, 0.0)  # [m, n]
        k = jnp.where(good, -r, 0.0)  # [m]
        Vn = Qxx + dot(Qux, K, trans_a=True)
        Vn = 0.5 * (Vn + Vn.T)
        vn = Qx + jnp.sum(Qux * k[:, None], axis=0)
        K_ref[t] = K
        k_ref[t] = k
        Quu_ref[t] = Quu
        ok_ref[t] = jnp.zeros((m,), jnp.float32) + ok
        return jnp.where(good, Vn, 0.0), jnp.where(good, vn, 0.0)

    zero = jnp.zeros((n,), jnp.float32)
    lax.fori_loop(0, T, step, (zero[:, None] * zero[None, :], zero))


def backward_kernel(fCm, fcv, Fm, fv, dX: int, dU: int, interpret: bool | None = None):
    """Run the one-kernel recursion for one problem (``vmap`` adds a grid axis).

    Args:
      fCm: ``[T, dY, dY]`` augmented cost Hessian; fcv: ``[T, dY]``.
      Fm: ``[T, dX, dY]`` transitions (the last one zeroed by the caller); fv: ``[T, dX]``.
      dX, dU: sizes. interpret: Pallas interpret mode (default: on the CPU).

    Returns:
      ``(Kbar [T, dU, dX+1] = [K, k], Quu [T, dU, dU], ok [T] bool)`` (float32).
    """
    from jax.experimental import pallas as pl

    if interpret is None:
        interpret = jax.default_backend() == "cpu"
    T = fCm.shape[0]
    n, m, Tp = _pow2(dX), _pow2(dU), _pow2(T, 1)
    f32 = jnp.float32

    def pad(x, shape):
        return jnp.pad(x.astype(f32), [(0, s - d) for s, d in zip(shape, x.shape)])

    A = pad(Fm[:, :, :dX], (Tp, n, n))
    Bm = pad(Fm[:, :, dX:], (Tp, n, m))
    Cxx = pad(fCm[:, :dX, :dX], (Tp, n, n))
    Cux = pad(fCm[:, dX:, :dX], (Tp, m, n))
    Cuu = pad(fCm[:, dX:, dX:], (Tp, m, m))
    Cuu = Cuu + jnp.diag((jnp.arange(m) >= dU).astype(f32))  # padded actions: Cuu = I
    cx = pad(fcv[:, :dX], (Tp, n))
    cu = pad(fcv[:, dX:], (Tp, m))
    fvp = pad(fv, (Tp, n))
    At = jnp.swapaxes(A, -1, -2)
    Bt = jnp.swapaxes(Bm, -1, -2)
    out_shape = (
        jax.ShapeDtypeStruct((Tp, m, n), f32),
        jax.ShapeDtypeStruct((Tp, m), f32),
        jax.ShapeDtypeStruct((Tp, m, m), f32),
        jax.ShapeDtypeStruct((Tp, m), f32),
    )
    K, k, Quu, ok = pl.pallas_call(
        functools.partial(_kernel, T, dU), out_shape=out_shape, interpret=interpret, name="ilqg_backward"
    )(At, A, Bm, Bt, Cxx, Cux, Cuu, cx, cu, fvp)
    Kbar = jnp.concatenate([K[:T, :dU, :dX], k[:T, :dU, None]], axis=-1)
    return Kbar, Quu[:T, :dU, :dU], ok[:T, 0] > 0
