"""From a ``vicjax.config.JobConfig`` to a runnable job: environment, train step, policies.

A job is what ``vicjax-train`` trains and ``vicjax-eval``/``vicjax-render`` load back: the
environment of the task and method, the MDGPS configuration, the pure ``init(key)`` and the
jit-compiled ``step(state, key)`` of ``vicjax.mdgps.make_train``, and how to get a policy
function and its parameters out of a trained state. ``build_job(config)`` is deterministic in
its configuration; the job's ``config`` (saved as the run's ``config.json``) records every resolved
setting, and loading a run rebuilds the job from the saved choices and checks that the
resolved settings still agree (so a run made by another vicjax version, with other
defaults, is refused with the differences rather than silently mis-loaded).

Mapping of the paper's Table I rows (``--method``) to environments
(``vicjax.config.METHOD_CONTROL``):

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

import copy
import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vicjax import config as C
from vicjax.config import METHOD_CONTROL, JobConfig, config_diff, resolve_action_limit, to_jsonable
from vicjax.cost import CostConfig
from vicjax.mdgps import (GoalRelative, MDGPSConfig, goal_relative_fn, goal_state, lg_policy_fn, make_lg_policy,
                          make_train, network_policy_fn, retarget)
from vicjax.envs import LinearPointMass
from vicjax.policy import PolicyConfig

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
    control = METHOD_CONTROL[method][0]
    if control == "opspace":
        return ["Fx [N]", "Fy [N]", "Fz [N]", "Mx [N m]", "My [N m]", "Mz [N m]"]
    if control == "torque":
        return [f"tau{i} [N m]" for i in range(env.dU)]
    return [f"q{i} ref [rad]" for i in range(env.dU)]


def _offsets(M: int) -> np.ndarray:
    """``[M, 3]`` base-plate offsets of the training conditions: 0, then a circle of CONDITION_RADIUS."""
    offs = np.zeros((M, 3))
    for i in range(1, M):
        a = 2 * math.pi * (i - 1) / (M - 1)
        offs[i, :2] = CONDITION_RADIUS * math.cos(a), CONDITION_RADIUS * math.sin(a)
    return offs


def _stack(conds):
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *conds)


def _make_env(env_cfg: C.EnvConfig):
    task, method = env_cfg.task, env_cfg.method
    if task == "linear":
        return LinearPointMass(T=LINEAR_T)
    from vicjax import sim  # here, not at the top: importing vicjax.sim loads MuJoCo and MJX

    if task not in sim.TASKS:
        raise ValueError(f"task {task!r} is not available in this vicjax (available: {', '.join(sorted(sim.TASKS))})")
    control, state = METHOD_CONTROL[method]
    n = env_cfg.solver_iterations
    loaded = sim.load_task(task, solver_iterations=n) if n else task
    return sim.make_env(loaded, control=control, state=state, search=env_cfg.search, impl=env_cfg.physics,
                        protocol=env_cfg.protocol,
                        action_limit=resolve_action_limit(env_cfg.action_limit, task, method))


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


def _mdgps_config(config: JobConfig) -> MDGPSConfig:
    """The ``MDGPSConfig`` a job's options resolve to."""
    alg, task = config.algorithm, config.env.task
    kw = {}
    if task == "linear":  # the test system: small S-steps and dynamics prior, seconds per run
        kw = dict(sgd_steps=200, em_iters=20, max_clusters=4)
    elif alg.policy != "lg":  # MJX tasks: the S-step also replays the previous 9 iterations' data (MDGPSConfig.sstep_replay)
        kw = dict(sstep_replay=10)
    cost_kw = {}
    if alg.action_weight is not None:
        cost_kw["action_weight"] = float(alg.action_weight)
    if alg.action_ref is not None:
        cost_kw["action_ref"] = alg.action_ref
    if alg.cost_points is not None:
        cost_kw["points"] = alg.cost_points
    if cost_kw:
        kw["cost"] = dataclasses.replace(CostConfig(), **cost_kw)
    if alg.reject_outliers:
        kw["outlier_factor"] = float(alg.reject_outliers)
    return MDGPSConfig(
        algorithm="traj_opt" if alg.policy == "lg" else "mdgps",
        num_samples=alg.rollouts,
        policy=PolicyConfig(ft_input="first" if alg.policy == "nn-ft-first" else "second_last",
                            goal_relative=alg.goal_relative),
        **kw,
    )


def _env_record(env) -> dict:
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
      job_config: the ``vicjax.config.JobConfig`` it was built from.
    """

    config: dict
    env: Any
    init: Callable
    step: Callable | None
    mdgps_config: Any
    action_labels: list[str]
    job_config: JobConfig | None = None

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
        """Whether the controllers act on the state relative to the goal (``--goal-relative``)."""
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
        home = goal_state(self.env, jax.tree.map(lambda a: a[condition], state.conditions))
        origin = jnp.zeros_like(home) if which == "nn" else home
        params = GoalRelative(params, origin, home)
        return goal_relative_fn(fn), (params if cond is None else self.retarget(params, cond))

    def retarget(self, params, cond):
        """``params`` of ``policy`` bound to the goal of condition ``cond`` (a no-op unless the
        job is goal-relative; jittable, so it can bind each trial's condition under ``vmap``)."""
        return retarget(params, goal_state(self.env, cond)) if self.goal_relative else params

    def _policy(self, state, which: str, condition: int = 0):
        if which == "nn":
            if not self.has_network:
                raise ValueError(f"this run trained no network (--policy {self.config['policy']}); use --policy lg")
            return network_policy_fn(self.mdgps_config, self.env), state.policy
        if which == "lg" and isinstance(state, KinematicState):
            plan = jax.tree.map(lambda a: a[condition], state.plan)
            if self.config["task"] == "linear":
                return lg_policy_fn, plan
            from vicjax.sim.scripted import make_waypoint_policy  # here: importing vicjax.sim loads MuJoCo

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
            cost target stay the trained ones (:func:`moved_condition`, the one function the
            Table I/II runner uses too). ``True``: a fresh condition for the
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
        return moved_condition(self, nominal, offset)

    def render_trajectory(self, policy_fn, params, seed: int, cond):
        """``(mj_model, qpos [F, nq], fps)`` of one mean-action rollout on ``cond``, for
        ``vicjax.render`` (``params`` of ``policy``, bound to ``cond``'s goal here)."""
        key = jax.random.key(seed)
        params = self.retarget(params, cond)
        if self.config["task"] == "linear":
            import mujoco  # here: only rendering needs MuJoCo for the linear system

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
    return copy.deepcopy(model)


def _kinematic_plan(env, task: str, conds, M: int):
    """The kinematics-only plan of each condition, stacked ``[M, ...]`` (see ``KinematicState``)."""
    if task == "linear":  # PD to the goal with the environment's gains
        T, dU, dX = env.T, env.dU, env.dX

        def one(cond):
            K0, _ = env.init_controller(cond)
            k = -K0 @ jnp.asarray(env.target_x, K0.dtype)
            cov = jnp.broadcast_to(1e-8 * jnp.eye(dU, dtype=K0.dtype), (T, dU, dU))
            return make_lg_policy(jnp.broadcast_to(K0, (T, dU, dX)), jnp.broadcast_to(k, (T, dU)), cov)

        return jax.vmap(one)(conds)
    from vicjax.sim.scripted import kinematic_baseline  # here: importing vicjax.sim loads MuJoCo

    plans = [kinematic_baseline(env, jax.tree.map(lambda a, i=i: a[i], conds))[1] for i in range(M)]
    return _stack(plans)


def moved_condition(job, nominal, offset):
    """The nominal condition with only the base plate moved by ``offset [3]`` (m).

    The controller is not told: ``q0``, the position loop's ``q*`` and the target points stay
    those of ``nominal``; ``vicjax-eval --base-offset`` and the Table II runner
    (``vicjax.experiments``) both use this function (``Job.eval_condition``; its
    ``tell_controller=True`` re-solves IK for the moved plate instead, which hands the goal to
    the position loop). The linear test system has no plate; there the start moves relative
    to the goal.

    Args:
      job: a ``Job`` (only ``job.config["task"]`` is read).
      nominal: one condition (no batch axis).
      offset: ``[3]`` plate displacement in metres.
    """
    offset = np.asarray(offset, float)
    if job.config["task"] == "linear":
        return jnp.asarray(np.asarray(nominal) - offset, jnp.float32)
    return nominal._replace(plate_offset=jnp.asarray(np.asarray(nominal.plate_offset) + offset, jnp.float32))


def build_job(config: JobConfig | None = None) -> Job:
    """The job of ``config`` (``vicjax.config.JobConfig``; ``None``: the default job).

    The job's ``config`` (the run's ``config.json``) is ``config.flat()`` (with
    ``--method kinematic`` recorded as ``iterations=0``, ``policy="lg"``: nothing is learned)
    plus ``"resolved"``: the environment's fields, the ``MDGPSConfig`` and the condition
    offsets, which ``job_from_config`` compares to refuse a run this vicjax resolves differently.

    Raises:
      ValueError: an unknown or unsupported choice, naming the option (``vicjax.config.validate``).
    """
    config = JobConfig() if config is None else config
    if not isinstance(config, JobConfig):
        raise TypeError(f"build_job takes a vicjax.config.JobConfig (vicjax.config.job_config(task=...)), got "
                        f"{type(config).__name__}")
    task, method, M = config.env.task, config.env.method, config.env.conditions
    if method == "kinematic":  # nothing is learned: the plan is the local controller
        config = config.replace(iterations=0, policy="lg")
    env = _make_env(config.env)
    conds = _stack([(env.default_condition() if not np.any(o) else _offset_condition(env, task, o)) for o in _offsets(M)])
    record = config.flat()
    if method == "kinematic":
        plan = _kinematic_plan(env, task, conds, M)

        def init(key):
            del key
            return KinematicState(jnp.zeros((), jnp.int32), conds, plan)

        rec = {**record, "resolved": {"env": _env_record(env), "mdgps": None, "condition_offsets": _offsets(M)}}
        return Job(to_jsonable(rec), env, init, None, None, _action_labels(env, method, task), config)
    mcfg = _mdgps_config(config)
    init, step = make_train(mcfg, env, conds)
    rec = {**record, "resolved": {"env": _env_record(env), "mdgps": mcfg, "condition_offsets": _offsets(M)}}
    return Job(to_jsonable(rec), env, init, step, mcfg, _action_labels(env, method, task), config)


def job_from_config(config: dict) -> Job:
    """Rebuild the job of a saved run configuration (``Job.config``, ``config.json``'s ``"config"``).

    Raises:
      ValueError: the configuration lacks an option, or this vicjax resolves the same options
        to other settings: the run was made by another vicjax version (the message says which
        settings differ).
    """
    job = build_job(C.from_flat(config))
    diff = config_diff(config.get("resolved", {}), job.config["resolved"])
    if diff:
        raise ValueError(
            "this run was made by another vicjax version, which resolves its options to other settings ("
            + "; ".join(diff[:5]) + (f"; and {len(diff) - 5} more" if len(diff) > 5 else "")
            + "): load it with the vicjax version that trained it, or train it again"
        )
    return job


__all__ = ["CONDITION_RADIUS", "Job", "KinematicState", "build_job", "job_from_config", "moved_condition"]
