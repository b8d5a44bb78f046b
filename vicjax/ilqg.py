"""The C-step of guided policy search: KL-constrained, maximum-entropy LQG ("iLQG").

Problem (``gps-algorithm.md``, C-step): given time-varying linear-Gaussian dynamics
``x_{t+1} ~ N(Fm_t y_t + fv_t, W_t)`` with ``y_t = [x_t; u_t]``, a quadratic cost
``l_t(y) = 1/2 y' Cm_t y + y' cv_t`` and a reference linear-Gaussian controller
``p_ref(u|x) = N(K_r x + k_r, S_r)``, find the linear-Gaussian controller ``p`` that solves

    min_p  E_p[sum_t l_t] - omega H(p)   subject to   sum_t KL(p_t || p_ref,t) <= eps.

For a fixed Lagrange multiplier ``eta`` the Lagrangian is an ordinary maximum-entropy
LQG problem with the augmented cost

    fCm = (Cm + eta PKLm) / (eta + omega),   fcv = (cv + eta PKLv) / (eta + omega),

where ``-log p_ref(u|x) = 1/2 y' PKLm y + y' PKLv + const`` (:func:`kl_cost_terms`). Its
solution is one Riccati sweep, :func:`backward_pass`. :func:`forward_pass` propagates
the Gaussian state-action marginals, :func:`kl_divergence` and :func:`expected_cost`
evaluate them, and :func:`update` searches ``eta`` so the KL constraint holds (the dual
problem), all inside one ``jax.jit`` program. The backward pass comes in several
equivalent variants (``method=``: sequential scans, a parallel-in-time associative
scan, a one-kernel Pallas form); ``"auto"`` picks one by backend and batch size. :func:`update_bisection` is the reference
implementation's sequential log-space bisection, kept for comparison.

Shapes: ``T`` steps, ``dX`` state, ``dU`` action, ``dY = dX + dU``. Every function is
pure, works under ``jax.jit`` and ``jax.vmap`` (a leading batch axis on every leaf: many
independent problems at once), in float32 and float64 (the dtype of the inputs).

Public functions validate their arguments when called with concrete arrays (shapes,
and finiteness); under ``jit``/``vmap`` only shapes are checked (at trace time, free).

References:
  S. Levine, P. Abbeel, "Learning Neural Network Policies with Guided Policy Search
  under Unknown Dynamics", NIPS 2014.
  W. Montgomery, S. Levine, "Guided Policy Search as Approximate Mirror Descent",
  NIPS 2016.
  J. Luo et al., "Reinforcement Learning on Variable Impedance Controller for
  High-Precision Robotic Assembly", ICRA 2019, section "Iterative
  Linear-Quadratic-Gaussian Controller".

Example:
  >>> import jax, jax.numpy as jnp
  >>> from vicjax import ilqg
  >>> from vicjax.types import LinearGaussianDynamics, QuadraticCost
  >>> T, dX, dU = 5, 2, 1
  >>> Fm = jnp.tile(jnp.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.1]]), (T, 1, 1))
  >>> dyn = LinearGaussianDynamics(Fm, jnp.zeros((T, dX)), jnp.tile(0.01 * jnp.eye(dX), (T, 1, 1)),
  ...                              jnp.ones(dX), 0.1 * jnp.eye(dX))
  >>> cost = QuadraticCost(jnp.tile(jnp.eye(dX + dU), (T, 1, 1)), jnp.zeros((T, dX + dU)))
  >>> ref = ilqg.make_policy(jnp.zeros((T, dU, dX)), jnp.zeros((T, dU)), jnp.tile(jnp.eye(dU), (T, 1, 1)))
  >>> policy, eta, kl = jax.jit(ilqg.update)(dyn, cost, ref, 0.5, 1.0)
  >>> bool(abs(kl - 0.5) <= 0.05)
  True
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import custom_batching, lax
from jax.scipy.linalg import cho_solve

from vicjax import _riccati
from vicjax._checks import check_finite, check_shape
from vicjax.types import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost, TrajectoryDistribution

__all__ = [
    "METHODS",
    "UpdateInfo",
    "augment_cost",
    "backward_pass",
    "default_backward_method",
    "default_num_candidates",
    "expected_cost",
    "forward_pass",
    "kl_cost_terms",
    "kl_divergence",
    "make_policy",
    "update",
    "update_bisection",
    "update_with_info",
]

_HI = lax.Precision.HIGHEST  # no TF32 shortcuts on GPUs: float32 results must match the reference


def _mm(a, b):
    return jnp.matmul(a, b, precision=_HI)


def _sym(a):
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


# --------------------------------------------------------------------------------------
# Argument validation (API boundary, outside jit).
# --------------------------------------------------------------------------------------


def _check_type(name, x, cls):
    if not isinstance(x, cls):
        raise TypeError(f"{name}: expected a vicjax.types.{cls.__name__}, got {type(x).__name__}")


def _check_policy(name, policy, dims):
    _check_type(name, policy, LinearGaussianPolicy)
    check_shape(f"{name}.K", policy.K, ("T", "dU", "dX"), dims)
    check_shape(f"{name}.k", policy.k, ("T", "dU"), dims)
    for field in ("cov", "chol", "inv_cov"):
        check_shape(f"{name}.{field}", getattr(policy, field), ("T", "dU", "dU"), dims)
    for field in policy._fields:
        check_finite(f"{name}.{field}", getattr(policy, field))
    return dims


def _check_finite_slice(name, x):
    """``check_finite`` on ``x[:-1]`` (concrete inputs only; no op is traced otherwise)."""
    if not isinstance(x, jax.core.Tracer):
        check_finite(name + "[:-1]", np.asarray(x)[:-1])


def _check_dynamics(name, dynamics, dims):
    _check_type(name, dynamics, LinearGaussianDynamics)
    check_shape(f"{name}.Fm", dynamics.Fm, ("T", "dX", None), dims)
    dY = np.shape(dynamics.Fm)[-1]
    if "dU" in dims and dY != dims["dX"] + dims["dU"]:
        raise ValueError(
            f"{name}.Fm: expected shape [T, dX, dX + dU] = [{dims['T']}, {dims['dX']}, "
            f"{dims['dX'] + dims['dU']}], got {list(np.shape(dynamics.Fm))}"
        )
    dims.setdefault("dU", dY - dims["dX"])
    dims.setdefault("dY", dY)
    check_shape(f"{name}.fv", dynamics.fv, ("T", "dX"), dims)
    check_shape(f"{name}.cov", dynamics.cov, ("T", "dX", "dX"), dims)
    check_shape(f"{name}.x0_mean", dynamics.x0_mean, ("dX",), dims)
    check_shape(f"{name}.x0_cov", dynamics.x0_cov, ("dX", "dX"), dims)
    # The last step's transition is unused (the horizon ends there): it may hold anything.
    _check_finite_slice(f"{name}.Fm", dynamics.Fm)
    _check_finite_slice(f"{name}.fv", dynamics.fv)
    _check_finite_slice(f"{name}.cov", dynamics.cov)
    check_finite(f"{name}.x0_mean", dynamics.x0_mean)
    check_finite(f"{name}.x0_cov", dynamics.x0_cov)
    return dims


def _check_cost(name, cost, dims):
    _check_type(name, cost, QuadraticCost)
    if "dX" in dims and "dU" in dims:
        dims.setdefault("dY", dims["dX"] + dims["dU"])
    check_shape(f"{name}.Cm", cost.Cm, ("T", "dY", "dY"), dims)
    check_shape(f"{name}.cv", cost.cv, ("T", "dY"), dims)
    check_finite(f"{name}.Cm", cost.Cm)
    check_finite(f"{name}.cv", cost.cv)
    return dims


def _check_traj(name, traj, dims):
    _check_type(name, traj, TrajectoryDistribution)
    if "dX" in dims and "dU" in dims:
        dims.setdefault("dY", dims["dX"] + dims["dU"])
    check_shape(f"{name}.mu", traj.mu, ("T", "dY"), dims)
    check_shape(f"{name}.sigma", traj.sigma, ("T", "dY", "dY"), dims)
    check_finite(f"{name}.mu", traj.mu)
    check_finite(f"{name}.sigma", traj.sigma)
    return dims


def _check_scalar(name, x, positive=False, nonnegative=False):
    check_shape(name, x, ())
    check_finite(name, x)
    if isinstance(x, jax.core.Tracer):
        return
    v = float(np.asarray(x))
    if positive and not v > 0:
        raise ValueError(f"{name}: must be > 0, got {v}")
    if nonnegative and not v >= 0:
        raise ValueError(f"{name}: must be >= 0, got {v}")


def _check_problem(dynamics, cost, ref_policy):
    dims: dict[str, int] = {}
    _check_policy("ref_policy", ref_policy, dims)
    _check_dynamics("dynamics", dynamics, dims)
    _check_cost("cost", cost, dims)
    return dims


def _dtype(*xs):
    dt = jnp.result_type(*xs)
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.result_type(float)


# --------------------------------------------------------------------------------------
# Building blocks.
# --------------------------------------------------------------------------------------


def make_policy(K: jax.Array, k: jax.Array, cov: jax.Array) -> LinearGaussianPolicy:
    """A :class:`LinearGaussianPolicy` with its Cholesky factor and precision filled in.

    Args:
      K: ``[T, dU, dX]`` gains.
      k: ``[T, dU]`` offsets.
      cov: ``[T, dU, dU]`` positive-definite action covariances (symmetrised here).

    Returns:
      ``LinearGaussianPolicy(K, k, cov, chol=cholesky(cov) (lower), inv_cov=cov^-1)``.
    """
    dims: dict[str, int] = {}
    check_shape("K", K, ("T", "dU", "dX"), dims)
    check_shape("k", k, ("T", "dU"), dims)
    check_shape("cov", cov, ("T", "dU", "dU"), dims)
    for name, x in (("K", K), ("k", k), ("cov", cov)):
        check_finite(name, x)
    cov = _sym(jnp.asarray(cov))
    chol = jnp.linalg.cholesky(cov)
    eye = jnp.broadcast_to(jnp.eye(cov.shape[-1], dtype=cov.dtype), cov.shape)
    inv_cov = _sym(cho_solve((chol, True), eye))
    return LinearGaussianPolicy(jnp.asarray(K), jnp.asarray(k), cov, chol, inv_cov)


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
    dt = _dtype(cost.Cm)
    eta = jnp.asarray(eta, dt)
    omega = jnp.asarray(omega, dt)
    PKLm, PKLv = kl_cost_terms(ref_policy)
    denom = eta + omega
    denom = jnp.where(denom > 0, denom, jnp.ones_like(denom))
    return QuadraticCost((cost.Cm + eta * PKLm) / denom, (cost.cv + eta * PKLv) / denom)


# --------------------------------------------------------------------------------------
# Backward pass: the reference sequential Riccati sweep and a fused variant.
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


def _chol_unrolled(A, n):
    """Lower Cholesky of ``A [..., n, n]`` as unrolled element-wise jnp (XLA fuses it).

    Returns ``(rows, inv_diag, ok)`` where ``rows[i][j]`` (``j <= i``) are the factor's
    entries ``[...]``, ``inv_diag[i] = 1 / L_ii`` and ``ok`` says every pivot was > 0
    (non-positive pivots are replaced by 1 so all values stay finite).
    """
    L = [[None] * n for _ in range(n)]
    inv_d = [None] * n
    ok = None
    for j in range(n):
        s = A[..., j, j]
        for m in range(j):
            s = s - L[j][m] * L[j][m]
        ok_j = s > 0
        ok = ok_j if ok is None else ok & ok_j
        d = jnp.sqrt(jnp.where(ok_j, s, jnp.ones_like(s)))
        L[j][j] = d
        inv_d[j] = 1.0 / d
        for i in range(j + 1, n):
            s = A[..., i, j]
            for m in range(j):
                s = s - L[i][m] * L[j][m]
            L[i][j] = s * inv_d[j]
    return L, inv_d, ok


def _stack_lower(L, n, like):
    zero = jnp.zeros_like(like)
    return jnp.stack([jnp.stack([L[i][j] if j <= i else zero for j in range(n)], -1) for i in range(n)], -2)


def _step_solve_fused(Quu, Qux, Qu):
    """Per-step solve for small ``dU`` in fused element-wise form (no solver library calls)."""
    n = Quu.shape[-1]
    L, inv_d, ok = _chol_unrolled(Quu, n)
    # Right-hand sides [I | Qux | Qu]: one forward + one back substitution gives
    # Quu^-1, Quu^-1 Qux and Quu^-1 Qu at once.
    eye = jnp.eye(n, dtype=Quu.dtype)
    B = jnp.concatenate([eye, Qux, Qu[..., None]], axis=-1)  # [n, n + dX + 1]
    z = [None] * n
    for i in range(n):
        s = B[..., i, :]
        for j in range(i):
            s = s - L[i][j] * z[j]
        z[i] = s * inv_d[i]
    x = [None] * n
    for i in reversed(range(n)):
        s = z[i]
        for j in range(i + 1, n):
            s = s - L[j][i] * x[j]
        x[i] = s * inv_d[i]
    X = jnp.stack(x, axis=-2)
    cov = X[..., :n]
    K = -X[..., n:-1]
    k = -X[..., -1]
    C, _, ok_c = _chol_unrolled(cov, n)
    chol = _stack_lower(C, n, cov[..., 0, 0])
    return K, k, cov, chol, ok & ok_c


_STEP_SOLVERS = {"scan": _step_solve_library, "unrolled": _step_solve_fused}
METHODS = ("auto", "scan", "unrolled", "homogeneous", "fused", "parallel", "pallas")
_MAX_FUSED_DU = 7


# method="auto" on accelerators, by batch size: (largest batch, method, unroll), first
# match wins. From the H100 run of benchmarks/bench_ilqg.py (session 4, JAX 0.11.2; its
# "auto table" line; benchmarks/README.md): parallel-in-time at B = 1 (2.42 ms vs fused
# 2.54), fused with unroll 4 at B = 64 (3.57 ms vs parallel 5.14), fused unroll 1 from
# B = 1024 (11.4 ms vs parallel 49; B = 8192: 65 ms vs unroll 4's 75).
_ACCEL_AUTO = ((1, "parallel", 1), (64, "fused", 4), (None, "fused", 1))


def default_backward_method(
    dU: int, backend: str | None = None, batched: bool = False, batch_size: int | None = None
) -> tuple[str, int]:
    """The backward-pass variant :func:`backward_pass` uses for ``method="auto"``.

    CPU: ``"fused"`` (homogeneous coordinates, ``dU`` vector Gauss-Jordan eliminations
    per step) for ``dU <= 7``, ``"homogeneous"`` otherwise; under ``jax.vmap``
    ``"scan"``, as before this variant set existed: MDGPS runs vmap the C-step over
    conditions, and their outcome after a dozen iterations depends on which of the
    eta candidates within the 10% KL tolerance is accepted, which rounding-level
    differences between variants change (measured on the linear MDGPS test problem:
    iteration 0 identical, then diverging trajectories, both valid), so batched CPU
    results are kept bit-identical to earlier versions. (A ``lax.map`` of ``"fused"``
    was faster per problem at full size, ``benchmarks/README.md``.) Accelerators: by
    batch size (``1`` when not batched), ``"parallel"`` (associative scan, ``O(log T)``
    depth) for small batches and ``"fused"`` for large ones (``_ACCEL_AUTO``; see
    ``benchmarks/README.md``). ``"parallel"`` falls back to ``"fused"`` by itself where
    some per-step ``Cuu`` or ``Quu`` is not positive definite or its value functions
    fail the recursion's identity (:func:`_backward_parallel_raw`).

    Args:
      dU: action size.
      backend: ``jax.default_backend()`` when ``None``.
      batched: the pass runs under ``jax.vmap`` (many problems at once).
      batch_size: the batch size when batched (``None``: unknown, taken as large).

    Returns:
      ``(method, unroll)``.
    """
    backend = jax.default_backend() if backend is None else backend
    if backend == "cpu":
        if batched:
            return "scan", 1
        return ("homogeneous", 1) if dU > _MAX_FUSED_DU else ("fused", 1)
    size = 1 if not batched else batch_size
    for max_b, method, unroll in _ACCEL_AUTO:
        if max_b is None or (size is not None and size <= max_b):
            if method == "fused" and dU > _MAX_FUSED_DU:
                method = "homogeneous"
            return method, unroll
    return ("homogeneous", 1) if dU > _MAX_FUSED_DU else ("fused", 1)


def _backward(dynamics, cost, ref_policy, eta, omega, method, unroll):
    """Unvalidated backward pass; see :func:`backward_pass`."""
    dU = ref_policy.K.shape[-2]
    if method == "auto":
        return _backward_auto(dynamics, cost, ref_policy, eta, omega, unroll)
    unroll = 1 if unroll is None else unroll
    if method in ("unrolled", "fused") and dU > _MAX_FUSED_DU:
        method = {"unrolled": "scan", "fused": "homogeneous"}[method]
    if method in ("homogeneous", "fused"):
        solver = "gj" if method == "fused" else "library"
        return _backward_homogeneous(dynamics, cost, ref_policy, eta, omega, unroll, solver)
    if method == "parallel":
        return _backward_auto(dynamics, cost, ref_policy, eta, omega, unroll, fixed="parallel")
    if method == "pallas":
        if _dtype(cost.Cm) != jnp.float32:  # the kernel computes in float32
            return _backward(dynamics, cost, ref_policy, eta, omega, "fused", unroll)
        return _backward_pallas(dynamics, cost, ref_policy, eta, omega)
    return _backward_sequential(dynamics, cost, ref_policy, eta, omega, method, unroll)


def _backward_auto(dynamics, cost, ref_policy, eta, omega, unroll, fixed=None):
    """``method="auto"``: :func:`default_backward_method`, and under ``jax.vmap``
    :func:`default_backward_method` with ``batched=True`` (a ``custom_vmap`` rule, so a
    batch of problems takes the variant that is fastest batched on this backend).
    ``fixed="parallel"``: ``method="parallel"`` with the same batching rule (its
    positive-definiteness fallback decided once per batch, not per problem)."""
    dU = ref_policy.K.shape[-2]
    dt = _dtype(cost.Cm)

    def choose(**kw):
        return (fixed, 1) if fixed is not None else default_backward_method(dU, **kw)

    def one(*a):
        method, auto_unroll = choose()
        u = auto_unroll if unroll is None else unroll
        if method == "parallel":
            return _backward_parallel(*a, u)
        return _backward(*a, method, u)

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
        return jax.jvp(one, primals, tangents)

    return run_differentiable(dynamics, cost, ref_policy, jnp.asarray(eta, dt), jnp.asarray(omega, dt))


def _run_batched(axis_size, in_batched, args, dU, unroll, choose):
    """The ``vmap`` rule of :func:`_backward_auto`: the batched variant for this backend and batch size."""
    backend = jax.default_backend()
    method, auto_unroll = choose(backend=backend, batched=True, batch_size=axis_size)
    u = auto_unroll if unroll is None else unroll
    args = jax.tree.map(
        lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)), args, tuple(in_batched)
    )
    if (backend != "cpu" or method == "parallel") and axis_size == 1:  # a batch of one: the one-problem program
        a0 = jax.tree.map(lambda x: x[0], args)
        one = _backward_parallel(*a0, u) if method == "parallel" else _backward(*a0, method, u)
        out = jax.tree.map(lambda x: x[None], one)
    elif method == "parallel":
        out = _parallel_batched(args, u)
    else:
        out = jax.vmap(lambda *a: _backward(*a, method, u))(*args)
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
        policy, ok, ok_cuu = jax.vmap(_backward_parallel_raw)(*args)
        return lax.cond(
            jnp.all(ok_cuu),
            lambda: (policy, ok),
            lambda: jax.vmap(lambda *a: _backward(*a, "fused", unroll))(*args),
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


def _backward_sequential(dynamics, cost, ref_policy, eta, omega, method, unroll):
    """The reference layout: ``Qtt``, ``Qt`` and ``V`` as in the formulas, one step at a time."""
    dX = dynamics.Fm.shape[-2]
    dU = ref_policy.K.shape[-2]
    solve = _STEP_SOLVERS[method]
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
        K, k, cov, chol, ok = solve(Quu, Qux, Qu)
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


def _cho_solve_unrolled(L, inv_d, B, n):
    """``(L L')^-1 B`` by unrolled substitution; ``B [..., n, m]``, ``L`` from :func:`_chol_unrolled`."""
    z = [None] * n
    for i in range(n):
        acc = B[..., i, :]
        for j in range(i):
            acc = acc - L[i][j][..., None] * z[j]
        z[i] = acc * inv_d[i][..., None]
    x = [None] * n
    for i in reversed(range(n)):
        acc = z[i]
        for j in range(i + 1, n):
            acc = acc - L[j][i][..., None] * x[j]
        x[i] = acc * inv_d[i][..., None]
    return jnp.stack(x, axis=-2)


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
    ``solver``: ``"library"`` (``jnp.linalg.cholesky`` + ``cho_solve``), ``"cholesky"``
    (Cholesky and substitutions unrolled into scalar element-wise jnp) or ``"gj"``
    (:func:`_gauss_jordan`, ``dU`` vector eliminations); the last two for ``dU <= 7``.
    """
    dX = dynamics.Fm.shape[-2]
    dU = ref_policy.K.shape[-2]
    dt = _dtype(cost.Cm)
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
        elif solver == "cholesky":
            L, inv_d, ok = _chol_unrolled(Quu, dU)
            Kbar = -_cho_solve_unrolled(L, inv_d, Qux, dU)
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
    elif solver == "cholesky":
        L, inv_d, _ = _chol_unrolled(Quu, dU)
        cov = _cho_solve_unrolled(L, inv_d, eye, dU)
        C, _, ok_c = _chol_unrolled(cov, dU)
        chol = _stack_lower(C, dU, cov[..., 0, 0])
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


def _backward_parallel_raw(dynamics, cost, ref_policy, eta, omega):
    """The parallel-in-time pass (:mod:`vicjax._riccati`): ``(policy, ok, ok_cuu)``.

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
    Vxx, Vx, ok_cuu = _riccati.value_functions(fcost.Cm, fcost.cv, A, Bm, fv, _gauss_jordan)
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


def _backward_pallas(dynamics, cost, ref_policy, eta, omega):
    """``method="pallas"``: the sequential recursion in one Pallas kernel per problem
    (:mod:`vicjax._riccati_pallas`; float32; interpret mode on the CPU)."""
    from vicjax import _riccati_pallas

    dX = dynamics.Fm.shape[-2]
    dU = ref_policy.K.shape[-2]
    fcost = augment_cost(cost, ref_policy, eta, omega)
    dt = fcost.Cm.dtype
    T = fcost.Cm.shape[0]
    keep = (jnp.arange(T) < T - 1)[:, None]
    Fm = jnp.where(keep[:, :, None], dynamics.Fm.astype(dt), 0.0)
    fv = jnp.where(keep, dynamics.fv.astype(dt), 0.0)
    Kbar, Quu, ok = _riccati_pallas.backward_kernel(fcost.Cm, fcost.cv, Fm, fv, dX, dU)
    return _finish_policy(Kbar.astype(dt), Quu.astype(dt), ok, dX, "gj")


def _backward_parallel(dynamics, cost, ref_policy, eta, omega, unroll):
    """One problem, ``method="parallel"``: :func:`_backward_parallel_raw`, or where its
    result is not usable, the sequential ``"fused"`` pass (``lax.cond``; batches go
    through :func:`_parallel_batched`, one decision per batch)."""
    policy, ok, ok_cuu = _backward_parallel_raw(dynamics, cost, ref_policy, eta, omega)
    return lax.cond(
        ok_cuu,
        lambda: (policy, ok),
        lambda: _backward(dynamics, cost, ref_policy, eta, omega, "fused", unroll),
    )


@functools.partial(jax.jit, static_argnames=("method", "unroll"))
def _backward_jit(dynamics, cost, ref_policy, eta, omega, method, unroll):
    return _backward(dynamics, cost, ref_policy, eta, omega, method, unroll)


def backward_pass(
    dynamics: LinearGaussianDynamics,
    cost: QuadraticCost,
    ref_policy: LinearGaussianPolicy,
    eta,
    omega=0.0,
    *,
    method: str = "auto",
    unroll: int | None = None,
) -> tuple[LinearGaussianPolicy, jax.Array]:
    """Maximum-entropy LQG on the KL-augmented cost: one backward Riccati sweep.

    With ``fCm, fcv = augment_cost(cost, ref_policy, eta, omega)`` and ``V_T = 0``, for
    ``t = T-1 .. 0``::

        Qtt = sym(fCm_t + Fm_t' Vxx_{t+1} Fm_t),  Qt = fcv_t + Fm_t' (Vx_{t+1} + Vxx_{t+1} fv_t)
        K_t = -Quu^-1 Qux,  k_t = -Quu^-1 Qu,  cov_t = Quu^-1,  inv_cov_t = Quu
        Vxx_t = sym(Qxx + Qxu K_t),  Vx_t = Qx + Qxu k_t

    (the dynamics covariance does not enter). ``chol_t`` is the lower Cholesky factor
    of ``cov_t``.

    Args:
      dynamics: ``LinearGaussianDynamics`` (``Fm [T, dX, dY]``, ``fv [T, dX]``; the last
        step's transition is unused).
      cost: ``QuadraticCost`` (``Cm [T, dY, dY]``, ``cv [T, dY]``).
      ref_policy: reference controller ``p_ref`` (leaves ``[T, dU, ...]``).
      eta: scalar KL multiplier ``>= 0``.
      omega: scalar entropy weight ``>= 0`` (0 in the reference).
      method: ``"scan"``: the formulas as written, library Cholesky and solves per
        step (the reference path the tests compare everything against);
        ``"unrolled"``: the same with the Cholesky and substitutions unrolled in
        element-wise jnp (``dU <= 7``); ``"homogeneous"``: the recursion in
        homogeneous coordinates ``[x; 1; u]`` (three dots and one solve per step,
        covariances after the scan), library Cholesky; ``"fused"``: homogeneous with
        ``Quu`` solved by ``dU`` vector Gauss-Jordan eliminations, no solver call
        (``dU <= 7``; larger ``dU`` falls back to ``"homogeneous"``, ``"unrolled"``
        to ``"scan"``); ``"parallel"``: parallel in time, the value functions by an
        associative scan of depth ``O(log T)`` (:mod:`vicjax._riccati`; needs every
        per-step ``Cuu`` positive definite, else it runs ``"fused"``); ``"pallas"``:
        the sequential recursion in one Pallas kernel per problem
        (:mod:`vicjax._riccati_pallas`; float32, float64 inputs run ``"fused"``; GPU,
        interpret mode elsewhere); ``"auto"``: :func:`default_backward_method` (by
        backend, and under ``vmap`` by batch size). All agree to rounding.
      unroll: ``lax.scan`` unroll factor (``None``: the method's default).

    Returns:
      ``(policy, ok)``: the controller (leaves ``[T, ...]``) and a boolean scalar, False
      where some ``Quu`` (or its inverse) was not positive definite (or a value
      overflowed). Never NaN: a failed step gets ``K = 0, k = 0, cov = chol = inv_cov =
      I`` and the recursion restarts from ``V = 0`` before it; the result is then not
      the solution: raise ``eta`` (:func:`update` does).

    Raises:
      ValueError / TypeError: naming the argument, for mismatched shapes or
        non-finite values (concrete inputs).
    """
    _check_problem(dynamics, cost, ref_policy)
    _check_scalar("eta", eta, nonnegative=True)
    _check_scalar("omega", omega, nonnegative=True)
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    return _backward_jit(dynamics, cost, ref_policy, eta, omega, method, unroll)


# --------------------------------------------------------------------------------------
# Forward pass, KL, expected cost.
# --------------------------------------------------------------------------------------


def _forward_states(dynamics, policy):
    """State marginals ``(mx [T, dX], Sx [T, dX, dX])`` of ``policy`` under ``dynamics``.

    ``Fm sigma_t Fm'`` is evaluated as ``Acl Sx Acl' + B cov B'`` with the closed-loop
    ``Acl = A + B K`` (the same quantity, fewer operations per step); the action blocks
    of ``sigma_t`` do not feed back, so they are assembled after the scan.
    """
    dt = _dtype(dynamics.Fm, policy.K)
    dX = policy.K.shape[-1]
    # the last step's transition is never used (zeroed: it may hold anything)
    Fm = dynamics.Fm.astype(dt).at[-1].set(0.0)
    A, Bm = Fm[:, :, :dX], Fm[:, :, dX:]
    Acl = A + _mm(Bm, policy.K)  # [T, dX, dX], vectorised over T
    BcB = _mm(_mm(Bm, policy.cov), jnp.swapaxes(Bm, -1, -2)) + dynamics.cov.astype(dt).at[-1].set(0.0)
    off = jnp.einsum("tij,tj->ti", Bm, policy.k, precision=_HI) + dynamics.fv.astype(dt).at[-1].set(0.0)

    def step(carry, xs):
        mx, Sx = carry
        Acl_t, BcB_t, off_t = xs
        return (_mm(Acl_t, mx) + off_t, _mm(_mm(Acl_t, Sx), Acl_t.T) + BcB_t), (mx, Sx)

    init = (dynamics.x0_mean.astype(dt), dynamics.x0_cov.astype(dt))
    _, (mx, Sx) = lax.scan(step, init, (Acl, BcB, off))
    return mx, Sx


def _forward_states_parallel(dynamics, policy):
    """:func:`_forward_states` as an associative scan (``O(log T)`` depth).

    Step ``t`` maps the state marginal ``(m, S)`` to ``(Acl m + off, Acl S Acl' + BcB)``;
    such affine maps compose associatively (``(Acl_2 Acl_1, Acl_2 off_1 + off_2,
    Acl_2 BcB_1 Acl_2' + BcB_2)``). The first step's map is applied to ``x0`` up front
    (a constant map), so the prefix compositions are the marginals themselves.
    """
    dt = _dtype(dynamics.Fm, policy.K)
    dX = policy.K.shape[-1]
    T = policy.K.shape[0]
    keep = (jnp.arange(T) < T - 1)[:, None, None]
    Fm = jnp.where(keep, dynamics.Fm.astype(dt), 0.0)
    A, Bm = Fm[:, :, :dX], Fm[:, :, dX:]
    Acl = A + _mm(Bm, policy.K)
    BcB = _mm(_mm(Bm, policy.cov), jnp.swapaxes(Bm, -1, -2)) + jnp.where(keep, dynamics.cov.astype(dt), 0.0)
    off = jnp.einsum("tij,tj->ti", Bm, policy.k, precision=_HI) + jnp.where(keep[:, :, 0], dynamics.fv.astype(dt), 0.0)
    m0 = dynamics.x0_mean.astype(dt)
    S0 = dynamics.x0_cov.astype(dt)
    off = off.at[0].add(_mm(Acl[0], m0))
    BcB = BcB.at[0].add(_mm(_mm(Acl[0], S0), Acl[0].T))
    Acl = Acl.at[0].set(0.0)

    def compose(first, second):
        A1, o1, S1 = first
        A2, o2, S2 = second
        return (
            _mm(A2, A1),
            jnp.einsum("...ij,...j->...i", A2, o1, precision=_HI) + o2,
            _sym(_mm(_mm(A2, S1), jnp.swapaxes(A2, -1, -2))) + S2,
        )

    _, mx, Sx = lax.associative_scan(compose, (Acl, off, BcB))
    mx = jnp.concatenate([m0[None], mx[:-1]])
    Sx = jnp.concatenate([S0[None], Sx[:-1]])
    return mx, Sx


def _forward(dynamics, policy):
    mx, Sx = _forward_states(dynamics, policy)
    K, k, cov = policy.K, policy.k, policy.cov.astype(mx.dtype)
    KS = _mm(K, Sx)  # [T, dU, dX]
    sigma = jnp.concatenate(
        [
            jnp.concatenate([Sx, jnp.swapaxes(KS, -1, -2)], axis=2),
            jnp.concatenate([KS, _mm(KS, jnp.swapaxes(K, -1, -2)) + cov], axis=2),
        ],
        axis=1,
    )
    mu = jnp.concatenate([mx, jnp.einsum("tij,tj->ti", K, mx, precision=_HI) + k], axis=1)
    return TrajectoryDistribution(mu, sigma)


def _kl(policy, ref_policy, traj):
    dX = policy.K.shape[-1]
    return _kl_states(policy, ref_policy, traj.mu[:, :dX], traj.sigma[:, :dX, :dX])


def _kl_states(policy, ref_policy, mx, Sx):
    dK = ref_policy.K - policy.K  # [T, dU, dX]
    dk = ref_policy.k - policy.k
    P = ref_policy.inv_cov
    dm = jnp.einsum("tij,tj->ti", dK, mx, precision=_HI) + dk  # mean-offset at the state mean
    PdK = _mm(P, dK)
    quad = jnp.einsum("ti,tij,tj->t", dm, P, dm, precision=_HI) + jnp.einsum(
        "tij,tji->t", _mm(jnp.swapaxes(dK, -1, -2), PdK), Sx, precision=_HI
    )
    tr = jnp.einsum("tij,tji->t", P, policy.cov, precision=_HI)
    logdet_ref = 2.0 * jnp.sum(jnp.log(jnp.diagonal(ref_policy.chol, axis1=-2, axis2=-1)), -1)
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(policy.chol, axis1=-2, axis2=-1)), -1)
    dU = policy.K.shape[-2]
    kl = 0.5 * (tr - dU + quad + logdet_ref - logdet)
    return jnp.maximum(kl, 0.0)


def _expected_cost(cost, traj):
    return jnp.sum(
        0.5 * jnp.einsum("tij,tij->t", traj.sigma, cost.Cm, precision=_HI)
        + 0.5 * jnp.einsum("ti,tij,tj->t", traj.mu, cost.Cm, traj.mu, precision=_HI)
        + jnp.einsum("ti,ti->t", traj.mu, cost.cv, precision=_HI)
    )


_forward_jit = jax.jit(_forward)
_kl_jit = jax.jit(_kl)
_expected_cost_jit = jax.jit(_expected_cost)


def forward_pass(dynamics: LinearGaussianDynamics, policy: LinearGaussianPolicy) -> TrajectoryDistribution:
    """Gaussian state-action marginals of ``policy`` under ``dynamics``.

    ``mu_0 = [x0_mean; K_0 x0_mean + k_0]``,
    ``sigma_t = [[Sx, Sx K'], [K Sx, K Sx K' + cov_t]]``,
    ``Sx_{t+1} = Fm_t sigma_t Fm_t' + W_t``, ``mu_{t+1,x} = Fm_t mu_t + fv_t``.

    Args:
      dynamics: ``LinearGaussianDynamics`` (``Fm [T, dX, dY]``, ``fv [T, dX]``,
        ``cov [T, dX, dX]``, ``x0_mean [dX]``, ``x0_cov [dX, dX]``).
      policy: ``LinearGaussianPolicy`` (``K [T, dU, dX]``, ``k [T, dU]``, ``cov [T, dU, dU]``).

    Returns:
      ``TrajectoryDistribution(mu [T, dY], sigma [T, dY, dY])``.
    """
    dims: dict[str, int] = {}
    _check_policy("policy", policy, dims)
    _check_dynamics("dynamics", dynamics, dims)
    return _forward_jit(dynamics, policy)


def kl_divergence(
    policy: LinearGaussianPolicy, ref_policy: LinearGaussianPolicy, traj: TrajectoryDistribution
) -> jax.Array:
    """Per-step ``KL(policy_t || ref_policy_t)`` averaged over the state marginal of ``traj``.

    Both controllers are linear-Gaussian in ``x``, so with ``dK = K_r - K``,
    ``dk = k_r - k``, ``P_r`` the reference precision and ``x ~ N(mx_t, Sx_t)``::

        KL_t = 1/2 [tr(P_r S) - dU + (dK mx + dk)' P_r (dK mx + dk) + tr(dK' P_r dK Sx)
                    + logdet S_r - logdet S],

    the same quantity the reference computes (``traj_distr_kl``) in a form without
    cancellation; clamped at ``>= 0``.

    Args:
      policy: the new controller ``p`` (leaves ``[T, ...]``).
      ref_policy: the reference controller.
      traj: marginals of ``p`` (from :func:`forward_pass`); only the state block is used.

    Returns:
      ``[T]`` per-step KL divergences.
    """
    dims: dict[str, int] = {}
    _check_policy("policy", policy, dims)
    _check_policy("ref_policy", ref_policy, dims)
    _check_traj("traj", traj, dims)
    return _kl_jit(policy, ref_policy, traj)


def expected_cost(cost: QuadraticCost, traj: TrajectoryDistribution) -> jax.Array:
    """Laplace estimate ``sum_t [1/2 tr(sigma_t Cm_t) + 1/2 mu_t' Cm_t mu_t + mu_t' cv_t]``.

    Args:
      cost: ``QuadraticCost`` (``Cm [T, dY, dY]``, ``cv [T, dY]``).
      traj: ``TrajectoryDistribution`` (``mu [T, dY]``, ``sigma [T, dY, dY]``).

    Returns:
      Scalar expected cost (the cost's constant term excluded).
    """
    dims: dict[str, int] = {}
    _check_cost("cost", cost, dims)
    _check_traj("traj", traj, dims)
    return _expected_cost_jit(cost, traj)


# --------------------------------------------------------------------------------------
# The C-step: search eta so the KL constraint holds.
# --------------------------------------------------------------------------------------


class UpdateInfo(NamedTuple):
    """Diagnostics of one C-step (leaves are scalars; batched under ``vmap``).

    Attributes:
      eta: the multiplier of the returned controller.
      kl: its total KL divergence from the reference, ``sum_t KL_t``.
      kl_step: the target ``eps``.
      passes: backward + forward passes evaluated (all candidates, failed ones included).
      rounds: sequential rounds (one batched evaluation of candidates each); the
        latency of the search in units of one pass.
      converged: ``|kl - kl_step| <= tol * kl_step``, or the constraint is inactive
        (``kl < kl_step`` already at ``min_eta``).
      ok: the returned controller is positive definite everywhere.
    """

    eta: jax.Array
    kl: jax.Array
    kl_step: jax.Array
    passes: jax.Array
    rounds: jax.Array
    converged: jax.Array
    ok: jax.Array


def _evaluate(dynamics, cost, ref_policy, eta, omega, method, unroll, parallel_forward=False):
    policy, ok = _backward(dynamics, cost, ref_policy, eta, omega, method, unroll)
    forward = _forward_states_parallel if parallel_forward else _forward_states
    kl = jnp.sum(_kl_states(policy, ref_policy, *forward(dynamics, policy)))
    kl = jnp.where(ok & jnp.isfinite(kl), kl, jnp.inf)
    return policy, ok, kl


def default_num_candidates(backend: str | None = None) -> int:
    """Candidates per round for :func:`update` (``num_candidates=None``), by backend.

    On a GPU a batch of candidates costs about as much as one (latency-bound), so many
    are evaluated at once (32: usually 1-2 rounds); on a CPU the work is linear in the
    batch, so one per round (a safeguarded regula falsi: 3-5 passes where the reference
    bisection takes 6-7; ``benchmarks/README.md``).
    """
    backend = jax.default_backend() if backend is None else backend
    return 1 if backend == "cpu" else 32


_GLOBAL_GRID_MIN = 8  # from this many candidates on, the first round also spans [min_eta, max_eta]
_WINDOW_TWO_SIDED = 0.08  # log-eta spacing of a round's extra candidates around the estimate
_WINDOW_ONE_SIDED = 0.7  # ... while the bracket is still one-sided (an extrapolation)
_WINDOW_FIRST = 2.3  # ... around eta_init in the first round (one decade)


def _offsets(n, dt):
    """``[1, -1, 2, -2, ...][:n]``: candidate offsets around an estimate, nearest first."""
    o = np.array([((i // 2) + 1) * (1 if i % 2 == 0 else -1) for i in range(n)], dtype=np.float64)
    return jnp.asarray(o, dt)


def _search(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol, M, max_rounds, method, unroll):
    dt = _dtype(cost.Cm)
    kl_step = jnp.asarray(kl_step, dt)
    log_eps = jnp.log(kl_step)
    lmin = jnp.log(jnp.asarray(min_eta, dt))
    lmax = jnp.log(jnp.asarray(max_eta, dt))
    l0 = jnp.clip(jnp.log(jnp.asarray(eta_init, dt)), lmin, lmax)
    # the forward pass (for the KL) in the same form as the backward pass: parallel in
    # time where the backward pass is
    dU = ref_policy.K.shape[-2]
    resolved = default_backward_method(dU, batched=M > 1, batch_size=M)[0] if method == "auto" else method
    par_fwd = resolved == "parallel"
    one = lambda e: _evaluate(dynamics, cost, ref_policy, e, omega, method, unroll, par_fwd)  # noqa: E731
    if M == 1:  # no batch axis: keep the one-problem variant
        evaluate = lambda es: jax.tree.map(lambda x: x[None], one(es[0]))  # noqa: E731
    else:
        evaluate = jax.vmap(one)
    inf = jnp.asarray(jnp.inf, dt)
    offs = _offsets(M - 1, dt)
    if M >= _GLOBAL_GRID_MIN:
        # Half the first round densely around the warm start (one round suffices when
        # the root is within exp(+-0.1 M/4) of eta_init), half a global grid.
        n_local = M // 2
        n_global = M - n_local
        local = l0 + _WINDOW_TWO_SIDED * 1.25 * _offsets(n_local - 1, dt)
        first = jnp.clip(
            jnp.concatenate([l0[None], local, jnp.linspace(lmin, lmax, n_global, dtype=dt)]), lmin, lmax
        )
    else:
        first = jnp.clip(l0 + jnp.concatenate([jnp.zeros((1,), dt), _WINDOW_FIRST * offs]), lmin, lmax)

    template = jax.eval_shape(lambda: _backward(dynamics, cost, ref_policy, 1.0, omega, method, unroll)[0])
    pol0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), template)

    class S(NamedTuple):
        lo: jax.Array
        g_lo: jax.Array  # log KL - log eps at lo (> 0); inf where unknown (bound / not PD)
        hi: jax.Array
        g_hi: jax.Array  # (< 0); -inf where unknown
        side: jax.Array  # +1: last round moved only lo, -1: only hi, 0: both or neither
        streak: jax.Array  # consecutive one-sided rounds (the extrapolation step doubles)
        best: LinearGaussianPolicy
        best_eta: jax.Array
        best_kl: jax.Array
        best_score: jax.Array
        best_ok: jax.Array
        rounds: jax.Array
        done: jax.Array

    def candidates(s):
        lo_known = jnp.isfinite(s.g_lo)
        hi_known = jnp.isfinite(s.g_hi)
        two = lo_known & hi_known
        w = s.hi - s.lo
        # Two-sided: regula falsi in (log eta, log KL), nearly linear (KL ~ eta^-2 for
        # large eta); the Illinois rule (halving the retained end's g) prevents stalling.
        e_two = s.hi - s.g_hi * w / jnp.where(two, s.g_hi - s.g_lo, -1.0)
        # One-sided: extrapolate with slope d log KL / d log eta = -2, the step doubling
        # each further round the bracket stays one-sided.
        growth = jnp.exp2(jnp.maximum(s.streak - 1, 0).astype(dt))
        e_lo = s.lo + 0.5 * s.g_lo * growth
        e_hi = s.hi + 0.5 * s.g_hi * growth
        # Neither side known (every probe so far not PD): step up from the largest
        # failed eta, one decade doubling per round.
        e_none = s.lo + _WINDOW_FIRST * growth
        e = jnp.where(two, e_two, jnp.where(lo_known, e_lo, jnp.where(hi_known, e_hi, e_none)))
        spacing = jnp.where(two, jnp.minimum(_WINDOW_TWO_SIDED, w / (M + 1)), _WINDOW_ONE_SIDED)
        le = jnp.concatenate([e[None], e + spacing * offs])
        margin = 1e-3 * w
        le = jnp.clip(le, s.lo + jnp.where(lo_known, margin, 0.0), s.hi - jnp.where(hi_known, margin, 0.0))
        return jnp.where(s.rounds == 0, first, le)

    def body(s):
        le = candidates(s)
        pols, oks, kls = evaluate(jnp.exp(le))
        g = jnp.log(kls) - log_eps  # +inf where not PD
        inactive = oks & (le <= lmin) & (g <= 0)  # constraint inactive: the unconstrained optimum
        score = jnp.where(inactive, 0.0, jnp.where(oks, jnp.abs(kls / kl_step - 1.0), inf))
        # Bracket: "too small" (KL above target, or not PD) raises lo, "too big" lowers hi.
        small = g > 0
        big = oks & (g < 0)
        lo_c = jnp.max(jnp.where(small, le, -inf))
        g_lo_c = jnp.where(small & (le == lo_c), g, -inf).max()  # inf: that point was not PD
        take_lo = lo_c > s.lo
        hi_c = jnp.min(jnp.where(big, le, inf))
        g_hi_c = jnp.where(big & (le == hi_c), g, inf).min()
        take_hi = hi_c < s.hi
        lo = jnp.where(take_lo, lo_c, s.lo)
        g_lo = jnp.where(take_lo, g_lo_c, s.g_lo)
        hi = jnp.where(take_hi, hi_c, s.hi)
        g_hi = jnp.where(take_hi, g_hi_c, s.g_hi)
        side = jnp.where(take_lo & ~take_hi, 1, jnp.where(take_hi & ~take_lo, -1, 0)).astype(jnp.int32)
        g_hi = jnp.where((side == 1) & (s.side == 1), 0.5 * g_hi, g_hi)  # Illinois
        g_lo = jnp.where((side == -1) & (s.side == -1), 0.5 * g_lo, g_lo)
        one_sided = ~(jnp.isfinite(g_lo) & jnp.isfinite(g_hi))
        streak = jnp.where(one_sided, s.streak + 1, 0).astype(jnp.int32)
        i = jnp.argmin(score)
        better = score[i] < s.best_score
        best = jax.tree.map(lambda b, p: jnp.where(better, p[i], b), s.best, pols)
        best_eta = jnp.where(better, jnp.exp(le[i]), s.best_eta)
        best_kl = jnp.where(better, kls[i], s.best_kl)
        best_score = jnp.where(better, score[i], s.best_score)
        best_ok = jnp.where(better, oks[i], s.best_ok)
        rounds = s.rounds + 1
        infeasible = (lo >= lmax) | (hi <= lo)  # not PD / KL too large even at max_eta
        done = (best_score <= tol) | (rounds >= max_rounds) | infeasible
        return S(lo, g_lo, hi, g_hi, side, streak, best, best_eta, best_kl, best_score, best_ok, rounds, done)

    zi = jnp.zeros((), jnp.int32)
    s0 = S(lmin, inf, lmax, -inf, zi, zi, pol0, jnp.exp(l0), inf, inf, jnp.zeros((), bool), zi, jnp.zeros((), bool))
    s = lax.while_loop(lambda s: ~s.done, body, s0)
    info = UpdateInfo(
        eta=s.best_eta, kl=s.best_kl, kl_step=kl_step, passes=s.rounds * M, rounds=s.rounds,
        converged=s.best_score <= tol, ok=s.best_ok,
    )
    return s.best, info


@functools.partial(
    jax.jit, static_argnames=("num_candidates", "max_rounds", "method", "unroll")
)
def _update_jit(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol,
                num_candidates, max_rounds, method, unroll):
    return _search(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol,
                   num_candidates, max_rounds, method, unroll)


def _check_update_args(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol):
    _check_problem(dynamics, cost, ref_policy)
    _check_scalar("kl_step", kl_step, positive=True)
    _check_scalar("eta_init", eta_init, positive=True)
    _check_scalar("omega", omega, nonnegative=True)
    _check_scalar("min_eta", min_eta, positive=True)
    _check_scalar("max_eta", max_eta, positive=True)
    _check_scalar("tol", tol, positive=True)
    if not isinstance(min_eta, jax.core.Tracer) and not isinstance(max_eta, jax.core.Tracer):
        if not float(min_eta) < float(max_eta):
            raise ValueError(f"min_eta, max_eta: need min_eta < max_eta, got {float(min_eta)} >= {float(max_eta)}")


def update_with_info(
    dynamics: LinearGaussianDynamics,
    cost: QuadraticCost,
    ref_policy: LinearGaussianPolicy,
    kl_step,
    eta_init=1.0,
    *,
    omega=0.0,
    min_eta=1e-8,
    max_eta=1e16,
    tol=0.1,
    num_candidates: int | None = None,
    max_rounds: int = 12,
    method: str = "auto",
    unroll: int | None = None,
) -> tuple[LinearGaussianPolicy, UpdateInfo]:
    """The C-step: the controller whose total KL from ``ref_policy`` is ``kl_step``.

    Solves the dual of ``min E[cost] - omega H  s.t.  sum_t KL_t <= kl_step`` over
    ``eta`` in ``[min_eta, max_eta]``: finds ``eta`` with ``|KL(eta) - kl_step| <=
    tol * kl_step``, or returns ``min_eta``'s controller when the constraint is inactive
    (``KL(min_eta) <= kl_step``). ``KL(eta)`` decreases monotonically, roughly as
    ``eta^-2`` for large ``eta``. Each round evaluates ``num_candidates = M``
    multipliers at once (``vmap``), all inside one ``lax.while_loop`` (no host
    synchronisation):

    - round 0: ``eta_init`` (the warm start) and ``M - 1`` more: for ``M < 8`` one decade
      apart around it; for ``M >= 8`` half densely around it (log spacing 0.1), half a
      global log grid over ``[min_eta, max_eta]``;
    - later rounds: an estimate of the root, and ``M - 1`` points around it (log spacing
      0.08 once the root is bracketed, enough to land within 10% of the target). The
      estimate is regula falsi in ``(log eta, log KL)``, where ``KL(eta)`` is nearly
      linear, with the Illinois rule against stalling; while the bracket is one-sided,
      an extrapolation with slope -2 whose step doubles each round.

    Multipliers whose ``Quu`` is not positive definite count as too small, so the search
    raises ``eta`` past them. The reference instead runs up to 50 sequential bisection
    passes (:func:`update_bisection`).

    Args:
      dynamics, cost, ref_policy: the problem (see :func:`backward_pass`).
      kl_step: target total KL ``eps > 0`` (``base_kl_step * step_mult * T`` in the reference).
      eta_init: first probe (warm start: last iteration's ``eta``).
      omega: entropy weight ``>= 0``.
      min_eta, max_eta: the search bracket (reference: ``1e-8``, ``1e16``).
      tol: relative KL tolerance (reference: 0.1).
      num_candidates: multipliers per round (``None``: :func:`default_num_candidates`).
      max_rounds: upper bound on sequential rounds.
      method, unroll: backward-pass variant (see :func:`backward_pass`).

    Returns:
      ``(policy, info)``: the controller and an :class:`UpdateInfo`. If no multiplier
      meets the tolerance within ``max_rounds`` the closest positive-definite one is
      returned with ``info.converged = False``; ``info.ok = False`` means no
      positive-definite controller was found up to ``max_eta``.
    """
    _check_update_args(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol)
    M = default_num_candidates() if num_candidates is None else int(num_candidates)
    if M < 1:
        raise ValueError(f"num_candidates: must be >= 1, got {M}")
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    return _update_jit(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol,
                       M, int(max_rounds), method, unroll)


def update(
    dynamics: LinearGaussianDynamics,
    cost: QuadraticCost,
    ref_policy: LinearGaussianPolicy,
    kl_step,
    eta_init=1.0,
    **kwargs,
) -> tuple[LinearGaussianPolicy, jax.Array, jax.Array]:
    """The C-step; :func:`update_with_info` without the diagnostics.

    Returns:
      ``(policy, eta, kl)``: the controller, its multiplier and total KL (scalars).
    """
    policy, info = update_with_info(dynamics, cost, ref_policy, kl_step, eta_init, **kwargs)
    return policy, info.eta, info.kl


# --------------------------------------------------------------------------------------
# The reference's sequential bisection (for comparison).
# --------------------------------------------------------------------------------------


def _bisection(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol, max_iter, method, unroll):
    dt = _dtype(cost.Cm)
    kl_step = jnp.asarray(kl_step, dt)

    def pd_backward(eta):
        # Reference: on a non-PD Quu restart with eta += delta, delta = 1e-4 doubling.
        def cond(c):
            _, ok, eta, _, _ = c
            return (~ok) & (eta < 1e16)

        def body(c):
            _, _, eta, delta, n = c
            eta = eta + delta
            pol, ok = _backward(dynamics, cost, ref_policy, eta, omega, method, unroll)
            return pol, ok, eta, 2.0 * delta, n + 1

        pol, ok = _backward(dynamics, cost, ref_policy, eta, omega, method, unroll)
        pol, ok, eta, _, n = lax.while_loop(cond, body, (pol, ok, eta, jnp.asarray(1e-4, dt), jnp.ones((), jnp.int32)))
        return pol, ok, eta, n

    def body(c):
        _, _, _, eta, _, lo, hi, it, passes, _ = c
        pol, ok, eta, n = pd_backward(eta)
        kl = jnp.sum(_kl_states(pol, ref_policy, *_forward_states(dynamics, pol)))
        con = kl - kl_step
        conv = jnp.abs(con) < tol * kl_step
        too_big = con < 0  # eta too big
        hi = jnp.where(too_big & ~conv, eta, hi)
        lo = jnp.where(~too_big & ~conv, eta, lo)
        geo = jnp.sqrt(lo * hi)
        new_eta = jnp.where(too_big, jnp.maximum(geo, 0.1 * hi), jnp.minimum(geo, 10.0 * lo))
        new_eta = jnp.where(conv, eta, new_eta)
        return pol, ok, eta, new_eta, kl, lo, hi, it + 1, passes + n, conv | (~ok)

    template = jax.eval_shape(lambda: _backward(dynamics, cost, ref_policy, 1.0, omega, method, unroll)[0])
    pol0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), template)
    eta0 = jnp.asarray(eta_init, dt)
    c0 = (pol0, jnp.zeros((), bool), eta0, eta0, jnp.asarray(jnp.inf, dt),
          jnp.asarray(min_eta, dt), jnp.asarray(max_eta, dt), jnp.zeros((), jnp.int32),
          jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    pol, ok, eta, _, kl, _, _, it, passes, conv = lax.while_loop(
        lambda c: (~c[-1]) & (c[7] < max_iter), body, c0
    )
    conv = jnp.abs(kl - kl_step) < tol * kl_step
    info = UpdateInfo(eta=eta, kl=kl, kl_step=kl_step, passes=passes, rounds=passes, converged=conv, ok=ok)
    return pol, info


@functools.partial(jax.jit, static_argnames=("max_iter", "method", "unroll"))
def _bisection_jit(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol, max_iter, method, unroll):
    return _bisection(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol, max_iter, method, unroll)


def update_bisection(
    dynamics: LinearGaussianDynamics,
    cost: QuadraticCost,
    ref_policy: LinearGaussianPolicy,
    kl_step,
    eta_init=1.0,
    *,
    omega=0.0,
    min_eta=1e-8,
    max_eta=1e16,
    tol=0.1,
    max_iter: int = 50,
    method: str = "auto",
    unroll: int | None = None,
) -> tuple[LinearGaussianPolicy, UpdateInfo]:
    """The reference implementation's C-step, sequential: for comparison with :func:`update`.

    Up to ``max_iter`` rounds of one backward + forward pass: stop when
    ``|KL - eps| < tol eps``; else if KL is below target ``max_eta = eta`` and
    ``eta = max(sqrt(min_eta max_eta), 0.1 max_eta)``, otherwise ``min_eta = eta`` and
    ``eta = min(sqrt(min_eta max_eta), 10 min_eta)``. A non-PD ``Quu`` restarts the pass
    with ``eta += delta`` (``delta = 1e-4``, doubling) up to ``eta = 1e16``.

    Args:
      As :func:`update_with_info`; ``max_iter`` is the reference's 50.

    Returns:
      ``(policy, info)``; ``info.passes`` counts backward passes (restarts included),
      all sequential (``info.rounds == info.passes``).
    """
    _check_update_args(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol)
    return _bisection_jit(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol,
                          int(max_iter), method, unroll)
