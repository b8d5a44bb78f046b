"""The typed pytrees every vicjax module passes around, and the environment contract.

Notation: ``T`` time steps, ``dX`` state size, ``dU`` action size, ``y = [x; u]`` of size
``dX + dU``, ``N`` rollouts of one condition. The pytrees are ``typing.NamedTuple`` classes, so
they pass through ``jax.jit``, ``jax.vmap`` (a leading batch axis on every leaf) and
``lax.scan`` unchanged, and unpack like tuples.

:class:`Env` is what the train step (:func:`vicjax.mdgps.make_train`), the jobs and the
experiments ask of an environment; :class:`HasRolloutInfo` is the one optional capability
(per-rollout diagnostics). :class:`vicjax.envs.LinearPointMass` and
:class:`vicjax.sim.MJXEnv` implement :class:`Env`; ``MJXEnv`` also has
:class:`HasRolloutInfo`.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Protocol, runtime_checkable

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


#: ``policy_fn(params, x_t [dX], ft_t [6], t int32 [], eps_t [dU]) -> u_t [dU]``: a controller
#: as an environment runs it. ``params`` is any pytree (the same for every step), ``ft_t`` the
#: filtered force/torque reading at step ``t``, ``eps_t ~ N(0, I)`` scaled by the rollout's
#: ``noise_scale`` (a stochastic policy adds it through its covariance's Cholesky factor).
PolicyFn = Callable[[Any, jax.Array, jax.Array, jax.Array, jax.Array], jax.Array]


@runtime_checkable
class Env(Protocol):
    """The environment contract: what training, evaluation and the experiments use.

    An environment is an immutable, hashable object (a static argument of ``jax.jit``)
    that samples batches of rollouts of a controller from an initial *condition*. A
    condition is any pytree the environment defines (a start position, a moved work
    piece with its inverse kinematics, ...); several of them stack along a leading axis
    ``M`` and the train step vmaps over that axis, so every method taking ``cond`` must be
    jittable and vmappable in it (host-side work belongs in :meth:`make_condition`).

    The state ``x [dX]`` contains three points fixed to the tool (``x[point_index]``, 9
    numbers: ``p0, p1, p2``); the cost (:mod:`vicjax.cost`) pulls them to their places in
    the goal state :meth:`target_x_for`. Time is discrete: ``T`` control steps of
    ``dt_control`` seconds.

    Attributes:
      T: ``int``, control steps per rollout (``>= 2`` for training).
      dX: ``int``, state size.
      dU: ``int``, action size.
      dt_control: ``float``, control period (s).
      point_index: ``slice`` or sequence of 9 ints, where the three tool points sit in ``x``.
      target_x: ``[dX]`` goal state of :meth:`default_condition`.
      action_std: ``None`` or ``dU`` floats: the per-action scale of the initial
        exploration noise (the initial controller's covariance is
        ``init_var * diag(action_std)^2``; ``None`` means ones).

    Optional capability: :class:`HasRolloutInfo` (``rollout_info``); check it with
    ``isinstance(env, HasRolloutInfo)``.

    Example (the linear test system)::

        >>> import jax
        >>> from vicjax.envs import LinearPointMass
        >>> from vicjax.types import Env
        >>> env = LinearPointMass(T=20)
        >>> isinstance(env, Env)
        True
        >>> zero = lambda params, x, ft, t, eps: jax.numpy.zeros(3)
        >>> env.rollout(zero, None, jax.random.key(0), 4, env.default_condition()).x.shape
        (4, 20, 15)
    """

    T: int
    dX: int
    dU: int
    dt_control: float

    @property
    def point_index(self) -> Any: ...

    @property
    def target_x(self) -> Any: ...

    @property
    def action_std(self) -> tuple[float, ...] | None: ...

    def default_condition(self) -> Any:
        """The nominal condition (a pytree; the structure every other condition has)."""
        ...

    def make_condition(self, plate_offset=(0.0, 0.0, 0.0)) -> Any:
        """The condition of the goal (the work piece) moved by ``plate_offset [3]`` (m) off
        nominal, the controller told of it (host side; not jittable). The MJX tasks re-solve
        the start and target poses for the moved base plate; the linear system keeps its
        goal at the origin and moves the start by ``-plate_offset``."""
        ...

    def x0_mean(self, cond) -> jax.Array:
        """``[dX]`` nominal initial state of ``cond`` (jittable)."""
        ...

    def target_x_for(self, cond) -> jax.Array:
        """``[dX]`` goal state of ``cond`` (jittable, vmappable over stacked conditions)."""
        ...

    def init_controller(self, cond) -> tuple[jax.Array, jax.Array]:
        """``(K0 [dU, dX], u0 [dU])`` of the initial local controller
        ``u = K0 (x - x0_mean(cond)) + u0`` (jittable; zeros where the environment has no
        better start)."""
        ...

    def rollout(self, policy_fn: PolicyFn, params, key: jax.Array, num_samples: int, cond,
                noise_scale=1.0) -> Samples:
        """``num_samples`` rollouts of ``policy_fn`` (a :data:`PolicyFn`) from ``cond``.

        Pure and jittable with ``policy_fn`` and ``num_samples`` static; deterministic in
        ``key``, from which all randomness (start, action noise ``eps``, process and sensor
        noise) is drawn. ``noise_scale`` multiplies ``eps`` (0: the mean action).

        Returns:
          :class:`Samples` with ``x [N, T, dX]``, ``u [N, T, dU]``, ``ft [N, T, 6]``,
          ``success [N]``.
        """
        ...


@runtime_checkable
class HasRolloutInfo(Protocol):
    """Optional capability of an :class:`Env`: rollouts with diagnostics.

    Where an environment has it, the train step rolls out through it and reports where
    each sample ended (``metrics["final_tip_samples"]``, ``["final_tilt_samples"]``), and
    the job's renderer and evaluation use it. The MJX tasks have it
    (:class:`vicjax.sim.RolloutInfo`); the linear test system does not.
    """

    def rollout_info(self, policy_fn: PolicyFn, params, key: jax.Array, num_samples: int, cond,
                     noise_scale=1.0) -> tuple[Samples, Any]:
        """:meth:`Env.rollout` with the same randomness, plus a pytree of diagnostics whose
        leaves have a leading ``[N]`` axis. It must have ``tip_local [N, T+1, 3]`` (the part's
        tip in the goal frame, m, at the start of every step and at the end) and
        ``tilt_deg [N, T+1]`` (the part's tilt from the goal axis, degrees)."""
        ...


__all__ = [
    "Env",
    "HasRolloutInfo",
    "PolicyFn",
    "Samples",
    "LinearGaussianDynamics",
    "LinearGaussianPolicy",
    "QuadraticCost",
    "TrajectoryDistribution",
]
