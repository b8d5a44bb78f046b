"""The tasks as reinforcement-learning environments in brax's / mujoco_playground's convention.

:func:`make_rl_env` wraps any task (``peg``, ``gear``, ``square``, ``mesh``, or the linear test
system ``linear``) as an :class:`RLEnv` with pure ``reset(rng) -> State`` and
``step(state, action) -> State``, one trial per call, to be vmapped and jitted by the trainer
(brax's training wrappers: ``brax.envs.training.wrap`` adds the vmap, the episode counter and
the auto-reset; ``brax.training.agents.ppo.train`` and ``...sac.train`` apply it themselves)::

    >>> import jax
    >>> from vicjax.sim import make_rl_env
    >>> env = make_rl_env("linear", T=10)
    >>> state = jax.jit(env.reset)(jax.random.key(0))
    >>> state.obs.shape, env.observation_size, env.action_size
    ((15,), 15, 3)
    >>> state = jax.jit(env.step)(state, jax.numpy.zeros(3))
    >>> int(state.pipeline_state.t), state.reward.shape
    (1, ())

What the agent sees and does is what the paper's learner sees and does:

- observation ``obs [dX]``: the paper's state ``x`` (joint angles and velocities, the three
  tool points and their velocities; with ``state="augmented"`` also the filtered F/T reading),
  as :meth:`vicjax.sim.MJXEnv.observe` makes it; the linear system's ``x [15]``;
- action ``[dU]``: the controller's input (``control="opspace"``: the operational-space wrench,
  N and N m; ``"torque"``: joint torques; ``"joint_pd"``: joint references), clipped to
  ``action_limit`` where set;
- reward: minus the paper's step cost (:mod:`vicjax.cost`, ``cost=CostConfig()`` by default)
  of the state before the step and the action as applied, ``-l(x_t, u_t, t)``, so an episode's
  return is minus the cost MDGPS minimises;
- ``done`` (1.0) when the trial succeeds (:meth:`vicjax.sim.MJXEnv.success` of the part's tip
  after the step; the linear system: every tool point within ``success_tol``), after ``T``
  steps, or when the state stops being finite;
- ``metrics``: ``success`` (1.0 at the step that succeeds) and ``depth`` (the part's tip below
  the goal entrance after the step, m; the linear system: ``distance``, its largest point
  offset, m). Summed over an episode by brax's episode wrapper, ``success`` is the episode's
  success (the episode ends at the first).

:meth:`RLEnv.step` is the environment's own control step (:meth:`vicjax.sim.MJXEnv.trial_step`,
:meth:`vicjax.envs.LinearPointMass.trial_step`), of which ``rollout`` is a ``lax.scan``; a trial
reset with the key ``k`` is the trial ``rollout`` runs with the same key (``rollout(..., key, N,
cond)`` runs the trials ``jax.random.split(key, N)``), so the same actions give the same
trajectory either way (``tests/test_rl.py``). The randomisation (grasp, goal error, start
posture, work-piece angle, F/T noise) is the environment's ``default_variation`` unless
``variation`` is given; with several ``plate_offsets`` the reset also draws which condition
the trial starts from.

``State.pipeline_state`` is the trial (:class:`vicjax.sim.TrialState`: the MJX data in
``.data``, the F/T filter, the step count, the trial's model changes and F/T noise;
:class:`vicjax.envs.linear.LinearTrial` for the linear system), so brax's auto-reset, which
restores ``pipeline_state`` and ``obs`` to those of the reset, restarts the whole trial.

Physics: ``impl="jax"`` and ``"native"`` step as in the rollouts (native: one host callback
per control step for all the trials of the batch). ``impl="warp"`` steps every trial of the
program together; :meth:`RLEnv.reset` sizes Warp's contact buffer for the ``jax.vmap`` around
it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from vicjax._linalg import full_precision
from vicjax.cost import CostConfig, make_target_cost
from vicjax.envs.linear import LinearPointMass
from vicjax.sim.env import MJXEnv, Variation, make_env
from vicjax.sim.tasks import TASKS

#: The tasks :func:`make_rl_env` knows besides the registered MJX ones (:data:`vicjax.sim.TASKS`).
LINEAR_TASK = "linear"


@flax.struct.dataclass
class State:
    """One environment's state between steps: brax's ``brax.envs.base.State`` fields, so
    brax's training wrappers accept it.

    Attributes:
      pipeline_state: the trial (:class:`vicjax.sim.TrialState` or
        :class:`vicjax.envs.linear.LinearTrial`).
      obs: ``[dX]`` float32 observation.
      reward: ``[]`` float32, minus the step cost of the last step (0 after a reset).
      done: ``[]`` float32, 1.0 when the episode has ended.
      metrics: ``{name: [] float32}`` (``success``, ``depth`` or ``distance``).
      info: ``{name: pytree}`` for the wrappers (empty after a reset).
    """

    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict = flax.struct.field(default_factory=dict)
    info: dict = flax.struct.field(default_factory=dict)


@dataclasses.dataclass(frozen=True, eq=False)
class RLEnv:
    """A task as a reinforcement-learning environment (see the module docstring); made by
    :func:`make_rl_env`. Hashable by identity (a static argument of ``jax.jit``).

    Attributes:
      env: the wrapped :class:`vicjax.sim.MJXEnv` or :class:`vicjax.envs.LinearPointMass`.
      conditions: the trials' initial conditions, stacked along a leading axis ``[M, ...]``.
      cost: the paper's cost (:class:`vicjax.cost.CostConfig`) whose negative is the reward.
      variation: the MJX tasks' randomisation scales (:class:`vicjax.sim.Variation`;
        ``None``: the environment's ``default_variation``); ``None`` for the linear system.
      action_scale: ``None`` (the action is the controller's input as it is) or ``[dU]``
        positive factors the action is multiplied by before the controller sees it. brax's
        PPO and SAC act in ``[-1, 1]`` (a tanh-squashed Gaussian), so ``action_scale`` sets the
        range of the wrench they can command (N, N m). The reward's action penalty and the
        trajectories see the scaled action (what the controller gets).
    """

    env: Any
    conditions: Any
    cost: CostConfig = CostConfig()
    variation: Variation | None = None
    action_scale: tuple | None = None

    def __post_init__(self):
        if not isinstance(self.env, (MJXEnv, LinearPointMass)):
            raise TypeError(f"RLEnv wraps a vicjax.sim.MJXEnv or a vicjax.envs.LinearPointMass, got {type(self.env).__name__}")
        if not isinstance(self.cost, CostConfig):
            raise TypeError(f"cost must be a vicjax.cost.CostConfig, got {type(self.cost).__name__}")
        if self.variation is not None and self.is_linear:
            raise ValueError("variation applies to the MJX tasks; the linear system's randomness is set by its fields")
        if self.action_scale is not None:
            scale = tuple(float(v) for v in np.ravel(self.action_scale))
            if len(scale) != self.env.dU or not all(np.isfinite(v) and v > 0 for v in scale):
                raise ValueError(f"action_scale must be {self.env.dU} positive finite factors (one per action) or None, "
                                 f"got {self.action_scale!r}")
            object.__setattr__(self, "action_scale", scale)
        lead = {np.shape(leaf)[0] for leaf in jax.tree.leaves(self.conditions)}
        if len(lead) != 1:
            raise ValueError("conditions must be stacked along one leading axis [M, ...]")

    @property
    def is_linear(self) -> bool:
        return isinstance(self.env, LinearPointMass)

    @property
    def observation_size(self) -> int:
        """``dX``: the size of ``obs``."""
        return self.env.dX

    @property
    def action_size(self) -> int:
        """``dU``: the size of the action."""
        return self.env.dU

    @property
    def episode_length(self) -> int:
        """``T``: control steps per episode (``episode_length`` for brax's trainers)."""
        return self.env.T

    @property
    def num_conditions(self) -> int:
        """``M``: how many initial conditions a reset draws from."""
        return int(np.shape(jax.tree.leaves(self.conditions)[0])[0])

    @property
    def backend(self) -> str:
        """The physics: the MJX environment's ``impl`` (``"jax"``, ``"warp"``, ``"native"``), or ``"linear"``."""
        return LINEAR_TASK if self.is_linear else self.env.impl

    @property
    def unwrapped(self) -> "RLEnv":
        """This environment (the end of brax's ``Wrapper.unwrapped`` chain)."""
        return self

    def _condition(self, rng: jax.Array):
        """The condition of the trial ``rng``: the only one, or one of ``M`` drawn uniformly
        from ``fold_in(rng, 2)`` (a stream the trial's own draws do not use)."""
        if self.num_conditions == 1:
            return jax.tree.map(lambda a: jnp.asarray(a)[0], self.conditions)
        i = jax.random.randint(jax.random.fold_in(rng, 2), (), 0, self.num_conditions)
        return jax.tree.map(lambda a: jnp.asarray(a)[i], self.conditions)

    def _metrics(self, trial) -> tuple[jax.Array, dict]:
        """``(success [] bool, metrics)`` of a trial's current state."""
        if self.is_linear:
            dist = self.env.point_error(trial.x)
            return dist < self.env.success_tol, {"distance": dist.astype(jnp.float32)}
        return self.env.success(trial.tip, trial.tilt), {"depth": (-trial.tip[2]).astype(jnp.float32)}

    @full_precision
    def reset(self, rng: jax.Array) -> State:
        """A new trial: the start :class:`State` of the trial ``rng`` (pure; vmap it for a batch).

        Args:
          rng: ``[]`` PRNG key (a new-style ``jax.random.key`` or a raw ``uint32 [2]`` key).

        Returns:
          :class:`State` with ``obs [dX]``, ``reward = done = 0``, ``metrics`` at the start.
        """
        cond = self._condition(rng)
        if self.is_linear:
            trial = self.env.trial_start(rng, cond)
        else:
            var = self.env.default_variation() if self.variation is None else self.variation
            trial = self.env.trial_start(rng, cond, var)  # Warp: sized for the vmap around rng
        _, metrics = self._metrics(trial)
        zero = jnp.zeros((), jnp.float32)
        return State(trial, trial.x.astype(jnp.float32), zero, zero, {"success": zero, **metrics, "diverged": zero}, {})

    @full_precision
    def step(self, state: State, action: jax.Array) -> State:
        """One control step of the trial ``state`` with ``action [dU]`` (pure; vmap it for a batch).

        Returns:
          the next :class:`State`: ``obs`` after the step, ``reward = -l(x_t, u_t, t)``,
          ``done`` on success, after ``T`` steps or at a non-finite state, and ``metrics``.

        Raises:
          ValueError: ``action`` is not of shape ``[dU]`` (at trace time), or, called outside
            ``jax.jit``, not finite (under ``jit`` it ends the episode instead, as above).
        """
        action = jnp.asarray(action)
        if action.shape != (self.action_size,):
            raise ValueError(f"action: expected shape [{self.action_size}] (the controller's input of "
                             f"{self._describe()}), got {list(action.shape)}")
        if not isinstance(action, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(action))):
            raise ValueError(f"action is not finite: {np.asarray(action)}")
        trial = state.pipeline_state
        cond = self._condition_of(trial)
        u_in = action.astype(trial.x.dtype)
        if self.action_scale is not None:
            u_in = u_in * jnp.asarray(self.action_scale, u_in.dtype)
        out = self.env.trial_step(trial, u_in)
        nxt, u = out[0], out[1]
        t = jnp.minimum(trial.t, self.env.T - 1)
        reward = -self._step_cost(trial.x, u, t, self.env.target_x_for(cond), self._u_ref(cond))
        success, metrics = self._metrics(nxt)
        finite = jnp.all(jnp.isfinite(nxt.x)) & jnp.isfinite(reward)
        done = success | (nxt.t >= self.env.T) | ~finite
        # a diverged trial ends with a zero observation and reward, so a trainer's sums stay finite
        obs = jnp.where(finite, nxt.x, 0.0).astype(jnp.float32)
        reward = jnp.where(finite, reward, 0.0).astype(jnp.float32)
        return state.replace(pipeline_state=nxt, obs=obs, reward=reward, done=done.astype(jnp.float32),
                             metrics={**state.metrics, "success": success.astype(jnp.float32), **metrics,
                                      "diverged": (~finite).astype(jnp.float32)})

    def _condition_of(self, trial):
        """A trial's condition: carried by the MJX tasks' trials; the linear system's goal (the
        origin) is every condition's."""
        return jax.tree.map(lambda a: jnp.asarray(a)[0], self.conditions) if self.is_linear else trial.cond

    @functools.cached_property
    def _step_cost(self):
        return make_target_cost(self.cost, self.env.point_index, self.env.dX, self.env.T)

    def _u_ref(self, cond):
        """The action the cost's penalty is measured from (``CostConfig.action_ref``)."""
        return self.env.init_controller(cond)[1] if self.cost.action_ref == "init" else None

    def _describe(self) -> str:
        return "the linear system (a force)" if self.is_linear else f"control={self.env.control!r}"


def brax_setup() -> None:
    """Let brax's trainers (``brax.training.agents.ppo.train``, ``...sac.train``; brax 0.14)
    take an :class:`RLEnv` as they are, with this JAX. Call it once before training.

    - :class:`RLEnv` is registered as a virtual subclass of ``brax.envs.Env`` (an abstract base
      class), which SAC's trainer asks of the environment before it applies brax's training
      wrappers.
    - ``jax.device_put_replicated``, which both trainers call and JAX 0.10 removed from its
      namespace (deprecated), is put back where JAX lacks it: JAX's own implementation, which
      JAX 0.10 still has (``jax._src.api.device_put_replicated``), or where that is gone too, the
      drop-in replacement of JAX's pmap migration guide.

    Raises:
      ImportError: brax is not installed (``pip install "vicjax[rl]"``).
    """
    try:
        import brax.envs
    except ImportError as e:
        raise ImportError('training with brax needs brax: pip install "vicjax[rl]"') from e
    brax.envs.Env.register(RLEnv)
    try:
        jax.device_put_replicated  # noqa: B018
    except AttributeError:
        from jax._src import api

        jax.device_put_replicated = getattr(api, "device_put_replicated", _device_put_replicated)


def _device_put_replicated(x, devices):
    """``x`` stacked once per device along a new leading axis and placed one slice per device, as
    JAX's pmap migration guide replaces ``jax.device_put_replicated``; the mesh axis is named
    ``"i"``, the axis name of brax's ``pmap`` calls, so the arrays meet brax's programs' mesh."""
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), ("i",)), jax.sharding.PartitionSpec("i"))
    return jax.tree.map(lambda a: jax.device_put(jnp.stack([jnp.asarray(a)] * len(devices)), sharding), x)


def make_rl_env(task: str = "peg", *, cost: CostConfig | None = None, plate_offsets=None,
                variation: Variation | None = None, action_scale=None, **options) -> RLEnv:
    """The task ``task`` as an :class:`RLEnv` (brax's environment convention).

    Args:
      task: ``"peg"``, ``"gear"``, ``"square"``, ``"mesh"`` (any task of :data:`vicjax.sim.TASKS`)
        or ``"linear"`` (:class:`vicjax.envs.LinearPointMass`).
      cost: the cost whose negative is the reward (default: ``CostConfig()``, the paper's).
      plate_offsets: ``None`` (the nominal condition) or ``[M, 3]`` base-plate offsets (m):
        the conditions a reset draws from (``make_condition`` of each; for the linear system
        the start moves by ``-offset``).
      variation: the MJX tasks' randomisation scales (default: ``default_variation()``).
      action_scale: ``None`` or ``[dU]`` factors of the action (:attr:`RLEnv.action_scale`).
      **options: the environment's options: those of :func:`vicjax.sim.make_env` (``control``,
        ``state``, ``impl``, ``T``, ``search``, ``action_limit``, ``protocol``, ...) for the MJX
        tasks, :class:`vicjax.envs.LinearPointMass`'s fields (``T``, ``noise_std``, ...) for
        ``"linear"``.

    Raises:
      ValueError: an unknown task, or an option the environment refuses.
    """
    if task == LINEAR_TASK:
        env = LinearPointMass(**options)
    elif isinstance(task, str) and task in TASKS:
        env = make_env(task, **options)
    else:
        raise ValueError(f"unknown task {task!r}; known: {', '.join(map(repr, sorted(TASKS) + [LINEAR_TASK]))}")
    if plate_offsets is None:
        conds = [env.default_condition()]
    else:
        offs = np.asarray(plate_offsets, float)
        if offs.ndim != 2 or offs.shape[1] != 3 or len(offs) < 1 or not np.all(np.isfinite(offs)):
            raise ValueError(f"plate_offsets must be [M, 3] finite offsets (m), M >= 1, got {plate_offsets!r}")
        conds = [env.default_condition() if not np.any(o) else env.make_condition(plate_offset=o) for o in offs]
    stacked = jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *conds)
    return RLEnv(env=env, conditions=stacked, cost=CostConfig() if cost is None else cost, variation=variation,
                 action_scale=action_scale)


__all__ = ["LINEAR_TASK", "RLEnv", "State", "brax_setup", "make_rl_env"]
