"""The small typed pytrees that every vicjax module passes around.

Notation (as in ``gps-algorithm.md``): ``T`` time steps, ``dX`` state size, ``dU``
action size, ``y = [x; u]`` of size ``dX + dU``. All are ``typing.NamedTuple``
pytrees, so they pass through ``jax.jit``, ``jax.vmap`` (a leading batch axis on every
leaf) and ``lax.scan`` unchanged, and unpack like tuples.
"""

from __future__ import annotations

from typing import NamedTuple

import jax


class LinearGaussianPolicy(NamedTuple):
    """Time-varying linear-Gaussian controller ``p(u_t | x_t) = N(K_t x_t + k_t, cov_t)``.

    Attributes:
      K: ``[T, dU, dX]`` feedback gains.
      k: ``[T, dU]`` open-loop terms.
      cov: ``[T, dU, dU]`` action covariance ``S_t``.
      chol: ``[T, dU, dU]`` lower Cholesky factor of ``cov``.
      inv_cov: ``[T, dU, dU]`` precision ``P_t = S_t^-1``.
    """

    K: jax.Array
    k: jax.Array
    cov: jax.Array
    chol: jax.Array
    inv_cov: jax.Array


class LinearGaussianDynamics(NamedTuple):
    """Time-varying linear-Gaussian dynamics ``p(x_{t+1} | x_t, u_t) = N(Fm_t y_t + fv_t, cov_t)``.

    Attributes:
      Fm: ``[T, dX, dX + dU]`` transition matrices (the last step's is unused by the
        backward pass).
      fv: ``[T, dX]`` transition offsets.
      cov: ``[T, dX, dX]`` transition noise covariance ``W_t``.
      x0_mean: ``[dX]`` initial-state mean.
      x0_cov: ``[dX, dX]`` initial-state covariance.
    """

    Fm: jax.Array
    fv: jax.Array
    cov: jax.Array
    x0_mean: jax.Array
    x0_cov: jax.Array


class QuadraticCost(NamedTuple):
    """Per-step quadratic cost ``l_t(y) ~= 1/2 y' Cm_t y + y' cv_t`` (constant dropped).

    Attributes:
      Cm: ``[T, dX + dU, dX + dU]`` Hessians.
      cv: ``[T, dX + dU]`` linear terms.
    """

    Cm: jax.Array
    cv: jax.Array


class TrajectoryDistribution(NamedTuple):
    """Gaussian state-action marginals ``y_t ~ N(mu_t, sigma_t)`` of a controller.

    Attributes:
      mu: ``[T, dX + dU]`` means.
      sigma: ``[T, dX + dU, dX + dU]`` covariances.
    """

    mu: jax.Array
    sigma: jax.Array


class Samples(NamedTuple):
    """A batch of rollouts, as every environment (MJX task or test system) returns it.

    Attributes:
      x: ``[N, T, dX]`` states as the local controller sees them (plain or F/T-augmented).
      u: ``[N, T, dU]`` actions actually applied (noise included).
      ft: ``[N, T, 6]`` low-pass-filtered force/torque readings (sensor noise included);
        zeros for systems without a sensor.
      success: ``[N]`` bool, task success at the end of each rollout.
    """

    x: jax.Array
    u: jax.Array
    ft: jax.Array
    success: jax.Array


__all__ = [
    "Samples",
    "LinearGaussianDynamics",
    "LinearGaussianPolicy",
    "QuadraticCost",
    "TrajectoryDistribution",
]
