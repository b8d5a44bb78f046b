"""Tests of vicjax.gmm: EM against a float64 NumPy transcription, recovery, masks, errors."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from vicjax.gmm import GMM, gmm_fit, gmm_log_likelihood, gmm_responsibilities

CENTRES = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, -3.0], [0.0, 12.0, 4.0], [-9.0, -8.0, 8.0]])
SCALES = np.array([0.5, 1.0, 0.7, 1.5])
FRACS = np.array([0.4, 0.3, 0.2, 0.1])


def _blobs(n=1000, seed=0, centres=CENTRES, scales=SCALES, fracs=FRACS):
    rng = np.random.default_rng(seed)
    counts = (np.asarray(fracs) * n).astype(int)
    ys = [c + s * rng.standard_normal((k, centres.shape[1])) for c, s, k in zip(centres, scales, counts)]
    return np.concatenate(ys)


def _match(est_means, true_means):
    """Permutation of the estimated clusters that best matches the true ones."""
    k = len(true_means)
    best = min(itertools.permutations(range(k)), key=lambda p: np.sum((est_means[list(p)] - true_means) ** 2))
    return list(best)


# ---------------------------------------------------------------- NumPy reference EM


def _np_logjoint(y, logw, means, covs):
    n, d = y.shape
    out = np.empty((n, len(logw)))
    for k in range(len(logw)):
        L = np.linalg.cholesky(covs[k])
        z = np.linalg.solve(L, (y - means[k]).T)
        out[:, k] = logw[k] - 0.5 * (np.sum(z**2, 0) + 2 * np.log(np.diag(L)).sum() + d * np.log(2 * np.pi))
    return out


def _np_lse(a, axis):
    mx = np.max(a, axis=axis, keepdims=True)
    return np.squeeze(mx, axis) + np.log(np.sum(np.exp(a - mx), axis=axis))


def _np_em(y, w, logw, means, covs, iters, floor=1e-6):
    """Weighted EM from the formulas (Bishop 9.2), covariance + floor * I; no reboot."""
    d = y.shape[1]
    lls = []
    for _ in range(iters):
        lj = _np_logjoint(y, logw, means, covs)
        lse = _np_lse(lj, 1)
        lls.append(np.sum(w * lse))
        r = np.exp(lj - lse[:, None]) * w[:, None]
        nk = r.sum(0)
        logw = np.log(nk / nk.sum())
        means = (r.T @ y) / nk[:, None]
        covs = np.stack(
            [((r[:, k, None] * (y - means[k])).T @ (y - means[k])) / nk[k] + floor * np.eye(d) for k in range(len(nk))]
        )
    return logw, means, covs, np.array(lls)


def _gmm_from(logw, means, covs):
    return GMM(
        jnp.asarray(logw), jnp.asarray(means), jnp.asarray(covs), jnp.linalg.cholesky(jnp.asarray(covs)), jnp.asarray(0.0)
    )


def test_em_matches_numpy_reference_float64(x64):
    y = _blobs(400, seed=1)
    rng = np.random.default_rng(2)
    w = rng.uniform(0.2, 1.5, len(y))
    k = 4
    means0 = y[rng.choice(len(y), k, replace=False)]
    covs0 = np.stack([np.cov(y.T) for _ in range(k)])
    logw0 = np.log(np.full(k, 1.0 / k))
    g, info = gmm_fit(jnp.asarray(y), _gmm_from(logw0, means0, covs0), weights=jnp.asarray(w), max_iters=6, tol=0.0)
    logw, means, covs, lls = _np_em(y, w, logw0, means0, covs0, 6)
    assert int(info.num_iters) == 6
    np.testing.assert_allclose(np.asarray(info.log_likelihood), lls, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(g.means), means, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(g.covs), covs, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(g.log_weights), logw, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(g.chols @ jnp.swapaxes(g.chols, -1, -2)), np.asarray(g.covs), rtol=1e-9)
    assert float(g.n_points) == pytest.approx(w.sum())


def test_recovers_well_separated_clusters_and_ll_non_decreasing():
    y = _blobs(1000, seed=3)
    for seed in range(3):
        g, info = gmm_fit(jnp.asarray(y, jnp.float32), 4, jax.random.key(seed), tol=1e-7)
        assert bool(info.converged)
        m = np.asarray(g.means)
        p = _match(m, CENTRES)
        np.testing.assert_allclose(m[p], CENTRES, atol=0.2)
        np.testing.assert_allclose(np.asarray(g.weights)[p], FRACS, atol=0.01)
        sd = np.sqrt(np.asarray([np.trace(c) / 3 for c in np.asarray(g.covs)[p]]))
        np.testing.assert_allclose(sd, SCALES, rtol=0.1)
        ll = np.asarray(info.log_likelihood)[: int(info.num_iters)]
        assert np.all(np.diff(ll) >= -1e-6 * np.abs(ll[1:]))


def test_ll_non_decreasing_overlapping_clusters_float64(x64):
    # Overlapping clusters, many iterations: EM's monotonicity (floor 1e-6 is negligible here).
    y = _blobs(600, seed=4, centres=CENTRES / 4)
    g, info = gmm_fit(jnp.asarray(y), 6, jax.random.key(0), max_iters=60, tol=0.0)
    ll = np.asarray(info.log_likelihood)
    assert int(info.num_iters) == 60 and np.all(np.isfinite(ll))
    assert np.all(np.diff(ll) >= -1e-9 * np.abs(ll[1:]))
    assert ll[-1] > ll[0] + 1.0  # it did improve


def test_log_likelihood_and_responsibilities_match_scipy(x64):
    rng = np.random.default_rng(5)
    k, d = 3, 4
    means = rng.standard_normal((k, d)) * 3
    a = rng.standard_normal((k, d, d))
    covs = a @ np.swapaxes(a, -1, -2) + 0.5 * np.eye(d)
    logw = np.log(np.array([0.5, 0.3, 0.2]))
    g = _gmm_from(logw, means, covs)
    y = rng.standard_normal((50, d)) * 3
    dens = np.stack([np.exp(lw) * multivariate_normal(m, c).pdf(y) for lw, m, c in zip(logw, means, covs)], 1)
    np.testing.assert_allclose(np.asarray(gmm_log_likelihood(g, jnp.asarray(y))), np.log(dens.sum(1)), rtol=1e-10)
    r = np.asarray(gmm_responsibilities(g, jnp.asarray(y)))
    np.testing.assert_allclose(r, dens / dens.sum(1, keepdims=True), rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(r.sum(1), 1.0, rtol=1e-12)


@pytest.mark.parametrize("per_cluster", [True, False])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_e_step_layouts_match_scipy_far_from_the_origin(dtype, per_cluster):
    # Both GEMM layouts of the E-step (one cluster at a time: the CPU's; all clusters in
    # one GEMM: the accelerators'). Data and clusters sit 1e3 from the origin with unit
    # spread: the shift by the mean of the means keeps float32 free of cancellation
    # (unshifted, W y and W mu would be ~1e3 times z).
    import vicjax.gmm as gmm_mod

    rng = np.random.default_rng(11)
    k, d, n = 5, 6, 150
    # Inputs rounded to the test's dtype first, so the float64 reference sees the same numbers.
    means = (1e3 + rng.standard_normal((k, d))).astype(dtype).astype(np.float64)
    a = rng.standard_normal((k, d, d))
    chols = np.linalg.cholesky(a @ np.swapaxes(a, -1, -2) / d + 0.05 * np.eye(d)).astype(dtype).astype(np.float64)
    covs = chols @ np.swapaxes(chols, -1, -2)
    y = (1e3 + rng.standard_normal((n, d))).astype(dtype).astype(np.float64)
    ref = np.stack([multivariate_normal(m, c).logpdf(y) for m, c in zip(means, covs)], 1)
    with jax.enable_x64(dtype == np.float64):
        fn = jax.jit(lambda *a: gmm_mod._log_component_densities(*a, per_cluster=per_cluster))
        out = np.asarray(fn(*(jnp.asarray(v, dtype) for v in (means, chols, y))))
    assert out.shape == (n, k) and out.dtype == dtype
    # float32, measured: 1.1e-7 of max |log p| (3e-5 without the shift).
    tol = 1e-12 if dtype == np.float64 else 2e-6
    np.testing.assert_allclose(out, ref, rtol=0, atol=tol * np.abs(ref).max())


@pytest.mark.parametrize("per_cluster", [True, False])
def test_weighted_scatter_layouts_match_numpy(x64, per_cluster):
    import vicjax.gmm as gmm_mod

    rng = np.random.default_rng(12)
    k, d, n = 4, 5, 90
    y = rng.standard_normal((n, d)) + 3.0
    wn = rng.random((n, k))
    wn[rng.random((n, k)) < 0.3] = 0.0  # zero weights (hard assignments, padding) included
    means = rng.standard_normal((k, d))
    ref = np.stack([((y - means[j]) * wn[:, j, None]).T @ (y - means[j]) for j in range(k)])
    out = np.asarray(jax.jit(lambda *a: gmm_mod._weighted_scatter(*a, per_cluster=per_cluster))(
        jnp.asarray(y), jnp.asarray(wn), jnp.asarray(means)))
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)


def test_zero_weight_rows_are_ignored(x64):
    y = _blobs(300, seed=6)
    garbage = np.full((37, 3), 1e6)
    y_all = np.concatenate([y[:100], garbage, y[100:]])
    w_all = np.concatenate([np.ones(100), np.zeros(37), np.ones(len(y) - 100)])
    rng = np.random.default_rng(7)
    g0 = _gmm_from(np.log(np.full(4, 0.25)), y[rng.choice(len(y), 4, replace=False)], np.stack([np.eye(3) * 20] * 4))
    a, ia = gmm_fit(jnp.asarray(y), g0, max_iters=10, tol=0.0)
    b, ib = gmm_fit(jnp.asarray(y_all), g0, weights=jnp.asarray(w_all), max_iters=10, tol=0.0)
    for fa, fb in zip(a, b):
        np.testing.assert_allclose(np.asarray(fa), np.asarray(fb), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(ia.log_likelihood), np.asarray(ib.log_likelihood), rtol=1e-10)


def test_unused_clusters_and_warm_start():
    y = jnp.asarray(_blobs(800, seed=8, centres=CENTRES[:2], scales=SCALES[:2], fracs=[0.5, 0.5]), jnp.float32)
    g, info = gmm_fit(y, 5, jax.random.key(1), num_active=2)
    assert np.all(np.isneginf(np.asarray(g.log_weights)[2:]))
    assert float(jnp.sum(g.weights)) == pytest.approx(1.0, abs=1e-6)
    m = np.asarray(g.means)[:2]
    np.testing.assert_allclose(m[_match(m, CENTRES[:2])], CENTRES[:2], atol=0.2)
    assert np.all(np.isfinite(np.asarray(g.covs)))
    # Warm start from the converged fit: converges at once, unused clusters stay unused.
    g2, info2 = gmm_fit(y, g, tol=1e-5)
    assert int(info2.num_iters) <= 2 and bool(info2.converged)
    assert np.all(np.isneginf(np.asarray(g2.log_weights)[2:]))
    np.testing.assert_allclose(np.asarray(g2.means)[:2], m, atol=1e-3)
    # Determinism per seed.
    g3, _ = gmm_fit(y, 5, jax.random.key(1), num_active=2)
    np.testing.assert_array_equal(np.asarray(g3.means), np.asarray(g.means))


def test_empty_cluster_is_rebooted(x64):
    y = _blobs(400, seed=9, centres=CENTRES[:2], scales=SCALES[:2], fracs=[0.5, 0.5])
    means0 = np.stack([CENTRES[0], CENTRES[1], np.array([1e4, 1e4, 1e4])])
    covs0 = np.stack([np.eye(3)] * 3)
    g, info = gmm_fit(jnp.asarray(y), _gmm_from(np.log(np.full(3, 1 / 3)), means0, covs0), max_iters=3, tol=0.0)
    assert all(np.all(np.isfinite(np.asarray(f))) for f in g)
    # The far cluster got no points: weight ~0, refitted to all the data (mean and covariance).
    assert float(g.weights[2]) < 1e-8
    np.testing.assert_allclose(np.asarray(g.means[2]), y.mean(0), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(g.covs[2]), np.cov(y.T, bias=True) + 1e-6 * np.eye(3), rtol=1e-8, atol=1e-9)


def test_bad_inputs_raise_clear_errors():
    y = np.random.default_rng(0).standard_normal((20, 3)).astype(np.float32)
    bad = y.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"data: 1 non-finite"):
        gmm_fit(bad, 2, jax.random.key(0))
    with pytest.raises(ValueError, match=r"data: need at least 2 points"):
        gmm_fit(y[:1], 2, jax.random.key(0))
    with pytest.raises(ValueError, match=r"data: expected an array of shape"):
        gmm_fit(y[0], 2, jax.random.key(0))
    with pytest.raises(ValueError, match=r"weights: expected shape \[20\]"):
        gmm_fit(y, 2, jax.random.key(0), weights=np.ones(19))
    with pytest.raises(ValueError, match=r"weights: must be non-negative"):
        gmm_fit(y, 2, jax.random.key(0), weights=-np.ones(20))
    with pytest.raises(ValueError, match=r"init: number of clusters must be >= 1"):
        gmm_fit(y, 0, jax.random.key(0))
    with pytest.raises(ValueError, match=r"needs a PRNG key"):
        gmm_fit(y, 2)
    g, _ = gmm_fit(y, 2, jax.random.key(0))
    with pytest.raises(ValueError, match=r"init.means"):
        gmm_fit(y[:, :2], g)
    with pytest.raises(ValueError, match=r"data: 1 non-finite"):
        gmm_log_likelihood(g, bad)


def test_refit_core_traced_warm_or_fresh_choice():
    # The train-step path: one compiled function, warm start or fresh seeding chosen by a traced flag.
    from vicjax.gmm import gmm_unfitted, gmm_refit_core

    y = jnp.asarray(_blobs(1000, seed=3), jnp.float32)
    refit = jax.jit(lambda prev, warm, key: gmm_refit_core(y, prev, warm, key, tol=1e-5))
    g, info = refit(gmm_unfitted(4, 3, jnp.float32), jnp.asarray(False), jax.random.key(0))
    m = np.asarray(g.means)
    np.testing.assert_allclose(m[_match(m, CENTRES)], CENTRES, atol=0.2)
    g2, info2 = refit(g, jnp.asarray(True), jax.random.key(1))
    assert int(info2.num_iters) <= 2
    np.testing.assert_allclose(np.asarray(g2.means), m, atol=1e-3)
    assert refit._cache_size() == 1
    with pytest.raises(ValueError, match="num_clusters and dim"):
        gmm_unfitted(0, 3)


def test_module_docstring_example_runs():
    import doctest

    import vicjax.gmm as module

    result = doctest.testmod(module)
    assert result.attempted > 0 and result.failed == 0
