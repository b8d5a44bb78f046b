"""From command-line choices to a runnable job: environment, train step, policies (used by ``vicjax.cli``).

A job is what ``vicjax-train`` trains and ``vicjax-eval``/``vicjax-render`` load back: the
environment of the task and method, the MDGPS configuration, the pure ``init(key)`` and the
jit-compiled ``step(state, key)`` of ``vicjax.mdgps.make_train``, and how to get a policy
function and its parameters out of a trained state. ``build_job`` is deterministic in its
arguments; its ``config`` (saved as the run's ``config.json``) records every resolved
setting, and loading a run rebuilds the job from the saved choices and checks that the
resolved settings still agree (so a run made by another vicjax version, with other
defaults, is refused with the differences rather than silently mis-loaded).

Mapping of the paper's Table I rows (``--method``) to environments:

==============  ============================================  ===========================
method          controller (``vicjax.sim.make_env(control)``)  state
==============  ============================================  ===========================
kinematic       ``joint_pd``: joint way-points start -> above   plain; nothing is learned
                the goal -> goal (``sim.scripted``)
torque          ``torque``: 7 joint torques                    plain
torque-ft       ``torque``                                     F/T-augmented
opspace         ``opspace``: the operational-space wrench      plain (the paper's method)
opspace-ft      ``opspace``                                    F/T-augmented
==============  ============================================  ===========================

``--policy lg`` trains the local controllers only (``MDGPSConfig.algorithm="traj_opt"``:
iLQG against the previous controller); ``nn`` and ``nn-ft-first`` train the network by
MDGPS with the F/T reading at the second-last or the first layer.

Task ``linear`` is the point-mass test system of ``vicjax.envs`` (force actions, T = 20,
short S-steps): it trains in seconds, for tests and smoke runs; it supports
``--method opspace`` (a force action, the analogue of a wrench) and ``kinematic`` (a
hand-tuned PD controller to the goal).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vicjax.cost import ACTION_REFS, COST_POINTS  # the --action-ref / --cost-points choices

#: The --search choices: ``vicjax.sim.env.SEARCHES`` (not imported here: MuJoCo loads lazily; a test checks they agree).
SEARCHES = ("twist",)

MJX_TASKS = ("peg", "gear", "square", "mesh")
TASKS = MJX_TASKS + ("linear",)
METHODS = {
    "kinematic": ("joint_pd", "plain"),
    "torque": ("torque", "plain"),
    "torque-ft": ("torque", "augmented"),
    "opspace": ("opspace", "plain"),
    "opspace-ft": ("opspace", "augmented"),
}
POLICIES = ("lg", "nn", "nn-ft-first")
CONDITION_RADIUS = 0.02  # m: extra training conditions move the base plate this far, evenly around a circle
LINEAR_T = 20


class KinematicState(NamedTuple):
    """The "trained" state of ``--method kinematic``: a fixed plan, nothing learned.

    Attributes:
      iteration: ``[]`` int32 (always 0).
      conditions: the conditions, stacked ``[M, ...]``.
      plan: per condition ``[M, ...]``: the MJX tasks' way-points
        (``vicjax.sim.scripted.kinematic_baseline``: start, just above the goal, the goal,
        tracked by the stiff joint PD), or for the linear system a PD law to the goal as a
        ``LinearGaussianPolicy`` (tiny covariance).
    """

    iteration: jax.Array
    conditions: Any
    plan: Any


def _action_labels(env, method: str, task: str) -> list[str]:
    if task == "linear":
        return ["Fx [N]", "Fy [N]", "Fz [N]"]
    control = METHODS[method][0]
    if control == "opspace":
        return ["Fx [N]", "Fy [N]", "Fz [N]", "Mx [N m]", "My [N m]", "Mz [N m]"]
    if control == "torque":
        return [f"tau{i} [N m]" for i in range(env.dU)]
    return [f"q{i} ref [rad]" for i in range(env.dU)]


ADDED_SETTINGS = {"mdgps.cost.action_ref": "zero", "mdgps.cost.points": "plane", "env.action_limit": None,
                  "env.search": None, "mdgps.policy.goal_relative": False, "env.task_spec.solver_iterations": 0,
                  "mdgps.outlier_factor": 0.0, "env.solver_fixed_trips": False}
"""Resolved settings (flattened keys below ``config["resolved"]``) added after runs were
saved without them, with the value those runs were trained with: ``job_from_config`` and
``--resume`` treat an absent one as that value (``vicjax.run.config_diff``)."""


def check_action_weight(action_weight, name: str = "--action-weight") -> None:
    """Raise ``ValueError`` (naming ``name``) unless ``action_weight`` is ``None`` or a finite
    number >= 0 (the cost's action penalty ``w_u``, ``vicjax.cost.CostConfig``)."""
    if action_weight is not None and not (isinstance(action_weight, (int, float)) and not isinstance(action_weight, bool)
                                          and math.isfinite(action_weight) and action_weight >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {action_weight!r}")


def _check_choice(value, choices, name: str, note: str = "") -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is ``None`` or one of ``choices``."""
    if value is not None and value not in choices:
        raise ValueError(f"{name} must be one of {', '.join(choices)}{note}, got {value!r}")


def check_action_ref(action_ref, name: str = "--action-ref") -> None:
    """Raise ``ValueError`` (naming ``name``) unless ``action_ref`` is ``None``, ``"zero"`` or
    ``"init"`` (what the cost's action penalty is measured from, ``vicjax.cost.CostConfig``)."""
    _check_choice(action_ref, ACTION_REFS, name)


def check_cost_points(cost_points, name: str = "--cost-points") -> None:
    """Raise ``ValueError`` (naming ``name``) unless ``cost_points`` is ``None``, ``"plane"`` or
    ``"axis"`` (what the cost's point terms measure, ``vicjax.cost.CostConfig.points``)."""
    _check_choice(cost_points, COST_POINTS, name)


def check_solver_iterations(solver_iterations, name: str = "--solver-iterations") -> None:
    """Raise ``ValueError`` (naming ``name``) unless ``solver_iterations`` is ``None`` or an
    integer from 1 to ``vicjax.sim.tasks.MAX_SOLVER_ITERATIONS`` (the physics' Newton cap,
    ``vicjax.sim.TaskSpec.solver_iterations``)."""
    from vicjax.sim.tasks import MAX_SOLVER_ITERATIONS

    n = solver_iterations
    if n is not None and (isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_SOLVER_ITERATIONS):
        raise ValueError(f"{name} must be an integer from 1 to {MAX_SOLVER_ITERATIONS} (Newton iterations per "
                         f"physics step; the scenes' own: 6), got {n!r}")


def check_search(search, name: str = "--search") -> None:
    """Raise ``ValueError`` (naming ``name``) unless ``search`` is ``None`` or one of
    ``vicjax.sim.env.SEARCHES`` (``MJXEnv.search``)."""
    _check_choice(search, SEARCHES, name, " (or left out)")


def check_reject_outliers(factor, name: str = "--reject-outliers") -> None:
    """Raise ``ValueError`` (naming ``name``) unless ``factor`` is ``None``, ``0`` (off) or a
    number > 1 (``vicjax.mdgps.MDGPSConfig.outlier_factor``)."""
    if factor is None:
        return
    try:
        f = float(factor)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {factor!r}") from None
    if not (f == 0 or (f > 1 and math.isfinite(f))):
        raise ValueError(f"{name} must be 0 (off) or a finite multiple > 1 of the median sample cost (e.g. 10), got {factor}")


def _positive_bounds(action_limit, name: str) -> tuple:
    """``action_limit`` as a tuple of floats; ``ValueError`` (naming ``name``) unless all are positive and finite."""
    try:
        lim = tuple(float(v) for v in action_limit)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a list of positive numbers, got {action_limit!r}") from None
    if not lim or not all(math.isfinite(v) and v > 0 for v in lim):
        raise ValueError(f"{name} bounds must be positive finite numbers, got {list(action_limit)}")
    return lim


def wrench_limit(action_limit, name: str = "--action-limit", context: str = "") -> tuple | None:
    """The ``[6]`` commanded-wrench bounds ``(Fx, Fy, Fz, Mx, My, Mz)`` of ``action_limit``:
    2 numbers (force N for the three forces, moment N m for the three moments) or 6; ``None``
    stays ``None``.

    Raises:
      ValueError: (naming ``name``, then ``context``) a non-positive or non-finite bound, or
        neither 2 nor 6 numbers.
    """
    if action_limit is None:
        return None
    lim = _positive_bounds(action_limit, name)
    if len(lim) == 2:
        return (lim[0],) * 3 + (lim[1],) * 3
    if len(lim) == 6:
        return lim
    raise ValueError(f"{name}{context} takes 2 numbers (force N, moment N m) or 6 (Fx Fy Fz Mx My Mz), got {len(lim)}")


def resolve_action_limit(action_limit, task: str, method: str, name: str = "--action-limit") -> tuple | None:
    """The per-action bounds ``[dU]`` of ``action_limit`` for ``task`` / ``method``, or ``None``.

    The limit clips what the learned controller commands before the controller sees it
    (:attr:`vicjax.sim.MJXEnv.action_limit`): with ``--method opspace`` / ``opspace-ft`` a
    commanded-wrench limit (:func:`wrench_limit`: 2 numbers, force in N for the three forces
    and moment in N m for the three moments, or 6); with ``torque`` / ``torque-ft`` joint
    torques (N m), 1 number for every joint or 7. With ``search`` it bounds the learned
    residual, not the scripted wrench. ``None`` (the default) leaves the action unbounded but
    for the joints' torque limits.

    Returns:
      ``None``, or a tuple of ``dU`` (6 or 7) positive floats.

    Raises:
      ValueError: (naming ``name``) a non-positive or non-finite bound, the wrong count, or a
        task / method without such an action (``linear``, ``kinematic``).
    """
    if action_limit is None:
        return None
    lim = _positive_bounds(action_limit, name)
    if task == "linear" or method == "kinematic":
        raise ValueError(f"{name} bounds the wrench or joint torques an MJX task's learned controller commands: "
                         f"use it with --method opspace, opspace-ft, torque or torque-ft on {', '.join(MJX_TASKS)}, "
                         f"not --task {task} --method {method}")
    if METHODS[method][0] == "opspace":
        return wrench_limit(lim, name, f" with --method {method}")
    if len(lim) == 1:
        return lim * 7
    if len(lim) == 7:
        return lim
    raise ValueError(f"{name} with --method {method} takes 1 number (every joint torque, N m) or 7, got {len(lim)}")


def _validate(task, method, policy, iterations, rollouts, seeds, conditions, action_weight=None, action_ref=None,
              cost_points=None, search=None, goal_relative=False, action_limit=None, solver_iterations=None,
              reject_outliers=None):
    if not isinstance(goal_relative, bool):
        raise ValueError(f"--goal-relative must be True or False, got {goal_relative!r}")
    if goal_relative and method == "kinematic":
        raise ValueError("--goal-relative makes the learned controllers act on the state relative to the goal; "
                         "--method kinematic learns none (its way-points are planned for each condition's goal)")
    check_action_weight(action_weight)
    check_action_ref(action_ref)
    check_cost_points(cost_points)
    check_search(search)
    if task not in TASKS:
        raise ValueError(f"--task must be one of {', '.join(TASKS)}, got {task!r}")
    if method not in METHODS:
        raise ValueError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    if policy not in POLICIES:
        raise ValueError(f"--policy must be one of {', '.join(POLICIES)}, got {policy!r}")
    resolve_action_limit(action_limit, task, method)
    check_solver_iterations(solver_iterations)
    check_reject_outliers(reject_outliers)
    if reject_outliers and method == "kinematic":
        raise ValueError("--reject-outliers leaves runaway samples out of what a training iteration learns from; "
                         "--method kinematic learns nothing")
    if solver_iterations is not None and task == "linear":
        raise ValueError("--solver-iterations sets the MuJoCo physics' Newton cap; the linear test system has no "
                         "physics: use it with an MJX task")
    if task == "linear" and method not in ("opspace", "kinematic"):
        raise ValueError("the linear test system has one action space (a force): use --method opspace or kinematic")
    if search is not None and (task == "linear" or METHODS[method][0] != "opspace"):
        raise ValueError(f"--search {search} adds the scripted wrench of an MJX task's operational-space "
                         f"controller: use it with --method opspace or opspace-ft on {', '.join(MJX_TASKS)}, "
                         f"not --task {task} --method {method}")
    if iterations < 0:
        raise ValueError(f"--iterations must be >= 0, got {iterations}")
    if rollouts < 2:
        raise ValueError(f"--rollouts must be >= 2 (a Gaussian dynamics fit needs 2 rollouts), got {rollouts}")
    if seeds < 1 or conditions < 1:
        raise ValueError(f"--seeds and --conditions must be >= 1, got {seeds} and {conditions}")


def _offsets(M: int) -> np.ndarray:
    """``[M, 3]`` base-plate offsets of the training conditions: 0, then a circle of CONDITION_RADIUS."""
    offs = np.zeros((M, 3))
    for i in range(1, M):
        a = 2 * math.pi * (i - 1) / (M - 1)
        offs[i, :2] = CONDITION_RADIUS * math.cos(a), CONDITION_RADIUS * math.sin(a)
    return offs


def _stack(conds):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *conds)


def _make_env(task: str, method: str, search: str | None = None, action_limit: tuple | None = None,
              solver_iterations: int | None = None):
    if task == "linear":
        from vicjax.envs import LinearPointMass

        return LinearPointMass(T=LINEAR_T)
    from vicjax import sim

    if task not in sim.TASKS:
        raise ValueError(f"task {task!r} is not available in this vicjax (available: {', '.join(sorted(sim.TASKS))})")
    control, state = METHODS[method]
    loaded = sim.load_task(task, solver_iterations=solver_iterations) if solver_iterations else task
    return sim.make_env(loaded, control=control, state=state, search=search,
                        action_limit=resolve_action_limit(action_limit, task, method))


def _offset_condition(env, task: str, offset) -> Any:
    """A fresh condition for the base plate moved by ``offset [3]`` (m): the controller is told.

    ``env.make_condition`` re-solves IK for the moved plate (start ``q0``, position-loop target
    ``q*`` and cost target all follow it): the training conditions of ``conditions > 1`` and
    ``Job.eval_condition(..., tell_controller=True)``.
    """
    offset = np.asarray(offset, float)
    if task == "linear":
        # the goal sits at the origin: moving it by +offset is moving the start by -offset
        return jnp.asarray(np.asarray(env.start) - offset, jnp.float32)
    return env.make_condition(plate_offset=offset)


def _mdgps_config(task: str, policy: str, rollouts: int, action_weight: float | None = None,
                  action_ref: str | None = None, cost_points: str | None = None, goal_relative: bool = False,
                  reject_outliers: float | None = None):
    from vicjax.cost import CostConfig
    from vicjax.mdgps import MDGPSConfig
    from vicjax.policy import PolicyConfig

    kw = {}
    if task == "linear":  # the test system: small S-steps and dynamics prior, seconds per run
        kw = dict(sgd_steps=200, em_iters=20, max_clusters=4)
    elif policy != "lg":  # MJX tasks: the S-step also replays the previous 9 iterations' data (MDGPSConfig.sstep_replay)
        kw = dict(sstep_replay=10)
    cost_kw = {}
    if action_weight is not None:
        cost_kw["action_weight"] = float(action_weight)
    if action_ref is not None:
        cost_kw["action_ref"] = action_ref
    if cost_points is not None:
        cost_kw["points"] = cost_points
    if cost_kw:
        kw["cost"] = dataclasses.replace(CostConfig(), **cost_kw)
    if reject_outliers:
        kw["outlier_factor"] = float(reject_outliers)
    return MDGPSConfig(
        algorithm="traj_opt" if policy == "lg" else "mdgps",
        num_samples=rollouts,
        policy=PolicyConfig(ft_input="first" if policy == "nn-ft-first" else "second_last", goal_relative=goal_relative),
        **kw,
    )


def _env_record(env) -> dict:
    from vicjax.rundir import to_jsonable

    if dataclasses.is_dataclass(env):
        rec = {}
        for f in dataclasses.fields(env):
            v = getattr(env, f.name)
            if f.name == "task":
                rec["task"] = getattr(getattr(v, "spec", None), "name", str(v))
                rec["task_spec"] = to_jsonable(v.spec) if hasattr(v, "spec") else None
                continue
            try:
                rec[f.name] = to_jsonable(v)
            except TypeError:
                rec[f.name] = repr(v)
        rec.update(dX=int(env.dX), dU=int(env.dU), T=int(env.T), dt_control=float(env.dt_control))
        return rec
    return {"type": type(env).__name__, "dX": int(env.dX), "dU": int(env.dU), "T": int(env.T)}


@dataclasses.dataclass
class Job:
    """A training job (see the module docstring); built by ``build_job``.

    Attributes:
      config: the resolved configuration (JSON-able; the run's ``config.json``).
      env: the environment (env contract).
      init: ``init(key) -> state`` (pure).
      step: ``step(state, key) -> (state, metrics)`` (jit-compiled), or ``None`` when
        nothing is learned (``kinematic``).
      mdgps_config: the ``MDGPSConfig`` (``None`` for ``kinematic``).
      action_labels: ``dU`` names of the action dimensions.
    """

    config: dict
    env: Any
    init: Callable
    step: Callable | None
    mdgps_config: Any
    action_labels: list[str]

    @property
    def has_network(self) -> bool:
        """Whether a network policy was trained."""
        return self.mdgps_config is not None and self.mdgps_config.uses_network

    def default_policy(self) -> str:
        """``"nn"`` where a network was trained, else ``"lg"``."""
        return "nn" if self.has_network else "lg"

    def describe(self) -> str:
        """One line saying what the job trains (task, method, policy, budget, conditions, seeds)."""
        c = self.config
        return (f"task {c['task']}, method {c['method']}, policy {c['policy']}, {c['iterations']} iterations x "
                f"{c['rollouts']} rollouts, {c['conditions']} condition(s), seed {c['seed']}"
                + (f" (+{c['seeds'] - 1} more seeds, vmapped)" if c["seeds"] > 1 else ""))

    @property
    def goal_relative(self) -> bool:
        """Whether the controllers act on the state relative to the goal (``build_job(goal_relative=)``)."""
        return self.mdgps_config is not None and self.mdgps_config.policy.goal_relative

    def policy(self, state, which: str, condition: int = 0, cond=None):
        """``(policy_fn, params)`` of one single-seed ``state``.

        Args:
          state: a trained state (no seed axis).
          which: ``"nn"`` (the network) or ``"lg"`` (the local controller of ``condition``).
          condition: which condition's local controller.
          cond: the condition pytree the policy will run on (default: training condition
            ``condition``). A goal-relative job's controllers (``goal_relative``) come as
            ``vicjax.mdgps.GoalRelative`` parameters bound to ``cond``'s goal state (a moved,
            told goal moves them with it); ``retarget`` rebinds them, e.g. per trial under
            ``vmap``. Other jobs ignore ``cond``.
        """
        fn, params = self._policy(state, which, condition)
        if not self.goal_relative:
            return fn, params
        from vicjax.mdgps import GoalRelative, goal_relative_fn, goal_state

        home = goal_state(self.env, jax.tree.map(lambda a: a[condition], state.conditions))
        origin = jnp.zeros_like(home) if which == "nn" else home
        params = GoalRelative(params, origin, home)
        return goal_relative_fn(fn), (params if cond is None else self.retarget(params, cond))

    def retarget(self, params, cond):
        """``params`` of ``policy`` bound to the goal of condition ``cond`` (a no-op unless the
        job is goal-relative; jittable, so it can bind each trial's condition under ``vmap``)."""
        from vicjax.mdgps import goal_state, retarget

        return retarget(params, goal_state(self.env, cond)) if self.goal_relative else params

    def _policy(self, state, which: str, condition: int = 0):
        from vicjax.mdgps import lg_policy_fn, network_policy_fn

        if which == "nn":
            if not self.has_network:
                raise ValueError(f"this run trained no network (--policy {self.config['policy']}); use --policy lg")
            return network_policy_fn(self.mdgps_config, self.env), state.policy
        if which == "lg" and isinstance(state, KinematicState):
            plan = jax.tree.map(lambda a: a[condition], state.plan)
            if self.config["task"] == "linear":
                return lg_policy_fn, plan
            from vicjax.sim.scripted import make_waypoint_policy

            return make_waypoint_policy(self.env.dt_control), plan
        if which == "lg":
            return lg_policy_fn, jax.tree.map(lambda a: a[condition], state.local)
        raise ValueError(f"policy must be 'nn' or 'lg', got {which!r}")

    def eval_condition(self, state, offset, tell_controller: bool = False) -> Any:
        """The condition of an evaluation with the base plate moved by ``offset [3]`` (m) (host side).

        Args:
          state: a trained single-seed state; its condition 0 is the nominal (trained) one.
          offset: ``[3]`` base-plate displacement in metres.
          tell_controller: ``False`` (the default, the paper's Table II generalisation test):
            only the plate moves; the start ``q0``, the position loop's target ``q*`` and the
            cost target stay the trained ones (``vicjax.experiments.moved_condition``, the one
            function the Table I/II runner uses too). ``True``: a fresh condition for the
            moved plate (``env.make_condition(plate_offset)``: IK re-solved, so the position
            loop is handed the moved goal, an easier test). The linear test system has no
            plate: either way its goal moves by ``offset`` relative to the start.

        Returns:
          the condition pytree (one condition, no batch axis).
        """
        offset = np.asarray(offset, float)
        nominal = jax.tree.map(lambda a: a[0], state.conditions)
        if offset.shape != (3,):
            raise ValueError(f"offset must have shape (3,), got {offset.shape}")
        if not np.any(offset):
            return nominal
        if tell_controller:
            return _offset_condition(self.env, self.config["task"], offset)
        from vicjax.experiments import moved_condition

        return moved_condition(self, nominal, offset)

    def render_trajectory(self, policy_fn, params, seed: int, cond):
        """``(mj_model, qpos [F, nq], fps)`` of one mean-action rollout on ``cond``, for
        ``vicjax.render`` (``params`` of ``policy``, bound to ``cond``'s goal here)."""
        key = jax.random.key(seed)
        params = self.retarget(params, cond)
        if self.config["task"] == "linear":
            import mujoco

            samples = self.env.rollout(policy_fn, params, key, 1, cond, noise_scale=0.0)
            return mujoco.MjModel.from_xml_string(_linear_scene(self.env)), np.asarray(samples.x[0, :, 0:3]), 1.0 / self.env.dt_control
        samples, info = self.env.rollout_info(policy_fn, params, key, 1, cond, noise_scale=0.0)
        return _mjx_render_trajectory(self.env, policy_fn, params, key, cond, samples, info)


def _linear_scene(env) -> str:
    """An MJCF scene of the point mass (slide joints x, y, z) with its tool points and the goal."""
    off = np.asarray(env.offsets).reshape(3, 3)
    pts = "".join(f'<geom type="sphere" size="0.008" pos="{o[0]} {o[1]} {o[2]}" rgba="0.9 0.6 0.1 1"/>' for o in off)
    goal = "".join(f'<site type="sphere" size="0.009" pos="{o[0]} {o[1]} {o[2]}" rgba="0.1 0.8 0.2 0.6"/>' for o in off)
    return f"""
<mujoco model="linear point mass">
  <visual><global offwidth="1280" offheight="960"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom type="plane" size="1 1 0.01" pos="0 0 -0.3" rgba="0.8 0.8 0.8 1"/>
    <site type="sphere" size="0.02" pos="0 0 0" rgba="0.1 0.8 0.2 0.6"/>{goal}
    <body name="mass">
      <joint name="x" type="slide" axis="1 0 0"/><joint name="y" type="slide" axis="0 1 0"/>
      <joint name="z" type="slide" axis="0 0 1"/>
      <geom type="sphere" size="0.02" rgba="0.2 0.3 0.9 1"/>{pts}
    </body>
  </worldbody>
</mujoco>"""


def _mjx_render_trajectory(env, policy_fn, params, key, cond, samples, info):
    """Replay the arm's joint angles from the rollout's states, with the plate moved as in ``cond``."""
    model = env.task.mj_model
    q = np.asarray(samples.x[0, :, 0:7])
    qpos = np.tile(np.asarray(model.qpos0), (q.shape[0], 1))
    qpos[:, np.asarray(env.arm.qpos_adr)] = q
    body = model.body(env.task.spec.work_body).id
    model = _copy_model(model)
    model.body_pos[body] = model.body_pos[body] + np.asarray(cond.plate_offset)
    return model, qpos, 1.0 / env.dt_control


def _copy_model(model):
    import copy

    return copy.deepcopy(model)


def _kinematic_plan(env, task: str, conds, M: int):
    """The kinematics-only plan of each condition, stacked ``[M, ...]`` (see ``KinematicState``)."""
    if task == "linear":  # PD to the goal with the environment's gains
        from vicjax.mdgps import make_lg_policy

        T, dU, dX = env.T, env.dU, env.dX

        def one(cond):
            K0, _ = env.init_controller(cond)
            k = -K0 @ jnp.asarray(env.target_x, K0.dtype)
            cov = jnp.broadcast_to(1e-8 * jnp.eye(dU, dtype=K0.dtype), (T, dU, dU))
            return make_lg_policy(jnp.broadcast_to(K0, (T, dU, dX)), jnp.broadcast_to(k, (T, dU)), cov)

        return jax.vmap(one)(conds)
    from vicjax.sim.scripted import kinematic_baseline

    plans = [kinematic_baseline(env, jax.tree.map(lambda a, i=i: a[i], conds))[1] for i in range(M)]
    return _stack(plans)


def build_job(task: str = "peg", method: str = "opspace", policy: str = "nn", iterations: int = 10,
              rollouts: int = 4, seed: int = 0, seeds: int = 1, conditions: int = 1,
              action_weight: float | None = None, action_ref: str | None = None, cost_points: str | None = None,
              search: str | None = None, goal_relative: bool = False, action_limit=None,
              solver_iterations: int | None = None, reject_outliers: float | None = None) -> Job:
    """The job for these command-line choices (see ``vicjax-train --help``).

    ``action_weight``: the cost's action penalty ``w_u`` (``vicjax.cost.CostConfig``;
    ``None``: its default, 1e-3). Recorded in ``config["resolved"]["mdgps"]["cost"]``, which
    is where ``job_from_config`` reads it back (so runs saved before the option load as before).
    ``action_ref``: what that penalty is measured from, ``"zero"`` or ``"init"`` (the initial
    controller's constant action, e.g. the contact preload; ``CostConfig.action_ref``;
    ``None``: its default), recorded and read back the same way. ``cost_points``: what the
    cost's point terms measure, ``"plane"`` (the paper's three points) or ``"axis"`` (the tool
    axis only, blind to the turn about it: for ``square``/``mesh``, whose work piece stands at
    an unknown angle; ``CostConfig.points``), recorded and read back the same way.
    ``search``: ``None`` or ``"twist"``: the task's scripted press-and-search strategy runs in
    the operational-space controller and the learner adds a residual wrench
    (``vicjax.sim.MJXEnv.search``; beyond the paper); ``opspace`` methods on MJX tasks only;
    recorded in ``config["resolved"]["env"]`` and read back from there. ``goal_relative``: the
    controllers act on the state relative to their condition's goal state (the network is
    trained on ``x - x*(cond)``, ``vicjax.policy.PolicyConfig.goal_relative``; ``Job.policy``
    returns ``vicjax.mdgps.GoalRelative`` parameters, which ``Job.retarget`` binds to a moved
    goal), recorded in ``config["resolved"]["mdgps"]["policy"]`` and read back from there;
    not with ``kinematic``. ``action_limit``: ``None`` or bounds on what the learned
    controller commands (:func:`resolve_action_limit`: 2 or 6 numbers for a wrench, 1 or 7
    for joint torques; ``vicjax.sim.MJXEnv.action_limit``), recorded in
    ``config["resolved"]["env"]`` and read back from there. ``solver_iterations``: ``None``
    (the scene's own cap, 6) or the physics' Newton iterations per step for every rollout
    (``vicjax.sim.TaskSpec.solver_iterations``: 8 keeps a first contact of many box-box points
    from kicking the part off), MJX tasks only, recorded in
    ``config["resolved"]["env"]["task_spec"]`` and read back from there. ``reject_outliers``:
    ``None`` / ``0`` (off) or the factor of ``vicjax.mdgps.MDGPSConfig.outlier_factor`` (a
    sample costing more than this multiple of its iteration's median is left out of what the
    iteration learns from), recorded in ``config["resolved"]["mdgps"]`` and read back from there.

    Raises:
      ValueError: an unknown or unsupported choice, naming the option.
    """
    _validate(task, method, policy, iterations, rollouts, seeds, conditions, action_weight, action_ref, cost_points,
              search, goal_relative, action_limit, solver_iterations, reject_outliers)
    env = _make_env(task, method, search, action_limit, solver_iterations)
    conds = _stack([(env.default_condition() if not np.any(o) else _offset_condition(env, task, o)) for o in _offsets(conditions)])
    from vicjax.rundir import to_jsonable

    choices = dict(task=task, method=method, policy=policy, iterations=iterations, rollouts=rollouts, seed=seed,
                   seeds=seeds, conditions=conditions)
    if method == "kinematic":
        plan = _kinematic_plan(env, task, conds, conditions)

        def init(key):
            del key
            return KinematicState(jnp.zeros((), jnp.int32), conds, plan)

        config = {**choices, "iterations": 0, "policy": "lg",
                  "resolved": {"env": _env_record(env), "mdgps": None, "condition_offsets": _offsets(conditions)}}
        return Job(to_jsonable(config), env, init, None, None, _action_labels(env, method, task))
    from vicjax.mdgps import make_train

    mcfg = _mdgps_config(task, policy, rollouts, action_weight, action_ref, cost_points, goal_relative, reject_outliers)
    init, step = make_train(mcfg, env, conds)
    config = {**choices, "resolved": {"env": _env_record(env), "mdgps": mcfg, "condition_offsets": _offsets(conditions)}}
    return Job(to_jsonable(config), env, init, step, mcfg, _action_labels(env, method, task))


CHOICES = ("task", "method", "policy", "iterations", "rollouts", "seed", "seeds", "conditions")


def job_from_config(config: dict) -> Job:
    """Rebuild the job of a saved run configuration; refuses one whose resolved settings differ.

    Raises:
      ValueError: the configuration lacks a choice, or this vicjax resolves the same choices
        to other settings (the run was made by another version).
    """
    from vicjax.rundir import config_diff

    missing = [k for k in CHOICES if k not in config]
    if missing:
        raise ValueError(f"run configuration lacks {', '.join(missing)}; it was not written by vicjax-train")
    choices = {k: config[k] for k in CHOICES}
    if config["method"] == "kinematic":
        choices["iterations"] = 10  # resolved to 0 and policy lg either way
    else:
        mdgps_rec = (config.get("resolved") or {}).get("mdgps") or {}
        cost = mdgps_rec.get("cost") or {}
        for field, option in (("action_weight", "action_weight"), ("action_ref", "action_ref"), ("points", "cost_points")):
            if field in cost:
                choices[option] = cost[field]
        env_rec = (config.get("resolved") or {}).get("env") or {}
        if env_rec.get("search") is not None:
            choices["search"] = env_rec["search"]
        if env_rec.get("action_limit") is not None:
            choices["action_limit"] = env_rec["action_limit"]
        if (env_rec.get("task_spec") or {}).get("solver_iterations"):
            choices["solver_iterations"] = env_rec["task_spec"]["solver_iterations"]
        if (mdgps_rec.get("outlier_factor") or 0) > 0:
            choices["reject_outliers"] = mdgps_rec["outlier_factor"]
        pol = mdgps_rec.get("policy") or {}
        if pol.get("goal_relative") is not None:
            choices["goal_relative"] = pol["goal_relative"]
    job = build_job(**choices)
    diff = config_diff(config.get("resolved", {}), job.config["resolved"], added=ADDED_SETTINGS)
    if diff:
        raise ValueError(
            "this run was made with other settings than this vicjax resolves its options to ("
            + "; ".join(diff[:5]) + (f"; and {len(diff) - 5} more" if len(diff) > 5 else "")
            + "): load it with the vicjax version that trained it, or train it again"
        )
    return job


__all__ = ["ACTION_REFS", "COST_POINTS", "SEARCHES", "Job", "KinematicState", "METHODS", "MJX_TASKS", "POLICIES", "TASKS", "build_job",
           "job_from_config", "check_reject_outliers", "check_solver_iterations", "resolve_action_limit", "wrench_limit"]
