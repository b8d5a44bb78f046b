"""The sequential backward pass as one GPU kernel per batch (``method="kernel"``).

The XLA variants of :mod:`vicjax._riccati` launch several small batched kernels per
time step; a batch of controllers then spends most of its time in launches and in
re-reading the value functions from memory. Here one Pallas (Triton) program runs all
``T`` steps of one controller: its value function ``(Vxx [n, n], Vx [n])`` stays in
registers, each ``Fm[t]``, ``Cm[t]``, ``cv[t]``, ``fv[t]`` and reference-controller
slice is read once, straight from the caller's arrays (masked loads, no padded copy),
and the augmented cost is formed in the kernel. A batch is the grid: one program per
problem. Per step (``t = T-1 .. 0``; ``A, B`` the blocks of ``Fm_t`` (zero at
``t = T-1``), ``K_r, k_r, P_r`` the reference controller, ``d = eta + omega`` (1 where
it is 0))::

    Cxx = (Cxx + eta K_r' P_r K_r) / d,  Cux = (Cux - eta P_r K_r) / d,  Cuu = (Cuu + eta P_r) / d,
    cx = (cx + eta K_r' P_r k_r) / d,    cu = (cu - eta P_r k_r) / d,
    W = Vxx A,  Qxx = Cxx + A' W,  Qux = Cux + B' W,  Quu = sym(Cuu + B' Vxx B),
    v = Vx + Vxx f,  Qx = cx + A' v,  Qu = cu + B' v,
    [K | k] = -Quu^-1 [Qux | Qu]   (dU Gauss-Jordan eliminations: every pivot > 0 <=> PD),
    Vxx = sym(Qxx + Qux' K),  Vx = Qx + Qux' k,

the recursion of ``vicjax.ilqg.backward_pass``; a step whose ``Quu`` is not PD gets
``K = k = 0`` and restarts from ``V = 0``, as the other variants. The elimination runs
on one ``[m, m]`` tile ``[Quu | Qu | I]`` (``2 dU + 1 <= m = 16``, so ``dU <= 7``) beside
``Qux``, which gives ``k`` and ``cov = Quu^-1`` with the gains; ``dU`` column updates give
``cov``'s lower Cholesky factor; a step with a non-PD ``Quu`` or ``cov``, or a non-finite
value (an absolute sum over the step's outputs that is not finite, so also values near
float32's overflow), is stored as ``K = k = 0``, ``cov = chol = inv_cov = I`` with
``ok = False``. Tiles are powers of two (``n >= dX`` and ``m``, at least 16, Triton's
smallest dot); padded entries never reach the outputs (masked stores).

Products are float32 FMAs (``Precision.HIGHEST``): on an H100 they ran faster here than
three-pass TF32 tensor-core products (``TF32_TF32_F32_X3``) at every batch size, whose
tiles are too small to keep tensor cores busy. On the CPU the kernel runs in Pallas'
interpret mode (slow; for tests).

Broadcast arguments are not copied: each argument carries a static ``(div, size)``
such that problem ``b`` of the grid reads its row ``(b // div) % size``, which covers a
batched argument (``(1, B)``), an unbatched one (``(1, 1)``) and, under a further
``vmap``, an argument batched only in the outer axis (``(B_inner, B_outer)``), e.g. the
dynamics of each condition shared by that condition's eta candidates.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

#: Warps per program and software-pipelining stages of the compiled kernel, by batch size:
#: ``(largest batch, num_warps, num_stages)``, first match wins. Measured on one NVIDIA
#: H100 (T = 100, dX = 32, dU = 6, the kernel alone, ms): one problem 4 warps / 2 stages
#: 1.24 (2 / 2: 1.25); B = 64 / 1024 / 8192 2 / 2 1.53 / 3.20 / 20.8 against 2 / 3
#: 1.67 / 3.37 / 22.6 and 4 / 3 1.57 / 4.80 / 33.4 (1 warp: 7x slower at B = 8192).
TUNING = ((1, 4, 2), (None, 2, 2))


def _pow2(n: int, lo: int = 16) -> int:
    p = lo
    while p < n:
        p *= 2
    return p


def _tuning(batch: int) -> tuple[int, int]:
    for max_b, warps, stages in TUNING:
        if max_b is None or batch <= max_b:
            return warps, stages
    raise AssertionError("TUNING ends with a catch-all row")


def _kernel(T, dX, dU, index, Fm_ref, fv_ref, Cm_ref, cv_ref, Kr_ref, kr_ref, Pr_ref, eta_ref, omega_ref,
            K_ref, k_ref, cov_ref, chol_ref, prec_ref, ok_ref):
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plgpu

    n, m = _pow2(dX), _pow2(dU)
    f32 = jnp.float32
    b = pl.program_id(0)
    i_Fm, i_fv, i_Cm, i_cv, i_Kr, i_kr, i_Pr, i_eta, i_om = (
        b * 0 if size == 1 else (b // div) % size for div, size in index
    )
    rn = jnp.arange(n)
    rm = jnp.arange(m)
    xx = (rn[:, None] < dX) & (rn[None, :] < dX)  # [n, n]
    xu = (rn[:, None] < dX) & (rm[None, :] < dU)  # [n, m]
    ux = (rm[:, None] < dU) & (rn[None, :] < dX)  # [m, n]
    uu = (rm[:, None] < dU) & (rm[None, :] < dU)  # [m, m]
    vx = rn < dX
    vu = rm < dU
    rows_m = rm[:, None]
    cols_m = rm[None, :]
    eye = jnp.where(rows_m == cols_m, 1.0, 0.0).astype(f32)
    e_shift = jnp.where((cols_m == rows_m + dU + 1) & (rows_m < dU), 1.0, 0.0).astype(f32)  # I in columns dU+1..
    shift = jnp.where((rows_m == cols_m + dU + 1) & (cols_m < dU), 1.0, 0.0).astype(f32)  # columns dU+1.. -> 0..

    def ld(ref, idx, mask):
        return plgpu.load(ref.at[idx], mask=mask, other=0.0)

    def dot(a, c):
        return lax.dot_general(a, c, (((1,), (0,)), ((), ())), precision=lax.Precision.HIGHEST,
                               preferred_element_type=f32)

    eta = eta_ref[i_eta]
    omega = omega_ref[i_om]
    den = eta + omega
    inv_d = 1.0 / jnp.where(den > 0, den, 1.0)

    def step(i, carry):
        V, v = carry  # [n, n], [n]
        t = T - 1 - i
        live = t < T - 1  # the horizon ends after step T-1: its transition never enters
        u0 = t * 0 + dX  # the action block's offset, traced: padded tiles reach past the array
        A = ld(Fm_ref, (i_Fm, t, pl.ds(0, n), pl.ds(0, n)), xx & live)
        Bm = ld(Fm_ref, (i_Fm, t, pl.ds(0, n), pl.ds(u0, m)), xu & live)  # [n, m]
        f = ld(fv_ref, (i_fv, t, pl.ds(0, n)), vx & live)
        Kr = ld(Kr_ref, (i_Kr, t, pl.ds(0, m), pl.ds(0, n)), ux)  # [m, n]
        kr = ld(kr_ref, (i_kr, t, pl.ds(0, m)), vu)
        Pr = ld(Pr_ref, (i_Pr, t, pl.ds(0, m), pl.ds(0, m)), uu)
        PK = dot(Pr, Kr)  # [m, n]
        Pk = jnp.sum(Pr * kr[None, :], axis=1)  # [m]
        Cxx = (ld(Cm_ref, (i_Cm, t, pl.ds(0, n), pl.ds(0, n)), xx) + eta * dot(Kr.T, PK)) * inv_d
        Cux = (ld(Cm_ref, (i_Cm, t, pl.ds(u0, m), pl.ds(0, n)), ux) - eta * PK) * inv_d
        Cuu = (ld(Cm_ref, (i_Cm, t, pl.ds(u0, m), pl.ds(u0, m)), uu) + eta * Pr) * inv_d
        cx = (ld(cv_ref, (i_cv, t, pl.ds(0, n)), vx) + eta * jnp.sum(Kr * Pk[:, None], axis=0)) * inv_d
        cu = (ld(cv_ref, (i_cv, t, pl.ds(u0, m)), vu) - eta * Pk) * inv_d
        W = dot(V, A)  # [n, n]
        VB = dot(V, Bm)  # [n, m]
        Bt = Bm.T  # [m, n]
        Qxx = Cxx + dot(A.T, W)
        Qux = Cux + dot(Bt, W)  # [m, n]
        Quu = Cuu + dot(Bt, VB)  # [m, m]
        Quu = 0.5 * (Quu + Quu.T)
        vv = v + jnp.sum(V * f[None, :], axis=1)  # Vx + Vxx f
        Qx = cx + jnp.sum(A * vv[:, None], axis=0)  # A' vv
        Qu = cu + jnp.sum(Bm * vv[:, None], axis=0)  # B' vv
        # Gauss-Jordan on [Quu | Qu | I] (one [m, m] tile: 2 dU + 1 <= m) and Qux
        M = jnp.where(cols_m < dU, Quu, 0.0) + jnp.where(cols_m == dU, Qu[:, None], 0.0) + e_shift
        R = Qux
        ok = jnp.ones((), jnp.bool_)
        for j in range(dU):
            sel = rows_m == j
            rowM = jnp.sum(jnp.where(sel, M, 0.0), axis=0)  # [m]
            col = jnp.sum(jnp.where(cols_m == j, M, 0.0), axis=1)  # [m]
            piv = jnp.sum(jnp.where(rm == j, col, 0.0))
            good = piv > 0
            ok = ok & good
            inv = 1.0 / jnp.where(good, piv, 1.0)
            rowM = rowM * inv
            rowR = jnp.sum(jnp.where(sel, R, 0.0), axis=0) * inv  # [n]
            M = jnp.where(sel, rowM[None, :], M - col[:, None] * rowM[None, :])
            R = jnp.where(sel, rowR[None, :], R - col[:, None] * rowR[None, :])
        K = jnp.where(ok, -R, 0.0)  # [m, n]
        k = jnp.where(ok, -jnp.sum(jnp.where(cols_m == dU, M, 0.0), axis=1), 0.0)  # [m]
        Vn = Qxx + dot(Qux.T, K)
        Vn = 0.5 * (Vn + Vn.T)
        vn = Qx + jnp.sum(Qux * k[:, None], axis=0)
        # the controller's covariance Quu^-1 (columns dU+1 .. 2 dU of M, moved to 0 .. dU-1 by
        # an exact product) and its lower Cholesky factor (neither feeds back)
        cov = dot(M, shift)
        cov = 0.5 * (cov + cov.T)
        S, L = cov, jnp.zeros((m, m), f32)
        ok_c = jnp.ones((), jnp.bool_)
        for j in range(dU):
            col = jnp.sum(jnp.where(cols_m == j, S, 0.0), axis=1)  # [m]
            d = jnp.sum(jnp.where(rm == j, col, 0.0))
            ok_c = ok_c & (d > 0)
            c = jnp.where(rm >= j, col / jnp.sqrt(jnp.where(d > 0, d, 1.0)), 0.0)
            L = jnp.where(cols_m == j, c[:, None], L)
            S = S - c[:, None] * c[None, :]
        # a failed step, or one with a non-finite (or float32-overflowing) value: K = k = 0, N(0, I)
        size = jnp.sum(jnp.sum(jnp.abs(K), axis=1) + jnp.sum(jnp.abs(Quu) + jnp.abs(cov) + jnp.abs(L), axis=1)
                       + jnp.abs(k))
        good = ok & ok_c & (size < jnp.inf)
        plgpu.store(K_ref.at[b, t, pl.ds(0, m), pl.ds(0, n)], jnp.where(good, K, 0.0), mask=ux)
        plgpu.store(k_ref.at[b, t, pl.ds(0, m)], jnp.where(good, k, 0.0), mask=vu)
        plgpu.store(cov_ref.at[b, t, pl.ds(0, m), pl.ds(0, m)], jnp.where(good, cov, eye), mask=uu)
        plgpu.store(chol_ref.at[b, t, pl.ds(0, m), pl.ds(0, m)], jnp.where(good, L, eye), mask=uu)
        plgpu.store(prec_ref.at[b, t, pl.ds(0, m), pl.ds(0, m)], jnp.where(good, Quu, eye), mask=uu)
        ok_ref[b, t] = good.astype(jnp.int32)
        # a non-PD Quu restarts the recursion from V = 0 (as the other variants)
        return jnp.where(ok, Vn, 0.0), jnp.where(ok, vn, 0.0)

    lax.fori_loop(0, T, step, (jnp.zeros((n, n), f32), jnp.zeros((n,), f32)))


@functools.partial(jax.jit, static_argnames=("batch", "index", "num_warps", "num_stages", "interpret"))
def _call(args, batch, index, num_warps, num_stages, interpret):
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plgpu

    Fm, fv, Cm, cv, Kr, kr, Pr, eta, omega = args
    T, dX = Fm.shape[1], Fm.shape[2]
    dU = Kr.shape[2]
    f32 = jnp.float32
    uu = jax.ShapeDtypeStruct((batch, T, dU, dU), f32)
    out_shape = (
        jax.ShapeDtypeStruct((batch, T, dU, dX), f32),
        jax.ShapeDtypeStruct((batch, T, dU), f32),
        uu, uu, uu,
        jax.ShapeDtypeStruct((batch, T), jnp.int32),
    )
    params = None if interpret else plgpu.CompilerParams(num_warps=num_warps, num_stages=num_stages)
    return pl.pallas_call(
        functools.partial(_kernel, T, dX, dU, index), out_shape=out_shape, grid=(batch,), interpret=interpret,
        compiler_params=params, name="ilqg_backward",
    )(Fm, fv, Cm, cv, Kr, kr, Pr, eta, omega)


MAX_DU = 7  # the elimination keeps [Quu | Qu | I] in one 16-wide tile


def supported(dtype, dU: int, backend: str | None = None) -> bool:
    """Whether the kernel runs problems of ``dtype`` and action size ``dU`` on ``backend``
    compiled: float32, ``dU <= 7`` (any ``dX``), on a GPU."""
    backend = jax.default_backend() if backend is None else backend
    return backend == "gpu" and jnp.dtype(dtype) == jnp.float32 and dU <= MAX_DU


def backward_kernel(args, index, batch, *, num_warps=None, num_stages=None, interpret=None):
    """The controllers of ``batch`` problems: ``(K, k, cov, chol, inv_cov, ok)``.

    Args:
      args: ``(Fm, fv, Cm, cv, K_r, k_r, P_r, eta, omega)``, each with one leading axis of
        size ``index[i][1]`` ahead of its per-problem shape (``Fm [T, dX, dY]``,
        ``fv [T, dX]``, ``Cm [T, dY, dY]``, ``cv [T, dY]``, ``K_r [T, dU, dX]``,
        ``k_r [T, dU]``, ``P_r [T, dU, dU]``, ``eta []``, ``omega []``), float32.
      index: per argument ``(div, size)``: problem ``b`` reads row ``(b // div) % size``.
      batch: number of problems ``B`` (the grid).
      num_warps, num_stages: Triton's launch parameters (default: :data:`TUNING`).
      interpret: Pallas interpret mode (default: off a GPU).

    Returns:
      ``K [B, T, dU, dX]``, ``k [B, T, dU]``, ``cov``, ``chol``, ``inv_cov`` ``[B, T, dU, dU]``
      and ``ok [B, T]`` (bool; a step that failed holds ``K = k = 0``, ``cov = chol =
      inv_cov = I``).
    """
    if interpret is None:
        interpret = jax.devices()[0].platform != "gpu"
    warps, stages = _tuning(batch)
    warps = warps if num_warps is None else num_warps
    stages = stages if num_stages is None else num_stages
    args = tuple(jnp.asarray(a, jnp.float32) for a in args)
    *policy, ok = _call(args, batch, tuple(index), warps, stages, bool(interpret))
    return (*policy, ok > 0)
