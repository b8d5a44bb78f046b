"""Independent float64 NumPy reference of the C-step, and the reference's eta bisection.

The NumPy functions loop over time steps exactly as the reference GPS code does
(``traj_opt_lqr_python``, ``traj_opt_utils.traj_distr_kl``, ``algorithm._estimate_cost``),
with SciPy's Cholesky and triangular solves, from the formulas in ``vicjax.ilqg``'s module
docstring. :func:`update_bisection` is the reference's sequential eta search, written
over ``vicjax.ilqg``'s public passes in JAX (so it jit-compiles and vmaps like
``vicjax.ilqg.update``, which it is compared with). Used by the tests and as the
baseline of ``benchmarks/bench_ilqg.py``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg as sla
from jax import lax

from vicjax import ilqg


class NotPD(Exception):
    """Some Quu was not positive definite."""


def random_problem(rng, T, dX, dU, *, ref_scale=1.0):
    """A random well-posed problem as NumPy float64 arrays.

    Stable-ish dynamics (``A = 0.95 Q`` with ``Q`` orthogonal, plus a small random part),
    PSD cost with PD ``Cuu``, a reference controller with well-conditioned PD covariance.

    Returns:
      dict with Fm, fv, W, x0_mean, x0_cov, Cm, cv, rK, rk, rcov.
    """
    dY = dX + dU
    Fm = np.empty((T, dX, dY))
    for t in range(T):
        q, _ = np.linalg.qr(rng.standard_normal((dX, dX)))
        A = 0.95 * q + 0.05 * rng.standard_normal((dX, dX)) / np.sqrt(dX)
        B = rng.standard_normal((dX, dU)) / np.sqrt(dX)
        Fm[t] = np.concatenate([A, B], axis=1)
    fv = 0.1 * rng.standard_normal((T, dX))
    W = np.empty((T, dX, dX))
    for t in range(T):
        G = rng.standard_normal((dX, dX)) / np.sqrt(dX)
        W[t] = 0.01 * (G @ G.T) + 0.01 * np.eye(dX)
    x0_mean = rng.standard_normal(dX)
    G = rng.standard_normal((dX, dX)) / np.sqrt(dX)
    x0_cov = 0.1 * (G @ G.T) + 0.05 * np.eye(dX)
    Cm = np.empty((T, dY, dY))
    for t in range(T):
        G = rng.standard_normal((dY, dY)) / np.sqrt(dY)
        Cm[t] = G @ G.T
        Cm[t, dX:, dX:] += 0.1 * np.eye(dU)
    cv = rng.standard_normal((T, dY))
    rK = 0.3 * ref_scale * rng.standard_normal((T, dU, dX)) / np.sqrt(dX)
    rk = ref_scale * rng.standard_normal((T, dU))
    rcov = np.empty((T, dU, dU))
    for t in range(T):
        G = rng.standard_normal((dU, dU)) / np.sqrt(dU)
        rcov[t] = 0.5 * (G @ G.T) + 0.5 * np.eye(dU)
    return dict(Fm=Fm, fv=fv, W=W, x0_mean=x0_mean, x0_cov=x0_cov, Cm=Cm, cv=cv, rK=rK, rk=rk, rcov=rcov)


def compute_costs(Cm, cv, rK, rk, rchol, eta, omega=0.0):
    """``algorithm_mdgps.compute_costs``: the KL-augmented cost, per step."""
    T, dU, dX = rK.shape
    fCm, fcv = np.zeros_like(Cm), np.zeros_like(cv)
    denom = eta + omega if eta + omega > 0 else 1.0
    for t in range(T):
        # rchol is lower (S = L L'): S^-1 = L^-T L^-1.
        inv_pol_S = sla.cho_solve((rchol[t], True), np.eye(dU))
        KB, kB = rK[t], rk[t]
        PKLm = np.vstack(
            [np.hstack([KB.T @ inv_pol_S @ KB, -KB.T @ inv_pol_S]), np.hstack([-inv_pol_S @ KB, inv_pol_S])]
        )
        PKLv = np.concatenate([KB.T @ inv_pol_S @ kB, -inv_pol_S @ kB])
        fCm[t] = (Cm[t] + PKLm * eta) / denom
        fcv[t] = (cv[t] + PKLv * eta) / denom
    return fCm, fcv


def backward(Fm, fv, Cm, cv, rK, rk, rchol, eta, omega=0.0):
    """``TrajOptLQRPython.backward`` for one eta (raises :class:`NotPD` instead of retrying).

    Returns:
      dict K, k, cov, chol (lower), inv_cov.
    """
    T, dU, dX = rK.shape
    ix, iu = slice(0, dX), slice(dX, dX + dU)
    fCm, fcv = compute_costs(Cm, cv, rK, rk, rchol, eta, omega)
    K = np.zeros((T, dU, dX))
    k = np.zeros((T, dU))
    cov = np.zeros((T, dU, dU))
    chol = np.zeros((T, dU, dU))
    inv_cov = np.zeros((T, dU, dU))
    Vxx = np.zeros((T, dX, dX))
    Vx = np.zeros((T, dX))
    for t in range(T - 1, -1, -1):
        Qtt = fCm[t].copy()
        Qt = fcv[t].copy()
        if t < T - 1:
            Qtt += Fm[t].T @ Vxx[t + 1] @ Fm[t]
            Qt += Fm[t].T @ (Vx[t + 1] + Vxx[t + 1] @ fv[t])
        Qtt = 0.5 * (Qtt + Qtt.T)
        inv_term = Qtt[iu, iu]
        k_term = Qt[iu]
        K_term = Qtt[iu, ix]
        try:
            U = sla.cholesky(inv_term)
        except np.linalg.LinAlgError as e:
            raise NotPD(t) from e
        L = U.T
        inv_cov[t] = inv_term
        cov[t] = sla.solve_triangular(U, sla.solve_triangular(L, np.eye(dU), lower=True))
        chol[t] = sla.cholesky(cov[t], lower=True)
        k[t] = -sla.solve_triangular(U, sla.solve_triangular(L, k_term, lower=True))
        K[t] = -sla.solve_triangular(U, sla.solve_triangular(L, K_term, lower=True))
        Vxx[t] = Qtt[ix, ix] + Qtt[ix, iu] @ K[t]
        Vx[t] = Qt[ix] + Qtt[ix, iu] @ k[t]
        Vxx[t] = 0.5 * (Vxx[t] + Vxx[t].T)
    return dict(K=K, k=k, cov=cov, chol=chol, inv_cov=inv_cov)


def forward(Fm, fv, W, x0_mean, x0_cov, K, k, cov):
    """``TrajOptLQRPython.forward``: state-action marginals."""
    T, dU, dX = K.shape
    ix = slice(0, dX)
    sigma = np.zeros((T, dX + dU, dX + dU))
    mu = np.zeros((T, dX + dU))
    sigma[0, ix, ix] = x0_cov
    mu[0, ix] = x0_mean
    for t in range(T):
        Sx = sigma[t, ix, ix]
        sigma[t] = np.vstack([np.hstack([Sx, Sx @ K[t].T]), np.hstack([K[t] @ Sx, K[t] @ Sx @ K[t].T + cov[t]])])
        mu[t] = np.hstack([mu[t, ix], K[t] @ mu[t, ix] + k[t]])
        if t < T - 1:
            sigma[t + 1, ix, ix] = Fm[t] @ sigma[t] @ Fm[t].T + W[t]
            mu[t + 1, ix] = Fm[t] @ mu[t] + fv[t]
    return mu, sigma


def traj_distr_kl(mu, sigma, K, k, chol, rK, rk, rchol):
    """``traj_opt_utils.traj_distr_kl`` (the reference's quadratic-form version), per step."""
    T, dU, dX = K.shape
    kl = np.zeros(T)
    for t in range(T):
        Kp, kp, cp = rK[t], rk[t], rchol[t]
        Kn, kn, cn = K[t], k[t], chol[t]
        logdet_prev = 2 * np.sum(np.log(np.diag(cp)))
        logdet_new = 2 * np.sum(np.log(np.diag(cn)))
        prc_prev = sla.cho_solve((cp, True), np.eye(dU))
        prc_new = sla.cho_solve((cn, True), np.eye(dU))
        M_prev = np.r_[np.c_[Kp.T @ prc_prev @ Kp, -Kp.T @ prc_prev], np.c_[-prc_prev @ Kp, prc_prev]]
        M_new = np.r_[np.c_[Kn.T @ prc_new @ Kn, -Kn.T @ prc_new], np.c_[-prc_new @ Kn, prc_new]]
        v_prev = np.r_[Kp.T @ prc_prev @ kp, -prc_prev @ kp]
        v_new = np.r_[Kn.T @ prc_new @ kn, -prc_new @ kn]
        c_prev = 0.5 * kp @ prc_prev @ kp
        c_new = 0.5 * kn @ prc_new @ kn
        m, S = mu[t], sigma[t]
        kl[t] = max(
            0.0,
            -0.5 * m @ (M_new - M_prev) @ m
            - m @ (v_new - v_prev)
            - c_new
            + c_prev
            - 0.5 * np.sum(S * (M_new - M_prev))
            - 0.5 * logdet_new
            + 0.5 * logdet_prev,
        )
    return kl


def estimate_cost(Cm, cv, mu, sigma):
    """``algorithm._estimate_cost`` without the constant term, summed over time."""
    T = mu.shape[0]
    c = 0.0
    for t in range(T):
        c += 0.5 * np.sum(sigma[t] * Cm[t]) + 0.5 * mu[t] @ Cm[t] @ mu[t] + mu[t] @ cv[t]
    return c


def _bisection(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol, max_iter, method, unroll):
    dt = jnp.result_type(cost.Cm)
    kl_step = jnp.asarray(kl_step, dt)

    def backward(eta):
        return ilqg.backward_pass(dynamics, cost, ref_policy, eta, omega, method=method, unroll=unroll)

    def pd_backward(eta):
        # On a non-PD Quu the reference restarts with eta += delta, delta = 1e-4 doubling.
        def cond(c):
            _, ok, eta, _, _ = c
            return (~ok) & (eta < 1e16)

        def body(c):
            _, _, eta, delta, n = c
            eta = eta + delta
            pol, ok = backward(eta)
            return pol, ok, eta, 2.0 * delta, n + 1

        pol, ok = backward(eta)
        pol, ok, eta, _, n = lax.while_loop(cond, body, (pol, ok, eta, jnp.asarray(1e-4, dt), jnp.ones((), jnp.int32)))
        return pol, ok, eta, n

    def body(c):
        _, _, _, eta, _, lo, hi, it, passes, _ = c
        pol, ok, eta, n = pd_backward(eta)
        kl = jnp.sum(ilqg.kl_divergence(pol, ref_policy, ilqg.forward_pass(dynamics, pol)))
        con = kl - kl_step
        conv = jnp.abs(con) < tol * kl_step
        too_big = con < 0  # eta too big
        hi = jnp.where(too_big & ~conv, eta, hi)
        lo = jnp.where(~too_big & ~conv, eta, lo)
        geo = jnp.sqrt(lo * hi)
        new_eta = jnp.where(too_big, jnp.maximum(geo, 0.1 * hi), jnp.minimum(geo, 10.0 * lo))
        new_eta = jnp.where(conv, eta, new_eta)
        return pol, ok, eta, new_eta, kl, lo, hi, it + 1, passes + n, conv | (~ok)

    template = jax.eval_shape(lambda: backward(jnp.ones((), dt))[0])
    pol0 = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), template)
    eta0 = jnp.asarray(eta_init, dt)
    c0 = (pol0, jnp.zeros((), bool), eta0, eta0, jnp.asarray(jnp.inf, dt),
          jnp.asarray(min_eta, dt), jnp.asarray(max_eta, dt), jnp.zeros((), jnp.int32),
          jnp.zeros((), jnp.int32), jnp.zeros((), bool))
    pol, ok, eta, _, kl, _, _, it, passes, conv = lax.while_loop(
        lambda c: (~c[-1]) & (c[7] < max_iter), body, c0
    )
    conv = jnp.abs(kl - kl_step) < tol * kl_step
    info = ilqg.UpdateInfo(eta=eta, kl=kl, kl_step=kl_step, passes=passes, rounds=passes, converged=conv, ok=ok)
    return pol, info


@functools.partial(jax.jit, static_argnames=("max_iter", "method", "unroll"))
def _bisection_jit(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol, max_iter, method, unroll):
    return _bisection(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol, max_iter, method, unroll)


def update_bisection(dynamics, cost, ref_policy, kl_step, eta_init=1.0, *, omega=0.0, min_eta=1e-8,
                     max_eta=1e16, tol=0.1, max_iter=50, method="auto", unroll=None):
    """The reference implementation's C-step: a sequential bisection of ``log eta``.

    Up to ``max_iter`` rounds of one backward + forward pass: stop when
    ``|KL - eps| < tol eps``; else if KL is below target ``max_eta = eta`` and
    ``eta = max(sqrt(min_eta max_eta), 0.1 max_eta)``, otherwise ``min_eta = eta`` and
    ``eta = min(sqrt(min_eta max_eta), 10 min_eta)``. A non-PD ``Quu`` restarts the pass
    with ``eta += delta`` (``delta = 1e-4``, doubling) up to ``eta = 1e16``.

    Args:
      As ``vicjax.ilqg.update_with_info`` (``dynamics``, ``cost``, ``ref_policy`` pytrees
      with leaves ``[T, ...]``, scalars otherwise); ``max_iter`` is the reference's 50.

    Returns:
      ``(policy, info)``: the controller (leaves ``[T, ...]``) and an
      ``ilqg.UpdateInfo``; ``info.passes`` counts backward passes (restarts included),
      all sequential (``info.rounds == info.passes``).
    """
    return _bisection_jit(dynamics, cost, ref_policy, kl_step, eta_init, omega, min_eta, max_eta, tol,
                          int(max_iter), method, unroll)
