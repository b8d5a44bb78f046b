"""Scripted strategies: hand-written controllers for the insertion tasks (baselines and
feasibility checks, not learning).

- Force-based, for ``opspace`` environments: :func:`task_strategy` (the press /
  search / insert strategy of each task, :func:`twist_search` with the defaults of
  :data:`STRATEGY`: an impedance descending onto the goal, a lateral Archimedean spiral
  for ``peg`` / ``gear``, a yaw sweep for ``square`` / ``mesh``, released at the measured
  depth), and :func:`spiral_search` (press, spiral, push home; the physics workload of the
  rollout tests and benchmarks). The strategy ``MJXEnv(search="twist")`` runs inside its
  controller is :func:`task_strategy`'s, registered here as the search ``"twist"``
  (:func:`vicjax.sim.env.register_search`).
- Kinematics only, for ``joint_pd`` environments (the paper's *kinematics only*
  baseline): joint way-points from inverse kinematics of the nominal geometry, tracked by
  the stiff joint PD loop: :func:`kinematic_baseline` (``peg``: start, just above the
  goal, the goal) and :func:`waypoint_baseline` (the gear-set tasks, :data:`WAYPOINTS`).

Every policy is memoryless (a function of the state, the F/T reading and the time step,
a :data:`vicjax.types.PolicyFn`), so it runs inside the batched rollout. Their parameters
are computed once on the host (native MuJoCo, float64) from the condition's nominal goal.

The weak-hybrid position loop pulls towards ``q*`` (the *seated* pose) with joint-space
springs, which couple the blocked axial motion into lateral and rotational wrenches at the
tool. :func:`spiral_search` cancels that pull with a constant feed-forward wrench, the
position loop's wrench at the goal's entrance pose (:func:`position_loop_wrench`);
:func:`twist_search` with a linear model of it about the entrance (:func:`loop_model`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vicjax.control import loop_stiffness_torque
from vicjax.sim.env import (
    POINT_OFFSET,
    TOOL_IN_GOAL,
    Condition,
    MJXEnv,
    SearchStrategy,
    host_site,
    host_tcp_jacobian,
    ik,
    register_search,
    task_gains,
)
from vicjax.sim.gearset import GEAR, MESH, SQUARE, mesh_yaw

# --------------------------------------------------------------------------------------
# Host geometry helpers.
# --------------------------------------------------------------------------------------
def _rot_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """``[3, 3]`` rotation by ``angle`` (rad) about the unit vector ``axis`` (Rodrigues)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _goal_frame(env, cond) -> tuple[np.ndarray, np.ndarray]:
    """Nominal goal site pose (world) of ``cond``: ``(pos [3], R [3, 3])`` (host, float64)."""
    return host_site(env.task, env.task.goal_site, np.asarray(cond.plate_offset, float))


def tool_pose(env, cond, height: float, yaw: float = 0.0, lateral=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """World pose ``(pos [3], R [3, 3])`` of the tool-centre point ``height`` above the goal
    entrance along the goal axis (negative: below), ``lateral [2]`` off the axis in the goal's
    x/y, turned ``yaw`` (rad) about the goal axis from the nominal goal orientation."""
    gp, gR = _goal_frame(env, cond)
    axis = gR[:, 2]
    pos = gp + height * axis + gR[:, 0] * lateral[0] + gR[:, 1] * lateral[1]
    return pos, _rot_about(axis, yaw) @ gR @ TOOL_IN_GOAL


def _rot_err(R: np.ndarray, R_ref: np.ndarray) -> np.ndarray:
    """Rotation-vector error from ``R`` towards ``R_ref`` (small-angle, world frame)."""
    return 0.5 * sum(np.cross(R[:, i], R_ref[:, i]) for i in range(3))


def _equilibrium_q(env, cond, pos: np.ndarray, rot: np.ndarray, iters: int = 100) -> np.ndarray:
    """Joint angles holding the tcp at ``(pos, rot)`` that the weak-hybrid loop settles in:
    the pose constraint with the loop's joint-spring energy ``(q - q*)^T Kp (q - q*)``
    minimal over the arm's redundancy (no null-space torque left) — host, float64."""
    task = env.task
    m = task.mj_model
    d = mujoco.MjData(m)
    qs = np.asarray(cond.q_star, float)
    q = ik(task, pos, rot, q_init=qs)
    Winv = np.diag(1.0 / (np.asarray(env.gains.kp) * np.asarray(env.gains.s1)))
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(iters):
        d.qpos[list(task.qpos_adr)] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        R = d.site_xmat[task.tcp_site].reshape(3, 3)
        e = np.concatenate([pos - d.site_xpos[task.tcp_site], _rot_err(R, rot)])
        mujoco.mj_jacSite(m, d, jp, jr, task.tcp_site)
        J = np.concatenate([jp, jr])[:, list(task.dof_adr)]
        Jw = Winv @ J.T @ np.linalg.inv(J @ Winv @ J.T)
        dq = Jw @ e + (np.eye(7) - Jw @ J) @ (qs - q) * 0.5
        q = q + dq
        if np.abs(dq).max() < 1e-12:
            break
    return q


def loop_wrench(env, cond, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """``[6]`` wrench (world, at the tcp) of the weak-hybrid position loop at rest at the tool
    pose ``(pos, rot)``: ``(J^T)^+ (-S1 Kp (q - q*))`` at the loop's equilibrium joint angles
    for that pose (:func:`_equilibrium_q`; host, float64)."""
    q = _equilibrium_q(env, cond, pos, rot)
    J = host_tcp_jacobian(env.task, q)
    tau = -np.asarray(env.gains.s1) * loop_stiffness_torque(env.gains, J, q - np.asarray(cond.q_star, float), xp=np)
    return np.linalg.lstsq(J.T, tau, rcond=None)[0]


def loop_damping(env, cond, height: float = 0.0) -> np.ndarray:
    """``[6, 6]`` Cartesian damping of the loop's ``-S1 Kd qd`` at the pose ``height`` above the
    entrance, ``D = (J^T)^+ S1 Kd J^+`` (wrench ``-D [v; omega]``), translational block only
    (the rotational rows and columns are zero)."""
    pe, Re = tool_pose(env, cond, height)
    J = host_tcp_jacobian(env.task, _equilibrium_q(env, cond, pe, Re))
    Jp = np.linalg.pinv(J)
    D = Jp.T @ np.diag(np.asarray(env.gains.kd) * np.asarray(env.gains.s1)) @ Jp
    # Only the translational block: cancelling the wrist's rotational damping with a 20 Hz
    # estimate destabilises the light, heavily armatured wrist (the loop's damping acts
    # at every substep; a sampled cancellation of it lags by up to one control period).
    D[3:, :] = 0.0
    D[:, 3:] = 0.0
    return D


def loop_model(env, cond, height: float = 0.0, dp: float = 0.001, dr: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """Linear model of :func:`loop_wrench` about the pose ``height`` above the goal entrance:
    ``(w0 [6], K [6, 6])`` with ``w(pose) ~ w0 + K [p - p_e; theta]`` (``theta`` the rotation
    vector from the entrance orientation), by central differences."""
    pe, Re = tool_pose(env, cond, height)
    w0 = loop_wrench(env, cond, pe, Re)
    K = np.zeros((6, 6))
    for i in range(6):
        e = np.zeros(3)
        e[i % 3] = 1.0
        if i < 3:
            wp = loop_wrench(env, cond, pe + dp * e, Re)
            wm = loop_wrench(env, cond, pe - dp * e, Re)
            K[:, i] = (wp - wm) / (2 * dp)
        else:
            wp = loop_wrench(env, cond, pe, _rot_about(e, dr) @ Re)
            wm = loop_wrench(env, cond, pe, _rot_about(e, -dr) @ Re)
            K[:, i] = (wp - wm) / (2 * dr)
    return w0, K

# --------------------------------------------------------------------------------------
# Spiral search (press, spiral, push home).
# --------------------------------------------------------------------------------------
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
    gp, gR = host_site(task, task.goal_site, np.asarray(cond.plate_offset, float))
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

    The physics workload of the rollout tests and benchmarks (their figures are of this
    strategy); the tasks' strategies are :func:`task_strategy` (``peg``'s is a spiral too).
    Limitation: the default ``insert_depth`` (0.2 mm past the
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
    gp, gR = host_site(env.task, env.task.goal_site, np.asarray(cond.plate_offset, float))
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
# Scripted force-based strategy: press, search (spiral and/or twist), insert.
# --------------------------------------------------------------------------------------
class TwistParams(NamedTuple):
    """Parameters of the :func:`twist_search` policy (all arrays; a pytree).

    Attributes:
      goal: ``[3]`` nominal goal entrance (world); axis: ``[3]`` goal axis (out of the goal).
      lat: ``[2, 3]`` the goal's x and y axes (world).
      R_goal: ``[3, 3]`` nominal tool orientation at the goal (world).
      p_entry: ``[3]`` tcp at the entrance; w0 ``[6]``, K ``[6, 6]``: the weak-hybrid
        position loop's rest wrench there and its pose derivative (:func:`loop_model`),
        cancelled so that the policy's own impedance rules; D ``[6, 6]``: the loop's
        translational damping (:func:`loop_damping`; kept, not cancelled).
      start_height, v_desc, hover: the axial reference starts ``start_height`` above the
        entrance, descends at ``v_desc`` (m/s) to ``hover`` above it, stays there until
        ``t_search`` (the arm settles), then goes on down to the seated depth.
      press, insert_force: axial force cap before / after the part has dropped in (N).
      k_lat, d_lat, k_ax, d_ax: translational stiffness (N/m) and damping (N s/m).
      offset: ``[2]`` lateral aim off the nominal goal (goal x/y, m).
      yaw0: yaw aim about the goal axis (rad); yaw_amp, yaw_rate: twist search, a
        triangle wave of amplitude ``yaw_amp`` about ``yaw0`` at the angular speed
        ``yaw_rate`` (rad, rad/s): during the approach the yaw reference ramps from
        ``yaw0`` to ``yaw0 - yaw_amp`` (reached at ``t_ramp`` <= ``t_search``), from
        ``t_search`` on it sweeps up to ``yaw0 + yaw_amp`` and back, and so on. The
        policy is not told the work piece's angle: every sweep passes every orientation
        within ``yaw0 -+ yaw_amp``.
      yaw_phase: where the triangle wave starts at ``t_search``, in quarter periods: 0 at
        its low end (the approach ramps the reference there), 1 at ``yaw0`` going up (no
        ramp), 2 at the top, 3 at ``yaw0`` going down.
      t_ramp: time (s) the approach's yaw ramp ends (see ``yaw_amp``).
      release_depth: depth (m) past the entrance at which the yaw is released to the fit
        (the yaw reference becomes the current yaw: the faces or teeth that have caught
        the part turn it, or the free-turning work piece, into line).
      pitch, speed: spiral search pitch (m/turn) and speed along it (m/s).
      t_search: time (s) the search starts; insert_depth: depth (m) past the entrance that
        counts as "dropped in" (then lateral and yaw stiffness are released).
      spiral, twist: 1.0 / 0.0 switches of the two searches.
      goal_depth: seated depth (m).
      jam_moment, jam_lift: jam relief of the twist search (off when ``jam_moment`` is 0 or
        the twist is off): while the part has not
        dropped in (``release_depth``) and the filtered F/T reading's moment about the tool
        axis exceeds ``jam_moment`` (N m; a twist blocked by the work piece: the `mesh`
        gear's teeth wedged on the mating gear's), the axial push is replaced by a lift of
        ``jam_lift`` (N) until the moment falls, and the sweep goes on.
    """

    goal: object
    axis: object
    lat: object
    R_goal: object
    p_entry: object
    w0: object
    K: object
    D: object
    start_height: object
    v_desc: object
    hover: object
    press: object
    insert_force: object
    k_lat: object
    d_lat: object
    k_ax: object
    d_ax: object
    offset: object
    yaw0: object
    yaw_amp: object
    yaw_rate: object
    yaw_phase: object
    t_ramp: object
    release_depth: object
    pitch: object
    speed: object
    t_search: object
    insert_depth: object
    spiral: object
    twist: object
    goal_depth: object
    jam_moment: object
    jam_lift: object


# Per-task defaults of the strategy (see mjcf/README.md for the reasoning). The square and
# mesh sweeps search the work piece's unknown start angle (U(-45, 45) deg / any tooth
# phase per trial): the yaw lags the loop's rest orientation by ~0.4 s (the wrist's
# damping against the loop's stiffness), so the reference's amplitude exceeds the half
# period (45 deg / 9 deg) the sweep has to cover (measured: +-55 deg at 30 deg/s turns the
# part +-40 deg; +-25 deg at 40 deg/s about +-17 deg). Faster approach (30 mm/s, 0.2 s
# settle) leaves time for a full sweep of the 5 s episode.
STRATEGY = {
    # peg: a spiral of 0.5 mm pitch (the spoked tip's radial clearance is 0.35 mm) at 10 mm/s, held
    # with 2 kN/m: with the default 1 kN/m the part sticks on the face beside the bore (3 N press,
    # friction 0.3) and 38 of 48 trials seat, with 2 kN/m 48/48 and 254/256 (seeds 0 and 1 of
    # `python benchmarks/bench_mjx_success.py --tasks peg --kinds force --trials 128 --seed S`);
    # "in" is 1 mm past the entrance: the strategy sees the
    # tip through the nominal grasp, 0.2 mm std off in depth, so a smaller threshold stops the
    # search of a part still on the face
    "peg": dict(spiral=True, pitch=0.0005, speed=0.01, k_lat=2000.0, insert_depth=0.001),
    "gear": dict(press=4.0, insert_force=8.0, spiral=True, twist=False, pitch=0.0004, speed=0.003),
    # square: the lateral gain holds the socket over the shaft against the misaligned
    # contact, which tips the socket over a corner of the shaft (1-1.5 mm off with 1000
    # N/m); 0.35 mm past the entrance (the socket in the chamfers, 0.5 mm) the yaw is
    # released and the push rises, so the chamfers can turn the shaft into line (nominal
    # start: 16/16 seated with it, 0/16 without: caught past the faces, the socket dragged
    # the shaft round at 3 N)
    "square": dict(press=3.0, insert_force=8.0, spiral=False, twist=True, yaw_amp=math.radians(55.0),
                   yaw_rate=math.radians(30.0), v_desc=0.03, settle=0.2, k_lat=3000.0, d_lat=40.0,
                   insert_depth=0.00035, release_depth=0.00035),
    # mesh: the bore slides onto the shaft first; "in" is when the teeth have meshed. Jam
    # relief: a sweep that wedges the teeth on the mating gear's (the moment about the axis
    # climbs to 2-6 N m against ~0.1 N m while sweeping; the part tilts 2 deg and stops) lifts
    # it with 2 N and lets its yaw go (paired runs, 3 x 64 trials: 173 -> 184 seated, none lost)
    "mesh": dict(press=3.0, insert_force=8.0, spiral=False, twist=True, yaw_amp=math.radians(25.0),
                 yaw_rate=math.radians(40.0), v_desc=0.03, settle=0.2,
                 insert_depth=MESH["shaft_height"] - MESH["thickness"] + 0.001, jam_moment=1.0, jam_lift=2.0),
}


def twist_search(env, cond=None, *, offset=(0.0, 0.0), yaw0: float = 0.0, search: bool = True,
                 start_height: float | None = None, v_desc: float = 0.015, hover: float = 0.002, settle: float = 0.5, press: float = 3.0,
                 insert_force: float = 8.0, k_lat: float = 1000.0, d_lat: float = 0.0, k_ax: float = 1000.0,
                 d_ax: float = 0.0, yaw_amp: float = 0.0,
                 yaw_rate: float = 0.0, pitch: float = 0.0004, speed: float = 0.003, t_search: float | None = None,
                 insert_depth: float = 0.001, release_depth: float | None = None, yaw_phase: float = 0.0,
                 spiral: bool = False,
                 twist: bool = False, jam_moment: float = 0.0, jam_lift: float = 0.0):
    """``(policy_fn, params)`` of the press / search / insert strategy for an ``opspace`` env.

    A Cartesian impedance about a reference pose, in the 6-D wrench action. Translation:
    the weak-hybrid position loop's stiffness and damping are cancelled by their linear
    model about the goal entrance (:func:`loop_model`, :func:`loop_damping`) and the tool
    is pulled laterally to the reference with ``k_lat``/``d_lat``. Orientation: no sampled
    feedback (a 20 Hz rotational loop destabilises the light, armatured wrist); the action
    moves the position loop's rest orientation to the reference (the nominal orientation
    turned by the yaw reference), and the loop, evaluated at every substep, holds it. Axially it follows a reference descending from ``start_height`` at ``v_desc``, the push
    capped at ``press`` (so on contact it presses lightly) and, once the tip is
    ``insert_depth`` past the entrance, at ``insert_force``. Searches while not yet in: a
    lateral Archimedean spiral around ``offset`` (``spiral``) and/or a twist about the goal
    axis, a triangle-wave yaw sweep ``yaw0 -+ yaw_amp`` (``twist``; the reference ramps to
    ``yaw0 - yaw_amp`` during the approach, so the first sweep after ``t_search`` crosses
    the whole range); once the tip is ``release_depth`` past the entrance (the part has
    dropped into the chamfers / between the teeth: the axial position has advanced) the
    yaw is released to the fit, once ``insert_depth`` past it the lateral stiffness too,
    and the push rises to ``insert_force``. Jam relief (``jam_moment > 0``, with the twist):
    while a moment about the tool axis beyond ``jam_moment`` says the twist is blocked, the
    part is lifted with ``jam_lift`` and its yaw let go. The work piece's angle is not an input: the
    sweep is a search, ended by the measured depth. Memoryless in ``(x, ft, t)``: it runs
    inside the batched rollout. ``search=False`` turns both searches off (a straight
    insertion at ``offset``/``yaw0``, yaw held).

    Args:
      env: an ``opspace`` :class:`vicjax.sim.env.MJXEnv`.
      cond: its condition (default ``env.default_condition()``); the strategy aims at the
        condition's *nominal* goal (the true goal may be off by the trial's goal error).
      others: see :class:`TwistParams` (SI units, angles in rad).

    Returns:
      ``(policy_fn, params)``: ``policy_fn(params, x [dX], ft [6], t, eps) -> [6]``.

    Raises:
      ValueError: ``env`` is not ``opspace``, a non-positive force / speed, a negative
        ``yaw_amp`` / ``yaw_rate`` / ``jam_moment`` / ``jam_lift``, or a twist with
        ``yaw_amp > 0`` and ``yaw_rate = 0``.
    """
    if env.control != "opspace":
        raise ValueError(f"twist_search needs an 'opspace' environment, got control={env.control!r}")
    if press <= 0 or insert_force <= 0 or v_desc <= 0:
        raise ValueError("press, insert_force and v_desc must be positive")
    if yaw_amp < 0 or yaw_rate < 0 or (twist and search and yaw_amp > 0 and yaw_rate == 0):
        raise ValueError(f"yaw_amp and yaw_rate must be >= 0 (yaw_rate > 0 for a twist), got {yaw_amp}, {yaw_rate}")
    if jam_moment < 0 or jam_lift < 0:
        raise ValueError(f"jam_moment and jam_lift must be >= 0, got {jam_moment}, {jam_lift}")
    cond = env.default_condition() if cond is None else cond
    spec = env.task.spec
    h0 = spec.start_height if start_height is None else start_height
    gp, gR = _goal_frame(env, cond)
    pe, Re = tool_pose(env, cond, 0.0)
    w0, K = loop_model(env, cond)
    ts = ((h0 - hover) / v_desc + settle) if t_search is None else t_search
    t_ramp = min(yaw_amp / yaw_rate, ts) if yaw_rate > 0 else ts
    release = insert_depth if release_depth is None else release_depth
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    params = TwistParams(
        goal=f32(gp), axis=f32(gR[:, 2]), lat=f32(gR[:, :2].T), R_goal=f32(Re), p_entry=f32(pe), w0=f32(w0),
        K=f32(K), D=f32(loop_damping(env, cond)), start_height=f32(h0), v_desc=f32(v_desc), hover=f32(hover), press=f32(press),
        insert_force=f32(insert_force), k_lat=f32(k_lat), d_lat=f32(d_lat), k_ax=f32(k_ax), d_ax=f32(d_ax),
        offset=f32(offset), yaw0=f32(yaw0), yaw_amp=f32(max(yaw_amp, 1e-6)),
        yaw_rate=f32(yaw_rate), yaw_phase=f32(yaw_phase), t_ramp=f32(max(t_ramp, 1e-6)), release_depth=f32(release), pitch=f32(pitch), speed=f32(speed), t_search=f32(ts),
        insert_depth=f32(insert_depth), spiral=f32(1.0 if (spiral and search) else 0.0),
        twist=f32(1.0 if (twist and search) else 0.0), goal_depth=f32(spec.goal_depth),
        jam_moment=f32(jam_moment), jam_lift=f32(jam_lift),
    )
    return make_twist_policy(env.dt_control), params


def task_strategy(env, cond=None, **overrides):
    """:func:`twist_search` with the task's defaults of :data:`STRATEGY` (``overrides`` win)."""
    kw = dict(STRATEGY.get(env.task.spec.name, {}))
    kw.update(overrides)
    return twist_search(env, cond, **kw)


def _rotvec_err(ex, ey, ez, R_ref):
    return 0.5 * (jnp.cross(ex, R_ref[:, 0]) + jnp.cross(ey, R_ref[:, 1]) + jnp.cross(ez, R_ref[:, 2]))


def _rot_about_jnp(axis, angle):
    Kx = jnp.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return jnp.eye(3) + jnp.sin(angle) * Kx + (1 - jnp.cos(angle)) * Kx @ Kx


@functools.lru_cache(maxsize=None)
def make_twist_policy(dt_control: float):
    """The memoryless ``policy_fn(params, x [32|38], ft [6], t, eps) -> F_tip [6]`` of
    :func:`twist_search` for control period ``dt_control``."""
    def policy(p: TwistParams, x, ft, t, eps):
        del eps
        p0, p1, p2 = x[14:17], x[17:20], x[20:23]
        v0 = x[23:26]
        ex, ey = (p1 - p0) / POINT_OFFSET, (p2 - p0) / POINT_OFFSET
        ez = jnp.cross(ex, ey)
        time = t.astype(jnp.float32) * dt_control
        rel = p0 - p.goal
        height = rel @ p.axis
        inside = -height > p.insert_depth
        out = jnp.where(inside, 0.0, 1.0)
        lat_pos, lat_vel = p.lat @ rel, p.lat @ v0
        ax_vel = v0 @ p.axis
        tau = jnp.maximum(time - p.t_search, 0.0)
        # lateral: spiral search around the aim; released (damping only) once in
        s = tau * p.speed * p.spiral
        theta = jnp.sqrt(4 * jnp.pi * s / p.pitch)
        radius = p.pitch * theta / (2 * jnp.pi)
        ref = p.offset + radius * jnp.stack([jnp.cos(theta), jnp.sin(theta)])
        f_lat = out * p.k_lat * (ref - lat_pos) - p.d_lat * lat_vel
        # axial: impedance to a descending reference, push capped
        # (down to ``hover`` above the entrance, settle there until ``t_search``, go on down)
        h_ref = jnp.where(time < p.t_search, jnp.maximum(p.start_height - p.v_desc * time, p.hover),
                          p.hover - p.v_desc * (time - p.t_search))
        h_ref = jnp.maximum(h_ref, -p.goal_depth)
        cap = jnp.where(inside, p.insert_force, p.press)
        f_ax = jnp.maximum(p.k_ax * (h_ref - height) - p.d_ax * ax_vel, -cap)
        # jam relief: a twist blocked by the work piece (moment about the axis) lifts the part
        # and lets its yaw go (the wrist's twisting moment is what wedges it)
        dropped = -height > p.release_depth
        jammed = (p.twist * p.jam_moment > 0) & (jnp.abs(ft[5]) > p.jam_moment) & ~dropped
        f_ax = jnp.where(jammed, p.jam_lift, f_ax)
        # orientation: no sampled feedback (the wrist is light and heavily armatured); the
        # loop's rest orientation is moved to the nominal one turned by the yaw reference
        # (twist search: ramp to the low end during the approach, then a triangle wave
        # over yaw0 -+ yaw_amp; once dropped in, the current yaw, i.e. yaw left to the fit)
        u = p.yaw_rate * tau / p.yaw_amp + p.yaw_phase  # amplitudes swept since the low end (period 4)
        pre = time < p.t_search
        w_start = 1.0 - jnp.abs(jnp.mod(p.yaw_phase, 4.0) - 2.0)
        wave = jnp.where(pre, w_start * jnp.minimum(time / p.t_ramp, 1.0), 1.0 - jnp.abs(jnp.mod(u, 4.0) - 2.0))
        yaw_ref = p.yaw0 + p.twist * p.yaw_amp * wave
        yaw_now = -(_rotvec_err(ex, ey, ez, p.R_goal) @ p.axis)
        released = dropped | jammed
        yaw = jnp.where(released, yaw_now, yaw_ref)
        force = p.lat.T @ f_lat + f_ax * p.axis
        # cancel the position loop at (current position, reference orientation)
        dev = jnp.concatenate([p0 - p.p_entry, yaw * p.axis])
        loop = p.w0 + p.K @ dev
        return jnp.concatenate([force, jnp.zeros(3)]) - loop

    return policy


# --------------------------------------------------------------------------------------
# Kinematics-only baseline: joint-space way-points tracked by the stiff joint PD loop.
# --------------------------------------------------------------------------------------
class WaypointParams(NamedTuple):
    """Joint way-points of :func:`make_waypoint_policy`'s policy.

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
    gp, gR = host_site(env.task, env.task.goal_site, np.asarray(cond.plate_offset, float))
    q_above = ik(env.task, gp + above * gR[:, 2], gR @ TOOL_IN_GOAL, q_init=np.asarray(cond.q_star, float))
    q = jnp.asarray(np.stack([np.asarray(cond.q0), q_above, np.asarray(cond.q_star)]), jnp.float32)
    params = WaypointParams(q=q, t=jnp.asarray([0.0, t_above, t_goal], jnp.float32))
    return make_waypoint_policy(env.dt_control), params


# (height above the goal entrance (m), yaw about the goal axis (rad), time (s)) after the
# start pose (t = 0). Nominal geometry: the baseline knows where the model says things are.
WAYPOINTS = {
    "gear": ((0.002, 0.0, 1.2), (-GEAR["shaft_height"], 0.0, 2.7)),
    "square": ((0.002, 0.0, 1.0), (0.002, math.radians(SQUARE["shaft_yaw_deg"]), 1.8),
               (-SQUARE["shaft_height"], math.radians(SQUARE["shaft_yaw_deg"]), 3.3)),
    "mesh": ((0.002, 0.0, 1.0), (-(MESH["shaft_height"] - MESH["thickness"]) + 0.002, 0.0, 1.8),
             (-(MESH["shaft_height"] - MESH["thickness"]) + 0.002, mesh_yaw(), 2.5),
             (-MESH["shaft_height"], mesh_yaw(), 3.5)),
}


def waypoint_targets(env, cond=None, waypoints=None) -> tuple[np.ndarray, np.ndarray]:
    """Joint way-points of the kinematics-only baseline: ``(q [K, 7], t [K])``.

    ``q[0]`` is the condition's start ``q0`` (t = 0); the others are the IK (host,
    float64) of the tool poses of ``waypoints`` (default ``WAYPOINTS[task]``): height above
    the nominal goal entrance along its axis and yaw about it (:func:`tool_pose`).

    Raises:
      KeyError: no default way-points for the task; ValueError: times not increasing.
    """
    cond = env.default_condition() if cond is None else cond
    wps = WAYPOINTS[env.task.spec.name] if waypoints is None else waypoints
    ts = np.array([0.0] + [w[2] for w in wps])
    if np.any(np.diff(ts) <= 0):
        raise ValueError(f"way-point times must increase, got {ts}")
    qs = [np.asarray(cond.q0, float)]
    for h, yaw, _ in wps:
        pos, rot = tool_pose(env, cond, h, yaw)
        qs.append(ik(env.task, pos, rot, q_init=qs[-1]))
    return np.stack(qs), ts


def waypoint_baseline(env, cond=None, waypoints=None):
    """``(policy_fn, params)`` of the kinematics-only baseline for a ``joint_pd`` env: the
    way-points of :func:`waypoint_targets`, piecewise linear in joint space, tracked by the
    stiff joint PD loop (:func:`make_waypoint_policy`).

    Raises:
      ValueError: ``env`` is not a ``joint_pd`` environment.
    """
    if env.control != "joint_pd":
        raise ValueError(f"waypoint_baseline needs a 'joint_pd' environment, got control={env.control!r}")
    q, t = waypoint_targets(env, cond, waypoints)
    params = WaypointParams(q=jnp.asarray(q, jnp.float32), t=jnp.asarray(t, jnp.float32))
    return make_waypoint_policy(env.dt_control), params


# --------------------------------------------------------------------------------------
# The search of MJXEnv(search="twist").
# --------------------------------------------------------------------------------------
def strategy_env(env: MJXEnv) -> MJXEnv:
    """``env`` with the controller gains the task's scripted strategy is tuned on
    (:func:`vicjax.sim.env.task_gains` with ``search``): for running :func:`task_strategy` as the
    whole policy, as ``MJXEnv(search="twist")`` runs it under a residual. ``square`` / ``mesh``:
    the diagonal joint loop; ``peg`` / ``gear``: ``env`` unchanged."""
    return dataclasses.replace(env, gains=task_gains(env.task, env.control, search=True))


def task_strategy_params(env: MJXEnv, cond: Condition) -> TwistParams:
    """:class:`TwistParams` of :func:`task_strategy` for ``cond`` (what :meth:`MJXEnv.make_condition`
    stores in :attr:`Condition.search` for ``search="twist"``)."""
    return task_strategy(env, cond)[1]


#: The search ``"twist"``: :func:`task_strategy` run inside the controller, the policy's action a
#: residual wrench added to it.
TWIST = register_search("twist", SearchStrategy(policy=make_twist_policy, params=task_strategy_params))


__all__ = [
    "STRATEGY", "TWIST", "WAYPOINTS", "SpiralParams", "TwistParams", "WaypointParams", "kinematic_baseline",
    "loop_damping", "loop_model", "loop_wrench", "make_spiral_policy", "make_twist_policy", "make_waypoint_policy",
    "position_loop_wrench", "spiral_search", "strategy_env", "task_strategy", "task_strategy_params", "tool_pose",
    "twist_search",
    "waypoint_baseline", "waypoint_targets",
]
