"""The C-step of guided policy search: KL-constrained, maximum-entropy LQG ("iLQG").

Problem. Given time-varying linear-Gaussian dynamics
``p(x_{t+1} | x_t, u_t) = N(Fm_t y_t + fv_t, W_t)`` with ``y_t = [x_t; u_t]``, initial
state ``x_0 ~ N(x0_mean, x0_cov)``, a quadratic cost expansion
``l_t(y) = 1/2 y' Cm_t y + y' cv_t`` and a reference linear-Gaussian controller
``p_ref(u | x) = N(K_r x + k_r, S_r)`` with precision ``P_r = S_r^-1``, find the
linear-Gaussian controller ``p(u | x) = N(K_t x + k_t, S_t)`` that solves::

    min_p  E_p[sum_t l_t(y_t)] - omega H(p)   subject to   sum_t KL(p_t || p_ref,t) <= eps,

the expectations and the KL under ``p``'s own state marginals. Guided policy search by
trajectory optimisation takes the previous local controller as ``p_ref``; MDGPS takes
the linearised global policy.

Lagrangian. For a multiplier ``eta >= 0`` the problem is an ordinary maximum-entropy
LQG problem with the augmented cost (:func:`augment_cost`, :func:`kl_cost_terms`)::

    -log p_ref(u | x) = 1/2 y' PKLm y + y' PKLv + const,
    PKLm = [[K_r' P_r K_r, -K_r' P_r], [-P_r K_r, P_r]],   PKLv = [K_r' P_r k_r; -P_r k_r],
    fCm = (Cm + eta PKLm) / (eta + omega),   fcv = (cv + eta PKLv) / (eta + omega).

Backward pass (:func:`backward_pass`), ``V_T = 0``, ``t = T-1, ..., 0``::

    Qtt = sym(fCm_t + Fm_t' Vxx_{t+1} Fm_t),   Qt = fcv_t + Fm_t' (Vx_{t+1} + Vxx_{t+1} fv_t),
    K_t = -Quu^-1 Qux,   k_t = -Quu^-1 Qu,   S_t = Quu^-1,   P_t = Quu,
    Vxx_t = sym(Qxx + Qxu K_t),   Vx_t = Qx + Qxu k_t,

with ``sym(A) = (A + A') / 2``; ``W`` does not enter. A non-positive-definite ``Quu``
is reported (``ok = False``) with finite placeholder values, never as NaN.

Forward pass (:func:`forward_pass`): ``mu_0 = [x0_mean; K_0 x0_mean + k_0]``,
``Sigma_t = [[Sx_t, Sx_t K_t'], [K_t Sx_t, K_t Sx_t K_t' + S_t]]``,
``Sx_{t+1} = Fm_t Sigma_t Fm_t' + W_t``, ``mu_{t+1,x} = Fm_t mu_t + fv_t``. Then
:func:`kl_divergence` gives ``KL(p_t || p_ref,t)`` under the state marginal (closed form,
clamped at ``>= 0``) and :func:`expected_cost` the Laplace estimate
``sum_t [1/2 tr(Sigma_t Cm_t) + 1/2 mu_t' Cm_t mu_t + mu_t' cv_t]``.

Dual (:func:`update`). ``KL(eta) = sum_t KL_t`` of the controller for ``eta`` decreases
monotonically in ``eta`` (roughly as ``eta^-2`` for large ``eta``); the C-step finds
``eta`` in ``[min_eta, max_eta]`` with ``|KL(eta) - eps| <= tol eps``, or returns the
controller at ``min_eta`` when the constraint is inactive there. Each round evaluates
``num_candidates`` multipliers at once (``vmap``): regula falsi in ``(log eta, log KL)``
with the Illinois rule, an extrapolation with slope -2 while the root is not yet
bracketed, candidates spread around the estimate; multipliers whose ``Quu`` is not
positive definite count as too small. The search is one ``lax.while_loop`` inside one
``jax.jit`` program. The reference implementation instead bisects ``log eta``
sequentially (``eta <- sqrt(lo hi)``, at most a decade per step, up to 50 passes) and
restarts a pass with ``eta + delta`` (``delta = 1e-4``, doubling) on a non-PD ``Quu``;
:func:`update` needs 3-5 passes where that takes 6-7.

Defaults (the reference's): ``omega = 0``, ``min_eta = 1e-8``, ``max_eta = 1e16``,
``tol = 0.1``, ``eta_init`` the previous iteration's ``eta`` (1 at first), and
``eps = base_kl_step * step_mult * T`` (the step-size rule lives in :mod:`vicjax.mdgps`).

Backward-pass variants (``method=``, all equal to rounding): ``"scan"`` (the recursion
as written), ``"homogeneous"`` and ``"fused"`` (the same recursion in homogeneous
coordinates ``[x; 1; u]``, ``"fused"`` with unrolled Gauss-Jordan solves for
``dU <= 7``), ``"parallel"`` (an associative scan over time, :mod:`vicjax._riccati`),
``"kernel"`` (float32, ``dU <= 7``: the whole recursion of a batch in one GPU kernel, one
program per problem, :mod:`vicjax._riccati_pallas`); ``"auto"`` picks one by backend, dtype and
batch size (:func:`default_backward_method`).

Shapes: ``T`` steps, ``dX`` state, ``dU`` action, ``dY = dX + dU``. Every function is
pure, works under ``jax.jit`` and ``jax.vmap`` (a leading batch axis on every leaf: many
independent problems at once), in float32 and float64 (the dtype of the inputs). Public
functions validate their arguments when called with concrete arrays (shapes and
finiteness); under ``jit``/``vmap`` only shapes are checked (at trace time, free).

References:
  S. Levine, P. Abbeel, "Learning Neural Network Policies with Guided Policy Search
  under Unknown Dynamics", NIPS 2014.
  W. Montgomery, S. Levine, "Guided Policy Search via Approximate Mirror Descent",
  NIPS 2016.
  S. Sarkka, A. F. Garcia-Fernandez, "Temporal Parallelization of Dynamic Programming
  and Linear Quadratic Control", IEEE TAC 68(2), 2023 (``method="parallel"``).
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
from jax import lax
from jax.scipy.linalg import cho_solve

from vicjax import _riccati
from vicjax._checks import check_finite, check_shape
from vicjax._riccati import BACKWARD_METHODS, augment_cost, default_backward_method, kl_cost_terms
from vicjax.types import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost, TrajectoryDistribution

__all__ = [
    "BACKWARD_METHODS",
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


# --------------------------------------------------------------------------------------
# Backward pass (its variants are in vicjax._riccati).
# --------------------------------------------------------------------------------------


@functools.partial(jax.jit, static_argnames=("method", "unroll"))
def _backward_jit(dynamics, cost, ref_policy, eta, omega, method, unroll):
    return _riccati.backward(dynamics, cost, ref_policy, eta, omega, method, unroll)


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
      method: ``"auto"`` (default): :func:`default_backward_method` (by backend and
        dtype, and under ``vmap`` by batch size). ``"scan"``: the formulas as written, library
        Cholesky and solves per step. ``"homogeneous"``: the recursion in homogeneous
        coordinates ``[x; 1; u]`` (three dots and one solve per step, covariances after
        the scan), library Cholesky. ``"fused"``: homogeneous with ``Quu`` solved by
        ``dU`` vector Gauss-Jordan eliminations, no solver call (``dU <= 7``; larger
        ``dU`` runs ``"homogeneous"``). ``"parallel"``: parallel in time, the value
        functions by an associative scan of depth ``O(log T)`` (:mod:`vicjax._riccati`;
        where some per-step ``Cuu`` is not positive definite, or the scan's value
        functions are inaccurate, it runs ``"fused"``). ``"kernel"``: float32 and
        ``dU <= 7`` only, the whole recursion in one Pallas kernel, a batch under
        ``vmap`` being its grid (compiled on a GPU, interpreted elsewhere: slow, for
        tests; derivatives go through ``"fused"``). All agree to rounding.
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
    if method not in BACKWARD_METHODS:
        raise ValueError(f"method: expected one of {BACKWARD_METHODS}, got {method!r}")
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
    dt = _riccati.float_dtype(dynamics.Fm, policy.K)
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
    dt = _riccati.float_dtype(dynamics.Fm, policy.K)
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
    policy, ok = _riccati.backward(dynamics, cost, ref_policy, eta, omega, method, unroll)
    forward = _forward_states_parallel if parallel_forward else _forward_states
    kl = jnp.sum(_kl_states(policy, ref_policy, *forward(dynamics, policy)))
    kl = jnp.where(ok & jnp.isfinite(kl), kl, jnp.inf)
    return policy, ok, kl


def default_num_candidates(backend: str | None = None) -> int:
    """Candidates per round for :func:`update` (``num_candidates=None``), by backend.

    On a GPU a batch of candidates costs about as much as one (latency-bound), so many
    are evaluated at once (32: usually 1-2 rounds; H100, T = 100, dX = 32, dU = 6, the
    one-kernel pass: a C-step of 3.3 ms warm / 6.3 ms cold against 17.3 / 20.1 ms for the
    reference's bisection and 8.9 / 14.2 ms with one candidate per round); on a CPU the
    work is linear in the batch, so one per round (a
    safeguarded regula falsi: 3-5 passes where the reference bisection takes 6-7).
    ``python benchmarks/bench_ilqg.py --sections cstep`` measures both.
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
    dt = _riccati.float_dtype(cost.Cm)
    kl_step = jnp.asarray(kl_step, dt)
    log_eps = jnp.log(kl_step)
    lmin = jnp.log(jnp.asarray(min_eta, dt))
    lmax = jnp.log(jnp.asarray(max_eta, dt))
    l0 = jnp.clip(jnp.log(jnp.asarray(eta_init, dt)), lmin, lmax)
    # the forward pass (for the KL) in the same form as the backward pass: parallel in
    # time where the backward pass is
    dU = ref_policy.K.shape[-2]
    resolved = default_backward_method(dU, batched=M > 1, batch_size=M, dtype=dt)[0] if method == "auto" else method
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

    template = jax.eval_shape(lambda: _riccati.backward(dynamics, cost, ref_policy, 1.0, omega, method, unroll)[0])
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
    raises ``eta`` past them. The reference implementation instead bisects ``log eta``
    sequentially, up to 50 passes (see the module docstring).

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
    if method not in BACKWARD_METHODS:
        raise ValueError(f"method: expected one of {BACKWARD_METHODS}, got {method!r}")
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
