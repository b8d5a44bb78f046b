"""The backward pass of the C-step (``vicjax.ilqg.backward_pass``) in its variants.

For a fixed ``eta`` the KL-augmented problem of :mod:`vicjax.ilqg` is an ordinary
linear-quadratic problem (:func:`augment_cost`); its Riccati recursion runs here in one of
four equivalent forms (``method=``), chosen by :func:`default_backward_method` for
``"auto"``:

- ``"scan"``: the recursion as written (``Qtt``, ``Qt``, ``V`` per step), library
  Cholesky and triangular solves per step (:func:`_backward_sequential`);
- ``"homogeneous"``: the same recursion in homogeneous coordinates ``[x; 1; u]``: three
  small products and one solve per step, the covariances after the scan
  (:func:`_backward_homogeneous`);
- ``"fused"``: homogeneous, with ``Quu`` solved by ``dU`` unrolled Gauss-Jordan
  eliminations (:func:`_gauss_jordan`) instead of a solver call, for ``dU <= 7``;
- ``"parallel"``: the value functions of all steps by an associative scan of depth
  ``O(log T)`` (below), then the gains for all ``t`` at once; where it cannot be trusted
  it runs ``"fused"`` (:func:`backward_parallel_raw`).

Parallel in time (S. Sarkka, A. F. Garcia-Fernandez, "Temporal parallelization of dynamic
programming and linear quadratic control", IEEE TAC 68(2), 2023). Shapes: ``T`` steps,
``n = dX`` state, ``m = dU`` action.

Elements. Eliminating ``u_t`` from step ``t``'s cost ``1/2 y' C y + y' c`` (``y = [x; u]``)
under the constraint ``z = A x + B u + f`` (``z`` the next state) with a multiplier
``lam`` leaves the conditional value function

    V_t(x, z) = 1/2 x' J x - eta' x + max_lam [lam' (Ahat x + b - z) - 1/2 lam' Chat lam]

with ``J = Cxx - Cxu Cuu^-1 Cux``, ``eta = Cxu Cuu^-1 cu - cx``, ``Ahat = A - B Cuu^-1 Cux``,
``b = f - B Cuu^-1 cu``, ``Chat = B Cuu^-1 B'`` (the paper's element ``(A, b, C, eta, J)``;
the last step has no successor: ``Ahat = 0, b = 0, Chat = 0``). Minimising
``V_i(x, z) + V_j(z, w)`` over ``z`` gives the element of the two steps together
(the paper's Lemma/Theorem on LQ elements), with ``G = (I + C_i J_j)^-1``:

    A_ij = A_j G A_i,          b_ij = A_j G (b_i + C_i eta_j) + b_j,
    C_ij = A_j G C_i A_j' + C_j,
    eta_ij = A_i' G' (eta_j - J_j b_i) + eta_i,   J_ij = A_i' G' J_j A_i + J_i

(``(I + J_j C_i)^-1 = G'`` as ``C``, ``J`` are symmetric, so one solve per combination).
The suffix products ``e_t (x) ... (x) e_{T-1}`` (``lax.associative_scan(reverse=True)``)
hold the value functions ``V_t(x) = 1/2 x' J_t x - eta_t' x``: ``Vxx_t = J_t``,
``Vx_t = -eta_t``. ``Q_t``, the gains and the covariances then follow for all ``t`` at
once, exactly as in the sequential recursion.

The elimination needs every per-step ``Cuu`` positive definite (the paper's
assumption). Where it is not (the sequential pass may still succeed through
``Quu = Cuu + B' Vxx B``), :func:`value_functions` reports it and
:func:`backward` runs the sequential recursion instead, so results never change.

Cost: about ``2 T`` combinations of ``O(n^3)`` (roughly 10x the flops of the sequential
pass), in ``2 log2 T`` dependent rounds: worth it where latency, not throughput,
bounds the time (one or a few problems on a GPU).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import custom_batching, lax
from jax.scipy.linalg import cho_solve

from vicjax import _riccati_pallas
from vicjax.types import LinearGaussianPolicy, QuadraticCost

_HI = lax.Precision.HIGHEST


def _mm(a, b):
    return jnp.matmul(a, b, precision=_HI)


def _t(a):
    return jnp.swapaxes(a, -1, -2)


def _sym(a):
    return 0.5 * (a + _t(a))


def float_dtype(*xs):
    """The floating result dtype of ``xs`` (the default float for integer inputs)."""
    dt = jnp.result_type(*xs)
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.result_type(float)


def kl_cost_terms(ref_policy: LinearGaussianPolicy) -> tuple[jax.Array, jax.Array]:
    """The quadratic form of ``-log p_ref(u|x)`` over ``y = [x; u]`` (constant dropped).

    ``PKLm = [[K' P K, -K' P], [-P K, P]]``, ``PKLv = [K' P k; -P k]`` with ``P`` the
    reference precision ``ref_policy.inv_cov``.

    Args:
      ref_policy: reference controller, leaves ``[T, ...]``.

    Returns:
      ``(PKLm [T, dY, dY], PKLv [T, dY])``.
    """
    K, k, P = ref_policy.K, ref_policy.k, ref_policy.inv_cov
    PK = _mm(P, K)  # [T, dU, dX]
    KtPK = _mm(jnp.swapaxes(K, -1, -2), PK)
    top = jnp.concatenate([KtPK, -jnp.swapaxes(PK, -1, -2)], axis=-1)
    bot = jnp.concatenate([-PK, P], axis=-1)
    PKLm = jnp.concatenate([top, bot], axis=-2)
    Pk = jnp.einsum("...ij,...j->...i", P, k, precision=_HI)
    PKLv = jnp.concatenate([jnp.einsum("...ji,...j->...i", K, Pk, precision=_HI), -Pk], axis=-1)
    return PKLm, PKLv


def augment_cost(cost: QuadraticCost, ref_policy: LinearGaussianPolicy, eta, omega=0.0) -> QuadraticCost:
    """The C-step's augmented cost ``((Cm + eta PKLm) / (eta + omega), (cv + eta PKLv) / (eta + omega))``.

    When ``eta + omega == 0`` (no KL and no entropy weight) the divisor is taken as 1:
    the cost is then ``cost`` itself, whose maximum-entropy solution has the plain LQR
    mean controller and covariance ``Quu^-1`` (the divisor only scales the covariance).

    Args:
      cost: ``QuadraticCost`` with ``Cm [T, dY, dY]``, ``cv [T, dY]``.
      ref_policy: reference controller, leaves ``[T, ...]``.
      eta: scalar KL multiplier ``>= 0``.
      omega: scalar entropy weight ``>= 0``.

    Returns:
      ``QuadraticCost(fCm [T, dY, dY], fcv [T, dY])``.
    """
    dt = float_dtype(cost.Cm)
    eta = jnp.asarray(eta, dt)
    omega = jnp.asarray(omega, dt)
    PKLm, PKLv = kl_cost_terms(ref_policy)
    denom = eta + omega
    denom = jnp.where(denom > 0, denom, jnp.ones_like(denom))
    return QuadraticCost((cost.Cm + eta * PKLm) / denom, (cost.cv + eta * PKLv) / denom)


# --------------------------------------------------------------------------------------
# The backward-pass variants and the automatic choice.
# --------------------------------------------------------------------------------------


def _step_solve_library(Quu, Qux, Qu):
    """Per-step solve with library Cholesky / triangular solves (the reference path)."""
    dU = Quu.shape[-1]
    eye = jnp.eye(dU, dtype=Quu.dtype)
    L = jnp.linalg.cholesky(Quu)
    ok = jnp.all(jnp.isfinite(L)) & jnp.all(jnp.diagonal(L) > 0)
    L = jnp.where(ok, L, eye)  # keep everything finite; ok=False reports the failure
    cov = cho_solve((L, True), eye)
    K = -cho_solve((L, True), Qux)
    k = -cho_solve((L, True), Qu)
    chol = jnp.linalg.cholesky(cov)
    ok_c = jnp.all(jnp.isfinite(chol))
    chol = jnp.where(ok_c, chol, eye)
    return K, k, cov, chol, ok & ok_c


BACKWARD_METHODS = ("auto", "scan", "homogeneous", "fused", "parallel", "kernel")
_MAX_FUSED_DU = 7


# method="auto" on accelerators other than a GPU with float32 problems (there: "kernel"),
# by batch size: (largest batch, method, unroll), first match wins. Measured on one NVIDIA
# H100 (JAX 0.11.2, T = 100, dX = 32, dU = 6, float32; `python benchmarks/bench_ilqg.py`):
# parallel-in-time at B = 1 (2.29 ms vs fused 3.32 with unroll 4), fused with unroll 4 at
# B = 64 (3.72 ms vs parallel 5.32), fused unroll 1 from B = 1024 (10.7 ms vs parallel 52;
# B = 8192: 68 ms vs unroll 4's 75).
_ACCEL_AUTO = ((1, "parallel", 1), (64, "fused", 4), (None, "fused", 1))


def default_backward_method(
    dU: int, backend: str | None = None, batched: bool = False, batch_size: int | None = None, dtype=jnp.float32
) -> tuple[str, int]:
    """The backward-pass variant ``vicjax.ilqg.backward_pass`` uses for ``method="auto"``.

    ======================  ==============================  ==========================
    backend                 one problem                     under ``jax.vmap`` (B)
    ======================  ==============================  ==========================
    CPU                     ``"fused"``                     ``"scan"``
    GPU, float32, dU <= 7   ``"kernel"``                    ``"kernel"``
    other accelerators,     ``"parallel"``                  B = 1 ``"parallel"``;
    other GPU problems                                      B <= 64 ``"fused"`` unroll 4;
                                                            larger ``"fused"``
    ======================  ==============================  ==========================

    ``"fused"`` becomes ``"homogeneous"`` for ``dU > 7`` (its unrolled eliminations are
    for small ``dU``). On the CPU one problem runs fastest fused (T = 100, dX = 32,
    dU = 6: 1.8-2.1 ms against 2.5-3.2 ms for ``"scan"``, ``python
    benchmarks/bench_ilqg.py --sections single``). A batch on the CPU runs ``"scan"``:
    per problem the batched variants are within the machine's noise of each other there
    (B = 64: 2.92 / 3.27 / 2.75 ms scan / homogeneous / fused), and the choice fixes the
    rounding of every vmapped C-step, which decides which eta within the 10% KL tolerance
    an MDGPS run accepts, so the recorded CPU training results depend on it. On a GPU
    the one-kernel pass (:mod:`vicjax._riccati_pallas`) is the fastest float32 variant
    at every batch size measured (1 to 8192, ``benchmarks/README.md``). Elsewhere small
    batches are latency-bound (the associative scan has ``O(log T)`` depth) and large
    ones throughput-bound (``_ACCEL_AUTO``, measured on an H100). ``"parallel"`` falls
    back to ``"fused"`` by itself where some per-step ``Cuu`` or ``Quu`` is not positive
    definite or its value functions fail the recursion's identity
    (:func:`backward_parallel_raw`).

    Args:
      dU: action size.
      backend: ``jax.default_backend()`` when ``None``.
      batched: the pass runs under ``jax.vmap`` (many problems at once).
      batch_size: the batch size when batched (``None``: unknown, taken as large).
      dtype: the problems' float dtype.

    Returns:
      ``(method, unroll)``.
    """
    backend = jax.default_backend() if backend is None else backend
    if backend == "cpu":
        if batched:
            return "scan", 1
        return ("homogeneous", 1) if dU > _MAX_FUSED_DU else ("fused", 1)
    if _riccati_pallas.supported(dtype, dU, backend):
        return "kernel", 1
    size = 1 if not batched else batch_size
    for max_b, method, unroll in _ACCEL_AUTO:
        if max_b is None or (size is not None and size <= max_b):
            if method == "fused" and dU > _MAX_FUSED_DU:
                method = "homogeneous"
            return method, unroll
    return ("homogeneous", 1) if dU > _MAX_FUSED_DU else ("fused", 1)


def backward(dynamics, cost, ref_policy, eta, omega, method, unroll):
    """The backward pass of ``vicjax.ilqg.backward_pass`` without argument checks."""
    dU = ref_policy.K.shape[-2]
    if method == "auto":
        return _backward_auto(dynamics, cost, ref_policy, eta, omega, unroll)
    unroll = 1 if unroll is None else unroll
    if method == "fused" and dU > _MAX_FUSED_DU:
        method = "homogeneous"
    if method in ("homogeneous", "fused"):
        solver = "gj" if method == "fused" else "library"
        return _backward_homogeneous(dynamics, cost, ref_policy, eta, omega, unroll, solver)
    if method == "parallel":
        return _backward_auto(dynamics, cost, ref_policy, eta, omega, unroll, fixed="parallel")
    if method == "kernel":
        return _backward_auto(dynamics, cost, ref_policy, eta, omega, unroll, fixed="kernel")
    return _backward_sequential(dynamics, cost, ref_policy, eta, omega, unroll)


# --------------------------------------------------------------------------------------
# One kernel for the whole recursion of a batch (vicjax._riccati_pallas).
# --------------------------------------------------------------------------------------


def _kernel_args(dynamics, cost, ref_policy, eta, omega):
    """The kernel's argument tuple ``(Fm, fv, Cm, cv, K_r, k_r, P_r, eta, omega)`` of one problem's
    pytrees (or of a ``custom_vmap`` rule's ``in_batched`` flags, which have their structure)."""
    return (dynamics.Fm, dynamics.fv, cost.Cm, cost.cv, ref_policy.K, ref_policy.k, ref_policy.inv_cov, eta, omega)


def _kernel_policy(args, index, batch):
    """``(policy, ok)`` of ``batch`` problems from the kernel (leaves ``[batch, T, ...]``, ``ok [batch]``).

    ``args`` and ``index`` as :func:`vicjax._riccati_pallas.backward_kernel`. A further
    ``vmap`` merges its axis into the grid (a ``custom_vmap`` rule): an argument batched
    there whose rows cover the inner batch exactly (``div * size == batch``) is reshaped,
    any other is expanded to the inner batch first; unbatched arguments are never copied.
    """

    @custom_batching.custom_vmap
    def run(*args):
        *policy, ok = _riccati_pallas.backward_kernel(args, index, batch)
        return LinearGaussianPolicy(*policy), jnp.all(ok, axis=-1)

    @run.def_vmap
    def run_batched(axis_size, in_batched, *args):
        new_args, new_index = [], []
        for x, b, (div, size) in zip(args, in_batched, index):
            if not b:
                new_args.append(x)
                new_index.append((div, size))
                continue
            if div * size != batch:  # expand to one row per inner problem
                x = x[:, (jnp.arange(batch) // div) % size]
                div, size = 1, batch
            new_args.append(x.reshape((axis_size * size,) + x.shape[2:]))
            new_index.append((div, axis_size * size))
        out = _kernel_policy(tuple(new_args), tuple(new_index), axis_size * batch)
        out = jax.tree.map(lambda y: y.reshape((axis_size, batch) + y.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return run(*args)


def _kernel_batched(axis_size, in_batched, args):
    """A batch, ``method="kernel"``: unbatched arguments are read by every program, not copied."""
    flags = _kernel_args(*in_batched)
    kargs = tuple(x if b else x[None] for x, b in zip(_kernel_args(*args), flags))
    index = tuple((1, axis_size) if b else (1, 1) for b in flags)
    return _kernel_policy(kargs, index, axis_size)


def _backward_kernel(dynamics, cost, ref_policy, eta, omega):
    """One problem, ``method="kernel"`` (float32): a batch of one, nothing batched."""
    args = (dynamics, cost, ref_policy, eta, omega)
    out = _kernel_batched(1, jax.tree.map(lambda _: False, args), args)
    return jax.tree.map(lambda y: y[0], out)


def _backward_auto(dynamics, cost, ref_policy, eta, omega, unroll, fixed=None):
    """``method="auto"``: :func:`default_backward_method`, and under ``jax.vmap``
    :func:`default_backward_method` with ``batched=True`` (a ``custom_vmap`` rule, so a
    batch of problems takes the variant that is fastest batched on this backend).
    ``fixed="parallel"``: ``method="parallel"`` with the same batching rule (its
    positive-definiteness fallback decided once per batch, not per problem).
    ``fixed="kernel"``: ``method="kernel"``, a batch being one kernel's grid. Derivatives
    go through the one-problem variant (``"fused"`` in place of the kernel)."""
    dU = ref_policy.K.shape[-2]
    dt = float_dtype(cost.Cm)
    if fixed == "kernel" and (dt != jnp.float32 or dU > _riccati_pallas.MAX_DU):
        raise ValueError(f"method='kernel' runs float32 problems with dU <= {_riccati_pallas.MAX_DU}; these are "
                         f"{jnp.dtype(dt).name} with dU = {dU}: choose another method (or float32 arrays)")

    def choose(**kw):
        return (fixed, 1) if fixed is not None else default_backward_method(dU, dtype=dt, **kw)

    def one(*a, differentiable=False):
        method, auto_unroll = choose()
        u = auto_unroll if unroll is None else unroll
        if method == "parallel":
            return _backward_parallel(*a, u)
        if method == "kernel":
            return backward(*a, "fused", u) if differentiable else _backward_kernel(*a)
        return backward(*a, method, u)

    @custom_batching.custom_vmap
    def run(dynamics, cost, ref_policy, eta, omega):
        return one(dynamics, cost, ref_policy, eta, omega)

    @run.def_vmap
    def run_batched(axis_size, in_batched, dynamics, cost, ref_policy, eta, omega):
        return _run_batched(axis_size, in_batched, (dynamics, cost, ref_policy, eta, omega), dU, unroll, choose)

    # custom_vmap has no autodiff rule: differentiate through the one-problem variant.
    @jax.custom_jvp
    def run_differentiable(dynamics, cost, ref_policy, eta, omega):
        return run(dynamics, cost, ref_policy, eta, omega)

    @run_differentiable.defjvp
    def _jvp(primals, tangents):
        return jax.jvp(lambda *a: one(*a, differentiable=True), primals, tangents)

    return run_differentiable(dynamics, cost, ref_policy, jnp.asarray(eta, dt), jnp.asarray(omega, dt))


def _run_batched(axis_size, in_batched, args, dU, unroll, choose):
    """The ``vmap`` rule of :func:`_backward_auto`: the batched variant for this backend and batch size."""
    backend = jax.default_backend()
    method, auto_unroll = choose(backend=backend, batched=True, batch_size=axis_size)
    u = auto_unroll if unroll is None else unroll
    if method == "kernel":
        out = _kernel_batched(axis_size, in_batched, args)
        return out, jax.tree.map(lambda _: True, out)
    args = jax.tree.map(
        lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)), args, tuple(in_batched)
    )
    if (backend != "cpu" or method == "parallel") and axis_size == 1:  # a batch of one: the one-problem program
        a0 = jax.tree.map(lambda x: x[0], args)
        one = _backward_parallel(*a0, u) if method == "parallel" else backward(*a0, method, u)
        out = jax.tree.map(lambda x: x[None], one)
    elif method == "parallel":
        out = _parallel_batched(args, u)
    else:
        out = jax.vmap(lambda *a: backward(*a, method, u))(*args)
    return out, jax.tree.map(lambda _: True, out)


def _parallel_batched(args, unroll):
    """``method="parallel"`` on a batch (every leaf of ``args`` with a leading batch axis).

    One decision for the whole batch: the parallel pass where every problem's ``Cuu`` is
    positive definite, else the fused sequential pass for all (a ``lax.cond`` with an
    unbatched predicate, so only one branch runs). Its own ``custom_vmap`` rule merges a
    further batch axis into the first (``vmap`` of ``vmap``, e.g. MDGPS conditions around
    the C-step's eta candidates), so nesting keeps one decision and one branch too.
    """

    @custom_batching.custom_vmap
    def run(*args):
        policy, ok, ok_cuu = jax.vmap(backward_parallel_raw)(*args)
        return lax.cond(
            jnp.all(ok_cuu),
            lambda: (policy, ok),
            lambda: jax.vmap(lambda *a: backward(*a, "fused", unroll))(*args),
        )

    @run.def_vmap
    def run_nested(axis_size, in_batched, *args):
        first, first_batched = jax.tree.leaves(args)[0], jax.tree.leaves(in_batched)[0]
        n_inner = first.shape[1 if first_batched else 0]
        args = jax.tree.map(
            lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)), args, tuple(in_batched)
        )
        merged = jax.tree.map(lambda x: x.reshape((axis_size * n_inner,) + x.shape[2:]), args)
        out = _parallel_batched(merged, unroll)
        out = jax.tree.map(lambda x: x.reshape((axis_size, n_inner) + x.shape[1:]), out)
        return out, jax.tree.map(lambda _: True, out)

    return run(*args)


def _backward_sequential(dynamics, cost, ref_policy, eta, omega, unroll):
    """The reference layout: ``Qtt``, ``Qt`` and ``V`` as in the formulas, one step at a time."""
    dX = dynamics.Fm.shape[-2]
    dU = ref_policy.K.shape[-2]
    fcost = augment_cost(cost, ref_policy, eta, omega)
    dt = fcost.Cm.dtype
    # The horizon ends after step T-1: its transition never enters (V_T = 0).
    Fm = dynamics.Fm.astype(dt).at[-1].set(0.0)
    fv = dynamics.fv.astype(dt).at[-1].set(0.0)

    def step(carry, xs):
        Vxx, Vx = carry
        Cm_t, cv_t, Fm_t, fv_t = xs
        Qtt = Cm_t + _mm(Fm_t.T, _mm(Vxx, Fm_t))
        Qt = cv_t + _mm(Fm_t.T, Vx + _mm(Vxx, fv_t))
        Qtt = _sym(Qtt)
        Quu, Qux, Qu = Qtt[dX:, dX:], Qtt[dX:, :dX], Qt[dX:]
        K, k, cov, chol, ok = _step_solve_library(Quu, Qux, Qu)
        Qxu = Qtt[:dX, dX:]
        Vxx = _sym(Qtt[:dX, :dX] + _mm(Qxu, K))
        Vx = Qt[:dX] + _mm(Qxu, k)
        # A failed step (Quu not PD) gets the controller N(0, I) and restarts the
        # recursion from V = 0, so every value stays finite; ok reports the failure.
        # (Overflow is caught after the scan.)
        eye = jnp.eye(dU, dtype=dt)
        K, k = jnp.where(ok, K, 0.0), jnp.where(ok, k, 0.0)
        cov, chol, inv_cov = (jnp.where(ok, a, eye) for a in (cov, chol, Quu))
        Vxx, Vx = jnp.where(ok, Vxx, 0.0), jnp.where(ok, Vx, 0.0)
        return (Vxx, Vx), (K, k, cov, chol, inv_cov, ok)

    init = (jnp.zeros((dX, dX), dt), jnp.zeros((dX,), dt))
    _, (K, k, cov, chol, inv_cov, ok) = lax.scan(
        step, init, (fcost.Cm, fcost.cv, Fm, fv), reverse=True, unroll=unroll
    )
    ok = ok & jnp.all(jnp.isfinite(K), axis=(-2, -1)) & jnp.all(jnp.isfinite(k), axis=-1)
    okb = ok[:, None, None]
    eye = jnp.eye(dU, dtype=dt)
    policy = LinearGaussianPolicy(
        jnp.where(okb, K, 0.0), jnp.where(ok[:, None], k, 0.0),
        *(jnp.where(okb & jnp.isfinite(a), a, eye) for a in (cov, chol, inv_cov)),
    )
    return policy, jnp.all(ok)


def _gauss_jordan(A, Bm):
    """``(A^-1 Bm, ok)`` for symmetric ``A [..., n, n]``, ``Bm [..., n, m]``, no pivoting.

    ``n`` eliminations, each one element-wise update of the ``[n, n + m]`` block (a few
    fused ops per step instead of a solver call or ``n (n + 1) / 2`` scalar pieces). The
    pivots of symmetric Gaussian elimination are the ``D`` of ``A = L D L'``, so
    ``ok`` (every pivot > 0) says exactly that ``A`` is positive definite, where
    elimination without pivoting is as stable as a Cholesky factorisation. A
    non-positive pivot is replaced by 1 (values stay finite; ``ok`` is False).
    """
    n = A.shape[-1]
    M = jnp.concatenate([A, Bm], axis=-1)
    ok = None
    for j in range(n):
        piv = M[..., j, j]
        ok_j = piv > 0
        ok = ok_j if ok is None else ok & ok_j
        r = M[..., j, :] / jnp.where(ok_j, piv, jnp.ones_like(piv))[..., None]
        M = M - M[..., :, j, None] * r[..., None, :]
        M = M.at[..., j, :].set(r)
    return M[..., n:], ok


def _chol_columns(A):
    """Lower Cholesky factor of symmetric ``A [..., n, n]`` by ``n`` column updates.

    Right-looking: column ``j`` is ``A_j[:, j] / sqrt(A_j[j, j])`` (zero above ``j``),
    then ``A_{j+1} = A_j - c c'``: ``n`` element-wise updates of the whole block.
    Returns ``(L, ok)``; ``ok`` is False where a pivot was not positive (it is then
    replaced by 1, values stay finite).
    """
    n = A.shape[-1]
    rows = jnp.arange(n)
    cols = []
    ok = None
    for j in range(n):
        d = A[..., j, j]
        ok_j = d > 0
        ok = ok_j if ok is None else ok & ok_j
        c = A[..., :, j] / jnp.sqrt(jnp.where(ok_j, d, jnp.ones_like(d)))[..., None]
        c = jnp.where(rows >= j, c, 0.0)
        cols.append(c)
        if j + 1 < n:
            A = A - c[..., :, None] * c[..., None, :]
    return jnp.stack(cols, axis=-1), ok


def _homogeneous_cost(cost, dX):
    """``Cbar [T, dY+1, dY+1]``: ``1/2 ybar' Cbar ybar = 1/2 y' Cm y + y' cv`` for ``ybar = [x; 1; u]``."""
    Cm, cv = cost.Cm, cost.cv
    T = Cm.shape[0]
    z = jnp.zeros((T, 1, 1), Cm.dtype)
    return jnp.concatenate(
        [
            jnp.concatenate([Cm[:, :dX, :dX], cv[:, :dX, None], Cm[:, :dX, dX:]], axis=2),
            jnp.concatenate([cv[:, None, :dX], z, cv[:, None, dX:]], axis=2),
            jnp.concatenate([Cm[:, dX:, :dX], cv[:, dX:, None], Cm[:, dX:, dX:]], axis=2),
        ],
        axis=1,
    )


def _homogeneous_kl_cost(ref_policy):
    """``M' P M`` with ``M = [-K_r, -k_r, I]``: ``-log p_ref`` in ``ybar = [x; 1; u]``.

    (Its "1,1" entry ``k_r' P k_r`` is a constant the recursion never uses.) The
    contractions run over ``dU`` only, written as broadcast sums so XLA fuses them.
    """
    K, k, P = ref_policy.K, ref_policy.k, ref_policy.inv_cov
    T, dU, _ = K.shape
    eye = jnp.broadcast_to(jnp.eye(dU, dtype=K.dtype), (T, dU, dU))
    M = jnp.concatenate([-K, -k[..., None], eye], axis=2)  # [T, dU, n]
    PM = jnp.sum(P[:, :, :, None] * M[:, None, :, :], axis=2)  # [T, dU, n]
    return jnp.sum(M[:, :, :, None] * PM[:, :, None, :], axis=1)  # [T, n, n]


def _backward_homogeneous(dynamics, cost, ref_policy, eta, omega, unroll, solver):
    """The same recursion in homogeneous coordinates ``ybar = [x; 1; u]``.

    With ``Vbar = [[Vxx, Vx], [Vx', *]]``, ``Fbar_t = [[A_t, fv_t, B_t], [0, 1, 0]]`` and
    ``Cbar_t`` holding ``fcv_t`` in its "1" row and column, ``Qbar = Cbar + Fbar' Vbar Fbar``
    holds ``Qtt`` and ``Qt`` at once, ``Kbar = -Quu^-1 Qbar_u,xbar = [K, k]`` and
    ``Vbar = Qbar_xbar,xbar + Qbar_xbar,u Kbar``: three small dots and one solve per
    step instead of eight. ``cov``, its Cholesky factor and the precision do not feed
    back, so they are computed after the scan, vectorised over T. The per-step solve
    ``solver``: ``"library"`` (``jnp.linalg.cholesky`` + ``cho_solve``, any ``dU``;
    ``method="homogeneous"``) or ``"gj"`` (:func:`_gauss_jordan`, ``dU`` vector
    eliminations, for ``dU <= 7``; ``method="fused"``).
    """
    dX = dynamics.Fm.shape[-2]
    dU = ref_policy.K.shape[-2]
    dt = float_dtype(cost.Cm)
    T = cost.Cm.shape[0]
    n1 = dX + 1
    eta = jnp.asarray(eta, dt)
    omega = jnp.asarray(omega, dt)
    denom = eta + omega
    denom = jnp.where(denom > 0, denom, jnp.ones_like(denom))
    Cbar = (_homogeneous_cost(cost, dX) + eta * _homogeneous_kl_cost(ref_policy)) / denom
    Fm = dynamics.Fm.astype(dt)
    fv = dynamics.fv.astype(dt)
    one_row = jnp.concatenate([jnp.zeros((T, 1, dX), dt), jnp.ones((T, 1, 1), dt), jnp.zeros((T, 1, dU), dt)], axis=2)
    Fbar = jnp.concatenate(
        [jnp.concatenate([Fm[:, :, :dX], fv[:, :, None], Fm[:, :, dX:]], axis=2), one_row], axis=1
    )
    Fbar = Fbar.at[-1].set(0.0)  # the horizon ends after step T-1 (V_T = 0)

    def step(Vbar, xs):
        C_t, F_t = xs
        Q = C_t + _mm(F_t.T, _mm(Vbar, F_t))
        Q = _sym(Q)
        Quu = Q[n1:, n1:]
        Qux = Q[n1:, :n1]
        if solver == "gj":
            Kbar, ok = _gauss_jordan(Quu, Qux)
            Kbar = -Kbar
        else:
            Lm = jnp.linalg.cholesky(Quu)
            ok = jnp.all(jnp.isfinite(Lm)) & jnp.all(jnp.diagonal(Lm) > 0)
            Lm = jnp.where(ok, Lm, jnp.eye(dU, dtype=dt))
            Kbar = -cho_solve((Lm, True), Qux)
        # failed pivot: K = 0 and the recursion restarts from V = 0. (Overflow is
        # detected after the scan, vectorised over T: a per-step reduction costs ~10%.)
        Kbar = jnp.where(ok, Kbar, 0.0)
        Vnew = jnp.where(ok, _sym(Q[:n1, :n1] + _mm(Q[:n1, n1:], Kbar)), 0.0)
        return Vnew, (Kbar, Quu, ok)

    _, (Kbar, Quu, ok) = lax.scan(step, jnp.zeros((n1, n1), dt), (Cbar, Fbar), reverse=True, unroll=unroll)
    return _finish_policy(Kbar, Quu, ok, dX, solver)


def _finish_policy(Kbar, Quu, ok, dX, solver):
    """The controller from the recursion's ``Kbar [T, dU, dX+1] = [K, k]`` and ``Quu [T, dU, dU]``.

    ``cov = Quu^-1`` and its Cholesky factor, vectorised over ``T``; a step whose ``ok``
    is False, or with a non-finite value, gets ``K = 0, k = 0, cov = chol = inv_cov = I``.
    Returns ``(policy, all(ok))``.
    """
    T, dU = Quu.shape[0], Quu.shape[-1]
    dt = Quu.dtype
    finite = jnp.all(jnp.isfinite(Kbar), axis=(-2, -1)) & jnp.all(jnp.isfinite(Quu), axis=(-2, -1))
    ok = ok & finite
    Kbar = jnp.where(ok[:, None, None], Kbar, 0.0)
    eye = jnp.broadcast_to(jnp.eye(dU, dtype=dt), (T, dU, dU))
    okb = ok[:, None, None]
    Quu = jnp.where(okb, Quu, eye)
    if solver == "gj":
        cov, _ = _gauss_jordan(Quu, eye)
        cov = _sym(cov)
        chol, ok_c = _chol_columns(cov)
    else:
        Lm = jnp.linalg.cholesky(Quu)
        cov = cho_solve((Lm, True), eye)
        chol = jnp.linalg.cholesky(cov)
        ok_c = jnp.all(jnp.isfinite(chol), axis=(-2, -1))
    ok = ok & ok_c
    okb = ok[:, None, None]
    policy = LinearGaussianPolicy(
        K=Kbar[:, :, :dX],
        k=Kbar[:, :, dX],
        cov=jnp.where(okb, cov, eye),
        chol=jnp.where(okb, chol, eye),
        inv_cov=Quu,
    )
    return policy, jnp.all(ok)


def backward_parallel_raw(dynamics, cost, ref_policy, eta, omega):
    """The parallel-in-time pass (the module docstring): ``(policy, ok, ok_cuu)``.

    Value functions of all steps by an associative scan, then ``Q_t``, the gains and
    covariances for all ``t`` at once (vectorised over ``T``). ``ok_cuu`` ("usable") is
    False when some per-step ``Cuu`` of the augmented cost is not positive definite, or
    when the scan's value functions fail the sequential recursion's own identity
    ``Vxx_t = sym(Qxx_t + Qxu_t K_t)``, ``Vx_t = Qx_t + Qxu_t k_t`` (``Q_t`` built from
    ``V_{t+1}``) by more than ``sqrt(eps)`` relative (e.g. products of unstable
    transitions overflowing or losing precision in float32), or when some ``Quu`` is not
    PD: the result is then not used and the caller runs a sequential variant. Measured
    residuals on well-posed problems: ~1e-7 (float32), ~1e-16 (float64).
    """
    dX = dynamics.Fm.shape[-2]
    fcost = augment_cost(cost, ref_policy, eta, omega)
    dt = fcost.Cm.dtype
    T = fcost.Cm.shape[0]
    last = (jnp.arange(T) < T - 1).astype(dt)  # the last transition never enters (V_T = 0)
    Fm = jnp.where(last[:, None, None] > 0, dynamics.Fm.astype(dt), 0.0)
    fv = jnp.where(last[:, None] > 0, dynamics.fv.astype(dt), 0.0)
    A, Bm = Fm[:, :, :dX], Fm[:, :, dX:]
    Vxx, Vx, ok_cuu = value_functions(fcost.Cm, fcost.cv, A, Bm, fv, _gauss_jordan)
    # V_{t+1} for step t (V_T = 0)
    S = jnp.concatenate([Vxx[1:], jnp.zeros((1, dX, dX), dt)])
    s = jnp.concatenate([Vx[1:], jnp.zeros((1, dX), dt)])
    Qtt = _sym(fcost.Cm + _mm(jnp.swapaxes(Fm, -1, -2), _mm(S, Fm)))
    Qt = fcost.cv + jnp.einsum("tji,tj->ti", Fm, s + jnp.einsum("tij,tj->ti", S, fv, precision=_HI), precision=_HI)
    Quu = Qtt[:, dX:, dX:]
    X, ok = _gauss_jordan(Quu, jnp.concatenate([Qtt[:, dX:, :dX], Qt[:, dX:, None]], axis=-1))
    # consistency with the sequential recursion, per step (where Quu is PD)
    Qxu = Qtt[:, :dX, dX:]
    Vpred = _sym(Qtt[:, :dX, :dX] - _mm(Qxu, X[:, :, :dX]))
    vpred = Qt[:, :dX] - jnp.einsum("tij,tj->ti", Qxu, X[:, :, dX], precision=_HI)
    err = jnp.max(jnp.abs(Vpred - Vxx), axis=(-2, -1)) + jnp.max(jnp.abs(vpred - Vx), axis=-1)
    size = jnp.max(jnp.abs(Vxx), axis=(-2, -1)) + jnp.max(jnp.abs(Vx), axis=-1)
    floor = 1e-6 * jnp.max(size) + jnp.finfo(dt).tiny
    consistent = jnp.all(err <= jnp.sqrt(jnp.finfo(dt).eps) * (size + floor))
    # a non-PD Quu is left to the sequential pass too: it may be an artefact of an
    # inaccurate scan (seen with explosive dynamics in float32), and the sequential
    # variants' failure semantics (restart from V = 0) are then kept exactly
    usable = ok_cuu & consistent & jnp.all(ok) & jnp.all(jnp.isfinite(Vxx)) & jnp.all(jnp.isfinite(Vx))
    policy, ok = _finish_policy(-X, Quu, ok, dX, "gj")
    return policy, ok & usable, usable


def _backward_parallel(dynamics, cost, ref_policy, eta, omega, unroll):
    """One problem, ``method="parallel"``: :func:`backward_parallel_raw`, or where its
    result is not usable, the sequential ``"fused"`` pass (``lax.cond``; batches go
    through :func:`_parallel_batched`, one decision per batch)."""
    policy, ok, ok_cuu = backward_parallel_raw(dynamics, cost, ref_policy, eta, omega)
    return lax.cond(
        ok_cuu,
        lambda: (policy, ok),
        lambda: backward(dynamics, cost, ref_policy, eta, omega, "fused", unroll),
    )



# --------------------------------------------------------------------------------------
# Parallel in time: the elements and their combination.
# --------------------------------------------------------------------------------------


def combine(later, earlier):
    """``earlier (x) later`` for ``lax.associative_scan(..., reverse=True)`` (``fn(later, earlier)``).

    Each argument is a tuple ``(A [..., n, n], b [..., n], C [..., n, n], eta [..., n],
    J [..., n, n])``; see the module docstring.
    """
    Ai, bi, Ci, ei, Ji = earlier
    Aj, bj, Cj, ej, Jj = later
    n = Ai.shape[-1]
    eye = jnp.eye(n, dtype=Ai.dtype)
    rhs = jnp.concatenate([Ai, (bi + jnp.einsum("...ij,...j->...i", Ci, ej, precision=_HI))[..., None], Ci], axis=-1)
    Y = jnp.linalg.solve(eye + _mm(Ci, Jj), rhs)
    YA, Yb, YC = Y[..., :n], Y[..., n], Y[..., n + 1 :]
    A = _mm(Aj, YA)
    b = jnp.einsum("...ij,...j->...i", Aj, Yb, precision=_HI) + bj
    C = _sym(_mm(_mm(Aj, YC), _t(Aj))) + Cj
    e = jnp.einsum("...ji,...j->...i", YA, ej - jnp.einsum("...ij,...j->...i", Jj, bi, precision=_HI), precision=_HI) + ei
    J = _sym(_mm(_t(YA), _mm(Jj, Ai))) + Ji
    return A, b, C, e, J


def elements(fCm, fcv, A, Bm, f, solve_uu):
    """Per-step elements ``(Ahat, b, Chat, eta, J)`` (leaves ``[T, ...]``) and ``ok_cuu [T]``.

    ``fCm [T, n+m, n+m]``, ``fcv [T, n+m]`` the augmented cost; ``A [T, n, n]``,
    ``Bm [T, n, m]``, ``f [T, n]`` the dynamics with the last step's zeroed;
    ``solve_uu(Cuu, R) -> (Cuu^-1 R, ok)`` a symmetric positive-definite solve.
    """
    n = A.shape[-1]
    Cxx, Cxu, Cuu = fCm[:, :n, :n], fCm[:, :n, n:], fCm[:, n:, n:]
    cx, cu = fcv[:, :n], fcv[:, n:]
    X, ok = solve_uu(Cuu, jnp.concatenate([_t(Cxu), cu[..., None], _t(Bm)], axis=-1))
    Xux, Xu, XB = X[..., :n], X[..., n], X[..., n + 1 :]
    J = _sym(Cxx - _mm(Cxu, Xux))
    eta = jnp.einsum("tij,tj->ti", Cxu, Xu, precision=_HI) - cx
    Ahat = A - _mm(Bm, Xux)
    b = f - jnp.einsum("tij,tj->ti", Bm, Xu, precision=_HI)
    Chat = _sym(_mm(Bm, XB))
    return (Ahat, b, Chat, eta, J), ok


def value_functions(fCm, fcv, A, Bm, f, solve_uu):
    """``(Vxx [T, n, n], Vx [T, n], ok_cuu)``: the value function of every step, by associative scan.

    ``Vxx_t``, ``Vx_t`` are those of step ``t`` (the sequential recursion's ``Vxx_t``
    after step ``t``); ``ok_cuu`` is False if some ``Cuu`` was not positive definite
    (the elements are then meaningless).
    """
    elems, ok = elements(fCm, fcv, A, Bm, f, solve_uu)
    _, _, _, eta, J = lax.associative_scan(combine, elems, reverse=True)
    return J, -eta, jnp.all(ok)
