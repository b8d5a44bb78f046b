"""Tests of vicjax.dynamics against a float64 NumPy transcription of the reference fit.

The NumPy reference below is written from the formulas in ``vicjax.dynamics``' module
docstring: the reference's ``gauss_fit_joint_prior`` per step, its GMM prior
(``GMM.inference`` + ``DynamicsPriorGMM.eval``) and the NIW initial-state pull.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vicjax.dynamics import (
    DynamicsPrior,
    NIWPrior,
    buffer_add,
    buffer_add_core,
    buffer_init,
    buffer_transitions,
    conditional_gaussian_fit,
    dynamics_prior_init,
    fit_dynamics,
    fit_dynamics_core,
    num_clusters_for,
    update_prior,
    update_prior_core,
)

# ------------------------------------------------------------------ NumPy reference


def _np_lse(a, axis):
    mx = np.max(a, axis=axis, keepdims=True)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    return np.squeeze(mx, axis) + np.log(np.sum(np.exp(a - mx), axis=axis))


def _np_gmm_prior(logw, means, covs, n_points, pts, strength):
    """GMM.inference(pts) then DynamicsPriorGMM.eval: (mu0, Phi, m, n0)."""
    n, d = pts.shape
    lj = np.full((n, len(logw)), -np.inf)
    for k in range(len(logw)):
        if not np.isfinite(logw[k]):
            continue
        L = np.linalg.cholesky(covs[k])
        z = np.linalg.solve(L, (pts - means[k]).T)
        lj[:, k] = logw[k] - 0.5 * (np.sum(z**2, 0) + 2 * np.log(np.diag(L)).sum() + d * np.log(2 * np.pi))
    logr = lj - _np_lse(lj, 1)[:, None]
    c = np.exp(_np_lse(logr, 0) - np.log(n))
    mu0 = c @ means
    diff = means - mu0
    phi = np.einsum("k,kde->de", c, covs + diff[:, :, None] * diff[:, None, :])
    m = 1.0 * strength
    n0 = max((n_points - 2 - d) / n_points, 0.0) * strength
    return mu0, phi * m, m, n0


def _np_gauss_fit_joint_prior(pts, mu0, phi, m, n0, d_in, ridge):
    n = pts.shape[0]
    mun = pts.mean(0)
    diff = pts - mun
    empsig = diff.T @ diff / n
    empsig = 0.5 * (empsig + empsig.T)
    sigma = (n * empsig + phi + (n * m) / (n + m) * np.outer(mun - mu0, mun - mu0)) / (n + n0)
    sigma = 0.5 * (sigma + sigma.T)
    sigma[:d_in, :d_in] += ridge * np.eye(d_in)
    fd = np.linalg.solve(sigma[:d_in, :d_in], sigma[:d_in, d_in:]).T
    fc = mun[d_in:] - fd @ mun[:d_in]
    dynsig = sigma[d_in:, d_in:] - fd @ sigma[:d_in, :d_in] @ fd.T
    return fd, fc, 0.5 * (dynsig + dynsig.T)


def _np_fit_dynamics(x, u, prior=None, ridge=1e-6, isv=1e-6):
    n, t_len, dx = x.shape
    du = u.shape[2]
    fm, fv, cov = [], [], []
    for t in range(t_len - 1):
        ys = np.concatenate([x[:, t], u[:, t], x[:, t + 1]], 1)
        if prior is None:
            mu0, phi, m, n0 = np.zeros(ys.shape[1]), np.zeros((ys.shape[1],) * 2), 0.0, 0.0
        else:
            mu0, phi, m, n0 = _np_gmm_prior(*prior["gmm"], ys, prior["strength"])
        a, b, c = _np_gauss_fit_joint_prior(ys, mu0, phi, m, n0, dx + du, ridge)
        fm.append(a), fv.append(b), cov.append(c)
    fm.append(fm[-1]), fv.append(fv[-1]), cov.append(cov[-1])
    x0mu = x[:, 0].mean(0)
    v = np.diag(np.maximum(x[:, 0].var(0), isv))
    if prior is None:
        x0cov = v
    else:
        m0 = n0 = dx * prior["strength"]
        d = x0mu - prior["x0_mean"]
        x0cov = (n * v + np.diag(prior["x0_var"]) * m0 + n * m0 / (n + m0) * np.outer(d, d)) / (n + n0)
    return np.stack(fm), np.stack(fv), np.stack(cov), x0mu, x0cov


def _np_prior(p: DynamicsPrior):
    g = p.gmm
    return {
        "gmm": (np.asarray(g.log_weights), np.asarray(g.means), np.asarray(g.covs), float(g.n_points)),
        "strength": float(p.strength),
        "x0_mean": np.asarray(p.x0_mean),
        "x0_var": np.asarray(p.x0_var),
    }


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


# ------------------------------------------------------------------ a known system


class LGSystem:
    """Random time-varying linear-Gaussian system ``x' = A_t x + B_t u + c_t + w``."""

    def __init__(self, dx, du, t_len, seed=0, noise=0.05):
        rng = np.random.default_rng(seed)
        self.dx, self.du, self.T = dx, du, t_len
        a0 = np.eye(dx) * 0.9 + 0.1 * rng.standard_normal((dx, dx)) / np.sqrt(dx)
        a1 = 0.1 * rng.standard_normal((dx, dx)) / np.sqrt(dx)
        b0 = 0.5 * rng.standard_normal((dx, du)) / np.sqrt(du)
        s = np.linspace(0, 1, t_len)
        self.A = np.stack([a0 + si * a1 for si in s])
        self.B = np.stack([b0 * (1 + 0.3 * si) for si in s])
        self.c = 0.1 * np.stack([np.sin(3 * si + np.arange(dx)) for si in s])
        q = rng.standard_normal((dx, dx))
        self.W = noise**2 * (q @ q.T / dx + 0.5 * np.eye(dx))
        self.Wc = np.linalg.cholesky(self.W)
        self.K = -0.3 * rng.standard_normal((du, dx)) / np.sqrt(dx)
        self.rng = np.random.default_rng(seed + 1000)

    @property
    def Fm(self):
        return np.concatenate([self.A, self.B], axis=2)

    def rollouts(self, n):
        x = np.zeros((n, self.T, self.dx))
        u = np.zeros((n, self.T, self.du))
        x[:, 0] = 0.3 * self.rng.standard_normal((n, self.dx))
        for t in range(self.T):
            u[:, t] = x[:, t] @ self.K.T + 0.5 * self.rng.standard_normal((n, self.du))
            if t + 1 < self.T:
                w = self.rng.standard_normal((n, self.dx)) @ self.Wc.T
                x[:, t + 1] = x[:, t] @ self.A[t].T + u[:, t] @ self.B[t].T + self.c[t] + w
        return x, u


def _fitted_prior(sys_, n_traj, capacity=20, seed=0, dtype=None):
    buf = buffer_init(capacity, sys_.T, sys_.dx, sys_.du, dtype=dtype)
    prior = dynamics_prior_init(buf)
    key = jax.random.key(seed)
    for i in range(0, n_traj, 4):
        x, u = sys_.rollouts(4)
        buf = buffer_add(buf, x, u)
        key, sub = jax.random.split(key)
        prior = update_prior(prior, buf, sub)
    return prior, buf


# ------------------------------------------------------------------ tests


def test_fit_with_prior_matches_numpy_reference_float64(x64):
    sys_ = LGSystem(4, 2, 8, seed=1)
    prior, _ = _fitted_prior(sys_, 20)
    assert bool(prior.fitted) and int(jnp.sum(prior.gmm.active)) == num_clusters_for(20, 8) == 3
    x, u = sys_.rollouts(5)
    dyn = fit_dynamics(x, u, prior)
    ref = _np_fit_dynamics(x, u, _np_prior(prior))
    for name, a, b in zip(dyn._fields, dyn, ref):
        assert _rel(a, b) <= 1e-9, (name, _rel(a, b))
    # The prior pulls: the fit differs from the plain regression.
    assert _rel(fit_dynamics(x, u).Fm, ref[0]) > 1e-3


def test_fit_without_prior_matches_numpy_ridge_regression_float64(x64):
    sys_ = LGSystem(3, 2, 6, seed=2)
    x, u = sys_.rollouts(12)
    dyn = fit_dynamics(x, u)
    ref = _np_fit_dynamics(x, u, None)
    for name, a, b in zip(dyn._fields, dyn, ref):
        assert _rel(a, b) <= 1e-9, (name, _rel(a, b))


def test_conditional_gaussian_fit_generic_with_per_step_ridge_float64(x64):
    # The MDGPS policy-linearisation call: inputs x_t, outputs pi(o_t), explicit NIW prior,
    # ridge only at t = 0 (the reference's 1e-8).
    rng = np.random.default_rng(3)
    n, t_len, d_in, d_out = 6, 5, 4, 3
    xs = rng.standard_normal((n, t_len, d_in))
    ys = xs @ rng.standard_normal((d_in, d_out)) + 0.1 * rng.standard_normal((n, t_len, d_out))
    d = d_in + d_out
    a = rng.standard_normal((t_len, d, d))
    prior = NIWPrior(
        jnp.asarray(rng.standard_normal((t_len, d))),
        jnp.asarray(a @ np.swapaxes(a, 1, 2) + np.eye(d)),
        jnp.asarray(rng.uniform(0.5, 2.0, t_len)),
        jnp.asarray(rng.uniform(0.5, 2.0, t_len)),
    )
    ridge = np.zeros(t_len)
    ridge[0] = 1e-8
    fit = conditional_gaussian_fit(jnp.asarray(xs), jnp.asarray(ys), prior, jnp.asarray(ridge))
    for t in range(t_len):
        pts = np.concatenate([xs[:, t], ys[:, t]], 1)
        F, f, S = _np_gauss_fit_joint_prior(
            pts, *(np.asarray(p[t]) for p in prior), d_in, ridge[t]
        )
        assert _rel(fit.F[t], F) <= 1e-9 and _rel(fit.f[t], f) <= 1e-9 and _rel(fit.cov[t], S) <= 1e-9
        np.testing.assert_allclose(np.asarray(fit.chol[t] @ fit.chol[t].T), np.asarray(fit.cov[t]), rtol=1e-9)


def test_recovers_known_system_with_many_samples(x64):
    sys_ = LGSystem(3, 2, 6, seed=4)
    x, u = sys_.rollouts(500)
    dyn = fit_dynamics(x, u)
    fm, fv, w = np.asarray(dyn.Fm)[:-1], np.asarray(dyn.fv)[:-1], np.asarray(dyn.cov)[:-1]
    # Standard errors: ~ noise / (sqrt(N) * input std) ~ 0.05 / (22 * 0.3) ~ 0.008 for Fm.
    np.testing.assert_allclose(fm, sys_.Fm[:-1], atol=0.05)
    np.testing.assert_allclose(fv, sys_.c[:-1], atol=0.02)
    for t in range(sys_.T - 1):  # covariance: relative error ~ sqrt(2 / N) ~ 0.06
        assert np.linalg.norm(w[t] - sys_.W) / np.linalg.norm(sys_.W) < 0.25
    np.testing.assert_allclose(np.asarray(dyn.x0_mean), 0.0, atol=0.05)
    np.testing.assert_allclose(np.diag(np.asarray(dyn.x0_cov)), 0.09, rtol=0.25)


def _is_pd(a):
    return np.all(np.linalg.eigvalsh(np.asarray(a, np.float64)) > 0)


def test_four_samples_with_gmm_prior_beat_no_prior():
    sys_ = LGSystem(4, 2, 10, seed=5)
    prior, _ = _fitted_prior(sys_, 20)
    err_p, err_0, werr_p, werr_0 = [], [], [], []
    for _ in range(5):
        x, u = sys_.rollouts(4)
        dp = fit_dynamics(x, u, prior)
        d0 = fit_dynamics(x, u)
        for d in (dp, d0):
            assert all(np.all(np.isfinite(np.asarray(f))) for f in d)
            assert _is_pd(dp.cov) and _is_pd(dp.x0_cov)
        err_p.append(np.linalg.norm(np.asarray(dp.Fm)[:-1] - sys_.Fm[:-1]))
        err_0.append(np.linalg.norm(np.asarray(d0.Fm)[:-1] - sys_.Fm[:-1]))
        werr_p.append(np.linalg.norm(np.asarray(dp.cov)[:-1] - sys_.W))
        werr_0.append(np.linalg.norm(np.asarray(d0.cov)[:-1] - sys_.W))
    # Measured on this system (seeded): Fm error 1.05 with the prior vs 4.52 without (0.23x),
    # W error 0.016 vs 0.026 (0.62x).
    assert np.mean(err_p) < 0.5 * np.mean(err_0), (np.mean(err_p), np.mean(err_0))
    assert np.mean(werr_p) < 0.8 * np.mean(werr_0), (np.mean(werr_p), np.mean(werr_0))


def test_float32_at_paper_sizes_is_finite_pd_and_close_to_float64():
    sys_ = LGSystem(32, 6, 12, seed=6)
    prior, buf = _fitted_prior(sys_, 20, dtype=jnp.float32)
    x, u = sys_.rollouts(4)
    x32, u32 = x.astype(np.float32), u.astype(np.float32)
    dyn = fit_dynamics(x32, u32, prior)
    dyn0 = fit_dynamics(x32, u32)
    for d in (dyn, dyn0):
        assert d.Fm.dtype == jnp.float32
        assert all(np.all(np.isfinite(np.asarray(f))) for f in d)
        assert _is_pd(d.cov) and _is_pd(d.x0_cov)
    # Against the float64 NumPy reference on the same data and GMM.
    ref = _np_fit_dynamics(x32.astype(np.float64), u32.astype(np.float64), _np_prior(prior))
    # Measured: Fm ~3e-4, W ~2e-3 (W is the small Schur complement of Sigma), x0 ~1e-7.
    assert _rel(dyn.Fm, ref[0]) < 3e-3, _rel(dyn.Fm, ref[0])
    assert _rel(dyn.cov, ref[2]) < 2e-2, _rel(dyn.cov, ref[2])
    assert _rel(dyn.x0_cov, ref[4]) < 1e-5, _rel(dyn.x0_cov, ref[4])


def test_ring_buffer_keeps_the_last_rollouts():
    buf = buffer_init(5, 3, 2, 1)
    ids = []
    for b in range(4):
        x = np.stack([np.full((3, 2), 10 * b + i, np.float32) for i in range(2)])
        u = x[:, :, :1] + 0.5
        buf = buffer_add(buf, x, u)
        ids += [10 * b + i for i in range(2)]
    assert int(buf.count) == 5 and int(buf.index) == 3
    assert sorted(np.asarray(buf.x)[:, 0, 0].astype(int).tolist()) == sorted(ids[-5:])
    pts, w = buffer_transitions(buf)
    assert pts.shape == (5 * 2, 5) and float(w.sum()) == 10.0
    np.testing.assert_array_equal(np.asarray(pts[:, 2]), np.asarray(pts[:, 0]) + 0.5)  # u_t
    # Partly filled: the mask marks only the rollouts added; N > M keeps the newest M.
    b2 = buffer_add(buffer_init(5, 3, 2, 1), np.ones((2, 3, 2)), np.ones((2, 3, 1)))
    assert np.asarray(b2.mask).tolist() == [True, True, False, False, False]
    assert float(buffer_transitions(b2)[1].sum()) == 4.0
    x7 = np.arange(7, dtype=np.float32)[:, None, None] * np.ones((7, 3, 2), np.float32)
    b3 = buffer_add(buffer_init(5, 3, 2, 1), x7, np.zeros((7, 3, 1)))
    assert sorted(np.asarray(b3.x)[:, 0, 0].astype(int).tolist()) == [2, 3, 4, 5, 6]


def test_whole_update_in_one_jitted_step_compiles_once():
    sys_ = LGSystem(4, 2, 10, seed=7)  # sizes shared with the test above (compile cache)
    buf = buffer_init(20, sys_.T, sys_.dx, sys_.du)
    prior = dynamics_prior_init(buf)

    @jax.jit
    def step(buf, prior, x, u, key):
        buf = buffer_add_core(buf, x, u)
        prior = update_prior_core(prior, buf, key)
        return buf, prior, fit_dynamics_core(x, u, prior)

    key = jax.random.key(0)
    buf_e, prior_e = buf, prior
    for i in range(4):  # clusters used: 2, 2, 2, 3 -> fresh fits and warm starts
        x, u = (a.astype(np.float32) for a in sys_.rollouts(4))
        key, sub = jax.random.split(key)
        buf, prior, dyn = step(buf, prior, x, u, sub)
        buf_e = buffer_add(buf_e, x, u)
        prior_e = update_prior(prior_e, buf_e, sub)
        dyn_e = fit_dynamics(x, u, prior_e)
        assert all(np.all(np.isfinite(np.asarray(f))) for f in dyn)
        np.testing.assert_allclose(np.asarray(dyn.Fm), np.asarray(dyn_e.Fm), rtol=1e-3, atol=1e-4)
    assert step._cache_size() == 1
    assert num_clusters_for(20, 10) == 4
    assert int(jnp.sum(prior.gmm.active)) == (16 * 9) // 40 == 3
    assert int(prior.em_iters) >= 1 and np.isfinite(float(prior.log_likelihood))


def test_unfitted_prior_is_no_prior(x64):
    sys_ = LGSystem(3, 2, 6, seed=8)
    x, u = sys_.rollouts(12)
    prior = dynamics_prior_init(buffer_init(4, 6, 3, 2))
    a, b = fit_dynamics(x, u, prior), fit_dynamics(x, u)
    for fa, fb in zip(a, b):
        assert _rel(fa, fb) <= 1e-10


def test_bad_inputs_raise_clear_errors():
    sys_ = LGSystem(3, 2, 5, seed=9)
    x, u = sys_.rollouts(4)
    xn = x.copy()
    xn[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match=r"x: 1 non-finite value\(s\) \(NaN or inf\), first at index \(1, 2, 0\)"):
        fit_dynamics(xn, u)
    ui = u.copy()
    ui[0, 0, 1] = np.inf
    with pytest.raises(ValueError, match=r"u: 1 non-finite"):
        fit_dynamics(x, ui)
    with pytest.raises(ValueError, match=r"need at least 2 samples .* got N=1"):
        fit_dynamics(x[:1], u[:1])
    with pytest.raises(ValueError, match=r"u: dimension 1 is T=4, but T=5"):
        fit_dynamics(x, u[:, :4])
    with pytest.raises(ValueError, match=r"u: dimension 0 is N=3, but N=4"):
        fit_dynamics(x, u[:3])
    with pytest.raises(ValueError, match=r"need at least T=2 steps"):
        fit_dynamics(x[:, :1], u[:, :1])
    with pytest.raises(ValueError, match=r"x: expected an array of shape"):
        fit_dynamics(x[0], u[0])
    wrong = dynamics_prior_init(buffer_init(4, 5, 4, 2))
    with pytest.raises(ValueError, match=r"prior.gmm.means \(D = 2 dX \+ dU\)"):
        fit_dynamics(x, u, wrong)
    buf = buffer_init(4, 5, 3, 2)
    with pytest.raises(ValueError, match=r"buffer: is empty"):
        update_prior(dynamics_prior_init(buf), buf, jax.random.key(0))
    with pytest.raises(ValueError, match=r"x: expected shape \[N, 5, 3\]"):
        buffer_add(buf, x[:, :4], u[:, :4])
    with pytest.raises(ValueError, match=r"x: 1 non-finite"):
        buffer_add(buf, xn, u)
    with pytest.raises(ValueError, match=r"ridge: expected a scalar or shape \[4\]"):
        conditional_gaussian_fit(x[:, :4], u[:, :4], None, np.ones(3))
    with pytest.raises(ValueError, match=r"prior.Phi"):
        bad = NIWPrior(jnp.zeros((4, 5)), jnp.zeros((4, 5, 4)), jnp.ones(4), jnp.ones(4))
        conditional_gaussian_fit(x[:, :4], u[:, :4], bad)


def test_empty_buffer_inside_jit_leaves_prior_unchanged():
    from vicjax.dynamics import _update_prior_jit  # the compiled function update_prior calls

    buf = buffer_init(20, 10, 4, 2)  # sizes shared with the tests above (compile cache)
    prior = dynamics_prior_init(buf)
    out = _update_prior_jit(prior, buf, jax.random.key(0))
    assert not bool(out.fitted)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(prior)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_robust_cholesky_cascade(x64):
    from vicjax._linalg import robust_cholesky

    rng = np.random.default_rng(10)
    a = rng.standard_normal((3, 6, 6))
    pd = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(6)
    low_rank = a[:, :, :2] @ np.swapaxes(a[:, :, :2], 1, 2)  # PSD, rank 2
    indefinite = pd - 3.0 * np.eye(6) * np.linalg.eigvalsh(pd).max(-1)[:, None, None]
    batch = np.concatenate([pd, low_rank, indefinite])
    chol, mat = robust_cholesky(jnp.asarray(batch))
    chol_v, mat_v = jax.jit(jax.vmap(robust_cholesky))(jnp.asarray(batch[:, None]))  # levels all run
    for c, m in ((chol, mat), (chol_v[:, 0], mat_v[:, 0])):
        assert np.all(np.isfinite(np.asarray(c)))
        np.testing.assert_allclose(np.asarray(c @ jnp.swapaxes(c, -1, -2)), np.asarray(m), rtol=1e-10, atol=1e-12)
        assert all(_is_pd(x) for x in np.asarray(m))
        # PD matrices are factored as they are; the others are regularised only as needed.
        np.testing.assert_allclose(np.asarray(m[:3]), pd, rtol=1e-14, atol=1e-14)
        assert np.max(np.abs(np.asarray(m[3:6]) - low_rank)) < 1e-6 * np.abs(low_rank).max()


def test_vmap_over_conditions_matches_one_by_one():
    # The MDGPS train step vmaps the dynamics update over initial conditions.
    systems = [LGSystem(4, 2, 10, seed=s) for s in (11, 12)]
    data = [tuple(a.astype(np.float32) for a in s_.rollouts(8)) for s_ in systems]
    x = jnp.stack([d[0] for d in data])
    u = jnp.stack([d[1] for d in data])
    buf0 = buffer_init(20, 10, 4, 2)
    bufs = jax.tree.map(lambda a: jnp.stack([a, a]), buf0)
    priors = jax.tree.map(lambda a: jnp.stack([a, a]), dynamics_prior_init(buf0))
    keys = jax.random.split(jax.random.key(3), 2)

    @jax.jit
    def step(bufs, priors, x, u, keys):
        bufs = jax.vmap(buffer_add_core)(bufs, x, u)
        priors = jax.vmap(update_prior_core)(priors, bufs, keys)
        return priors, jax.vmap(fit_dynamics_core)(x, u, priors)

    priors, dyn = step(bufs, priors, x, u, keys)
    for c in range(2):
        b = buffer_add(buf0, data[c][0], data[c][1])
        p = update_prior(dynamics_prior_init(buf0), b, keys[c])
        d = fit_dynamics(data[c][0], data[c][1], p)
        np.testing.assert_allclose(np.asarray(dyn.Fm[c]), np.asarray(d.Fm), rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(np.asarray(dyn.cov[c]), np.asarray(d.cov), rtol=1e-3, atol=1e-6)
        assert _is_pd(dyn.cov[c]) and _is_pd(dyn.x0_cov[c])


# ------------------------------------------------------------------ sample weights (runaway rejection)


def test_zero_weight_leaves_a_sample_out_and_integer_weights_repeat_it_float64(x64):
    """fit_dynamics(weights=...): 0/1 weights are the NumPy reference's fit of the kept rollouts
    alone (a left-out rollout may hold NaN), a weight of 2 is the rollout given twice, all-ones
    weights are the unweighted fit to rounding."""
    sys_ = LGSystem(4, 2, 8, seed=1)
    prior, _ = _fitted_prior(sys_, 20)
    # with the prior 5 rollouts (one left out); without it 12 (two left out: plain regression
    # of 6 inputs needs more than 4 rollouts to be well-conditioned, as the test above)
    for n, out, p, p_np in ((5, [2], prior, _np_prior(prior)), (12, [2, 7], None, None)):
        x, u = sys_.rollouts(n)
        x_bad, u_bad = x.copy(), u.copy()
        x_bad[out[0], 3:] = np.nan
        u_bad[out[-1], 5] = 1e30
        keep = np.ones(n)
        keep[out] = 0.0
        dyn = fit_dynamics(x_bad, u_bad, p, weights=keep)
        ref = _np_fit_dynamics(x[keep > 0], u[keep > 0], p_np)
        for name, a, b in zip(dyn._fields, dyn, ref):
            assert _rel(a, b) <= 1e-9, (name, _rel(a, b))
    x, u = sys_.rollouts(5)
    twice = fit_dynamics(x, u, prior, weights=np.array([2.0, 1, 1, 1, 1]))
    ref2 = _np_fit_dynamics(np.concatenate([x[:1], x]), np.concatenate([u[:1], u]), _np_prior(prior))
    for name, a, b in zip(twice._fields, twice, ref2):
        assert _rel(a, b) <= 1e-9, (name, _rel(a, b))
    ones = fit_dynamics(x, u, prior, weights=np.ones(5))
    for name, a, b in zip(ones._fields, ones, fit_dynamics(x, u, prior)):
        assert _rel(a, b) <= 1e-12, (name, _rel(a, b))


def test_bad_weights_raise_clear_errors():
    sys_ = LGSystem(3, 2, 6, seed=2)
    x, u = sys_.rollouts(4)
    with pytest.raises(ValueError, match="weights"):
        fit_dynamics(x, u, weights=np.ones(3))
    with pytest.raises(ValueError, match="at least 2 above 0"):
        fit_dynamics(x, u, weights=np.array([1.0, 0, 0, 0]))
    with pytest.raises(ValueError, match="non-negative"):
        fit_dynamics(x, u, weights=np.array([1.0, 1, -1, 1]))
    x_bad = x.copy()
    x_bad[0, 1] = np.nan
    with pytest.raises(ValueError, match="x"):  # a kept rollout must be finite
        fit_dynamics(x_bad, u, weights=np.array([1.0, 1, 0, 1]))
    fit_dynamics(x_bad, u, weights=np.array([0.0, 1, 1, 1]))  # a left-out one need not be


def test_ring_buffer_writes_only_the_kept_rollouts():
    from vicjax.dynamics import buffer_add_core

    buf = buffer_init(5, 3, 2, 1)
    x = np.arange(4, dtype=np.float32)[:, None, None] * np.ones((4, 3, 2), np.float32) + 1
    x[1] = np.nan  # a runaway
    keep = jnp.array([True, False, True, True])
    b = jax.jit(buffer_add_core)(buf, jnp.asarray(x), jnp.zeros((4, 3, 1)), keep)
    assert int(b.count) == 3 and int(b.index) == 3
    assert np.asarray(b.x)[:3, 0, 0].tolist() == [1.0, 3.0, 4.0] and np.all(np.asarray(b.x)[3:] == 0)
    b = jax.jit(buffer_add_core)(b, jnp.asarray(x + 10), jnp.zeros((4, 3, 1)), keep)  # wraps around
    assert int(b.count) == 5 and int(b.index) == 1
    assert np.asarray(b.x)[:, 0, 0].tolist() == [14.0, 3.0, 4.0, 11.0, 13.0]
    assert np.all(np.isfinite(np.asarray(b.x)))
    # all kept: the same buffer as without a mask
    full = jnp.ones(4, bool)
    for a, c in zip(buffer_add_core(buf, jnp.asarray(x), jnp.zeros((4, 3, 1)), full),
                    buffer_add_core(buf, jnp.asarray(x), jnp.zeros((4, 3, 1)))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))


def test_module_docstring_example_runs():
    import doctest

    import vicjax.dynamics as module

    result = doctest.testmod(module)
    assert result.attempted > 0 and result.failed == 0
