"""The paper's cost and its quadratic expansion along sampled trajectories.

Three end-effector points define the tool's plane (Luo et al. 2019, Sec. V-A). With
``d = wp * (p_t - p*)`` the weighted offsets of the 9 point coordinates ``p_t`` (taken from
the state at ``point_index``) from their targets ``p*`` (the same entries of the
environment's ``target_x``), each cost term is the l1/l2 mixture in its sqrt form::

    phi(d) = 1/2 l2 sum(d^2) + l1 sqrt(alpha + sum(d^2))

and the step cost is::

    l_t(x, u) = sum_terms r_t * phi(d) + 1/2 action_weight sum((u - u_ref)^2)

with ``u_ref`` zero (the reference's penalty, ``CostConfig.action_ref = "zero"``) or the
initial local controller's constant action (``"init"``: for the MuJoCo tasks the task's
contact preload, e.g. 5 N down), so that holding the preload that seats a part is free;

with ``r_t`` each term's time ramp (constant, linear ``(t+1)/T``, quadratic
``((t+1)/T)^2`` or final-only), its last entry multiplied by the term's ``final_mult``
(as in the reference GPS code's ``get_ramp_multiplier``). The reference's own
end-effector cost defaults to a log form; the paper says l1/l2, so the sqrt form is used.
The default is the reference example's: a running term (l1 0.1, l2 10) plus a final-only
l1 term (l1 1, x10 at the last step), action penalty 1e-3.

Quadratic expansion (``quadratic_expansion``): exact second-order Taylor expansion of
``l_t`` about every sample ``y = [x_t; u_t]`` by JAX autodiff (``jax.hessian``, vmapped over
samples and time), then averaged over samples into a ``QuadraticCost`` plus the constant
``cc``, as the reference does. Why the exact Hessian rather than the reference's
Gauss-Newton through the point Jacobians: here the points are entries of the state, so
``d`` is linear in ``x`` and Gauss-Newton would drop nothing -- the exact Hessian *is*
the Gauss-Newton matrix, and it is positive semi-definite because every term is convex
(``sqrt(alpha + |d|^2)`` is convex, the ramps are >= 0). Computing it by autodiff keeps the
code free of hand-derived derivatives and stays correct if a user adds a non-convex term
(the C-step handles an indefinite Quu, see ``vicjax.ilqg``). Per sample ``s`` with
``l_s, g_s, H_s`` the value, gradient and Hessian at ``y_s``::

    l(y) ~= 1/2 y' H_s y + y' (g_s - H_s y_s) + (l_s - g_s' y_s + 1/2 y_s' H_s y_s),

and ``Cm_t``, ``cv_t``, ``cc_t`` are the sample means of the three coefficients (sample
weights optional: a weight-0 sample is left out whatever it holds).

Defaults (``CostConfig()``): ``alpha = 1e-5``, terms ``(l1 0.1, l2 10, constant ramp)``
and ``(l1 1, l2 0, final-only ramp, final_mult 10)``, ``point_weights`` all 1,
``action_weight = 1e-3``, ``action_ref = "zero"``, ``points = "plane"``.

References:
  J. Luo et al., "Reinforcement Learning on Variable Impedance Controller for
  High-Precision Robotic Assembly", ICRA 2019, Sec. V-A (the cost).
  S. Levine, N. Wagener, P. Abbeel, "Learning Contact-Rich Manipulation Skills with
  Guided Policy Search", ICRA 2015 (the l1/l2 point cost).

Example:
  >>> import jax.numpy as jnp
  >>> from vicjax.cost import CostConfig, make_step_cost, quadratic_expansion
  >>> T, dX, dU = 5, 9, 2
  >>> l = make_step_cost(CostConfig(), jnp.zeros(dX), slice(0, 9), T)
  >>> x, u = jnp.ones((4, T, dX)), jnp.zeros((4, T, dU))
  >>> qc, cc, costs = quadratic_expansion(l, x, u)
  >>> qc.Cm.shape, qc.cv.shape, cc.shape, costs.shape
  ((5, 11, 11), (5, 11), (5,), (4, 5))
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from vicjax._checks import check_shape
from vicjax._linalg import sample_mean
from vicjax.types import QuadraticCost

Ramp = Literal["constant", "linear", "quadratic", "final_only"]
RAMPS = ("constant", "linear", "quadratic", "final_only")


@dataclasses.dataclass(frozen=True)
class PointCostTerm:
    """One l1/l2 term on the 9 end-effector point offsets.

    Attributes:
      l1: weight of ``sqrt(alpha + |wp d|^2)``.
      l2: weight of ``1/2 |wp d|^2``.
      alpha: smoothing of the l1 term (reference: 1e-5).
      ramp: time ramp, one of ``constant``, ``linear``, ``quadratic``, ``final_only``.
      final_mult: multiplier on the ramp's last step.
    """

    l1: float = 0.1
    l2: float = 10.0
    alpha: float = 1e-5
    ramp: Ramp = "constant"
    final_mult: float = 1.0

    def __post_init__(self):
        if self.ramp not in RAMPS:
            raise ValueError(f"PointCostTerm.ramp must be one of {RAMPS}, got {self.ramp!r}")
        if self.l1 < 0 or self.l2 < 0 or self.alpha <= 0 or self.final_mult < 0:
            raise ValueError(f"PointCostTerm needs l1 >= 0, l2 >= 0, alpha > 0, final_mult >= 0, got {self}")


ACTION_REFS = ("zero", "init")
"""What the action penalty can be measured from (``CostConfig.action_ref``)."""
COST_POINTS = ("plane", "axis")
"""What the point terms can measure (``CostConfig.points``)."""


@dataclasses.dataclass(frozen=True)
class CostConfig:
    """The paper's cost: l1/l2 terms on the end-effector points plus an action penalty.

    Attributes:
      terms: the point-cost terms (default: running l1 0.1 / l2 10, plus final-only l1 1 x10).
      point_weights: ``wp``, 9 weights of the point coordinates, or ``None`` for ones.
      action_weight: ``w_u`` of ``1/2 w_u |u - u_ref|^2``.
      action_ref: what the action penalty is measured from: ``"zero"`` (the reference
        GPS code's ``1/2 w_u |u|^2``) or ``"init"`` (the initial local controller's
        constant action ``u0`` of each condition, ``env.init_controller``: for the MuJoCo
        tasks the task's contact preload, ``TaskSpec.init_wrench``, as a wrench or as
        the same wrench in joint torques; zero where the environment has none). With
        ``"zero"`` the penalty charges the downward push that seats a part, and a part
        stalled just short of home can cost less than a seated one (the five-condition
        ``gear`` job; ``python benchmarks/cost_breakdown.py RUN_DIR`` splits a run's cost
        into its terms); ``"init"`` keeps the penalty's curvature (and so the
        regularisation of the C-step's gains) and charges only the wrench beyond the preload.
      points: what the point terms measure: ``"plane"`` (the paper's three points
        ``p0, p1, p2`` defining the tool's plane, 9 coordinates, ``point_weights`` apply)
        or ``"axis"`` (``p0`` and ``p0 + r z_tool``, with ``z_tool = (p1 - p0) x (p2 - p0) / r^2``
        and ``r = |p1 - p0|``: blind to the rotation about the tool axis; the squared
        offsets are scaled by 3/2 so a pure translation costs what it costs with
        ``"plane"``; ``point_weights`` must be ``None``). For tasks whose work piece stands at
        an unknown angle about the insertion axis (``square``, ``mesh``), where the three
        points' nominal yaw makes a part seated at the work piece's angle cost more than one
        left on top.
    """

    terms: tuple[PointCostTerm, ...] = (
        PointCostTerm(l1=0.1, l2=10.0, alpha=1e-5, ramp="constant", final_mult=1.0),
        PointCostTerm(l1=1.0, l2=0.0, alpha=1e-5, ramp="final_only", final_mult=10.0),
    )
    point_weights: tuple[float, ...] | None = None
    action_weight: float = 1e-3
    action_ref: Literal["zero", "init"] = "zero"
    points: Literal["plane", "axis"] = "plane"

    def __post_init__(self):
        if self.points not in COST_POINTS:
            raise ValueError(f"CostConfig.points must be 'plane' or 'axis', got {self.points!r}")
        if self.points == "axis" and self.point_weights is not None:
            raise ValueError("CostConfig.point_weights weigh the 9 coordinates of the 'plane' points; "
                             "leave them None with points='axis'")
        if self.action_ref not in ACTION_REFS:
            raise ValueError(f"CostConfig.action_ref must be one of {', '.join(repr(r) for r in ACTION_REFS)}, got {self.action_ref!r}")
        if self.point_weights is not None and len(self.point_weights) != 9:
            raise ValueError(f"CostConfig.point_weights needs 9 entries, got {len(self.point_weights)}")
        if self.action_weight < 0:
            raise ValueError(f"CostConfig.action_weight must be >= 0, got {self.action_weight}")


def ramp_multiplier(ramp: Ramp, T: int, final_mult: float = 1.0) -> np.ndarray:
    """Time ramp ``r [T]`` of a cost term (float64 NumPy; static under jit).

    ``constant``: 1; ``linear``: ``(t+1)/T``; ``quadratic``: ``((t+1)/T)^2``;
    ``final_only``: 0 except 1 at ``t = T-1``; then ``r[T-1] *= final_mult``.
    """
    t = np.arange(1, T + 1, dtype=np.float64) / T
    if ramp == "constant":
        r = np.ones(T)
    elif ramp == "linear":
        r = t
    elif ramp == "quadratic":
        r = t**2
    elif ramp == "final_only":
        r = np.zeros(T)
        r[-1] = 1.0
    else:
        raise ValueError(f"ramp must be one of {RAMPS}, got {ramp!r}")
    r = r.copy()
    r[-1] *= final_mult
    return r


def point_indices(point_index, dX: int) -> np.ndarray:
    """The 9 state indices ``[9]`` (int32) of the end-effector points, from a slice or a sequence.

    int32 in both JAX modes: with JAX 0.10.2, indexing with an int64 NumPy array inside a
    function jitted under ``jax.enable_x64`` leaves a cached index computation behind that then
    fails in float32 mode (``lax.add requires arguments to have the same dtypes, got int64,
    int32``; ``tests/test_cost.py::test_point_indices_survive_a_float64_jit``)."""
    idx = np.arange(dX)[point_index] if isinstance(point_index, slice) else np.asarray(point_index, dtype=np.int64)
    if idx.shape != (9,):
        raise ValueError(f"point_index must select 9 state entries (3 points x 3), selects {idx.shape}")
    if idx.min() < 0 or idx.max() >= dX:
        raise ValueError(f"point_index {idx.tolist()} out of range for dX={dX}")
    return idx.astype(np.int32)


def _term_weights(config: CostConfig, T: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step weights ``(w_l2 [T], w_l1 [T], alpha [n_terms])`` combined over terms."""
    rl2 = sum((term.l2 * ramp_multiplier(term.ramp, T, term.final_mult) for term in config.terms), np.zeros(T))
    rl1 = np.stack([term.l1 * ramp_multiplier(term.ramp, T, term.final_mult) for term in config.terms])
    alphas = np.array([term.alpha for term in config.terms])
    return rl2, rl1, alphas


def _axis_points(p9: jax.Array) -> jax.Array:
    """``[6]``: ``p0`` and ``p0 + r z_tool`` from the three tool points ``p9 [9]`` (``CostConfig.points``)."""
    p0, p1, p2 = p9[0:3], p9[3:6], p9[6:9]
    a, b = p1 - p0, p2 - p0
    return jnp.concatenate([p0, p0 + jnp.cross(a, b) / jnp.sqrt(jnp.sum(a * a))])


def make_target_cost(config: CostConfig, point_index, dX: int, T: int):
    """Build the step cost with the target as an argument: ``l(x, u, t, target_x [dX], u_ref=None) -> scalar``.

    For several initial conditions whose goals differ (the train step vmaps over them).
    ``u_ref [dU]`` is the action the penalty is measured from (``None``: zero); the caller
    picks it by ``config.action_ref``.
    """
    idx = point_indices(point_index, dX)
    wp = np.ones(9) if config.point_weights is None else np.asarray(config.point_weights, dtype=np.float64)
    rl2, rl1, alphas = _term_weights(config, T)
    wu = config.action_weight
    axis = config.points == "axis"

    def step_cost(x, u, t, target_x, u_ref=None):
        dtype = x.dtype
        if u_ref is not None and jnp.shape(u_ref) != jnp.shape(u):
            raise ValueError(f"u_ref: expected the action's shape {jnp.shape(u)}, got {jnp.shape(u_ref)}")
        du = u if u_ref is None else u - jnp.asarray(u_ref, u.dtype)
        if axis:
            d = _axis_points(x[idx]) - _axis_points(jnp.asarray(target_x, dtype)[idx])
            dd = 1.5 * jnp.sum(d * d)
        else:
            d = jnp.asarray(wp, dtype) * (x[idx] - jnp.asarray(target_x, dtype)[idx])
            dd = jnp.sum(d * d)
        l2_part = 0.5 * jnp.asarray(rl2, dtype)[t] * dd
        l1_part = jnp.sum(jnp.asarray(rl1, dtype)[:, t] * jnp.sqrt(jnp.asarray(alphas, dtype) + dd))
        return l2_part + l1_part + 0.5 * wu * jnp.sum(du * du)

    return step_cost


def make_step_cost(config: CostConfig, target_x, point_index, T: int, u_ref=None):
    """Build the step cost ``l(x [dX], u [dU], t int) -> scalar`` for one environment.

    Args:
      config: the cost configuration.
      target_x: ``[dX]`` goal state; its ``point_index`` entries are the target points.
      point_index: where the 9 point coordinates sit in ``x`` (slice or sequence).
      T: horizon (for the ramps).
      u_ref: ``[dU]`` action the penalty is measured from, or ``None`` (zero); see
        ``CostConfig.action_ref``.

    Returns:
      ``step_cost(x [dX], u [dU], t) -> scalar``, pure and differentiable.
    """
    target_x = np.asarray(target_x)
    cost = make_target_cost(config, point_index, target_x.shape[-1], T)
    u_ref = None if u_ref is None else np.asarray(u_ref)
    return lambda x, u, t: cost(x, u, t, target_x, u_ref)


def trajectory_costs(step_cost, x, u):
    """Per-step costs ``[..., T]`` of trajectories ``x [..., T, dX]``, ``u [..., T, dU]``."""
    T = x.shape[-2]
    ts = jnp.arange(T)
    f = jax.vmap(step_cost, in_axes=(0, 0, 0))
    for _ in range(x.ndim - 2):
        f = jax.vmap(f, in_axes=(0, 0, None))
    return f(x, u, ts)


def quadratic_expansion(step_cost, x, u, weights=None) -> tuple[QuadraticCost, jax.Array, jax.Array]:
    """Second-order expansion of the cost along samples, averaged over samples.

    About each sample ``y_s = [x_{s,t}; u_{s,t}]`` the exact expansion is
    ``l(y) ~= l_s + g_s'(y - y_s) + 1/2 (y - y_s)' H_s (y - y_s)``, i.e.
    ``1/2 y' H_s y + y'(g_s - H_s y_s) + (l_s - g_s'y_s + 1/2 y_s' H_s y_s)``; ``H_s`` and
    ``g_s`` come from ``jax.hessian`` / ``jax.grad`` (vmapped over samples and time) and the
    three coefficients are averaged over the ``N`` samples.

    Args:
      step_cost: ``l(x [dX], u [dU], t) -> scalar`` (e.g. from ``make_step_cost``).
      x: ``[N, T, dX]`` sampled states.
      u: ``[N, T, dU]`` sampled actions.
      weights: optional ``[N]`` sample weights of the average, or a function
        ``costs [N, T] -> weights [N]`` (the MDGPS train step's outlier rule); a sample of
        weight 0 is left out whatever it holds (``vicjax._linalg.sample_mean``).

    Returns:
      ``(QuadraticCost(Cm [T, dX+dU, dX+dU], cv [T, dX+dU]), cc [T], costs [N, T])`` with
      ``costs`` the actual per-sample step costs (of every sample).
    """
    dims = check_shape("x", x, ("N", "T", "dX"))
    check_shape("u", u, ("N", "T", "dU"), dims)
    dX = x.shape[-1]
    T = x.shape[1]

    def l_y(y, t):
        return step_cost(y[:dX], y[dX:], t)

    y = jnp.concatenate([x, u], axis=-1)
    ts = jnp.arange(T)
    over_t = lambda f: jax.vmap(jax.vmap(f, in_axes=(0, 0)), in_axes=(0, None))  # noqa: E731
    ls = over_t(l_y)(y, ts)
    gs = over_t(jax.grad(l_y))(y, ts)
    Hs = over_t(jax.hessian(l_y))(y, ts)
    Hs = 0.5 * (Hs + jnp.swapaxes(Hs, -1, -2))
    Hy = jnp.einsum("ntij,ntj->nti", Hs, y)
    cv = gs - Hy
    cc = ls - jnp.sum(gs * y, -1) + 0.5 * jnp.sum(y * Hy, -1)
    w = weights(ls) if callable(weights) else weights
    mean = lambda a: sample_mean(a, w)  # noqa: E731
    return QuadraticCost(Cm=mean(Hs), cv=mean(cv)), mean(cc), ls


__all__ = [
    "ACTION_REFS",
    "COST_POINTS",
    "CostConfig",
    "PointCostTerm",
    "make_step_cost",
    "make_target_cost",
    "point_indices",
    "quadratic_expansion",
    "ramp_multiplier",
    "trajectory_costs",
]
