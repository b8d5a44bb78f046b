"""Parallel-in-time Riccati recursion for the C-step's backward pass (``method="parallel"``).

For a fixed ``eta`` the KL-augmented problem of :mod:`vicjax.ilqg` is an ordinary
linear-quadratic problem, so the backward pass can run as an associative scan of
depth ``O(log T)`` instead of ``T`` sequential steps (S. Sarkka, A. F. Garcia-Fernandez,
"Temporal parallelization of dynamic programming and linear quadratic control", IEEE
TAC 68(2), 2023). Shapes: ``T`` steps, ``n = dX`` state, ``m = dU`` action.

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
``vicjax.ilqg`` runs the sequential recursion instead, so results never change.

Cost: about ``2 T`` combinations of ``O(n^3)`` (roughly 10x the flops of the sequential
pass), in ``2 log2 T`` dependent rounds: worth it where latency, not throughput,
bounds the time (one or a few problems on a GPU).
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

_HI = lax.Precision.HIGHEST


def _mm(a, b):
    return jnp.matmul(a, b, precision=_HI)


def _t(a):
    return jnp.swapaxes(a, -1, -2)


def _sym(a):
    return 0.5 * (a + _t(a))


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
