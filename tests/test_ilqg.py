"""vicjax.ilqg against an independent float64 NumPy reference and closed forms."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

import _ref_ilqg as R
from vicjax import _riccati, ilqg
from vicjax.types import LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost, TrajectoryDistribution

SHAPES = [(6, 4, 2), (9, 7, 3), (5, 3, 1)]  # (T, dX, dU)


def rel_err(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def to_jax(p, dtype):
    """The problem dict as vicjax pytrees of ``dtype`` (ref policy from make_policy)."""
    c = {k: np.asarray(v, dtype) for k, v in p.items()}
    dyn = LinearGaussianDynamics(c["Fm"], c["fv"], c["W"], c["x0_mean"], c["x0_cov"])
    cost = QuadraticCost(c["Cm"], c["cv"])
    ref = ilqg.make_policy(c["rK"], c["rk"], c["rcov"])
    return dyn, cost, ref


def reference_solution(p, eta, omega):
    rchol = np.stack([np.linalg.cholesky(S) for S in p["rcov"]])
    r = R.backward(p["Fm"], p["fv"], p["Cm"], p["cv"], p["rK"], p["rk"], rchol, eta, omega)
    mu, sigma = R.forward(p["Fm"], p["fv"], p["W"], p["x0_mean"], p["x0_cov"], r["K"], r["k"], r["cov"])
    kl = R.traj_distr_kl(mu, sigma, r["K"], r["k"], r["chol"], p["rK"], p["rk"], rchol)
    c = R.estimate_cost(p["Cm"], p["cv"], mu, sigma)
    return r, mu, sigma, kl, c


def check_against_reference(p, eta, omega, dtype, tol, method):
    r, mu, sigma, kl, c = reference_solution(p, eta, omega)
    dyn, cost, ref = to_jax(p, dtype)
    policy, ok = ilqg.backward_pass(dyn, cost, ref, eta, omega, method=method)
    assert bool(ok)
    assert policy.K.dtype == dtype
    for field in LinearGaussianPolicy._fields:
        assert rel_err(getattr(policy, field), r[field]) <= tol, field
    traj = ilqg.forward_pass(dyn, policy)
    assert rel_err(traj.mu, mu) <= tol
    assert rel_err(traj.sigma, sigma) <= tol
    kl_j = ilqg.kl_divergence(policy, ref, traj)
    assert kl_j.shape == (p["Fm"].shape[0],)
    assert rel_err(kl_j, kl) <= tol
    assert abs(float(ilqg.expected_cost(cost, traj)) - c) <= tol * max(1.0, abs(c))


# every backward-pass variant against the reference; the two main ones on every shape
METHOD_SHAPES = [(m, s) for m in ("scan", "fused", "parallel") for s in SHAPES] + [
    ("homogeneous", SHAPES[1]),
    ("fused", (4, 3, 8)),  # dU > 7: runs "homogeneous" (library Cholesky)
]


@pytest.mark.parametrize("method,shape", METHOD_SHAPES)
def test_matches_reference_float64(x64, shape, method):
    rng = np.random.default_rng(hash(shape) % 2**32)
    for trial in range(2):
        p = R.random_problem(rng, *shape)
        for eta, omega in [(0.3, 0.0), (5.0, 0.0), (1.0, 0.7), (0.0, 1.0)]:
            check_against_reference(p, eta, omega, np.float64, 1e-9, method)


@pytest.mark.parametrize("method", ["scan", "fused", "parallel", "kernel"])
def test_matches_reference_float32(method):
    rng = np.random.default_rng(7)
    for shape in SHAPES:
        p = R.random_problem(rng, *shape)
        for eta, omega in [(0.5, 0.0), (3.0, 0.5)]:
            check_against_reference(p, eta, omega, np.float32, 1e-3, method)


@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-9), (np.float32, 1e-4)])
def test_parallel_forward_states_match_reference(dtype, tol):
    """The associative-scan forward pass (the C-step's KL where the backward pass is parallel)."""
    with jax.enable_x64(dtype == np.float64):
        rng = np.random.default_rng(21)
        f = jax.jit(ilqg._forward_states_parallel)
        for T in (1, 2, 11):
            p = R.random_problem(rng, T, 4, 2)
            r, mu, sigma, _, _ = reference_solution(p, 0.5, 0.0)
            dyn, _, _ = to_jax(p, dtype)
            pol = ilqg.make_policy(*(np.asarray(r[k], dtype) for k in ("K", "k", "cov")))
            mx, Sx = f(jax.tree.map(jnp.asarray, dyn), pol)
            assert mx.dtype == dtype
            assert rel_err(mx, mu[:, :4]) <= tol
            assert rel_err(Sx, sigma[:, :4, :4]) <= tol


def indefinite_cuu_problem(dtype, t=2):
    """Cuu indefinite at one inner step, where Quu = Cuu + B' Vxx B is still PD: the
    sequential recursion succeeds, the parallel elimination of u_t cannot (it needs Cuu PD)."""
    rng = np.random.default_rng(9)
    p = R.random_problem(rng, 6, 4, 2)
    p["Fm"][t, :, 4:] *= 6.0
    p["Cm"][t, 4:, 4:] = np.diag([-0.05, 0.2])
    p["Cm"][t, :4, 4:] = 0.0
    p["Cm"][t, 4:, :4] = 0.0
    return p, to_jax(p, dtype)


@pytest.mark.parametrize("dtype,tol", [(np.float64, 1e-9), (np.float32, 1e-3)])
def test_parallel_falls_back_where_cuu_is_not_pd(dtype, tol):
    with jax.enable_x64(dtype == np.float64):
        p, (dyn, cost, ref) = indefinite_cuu_problem(dtype)
        eta = 1e-3
        r = reference_solution(p, eta, 0.0)[0]  # the reference succeeds (Quu PD everywhere)
        raw = jax.jit(_riccati.backward_parallel_raw)(dyn, cost, ref, eta, 0.0)
        assert not bool(raw[2])  # some Cuu not PD: the parallel result is not used
        policy, ok = ilqg.backward_pass(dyn, cost, ref, eta, method="parallel")
        assert bool(ok)
        for field in LinearGaussianPolicy._fields:
            assert rel_err(getattr(policy, field), r[field]) <= tol, field
        # under vmap one decision for the batch: here the fallback, for both problems
        p2 = R.random_problem(np.random.default_rng(10), 6, 4, 2)
        r2 = reference_solution(p2, eta, 0.0)[0]
        batched = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), (dyn, cost, ref), to_jax(p2, dtype))
        pol_v, ok_v = jax.vmap(lambda d, c, rr: ilqg.backward_pass(d, c, rr, eta, method="parallel"))(*batched)
        assert bool(jnp.all(ok_v))
        for i, ri in enumerate((r, r2)):
            assert rel_err(pol_v.K[i], ri["K"]) <= tol


def test_parallel_falls_back_on_explosive_dynamics_float32():
    """Products of explosive transitions make the float32 scan lose precision (its value
    functions fail the recursion's identity by more than sqrt(eps)): the sequential pass
    is used instead."""
    p = R.random_problem(np.random.default_rng(5), 20, 4, 2)
    p["Fm"][:, :, :4] *= 5.0
    r = reference_solution(p, 0.5, 0.0)[0]
    dyn, cost, ref = to_jax(p, np.float32)
    raw = jax.jit(_riccati.backward_parallel_raw)(dyn, cost, ref, 0.5, 0.0)
    assert not bool(raw[2])  # detected: the parallel result is not used
    policy, ok = ilqg.backward_pass(dyn, cost, ref, 0.5, method="parallel")
    fused, _ = ilqg.backward_pass(dyn, cost, ref, 0.5, method="fused")
    assert bool(ok) and rel_err(policy.K, r["K"]) <= 1e-3
    np.testing.assert_array_equal(np.asarray(policy.K), np.asarray(fused.K))


def test_auto_accelerator_rules(monkeypatch):
    """On a GPU float32 problems run the one-kernel pass at every batch size; on other
    accelerators (and GPU float64) parallel for small batches, fused for large ones; a
    batch in which one problem's Cuu is not PD runs the fused pass for all (one decision
    per batch)."""
    f64 = np.float64
    for B in (None, 1, 64, 8192):
        assert ilqg.default_backward_method(6, "gpu", batched=B is not None, batch_size=B) == ("kernel", 1)
    assert ilqg.default_backward_method(6, "gpu", dtype=f64) == ("parallel", 1)
    assert ilqg.default_backward_method(6, "tpu") == ("parallel", 1)
    assert ilqg.default_backward_method(6, "tpu", batched=True, batch_size=1) == ("parallel", 1)
    assert ilqg.default_backward_method(6, "tpu", batched=True, batch_size=32) == ("fused", 4)
    assert ilqg.default_backward_method(7, "gpu", batched=True, batch_size=64, dtype=f64) == ("fused", 4)
    assert ilqg.default_backward_method(6, "tpu", batched=True, batch_size=8192) == ("fused", 1)
    assert ilqg.default_backward_method(8, "tpu", batched=True, batch_size=8192) == ("homogeneous", 1)
    assert ilqg.default_backward_method(6, "cpu", batched=True, batch_size=8) == ("scan", 1)
    assert ilqg.default_backward_method(6, "cpu") == ("fused", 1)
    trees = [to_jax(R.random_problem(np.random.default_rng(s), 6, 4, 2), np.float32) for s in (3, 4)]
    trees.append(indefinite_cuu_problem(np.float32)[1])
    etas = jnp.full((2,), 1e-3, jnp.float32)
    expected = [ilqg.backward_pass(*tr, 1e-3, method="scan") for tr in trees]
    monkeypatch.setattr(jax, "default_backend", lambda: "tpu")  # trace the accelerator rule
    # (a fresh jit, not backward_pass's cached one: the patched trace must not be reused)
    f = jax.jit(jax.vmap(lambda d, c, r, e: _riccati.backward(d, c, r, e, 0.0, "auto", None)))
    for sel in ([0, 1], [0, 2]):  # the same shapes: one compile
        batched = jax.tree.map(lambda *xs: jnp.stack(xs), *[trees[i] for i in sel])
        pol, ok = f(*batched, etas)
        assert bool(jnp.all(ok))
        for j, i in enumerate(sel):
            assert rel_err(pol.K[j], expected[i][0].K) <= 1e-3
    # vmap of vmap (problems around eta candidates, as MDGPS around the C-step): one
    # decision for the whole nested batch (here the fallback, problem 2's Cuu)
    g = jax.jit(jax.vmap(jax.vmap(lambda d, c, r, e: _riccati.backward(d, c, r, e, 0.0, "auto", None),
                                  in_axes=(None, None, None, 0))))
    batched = jax.tree.map(lambda *xs: jnp.stack(xs), *[trees[i] for i in (0, 2)])
    pol, ok = g(*batched, jnp.array([[1e-3, 1e-3]] * 2, jnp.float32))
    assert pol.K.shape == (2, 2, 6, 2, 4) and bool(jnp.all(ok))
    for j, i in enumerate((0, 2)):
        assert rel_err(pol.K[j, 1], expected[i][0].K) <= 1e-3


def _kernel_fn(in_axes_inner=None, in_axes_outer=None):
    one = lambda d, c, r, e: _riccati.backward(d, c, r, e, 0.0, "kernel", None)  # noqa: E731
    f = jax.vmap(one, in_axes=in_axes_inner) if in_axes_inner is not None else one
    return jax.jit(jax.vmap(f, in_axes=in_axes_outer) if in_axes_outer is not None else f)


def test_kernel_batches_match_reference():
    """method="kernel" (interpreted here) under vmap and vmap of vmap, with the dynamics
    shared by a problem's eta candidates in either nesting order, against the float64
    reference; a non-PD Quu in one problem fails that problem only."""
    rng = np.random.default_rng(11)
    probs = [R.random_problem(rng, 5, 3, 2) for _ in range(3)]
    trees = [to_jax(p, np.float32) for p in probs]
    batched = jax.tree.map(lambda *xs: jnp.stack(xs), *trees)
    tol = 1e-4

    def check(pol, ok, i, eta):
        r = reference_solution(probs[i], eta, 0.0)[0]
        assert bool(ok)
        for field in LinearGaussianPolicy._fields:
            assert rel_err(getattr(pol, field), r[field]) <= tol, field

    etas = np.array([0.5, 2.0, 0.05], np.float32)
    pol, ok = _kernel_fn(in_axes_inner=0)(*batched, jnp.asarray(etas))
    for i in range(3):
        check(jax.tree.map(lambda x: x[i], pol), ok[i], i, float(etas[i]))
    # problems x candidates: each problem's dynamics shared by its candidates
    E = np.array([[0.5, 3.0], [1.0, 0.2], [2.0, 7.0]], np.float32)
    pol, ok = _kernel_fn(in_axes_inner=(None, None, None, 0), in_axes_outer=0)(*batched, jnp.asarray(E))
    assert pol.K.shape == (3, 2, 5, 2, 3)
    for i in range(3):
        for j in range(2):
            check(jax.tree.map(lambda x: x[i, j], pol), ok[i, j], i, float(E[i, j]))
    # candidates x problems: the candidates' etas shared by all problems
    pol, ok = _kernel_fn(in_axes_inner=(0, 0, 0, None), in_axes_outer=(None, None, None, 0))(
        *batched, jnp.asarray(E[0]))
    assert pol.K.shape == (2, 3, 5, 2, 3)
    for j in range(2):
        for i in range(3):
            check(jax.tree.map(lambda x: x[j, i], pol), ok[j, i], i, float(E[0, j]))
    # a problem whose Quu is not PD at one step: that problem reports it, with the fused
    # pass's placeholders (K = 0, cov = I at the failed step); the others are untouched
    bad = R.random_problem(np.random.default_rng(5), 5, 3, 2)
    bad["Cm"][2, 3:, 3:] = -np.eye(2)
    mixed = jax.tree.map(lambda *xs: jnp.stack(xs), trees[0], to_jax(bad, np.float32))
    pol, ok = _kernel_fn(in_axes_inner=0)(*mixed, jnp.full((2,), 1e-3, jnp.float32))
    fused = jax.jit(jax.vmap(lambda d, c, r, e: _riccati.backward(d, c, r, e, 0.0, "fused", 1)))(
        *mixed, jnp.full((2,), 1e-3, jnp.float32))
    assert ok.tolist() == [True, False] and fused[1].tolist() == [True, False]
    for field in LinearGaussianPolicy._fields:
        np.testing.assert_allclose(getattr(pol, field), getattr(fused[0], field), rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(pol.K[1, 2], 0.0)
    np.testing.assert_array_equal(pol.cov[1, 2], np.eye(2))


def test_kernel_rejects_float64_and_differentiates_through_fused(x64):
    p = R.random_problem(np.random.default_rng(2), 5, 3, 2)
    with pytest.raises(ValueError, match="float32"):
        ilqg.backward_pass(*to_jax(p, np.float64), 0.5, method="kernel")
    with pytest.raises(ValueError, match="dU = 8"):
        ilqg.backward_pass(*to_jax(R.random_problem(np.random.default_rng(2), 3, 2, 8), np.float32), 0.5,
                           method="kernel")
    assert ilqg.default_backward_method(8, "gpu") == ("parallel", 1)
    tree = to_jax(p, np.float32)
    g = [jax.grad(lambda e, m=m: ilqg.backward_pass(*tree, e, method=m)[0].k.sum())(jnp.float32(0.5))
         for m in ("kernel", "fused")]
    np.testing.assert_allclose(g[0], g[1], rtol=1e-6)


def test_kl_cost_terms_is_negative_log_density(x64):
    rng = np.random.default_rng(1)
    p = R.random_problem(rng, 3, 4, 2)
    _, _, ref = to_jax(p, np.float64)
    PKLm, PKLv = (np.asarray(a) for a in ilqg.kl_cost_terms(ref))
    for t in range(3):
        vals = []
        for _ in range(4):
            y = rng.standard_normal(6)
            x, u = y[:4], y[4:]
            d = u - p["rK"][t] @ x - p["rk"][t]
            nll = 0.5 * d @ np.linalg.solve(p["rcov"][t], d)
            vals.append(nll - (0.5 * y @ PKLm[t] @ y + y @ PKLv[t]))
        np.testing.assert_allclose(vals, vals[0], rtol=0, atol=1e-10)  # equal up to a constant


def test_make_policy_is_consistent(x64):
    rng = np.random.default_rng(2)
    p = R.random_problem(rng, 4, 3, 3)
    ref = ilqg.make_policy(p["rK"], p["rk"], p["rcov"])
    np.testing.assert_allclose(ref.chol @ np.swapaxes(ref.chol, -1, -2), p["rcov"], atol=1e-12)
    np.testing.assert_allclose(ref.inv_cov @ p["rcov"], np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-10)
    assert np.all(np.triu(np.asarray(ref.chol), 1) == 0)


# ---------------------------------------------------------------- closed forms


def lq_problem(T, A, B, Q, R_, x0):
    dX, dU = B.shape
    Fm = np.tile(np.concatenate([A, B], 1), (T, 1, 1))
    Cm = np.tile(sla.block_diag(Q, R_), (T, 1, 1))
    dyn = LinearGaussianDynamics(Fm, np.zeros((T, dX)), np.tile(0.01 * np.eye(dX), (T, 1, 1)), x0, np.eye(dX))
    cost = QuadraticCost(Cm, np.zeros((T, dX + dU)))
    ref = ilqg.make_policy(np.zeros((T, dU, dX)), np.zeros((T, dU)), np.tile(np.eye(dU), (T, 1, 1)))
    return dyn, cost, ref


@pytest.mark.parametrize("method", ["scan", "fused"])
def test_long_horizon_gain_matches_dare(x64, method):
    rng = np.random.default_rng(3)
    dX, dU, T = 4, 2, 200
    A = rng.standard_normal((dX, dX)) / np.sqrt(dX) * 1.1  # not necessarily stable
    B = rng.standard_normal((dX, dU))
    G = rng.standard_normal((dX, dX))
    Q = G @ G.T / dX + 0.1 * np.eye(dX)
    R_ = np.diag(rng.uniform(0.5, 2.0, dU))
    P = sla.solve_discrete_are(A, B, Q, R_)
    K_inf = -np.linalg.solve(R_ + B.T @ P @ B, B.T @ P @ A)
    dyn, cost, ref = lq_problem(T, A, B, Q, R_, rng.standard_normal(dX))
    policy, ok = ilqg.backward_pass(dyn, cost, ref, 0.0, 0.0, method=method)
    assert bool(ok)
    assert rel_err(policy.K[0], K_inf) <= 1e-9
    # the stationary covariance is (R + B' P B)^-1 at temperature 1
    assert rel_err(policy.cov[0], np.linalg.inv(R_ + B.T @ P @ B)) <= 1e-9


def kkt_lqr(Fm, fv, Cm, cv, x0):
    """Deterministic finite-horizon LQ solved as one equality-constrained QP (KKT system).

    Returns the optimal ``y_t = [x_t; u_t]`` from ``x0`` and ``d u_0 / d x0``.
    """
    T, dX, dY = Fm.shape
    n = T * dY
    H = sla.block_diag(*Cm)
    c = cv.reshape(-1)
    m = dX * T
    A = np.zeros((m, n))
    A[:dX, :dX] = np.eye(dX)
    for t in range(T - 1):
        r = slice(dX * (t + 1), dX * (t + 2))
        A[r, (t + 1) * dY : (t + 1) * dY + dX] = np.eye(dX)
        A[r, t * dY : (t + 1) * dY] = -Fm[t]
    b = np.concatenate([x0] + [fv[t] for t in range(T - 1)])
    KKT = np.block([[H, A.T], [A, np.zeros((m, m))]])
    rhs = np.concatenate([-c, b])
    z = np.linalg.solve(KKT, rhs)[:n].reshape(T, dY)
    # sensitivity of u_0 to x0: right-hand sides e_i in the x0 rows only
    E = np.zeros((n + m, dX))
    E[n : n + dX] = np.eye(dX)
    S = np.linalg.solve(KKT, E)[:n]
    du0_dx0 = S[dX:dY]
    return z, du0_dx0


def test_zero_kl_weight_mean_controller_is_lqr(x64):
    rng = np.random.default_rng(4)
    T, dX, dU = 7, 4, 2
    p = R.random_problem(rng, T, dX, dU)
    dyn, cost, ref = to_jax(p, np.float64)
    policy, ok = ilqg.backward_pass(dyn, cost, ref, 0.0, 0.0)
    assert bool(ok)
    z, du0_dx0 = kkt_lqr(p["Fm"], p["fv"], p["Cm"], p["cv"], p["x0_mean"])
    traj = ilqg.forward_pass(dyn, policy)
    assert rel_err(traj.mu, z) <= 1e-9  # the mean trajectory is the deterministic optimum
    assert rel_err(policy.K[0], du0_dx0) <= 1e-9


def test_large_eta_approaches_reference_policy(x64):
    rng = np.random.default_rng(5)
    p = R.random_problem(rng, 6, 4, 2)
    dyn, cost, ref = to_jax(p, np.float64)
    kls = []
    for eta in [1e2, 1e4, 1e8]:
        policy, ok = ilqg.backward_pass(dyn, cost, ref, eta)
        assert bool(ok)
        kls.append(float(jnp.sum(ilqg.kl_divergence(policy, ref, ilqg.forward_pass(dyn, policy)))))
    assert kls[0] > kls[1] > kls[2] >= 0
    assert kls[2] < 1e-10
    assert rel_err(policy.K, p["rK"]) < 1e-5
    assert rel_err(policy.k, p["rk"]) < 1e-5
    assert rel_err(policy.cov, p["rcov"]) < 1e-5


# ---------------------------------------------------------------- the C-step


@pytest.fixture(scope="module")
def problems64():
    rng = np.random.default_rng(11)
    return [R.random_problem(rng, 8, 5, 2) for _ in range(3)]


def total_kl(dyn, ref, policy):
    return float(jnp.sum(ilqg.kl_divergence(policy, ref, ilqg.forward_pass(dyn, policy))))


@pytest.mark.parametrize("num_candidates", [1, 4, 16])
def test_update_hits_kl_target(x64, problems64, num_candidates):
    for p in problems64:
        dyn, cost, ref = to_jax(p, np.float64)
        for kl_step, eta_init in [(0.5, 1.0), (4.0, 1e3), (0.02, 1e-3)]:
            policy, info = ilqg.update_with_info(dyn, cost, ref, kl_step, eta_init, num_candidates=num_candidates)
            assert bool(info.converged) and bool(info.ok)
            assert abs(float(info.kl) - kl_step) <= 0.1 * kl_step
            assert abs(total_kl(dyn, ref, policy) - float(info.kl)) <= 1e-9 * kl_step
            # the returned controller is the backward pass at the returned eta
            again, _ = ilqg.backward_pass(dyn, cost, ref, info.eta)
            assert rel_err(again.K, policy.K) <= 1e-9
            assert int(info.passes) == int(info.rounds) * num_candidates
            assert int(info.rounds) <= 8


def test_update_and_bisection_agree(x64, problems64):
    for p in problems64:
        dyn, cost, ref = to_jax(p, np.float64)
        policy, eta, kl = ilqg.update(dyn, cost, ref, 1.0, 1.0)
        _, binfo = R.update_bisection(dyn, cost, ref, 1.0, 1.0)
        assert bool(binfo.converged)
        assert abs(float(kl) - 1.0) <= 0.1 and abs(float(binfo.kl) - 1.0) <= 0.1
        # the same root of a monotone KL(eta): the etas agree to the tolerance's width
        assert abs(np.log(float(eta)) - np.log(float(binfo.eta))) < 0.2


def test_update_inactive_constraint_returns_unconstrained_optimum(x64, problems64):
    dyn, cost, ref = to_jax(problems64[0], np.float64)
    kl_free = total_kl(dyn, ref, ilqg.backward_pass(dyn, cost, ref, 1e-8)[0])
    policy, info = ilqg.update_with_info(dyn, cost, ref, 10 * kl_free, 1.0)
    assert bool(info.converged) and bool(info.ok)
    assert float(info.eta) == pytest.approx(1e-8, rel=1e-9)
    assert float(info.kl) == pytest.approx(kl_free, rel=1e-9)


def indefinite_problem(dtype):
    """Cuu indefinite at the last steps: Quu is not PD for small eta, PD for large eta."""
    rng = np.random.default_rng(6)
    p = R.random_problem(rng, 6, 4, 2)
    p["Cm"][-2:, 4:, 4:] = np.diag([-2.0, 1.0])
    return p, to_jax(p, dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_update_recovers_from_indefinite_quu(dtype):
    with jax.enable_x64(dtype == np.float64):
        p, (dyn, cost, ref) = indefinite_problem(dtype)
        for method in ilqg.BACKWARD_METHODS if dtype == np.float32 else ("auto",):
            policy, ok = ilqg.backward_pass(dyn, cost, ref, 1e-2, method=method)
            assert not bool(ok), method
            assert all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in policy), method  # never NaN silently
            assert bool(ilqg.backward_pass(dyn, cost, ref, 1e3, method=method)[1]), method
        with pytest.raises(R.NotPD):
            reference_solution(p, 1e-2, 0.0)
        policy, info = ilqg.update_with_info(dyn, cost, ref, 1.0, 1e-2)
        assert bool(info.ok) and bool(info.converged)
        assert abs(float(info.kl) - 1.0) <= 0.1
        assert bool(ilqg.backward_pass(dyn, cost, ref, info.eta)[1])
        assert np.all(np.linalg.eigvalsh(np.asarray(policy.cov, np.float64)) > 0)
        _, binfo = R.update_bisection(dyn, cost, ref, 1.0, 1e-2)
        assert bool(binfo.ok)


def test_update_float32_and_vmap():
    rng = np.random.default_rng(12)
    ps = [R.random_problem(rng, 8, 5, 2) for _ in range(3)]
    trees = [to_jax(p, np.float32) for p in ps]
    batched = jax.tree.map(lambda *xs: jnp.stack(xs), *trees)
    kl_steps = jnp.array([0.5, 1.0, 3.0], jnp.float32)
    f = jax.jit(jax.vmap(lambda d, c, r, e: ilqg.update_with_info(d, c, r, e, 1.0, num_candidates=4)))
    pol_b, info_b = f(*batched, kl_steps)
    assert info_b.kl.dtype == jnp.float32 and info_b.kl.shape == (3,)
    for i, (dyn, cost, ref) in enumerate(trees):
        assert bool(info_b.converged[i]) and bool(info_b.ok[i])
        assert abs(float(info_b.kl[i]) - float(kl_steps[i])) <= 0.1 * float(kl_steps[i])
        pol_i, ok_i = ilqg.backward_pass(dyn, cost, ref, info_b.eta[i])
        assert bool(ok_i)
        assert rel_err(pol_b.K[i], pol_i.K) <= 1e-3
    # batched backward pass == one at a time
    etas = jnp.array([0.1, 1.0, 10.0], jnp.float32)
    pol_v, ok_v = jax.vmap(ilqg.backward_pass)(*batched, etas)
    for i, (dyn, cost, ref) in enumerate(trees):
        pol_i, _ = ilqg.backward_pass(dyn, cost, ref, etas[i])
        assert rel_err(pol_v.k[i], pol_i.k) <= 1e-5
    assert bool(jnp.all(ok_v))


def test_auto_method_batched_and_differentiable(x64, problems64):
    dyn, cost, ref = to_jax(problems64[0], np.float64)
    etas = jnp.array([0.3, 3.0])
    # only eta batched: the custom_vmap rule broadcasts the shared problem
    pol_v, ok_v = jax.vmap(ilqg.backward_pass, in_axes=(None, None, None, 0))(dyn, cost, ref, etas)
    assert bool(jnp.all(ok_v))
    for i in range(2):
        assert rel_err(pol_v.K[i], ilqg.backward_pass(dyn, cost, ref, etas[i], method="scan")[0].K) <= 1e-12
    # autodiff goes through the one-problem variant: d sum(k) / d eta by central differences
    f = lambda e: jnp.sum(ilqg.backward_pass(dyn, cost, ref, e)[0].k)  # noqa: E731
    h = 1e-5
    fd = (f(1.0 + h) - f(1.0 - h)) / (2 * h)
    assert float(jax.grad(f)(1.0)) == pytest.approx(float(fd), rel=1e-6)


def test_backward_pass_does_not_recompile_per_eta(x64, problems64):
    dyn, cost, ref = to_jax(problems64[0], np.float64)
    ilqg.backward_pass(dyn, cost, ref, 0.5)
    n = ilqg._backward_jit._cache_size()
    for eta in [0.1, 2.0, 30.0]:
        ilqg.backward_pass(dyn, cost, ref, eta)
    assert ilqg._backward_jit._cache_size() == n


# ---------------------------------------------------------------- bad input


def test_bad_inputs_name_the_argument():
    rng = np.random.default_rng(8)
    p = R.random_problem(rng, 5, 3, 2)
    dyn, cost, ref = to_jax(p, np.float32)
    with pytest.raises(ValueError, match=r"dynamics\.Fm"):
        ilqg.backward_pass(dyn._replace(Fm=dyn.Fm[:, :, :-1]), cost, ref, 1.0)
    with pytest.raises(ValueError, match=r"cost\.Cm"):
        ilqg.backward_pass(dyn, cost._replace(Cm=cost.Cm[:-1]), ref, 1.0)
    with pytest.raises(ValueError, match=r"ref_policy\.inv_cov"):
        ilqg.backward_pass(dyn, cost, ref._replace(inv_cov=ref.inv_cov[:, :1]), 1.0)
    with pytest.raises(ValueError, match=r"dynamics\.x0_mean"):
        ilqg.forward_pass(dyn._replace(x0_mean=np.zeros(4, np.float32)), ref)
    bad = np.array(cost.cv)
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"cost\.cv.*non-finite.*\(2, 1\)"):
        ilqg.update(dyn, cost._replace(cv=bad), ref, 1.0, 1.0)
    with pytest.raises(ValueError, match=r"eta: must be >= 0"):
        ilqg.backward_pass(dyn, cost, ref, -1.0)
    with pytest.raises(ValueError, match=r"kl_step: must be > 0"):
        ilqg.update(dyn, cost, ref, 0.0, 1.0)
    with pytest.raises(ValueError, match=r"eta_init"):
        ilqg.update(dyn, cost, ref, 1.0, np.inf)
    with pytest.raises(ValueError, match=r"eta: expected an array of shape \[\]"):
        ilqg.backward_pass(dyn, cost, ref, np.ones(2))
    with pytest.raises(TypeError, match=r"cost: expected a vicjax.types.QuadraticCost"):
        ilqg.backward_pass(dyn, tuple(cost), ref, 1.0)
    with pytest.raises(ValueError, match=r"traj\.sigma"):
        ilqg.expected_cost(cost, TrajectoryDistribution(np.zeros((5, 5)), np.zeros((5, 4, 4))))
    with pytest.raises(ValueError, match="method"):
        ilqg.backward_pass(dyn, cost, ref, 1.0, method="lu")
    # the unused last transition may hold anything
    Fm = np.array(dyn.Fm)
    Fm[-1] = np.nan
    pol, ok = ilqg.backward_pass(dyn._replace(Fm=Fm), cost, ref, 1.0)
    assert bool(ok) and bool(jnp.all(jnp.isfinite(ilqg.forward_pass(dyn._replace(Fm=Fm), pol).sigma)))
    # under jit shapes are still checked at trace time
    with pytest.raises(ValueError, match=r"dynamics\.fv"):
        jax.jit(ilqg.backward_pass)(dyn._replace(fv=dyn.fv[:, :2]), cost, ref, 1.0)


def test_module_docstring_example_runs():
    import doctest

    import vicjax.ilqg as module

    result = doctest.testmod(module)
    assert result.attempted > 0 and result.failed == 0
