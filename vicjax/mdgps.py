"""Mirror-descent guided policy search, composed into one jit-compiled train step.

The paper's Algorithm 1 (Luo et al. 2019): each iteration trains the local
linear-Gaussian controllers with the KL-constrained iLQG C-step (the action is the
operational-space wrench, or joint torques for the baseline: the environment decides),
then trains the force-aware network by MDGPS (Montgomery & Levine 2016). One call of
``train_step(state, key)`` is one iteration, as the reference GPS code runs it, for ``M``
initial conditions at once::

    1. rollouts       N samples per condition from the local controllers (env.rollout)
    2. cost           exact quadratic expansion along the samples   (vicjax.cost)
    3. dynamics       ring buffer -> GMM prior refit -> per-step NIW fit  (vicjax.dynamics)
    4. (iteration 0)  S-step: catch the network up to the initial controllers
    5. linearise      the network along the samples: p_ref = N(K x + k, S)
                      (traj_opt: p_ref = the previous local controller)
    6. step size      Laplace rule: new_mult = pred / (2 max(1e-4, pred - act))
    7. C-step         KL(p || p_ref) <= base_kl_step * step_mult * T   (vicjax.ilqg)
    8. S-step         Adam on the precision-weighted KL loss, minibatches in lax.scan (on the
                      last ``sstep_replay`` iterations' S-step data, each with its own targets)

S-step (Montgomery & Levine 2016). With the new local controllers
``p_i(u | x_t) = N(K_t x_t + k_t, S_t)`` and their precisions ``P_t = S_t^-1``, the network
mean ``mu_theta`` is fitted to every sample ``b = (condition, rollout, t)`` of the
iteration by Adam on::

    L(theta) = 1/(2B) sum_b (u_b - mu_theta(o_b))' P_b (u_b - mu_theta(o_b)) + 1/2 wd sum W^2,

``u_b = K_t x_b + k_t``, which is ``KL(pi_theta || p_i)`` averaged over the samples up
to terms constant in ``theta`` (``vicjax.policy.kl_loss``). The network's covariance is
not learned: ``var_j = 1 / mean_b(P_b,jj)``. Defaults: ``sgd_steps = 3000``, minibatch
25, learning rate 1e-3, weight decay ``wd = 1e-4``.

Step size (the reference's "classic" rule). The C-step's bound is
``eps = base_kl_step * step_mult * T``. With Laplace estimates (:func:`laplace_cost`)
``prev`` of the previous reference controller under the previous dynamics and cost
expansion, ``pred`` of the previous C-step's output under the same, and ``act`` of the
current reference under the current fit::

    new_mult  = clip(pred_imp / (2 max(1e-4, pred_imp - act_imp)), 0.1, 5),
    step_mult <- clip(step_mult * new_mult, min_step_mult, max_step_mult),

``pred_imp = prev - pred``, ``act_imp = prev - act``: the step grows when the actual
improvement matches the predicted one and shrinks when it falls short. Defaults (the
reference's MDGPS example): ``base_kl_step = 1``, ``step_mult`` starts at 1 and stays in
``[0.5, 3]`` (the reference library: ``base_kl_step = 0.2``, ``[0.01, 10]``).

All of it is one ``jax.jit`` program (no host round trips; ``lax.cond`` for the
iteration-0 step), compiled once for a given configuration and environment, and
``jax.vmap``-able over seeds (batched ``TrainState`` and keys). It traces with
``jax.default_matmul_precision("highest")``: on an NVIDIA GPU JAX's default float32
matmul is TF32, too coarse for the cost expansion, the policy linearisation and the
physics (the S-step's network training included, a small cost at these sizes).

Choices, where the reference leaves room:

- Local controllers start (``init_local_controllers``) as the reference's ``init_pd``:
  ``u = K0 (x - x0) + u0`` with ``(K0, u0) = env.init_controller(cond)`` when the
  environment provides it (a PD-like stabilising gain about the start), else zero gains
  and zero action (the MJX tasks hold their pose under the weak position loop), with
  covariance ``init_var * I`` (reference: ~1).
- Policy linearisation (``linearise_policy``): the reference's per-step prior-regularised
  regression of the network's mean actions on the state (``conditional_gaussian_core``
  of ``vicjax.dynamics``), plus the network's covariance ``diag(var)``. The reference's
  prior is a second GMM over ``(x, pi(x))``; here the network is differentiable, so the
  prior is the network's own first-order expansion: a normal-inverse-Wishart prior whose
  conditional mean gain is the sample-averaged Jacobian ``d mu / d x`` and whose state
  scatter is the condition's pooled diagonal state variance (strength
  ``policy_prior_strength``). With 4 samples and 32+ state dimensions, the data fix the
  gain only in the sampled directions; the prior fills in the others with the exact
  local gain instead of shrinking them to zero.
- Step size: ``prev``, ``pred`` and ``act`` include the cost expansion's constant;
  ``prev`` and ``pred`` are computed at the end of an iteration and carried as two
  scalars per condition.
- Goal-relative network (``PolicyConfig.goal_relative``, off by default): the network is
  trained on ``x - x*(cond)``, its condition's goal state subtracted (as the paper's GPS
  framework measures the end-effector points from their targets); its linearisation is
  still a controller of the absolute state. ``GoalRelative`` binds a network or a local
  controller to a goal (``retarget`` moves it), so a controller told of a moved goal acts
  on the state relative to the new one.
- A C-step that finds no positive-definite controller (``info.ok`` False) or returns
  non-finite values keeps the previous local controller and eta; ``metrics['cstep_ok']``
  says so (never silent).

References:
  Levine & Abbeel, "Learning neural network policies with guided policy search under
  unknown dynamics", NIPS 2014. Montgomery & Levine, "Guided policy search via
  approximate mirror descent", NIPS 2016. Luo et al., ICRA 2019, Sec. IV-D, Alg. 1.

Example:
  >>> import jax
  >>> from vicjax.envs import LinearPointMass
  >>> from vicjax.mdgps import MDGPSConfig, make_train
  >>> env = LinearPointMass(T=20)
  >>> init, step = make_train(MDGPSConfig(sgd_steps=50), env)
  >>> state = init(jax.random.key(0))
  >>> state, metrics = step(state, jax.random.key(1))
  >>> sorted(metrics)[:3]
  ['cost_mean', 'cost_samples', 'cstep_ok']
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from vicjax import dynamics as dyn_lib
from vicjax import ilqg
from vicjax._checks import check_shape, check_tree_finite
from vicjax._linalg import full_precision, sample_mean
from vicjax.cost import CostConfig, make_target_cost, quadratic_expansion
from vicjax.dynamics import DynamicsPrior, NIWPrior, TransitionBuffer
from vicjax.policy import PolicyConfig, PolicyParams, fit_standardisation, init_policy, kl_loss, make_net, make_policy_fn, policy_mean
from vicjax.types import HasRolloutInfo, LinearGaussianDynamics, LinearGaussianPolicy, QuadraticCost, Samples

Algorithm = Literal["mdgps", "traj_opt"]


# ------------------------------------------------------------------------------ configuration


@dataclasses.dataclass(frozen=True)
class MDGPSConstants:
    """The algorithm's rarely changed constants, with the reference GPS code's defaults (hashable).

    Attributes:
      base_kl_step: the C-step's KL bound is ``base_kl_step * step_mult * T``
        (reference library 0.2, its MDGPS examples 1.0; here 1.0).
      init_step_mult, min_step_mult, max_step_mult: the step multiplier's start and clip
        (reference MDGPS example: 1 in [0.5, 3]; the library: [0.01, 10]).
      init_eta: first eta probe of the C-step (warm-started afterwards; 1.0).
      init_var: initial local controller variance (reference ~1).
      init_action_std: ``None`` or ``dU`` per-action scales ``s``: the initial controller's
        covariance is ``init_var * diag(s^2)`` (the reference's ``init_gains`` role: the
        exploration noise in the action's own units, e.g. newtons vs newton-metres).
        ``None``: the environment's ``action_std`` (MJX ``opspace``: 0.3 N, 0.03 N m), or
        ones (the reference's unit variance) for an environment without one.
      batch_size: S-step minibatch (reference 25).
      learning_rate: Adam learning rate of the S-step (reference 1e-3).
      prior_strength: dynamics prior strength (reference 1.0).
      policy_prior: the prior of the policy linearisation: ``"pooled"`` (default: one
        Gaussian of ``[x; mu]`` over all samples and steps, a one-cluster version of the
        reference's GMM policy prior, ``pooled_policy_prior``), ``"jacobian"`` (the network's
        own first-order expansion, ``policy_prior``) or ``"none"`` (plain regression).
      policy_prior_strength: its strength (1.0).
      ref_fallback_ratio: MDGPS safeguard (not in the reference): where the linearised
        network's Laplace cost under the new dynamics exceeds this multiple of the previous
        local controller's (a linearisation that extrapolates badly off the samples makes the
        C-step's KL ball around it useless: the cost can grow by 10^3 in one iteration on
        ``peg``), that condition's C-step is taken against the previous local controller
        instead (a trajectory-optimisation step) and the step multiplier is left unchanged;
        ``metrics["ref_fallback"]`` counts it. ``inf`` disables the safeguard (2.0).
    """

    base_kl_step: float = 1.0
    init_step_mult: float = 1.0
    min_step_mult: float = 0.5
    max_step_mult: float = 3.0
    init_eta: float = 1.0
    init_var: float = 1.0
    init_action_std: tuple[float, ...] | None = None
    batch_size: int = 25
    learning_rate: float = 1e-3
    prior_strength: float = 1.0
    policy_prior: Literal["jacobian", "pooled", "none"] = "pooled"
    policy_prior_strength: float = 1.0
    ref_fallback_ratio: float = 2.0

    def __post_init__(self):
        for name in ("base_kl_step", "init_step_mult", "min_step_mult", "max_step_mult", "init_eta", "init_var",
                     "learning_rate", "prior_strength"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MDGPSConstants.{name} must be > 0, got {getattr(self, name)}")
        if not self.min_step_mult <= self.init_step_mult <= self.max_step_mult:
            raise ValueError("MDGPSConstants: need min_step_mult <= init_step_mult <= max_step_mult")
        if self.batch_size < 1:
            raise ValueError(f"MDGPSConstants.batch_size must be >= 1, got {self.batch_size}")
        if self.init_action_std is not None and not all(float(v) > 0 for v in self.init_action_std):
            raise ValueError(f"MDGPSConstants.init_action_std must be positive, got {self.init_action_std}")
        if not self.ref_fallback_ratio > 1:
            raise ValueError(f"MDGPSConstants.ref_fallback_ratio must be > 1 (inf disables it), got {self.ref_fallback_ratio}")
        if self.policy_prior not in ("jacobian", "pooled", "none"):
            raise ValueError(f"MDGPSConstants.policy_prior must be jacobian, pooled or none, got {self.policy_prior!r}")
        if self.policy_prior_strength < 0:
            raise ValueError(f"MDGPSConstants.policy_prior_strength must be >= 0, got {self.policy_prior_strength}")


@dataclasses.dataclass(frozen=True)
class MDGPSConfig:
    """Hyperparameters of a GPS run (hashable: it is static under jit).

    Attributes:
      algorithm: ``"mdgps"`` (network + local controllers; the paper) or ``"traj_opt"``
        (iLQG alone: the C-step against the previous local controller, no network).
      num_samples: rollouts per condition and iteration (paper: 4).
      cost: the cost (``vicjax.cost.CostConfig``).
      policy: the network (``vicjax.policy.PolicyConfig``).
      sgd_steps: Adam steps per S-step (reference: a few thousand).
      sstep_replay: iterations of S-step data the network trains on: the current
        iteration's samples with the new local controllers' targets and precisions, plus
        the ``sstep_replay - 1`` previous iterations' samples with the targets and
        precisions of their own iteration's controllers (a ring buffer in
        ``TrainState.replay``). ``1`` (the default) is the reference: current samples
        only. Not in the reference; the MJX jobs use 10 (``vicjax.jobs``): with 4 rollouts
        of a 32-D state per iteration, the current samples alone leave the network's
        feedback off the samples unconstrained (on ``peg`` about 1 in 5 of its mean-action
        trials went unstable). Replay's lag costs on the linear test system (1.09x the LQR
        optimum after 12 iterations instead of 1.01x), hence not the default.
      buffer_size: rollouts per condition kept for the dynamics prior (reference ~20).
      max_clusters, min_samples_per_cluster: GMM size rule of the dynamics prior.
      em_iters: EM iterations per prior refit (at most).
      cstep_max_rounds: rounds of the C-step's eta search.
      outlier_factor: runaway-sample rejection (not in the reference; ``0``, the default,
        is off): a sample whose total cost is not finite or exceeds ``outlier_factor``
        times the median of its condition's samples of the iteration (``outlier_mask``)
        is left out of everything the iteration learns from: the cost expansion, the
        dynamics fit and its prior's responsibilities, the transition buffer (so the GMM
        prior never sees it), the policy linearisation and the S-step (its rows get a zero
        precision, which also keeps it out of the S-step replay); it still counts in the
        reported costs and success. ``metrics["rejected"]`` counts such samples. A runaway
        is a sample whose controller loop went unstable or whose part a contact kicked off:
        its states are far from every other sample, so one of four wrecks the fit of the
        next controllers. ``0`` runs the same weighted code with every sample kept, so an
        iteration that rejects nothing computes what ``0`` does; bit for bit where XLA
        compiles the two programs alike (the linear test system, ``tests/test_mdgps.py``),
        not on the MJX tasks, whose physics rounds differently (~1e-8) in two different
        programs, which the contacts amplify. Must be ``0`` or ``> 1``.
      constants: the rarely changed constants (``MDGPSConstants``, the reference's defaults).
    """

    algorithm: Algorithm = "mdgps"
    num_samples: int = 4
    cost: CostConfig = dataclasses.field(default_factory=CostConfig)
    policy: PolicyConfig = dataclasses.field(default_factory=PolicyConfig)
    sgd_steps: int = 3000
    sstep_replay: int = 1
    buffer_size: int = 20
    max_clusters: int = 20
    min_samples_per_cluster: int = 40
    em_iters: int = 100
    cstep_max_rounds: int = 12
    outlier_factor: float = 0.0
    constants: MDGPSConstants = dataclasses.field(default_factory=MDGPSConstants)

    def __post_init__(self):
        if self.algorithm not in ("mdgps", "traj_opt"):
            raise ValueError(f"MDGPSConfig.algorithm must be 'mdgps' or 'traj_opt', got {self.algorithm!r}")
        if self.num_samples < 2:
            raise ValueError(f"MDGPSConfig.num_samples must be >= 2 (a Gaussian fit needs 2 rollouts), got {self.num_samples}")
        for name in ("sgd_steps", "sstep_replay", "buffer_size", "max_clusters", "min_samples_per_cluster", "em_iters",
                     "cstep_max_rounds"):
            if getattr(self, name) < 1:
                raise ValueError(f"MDGPSConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not (self.outlier_factor == 0 or self.outlier_factor > 1):
            raise ValueError(f"MDGPSConfig.outlier_factor must be 0 (off) or > 1 (a multiple of the median sample "
                             f"cost), got {self.outlier_factor}")

    @property
    def uses_network(self) -> bool:
        """Whether a network policy is trained (MDGPS)."""
        return self.algorithm == "mdgps"


class TrainState(NamedTuple):
    """Everything that changes across GPS iterations (a pytree; leading axis M = conditions).

    Attributes:
      iteration: ``[]`` int32, completed iterations.
      key: PRNG key of the state's own stream (S-step minibatch order, GMM seeding);
        advanced every iteration. Rollout noise comes from ``train_step``'s ``key``.
      conditions: the ``M`` initial conditions, stacked (env-specific pytree).
      local: ``LinearGaussianPolicy`` with leaves ``[M, T, ...]``: the local controllers.
      eta: ``[M]`` last C-step multipliers (warm start).
      step_mult: ``[M]`` step-size multipliers.
      prev_obj: ``[M]`` Laplace cost of the last ``p_ref`` (step rule's baseline).
      pred_obj: ``[M]`` Laplace cost predicted for the last C-step output.
      buffer: ``TransitionBuffer`` per condition (``[M, buffer_size, T, .]``).
      dyn_prior: ``DynamicsPrior`` per condition.
      policy: ``PolicyParams`` of the network (``None`` for ``traj_opt``).
      opt_state: Adam state of the network (``None`` for ``traj_opt``).
      replay: the S-step's ring buffer ``(x [R, B, dX], ft [R, B, 6], u_target [R, B, dU],
        prec [R, B, dU, dU])`` of the last ``R = MDGPSConfig.sstep_replay`` iterations
        (``B = M N T``; slot ``i % R`` holds iteration ``i``, ``vicjax.mdgps.replay_add``);
        ``None`` for ``R = 1`` and ``traj_opt``.
    """

    iteration: jax.Array
    key: jax.Array
    conditions: Any
    local: LinearGaussianPolicy
    eta: jax.Array
    step_mult: jax.Array
    prev_obj: jax.Array
    pred_obj: jax.Array
    buffer: TransitionBuffer
    dyn_prior: DynamicsPrior
    policy: PolicyParams | None
    opt_state: Any
    replay: Any = None


# ------------------------------------------------------------------------------ controllers


def lg_policy_fn(params: LinearGaussianPolicy, x_t, ft_t, t, eps_t):
    """The local controller as an environment policy: ``u = K_t x + k_t + chol_t eps``."""
    del ft_t
    return params.K[t] @ x_t + params.k[t] + params.chol[t] @ eps_t


def network_policy_fn(config: MDGPSConfig, env) -> Callable:
    """The network as an environment policy: ``u = mu(x, ft) + sqrt(var) eps`` (params: ``PolicyParams``)."""
    return make_policy_fn(config.policy, env.dU)


class GoalRelative(NamedTuple):
    """A controller bound to a goal: it runs its inner policy on ``x - goal + origin``.

    Attributes:
      params: the inner policy's parameters (``PolicyParams``, ``LinearGaussianPolicy``, ...).
      origin: ``[dX]`` the goal state the inner policy acts about: zeros for a network trained
        on goal-relative states (``PolicyConfig.goal_relative``), the training condition's
        goal state for a local controller (its gains act on the absolute state).
      goal: ``[dX]`` the goal state of the condition it runs on (``goal_state``; see
        ``retarget``). ``goal == origin`` runs the inner policy unchanged.
    """

    params: Any
    origin: jax.Array
    goal: jax.Array


def goal_relative_fn(policy_fn: Callable) -> Callable:
    """``policy_fn`` for ``GoalRelative`` parameters:
    ``fn(p, x [dX], ft, t, eps) = policy_fn(p.params, x - p.goal + p.origin, ft, t, eps)``."""

    def fn(p: GoalRelative, x_t, ft_t, t, eps_t):
        return policy_fn(p.params, x_t - p.goal.astype(x_t.dtype) + p.origin.astype(x_t.dtype), ft_t, t, eps_t)

    return fn


def goal_state(env, cond) -> jax.Array:
    """``[dX]`` the goal state of condition ``cond``: ``env.target_x_for(cond)`` (the MJX
    tasks: ``q*``, zero velocities, target points; jittable)."""
    return env.target_x_for(cond)


def retarget(params, goal) -> Any:
    """``params`` bound to the goal state ``goal [dX]`` if it is ``GoalRelative``, else
    unchanged (so callers may retarget any controller's parameters; jittable)."""
    if isinstance(params, GoalRelative):
        return params._replace(goal=jnp.asarray(goal, params.goal.dtype))
    return params


def init_local_controller(env, cond, T: int, init_var: float, action_std=None) -> LinearGaussianPolicy:
    """The reference's initial controller for one condition: ``u = K0 (x - x0) + u0``, cov ``init_var S^2``.

    ``(K0 [dU, dX], u0 [dU]) = env.init_controller(cond)`` if the environment has it, else
    zero gains and zero action. ``x0 = env.x0_mean(cond)``. ``S = diag(action_std)``
    (``[dU]``; default: the environment's ``action_std`` where it has one, else ones).

    Returns:
      ``LinearGaussianPolicy`` with leaves ``[T, ...]``.
    """
    x0 = jnp.asarray(env.x0_mean(cond))
    dtype = x0.dtype
    K0, u0 = env.init_controller(cond)
    K0, u0 = jnp.asarray(K0, dtype), jnp.asarray(u0, dtype)
    if action_std is None:
        action_std = env.action_std
    std = jnp.ones((env.dU,), dtype) if action_std is None else jnp.asarray(action_std, dtype)
    if std.shape != (env.dU,):
        raise ValueError(f"action_std needs {env.dU} entries (one per action), got shape {tuple(std.shape)}")
    var = init_var * std**2
    K = jnp.broadcast_to(K0, (T, env.dU, env.dX))
    k = jnp.broadcast_to(u0 - K0 @ x0, (T, env.dU))
    cov = jnp.broadcast_to(jnp.diag(var), (T, env.dU, env.dU))
    chol = jnp.broadcast_to(jnp.diag(jnp.sqrt(var)), (T, env.dU, env.dU))
    inv = jnp.broadcast_to(jnp.diag(1.0 / var), (T, env.dU, env.dU))
    return LinearGaussianPolicy(K, k, cov, chol, inv)


def make_lg_policy(K, k, cov) -> LinearGaussianPolicy:
    """``LinearGaussianPolicy`` from ``K [T,dU,dX]``, ``k [T,dU]``, ``cov [T,dU,dU]`` (Cholesky and precision filled in; jit-safe)."""
    cov = 0.5 * (cov + jnp.swapaxes(cov, -1, -2))
    chol = jnp.linalg.cholesky(cov)
    eye = jnp.broadcast_to(jnp.eye(cov.shape[-1], dtype=cov.dtype), cov.shape)
    inv = jax.scipy.linalg.cho_solve((chol, True), eye)
    return LinearGaussianPolicy(K, k, cov, chol, 0.5 * (inv + jnp.swapaxes(inv, -1, -2)))


# ------------------------------------------------------------------------------ algorithm steps


def laplace_cost(policy: LinearGaussianPolicy, dynamics: LinearGaussianDynamics, cost: QuadraticCost, cc) -> jax.Array:
    """Laplace estimate of ``E[sum_t l_t]`` of ``policy`` under ``dynamics``, constant ``cc [T]`` included."""
    traj = ilqg._forward(dynamics, policy)
    return ilqg._expected_cost(cost, traj) + jnp.sum(cc)


def new_mult(predicted_improvement, actual_improvement, min_mult=0.1, max_mult=5.0) -> jax.Array:
    """The reference's step-size multiplier from a quadratic model of the improvement.

    ``clip(pred / (2 max(1e-4, pred - act)), min_mult, max_mult)``, where ``pred`` and
    ``act`` are the predicted and actual decreases of the expected cost (Laplace
    estimates: previous cost minus predicted / actual new cost).

    Args:
      predicted_improvement: scalar (or array, element-wise).
      actual_improvement: scalar (or array).
      min_mult, max_mult: the clip (reference: 0.1, 5).

    Returns:
      The multiplier, same shape as the inputs.
    """
    pred = jnp.asarray(predicted_improvement)
    act = jnp.asarray(actual_improvement)
    m = pred / (2.0 * jnp.maximum(1e-4, pred - act))
    return jnp.clip(m, min_mult, max_mult)


def update_step_mult(
    step_mult, predicted_improvement, actual_improvement, *, min_mult=0.1, max_mult=5.0,
    min_step_mult=0.01, max_step_mult=10.0,
) -> jax.Array:
    """``clip(step_mult * new_mult(pred, act), min_step_mult, max_step_mult)``.

    The C-step's target is then ``kl_step = base_kl_step * step_mult * T``.

    Args:
      step_mult: current multiplier (scalar or array).
      predicted_improvement, actual_improvement: see :func:`new_mult`.
      min_mult, max_mult: :func:`new_mult`'s clip.
      min_step_mult, max_step_mult: the step multiplier's clip (reference 0.01, 10;
        the MDGPS example uses 0.5, 3).

    Returns:
      The new step multiplier.
    """
    m = new_mult(predicted_improvement, actual_improvement, min_mult, max_mult)
    return jnp.clip(jnp.asarray(step_mult) * m, min_step_mult, max_step_mult)


def step_size(step_mult, prev_obj, pred_obj, actual_obj, min_step_mult: float, max_step_mult: float) -> jax.Array:
    """The Laplace step-size rule (reference "classic"): new ``step_mult``.

    ``pred = prev_obj - pred_obj``, ``act = prev_obj - actual_obj``,
    ``step_mult * clip(pred / (2 max(1e-4, pred - act)), 0.1, 5)`` clipped to
    ``[min_step_mult, max_step_mult]`` (:func:`update_step_mult`).
    """
    return update_step_mult(step_mult, prev_obj - pred_obj, prev_obj - actual_obj,
                            min_step_mult=min_step_mult, max_step_mult=max_step_mult)


def c_step(dynamics, cost, ref_policy, prev_local, kl_step, eta, max_rounds: int = 12, max_kl_ratio: float = 3.0):
    """KL-constrained iLQG with a safe fallback (one condition; vmap over conditions).

    Calls ``vicjax.ilqg.update_with_info`` (which already raises eta past non-PD ``Quu``).
    If it reports no positive-definite controller, any leaf is non-finite, or the
    controller's KL exceeds ``max_kl_ratio * kl_step`` (an eta search that did not get
    near the bound), the previous controller ``prev_local`` and ``eta`` are kept and
    ``ok`` is False.

    Returns:
      ``(local, eta, info, ok)``.
    """
    new, info = ilqg.update_with_info(dynamics, cost, ref_policy, kl_step, eta, max_rounds=max_rounds)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree.leaves(new)]))
    # a search that ended far outside the trust region (seen on peg: KL 2.5e5 for a bound of 50)
    # is no step at all: keep the previous controller
    ok = info.ok & finite & jnp.isfinite(info.kl) & (info.kl <= max_kl_ratio * kl_step)
    local = jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, prev_local)
    return local, jnp.where(ok, info.eta, eta), info, ok


def select_reference(ref: LinearGaussianPolicy, prev_local: LinearGaussianPolicy, ref_cost, prev_cost, ratio: float):
    """The C-step's reference for one condition (``MDGPSConstants.ref_fallback_ratio``).

    Args:
      ref: the linearised network ``[T, ...]``; prev_local: the previous local controller.
      ref_cost, prev_cost: their Laplace costs ``[]`` under the current dynamics and cost.
      ratio: fall back where ``ref_cost > ratio * |prev_cost|`` or ``ref_cost`` is not finite.

    Returns:
      ``(reference, its cost, fell_back [] bool)``.
    """
    fallback = ~(ref_cost <= ratio * jnp.abs(prev_cost))  # NaN counts as worse
    chosen = jax.tree.map(lambda r, p: jnp.where(fallback, p, r), ref, prev_local)
    return chosen, jnp.where(fallback, prev_cost, ref_cost), fallback


def outlier_mask(costs: jax.Array, factor: float | jax.Array) -> jax.Array:
    """Which samples of one condition an iteration learns from (``MDGPSConfig.outlier_factor``).

    Args:
      costs: ``[N]`` total costs of the condition's samples (non-negative, as every vicjax
        cost is).
      factor: the multiple of the median cost beyond which a sample is a runaway (> 1).

    Returns:
      ``keep [N]`` bool: finite and ``<= factor * median`` (the median of the finite
      costs). Where fewer than two samples would be kept (a fit needs two) all are kept.
    """
    finite = jnp.isfinite(costs)
    med = jnp.nanmedian(jnp.where(finite, costs, jnp.nan))
    keep = finite & (costs <= factor * med)
    return jnp.where(jnp.sum(keep.astype(jnp.int32)) >= 2, keep, jnp.ones_like(keep))


def policy_prior(jac, x, mu, strength, var_floor: float = 1e-6, weights=None) -> NIWPrior:
    """The Jacobian NIW prior of the policy linearisation (one condition).

    Args:
      jac: ``[N, T, dU, dX]`` network Jacobians ``d mu / d x`` at the samples.
      x: ``[N, T, dX]`` states; mu: ``[N, T, dU]`` network mean actions.
      strength: ``m = n0``.
      weights: optional ``[N]`` sample weights of the means (``vicjax._linalg.sample_mean``).

    Returns:
      ``NIWPrior`` over ``[x; u]`` (``T`` steps): ``mu0 = [mean x_t; mean mu_t]``,
      ``Phi = n0 [[Sx, Sx Kj'], [Kj Sx, Kj Sx Kj' + floor I]]`` with ``Kj = mean_n jac``,
      ``Sx = diag(pooled variance of x over samples and steps) + floor``.
    """
    N, T, dX = x.shape
    dU = mu.shape[-1]
    Kj = sample_mean(jac, weights)
    if weights is None:
        sx = jnp.var(x.reshape(N * T, dX), 0) + var_floor
    else:
        xm = jnp.mean(sample_mean(x, weights), 0)
        dev = jnp.where(weights[:, None, None] > 0, x - xm, 0.0)
        sx = jnp.mean(sample_mean(dev * dev, weights), 0) + var_floor
    Sx = jnp.diag(sx)
    KS = Kj * sx[None, None, :]  # [T, dU, dX] = Kj Sx
    top = jnp.concatenate([jnp.broadcast_to(Sx, (T, dX, dX)), jnp.swapaxes(KS, -1, -2)], -1)
    bot = jnp.concatenate([KS, jnp.einsum("tux,tvx->tuv", KS, Kj) + var_floor * jnp.eye(dU, dtype=x.dtype)], -1)
    Phi = strength * jnp.concatenate([top, bot], -2)
    mu0 = jnp.concatenate([sample_mean(x, weights), sample_mean(mu, weights)], -1)
    s = jnp.full((T,), strength, x.dtype)
    return NIWPrior(mu0, Phi, s, s)


def pooled_policy_prior(x, mu, strength, var_floor: float = 1e-6, weights=None) -> NIWPrior:
    """A one-cluster version of the reference's GMM policy prior (one condition).

    The joint Gaussian of ``[x; mu]`` pooled over all samples and steps of the
    condition, as the same prior for every step: ``mu0`` its mean, ``Phi = strength * cov``
    (+ ``var_floor I``), ``m = n0 = strength``. It carries the network's total dependence
    on the state (through the F/T reading too), averaged over time. ``weights``: optional
    ``[N]`` sample weights (0 leaves a sample out).
    """
    N, T, dX = x.shape
    y = jnp.concatenate([x, mu], -1).reshape(N * T, -1)
    if weights is None:
        mean = jnp.mean(y, 0)
        d = y - mean
        cov = d.T @ d / (N * T)
    else:
        w = jnp.repeat(weights, T).astype(y.dtype)  # [N T], sample-major as y
        mean = sample_mean(y, w)
        d = jnp.where(w[:, None] > 0, y - mean, 0.0)
        cov = (d * w[:, None]).T @ d / jnp.sum(w)
    cov = cov + var_floor * jnp.eye(y.shape[-1], dtype=y.dtype)
    s = jnp.full((T,), strength, x.dtype)
    return NIWPrior(jnp.broadcast_to(mean, (T,) + mean.shape), strength * jnp.broadcast_to(cov, (T,) + cov.shape), s, s)


def linearise_policy(net, params: PolicyParams, x, ft, prior_strength: float, prior: str = "jacobian",
                     goal=None, weights=None) -> LinearGaussianPolicy:
    """Linear-Gaussian fit of the network along one condition's samples.

    Per step ``t``: prior-regularised regression (``vicjax.dynamics.conditional_gaussian_core``,
    ridge 1e-8 at ``t = 0`` only, as the reference) of ``mu(x, ft)`` on ``x`` under
    ``policy_prior``; then the network's covariance ``diag(var)`` is added to the
    residual covariance.

    Args:
      net: the Flax module; params: its ``PolicyParams``.
      x: ``[N, T, dX]``; ft: ``[N, T, 6]``.
      prior_strength: strength of the Jacobian prior (0: plain regression).
      goal: ``None``, or ``[dX]``: the network sees ``x - goal`` (``PolicyConfig.goal_relative``);
        the fit is still a controller of the absolute state ``x``.
      weights: optional ``[N]`` sample weights (0 leaves a sample out, whatever it holds;
        ``MDGPSConfig.outlier_factor``).

    Returns:
      ``LinearGaussianPolicy`` ``p_ref`` with leaves ``[T, ...]``.
    """
    N, T, dX = x.shape
    if weights is not None:
        x = jnp.where(weights[:, None, None] > 0, x, 0.0)
        ft = jnp.where(weights[:, None, None] > 0, ft, 0.0)
    shift = jnp.zeros((dX,), x.dtype) if goal is None else jnp.asarray(goal, x.dtype)
    mean = lambda xx, ff: policy_mean(net, params, xx - shift, ff)  # noqa: E731
    mu = mean(x, ft)
    niw = None
    if prior_strength > 0 and prior == "jacobian":
        jac = jax.vmap(jax.vmap(jax.jacfwd(mean)))(x, ft)
        niw = policy_prior(jac, x, mu, prior_strength, weights=weights)
    elif prior_strength > 0 and prior == "pooled":
        niw = pooled_policy_prior(x, mu, prior_strength, weights=weights)
    ridge = jnp.zeros((T,), x.dtype).at[0].set(1e-8)
    fit = dyn_lib.conditional_gaussian_core(x, mu, niw, ridge, weights)
    return make_lg_policy(fit.F, fit.f, fit.cov + jnp.diag(params.var))


def s_step_data(local: LinearGaussianPolicy, samples: Samples, goals=None, keep=None):
    """S-step targets from local controllers ``[M, T, ...]`` and samples ``[M, N, T, .]``.

    ``goals``: ``None``, or ``[M, dX]`` the conditions' goal states: the network's input is
    then ``x - goals[m]`` (``PolicyConfig.goal_relative``); the targets stay ``K_t x + k_t``.
    ``keep``: optional ``[M, N]`` bool: the rows of the other samples are zeros, precision
    too (``s_step_valid`` leaves them out).

    Returns:
      ``(x [B, dX], ft [B, 6], u_target [B, dU], prec [B, dU, dU])`` with ``B = M N T``:
      ``u_target = K_t x + k_t`` and ``prec = inv_cov_t`` (equal per-step weights, so the
      reference's weight normalisation leaves them unchanged).
    """
    u_tgt = jnp.einsum("mtux,mntx->mntu", local.K, samples.x) + local.k[:, None]
    M, N, T, dU = u_tgt.shape
    prec = jnp.broadcast_to(local.inv_cov[:, None], (M, N, T, dU, dU))
    flat = lambda a: a.reshape((M * N * T,) + a.shape[3:])  # noqa: E731
    x_in = samples.x if goals is None else samples.x - goals[:, None, None].astype(samples.x.dtype)
    ft = samples.ft
    if keep is not None:
        zero = lambda a: jnp.where(keep.reshape(M, N, *(1,) * (a.ndim - 2)), a, 0.0)  # noqa: E731
        x_in, ft, u_tgt, prec = zero(x_in), zero(ft), zero(u_tgt), zero(prec)
    return flat(x_in), flat(ft), flat(u_tgt), flat(prec)


def s_step_valid(data, valid=None):
    """``valid [B]`` of S-step ``data``: the rows with a non-zero precision (a local
    controller's precision is PD, so only rows zeroed by ``s_step_data(keep=...)`` or
    unwritten replay slots have none), and'ed with ``valid`` if given."""
    real = jnp.trace(data[3], axis1=-2, axis2=-1) > 0
    return real if valid is None else valid & real


def s_step(net, optimizer, params: PolicyParams, opt_state, data, key, steps: int, batch_size: int, weight_decay: float,
           valid=None):
    """Train the network on ``data = (x, ft, u_target, prec)`` (all ``[B, ...]``).

    As the reference: one shuffle, then ``steps`` Adam steps cycling through
    ``floor(B / batch_size)`` minibatches, inside ``lax.scan``; the loss is
    ``vicjax.policy.kl_loss``. Then the Gaussian head's variance:
    ``var_j = 1 / mean_b(prec_b,jj)``.

    Args:
      valid: optional ``[B]`` bool, which rows are data (the others are ignored: the
        shuffle puts them last and the minibatches cycle over the first
        ``max(1, floor(n_valid / batch_size))`` only; the variance and the returned loss
        are means over the valid rows). ``None``: all rows.

    Returns:
      ``(params, opt_state, loss)`` with ``loss`` the full-data loss after training.
    """
    x, ft, u_tgt, prec = data
    B = x.shape[0]
    bs = min(batch_size, B)
    if valid is None:
        order = jax.random.permutation(key, B)
        nb = B // bs
        w = None
    else:
        # a random order of the valid rows first, the invalid ones after them
        score = jnp.where(valid, jax.random.uniform(key, (B,)), 2.0)
        order = jnp.argsort(score)
        nb = jnp.maximum(jnp.sum(valid.astype(jnp.int32)) // bs, 1)
        w = valid.astype(x.dtype)
    batches = order[: (B // bs) * bs].reshape(B // bs, bs)

    def loss_fn(net_params, idx):
        return kl_loss(net, params._replace(net=net_params), x[idx], ft[idx], u_tgt[idx], prec[idx], weight_decay)

    def body(carry, i):
        p, o = carry
        loss, g = jax.value_and_grad(loss_fn)(p, batches[i % nb])
        updates, o = optimizer.update(g, o, p)
        return (optax.apply_updates(p, updates), o), loss

    (net_params, opt_state), _ = lax.scan(body, (params.net, opt_state), jnp.arange(steps))
    diag = jnp.diagonal(prec, axis1=-2, axis2=-1)
    mean_diag = jnp.mean(diag, 0) if w is None else jnp.sum(jnp.where(valid[:, None], diag, 0.0), 0) / jnp.sum(w)
    params = params._replace(net=net_params, var=1.0 / mean_diag)
    loss = kl_loss(net, params, x, ft, u_tgt, prec, weight_decay, weights=w)
    return params, opt_state, loss


def replay_add(replay, data, iteration):
    """Write one iteration's S-step ``data`` (``[B, ...]`` each) into the ring ``replay`` (``[R, B, ...]``).

    Args:
      replay: ``(x, ft, u_target, prec)`` with leaves ``[R, B, ...]``; data: the same without
        ``R`` (``s_step_data``'s output); iteration: ``[]`` int.

    Returns:
      ``(replay, flat, valid)``: the ring with slot ``iteration % R`` overwritten, its rows
      flattened to ``[R B, ...]``, and ``valid [R B]`` (the ``min(iteration + 1, R)``
      slots written so far).
    """
    R = replay[0].shape[0]
    replay = tuple(buf.at[iteration % R].set(d) for buf, d in zip(replay, data))
    flat = tuple(buf.reshape((-1,) + buf.shape[2:]) for buf in replay)
    valid = jnp.repeat(jnp.arange(R) < jnp.minimum(iteration + 1, R), data[0].shape[0])
    return replay, flat, valid


# ------------------------------------------------------------------------------ the train step


def action_refs(cost: CostConfig, env, conds) -> jax.Array:
    """``[M, dU]``: per condition of ``conds`` (leading axis ``M``), the action the cost's penalty is measured from.

    Zeros for ``cost.action_ref == "zero"``; for ``"init"`` the initial local controller's
    constant action ``u0`` of ``env.init_controller(cond)`` (zeros for an environment
    without one), see ``vicjax.cost.CostConfig``.
    """
    if cost.action_ref == "init":
        return jax.vmap(lambda c: jnp.asarray(env.init_controller(c)[1], jnp.float32))(conds)
    return jnp.zeros((jax.tree.leaves(conds)[0].shape[0], int(env.dU)), jnp.float32)


def _stack_conditions(env, conditions):
    default = jax.tree.map(jnp.asarray, env.default_condition())
    if conditions is None:
        return jax.tree.map(lambda a: a[None], default)
    conds = jax.tree.map(jnp.asarray, conditions)
    if jax.tree.structure(conds) != jax.tree.structure(default):
        raise ValueError(f"conditions: expected the structure of env.default_condition() "
                         f"({jax.tree.structure(default)}), got {jax.tree.structure(conds)}")
    ms = set()
    for c, d in zip(jax.tree.leaves(conds), jax.tree.leaves(default)):
        if c.ndim != d.ndim + 1 or c.shape[1:] != d.shape:
            raise ValueError(f"conditions: each leaf needs shape [M, *default_condition().shape]; "
                             f"got {list(c.shape)} for a default of shape {list(d.shape)}")
        ms.add(c.shape[0])
    if len(ms) != 1 or 0 in ms:
        raise ValueError(f"conditions: all leaves need the same leading axis M >= 1, got {sorted(ms)}")
    check_tree_finite("conditions", conds)
    return jax.tree.map(lambda c, d: c.astype(d.dtype), conds, default)


def make_train(config: MDGPSConfig, env, conditions=None):
    """Build the pure ``init`` and jit-compiled ``train_step`` for ``env``.

    Args:
      config: ``MDGPSConfig``.
      env: an environment of the contract ``vicjax.types.Env``: ``T, dX,
        dU, rollout, default_condition, x0_mean, target_x, point_index`` (optional:
        ``init_controller(cond)``; ``target_x_for(cond)``, the goal state of each
        condition, else ``target_x`` for all).
      conditions: initial conditions stacked along a leading axis ``M`` (a pytree like
        ``env.default_condition()`` with an extra axis), or ``None`` for
        ``env.default_condition()`` alone (``M = 1``).

    Returns:
      ``(init_fn, train_step)``:
      ``init_fn(key) -> TrainState`` (pure, vmap-able over keys) and
      ``train_step(state, key) -> (state, metrics)``, one GPS iteration, jit-compiled once.
      ``metrics`` (scalars unless noted): ``iteration``, ``cost_mean`` (mean total cost of
      the samples), ``cost_samples [M*N]``, ``success_rate``, ``kl`` / ``eta`` /
      ``step_mult`` / ``kl_step`` (means over conditions) and ``kl_cond``, ``eta_cond``,
      ``step_mult_cond`` ``[M]``, ``cstep_ok`` (all conditions' C-steps found a PD
      controller), ``ref_fallback`` (conditions whose C-step used the previous local
      controller as reference, ``MDGPSConstants.ref_fallback_ratio``), ``policy_loss`` (S-step loss after training; NaN for traj_opt),
      ``predicted_cost``, ``expected_cost`` (Laplace, means over conditions),
      ``success_samples [M*N]`` (1.0 where a sample succeeded, condition-major like
      ``cost_samples``) and, for the MuJoCo tasks (envs with ``rollout_info``), where each
      sample ended: ``final_tip_samples [M*N, 3]`` (the part's true tip in the goal frame,
      m; depth = -z) and ``final_tilt_samples [M*N]`` (degrees).

    Raises:
      ValueError: a bad config/env pairing (e.g. ``num_samples * T < batch_size`` is fine,
        but the env must have ``dX, dU, T >= 2``).
    """
    T, dX, dU = int(env.T), int(env.dX), int(env.dU)
    const = config.constants
    if T < 2:
        raise ValueError(f"env.T must be >= 2, got {T}")
    conds = _stack_conditions(env, conditions)
    M = jax.tree.leaves(conds)[0].shape[0]
    N = config.num_samples
    target_cost = make_target_cost(config.cost, env.point_index, dX, T)
    targets = jax.vmap(env.target_x_for)(conds)  # per-condition goals (e.g. a moved base plate)
    # None for "zero": the step cost then traces the reference's |u|^2 (no reference action in the program)
    u_refs = action_refs(config.cost, env, conds) if config.cost.action_ref != "zero" else None
    # the network's input: x, or x - x*(cond) (PolicyConfig.goal_relative)
    goals = targets if config.policy.goal_relative else None
    net = make_net(config.policy, dU)
    optimizer = optax.adam(const.learning_rate)
    mdgps = config.uses_network
    dyn_kw = dict(min_samples_per_cluster=config.min_samples_per_cluster, max_iters=config.em_iters)

    def init_fn(key) -> TrainState:
        k_state, k_net = jax.random.split(key)
        local = jax.vmap(lambda c: init_local_controller(env, c, T, const.init_var, const.init_action_std))(conds)
        dtype = local.K.dtype
        buffer0 = dyn_lib.buffer_init(config.buffer_size, T, dX, dU, dtype)
        prior0 = dyn_lib.dynamics_prior_init(buffer0, max_clusters=config.max_clusters,
                                             min_samples_per_cluster=config.min_samples_per_cluster,
                                             strength=const.prior_strength)
        tile = lambda a: jnp.broadcast_to(a, (M,) + jnp.shape(a))  # noqa: E731
        if mdgps:
            # the Gaussian head starts with the initial controllers' (diagonal) variance
            policy = init_policy(config.policy, k_net, dX, dU, jnp.diagonal(local.cov[0, 0]))
            policy = jax.tree.map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, policy)
            opt_state = optimizer.init(policy.net)
        else:
            policy, opt_state = None, None
        replay = None
        if mdgps and config.sstep_replay > 1:
            R, B = config.sstep_replay, M * N * T
            replay = (jnp.zeros((R, B, dX), dtype), jnp.zeros((R, B, 6), dtype), jnp.zeros((R, B, dU), dtype),
                      jnp.zeros((R, B, dU, dU), dtype))
        full = lambda v: jnp.full((M,), v, dtype)  # noqa: E731
        return TrainState(
            iteration=jnp.zeros((), jnp.int32),
            key=k_state,
            conditions=conds,
            local=local,
            eta=full(const.init_eta),
            step_mult=full(const.init_step_mult),
            prev_obj=full(0.0),
            pred_obj=full(0.0),
            buffer=jax.tree.map(tile, buffer0),
            dyn_prior=jax.tree.map(tile, prior0),
            policy=policy,
            opt_state=opt_state,
            replay=replay,
        )

    def step(state: TrainState, key):
        first = state.iteration == 0
        k_roll, k_prior = jax.random.split(key)
        k_next, k_sgd0, k_sgd1 = jax.random.split(state.key, 3)

        # 1. rollouts of the local controllers, per condition
        roll_keys = jax.random.split(k_roll, M)
        if isinstance(env, HasRolloutInfo):  # the same samples, plus where each one ended
            samples, rinfo = jax.vmap(lambda lg, k, c: env.rollout_info(lg_policy_fn, lg, k, N, c))(
                state.local, roll_keys, state.conditions)
        else:
            samples, rinfo = jax.vmap(lambda lg, k, c: env.rollout(lg_policy_fn, lg, k, N, c))(
                state.local, roll_keys, state.conditions), None

        # 2. cost expansion along the samples
        refs = None if u_refs is None else u_refs.astype(samples.u.dtype)  # None: an empty pytree under vmap
        # (with MDGPSConfig.outlier_factor: runaway samples are left out of everything learnt below).
        # Off, every sample is kept through the same weighted code, so that the option changes nothing
        # in the learning but which samples are kept (see MDGPSConfig.outlier_factor for where that is
        # bit for bit). The barrier keeps XLA from folding the unit weights (it would, e.g., turn the
        # weighted means' division by their sum into a multiplication by 1/N, which rounds otherwise).
        reject = config.outlier_factor > 0
        if reject:
            keep_fn = lambda ls: outlier_mask(jnp.sum(ls, -1), config.outlier_factor)  # noqa: E731
        else:
            keep_fn = lambda ls: lax.optimization_barrier(jnp.ones(ls.shape[:1], bool))  # noqa: E731
        qcost, cc, costs = jax.vmap(
            lambda x, u, g, r: quadratic_expansion(lambda xx, uu, t: target_cost(xx, uu, t, g, r), x, u, keep_fn))(
            samples.x, samples.u, targets.astype(samples.x.dtype), refs)
        keep = jax.vmap(keep_fn)(costs)  # [M, N]
        weights = keep.astype(samples.x.dtype)

        # 3. dynamics: buffer, GMM prior, per-step fit
        buffer = jax.vmap(dyn_lib.buffer_add_core)(state.buffer, samples.x, samples.u, keep)
        prior = jax.vmap(lambda p, b, k: dyn_lib.update_prior_core(p, b, k, **dyn_kw))(
            state.dyn_prior, buffer, jax.random.split(k_prior, M))
        dynamics = jax.vmap(lambda x, u, p, w: dyn_lib.fit_dynamics_core(x, u, p, weights=w))(
            samples.x, samples.u, prior, weights)

        policy, opt_state = state.policy, state.opt_state
        if mdgps:
            # 4. iteration 0: fit the standardisation once, catch the network up to the initial controllers
            data0 = s_step_data(state.local, samples, goals)  # its inputs are the network's (x or x - goal)
            fitted = fit_standardisation(policy, data0[0], data0[1])
            policy = jax.tree.map(lambda a, b: jnp.where(first, a, b), fitted, policy)
            policy, opt_state = lax.cond(
                first,
                lambda p, o: s_step(net, optimizer, p, o, data0, k_sgd0, config.sgd_steps, const.batch_size,
                                    config.policy.weight_decay)[:2],
                lambda p, o: (p, o),
                policy, opt_state)
            # 5. linearise the network along the samples
            lin = lambda x, ft, w, g=None: linearise_policy(net, policy, x, ft, const.policy_prior_strength,  # noqa: E731
                                                            const.policy_prior, g, w)
            ref = jax.vmap(lin)(samples.x, samples.ft, weights, *(() if goals is None else (goals,)))
        else:
            ref = state.local

        # 6. step size (from iteration 1 on)
        actual = jax.vmap(laplace_cost)(ref, dynamics, qcost, cc)
        new_mult = step_size(state.step_mult, state.prev_obj, state.pred_obj, actual,
                             const.min_step_mult, const.max_step_mult)
        step_mult = jnp.where(first, state.step_mult, new_mult)
        if mdgps:
            # safeguard: a linearisation far worse than the previous local controller under the same model
            prev_cost = jax.vmap(laplace_cost)(state.local, dynamics, qcost, cc)
            ref, actual, fallback = jax.vmap(lambda r, p, rc, pc: select_reference(r, p, rc, pc, const.ref_fallback_ratio))(
                ref, state.local, actual, prev_cost)
            step_mult = jnp.where(fallback, state.step_mult, step_mult)
        else:
            fallback = jnp.zeros((M,), bool)

        # 7. C-step
        kl_step = const.base_kl_step * step_mult * T
        local, eta, info, ok = jax.vmap(
            lambda d, c, r, p, s, e: c_step(d, c, r, p, s, e, config.cstep_max_rounds))(
            dynamics, qcost, ref, state.local, kl_step, state.eta)
        predicted = jax.vmap(laplace_cost)(local, dynamics, qcost, cc)

        # 8. S-step
        replay = state.replay
        if mdgps:
            data, valid = s_step_data(local, samples, goals, keep), None
            if replay is not None:  # this and the previous iterations' data, each with its own targets
                replay, data, valid = replay_add(replay, data, state.iteration)
            valid = s_step_valid(data, valid)  # a rejected sample's rows have no precision (in the replay too)
            policy, opt_state, loss = s_step(net, optimizer, policy, opt_state, data, k_sgd1,
                                             config.sgd_steps, const.batch_size, config.policy.weight_decay, valid)
        else:
            loss = jnp.asarray(jnp.nan, qcost.Cm.dtype)

        total = jnp.sum(costs, -1)  # [M, N]
        new_state = TrainState(
            iteration=state.iteration + 1, key=k_next, conditions=state.conditions, local=local, eta=eta,
            step_mult=step_mult, prev_obj=actual, pred_obj=predicted, buffer=buffer, dyn_prior=prior,
            policy=policy, opt_state=opt_state, replay=replay)
        metrics = {
            "iteration": state.iteration,
            "cost_mean": jnp.mean(total),
            "cost_samples": total.reshape(-1),
            "success_rate": jnp.mean(samples.success.astype(total.dtype)),
            "kl": jnp.mean(info.kl),
            "kl_step": jnp.mean(kl_step),
            "eta": jnp.mean(eta),
            "step_mult": jnp.mean(step_mult),
            "kl_cond": info.kl,
            "eta_cond": eta,
            "step_mult_cond": step_mult,
            "cstep_ok": jnp.all(ok),
            "ref_fallback": jnp.sum(fallback.astype(jnp.int32)),
            "policy_loss": loss,
            "expected_cost": jnp.mean(actual),
            "predicted_cost": jnp.mean(predicted),
            "success_samples": samples.success.reshape(-1).astype(total.dtype),
            "rejected": jnp.sum(~keep).astype(total.dtype),
        }
        if rinfo is not None:
            metrics["final_tip_samples"] = rinfo.tip_local[:, :, -1].reshape(M * N, 3)
            metrics["final_tilt_samples"] = rinfo.tilt_deg[:, :, -1].reshape(M * N)
        return new_state, metrics

    return init_fn, jax.jit(full_precision(step))


__all__ = [
    "MDGPSConfig",
    "MDGPSConstants",
    "new_mult",
    "update_step_mult",
    "action_refs",
    "TrainState",
    "c_step",
    "init_local_controller",
    "laplace_cost",
    "GoalRelative",
    "goal_relative_fn",
    "goal_state",
    "linearise_policy",
    "retarget",
    "lg_policy_fn",
    "make_lg_policy",
    "make_train",
    "network_policy_fn",
    "outlier_mask",
    "policy_prior",
    "replay_add",
    "s_step",
    "s_step_data",
    "s_step_valid",
    "select_reference",
    "step_size",
]
