r"""Time-varying linear-Gaussian dynamics fitted from few rollouts, with a GMM prior.

The model: per step ``t``,
``p(x_{t+1} | x_t, u_t) = N(Fm_t [x_t; u_t] + fv_t, W_t)``, fitted from ``N`` rollouts
``x [N, T, dX]``, ``u [N, T, dU]``. With ``N = 4`` and ``dX + dU = 38`` plain regression
is singular, so each step's joint Gaussian over ``Y = [x_t, u_t, x_{t+1}]`` is the MAP
estimate under a normal-inverse-Wishart (NIW) prior ``(mu0, Phi, m, n0)``:

.. math::

    \hat m = \frac1N \sum_i Y_i,\quad
    E = \frac1N \sum_i (Y_i - \hat m)(Y_i - \hat m)^T,\\
    \Sigma = \frac{N E + \Phi + \frac{N m}{N + m} (\hat m - \mu_0)(\hat m - \mu_0)^T}{N + n_0}
             + \mathrm{ridge}\ \text{on the input block},\\
    F = \Sigma_{oi} \Sigma_{ii}^{-1},\quad f = \hat m_o - F \hat m_i,\quad
    W = \Sigma_{oo} - F \Sigma_{ii} F^T.

The generic step is ``conditional_gaussian_fit`` (inputs ``[N, T, dIn]``, outputs
``[N, T, dOut]``): ``fit_dynamics`` calls it on ``([x_t, u_t], x_{t+1})`` and the MDGPS
policy linearisation on ``(x_t, pi(o_t))``. ``F`` and ``W`` come from one Cholesky
factor ``L`` of the joint ``Sigma``: ``F = L_oi L_ii^{-1}`` (a triangular solve) and
``W = L_oo L_oo^T`` (the Schur complement, PSD by construction, with no cancellation
in float32), vectorised over ``T`` with ``vmap``.

The prior (Levine, Finn et al., JMLR 2016, appendix A.3; ``dynamics_prior_gmm.py``
of the reference): a Gaussian mixture over all ``(x_t, u_t, x_{t+1})`` tuples of the
last ``M`` rollouts (a ``TransitionBuffer``), re-fitted each iteration by warm-started
EM (``vicjax.gmm``). At step ``t`` the mixture is re-weighted by the mean
responsibilities of that step's ``N`` samples; ``mu0`` and ``Phi`` are its moments,
``m = strength``, ``n0 = strength * (N_gmm - 2 - D) / N_gmm`` and ``Phi *= m``, where
``N_gmm`` is the number of tuples the mixture was fitted on and ``D = 2 dX + dU``. The
mixture has ``K = max(2, min(max_clusters, floor(M (T-1) / min_samples_per_cluster)))``
clusters (:func:`num_clusters_for`), EM runs up to ``max_iters`` iterations with a
covariance floor ``cov_floor * I``.

Defaults (the reference's): a buffer of ``M = 20`` rollouts, ``max_clusters = 20``,
``min_samples_per_cluster = 40``, ``strength = 1``, ``max_iters = 100``,
``tol = 1e-5`` (relative log-likelihood change), ``cov_floor = 1e-6``,
``ridge = 1e-6``, ``initial_state_var = 1e-6``.

Everything after the boundary checks is pure and jit-compatible, so a train step can
do ``buffer_add -> update_prior -> fit_dynamics`` inside one ``jax.jit``. The public
functions check their arguments (shapes always, finiteness outside ``jit``) and call a
jitted ``*_core`` twin; inside your own ``jit`` call the ``*_core`` functions directly::

    buf = buffer_init(20, T, dX, dU)                  # last 20 rollouts
    prior = dynamics_prior_init(buf)                  # K = 20 clusters (static)

    @jax.jit
    def dynamics_step(buf, prior, x, u, key):         # x [N, T, dX], u [N, T, dU]
        buf = buffer_add_core(buf, x, u)
        prior = update_prior_core(prior, buf, key)    # warm-started EM
        return buf, prior, fit_dynamics_core(x, u, prior)

The MDGPS policy linearisation (the reference's ``PolicyPriorGMM.fit``) reuses the
pieces on ``[x_t, pi(o_t)]`` with its own GMM::

    pts = jnp.concatenate([x, pol_mu], -1)            # [N, T, dX + dU]
    prev_gmm = gmm_unfitted(K, dX + dU)          # or last iteration's fit (warm=True)
    gmm, _ = gmm_refit_core(pts.reshape(-1, dX + dU), prev_gmm, warm, key)
    niw = niw_prior_from_gmm(gmm, pts, strength)
    fit = conditional_gaussian_core(x, pol_mu, niw, jnp.zeros(T).at[0].set(1e-8))
    # pol_K = fit.F, pol_k = fit.f, pol_S = fit.cov + mean_n(pol_sig)

Differences from the reference, all deliberate:
  - Initial state: ``x0_mean`` is the sample mean; ``x0_cov`` is the NIW posterior of
    the same form as the per-step fit, ``(N V + Phi0 + N m0/(N + m0) d d^T)/(N + n0)``
    with ``V = diag(max(var(x_0), initial_state_var))`` and the reference's
    ``initial_state()`` prior (buffer mean / diagonal variance of ``x_0``,
    ``m0 = n0 = dX * strength``). The reference adds ``Phi0`` to ``V`` undivided
    (an operator-precedence slip that inflates ``x0_cov`` by about ``dX`` times the
    buffer variance).
  - ``N_gmm`` is the number of valid tuples in the buffer at the latest refit (the
    reference keeps the count of its first fit), and ``n0`` is clamped at 0 (it is only
    negative with fewer than ``D + 2`` tuples).
  - ``ridge`` is added to the diagonal of the ``[x, u]`` block. The reference's
    ``sig_reg[it, it] = 1e-6`` (NumPy slice assignment) sets every entry of that block,
    a rank-one term that does not regularise; it changes ``Fm`` by ~1e-2 relative
    where the prior is nearly singular (``benchmarks/bench_dynamics.py`` measures it).
  - The buffer keeps the last ``M`` rollouts (the reference keeps ``max_samples - 1``).
  - The last step (no successor state) repeats step ``T - 2``'s fit instead of zeros,
    so every ``W_t`` is PD; the backward pass does not use it.
  - Should a step's Cholesky fail (float32, rank-deficient data), that step is
    refactored with a per-coordinate relative jitter ``4 D eps diag(Sigma)``, then if
    need be after an eigenvalue floor (a Gershgorin shift; no eigendecomposition, so it
    stays cheap under ``vmap``): the fit never returns NaN from finite data.

References:
  S. Levine, C. Finn, T. Darrell, P. Abbeel, "End-to-End Training of Deep Visuomotor
  Policies", JMLR 17, 2016, appendix A.3 (the GMM prior).
  S. Levine, P. Abbeel, "Learning Neural Network Policies with Guided Policy Search
  under Unknown Dynamics", NIPS 2014 (the per-step linear-Gaussian fit).
  K. P. Murphy, "Conjugate Bayesian analysis of the Gaussian distribution", 2007
  (the normal-inverse-Wishart posterior).

Example:
  >>> import jax, jax.numpy as jnp
  >>> from vicjax import dynamics
  >>> N, T, dX, dU = 4, 10, 3, 2
  >>> kx, ku = jax.random.split(jax.random.key(0))
  >>> x = jax.random.normal(kx, (N, T, dX))
  >>> u = jax.random.normal(ku, (N, T, dU))
  >>> buf = dynamics.buffer_add(dynamics.buffer_init(20, T, dX, dU), x, u)
  >>> prior = dynamics.update_prior(dynamics.dynamics_prior_init(buf), buf, jax.random.key(1))
  >>> fit = dynamics.fit_dynamics(x, u, prior)
  >>> fit.Fm.shape, fit.cov.shape
  ((10, 3, 5), (10, 3, 3))
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vicjax._checks import check_finite, check_shape
from vicjax._linalg import full_precision, robust_cholesky, sample_mean, symmetrise
from vicjax.gmm import GMM, _log_joint, gmm_unfitted, gmm_refit_core
from vicjax.types import LinearGaussianDynamics

# ------------------------------------------------------------------ NIW regression


class NIWPrior(NamedTuple):
    """Per-step normal-inverse-Wishart prior over a joint vector of size ``D = dIn + dOut``.

    ``Phi`` is already multiplied by ``m`` (as the reference's ``eval`` returns it).
    ``m = n0 = 0`` and ``Phi = 0`` is no prior at all.

    Attributes:
      mu0: ``[T, D]`` prior means.
      Phi: ``[T, D, D]`` prior scatter matrices.
      m: ``[T]`` prior strength on the mean.
      n0: ``[T]`` prior degrees of freedom on the covariance.
    """

    mu0: jax.Array
    Phi: jax.Array
    m: jax.Array
    n0: jax.Array


class ConditionalGaussian(NamedTuple):
    """Per-step linear-Gaussian conditional ``p(out | in) = N(F in + f, cov)``.

    Attributes:
      F: ``[T, dOut, dIn]`` gains.
      f: ``[T, dOut]`` offsets.
      cov: ``[T, dOut, dOut]`` conditional covariance (symmetric PD).
      chol: ``[T, dOut, dOut]`` its lower Cholesky factor.
    """

    F: jax.Array
    f: jax.Array
    cov: jax.Array
    chol: jax.Array


def _joint_stats(y: jax.Array, weights: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Sample mean ``[T, D]`` and biased covariance ``[T, D, D]`` of ``y [N, T, D]``
    (``weights [N]``: per-sample weights, 0 leaves a sample out; ``sample_mean``)."""
    if weights is None:
        n = y.shape[0]
        mean = jnp.mean(y, axis=0)
        diff = y - mean
        emp = jnp.einsum("ntd,nte->tde", diff, diff) / n
        return mean, symmetrise(emp)
    w = weights.astype(y.dtype)
    mean = sample_mean(y, w)
    diff = jnp.where(w[:, None, None] > 0, y - mean, 0.0)
    emp = jnp.einsum("n,ntd,nte->tde", w, diff, diff) / jnp.sum(w)  # no [N, T, D, D] temporary
    return mean, symmetrise(emp)


@full_precision
def conditional_gaussian_core(
    inputs: jax.Array,
    outputs: jax.Array,
    prior: NIWPrior | None = None,
    ridge: float | jax.Array = 1e-6,
    weights: jax.Array | None = None,
) -> ConditionalGaussian:
    """``conditional_gaussian_fit`` without boundary checks (for use inside ``jit``).

    ``weights``: optional ``[N]`` non-negative sample weights (``N`` in the formulas becomes
    their sum; a sample of weight 0 is left out, whatever it holds, so 0/1 weights give the
    fit of the kept samples alone)."""
    n, t, d_in = inputs.shape
    d_out = outputs.shape[-1]
    y = jnp.concatenate([inputs, outputs], axis=-1)
    mean, emp = _joint_stats(y, weights)
    if weights is not None:
        n = jnp.sum(weights.astype(y.dtype))
    if prior is None:
        sigma = emp
    else:
        dm = mean - prior.mu0
        m = prior.m[:, None, None]
        n0 = prior.n0[:, None, None]
        sigma = (n * emp + prior.Phi + (n * m / (n + m)) * dm[:, :, None] * dm[:, None, :]) / (n + n0)
        sigma = symmetrise(sigma)
    ridge = jnp.broadcast_to(jnp.asarray(ridge, sigma.dtype), (t,))
    sel = jnp.concatenate([jnp.ones(d_in, sigma.dtype), jnp.zeros(d_out, sigma.dtype)])
    sigma = sigma + ridge[:, None, None] * jnp.diag(sel)
    chol, _ = robust_cholesky(sigma, symmetric=True)  # symmetrised above; the ridge keeps it so
    l_ii = chol[:, :d_in, :d_in]
    l_oi = chol[:, d_in:, :d_in]
    l_oo = chol[:, d_in:, d_in:]
    # F^T = L_ii^{-T} L_oi^T, i.e. F = L_oi L_ii^{-1} = Sigma_oi Sigma_ii^{-1}.
    f_t = jax.lax.linalg.triangular_solve(l_ii, jnp.swapaxes(l_oi, -1, -2), left_side=True, lower=True, transpose_a=True)
    gain = jnp.swapaxes(f_t, -1, -2)
    offset = mean[:, d_in:] - jnp.einsum("toi,ti->to", gain, mean[:, :d_in])
    cov = symmetrise(l_oo @ jnp.swapaxes(l_oo, -1, -2))
    return ConditionalGaussian(gain, offset, cov, l_oo)


_conditional_gaussian_jit = jax.jit(conditional_gaussian_core)


def _check_prior(prior: NIWPrior, t: int, d: int, name: str = "prior") -> None:
    if not isinstance(prior, NIWPrior):
        raise ValueError(f"{name}: expected an NIWPrior, got {type(prior).__name__}")
    check_shape(f"{name}.mu0", prior.mu0, [t, d])
    check_shape(f"{name}.Phi", prior.Phi, [t, d, d])
    check_shape(f"{name}.m", prior.m, [t])
    check_shape(f"{name}.n0", prior.n0, [t])
    for field in NIWPrior._fields:
        check_finite(f"{name}.{field}", getattr(prior, field))


def _check_samples(n_min: int = 2, **arrays) -> dict[str, int]:
    """Check ``[N, T, *]`` sample arrays share ``N`` and ``T``, are finite and ``N >= n_min``."""
    dims: dict[str, int] = {}
    for name, a in arrays.items():
        check_shape(name, a, ["N", "T", None], dims)
    for name, a in arrays.items():
        check_finite(name, a)
    if dims["N"] < n_min:
        raise ValueError(
            f"{', '.join(arrays)}: need at least {n_min} samples (rollouts) to fit a Gaussian, got N={dims['N']}"
        )
    return dims


def conditional_gaussian_fit(
    inputs: jax.Array,
    outputs: jax.Array,
    prior: NIWPrior | None = None,
    ridge: float | jax.Array = 1e-6,
) -> ConditionalGaussian:
    """Per-step MAP fit of ``p(out_t | in_t)`` under an optional NIW prior (vectorised over T).

    The formulas are in the module docstring (the reference's ``gauss_fit_joint_prior``
    with sample weights ``1/N``). ``prior=None`` is ridge-regularised regression on the
    empirical joint covariance.

    Args:
      inputs: ``[N, T, dIn]`` regressors (``[x_t, u_t]`` for the dynamics, ``x_t`` for a
        policy linearisation).
      outputs: ``[N, T, dOut]`` regressands (``x_{t+1}``, or the policy's mean action).
      prior: optional ``NIWPrior`` over ``[in; out]`` (``mu0 [T, dIn+dOut]``, ...).
      ridge: scalar or ``[T]``, added to the input block's diagonal of ``Sigma`` (the
        reference: 1e-6 for dynamics; 1e-8 at ``t = 0`` only for the policy).

    Returns:
      ``ConditionalGaussian`` with ``F [T, dOut, dIn]``, ``f [T, dOut]``,
      ``cov [T, dOut, dOut]`` (PD), ``chol [T, dOut, dOut]``.

    Raises:
      ValueError: mismatched shapes, non-finite values, or ``N < 2``.
    """
    dims = _check_samples(inputs=inputs, outputs=outputs)
    d = inputs.shape[-1] + outputs.shape[-1]
    if prior is not None:
        _check_prior(prior, dims["T"], d)
    if np.ndim(ridge) not in (0, 1) or (np.ndim(ridge) == 1 and np.shape(ridge)[0] != dims["T"]):
        raise ValueError(f"ridge: expected a scalar or shape [{dims['T']}], got shape {list(np.shape(ridge))}")
    check_finite("ridge", ridge)
    return _conditional_gaussian_jit(jnp.asarray(inputs), jnp.asarray(outputs), prior, ridge)


# ------------------------------------------------------------------ transition buffer


class TransitionBuffer(NamedTuple):
    """Fixed-size ring buffer of the last ``M`` rollouts, a pytree usable inside ``jit``.

    Rows ``0 .. count-1`` are valid (the buffer fills from row 0 and only wraps once full).

    Attributes:
      x: ``[M, T, dX]`` states.
      u: ``[M, T, dU]`` actions.
      count: ``[]`` int32, number of valid rows (``<= M``).
      index: ``[]`` int32, the row the next rollout is written to.
    """

    x: jax.Array
    u: jax.Array
    count: jax.Array
    index: jax.Array

    @property
    def mask(self) -> jax.Array:
        """``[M]`` bool, which rows hold a rollout."""
        return jnp.arange(self.x.shape[0]) < self.count


def buffer_init(capacity: int, T: int, dX: int, dU: int, dtype=None) -> TransitionBuffer:
    """An empty buffer for ``capacity`` rollouts of ``T`` steps (the reference keeps ~20).

    Args:
      capacity: ``M``, rollouts kept (static).
      T, dX, dU: horizon, state and action sizes.
      dtype: float dtype (default: JAX's default float).

    Returns:
      ``TransitionBuffer`` with zero arrays ``x [M, T, dX]``, ``u [M, T, dU]``.
    """
    for name, v in (("capacity", capacity), ("T", T), ("dX", dX), ("dU", dU)):
        if int(v) < 1:
            raise ValueError(f"{name}: must be >= 1, got {v}")
    if T < 2:
        raise ValueError(f"T: need at least 2 steps for a transition, got {T}")
    dtype = jnp.zeros(()).dtype if dtype is None else dtype
    return TransitionBuffer(
        jnp.zeros((capacity, T, dX), dtype),
        jnp.zeros((capacity, T, dU), dtype),
        jnp.asarray(0, jnp.int32),
        jnp.asarray(0, jnp.int32),
    )


def buffer_add_core(buffer: TransitionBuffer, x: jax.Array, u: jax.Array, keep: jax.Array | None = None) -> TransitionBuffer:
    """``buffer_add`` without boundary checks (for use inside ``jit``).

    ``keep``: optional ``[N]`` bool: only those rollouts are written (in order, as if the
    others were absent: the ring advances by their number)."""
    m = buffer.x.shape[0]
    if x.shape[0] > m:  # static: only the newest M fit
        x, u = x[-m:], u[-m:]
        keep = None if keep is None else keep[-m:]
    n = x.shape[0]
    if keep is None:
        rows = (buffer.index + jnp.arange(n)) % m
        added = n
    else:
        k = keep.astype(jnp.int32)
        added = jnp.sum(k)
        rows = jnp.where(keep, (buffer.index + jnp.cumsum(k) - 1) % m, m)  # row m: dropped
    return TransitionBuffer(
        buffer.x.at[rows].set(x.astype(buffer.x.dtype), mode="drop"),
        buffer.u.at[rows].set(u.astype(buffer.u.dtype), mode="drop"),
        jnp.minimum(buffer.count + added, m).astype(jnp.int32),
        ((buffer.index + added) % m).astype(jnp.int32),
    )


_buffer_add_jit = jax.jit(buffer_add_core)


def buffer_add(buffer: TransitionBuffer, x: jax.Array, u: jax.Array) -> TransitionBuffer:
    """Append a batch of ``N`` rollouts, overwriting the oldest once full.

    Args:
      buffer: the buffer (``[M, T, .]``).
      x: ``[N, T, dX]`` states.
      u: ``[N, T, dU]`` actions. If ``N > M`` only the last ``M`` are kept.

    Returns:
      The updated buffer.

    Raises:
      ValueError: shapes that do not match the buffer, or non-finite values.
    """
    _, t, dx = buffer.x.shape
    du = buffer.u.shape[-1]
    dims = check_shape("x", x, ["N", t, dx])
    check_shape("u", u, ["N", t, du], dims)
    check_finite("x", x)
    check_finite("u", u)
    return _buffer_add_jit(buffer, jnp.asarray(x), jnp.asarray(u))


def buffer_transitions(buffer: TransitionBuffer) -> tuple[jax.Array, jax.Array]:
    """All ``(x_t, u_t, x_{t+1})`` tuples of the buffer, with a validity mask.

    Returns:
      ``(points [M * (T-1), 2 dX + dU], weights [M * (T-1)])``: rows ordered by rollout
      then step; ``weights`` is 1.0 for tuples of valid rollouts and 0.0 otherwise.
    """
    m, t, dx = buffer.x.shape
    pts = jnp.concatenate([buffer.x[:, :-1], buffer.u[:, :-1], buffer.x[:, 1:]], axis=-1)
    w = jnp.broadcast_to(buffer.mask[:, None], (m, t - 1)).astype(buffer.x.dtype)
    return pts.reshape(m * (t - 1), -1), w.reshape(-1)


# ------------------------------------------------------------------ the GMM prior


class DynamicsPrior(NamedTuple):
    """State of the GMM dynamics prior (a pytree; lives in the train state).

    Attributes:
      gmm: ``GMM`` over ``D = 2 dX + dU`` tuples ``[x_t, u_t, x_{t+1}]`` with a static
        ``K`` clusters (unused ones have ``log_weights = -inf``).
      x0_mean: ``[dX]`` buffer mean of the initial states.
      x0_var: ``[dX]`` buffer variance of the initial states.
      strength: ``[]`` prior strength multiplier (the reference's 1.0).
      fitted: ``[]`` bool; an unfitted prior is no prior (``m = n0 = 0``).
      em_iters: ``[]`` int32, EM iterations of the latest refit (diagnostic).
      log_likelihood: ``[]`` mean per-tuple log-likelihood at the latest refit (NaN before
        the first).
    """

    gmm: GMM
    x0_mean: jax.Array
    x0_var: jax.Array
    strength: jax.Array
    fitted: jax.Array
    em_iters: jax.Array
    log_likelihood: jax.Array


def num_clusters_for(capacity: int, T: int, max_clusters: int = 20, min_samples_per_cluster: int = 40) -> int:
    """The reference's cluster count ``max(2, min(max_clusters, floor(M (T-1) / min_samples)))``.

    With ``M`` the buffer capacity this is the static ``K`` (array size); during the first
    iterations ``update_prior`` uses fewer clusters by the same rule with the number of
    rollouts actually held. Defaults are the reference examples' (20 and 40; the
    library defaults are 50 and 20).
    """
    return int(max(2, min(max_clusters, (capacity * (T - 1)) // min_samples_per_cluster)))


def dynamics_prior_init(
    buffer: TransitionBuffer,
    *,
    max_clusters: int = 20,
    min_samples_per_cluster: int = 40,
    strength: float = 1.0,
) -> DynamicsPrior:
    """An unfitted prior sized for ``buffer`` (``K = num_clusters_for(M, T, ...)``).

    Args:
      buffer: the transition buffer the prior will be fitted on (gives ``M, T, dX, dU``).
      max_clusters, min_samples_per_cluster: the reference's cluster-count rule.
      strength: prior strength (multiplies ``m`` and ``n0``).

    Returns:
      ``DynamicsPrior`` with ``fitted = False``.
    """
    m, t, dx = buffer.x.shape
    du = buffer.u.shape[-1]
    d = 2 * dx + du
    k = num_clusters_for(m, t, max_clusters, min_samples_per_cluster)
    dtype = buffer.x.dtype
    return DynamicsPrior(
        gmm_unfitted(k, d, dtype),
        jnp.zeros((dx,), dtype),
        jnp.ones((dx,), dtype),
        jnp.asarray(strength, dtype),
        jnp.asarray(False),
        jnp.asarray(0, jnp.int32),
        jnp.asarray(jnp.nan, dtype),
    )


@full_precision
def update_prior_core(
    prior: DynamicsPrior,
    buffer: TransitionBuffer,
    key: jax.Array,
    *,
    min_samples_per_cluster: int = 40,
    max_iters: int = 100,
    tol: float = 1e-5,
    cov_floor: float = 1e-6,
) -> DynamicsPrior:
    """``update_prior`` without boundary checks (for use inside ``jit``)."""
    m, t, _ = buffer.x.shape
    k = prior.gmm.means.shape[0]
    pts, w = buffer_transitions(buffer)
    n_active = jnp.clip((buffer.count * (t - 1)) // min_samples_per_cluster, 2, k).astype(jnp.int32)
    fresh_key, _ = jax.random.split(key)
    # Warm start (the reference's default) while the cluster count is unchanged; a
    # fresh k-means++ fit otherwise (the reference re-initialises when K changes).
    warm = prior.fitted & (jnp.sum(prior.gmm.active) == n_active)
    gmm, info = gmm_refit_core(
        pts, prior.gmm, warm, fresh_key, w, n_active, max_iters=max_iters, tol=tol, cov_floor=cov_floor
    )
    x0 = buffer.x[:, 0]
    mask = buffer.mask.astype(x0.dtype)
    cnt = jnp.maximum(jnp.sum(mask), 1.0)
    x0_mean = (mask @ x0) / cnt
    x0_var = (mask @ (x0 - x0_mean) ** 2) / cnt
    ll = info.log_likelihood[jnp.maximum(info.num_iters - 1, 0)] / jnp.maximum(jnp.sum(w), 1.0)
    new = DynamicsPrior(gmm, x0_mean, x0_var, prior.strength, jnp.asarray(True), info.num_iters, ll)
    # An empty buffer (possible only inside jit; update_prior raises) leaves the prior as it was.
    return jax.tree.map(lambda a, b: jnp.where(buffer.count > 0, a, b), new, prior)


_update_prior_jit = jax.jit(
    update_prior_core, static_argnames=("min_samples_per_cluster", "max_iters", "tol", "cov_floor")
)


def update_prior(
    prior: DynamicsPrior,
    buffer: TransitionBuffer,
    key: jax.Array,
    *,
    min_samples_per_cluster: int = 40,
    max_iters: int = 100,
    tol: float = 1e-5,
    cov_floor: float = 1e-6,
) -> DynamicsPrior:
    """Refit the prior's GMM on all valid tuples of ``buffer`` (call after ``buffer_add``).

    Uses ``K_used = clip(floor(count (T-1) / min_samples_per_cluster), 2, K)`` clusters;
    warm-starts EM from ``prior.gmm`` when ``K_used`` is unchanged, else seeds afresh
    with ``key``. Also records the buffer's initial-state mean and variance.

    Args:
      prior: current ``DynamicsPrior`` (from ``dynamics_prior_init`` or a previous call).
      buffer: ``TransitionBuffer`` with at least one rollout.
      key: PRNG key (used only for a fresh seeding).
      min_samples_per_cluster, max_iters, tol, cov_floor: static EM settings
        (the reference's defaults: 40, 100, 1e-5, 1e-6).

    Returns:
      The refitted ``DynamicsPrior`` (``fitted = True``).

    Raises:
      ValueError: a prior not sized for this buffer, or an empty buffer.
    """
    m, t, dx = buffer.x.shape
    d = 2 * dx + buffer.u.shape[-1]
    if int(min_samples_per_cluster) < 1 or int(max_iters) < 1:
        raise ValueError(
            f"min_samples_per_cluster and max_iters must be >= 1, got {min_samples_per_cluster}, {max_iters}"
        )
    check_shape("prior.gmm.means", prior.gmm.means, [None, d])
    check_shape("prior.x0_mean", prior.x0_mean, [dx])
    if not isinstance(buffer.count, jax.core.Tracer) and int(buffer.count) < 1:
        raise ValueError("buffer: is empty; add rollouts with buffer_add before update_prior")
    check_finite("buffer.x", buffer.x)
    check_finite("buffer.u", buffer.u)
    return _update_prior_jit(
        prior, buffer, key,
        min_samples_per_cluster=min_samples_per_cluster, max_iters=max_iters, tol=tol, cov_floor=cov_floor,
    )


@full_precision
def niw_prior_from_gmm(gmm: GMM, points: jax.Array, strength: float | jax.Array = 1.0,
                       weights: jax.Array | None = None) -> NIWPrior:
    """The reference's per-step NIW prior from a GMM, evaluated at each step's samples.

    For each ``t``: cluster weights are the mean responsibilities of ``points[:, t]``;
    ``mu0`` and ``Phi`` are the re-weighted mixture's mean and covariance (as
    ``vicjax.gmm.gmm_mixture_moments``, batched over all steps); ``m = strength``,
    ``n0 = strength * max(0, (N_gmm - 2 - D) / N_gmm)`` with ``N_gmm = gmm.n_points``;
    ``Phi *= m``. Works for any GMM over ``[in; out]`` (the MDGPS policy prior too).
    No boundary checks (pure, jit/vmap-able).

    Args:
      gmm: mixture over ``D``-dimensional points.
      points: ``[N, T, D]`` query points (each step's samples).
      strength: prior strength (scalar).
      weights: optional ``[N]`` sample weights of the mean responsibilities (0 leaves a
        sample out, whatever it holds; ``None``: all 1).

    Returns:
      ``NIWPrior`` with ``mu0 [T, D]``, ``Phi [T, D, D]``, ``m [T]``, ``n0 [T]``.
    """
    n, t, d = points.shape
    if weights is not None:
        points = jnp.where(weights[:, None, None] > 0, points, 0.0)
    # All N*T query points in one batched E-step, then per-step mean responsibilities.
    lj = _log_joint(gmm, points.reshape(n * t, d)).reshape(n, t, -1)  # [N, T, K]
    log_r = lj - jax.nn.logsumexp(lj, axis=-1, keepdims=True)
    if weights is None:
        c = jnp.exp(jax.nn.logsumexp(log_r, axis=0) - jnp.log(n))  # [T, K]
    else:
        w = weights.astype(points.dtype)
        log_w = jnp.where(w > 0, jnp.log(jnp.where(w > 0, w, 1.0)), -jnp.inf)[:, None, None]
        c = jnp.exp(jax.nn.logsumexp(log_r + log_w, axis=0) - jnp.log(jnp.sum(w)))
    c = jnp.where(gmm.active[None, :], c, 0.0)
    mu0 = c @ gmm.means  # [T, D]
    # Phi_t = sum_k c_tk (Sigma_k + (mu_k - mu0_t)(mu_k - mu0_t)^T)
    #       = sum_k c_tk (Sigma_k + d_k d_k^T) - m_t m_t^T  (sum_k c_tk = 1 over used clusters),
    # with d_k = mu_k - centre, m_t = mu0_t - centre, centre = the mean of the used means (so
    # no cancellation beyond the spread of the means): one [T, K] @ [K, D D] GEMM instead of a
    # [T, K, D] temporary (2x faster on the CPU, measured).
    act = gmm.active.astype(points.dtype)
    centre = (act @ gmm.means) / jnp.maximum(jnp.sum(act), 1.0)
    dk = gmm.means - centre  # [K, D]
    second = gmm.covs + dk[:, :, None] * dk[:, None, :]  # [K, D, D]
    mt = mu0 - jnp.sum(c, axis=1, keepdims=True) * centre  # [T, D]
    phi = (c @ second.reshape(second.shape[0], d * d)).reshape(t, d, d) - mt[:, :, None] * mt[:, None, :]
    phi = symmetrise(phi)
    n_gmm = jnp.maximum(gmm.n_points, 1.0)
    strength = jnp.asarray(strength, points.dtype)
    m = jnp.full((t,), 1.0, points.dtype) * strength
    n0 = jnp.full((t,), 1.0, points.dtype) * jnp.maximum((n_gmm - 2.0 - d) / n_gmm, 0.0) * strength
    return NIWPrior(mu0, phi * m[:, None, None], m, n0)


@full_precision
def dynamics_niw_prior(prior: DynamicsPrior, x: jax.Array, u: jax.Array, weights: jax.Array | None = None) -> NIWPrior:
    """Per-step NIW prior for the dynamics fit of ``x [N, T, dX]``, ``u [N, T, dU]``.

    ``niw_prior_from_gmm`` at ``[x_t, u_t, x_{t+1}]`` for ``t = 0 .. T-2``, with
    ``m = n0 = Phi = 0`` if the prior is not fitted yet (``weights [N]``: as there).
    No boundary checks.

    Returns:
      ``NIWPrior`` over ``D = 2 dX + dU`` with ``T - 1`` steps.
    """
    pts = jnp.concatenate([x[:, :-1], u[:, :-1], x[:, 1:]], axis=-1)
    niw = niw_prior_from_gmm(prior.gmm, pts, prior.strength, weights)
    on = prior.fitted.astype(pts.dtype)
    return NIWPrior(niw.mu0, niw.Phi * on, niw.m * on, niw.n0 * on)


@full_precision
def fit_dynamics_core(
    x: jax.Array,
    u: jax.Array,
    prior: DynamicsPrior | None = None,
    *,
    ridge: float = 1e-6,
    initial_state_var: float = 1e-6,
    weights: jax.Array | None = None,
) -> LinearGaussianDynamics:
    """``fit_dynamics`` without boundary checks (for use inside ``jit``)."""
    n, t, dx = x.shape
    if weights is not None:  # a left-out sample may hold anything (a runaway's NaN too)
        keep = weights[:, None, None] > 0
        x, u = jnp.where(keep, x, 0.0), jnp.where(keep, u, 0.0)
    inputs = jnp.concatenate([x[:, :-1], u[:, :-1]], axis=-1)
    outputs = x[:, 1:]
    niw = None if prior is None else dynamics_niw_prior(prior, x, u, weights)
    fit = conditional_gaussian_core(inputs, outputs, niw, ridge, weights)
    pad = lambda a: jnp.concatenate([a, a[-1:]], axis=0)  # noqa: E731  (step T-1 repeats T-2)
    x0 = x[:, 0]
    if weights is None:
        x0_mean = jnp.mean(x0, axis=0)
        v = jnp.diag(jnp.maximum(jnp.var(x0, axis=0), initial_state_var))
    else:
        x0_mean = sample_mean(x0, weights)
        dev = jnp.where(weights[:, None] > 0, x0 - x0_mean, 0.0)
        v = jnp.diag(jnp.maximum(sample_mean(dev * dev, weights), initial_state_var))
        n = jnp.sum(weights.astype(x.dtype))
    if prior is None:
        x0_cov = v
    else:
        on = prior.fitted.astype(x.dtype)
        m0 = dx * prior.strength * on
        n0 = m0
        phi0 = jnp.diag(prior.x0_var) * m0
        dm = x0_mean - prior.x0_mean
        x0_cov = (n * v + phi0 + (n * m0 / (n + m0)) * jnp.outer(dm, dm)) / (n + n0)
    x0_chol, x0_cov = robust_cholesky(symmetrise(x0_cov), symmetric=True)
    del x0_chol
    return LinearGaussianDynamics(pad(fit.F), pad(fit.f), pad(fit.cov), x0_mean, x0_cov)


_fit_dynamics_jit = jax.jit(fit_dynamics_core, static_argnames=("ridge", "initial_state_var"))


def fit_dynamics(
    x: jax.Array,
    u: jax.Array,
    prior: DynamicsPrior | None = None,
    *,
    ridge: float = 1e-6,
    initial_state_var: float = 1e-6,
    weights: jax.Array | None = None,
) -> LinearGaussianDynamics:
    """Fit time-varying linear-Gaussian dynamics to ``N`` rollouts (the reference's ``fit``).

    Args:
      x: ``[N, T, dX]`` states, ``N >= 2``.
      u: ``[N, T, dU]`` actions.
      prior: optional fitted ``DynamicsPrior`` (GMM over ``[x_t, u_t, x_{t+1}]``);
        ``None`` is ridge-regularised regression.
      ridge: added to the ``[x, u]`` block of each step's joint covariance (1e-6).
      initial_state_var: floor on the initial-state variance (the reference's 1e-6).
      weights: optional ``[N]`` non-negative sample weights, at least two of them > 0:
        ``N`` in the formulas becomes their sum and the means and scatter matrices (and
        the prior's responsibilities) are weighted, so 0/1 weights give the fit of the
        kept rollouts alone; a rollout of weight 0 may hold non-finite values (the
        MDGPS train step leaves its runaway samples out this way,
        ``MDGPSConfig.outlier_factor``).

    Returns:
      ``LinearGaussianDynamics`` with ``Fm [T, dX, dX+dU]``, ``fv [T, dX]``,
      ``cov [T, dX, dX]`` (PD; step ``T-1`` repeats step ``T-2``), ``x0_mean [dX]``,
      ``x0_cov [dX, dX]`` (PD).

    Raises:
      ValueError: mismatched shapes, non-finite samples, ``N < 2``, ``T < 2``, or a
        prior of the wrong size.

    Example:
      >>> import jax, jax.numpy as jnp
      >>> x = jax.random.normal(jax.random.key(0), (8, 5, 3))
      >>> u = jax.random.normal(jax.random.key(1), (8, 5, 2))
      >>> fit_dynamics(x, u).Fm.shape
      (5, 3, 5)
    """
    if weights is not None:
        d = check_shape("x", x, ["N", "T", "dX"])
        check_shape("u", u, ["N", "T", "dU"], d)
        w = np.asarray(weights, float)
        check_shape("weights", w, [d["N"]])
        if not (np.all(np.isfinite(w)) and np.all(w >= 0) and np.sum(w > 0) >= 2):
            raise ValueError(f"weights: need finite, non-negative sample weights with at least 2 above 0, got {w.tolist()}")
        keep = w > 0
        _check_samples(x=np.asarray(x)[keep], u=np.asarray(u)[keep])  # left-out rollouts may hold anything
        dims = {"T": np.shape(x)[1]}
    else:
        dims = _check_samples(x=x, u=u)
    if dims["T"] < 2:
        raise ValueError(f"x, u: need at least T=2 steps to fit a transition, got T={dims['T']}")
    dx, du = np.shape(x)[-1], np.shape(u)[-1]
    if prior is not None:
        if not isinstance(prior, DynamicsPrior):
            raise ValueError(f"prior: expected a DynamicsPrior or None, got {type(prior).__name__}")
        check_shape("prior.gmm.means (D = 2 dX + dU)", prior.gmm.means, [None, 2 * dx + du])
        check_shape("prior.x0_mean", prior.x0_mean, [dx])
        check_shape("prior.x0_var", prior.x0_var, [dx])
    return _fit_dynamics_jit(jnp.asarray(x), jnp.asarray(u), prior, ridge=ridge, initial_state_var=initial_state_var,
                             weights=None if weights is None else jnp.asarray(weights, jnp.asarray(x).dtype))


__all__ = [
    "ConditionalGaussian",
    "DynamicsPrior",
    "NIWPrior",
    "TransitionBuffer",
    "buffer_add",
    "buffer_add_core",
    "buffer_init",
    "buffer_transitions",
    "conditional_gaussian_core",
    "conditional_gaussian_fit",
    "dynamics_niw_prior",
    "dynamics_prior_init",
    "fit_dynamics",
    "fit_dynamics_core",
    "niw_prior_from_gmm",
    "num_clusters_for",
    "update_prior",
    "update_prior_core",
]
