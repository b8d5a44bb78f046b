"""A small linear-Gaussian test system implementing the environment contract :class:`vicjax.types.Env`.

A 3-D point mass (a double integrator) carrying a rigid tool whose three "end-effector
points" sit at fixed offsets from the mass: state ``x = [p (3), v (3), points (9)]``
(``dX = 15``), action ``u`` a force (``dU = 3``). One control step of length ``dt``::

    p' = p + dt v + dt^2/(2 m) u,  v' = v + dt/m u,  points' = points + tile(p' - p),
    x_{t+1} = A x_t + B u_t + w_t,  w_t ~ N(0, noise_std^2 I).

The process noise is on every coordinate (so the transition covariance is full rank).
The simulated F/T sensor reads a spring force toward the goal,
``ft = [-ft_gain (p - p*), 0, 0, 0] + N(0, ft_noise^2)``, a linear stand-in for contact.
The goal is ``p* = 0``; a rollout succeeds when every final point is within
``success_tol`` of its target. A condition is the nominal start position ``p0 [3]``;
each rollout starts at ``p0 + N(0, x0_std^2)`` at rest.

It is linear with a quadratic cost when the cost's l1 weights are 0, so the LQR
optimum is known in closed form (``linear_model`` gives ``A, B, W, x0`` in float64 for
tests).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vicjax.types import Samples


@dataclasses.dataclass(frozen=True)
class LinearPointMass:
    """Point-mass test environment (hashable; a static argument under jit).

    Attributes:
      T: control steps per rollout.
      dt_control: control period in seconds (20 Hz by default, as the paper).
      mass: the point mass (kg).
      offsets: the three tool points relative to the mass, 9 numbers.
      start: default nominal start position ``p0``.
      x0_std: std of the per-rollout start offset of ``p``.
      noise_std: std of the per-step process noise on every state coordinate.
      ft_gain: gain of the simulated spring F/T reading.
      ft_noise: F/T sensor noise std.
      success_tol: success if all final point coordinates are within this of the target.
      init_kp, init_kd: PD gains of the initial local controller about the start.
    """

    T: int = 100
    dt_control: float = 0.05
    mass: float = 1.0
    offsets: tuple[float, ...] = (0.05, 0.0, 0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 0.05)
    start: tuple[float, float, float] = (0.3, -0.2, 0.25)
    x0_std: float = 0.01
    noise_std: float = 1e-3
    ft_gain: float = 1.0
    ft_noise: float = 0.0
    success_tol: float = 0.01
    init_kp: float = 10.0
    init_kd: float = 5.0

    dX: int = dataclasses.field(default=15, init=False)
    dU: int = dataclasses.field(default=3, init=False)

    # ---- contract (vicjax.types.Env): goal and conditions ----------------------------
    @property
    def point_index(self) -> slice:
        """The 9 point coordinates sit at ``x[6:15]``."""
        return slice(6, 15)

    @property
    def target_x(self) -> np.ndarray:
        """``[dX]`` goal state: mass at the origin, at rest."""
        return np.concatenate([np.zeros(6), np.asarray(self.offsets)])

    @property
    def action_std(self) -> None:
        """None: unit initial exploration noise on every force component."""
        return None

    def target_x_for(self, cond) -> jax.Array:
        """``[dX]`` goal state of ``cond``: :attr:`target_x` for every condition (the goal is
        the origin), in the condition's dtype."""
        return jnp.asarray(self.target_x, jnp.asarray(cond).dtype)

    def default_condition(self) -> jax.Array:
        """The default condition: the nominal start position ``p0 [3]``."""
        return jnp.asarray(self.start, dtype=jnp.float32)

    def make_condition(self, plate_offset=(0.0, 0.0, 0.0)) -> jax.Array:
        """The condition of the goal moved by ``plate_offset [3]`` (m): the goal stays at the
        origin of the state, so the start moves by ``-plate_offset`` (``p0 = start - offset``)."""
        off = np.asarray(plate_offset, float)
        if off.shape != (3,) or not np.all(np.isfinite(off)):
            raise ValueError(f"plate_offset must be 3 finite numbers (m), got {plate_offset!r}")
        return jnp.asarray(np.asarray(self.start) - off, jnp.float32)

    def x0_mean(self, cond) -> jax.Array:
        """``[dX]`` nominal initial state of condition ``cond`` (``p0 [3]``)."""
        p0 = jnp.asarray(cond)
        return jnp.concatenate([p0, jnp.zeros(3, p0.dtype), jnp.tile(p0, 3) + jnp.asarray(self.offsets, p0.dtype)])

    def init_controller(self, cond):
        """A stabilising PD controller about the start: ``u = K (x - x0)``; returns ``(K [dU,dX], u0 [dU])``."""
        x0 = self.x0_mean(cond)
        K = jnp.zeros((3, self.dX), x0.dtype)
        K = K.at[:, 0:3].set(-self.init_kp * jnp.eye(3)).at[:, 3:6].set(-self.init_kd * jnp.eye(3))
        return K, jnp.zeros(3, x0.dtype)

    # ---- the linear model ------------------------------------------------------------
    def linear_model(self):
        """Float64 NumPy ``(A [dX,dX], B [dX,dU], W [dX,dX])`` of ``x' = A x + B u + w``."""
        dt, m = self.dt_control, self.mass
        A = np.eye(15)
        A[0:3, 3:6] = dt * np.eye(3)
        for i in range(3):
            A[6 + 3 * i : 9 + 3 * i, 3:6] = dt * np.eye(3)
        B = np.zeros((15, 3))
        B[0:3] = dt**2 / (2 * m) * np.eye(3)
        B[3:6] = dt / m * np.eye(3)
        for i in range(3):
            B[6 + 3 * i : 9 + 3 * i] = dt**2 / (2 * m) * np.eye(3)
        W = self.noise_std**2 * np.eye(15)
        return A, B, W

    def x0_cov(self) -> np.ndarray:
        """Float64 ``[dX, dX]`` covariance of the initial state (the start offset moves p and the points)."""
        G = np.zeros((15, 3))
        G[0:3] = G[6:9] = G[9:12] = G[12:15] = np.eye(3)
        return self.x0_std**2 * G @ G.T

    def _ft(self, x, noise):
        f = jnp.concatenate([-self.ft_gain * x[0:3], jnp.zeros(3, x.dtype)])
        return f + self.ft_noise * noise

    # ---- one trial, one control step at a time (shared by rollout and vicjax.sim.rl) ----
    def _matrices(self, dtype):
        A, B, _ = self.linear_model()
        G = np.zeros((15, 3))
        G[0:3] = G[6:9] = G[9:12] = G[12:15] = np.eye(3)  # the start offset of p moves the points with it
        return jnp.asarray(A, dtype), jnp.asarray(B, dtype), jnp.asarray(G, dtype)

    def trial_start(self, key: jax.Array, cond) -> "LinearTrial":
        """The :class:`LinearTrial` of one trial before its first step (pure, vmappable), with
        the randomness :meth:`rollout` draws for the trial of ``key`` (the start offset, the
        process and sensor noise of all ``T`` steps; the action noise is the rollout's).

        Args:
          key: the trial's PRNG key (one of ``jax.random.split(rollout_key, N)``).
          cond: ``p0 [3]``.
        """
        x0m = self.x0_mean(cond)
        dtype = x0m.dtype
        _, _, G = self._matrices(dtype)
        k0, _, kw, kf = jax.random.split(key, 4)
        x0 = x0m + self.x0_std * (G @ jax.random.normal(k0, (3,), dtype))
        w = self.noise_std * jax.random.normal(kw, (self.T, self.dX), dtype)
        fn = jax.random.normal(kf, (self.T, 6), dtype)
        return LinearTrial(x=x0, ft=self._ft(x0, fn[0]), t=jnp.zeros((), jnp.int32), w=w, ft_noise=fn)

    def trial_step(self, s: "LinearTrial", u: jax.Array) -> tuple["LinearTrial", jax.Array]:
        """One control step: ``x' = A x + B u + w_t`` and the sensor read at ``x'``.

        Returns:
          ``(s', u [dU])``: the next trial state and the action as applied.
        """
        A, B, _ = self._matrices(s.x.dtype)
        x = A @ s.x + B @ u + s.w[s.t]
        t = s.t + 1
        return s._replace(x=x, ft=self._ft(x, s.ft_noise[jnp.minimum(t, self.T - 1)]), t=t), u

    def point_error(self, x: jax.Array) -> jax.Array:
        """``[...]`` the largest offset of a tool-point coordinate from its target in ``x [..., dX]``;
        a trial succeeds when it is below ``success_tol`` at its last state."""
        target = jnp.asarray(self.target_x, x.dtype)[self.point_index]
        return jnp.max(jnp.abs(x[..., self.point_index] - target), axis=-1)

    # ---- contract (vicjax.types.Env): rollout ----------------------------------------
    def rollout(self, policy_fn, params, key, num_samples: int, cond, noise_scale=1.0) -> Samples:
        """Run ``num_samples`` rollouts of ``policy_fn`` from condition ``cond``: a ``lax.scan``
        of :meth:`trial_step` from :meth:`trial_start` per trial.

        Args:
          policy_fn: ``(params, x_t [dX], ft_t [6], t, eps_t [dU]) -> u_t [dU]``.
          params: its parameters (any pytree).
          key: PRNG key; all randomness (start offset, action eps, process and sensor noise).
          num_samples: ``N`` (static).
          cond: ``p0 [3]``.
          noise_scale: multiplies the action noise ``eps``.

        Returns:
          ``Samples(x [N,T,dX], u [N,T,dU], ft [N,T,6], success [N])``; success is judged on
          the state at the start of the last step, ``x[:, -1]``.
        """
        dtype = self.x0_mean(cond).dtype

        def one(k):
            s = self.trial_start(k, cond)
            eps = noise_scale * jax.random.normal(jax.random.split(k, 4)[1], (self.T, self.dU), dtype)

            def step(s, e):
                u = policy_fn(params, s.x, s.ft, s.t, e)
                s_next, u = self.trial_step(s, u)
                return s_next, (s.x, u, s.ft)

            _, (xs, us, fts) = jax.lax.scan(step, s, eps)
            return xs, us, fts, self.point_error(xs[-1]) < self.success_tol

        xs, us, fts, success = jax.vmap(one)(jax.random.split(key, num_samples))
        return Samples(x=xs, u=us, ft=fts, success=success)


class LinearTrial(NamedTuple):
    """One trial of :class:`LinearPointMass` between two steps (what its rollout's ``lax.scan``
    carries, and the ``pipeline_state`` of :class:`vicjax.sim.rl.RLEnv`).

    Attributes:
      x: ``[dX]`` the state.
      ft: ``[6]`` the sensor reading at ``x``.
      t: ``[]`` int32, steps taken.
      w: ``[T, dX]`` the process noise of each step.
      ft_noise: ``[T, 6]`` the unit sensor noise of each step (scaled by ``ft_noise``).
    """

    x: jax.Array
    ft: jax.Array
    t: jax.Array
    w: jax.Array
    ft_noise: jax.Array


__all__ = ["LinearPointMass", "LinearTrial"]
