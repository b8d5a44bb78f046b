r"""Gaussian mixture models fitted by expectation-maximisation, in JAX.

A mixture ``p(y) = sum_k pi_k N(y | mu_k, Sigma_k)`` over ``D``-dimensional points, with
a static number of clusters ``K`` (array shapes) of which any subset may be *unused*:
an unused cluster has ``log_weights[k] = -inf`` and takes no part in EM. This is how a
jit-compiled train step fits, say, 9 clusters on the first iteration and 20 later with
one compiled program (the reference picks ``K`` from the amount of data).

EM (Dempster, Laird & Rubin 1977), as the reference GPS code does it
(``gps/utility/gmm.py``), with per-point weights so that a fixed-size buffer with
invalid (masked) rows can be fitted inside ``jit``:

- E-step, in log space: ``log r_nk = log pi_k + log N(y_n | mu_k, Sigma_k) - logsumexp_k(.)``,
  Gaussian log densities from Cholesky factors ``Sigma_k = L_k L_k^T`` (Mahalanobis terms
  as ``|L_k^{-1} (y - mu_k)|^2``, log-determinants from ``diag L_k``).
- M-step with point weights ``w_n``: ``N_k = sum_n w_n r_nk``, ``pi_k = N_k / sum N_k``,
  ``mu_k = sum w r y / N_k``, ``Sigma_k`` the weighted *centred* scatter ``/ N_k`` plus
  ``cov_floor * I`` (the reference's 1e-6), symmetrised; should a Cholesky factor still
  fail (float32, rank-deficient cluster) a relative jitter, then an eigenvalue floor
  (Gershgorin shift), is applied (``vicjax._linalg.robust_cholesky``).
- Reboot of empty clusters (the reference's rule): a used cluster whose weight falls
  below ``reboot_threshold / K_used`` is refitted to all points with equal weights (the
  data mean and covariance), so it cannot collapse onto a point.
- Stop when ``|ll - ll_prev| <= tol * |ll|`` (after the E-step, before the M-step, as
  the reference) or after ``max_iters`` iterations, inside ``lax.while_loop``.

Initialisation differs from the reference on purpose: the reference starts from a random
assignment of points to clusters, which makes every cluster start near the data mean
and often merges well-separated clusters. Here a fresh fit is seeded by weighted
k-means++ (Arthur & Vassilvitskii 2007) in the data's units (``K`` data points
drawn far apart), then one hard assignment of every point to its nearest
seed gives the means, and each cluster's scatter shrunk towards the data covariance
(``D + 2`` pseudo-points) its covariance. A warm
start (the reference's default across GPS iterations) passes the previous ``GMM``.

Defaults: ``max_iters = 100``, ``tol = 1e-5``, ``cov_floor = 1e-6`` (the reference's),
``reboot_threshold = 1e-4``.

References:
  Bishop, *Pattern Recognition and Machine Learning*, sec. 9.2.
  Levine, Finn, Darrell & Abbeel, "End-to-end training of deep visuomotor policies",
  JMLR 2016, appendix A.3 (the GMM dynamics prior).

Example:
  >>> import jax, jax.numpy as jnp
  >>> from vicjax.gmm import gmm_fit, gmm_log_likelihood
  >>> y = jnp.concatenate([jax.random.normal(jax.random.key(0), (100, 2)) - 5,
  ...                      jax.random.normal(jax.random.key(1), (100, 2)) + 5])
  >>> gmm, info = gmm_fit(y, 2, jax.random.key(2))
  >>> sorted(round(float(m), 0) for m in gmm.means[:, 0])
  [-5.0, 5.0]
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vicjax._checks import check_finite, check_shape
from vicjax._linalg import full_precision, robust_cholesky, symmetrise


class GMM(NamedTuple):
    """A Gaussian mixture with ``K`` clusters in ``D`` dimensions (some may be unused).

    Attributes:
      log_weights: ``[K]`` log mixing weights; ``-inf`` marks an unused cluster. The
        weights of the used clusters sum to one.
      means: ``[K, D]`` cluster means.
      covs: ``[K, D, D]`` cluster covariances (symmetric PD).
      chols: ``[K, D, D]`` lower Cholesky factors of ``covs``.
      n_points: ``[]`` total weight (number of valid points) of the data last fitted;
        the normal-inverse-Wishart prior's ``n0`` depends on it.
    """

    log_weights: jax.Array
    means: jax.Array
    covs: jax.Array
    chols: jax.Array
    n_points: jax.Array

    @property
    def weights(self) -> jax.Array:
        """``[K]`` mixing weights (zero for unused clusters)."""
        return jnp.exp(self.log_weights)

    @property
    def active(self) -> jax.Array:
        """``[K]`` bool, whether each cluster is in use."""
        return jnp.isfinite(self.log_weights)


class GMMFitInfo(NamedTuple):
    """Diagnostics of one EM run.

    Attributes:
      log_likelihood: ``[max_iters]`` weighted total log-likelihood ``sum_n w_n log p(y_n)``
        of the parameters entering each iteration (NaN after the last iteration run).
      num_iters: ``[]`` int, iterations run (E-steps evaluated).
      converged: ``[]`` bool, whether the tolerance was met before ``max_iters``.
    """

    log_likelihood: jax.Array
    num_iters: jax.Array
    converged: jax.Array


def gmm_unfitted(num_clusters: int, dim: int, dtype=None) -> GMM:
    """A GMM of the right shapes to carry in a train state before the first fit.

    Uniform weights, zero means, identity covariances, ``n_points = 0``: the
    ``previous`` argument of ``gmm_refit_core`` with ``warm_start=False``.

    Args:
      num_clusters: ``K`` (static).
      dim: ``D``.
      dtype: float dtype (default: JAX's default float).

    Returns:
      ``GMM`` with ``log_weights [K]``, ``means [K, D]``, ``covs``/``chols [K, D, D]``.
    """
    if int(num_clusters) < 1 or int(dim) < 1:
        raise ValueError(f"num_clusters and dim must be >= 1, got {num_clusters}, {dim}")
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    eye = jnp.broadcast_to(jnp.eye(dim, dtype=dtype), (num_clusters, dim, dim))
    return GMM(
        jnp.full((num_clusters,), -math.log(num_clusters), dtype),
        jnp.zeros((num_clusters, dim), dtype),
        eye,
        eye,
        jnp.asarray(0.0, dtype),
    )


# --------------------------------------------------------------------------- densities


def _per_cluster(per_cluster: bool | None) -> bool:
    """Whether the E- / M-step GEMMs run one cluster at a time (default: on the CPU).

    On the CPU one ``[N, D] @ [D, D]`` GEMM per cluster (a ``lax.map`` over ``K``) is
    large enough in ``N`` for XLA to run it on several cores, and its ``[N, D]`` result
    stays in cache: alone, 1.25-1.6x faster than one ``[N, D] @ [D, K D]`` GEMM over
    blocks of points for the E-step and up to 1.35x for the scatter; whole GMM refits
    5-10% (measured at 1 980 and 9 900 points, K = 20, D = 70, on a 2-core x86-64 CPU;
    ``per_cluster=True`` / ``False`` selects either form). On a GPU one GEMM for all
    clusters keeps the device busy instead of a sequential loop.
    """
    if per_cluster is None:
        return jax.default_backend() == "cpu"
    return bool(per_cluster)


def _log_component_densities(means: jax.Array, chols: jax.Array, y: jax.Array,
                             per_cluster: bool | None = None) -> jax.Array:
    """``[N, K]`` ``log N(y_n | mu_k, L_k L_k^T)``; ``means [K,D]``, ``chols [K,D,D]``, ``y [N,D]``.

    ``per_cluster``: the GEMM layout (:func:`_per_cluster`; ``None`` picks by backend).
    Both layouts give the same numbers up to float rounding.
    """
    n, d = y.shape
    k = means.shape[0]
    # z_nk = L_k^{-1} (y_n - mu_k) = W_k y'_n - b_k with the inverse *factors* W_k = L_k^{-1}
    # (one [K, D, D] triangular solve against I; the "precision Cholesky" of scikit-learn's
    # GaussianMixture), y' = y - c and b_k = W_k (mu_k - c): GEMMs instead of N-column
    # triangular solves (XLA runs GEMMs 4-20x faster on the CPU). The shift c (the mean of
    # the cluster means) keeps W y' and b of the size of z, so that float32 loses nothing
    # to cancellation when the data sit far from the origin.
    eye = jnp.broadcast_to(jnp.eye(d, dtype=y.dtype), chols.shape)
    chol_inv = jax.lax.linalg.triangular_solve(chols, eye, left_side=True, lower=True)  # [K, D, D]
    centre = jnp.mean(means, axis=0)
    b = jnp.einsum("kij,kj->ki", chol_inv, means - centre)  # [K, D]
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chols, axis1=-2, axis2=-1)), axis=-1)  # [K]
    const = logdet + d * math.log(2.0 * math.pi)
    yc = y - centre
    if _per_cluster(per_cluster):
        def one(wb):  # W_k [D, D], b_k [D] -> [N] squared Mahalanobis distances
            z = yc @ wb[0].T - wb[1]
            return jnp.sum(z * z, axis=-1)

        maha = jax.lax.map(one, (chol_inv, b)).T  # [N, K]
    else:
        w = chol_inv.reshape(k * d, d).T  # [D, K D]: column k D + i is row i of W_k
        z = (yc @ w).reshape(n, k, d) - b
        maha = jnp.sum(z * z, axis=-1)
    return -0.5 * (maha + const)


def _log_joint(gmm: GMM, y: jax.Array) -> jax.Array:
    """``[N, K]`` ``log pi_k + log N(y_n | k)`` (``-inf`` for unused clusters)."""
    logp = _log_component_densities(gmm.means, gmm.chols, y)
    return jnp.where(gmm.active[None, :], logp + gmm.log_weights[None, :], -jnp.inf)


def _check_gmm_data(gmm: GMM, y, name: str = "data") -> None:
    dims = check_shape("gmm.means", gmm.means, ["K", "D"])
    check_shape("gmm.log_weights", gmm.log_weights, ["K"], dims)
    check_shape("gmm.covs", gmm.covs, ["K", "D", "D"], dims)
    check_shape("gmm.chols", gmm.chols, ["K", "D", "D"], dims)
    check_shape(name, y, [None, "D"], dims)
    check_finite(name, y)


@jax.jit
@full_precision
def _log_likelihood(gmm: GMM, y: jax.Array) -> jax.Array:
    return jax.nn.logsumexp(_log_joint(gmm, y), axis=1)


@jax.jit
@full_precision
def _responsibilities(gmm: GMM, y: jax.Array) -> jax.Array:
    lj = _log_joint(gmm, y)
    return jnp.exp(lj - jax.nn.logsumexp(lj, axis=1, keepdims=True))


def gmm_log_likelihood(gmm: GMM, data: jax.Array) -> jax.Array:
    """Per-point log density ``log p(y_n)`` under the mixture.

    Args:
      gmm: the mixture (``K`` clusters, ``D`` dims).
      data: ``[N, D]`` points.

    Returns:
      ``[N]`` log densities.
    """
    _check_gmm_data(gmm, data)
    return _log_likelihood(gmm, data)


def gmm_responsibilities(gmm: GMM, data: jax.Array) -> jax.Array:
    """Posterior cluster probabilities ``r_nk = p(k | y_n)``, computed in log space.

    Args:
      gmm: the mixture (``K`` clusters, ``D`` dims).
      data: ``[N, D]`` points.

    Returns:
      ``[N, K]`` responsibilities, rows summing to one, zero for unused clusters.
    """
    _check_gmm_data(gmm, data)
    return _responsibilities(gmm, data)


@full_precision
def gmm_mixture_moments(gmm: GMM, data: jax.Array, weights: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Moments of the mixture re-weighted by the mean responsibilities of ``data``.

    The reference's ``GMM.moments(GMM.clusterwts(pts))``: cluster weights
    ``c_k = sum_n w_n r_nk / sum_n w_n`` (uniform ``w`` by default), then
    ``mu = sum_k c_k mu_k`` and ``Sigma = sum_k c_k (Sigma_k + (mu_k - mu)(mu_k - mu)^T)``.
    No boundary checks (it is the inner step of the NIW prior; jit/vmap it freely).

    Args:
      gmm: the mixture.
      data: ``[N, D]`` query points.
      weights: optional ``[N]`` non-negative point weights.

    Returns:
      ``(mu [D], Sigma [D, D])``.
    """
    lj = _log_joint(gmm, data)
    log_r = lj - jax.nn.logsumexp(lj, axis=1, keepdims=True)  # [N, K]
    n = data.shape[0]
    w = jnp.full((n,), 1.0 / n, data.dtype) if weights is None else weights / jnp.sum(weights)
    c = jnp.exp(jax.nn.logsumexp(log_r, b=w[:, None], axis=0))  # [K]
    c = jnp.where(gmm.active, c, 0.0)
    mu = c @ gmm.means
    diff = gmm.means - mu
    sigma = jnp.einsum("k,kde->de", c, gmm.covs + diff[:, :, None] * diff[:, None, :])
    return mu, symmetrise(sigma)


# ------------------------------------------------------------------------------ EM


def _weighted_moments(y: jax.Array, w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Weighted mean ``[D]`` and biased covariance ``[D, D]``; ``w [N] >= 0``."""
    wn = w / jnp.sum(w)
    mean = wn @ y
    diff = y - mean
    cov = (diff * wn[:, None]).T @ diff
    return mean, symmetrise(cov)


def _finalise_covs(covs: jax.Array, cov_floor: float) -> tuple[jax.Array, jax.Array]:
    d = covs.shape[-1]
    chols, covs = robust_cholesky(symmetrise(covs) + cov_floor * jnp.eye(d, dtype=covs.dtype), symmetric=True)
    return covs, chols


def _init(y, w, key, num_clusters: int, num_active, cov_floor: float) -> GMM:
    """Weighted k-means++ seeding + one hard assignment; see the module docstring."""
    n, d = y.shape
    k_all = num_clusters
    mean, cov = _weighted_moments(y, w)
    z = y - mean
    logw = jnp.where(w > 0, jnp.log(jnp.where(w > 0, w, 1.0)), -jnp.inf)
    keys = jax.random.split(key, k_all)
    first = jax.random.categorical(keys[0], logw).astype(jnp.int32)
    centres = jnp.zeros((k_all,), jnp.int32).at[0].set(first)
    d2 = jnp.sum((z - z[first]) ** 2, axis=1)
    eps = float(jnp.finfo(y.dtype).eps)
    tiny = float(jnp.finfo(y.dtype).tiny)

    def body(i, carry):
        centres, d2 = carry
        # D^2 sampling; the eps floor (relative to the spread) keeps duplicates drawable.
        floor = eps * jnp.max(jnp.where(w > 0, d2, 0.0)) + tiny
        idx = jax.random.categorical(keys[i], logw + jnp.log(d2 + floor)).astype(jnp.int32)
        centres = centres.at[i].set(idx)
        d2 = jnp.minimum(d2, jnp.sum((z - z[idx]) ** 2, axis=1))
        return centres, d2

    centres, _ = jax.lax.fori_loop(1, k_all, body, (centres, d2))
    active = jnp.arange(k_all) < num_active
    n_active = jnp.sum(active)
    log_weights = jnp.where(active, -jnp.log(n_active.astype(y.dtype)), -jnp.inf)
    # One hard (nearest-centre) assignment step; each cluster's
    # covariance is its scatter shrunk towards the data covariance with D + 2 pseudo-points.
    dist = jnp.sum((z[:, None, :] - z[centres][None, :, :]) ** 2, axis=-1)  # [N, K]
    dist = jnp.where(active[None, :], dist, jnp.inf)
    onehot = jax.nn.one_hot(jnp.argmin(dist, axis=1), k_all, dtype=y.dtype) * w[:, None]
    n_k = jnp.sum(onehot, axis=0)  # [K], >= the centre's own weight for a used cluster
    means = jnp.where(active[:, None], (onehot.T @ y) / jnp.maximum(n_k, 1e-30)[:, None], mean)
    scatter = _weighted_scatter(y, onehot, means)
    prior_n = d + 2.0
    covs = (scatter + prior_n * cov) / (n_k + prior_n)[:, None, None]
    covs, chols = _finalise_covs(covs, cov_floor)
    return GMM(log_weights, means, covs, chols, jnp.sum(w))


def _weighted_scatter(y: jax.Array, wn: jax.Array, means: jax.Array, per_cluster: bool | None = None) -> jax.Array:
    """``[K, D, D]`` ``sum_n wn_nk (y_n - mu_k)(y_n - mu_k)^T``; ``y [N, D]``, ``wn [N, K] >= 0``, ``means [K, D]``.

    The centred scatter as GEMMs ``a_k' a_k`` with ``a_k = sqrt(wn_k) (y - mu_k)``: one
    cluster at a time on the CPU, batched over clusters elsewhere (``per_cluster``, see
    :func:`_per_cluster`).
    """
    if _per_cluster(per_cluster):
        def one(args):  # wn_k [N], mu_k [D] -> [D, D]
            a = jnp.sqrt(args[0])[:, None] * (y - args[1])
            return a.T @ a

        return jax.lax.map(one, (wn.T, means))
    a = jnp.sqrt(wn.T)[:, :, None] * (y[None, :, :] - means[:, None, :])  # [K, N, D]
    return jnp.swapaxes(a, -1, -2) @ a


def _m_step(y, w, log_r, active, cov_floor: float, reboot_threshold: float) -> GMM:
    """M-step from log responsibilities ``log_r [N, K]`` (``-inf`` for unused)."""
    n_k_log = jax.nn.logsumexp(log_r, b=w[:, None], axis=0)  # [K]
    n_k_log = jnp.where(active, n_k_log, -jnp.inf)
    log_weights = n_k_log - jax.nn.logsumexp(n_k_log)
    log_weights = jnp.where(active, log_weights, -jnp.inf)
    n_active = jnp.sum(active).astype(y.dtype)
    reboot = (~active) | (jnp.exp(log_weights) < reboot_threshold / n_active)
    # Normalised per-cluster point weights (computed in log space, then exponentiated).
    wn = jnp.exp(log_r - n_k_log[None, :]) * w[:, None]  # [N, K]
    uniform = (w / jnp.sum(w))[:, None]
    wn = jnp.where(reboot[None, :], uniform, wn)
    means = wn.T @ y  # [K, D]
    covs = _weighted_scatter(y, wn, means)
    covs, chols = _finalise_covs(covs, cov_floor)
    return GMM(log_weights, means, covs, chols, jnp.sum(w))


def _em(y, w, gmm0: GMM, max_iters: int, tol: float, cov_floor: float, reboot_threshold: float):
    """EM from ``gmm0`` on centred points ``y [N, D]`` with weights ``w [N]`` (jit-able)."""
    active = gmm0.active
    dtype = y.dtype

    def cond(state):
        i, _, _, _, done = state
        return (i < max_iters) & (~done)

    def body(state):
        i, g, prev_ll, trace, _ = state
        lj = _log_joint(g, y)
        lse = jax.nn.logsumexp(lj, axis=1)
        ll = jnp.sum(jnp.where(w > 0, w * lse, 0.0))
        trace = trace.at[i].set(ll)
        done = jnp.abs(ll - prev_ll) <= tol * jnp.abs(ll)
        g_new = _m_step(y, w, lj - lse[:, None], active, cov_floor, reboot_threshold)
        g = jax.tree.map(lambda a, b: jnp.where(done, a, b), g, g_new)
        return i + 1, g, ll, trace, done

    init = (
        jnp.asarray(0, jnp.int32),
        gmm0,
        jnp.asarray(-jnp.inf, dtype),
        jnp.full((max_iters,), jnp.nan, dtype),
        jnp.asarray(False),
    )
    n_iter, gmm, _, trace, done = jax.lax.while_loop(cond, body, init)
    return gmm, GMMFitInfo(trace, n_iter, done)


def _shift(gmm: GMM, c: jax.Array) -> GMM:
    return gmm._replace(means=gmm.means + c)


def _centred(data, weights):
    """``(w [N], centre [D], y [N, D])``: weights (>= 0), weighted mean, centred points."""
    w = jnp.ones(data.shape[:1], data.dtype) if weights is None else jnp.asarray(weights, data.dtype)
    w = jnp.where(w > 0, w, 0.0)
    centre, _ = _weighted_moments(jnp.where(w[:, None] > 0, data, 0.0), w)
    # Masked rows are replaced by the centre: finite whatever the buffer holds there.
    y = jnp.where(w[:, None] > 0, data - centre, 0.0)
    return w, centre, y


@full_precision
def gmm_refit_core(
    data: jax.Array,
    previous: GMM,
    warm_start: jax.Array,
    key: jax.Array,
    weights: jax.Array | None = None,
    num_active: int | jax.Array | None = None,
    *,
    max_iters: int = 100,
    tol: float = 1e-5,
    cov_floor: float = 1e-6,
    reboot_threshold: float = 1e-4,
) -> tuple[GMM, GMMFitInfo]:
    """Refit with a traced choice of warm start or fresh seeding, in one EM loop (jit-able).

    The step a training loop runs each iteration: EM starts from ``previous`` when
    ``warm_start`` (a bool array) is true, else from a fresh k-means++ seeding with
    ``key``; either way with ``K = previous.means.shape[0]`` clusters of which
    ``num_active`` (default all) are used. Only one EM ``while_loop`` is compiled.

    Args:
      data: ``[N, D]`` points; weights: optional ``[N]`` (mask); others as ``gmm_fit``.

    Returns:
      ``(gmm, info)`` as ``gmm_fit``.
    """
    k = previous.means.shape[0]
    na = k if num_active is None else num_active
    w, centre, y = _centred(data, weights)
    fresh = _init(y, w, key, k, na, cov_floor)
    act = jnp.arange(k) < na
    warm = _shift(previous, -centre)
    warm = warm._replace(log_weights=jnp.where(act, warm.log_weights, -jnp.inf))
    gmm0 = jax.tree.map(lambda a, b: jnp.where(warm_start, a, b), warm, fresh)
    gmm, info = _em(y, w, gmm0, max_iters, tol, cov_floor, reboot_threshold)
    return _shift(gmm, centre)._replace(n_points=jnp.sum(w)), info


@full_precision
def gmm_fit_core(
    data: jax.Array,
    init: GMM | int,
    key: jax.Array | None = None,
    weights: jax.Array | None = None,
    num_active: int | jax.Array | None = None,
    *,
    max_iters: int = 100,
    tol: float = 1e-5,
    cov_floor: float = 1e-6,
    reboot_threshold: float = 1e-4,
) -> tuple[GMM, GMMFitInfo]:
    """``gmm_fit`` without boundary checks: for use inside a caller's ``jit``.

    Same arguments and results as ``gmm_fit``; ``init`` (when an int) and the keyword
    hyperparameters must be static.
    """
    w, centre, y = _centred(data, weights)
    if isinstance(init, (int, np.integer)):
        if key is None:
            raise ValueError("gmm_fit: a fresh fit (init = number of clusters) needs a PRNG key")
        na = init if num_active is None else num_active
        gmm0 = _init(y, w, key, int(init), na, cov_floor)
    else:
        gmm0 = _shift(init, -centre)
        if num_active is not None:
            act = jnp.arange(init.means.shape[0]) < num_active
            gmm0 = gmm0._replace(log_weights=jnp.where(act, gmm0.log_weights, -jnp.inf))
    gmm, info = _em(y, w, gmm0, max_iters, tol, cov_floor, reboot_threshold)
    return _shift(gmm, centre)._replace(n_points=jnp.sum(w)), info


_gmm_fit_jit = jax.jit(
    gmm_fit_core,
    static_argnames=("init", "max_iters", "tol", "cov_floor", "reboot_threshold"),
)
_gmm_warm_jit = jax.jit(
    gmm_fit_core,
    static_argnames=("max_iters", "tol", "cov_floor", "reboot_threshold"),
)


def gmm_fit(
    data: jax.Array,
    init: GMM | int,
    key: jax.Array | None = None,
    *,
    weights: jax.Array | None = None,
    num_active: int | jax.Array | None = None,
    max_iters: int = 100,
    tol: float = 1e-5,
    cov_floor: float = 1e-6,
    reboot_threshold: float = 1e-4,
) -> tuple[GMM, GMMFitInfo]:
    """Fit a Gaussian mixture by EM (see the module docstring for the algorithm).

    Args:
      data: ``[N, D]`` points (rows with zero weight may hold anything finite).
      init: number of clusters ``K`` (static) for a fresh k-means++-seeded fit, or a
        ``GMM`` to warm-start from (its unused clusters stay unused).
      key: PRNG key, needed for a fresh fit.
      weights: optional ``[N]`` non-negative point weights (a 0/1 validity mask for a
        fixed-size buffer); default all ones.
      num_active: optional number of clusters to use (``<= K``, may be traced): clusters
        ``k >= num_active`` get ``log_weights = -inf``. Default: all of a fresh fit, or the
        used ones of ``init``.
      max_iters: EM iterations at most (static).
      tol: relative log-likelihood tolerance; 0 runs all ``max_iters``.
      cov_floor: added to every covariance's diagonal (the reference's 1e-6).
      reboot_threshold: a cluster with weight below ``reboot_threshold / K_used`` is
        refitted to all points (the reference's 1e-4).

    Returns:
      ``(gmm, info)``: the fitted ``GMM`` and its ``GMMFitInfo``.

    Raises:
      ValueError: non-finite data, wrong shapes, fewer than two points of positive
        weight, or a bad ``init`` / ``weights``.
    """
    check_shape("data", data, [None, "D"])
    check_finite("data", data)
    n, d = np.shape(data)
    if weights is not None:
        check_shape("weights", weights, [n])
        check_finite("weights", weights)
        if not isinstance(weights, jax.core.Tracer):
            wv = np.asarray(weights)
            if (wv < 0).any():
                raise ValueError("weights: must be non-negative")
            if int((wv > 0).sum()) < 2:
                raise ValueError(f"weights: need at least 2 points of positive weight, got {int((wv > 0).sum())}")
    elif n < 2:
        raise ValueError(f"data: need at least 2 points, got N={n}")
    if isinstance(init, (int, np.integer)):
        if init < 1:
            raise ValueError(f"init: number of clusters must be >= 1, got {init}")
        if key is None:
            raise ValueError("gmm_fit: a fresh fit (init = number of clusters) needs a PRNG key")
        return _gmm_fit_jit(
            jnp.asarray(data), int(init), key, weights, num_active,
            max_iters=max_iters, tol=tol, cov_floor=cov_floor, reboot_threshold=reboot_threshold,
        )
    if not isinstance(init, GMM):
        raise ValueError(f"init: expected a number of clusters or a GMM, got {type(init).__name__}")
    dims = check_shape("init.means", init.means, ["K", d])
    check_shape("init.covs", init.covs, ["K", d, d], dims)
    check_shape("init.chols", init.chols, ["K", d, d], dims)
    check_shape("init.log_weights", init.log_weights, ["K"], dims)
    return _gmm_warm_jit(
        jnp.asarray(data), init, key, weights, num_active,
        max_iters=max_iters, tol=tol, cov_floor=cov_floor, reboot_threshold=reboot_threshold,
    )


__all__ = [
    "GMM",
    "GMMFitInfo",
    "gmm_fit",
    "gmm_fit_core",
    "gmm_log_likelihood",
    "gmm_mixture_moments",
    "gmm_unfitted",
    "gmm_refit_core",
    "gmm_responsibilities",
]
