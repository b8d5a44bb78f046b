"""Hand-written force-based strategies (feasibility checks, not learning).

:func:`spiral_search` builds a policy for the ``opspace`` environments of any insertion
task: press the part onto the goal's face, search in an Archimedean spiral around the
nominal goal position, and once the tip has dropped into the goal, push it home with the
lateral force released (the bore guides it). The policy is memoryless (a function of the
state and the time step, as the contract's ``policy_fn``), so it runs inside the batched
rollout.

The weak-hybrid position loop pulls towards ``q*`` (the *seated* pose) with joint-space
springs, which couple the blocked axial motion into lateral and rotational wrenches at the
tool. The strategy cancels that pull with a constant feed-forward wrench ``f_ff``: the
position loop's wrench at the goal's entrance pose, ``-(J^T)^+ tau_pos(q_entry)``,
computed once on the host.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vicjax.control import loop_stiffness_torque
from vicjax.sim.env import TOOL_IN_GOAL, Condition, MJXEnv, _host_site, host_tcp_jacobian, ik


class SpiralParams(NamedTuple):
    """Parameters of :func:`spiral_policy` (all arrays; a pytree).

    Attributes:
      goal: ``[3]`` nominal goal entrance (world).
      axis: ``[3]`` goal axis (out of the goal; insertion goes along ``-axis``).
      lat: ``[2, 3]`` two unit vectors spanning the goal's face.
      f_ff: ``[6]`` feed-forward wrench cancelling the position loop at the entrance.
      press: axial force while searching (N).
      insert_force: axial force once in the goal (N).
      k_lat: lateral stiffness towards the search point (N/m).
      d_lat, d_ax: lateral / axial damping (N s/m).
      pitch: spiral pitch (m per turn).
      speed: search speed along the spiral (m/s).
      t_search: time (s) the press and the spiral start; before it the tip hovers
        ``hover`` above the entrance (free space: no friction, so the lateral loop settles).
      hover: hover height above the entrance (m).
      k_ax: axial stiffness of the hover (N/m).
      insert_depth: depth (m) below the entrance that counts as "in the goal".
      offset: ``[2]`` search centre relative to ``goal`` in ``lat`` coordinates (m).
      spiral: 1.0 to search, 0.0 for a straight-down insertion at ``offset``.
    """

    goal: jax.Array
    axis: jax.Array
    lat: jax.Array
    f_ff: jax.Array
    press: jax.Array
    insert_force: jax.Array
    k_lat: jax.Array
    d_lat: jax.Array
    d_ax: jax.Array
    pitch: jax.Array
    speed: jax.Array
    t_search: jax.Array
    hover: jax.Array
    k_ax: jax.Array
    insert_depth: jax.Array
    offset: jax.Array
    spiral: jax.Array


def position_loop_wrench(env: MJXEnv, cond: Condition, depth: float = 0.0) -> np.ndarray:
    """``[6]`` wrench (world, at the tcp) the weak-hybrid position loop exerts at rest at the
    pose ``depth`` below the goal entrance: ``(J^T)^+ (-Kp (q - q*))`` (host, float64)."""
    task = env.task
    gp, gR = _host_site(task, task.goal_site, np.asarray(cond.plate_offset, float))
    R = gR @ TOOL_IN_GOAL
    q = ik(task, gp - depth * gR[:, 2], R, q_init=np.asarray(cond.q_star, float))
    J = host_tcp_jacobian(task, q)
    tau = -np.asarray(env.gains.s1) * loop_stiffness_torque(env.gains, J, q - np.asarray(cond.q_star, float), xp=np)
    return np.linalg.lstsq(J.T, tau, rcond=None)[0]


def spiral_search(env: MJXEnv, cond: Condition | None = None, *, press: float = 3.0, insert_force: float = 10.0,
                  k_lat: float = 2000.0, d_lat: float = 60.0, d_ax: float = 40.0, pitch: float = 0.00025,
                  speed: float = 0.006, t_search: float = 1.0, hover: float = 0.001, k_ax: float = 1000.0,
                  insert_depth: float = 0.0002,
                  offset=(0.0, 0.0), spiral: bool = True):
    """``(policy_fn, params)`` of the press / spiral-search / insert strategy for ``env``.

    A physics workload of the tests and the rollout benchmarks, kept as it is so their
    figures stay comparable; the tasks' strategies are :func:`vicjax.sim.gearset.task_strategy`
    (``peg``'s is a spiral too). Known flaw: the default ``insert_depth`` (0.2 mm past the
    entrance) is met by a part still on the face whenever the grasp puts its tip deeper than
    the kinematics believe (grasp std 0.2 mm in z); the search then stops (``task_strategy``'s
    threshold is 1 mm).

    Args:
      env: an ``opspace`` :class:`MJXEnv`.
      cond: the condition (default: ``env.default_condition()``).
      offset: search centre off the nominal goal in the goal face (m) — with
        ``spiral=False`` this is a straight-down insertion that far off.
      others: see :class:`SpiralParams`.

    Raises:
      ValueError: ``env`` is not an ``opspace`` environment.
    """
    if env.control != "opspace":
        raise ValueError(f"spiral_search needs an 'opspace' environment, got control={env.control!r}")
    cond = env.default_condition() if cond is None else cond
    gp, gR = _host_site(env.task, env.task.goal_site, np.asarray(cond.plate_offset, float))
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    params = SpiralParams(
        goal=f32(gp), axis=f32(gR[:, 2]), lat=f32(gR[:, :2].T), f_ff=f32(-position_loop_wrench(env, cond)),
        press=f32(press), insert_force=f32(insert_force), k_lat=f32(k_lat), d_lat=f32(d_lat), d_ax=f32(d_ax),
        pitch=f32(pitch), speed=f32(speed), t_search=f32(t_search), hover=f32(hover), k_ax=f32(k_ax),
        insert_depth=f32(insert_depth),
        offset=f32(offset), spiral=f32(1.0 if spiral else 0.0),
    )
    return make_spiral_policy(env.dt_control), params


@functools.lru_cache(maxsize=None)
def make_spiral_policy(dt_control: float):
    """The memoryless spiral-search ``policy_fn`` for control period ``dt_control``."""

    def policy(p: SpiralParams, x, ft, t, eps):
        del ft, eps
        tip, vel = x[14:17], x[23:26]
        rel = tip - p.goal
        depth = -rel @ p.axis
        lat_pos = p.lat @ rel  # [2]
        lat_vel = p.lat @ vel
        ax_vel = vel @ p.axis
        time = t.astype(jnp.float32) * dt_control
        s = jnp.maximum(time - p.t_search, 0.0) * p.speed * p.spiral
        theta = jnp.sqrt(4 * jnp.pi * s / p.pitch)
        radius = p.pitch * theta / (2 * jnp.pi)
        ref = p.offset + radius * jnp.stack([jnp.cos(theta), jnp.sin(theta)])
        inside = depth > p.insert_depth
        f_lat2 = jnp.where(inside, -p.d_lat * lat_vel, p.k_lat * (ref - lat_pos) - p.d_lat * lat_vel)
        searching = time >= p.t_search
        f_hover = p.k_ax * (p.hover + depth)  # height = -depth
        f_ax = jnp.where(inside, -p.insert_force, jnp.where(searching, -p.press, f_hover)) - p.d_ax * ax_vel
        force = p.lat.T @ f_lat2 + f_ax * p.axis
        return p.f_ff + jnp.concatenate([force, jnp.zeros(3)])

    return policy





# --------------------------------------------------------------------------------------
# Kinematics-only baseline: joint-space way-points tracked by the stiff joint PD loop.
# --------------------------------------------------------------------------------------
class WaypointParams(NamedTuple):
    """Joint way-points of :func:`waypoint_policy`.

    Attributes:
      q: ``[K, 7]`` joint way-points (IK of target poses).
      t: ``[K]`` their times (s), increasing; the reference is piecewise linear between
        them and holds the last one.
    """

    q: jax.Array
    t: jax.Array


@functools.lru_cache(maxsize=None)
def make_waypoint_policy(dt_control: float):
    """The ``policy_fn`` of the kinematics-only baseline (``joint_pd`` environments)."""

    def policy(p: WaypointParams, x, ft, t, eps):
        del x, ft, eps
        time = t.astype(jnp.float32) * dt_control
        return jax.vmap(lambda qk: jnp.interp(time, p.t, qk), in_axes=1)(p.q)

    return policy


def kinematic_baseline(env: MJXEnv, cond: Condition | None = None, *, t_above: float = 1.0,
                       t_goal: float = 2.5, above: float = 0.002):
    """``(policy_fn, params)`` of the paper's *kinematics only* baseline for an insertion task.

    Way-points: the start ``q0`` (t = 0), the pose ``above`` m over the nominal goal
    (t = ``t_above``), the target pose ``q*`` (t = ``t_goal``), from IK of the nominal
    goal; tracked by the stiff joint PD of a ``joint_pd`` environment. Deterministic: it
    succeeds only when the goal is where the model says it is.

    Raises:
      ValueError: ``env`` is not a ``joint_pd`` environment.
    """
    if env.control != "joint_pd":
        raise ValueError(f"kinematic_baseline needs a 'joint_pd' environment, got control={env.control!r}")
    cond = env.default_condition() if cond is None else cond
    gp, gR = _host_site(env.task, env.task.goal_site, np.asarray(cond.plate_offset, float))
    q_above = ik(env.task, gp + above * gR[:, 2], gR @ TOOL_IN_GOAL, q_init=np.asarray(cond.q_star, float))
    q = jnp.asarray(np.stack([np.asarray(cond.q0), q_above, np.asarray(cond.q_star)]), jnp.float32)
    params = WaypointParams(q=q, t=jnp.asarray([0.0, t_above, t_goal], jnp.float32))
    return make_waypoint_policy(env.dt_control), params


__all__ = ["SpiralParams", "WaypointParams", "kinematic_baseline", "make_spiral_policy", "make_waypoint_policy",
           "position_loop_wrench", "spiral_search"]
