"""Controllers: pure functions ``(model, data, action) -> joint torques [7]``.

Three controllers of the paper (Luo et al. 2019, Sec. IV-A and "Assembly Performance
Results"), evaluated at every physics substep on the current MJX ``data``:

- :func:`weak_hybrid_torque` — *ours*, Eq. (weak_hybrid)::

      tau = S1 [-Kp (q - q*) - Kd (qd - qd*)] + S2 J(q)^T F_tip
            + [I - J^T J^T+] tau_null + g(q)

  with ``q*`` from inverse kinematics of the target end-effector pose (computed once per
  task/condition, :func:`vicjax.sim.env.ik`), ``qd* = 0``, small diagonal joint gains, and
  ``F_tip = [Fx, Fy, Fz, Mx, My, Mz]`` (world frame, at the tool-centre point) the
  6-D action. The paper writes the position loop as ``K (q - q*)`` with negative gains;
  here the gains are positive and the signs explicit. ``tau_null`` is a joint-space
  posture term ``-Kn (q - q*)`` projected into the null space of ``J^T``; it is off by
  default (``Kn = 0``) because the position loop already holds the posture.
- :func:`torque_control` — baseline *iLQG with torque control*: the action is the 7 joint
  torques.
- :func:`joint_pd` — baseline *kinematics only*: the action is a joint-angle reference
  (from IK of target poses / way-points), tracked with stiff joint PD gains.

``g(q)``: the arm's bodies have MuJoCo gravity compensation (``gravcomp = 1``) routed
through the actuators (``actuatorgravcomp``): the simulator adds the exact ``g(q)`` of
the current state to every joint's actuator force, and clips the sum at the joint's
torque limit (``actuatorfrcrange``), as the Sawyer firmware does for its torque mode.
The functions here therefore return ``tau - g(q)`` (the actuator command), clipped to the
torque limits; :func:`gravity_torque` gives ``g(q)`` for analysis.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from vicjax._mjx import mjx

from vicjax._checks import check_shape


@dataclass(frozen=True)
class ArmIndex:
    """Static indices of the arm inside an MJX model (hashable: a jit-static argument).

    Attributes:
      qpos_adr, dof_adr: ``[7]`` qpos / dof addresses of joints j0..j6.
      tcp_site: site id of the tool-centre point (the controlled end-effector frame).
      torque_limit: ``[7]`` joint torque limits (N m).
      root_body: the arm's root body (MJX expresses ``cdof`` about its subtree COM).
    """

    qpos_adr: tuple
    dof_adr: tuple
    tcp_site: int
    torque_limit: tuple
    root_body: int

    @classmethod
    def from_task(cls, task) -> "ArmIndex":
        """The :class:`ArmIndex` of a :class:`vicjax.sim.Task`."""
        root = int(task.mj_model.body_rootid[task.held_body])
        return cls(task.qpos_adr, task.dof_adr, task.tcp_site, task.torque_limit, root)


@dataclass(frozen=True)
class WeakHybridGains:
    """Gains of Eq. (weak_hybrid); all ``[7]`` tuples (joint space) or floats.

    The environments use :func:`default_gains` (inertia-scaled, 5 rad/s): a position
    loop 16x softer than the kinematics-only baseline's; ``S1 = S2 = I``, no null-space
    term, except where the task's spec sets a task-space loop
    (``TaskSpec.loop_task_kp`` / ``loop_kn``: ``peg``, ``gear``). The class defaults are the same
    gains rounded for the Sawyer-like arm.

    ``task_kp`` (``[6]``, N/m and N m/rad; empty: off) replaces the diagonal stiffness
    ``K_qp = diag(kp)`` by the joint-space matrix ``K_qp(q) = J^T diag(task_kp) J``
    (:func:`loop_stiffness_torque`): the same loop on ``q - q*``, shaped so that its
    end-effector stiffness is diagonal. It leaves the arm's redundancy without stiffness:
    pair it with the null-space term ``kn``. With diagonal joint gains, this arm's end-effector compliance
    couples axes (``C = J K_qp^-1 J^T``: 1.1 mm of lateral slide per mm the tip is held
    back vertically at the peg goal), so a part resting on a surface with ``q*`` below it is
    pushed sideways (measured: 7 mm off the bore axis with zero wrench). Damping stays
    ``diag(kd)``.
    """

    kp: tuple = (70.0, 60.0, 42.0, 44.0, 14.0, 14.0, 12.5)
    kd: tuple = (28.0, 24.0, 17.0, 17.5, 5.5, 5.5, 5.0)
    s1: tuple = (1.0,) * 7
    s2: tuple = (1.0,) * 7
    kn: tuple = (0.0,) * 7
    damping: float = 1e-4  # Tikhonov damping of the pseudo-inverse (only used when kn != 0)
    task_kp: tuple = ()


@dataclass(frozen=True)
class JointPDGains:
    """Stiff joint PD gains of the kinematics-only baseline (``[7]`` tuples)."""

    kp: tuple = (1100.0, 950.0, 680.0, 700.0, 220.0, 218.0, 200.0)
    kd: tuple = (110.0, 95.0, 68.0, 70.0, 22.0, 22.0, 20.0)


def inertia_scaled_gains(mass_diag, omega: float, zeta: float = 1.0) -> tuple[tuple, tuple]:
    """``(kp, kd)`` giving every joint natural frequency ``omega`` and damping ratio ``zeta``.

    ``kp_i = M_ii omega^2``, ``kd_i = 2 zeta M_ii omega`` with ``M_ii [7]`` the diagonal of
    the joint-space inertia (armature included). Equal joint bandwidths make the free-space
    motion to ``q*`` nearly a straight line in joint space.
    """
    md = [float(v) for v in mass_diag]
    return tuple(m * omega**2 for m in md), tuple(2 * zeta * m * omega for m in md)


def default_gains(control: str, mass_diag, task_kp: tuple = (), kn: float = 0.0):
    """Default gains of ``control``: weak hybrid at omega = 5 rad/s, joint PD at 20 rad/s.

    Args:
      control: ``"opspace"`` | ``"torque"`` | ``"joint_pd"``.
      mass_diag: ``[7]`` joint-space inertia diagonal at a representative posture.
      task_kp: ``opspace`` only: ``[6]`` task-space loop stiffness replacing the diagonal
        joint stiffness (:attr:`WeakHybridGains.task_kp`; empty: off); damping stays the
        5 rad/s joint damping.
      kn: ``opspace`` only: null-space stiffness on every joint (with ``task_kp``).
    """
    if control == "opspace":
        kp, kd = inertia_scaled_gains(mass_diag, 5.0)
        task_kp = tuple(float(v) for v in task_kp)
        if task_kp and (len(task_kp) != 6 or not all(v > 0 for v in task_kp)):
            raise ValueError(f"task_kp must be 6 positive stiffnesses (or empty), got {task_kp}")
        if kn < 0:
            raise ValueError(f"kn must be >= 0, got {kn}")
        return WeakHybridGains(kp=kp, kd=kd, task_kp=task_kp, kn=(float(kn),) * 7)
    if control == "joint_pd":
        kp, kd = inertia_scaled_gains(mass_diag, 20.0)
        return JointPDGains(kp=kp, kd=kd)
    return None


def arm_state(data: mjx.Data, arm: ArmIndex) -> tuple[jax.Array, jax.Array]:
    """``(q [7], qd [7])`` of the arm."""
    return data.qpos[jnp.array(arm.qpos_adr)], data.qvel[jnp.array(arm.dof_adr)]


def point_jacobian(data: mjx.Data, point: jax.Array, arm: ArmIndex) -> tuple[jax.Array, jax.Array]:
    """Translational and rotational Jacobians of a point on the tool w.r.t. the arm joints.

    Every arm joint is an ancestor of the tool, so the Jacobian is the motion-dof
    formula of ``mjx.jac`` without its tree mask: ``jacp_i = v_i + w_i x (p - c_root)``,
    ``jacr_i = w_i`` with ``(w_i, v_i) = cdof_i`` about the root subtree COM.

    Args:
      data: MJX data with ``cdof`` and ``subtree_com`` (after ``com_pos``).
      point: ``[3]`` world position of a point rigidly attached to the tool.
      arm: static indices.

    Returns:
      ``(jacp [3, 7], jacr [3, 7])`` so that ``v_point = jacp @ qd``, ``omega = jacr @ qd``.
    """
    cdof = data.cdof[jnp.array(arm.dof_adr)]  # [7, 6], (w, v) about the root's subtree COM
    offset = point - data.subtree_com[arm.root_body]
    jacp = cdof[:, 3:] + jnp.cross(cdof[:, :3], offset)
    return jacp.T, cdof[:, :3].T


def tip_jacobian(data: mjx.Data, arm: ArmIndex) -> jax.Array:
    """``J [6, 7]``: geometric Jacobian of the tool-centre point, rows ``[v; omega]`` (world)."""
    jacp, jacr = point_jacobian(data, data.site_xpos[arm.tcp_site], arm)
    return jnp.concatenate([jacp, jacr], axis=0)


def _clip(tau: jax.Array, arm: ArmIndex) -> jax.Array:
    lim = jnp.asarray(arm.torque_limit, tau.dtype)
    return jnp.clip(tau, -lim, lim)


def loop_stiffness_torque(gains: WeakHybridGains, J, dq, xp=jnp):
    """``K_qp dq [7]``: the stiffness part of the weak position loop (before ``S1``).

    ``diag(kp) dq``, or ``J^T diag(task_kp) J dq`` where ``gains.task_kp`` is set.

    Args:
      gains: the loop's gains; J: ``[6, 7]`` tool Jacobian at the current ``q``;
      dq: ``[7]`` ``q - q*``.
      xp: array namespace: ``jax.numpy`` in the controller, ``numpy`` for the host-side
        (float64) models of the loop in ``vicjax.sim.scripted``.
    """
    if gains.task_kp:
        return J.T @ (xp.asarray(gains.task_kp, dtype=J.dtype) * (J @ dq))
    return xp.asarray(gains.kp) * dq


def weak_hybrid_torque(data: mjx.Data, action: jax.Array, q_star: jax.Array, arm: ArmIndex,
                       gains: WeakHybridGains = WeakHybridGains()) -> jax.Array:
    """Eq. (weak_hybrid): joint command for the desired tool wrench ``action``.

    Args:
      data: current MJX data (kinematics from the last forward pass).
      action: ``[6]`` ``F_tip = [Fx, Fy, Fz (N), Mx, My, Mz (N m)]``, world frame, at
        the tool-centre point: the wrench the tool should apply to the environment.
      q_star: ``[7]`` IK joint target of the target end-effector pose.
      arm: static indices.
      gains: static gains.

    Returns:
      ``[7]`` actuator command ``tau - g(q)`` clipped to the torque limits (``g(q)`` is
      added by the simulator, see module docstring).
    """
    q, qd = arm_state(data, arm)
    J = tip_jacobian(data, arm)
    stiff = loop_stiffness_torque(gains, J, q - q_star)
    tau = jnp.asarray(gains.s1) * (-stiff - jnp.asarray(gains.kd) * qd) + jnp.asarray(gains.s2) * (J.T @ action)
    if any(k != 0.0 for k in gains.kn):
        # I - J^T (J^T)^+, with (J^T)^+ = (J J^T + lambda I)^-1 J.
        JJt = J @ J.T + gains.damping * jnp.eye(6, dtype=J.dtype)
        proj = jnp.eye(7, dtype=J.dtype) - J.T @ jnp.linalg.solve(JJt, J)
        tau = tau + proj @ (-jnp.asarray(gains.kn) * (q - q_star))
    return _clip(tau, arm)


def torque_control(data: mjx.Data, action: jax.Array, arm: ArmIndex) -> jax.Array:
    """Baseline torque control: ``action [7]`` joint torques (gravity added by the sim), clipped."""
    del data
    return _clip(action, arm)


def joint_pd(data: mjx.Data, q_ref: jax.Array, arm: ArmIndex, gains: JointPDGains = JointPDGains()) -> jax.Array:
    """Kinematics-only baseline: stiff PD to the joint reference ``q_ref [7]``; returns ``[7]``."""
    q, qd = arm_state(data, arm)
    tau = -jnp.asarray(gains.kp) * (q - q_ref) - jnp.asarray(gains.kd) * qd
    return _clip(tau, arm)


def gravity_torque(data: mjx.Data, arm: ArmIndex) -> jax.Array:
    """``g(q) [7]``: the gravity compensation the simulator adds (``qfrc_gravcomp``)."""
    return data.qfrc_gravcomp[jnp.array(arm.dof_adr)]


CONTROLLERS = ("opspace", "torque", "joint_pd")
ACTION_DIM = {"opspace": 6, "torque": 7, "joint_pd": 7}


def limit_action(action: jax.Array, limit: tuple | None) -> jax.Array:
    """``action [..., dU]`` clipped to ``[-limit, limit]`` per component (``limit``: ``[dU]``
    positive bounds, e.g. a commanded-wrench limit in N and N m); unchanged for ``None``."""
    if limit is None:
        return action
    lim = jnp.asarray(limit, action.dtype)
    return jnp.clip(action, -lim, lim)


def check_action(control: str, action) -> None:
    """Raise ``ValueError`` unless ``action`` has shape ``[ACTION_DIM[control]]``."""
    if control not in ACTION_DIM:
        raise ValueError(f"unknown controller {control!r}; known: {', '.join(CONTROLLERS)}")
    check_shape(f"action ({control})", action, (ACTION_DIM[control],))


def command(control: str, data: mjx.Data, action: jax.Array, q_star: jax.Array, arm: ArmIndex,
            gains=None) -> jax.Array:
    """Dispatch to the controller named ``control`` (static); returns the ``[7]`` command.

    Raises:
      ValueError: unknown controller or an action of the wrong shape (at trace time).
    """
    check_action(control, action)
    if control == "opspace":
        return weak_hybrid_torque(data, action, q_star, arm, gains or WeakHybridGains())
    if control == "torque":
        return torque_control(data, action, arm)
    return joint_pd(data, action, arm, gains or JointPDGains())


__all__ = [
    "ACTION_DIM",
    "ArmIndex",
    "CONTROLLERS",
    "JointPDGains",
    "WeakHybridGains",
    "arm_state",
    "check_action",
    "command",
    "default_gains",
    "inertia_scaled_gains",
    "gravity_torque",
    "joint_pd",
    "limit_action",
    "loop_stiffness_torque",
    "point_jacobian",
    "tip_jacobian",
    "torque_control",
    "weak_hybrid_torque",
]
