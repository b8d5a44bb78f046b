"""The MJX environment: batched rollouts of one task (:class:`vicjax.types.Env` and
:class:`vicjax.types.HasRolloutInfo`).

State of the paper (``x``, ``dX = 32``)::

    x = [q (7), qd (7), p0, p1, p2 (9), v0, v1, v2 (9)]

``q, qd``: arm joint angles/velocities; ``p0`` the tool-centre point (nominal tip of the
held part, from the arm's kinematics: the grasp offset is invisible to it, as on the real
robot), ``p1 = p0 + r x_tool``, ``p2 = p0 + r y_tool`` (``r = POINT_OFFSET``): three
points defining the tool plane; ``v_i = J_i(q) qd`` their velocities. The augmented state
appends the filtered F/T reading: ``[x, f]`` (``dX = 38``).

F/T reading ``f [6] = [Fx, Fy, Fz, Mx, My, Mz]``: the wrench the tool (the sensor's child
subtree: sensor body, gripper, part) applies to the environment, in the sensor frame
(z along the tool axis, away from the arm), moments about the sensor origin, with the
tool's own weight biased out; averaged over the control period, plus the paper's noise
(std ``FT_NOISE_STD``), through a first-order low-pass filter
``f_{t+1} = f_t + a (f_meas - f_t)``, ``a = dt / (tau_f + dt)``, whose state is carried
through the rollout. In static contact, with the position loop and joint friction
contributing nothing, ``f[:3] = R_sensor^T F_tip``.

Timing: the policy acts at ``1 / dt_control`` (20 Hz); each control step is
``n_substeps`` physics steps (``dt_control / timestep``: 25 x 2 ms), the controller's
torque law evaluated at every substep with the held action. The physics engine is
:attr:`MJXEnv.impl`: MJX's JAX backend (the reference), its Warp backend, or MuJoCo's native
C engine called back from the rollout (:mod:`vicjax.sim.native`).

Trial variation (all from the rollout key, per sample): initial joint offsets
``N(0, q0_std)``; grasp offset of the part in the gripper ``N(0, grasp_pos_std)`` (x, y,
z) and ``N(0, grasp_rot_std_deg)`` (about x, y, z); the goal's true position off
nominal ``N(0, goal_offset_std)`` in x, y; the work piece's hinge angles (``square``:
the shaft, ``mesh``: the mating gear) ``U(-work_angle_range_deg, +work_angle_range_deg)``
off nominal; F/T noise; the policy's ``eps ~ N(0, I)`` scaled by ``noise_scale``. The grasp offset and goal error are applied by vmapping over
per-sample copies of ``model.body_pos`` / ``model.body_quat``.

Precision: the physics, the controllers' torque laws and the state's kinematics trace
with ``jax.default_matmul_precision("highest")`` (:func:`vicjax._linalg.full_precision`
on :meth:`MJXEnv.rollout_info`, :meth:`MJXEnv.x0_mean`, :meth:`MJXEnv.point_jacobians_at`
and :meth:`MJXEnv.init_controller`). On NVIDIA GPUs JAX's default float32 matmul is TF32
(a 10-bit mantissa, relative error ~1e-3 per product), which is far coarser than the
sub-millimetre clearances of the tasks; on the CPU the setting changes nothing.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from vicjax._mjx import mjx

from vicjax import control as ctl
from vicjax._checks import check_shape
from vicjax._linalg import full_precision
from vicjax.sim.tasks import Task, load_task
from vicjax.types import PolicyFn, Samples

POINT_OFFSET = 0.05  # m, distance of p1, p2 from the tool-centre point
FT_NOISE_STD = (2.0, 2.0, 0.5, 0.5, 0.5, 0.1)  # Fx, Fy (N); Fz (N); Mx, My (N m); Mz (N m)
GRAVITY = np.array([0.0, 0.0, -9.81])
# Tool orientation at the goal, in the goal frame: tool z = -goal z (pointing into the
# goal), tool x = goal y, tool y = goal x (the Sawyer's neutral wrist orientation).
TOOL_IN_GOAL = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

#: The reset protocols of :attr:`MJXEnv.protocol`: the work piece's start angle uniform over
#: any orientation / tooth phase (``TaskSpec.work_angle_range_deg``), or the variation the
#: paper's resets leave (``TaskSpec.paper_work_angle_deg``).
PROTOCOLS = ("unknown-angle", "paper")
#: The physics backends of :attr:`MJXEnv.impl` (``"auto"`` resolves to one of the others).
IMPLS = ("auto", "jax", "warp", "native")
#: MJX's Warp backend sizes its contact buffer for all the trials of a rollout together
#: (``naconmax``) and its constraint rows per trial (``njmax``). The shipped scenes in contact
#: reach 3-9 contacts and 31-80 constraint rows per trial (``python
#: benchmarks/bench_mjx_backends.py``: ``warp_nacon``, ``warp_nefc_max``); these budgets leave
#: several times that. A contact or row past them is dropped by Warp.
WARP_NCONMAX_PER_TRIAL = 64
WARP_NJMAX = 256
_WARP_INSTALL = ('pip install "vicjax[warp]" (NVIDIA Warp, warp-lang; MJX carries its own copy of MuJoCo Warp) '
                 'with a CUDA build of JAX (pip install "vicjax[warp,cuda12]")')


class Condition(NamedTuple):
    """One initial condition (leaves stack along a leading axis for vmapping).

    Attributes:
      plate_offset: ``[3]`` offset of the work body (base plate) from its nominal pose (m).
      q0: ``[7]`` nominal initial joint angles (IK of the start pose).
      q_star: ``[7]`` IK joint angles of the target end-effector pose (the goal).
      points_target: ``[9]`` the three tool points at the target pose.
      search: ``None``, or the parameters of the scripted strategy (``search="twist"``:
        :class:`vicjax.sim.scripted.TwistParams`) that an environment with ``MJXEnv.search``
        adds under the policy's action; they aim at this condition's nominal goal (a plate
        moved without telling the controller keeps them).
    """

    plate_offset: jax.Array
    q0: jax.Array
    q_star: jax.Array
    points_target: jax.Array
    search: Any = None


class Variation(NamedTuple):
    """Scales of the per-trial randomisation (scalars; traced, so changing them does not
    recompile). Defaults come from the task's spec (:meth:`MJXEnv.default_variation`).

    Attributes:
      goal_offset_std: goal position error std in x, y (m).
      grasp_pos_std: grasp position offset std (m).
      grasp_rot_std_deg: grasp rotation offset std (deg).
      q0_std: initial joint angle offset std (rad).
      ft_noise: multiplies the F/T noise std (1 = the paper's).
      work_angle_deg: half-width (deg) of the uniform random start angle of the work
        piece's hinges around ``work_angle_center_deg`` (the task's ``work_angle_range_deg``
        by default, its ``paper_work_angle_deg`` under the paper protocol; 0 in scenes without
        such hinges, and when omitted).
      work_angle_center_deg: the centre (deg, off the scene's nominal angle) of that range.
    """

    goal_offset_std: jax.Array
    grasp_pos_std: jax.Array
    grasp_rot_std_deg: jax.Array
    q0_std: jax.Array
    ft_noise: jax.Array
    work_angle_deg: jax.Array = 0.0
    work_angle_center_deg: jax.Array = 0.0


class RolloutInfo(NamedTuple):
    """Diagnostics of a batch of rollouts (:meth:`MJXEnv.rollout_info`, the optional
    :class:`vicjax.types.HasRolloutInfo` of the environment contract).

    Attributes:
      tip_local: ``[N, T+1, 3]`` true part tip in the true goal frame (z up along the goal
        axis; depth = -z), at the start of each control step and at the end.
      tilt_deg: ``[N, T+1]`` angle between the part axis and the goal axis.
      min_dist: ``[N, T]`` most negative contact distance (penetration, m) over each control
        step's substeps (positive when nothing touches).
      final_qpos: ``[N, nq]``.
    """

    tip_local: jax.Array
    tilt_deg: jax.Array
    min_dist: jax.Array
    final_qpos: jax.Array


class TrialState(NamedTuple):
    """One trial between two control steps (:meth:`MJXEnv.trial_start`, :meth:`MJXEnv.trial_step`):
    what :meth:`MJXEnv.rollout`'s ``lax.scan`` carries, and the ``pipeline_state`` of
    :class:`vicjax.sim.rl.RLEnv`.

    Attributes:
      data: the physics state: ``mjx.Data`` (``impl="jax"`` / ``"warp"``), or ``[S]`` the
        integration state of :mod:`vicjax.sim.native` (``impl="native"``).
      ft: ``[6]`` the filtered F/T reading.
      x: ``[dX]`` the state the policy sees (plain or F/T-augmented).
      tip: ``[3]`` the part's tip in the true goal frame (depth = ``-tip[2]``).
      tilt: ``[]`` the part's tilt from the goal axis (deg).
      t: ``[]`` int32, control steps taken.
      body_pos: ``[nbody, 3]`` the trial's model body positions (goal error, grasp offset).
      body_quat: ``[nbody, 4]`` the trial's model body orientations (grasp rotation).
      cond: the trial's :class:`Condition`.
      sense_noise: ``[T, 6]`` the F/T noise of each control step.
    """

    data: Any
    ft: jax.Array
    x: jax.Array
    tip: jax.Array
    tilt: jax.Array
    t: jax.Array
    body_pos: jax.Array
    body_quat: jax.Array
    cond: Condition
    sense_noise: jax.Array


@dataclass(frozen=True)
class SearchStrategy:
    """A scripted strategy that :class:`MJXEnv` runs inside its controller (``MJXEnv.search``),
    the policy's action a residual wrench added to the strategy's.

    Attributes:
      policy: ``policy(dt_control) -> policy_fn``, the strategy's memoryless
        ``policy_fn(params, x [dX], ft [6], t, eps) -> wrench [6]`` (``eps`` unused: the
        environment passes zeros) for control period ``dt_control``.
      params: ``params(env, cond) -> pytree``, the strategy's parameters for condition
        ``cond`` of ``env`` (host side, at :meth:`MJXEnv.make_condition`; stored in
        :attr:`Condition.search`).
    """

    policy: Callable[[float], PolicyFn]
    params: Callable[["MJXEnv", Condition], Any]


#: The scripted strategies by name: the values of :attr:`MJXEnv.search` besides None.
#: :mod:`vicjax.sim.scripted` registers ``"twist"`` (imported with :mod:`vicjax.sim`).
SEARCHES: dict[str, SearchStrategy] = {}


def register_search(name: str, strategy: SearchStrategy) -> SearchStrategy:
    """Add ``strategy`` to :data:`SEARCHES` under ``name`` (replacing one of the same name); returns it."""
    if not isinstance(strategy, SearchStrategy):
        raise TypeError(f"register_search needs a SearchStrategy, got {type(strategy).__name__}")
    SEARCHES[name] = strategy
    return strategy


# --------------------------------------------------------------------------------------
# Physics backend: MJX's JAX backend or its Warp backend.
# --------------------------------------------------------------------------------------
def warp_status() -> tuple[bool, str | None]:
    """``(usable, reason if not)`` for MJX's Warp backend here: ``warp-lang`` and MJX's Warp
    module import, and JAX has a CUDA device."""
    from mujoco.mjx import warp as mjxw

    if not mjxw.WARP_INSTALLED:
        return False, "warp-lang is not installed"
    if mjxw.mujoco_warp is None:
        return False, "mujoco.mjx could not load its Warp backend (the mujoco-warp package)"
    try:
        cuda = jax.devices("cuda")
    except RuntimeError:
        cuda = []
    if not cuda:
        return False, f"JAX has no NVIDIA (CUDA) device (devices: {', '.join(str(d) for d in jax.devices())})"
    return True, None


def gpu_determinism_requested() -> bool:
    """Whether ``VICJAX_GPU_DETERMINISTIC`` is set to a true value (``1``, ``true``, ``yes``, ``on``).

    vicjax's XLA kernels on GPUs are deterministic unless ``VICJAX_GPU_DETERMINISTIC=0``
    (:mod:`vicjax._xla`); setting the variable explicitly also makes ``impl="auto"`` choose the
    JAX backend, whose rollouts are bit-reproducible, over Warp's, whose are not.
    """
    return os.environ.get("VICJAX_GPU_DETERMINISTIC", "").strip().lower() in ("1", "true", "yes", "on")


def resolve_impl(impl: str) -> str:
    """The physics backend ``"jax"`` or ``"warp"`` that ``impl`` (one of :data:`IMPLS`) means here.

    ``"auto"``: ``"warp"`` when :func:`warp_status` says it is usable and
    :func:`gpu_determinism_requested` is False, else ``"jax"`` (always on the CPU, where Warp's
    CPU backend is much slower than the JAX backend). ``"jax"``, ``"native"``: always.
    ``"warp"``: checked.

    Raises:
      ValueError: ``impl`` is not one of :data:`IMPLS`.
      RuntimeError: ``impl="warp"`` where Warp is not usable (the message says what to install).
    """
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {', '.join(map(repr, IMPLS))}, got {impl!r}")
    if impl in ("jax", "native"):
        return impl
    ok, why = warp_status()
    if impl == "warp":
        if not ok:
            raise RuntimeError(f"impl='warp' needs MJX's Warp backend on an NVIDIA GPU, but {why}. Install it with "
                               f"{_WARP_INSTALL}, or use impl='jax' (or 'auto')")
        return "warp"
    return "warp" if ok and not gpu_determinism_requested() else "jax"


# --------------------------------------------------------------------------------------
# Inverse kinematics (host, native MuJoCo): run once per condition, outside jit.
# --------------------------------------------------------------------------------------
def ik(task: Task, pos: np.ndarray, rot: np.ndarray, q_init=None, *, iters: int = 200,
       tol: float = 1e-9) -> np.ndarray:
    """Joint angles placing the tool-centre point at ``pos`` with orientation ``rot``.

    Damped least squares on the 6-D pose error with a null-space pull towards the task's
    rest posture, within the joint ranges (native MuJoCo, float64).

    Args:
      task: the task (its ``mj_model``).
      pos: ``[3]`` target position of site ``tcp`` (world).
      rot: ``[3, 3]`` target orientation of site ``tcp`` (world).
      q_init: ``[7]`` start (default: the rest posture).
      iters, tol: iteration cap and convergence threshold on the pose error.

    Returns:
      ``[7]`` joint angles (float64).

    Raises:
      RuntimeError: when the residual stays above 1e-6 m / rad (pose out of reach).
    """
    m = task.mj_model
    d = mujoco.MjData(m)
    rest = np.asarray(task.spec.rest_posture, float)
    q = rest.copy() if q_init is None else np.asarray(q_init, float).copy()
    qa = np.array(task.qpos_adr)
    da = np.array(task.dof_adr)
    lo, hi = m.jnt_range[: len(qa)].T
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    err = np.inf
    for _ in range(iters):
        d.qpos[qa] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        R = d.site_xmat[task.tcp_site].reshape(3, 3)
        e_p = pos - d.site_xpos[task.tcp_site]
        e_r = 0.5 * sum(np.cross(R[:, i], rot[:, i]) for i in range(3))
        e = np.concatenate([e_p, e_r])
        err = np.abs(e).max()
        if err < tol:
            break
        mujoco.mj_jacSite(m, d, jp, jr, task.tcp_site)
        J = np.concatenate([jp, jr])[:, da]
        JJt = J @ J.T + 1e-8 * np.eye(6)
        dq = J.T @ np.linalg.solve(JJt, e)
        null = np.eye(7) - J.T @ np.linalg.solve(JJt, J)
        dq = dq + null @ (0.1 * (rest - q))
        q = np.clip(q + dq, lo, hi)
    if err > 1e-6:
        raise RuntimeError(f"ik: target pose not reached (residual {err:.2e}); pos={pos}")
    return q


def joint_inertia_diag(task: Task, q=None) -> np.ndarray:
    """``[7]`` diagonal of the arm's joint-space inertia (armature included) at ``q`` (default: rest)."""
    m = task.mj_model
    d = mujoco.MjData(m)
    d.qpos[list(task.qpos_adr)] = task.spec.rest_posture if q is None else q
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, M, d.qM) if hasattr(d, "qM") else mujoco.mj_fullM(m, d, M)
    return np.diag(M)[list(task.dof_adr)]


def task_gains(task: Task, control: str, search: bool = False):
    """The controller gains of ``control`` on ``task`` (:func:`vicjax.control.default_gains`):
    the spec's ``loop_task_kp`` / ``loop_kn``, or the diagonal joint loop where a scripted
    strategy runs (``search``) on a task whose ``TaskSpec.search_joint_loop`` is set."""
    spec = task.spec
    joint_loop = search and spec.search_joint_loop
    return ctl.default_gains(control, joint_inertia_diag(task), task_kp=() if joint_loop else spec.loop_task_kp,
                             kn=0.0 if joint_loop else spec.loop_kn)


def host_tcp_jacobian(task: Task, q) -> np.ndarray:
    """``J [6, 7]``: the tool-centre point's Jacobian ``[v; omega]`` (world) at arm angles ``q [7]`` (native MuJoCo, float64)."""
    m = task.mj_model
    d = mujoco.MjData(m)
    d.qpos[list(task.qpos_adr)] = q
    mujoco.mj_forward(m, d)
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    mujoco.mj_jacSite(m, d, jp, jr, task.tcp_site)
    return np.concatenate([jp, jr])[:, list(task.dof_adr)]


def host_site(task: Task, site: int, plate_offset) -> tuple[np.ndarray, np.ndarray]:
    """World pose ``(pos [3], R [3, 3])`` of site ``site`` with the work body moved by
    ``plate_offset [3]`` (m) off nominal (native MuJoCo, float64; the model is left unchanged)."""
    m = task.mj_model
    d = mujoco.MjData(m)
    saved = m.body_pos[task.work_body].copy()
    try:
        m.body_pos[task.work_body] = saved + np.asarray(plate_offset, float)
        mujoco.mj_kinematics(m, d)
        return d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy()
    finally:
        m.body_pos[task.work_body] = saved


def tool_points(p0: np.ndarray, R: np.ndarray):
    """The three tool points ``[9]`` from the tcp position ``[3]`` and orientation ``[3, 3]``."""
    return np.concatenate([p0, p0 + POINT_OFFSET * R[:, 0], p0 + POINT_OFFSET * R[:, 1]])


# --------------------------------------------------------------------------------------
# The environment.
# --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class MJXEnv:
    """Batched MJX rollouts of one task with one controller and state variant.

    Hashable by identity, so it can be a static argument of ``jax.jit``.

    Attributes:
      task: the loaded :class:`vicjax.sim.Task`.
      control: ``"opspace"`` (ours, 6-D wrench action, Eq. weak_hybrid), ``"torque"``
        (7 joint torques), or ``"joint_pd"`` (kinematics only: 7-D joint reference).
      augmented: append the filtered F/T reading to the state (``dX = 38``).
      T: control steps per rollout.
      dt_control: control period (s).
      ft_filter_tau: time constant of the F/T low-pass filter (s).
      ft_noise_std: ``[6]`` F/T noise std.
      gains: controller gains (:class:`vicjax.control.WeakHybridGains` or
        :class:`vicjax.control.JointPDGains`; ``None`` = defaults: the task spec's loop,
        the diagonal joint loop with a ``search`` on a task whose ``search_joint_loop`` is set).
      action_limit: ``None`` (off, the default) or ``[dU]`` positive bounds: the policy's
        action is clipped to ``[-action_limit, action_limit]`` before the controller sees
        it, and the samples record the clipped action (what was applied, so the dynamics
        fit sees the true input). For ``opspace`` a commanded-wrench limit (N, N m), as a
        real operational-space controller has; the joint torque limits apply either way.
      search: ``None`` (the default: the policy's action is the whole wrench, as in the
        paper) or the name of a scripted strategy in :data:`SEARCHES` (``opspace`` only;
        beyond the paper). ``"twist"``: the task's scripted press-and-search strategy
        (:func:`vicjax.sim.scripted.task_strategy`: an impedance
        descending onto the goal, a lateral spiral for ``peg``/``gear`` and a yaw sweep for
        ``square``/``mesh``, released at the measured depth) runs inside the controller, and
        the policy's action is a residual wrench added to it. The samples record the
        residual (what the policy chose), the initial controller's constant action is zero
        (the strategy presses), and the strategy's parameters travel in
        :attr:`Condition.search` (made by
        :meth:`make_condition`). A learner then sees the strategy as part of the plant: it
        supplies the depth-triggered switching that the local linear-Gaussian controllers
        cannot represent.
      protocol: the reset protocol, which sets :meth:`default_variation`'s work-piece start
        angles (:data:`PROTOCOLS`): ``"paper"`` (the default: what a real reset leaves, within a
        few degrees of where the parts were assembled, ``TaskSpec.paper_work_angle_deg``) or
        ``"unknown-angle"`` (``square``'s shaft at any orientation, ``mesh``'s mating gear at any
        tooth phase, ``TaskSpec.work_angle_range_deg``). The same for ``peg`` / ``gear``.
      impl: the physics backend of the rollouts, ``"jax"`` (MJX's JAX backend: every device,
        bit-reproducible) or ``"warp"`` (MJX's Warp backend: NVIDIA GPUs, several times faster
        in contact, not bit-reproducible run to run), ``"native"`` (MuJoCo's C engine through
        a host callback, :mod:`vicjax.sim.native`); ``"auto"`` (the default) is resolved at
        construction by :func:`resolve_impl`, so the field holds the backend that runs. Only
        the rollouts' physics (:meth:`rollout`, :meth:`rollout_info`) uses Warp; the
        kinematics of :meth:`x0_mean`, :meth:`point_jacobians_at` and
        :meth:`init_controller` always run on the JAX backend. Under Warp,
        :attr:`RolloutInfo.min_dist` covers the contacts within their margin (the
        constraint rows), 1 m when there are none.
    """

    task: Task
    control: str = "opspace"
    augmented: bool = False
    T: int = 100
    dt_control: float = 0.05
    ft_filter_tau: float = 0.05
    ft_noise_std: tuple = FT_NOISE_STD
    gains: Any = None
    action_limit: tuple | None = None
    search: str | None = None
    protocol: str = "paper"
    impl: str = "auto"

    def __post_init__(self):
        object.__setattr__(self, "impl", resolve_impl(self.impl))
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(map(repr, PROTOCOLS))}, got {self.protocol!r}")
        if self.impl == "warp":
            with jax.ensure_compile_time_eval():  # Warp's model holds host constants: build it outside any trace
                self._physics_model  # noqa: B018
        if self.control not in ctl.CONTROLLERS:
            raise ValueError(f"unknown controller {self.control!r}; known: {', '.join(ctl.CONTROLLERS)}")
        n = self.dt_control / float(self.task.mj_model.opt.timestep)
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(f"dt_control={self.dt_control} is not a multiple of the physics step "
                             f"{self.task.mj_model.opt.timestep}")
        if self.T < 1:
            raise ValueError(f"T must be >= 1, got {self.T}")
        if self.search is not None:
            if self.search not in SEARCHES:
                raise ValueError(f"unknown search {self.search!r}; known: None, {', '.join(map(repr, sorted(SEARCHES)))}")
            if self.control != "opspace":
                raise ValueError(f"search={self.search!r} adds a wrench, so it needs control='opspace', "
                                 f"got control={self.control!r}")
        if self.action_limit is not None:
            lim = tuple(float(v) for v in self.action_limit)
            if len(lim) != self.dU or not all(math.isfinite(v) and v > 0 for v in lim):
                raise ValueError(f"action_limit must be {self.dU} positive finite bounds (one per action of "
                                 f"{self.control!r}) or None, got {self.action_limit}")
            object.__setattr__(self, "action_limit", lim)
        if self.gains is None:
            object.__setattr__(self, "gains", task_gains(self.task, self.control, search=self.search is not None))

    # ---- sizes and indices ----
    @property
    def dX(self) -> int:
        return 38 if self.augmented else 32

    @property
    def dU(self) -> int:
        return ctl.ACTION_DIM[self.control]

    @property
    def action_std(self) -> tuple | None:
        """Initial exploration noise per action ``[dU]`` (std), the scale of
        :func:`vicjax.mdgps.init_local_controller` when ``MDGPSConstants.init_action_std`` is None.

        ``opspace``: 0.3 N and 0.03 N m (the reference's unit variance, 1 N / 1 N m of wrench
        noise, moves the tip 20-30 mm on the compliant loop); ``torque``: 0.3 N m per joint
        (that force at about the arm's reach); ``joint_pd``: None (nothing is learned).
        """
        return {"opspace": (0.3,) * 3 + (0.03,) * 3, "torque": (0.3,) * 7}.get(self.control)

    @full_precision
    def init_controller(self, cond: Condition) -> tuple[jax.Array, jax.Array]:
        """``(K0 [dU, dX], u0 [dU])`` of the initial local controller ``u = K0 (x - x0) + u0``
        (used by :func:`vicjax.mdgps.init_local_controller`; jit-safe).

        ``K0 = 0``. ``u0`` is the task's ``TaskSpec.init_wrench`` (world frame): as the action
        for ``opspace``; for ``torque`` the same wrench as joint torques at the target pose,
        ``J(q*)^T w``, so the baseline starts with the same push; zeros for ``joint_pd``, for
        tasks without one and with ``search`` (the scripted strategy presses).
        """
        w = self.task.spec.init_wrench
        K0 = jnp.zeros((self.dU, self.dX), jnp.float32)
        if not w or self.control == "joint_pd" or self.search is not None:
            return K0, jnp.zeros((self.dU,), jnp.float32)
        w = jnp.asarray(w, jnp.float32)
        if self.control == "opspace":
            return K0, w
        J = ctl.tip_jacobian(self._initial_data(self.task.model, jnp.asarray(cond.q_star, jnp.float32)), self.arm)
        return K0, J.T @ w

    @property
    def n_substeps(self) -> int:
        return int(round(self.dt_control / float(self.task.mj_model.opt.timestep)))

    @property
    def point_index(self) -> tuple:
        """Where the three tool points ``[9]`` sit in ``x``."""
        return tuple(range(14, 23))

    @property
    def velocity_index(self) -> tuple:
        """Where the three points' velocities ``[9]`` sit in ``x``."""
        return tuple(range(23, 32))

    @functools.cached_property
    def arm(self) -> ctl.ArmIndex:
        return ctl.ArmIndex.from_task(self.task)

    # ---- conditions ----
    def make_condition(self, plate_offset=(0.0, 0.0, 0.0)) -> Condition:
        """A :class:`Condition` for the work body moved by ``plate_offset [3]`` (m).

        Runs IK on the host (native MuJoCo) for the start pose (tip ``start_height``
        above the goal) and the target pose (tip ``goal_depth`` below the goal entrance).
        With ``search``, also the scripted strategy's parameters for this goal
        (:attr:`Condition.search`).
        """
        off = np.asarray(plate_offset, float)
        check_shape("plate_offset", off, (3,))
        gp, gR = host_site(self.task, self.task.goal_site, off)
        R = gR @ TOOL_IN_GOAL
        axis = gR[:, 2]
        q_star = ik(self.task, gp - self.task.spec.goal_depth * axis, R)
        q0 = ik(self.task, gp + self.task.spec.start_height * axis, R, q_init=q_star)
        pts = tool_points(gp - self.task.spec.goal_depth * axis, R)
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        cond = Condition(f32(off), f32(q0), f32(q_star), f32(pts))
        if self.search is not None:
            cond = cond._replace(search=SEARCHES[self.search].params(self, cond))
        return cond

    @functools.cached_property
    def _default_condition(self) -> Condition:
        return self.make_condition()

    def default_condition(self) -> Condition:
        """The nominal condition: base plate at its nominal pose."""
        return self._default_condition

    def target_x_for(self, cond: Condition) -> jax.Array:
        """``[dX]`` the state at the goal of ``cond``: ``q*``, zero velocities, target points."""
        z = jnp.zeros((7,), jnp.float32)
        parts = [cond.q_star, z, cond.points_target, jnp.zeros((9,), jnp.float32)]
        if self.augmented:
            parts.append(jnp.zeros((6,), jnp.float32))
        return jnp.concatenate(parts, axis=-1)

    @property
    def target_x(self) -> jax.Array:
        """``[dX]`` the goal state of the default condition."""
        return self.target_x_for(self.default_condition())

    def x0_mean(self, cond: Condition) -> jax.Array:
        """``[dX]`` nominal initial state of ``cond`` (arm at rest at ``q0``); jittable."""
        return self._x0_fn(cond.q0)

    @functools.cached_property
    def _x0_fn(self):
        return jax.jit(full_precision(lambda q0: self.observe(self._initial_data(self.task.model, q0), jnp.zeros(6))))

    # ---- state and sensing ----
    def observe(self, data: mjx.Data, ft: jax.Array) -> jax.Array:
        """``[dX]`` state from fresh MJX data (kinematics + com_pos) and the filtered F/T ``[6]``."""
        q, qd = ctl.arm_state(data, self.arm)
        p0 = data.site_xpos[self.task.tcp_site]
        R = data.site_xmat[self.task.tcp_site]
        pts = [p0, p0 + POINT_OFFSET * R[:, 0], p0 + POINT_OFFSET * R[:, 1]]
        vel = [ctl.point_jacobian(data, p, self.arm)[0] @ qd for p in pts]
        parts = [q, qd, *pts, *vel]
        if self.augmented:
            parts.append(ft)
        return jnp.concatenate(parts)

    def point_jacobians(self, data: mjx.Data) -> jax.Array:
        """``[9, 7]`` Jacobian of the three tool points w.r.t. the arm joints (``dp = J dq``)."""
        p0 = data.site_xpos[self.task.tcp_site]
        R = data.site_xmat[self.task.tcp_site]
        pts = [p0, p0 + POINT_OFFSET * R[:, 0], p0 + POINT_OFFSET * R[:, 1]]
        return jnp.concatenate([ctl.point_jacobian(data, p, self.arm)[0] for p in pts], axis=0)

    @full_precision
    def point_jacobians_at(self, q: jax.Array) -> jax.Array:
        """``[9, 7]`` Jacobian of the three tool points at joint angles ``q [7]`` (nominal model;
        jittable, vmappable): ``d points / d q``, for the cost's linearisation."""
        check_shape("q", q, (7,))
        return self.point_jacobians(self._initial_data(self.task.model, q))

    def ft_reading(self, model: mjx.Model, data: mjx.Data) -> jax.Array:
        """``[6]`` noise-free, weight-biased F/T reading (see module docstring)."""
        raw = data.sensordata[self.task.ft_adr: self.task.ft_adr + 6]
        R = data.site_xmat[self.task.ft_site]
        mg = model.body_subtreemass[self.task.ft_body] * jnp.asarray(GRAVITY, raw.dtype)
        lever = data.subtree_com[self.task.ft_body] - data.site_xpos[self.task.ft_site]
        return jnp.concatenate([raw[:3] + R.T @ mg, raw[3:] + R.T @ jnp.cross(lever, mg)])

    # ---- simulation ----
    def _initial_data(self, model: mjx.Model, q0: jax.Array, work_q: jax.Array | None = None,
                      data: mjx.Data | None = None) -> mjx.Data:
        d = mjx.make_data(model) if data is None else data
        qpos = d.qpos.at[jnp.array(self.task.qpos_adr)].set(q0.astype(d.qpos.dtype))
        if work_q is not None and self.task.work_qpos_adr:
            qpos = qpos.at[jnp.array(self.task.work_qpos_adr)].add(work_q.astype(d.qpos.dtype))
        # Position-dependent quantities only (what observe() and the controllers read);
        # mjx.step runs the full forward pass itself.
        return mjx.com_pos(model, mjx.kinematics(model, d.replace(qpos=qpos)))

    @functools.cached_property
    def _physics_model(self) -> mjx.Model:
        """The rollouts' MJX model: the task's (JAX backend), or its Warp copy."""
        if self.impl != "warp":
            return self.task.model
        from mujoco.mjx.third_party.mujoco_warp import OverflowType

        m = mjx.put_model(self.task.mj_model, impl="warp")
        # The solver's iteration caps are the scene's settings (the JAX backend stops at them
        # too, silently); Warp would print a line each time a step reaches one. Overflows of
        # the contact and constraint buffers are still reported.
        quiet = int(m.opt._impl.warn_overflow) & ~int(OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS)
        return m.replace(opt=m.opt.replace(_impl=m.opt._impl.replace(warn_overflow=quiet)))

    @functools.lru_cache(maxsize=8)
    def _warp_data_host(self, trials: int):
        """Warp's empty data for ``trials`` trials stepped together (the contact buffer is shared),
        as host arrays (``None`` for an all-zero leaf) and the tree structure."""
        with jax.ensure_compile_time_eval():  # host values, also when first asked for inside a trace
            d = mjx.make_data(self.task.mj_model, impl="warp", naconmax=trials * WARP_NCONMAX_PER_TRIAL,
                              njmax=WARP_NJMAX)
            leaves, treedef = jax.tree.flatten(d)
            host = [np.asarray(a) for a in leaves]
        return [(a.shape, a.dtype, a if a.any() else None) for a in host], treedef

    def _warp_data(self, trials: int) -> mjx.Data:
        """:meth:`_warp_data_host` as traced values: zeros are made in the program, not captured
        as device constants (a program then takes the same arguments whether lowered ahead of
        time or called)."""
        spec, treedef = self._warp_data_host(trials)
        return jax.tree.unflatten(treedef, [jnp.zeros(shape, dtype) if a is None else jnp.asarray(a)
                                            for shape, dtype, a in spec])

    def default_variation(self) -> Variation:
        """The task spec's randomisation scales (F/T noise at the paper's level)."""
        s = self.task.spec
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        centre, half = (s.paper_work_angle_deg if self.protocol == "paper" and s.paper_work_angle_deg
                        else (0.0, s.work_angle_range_deg))
        return Variation(f(s.goal_offset_std), f(s.grasp_pos_std), f(s.grasp_rot_std_deg), f(s.q0_std), f(1.0),
                         f(half), f(centre))

    def nominal_variation(self) -> Variation:
        """No randomisation at all (nominal start, exact goal, perfect grasp, no F/T noise,
        work-piece hinges at their nominal angles)."""
        return Variation(*[jnp.zeros((), jnp.float32)] * len(Variation._fields))

    def work_angles(self, key: jax.Array, s: Variation) -> jax.Array:
        """``[len(task.work_qpos_adr)]`` random start angles (rad, off nominal) of the work
        piece's hinges for the trial ``key``: ``work_angle_center_deg + U(-1, 1) * work_angle_deg``. Drawn from
        ``fold_in(key, 1)``, so the other draws of a trial do not depend on it."""
        n = len(self.task.work_qpos_adr)
        u = jax.random.uniform(jax.random.fold_in(key, 1), (n,), jnp.float32, -1.0, 1.0)
        return jnp.deg2rad(jnp.asarray(s.work_angle_center_deg, jnp.float32)
                           + jnp.asarray(s.work_angle_deg, jnp.float32) * u)

    def _trial_model(self, key: jax.Array, cond: Condition, s: Variation) -> tuple[mjx.Model, jax.Array]:
        """Per-trial model (goal error, grasp offset) and initial joint angles (the work
        hinges' angles: :meth:`work_angles` of the same key)."""
        m = self._physics_model
        kg, kp, kr, kq = jax.random.split(key, 4)
        goal_err = jnp.concatenate([s.goal_offset_std * jax.random.normal(kg, (2,)), jnp.zeros(1)])
        body_pos = m.body_pos.at[self.task.work_body].add(cond.plate_offset + goal_err)
        body_pos = body_pos.at[self.task.held_body].add(s.grasp_pos_std * jax.random.normal(kp, (3,)))
        rv = jnp.deg2rad(s.grasp_rot_std_deg) * jax.random.normal(kr, (3,))
        dquat = _axis_angle_quat(rv)
        body_quat = m.body_quat.at[self.task.held_body].set(
            _quat_mul(m.body_quat[self.task.held_body], dquat))
        q0 = cond.q0 + s.q0_std * jax.random.normal(kq, (7,))
        return m.replace(body_pos=body_pos, body_quat=body_quat), q0

    @full_precision
    def aim_error(self, key: jax.Array, cond: Condition, variation: Variation | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Where ``cond``'s target pose ``q*`` puts the part under the errors of trial ``key``.

        The start error a controller aiming at ``q*`` has to absorb: the trial's goal and grasp
        errors (drawn from ``key`` exactly as :meth:`rollout` draws them for that trial, i.e. one of
        ``jax.random.split(rollout_key, N)``) seen at the target pose, nominal model otherwise.
        Jittable and vmappable.

        Returns:
          ``(tip_local [3], yaw_deg [], work_angle_deg [nw])``: the part's tip in the true goal
          frame at ``q*`` (``tip_local[:2]``: its offset from the goal axis, m); the part's turn
          about the goal axis off the error-free grasp's (deg); the work-piece hinges' start
          angles off their nominal (deg, :meth:`work_angles`; ``nw = 0`` without hinges).
        """
        var = self.default_variation() if variation is None else variation
        k_model = jax.random.split(key, 3)[0]  # as trial_start splits the trial's key
        m = self.task.model
        trial, _ = self._trial_model(k_model, cond, var)
        q = jnp.asarray(cond.q_star, jnp.float32)

        def pose(body_pos, body_quat):
            d = self._initial_data(m.replace(body_pos=body_pos, body_quat=body_quat), q)
            tip, _ = self._tip_in_goal(d)
            R = d.site_xmat[self.task.goal_site].T @ d.xmat[self.task.held_body]
            return tip, jnp.arctan2(R[1, 0], R[0, 0])

        tip, yaw = pose(trial.body_pos, trial.body_quat)
        _, yaw_nominal = pose(m.body_pos.at[self.task.work_body].add(cond.plate_offset), m.body_quat)
        a = yaw - yaw_nominal
        dyaw = jnp.rad2deg(jnp.arctan2(jnp.sin(a), jnp.cos(a)))
        return tip, dyaw, jnp.rad2deg(self.work_angles(k_model, var))

    def _tip_in_goal(self, data: mjx.Data) -> tuple[jax.Array, jax.Array]:
        gp = data.site_xpos[self.task.goal_site]
        gR = data.site_xmat[self.task.goal_site]
        tip = gR.T @ (data.site_xpos[self.task.part_tip_site] - gp)
        part_axis = data.xmat[self.task.held_body][:, 2]  # points into the goal when aligned
        cos = jnp.clip(-part_axis @ gR[:, 2], -1.0, 1.0)
        return tip, jnp.rad2deg(jnp.arccos(cos))

    def success(self, tip_local: jax.Array, tilt_deg: jax.Array) -> jax.Array:
        """Task success from the final true tip position in the goal frame ``[..., 3]`` and tilt."""
        s = self.task.spec
        depth = -tip_local[..., 2]
        lateral = jnp.linalg.norm(tip_local[..., :2], axis=-1)
        return (depth >= s.success_depth) & (lateral <= s.success_lateral) & (tilt_deg <= s.success_tilt_deg)

    @functools.cached_property
    def _native(self):
        from vicjax.sim.native import NativePhysics

        return NativePhysics(self)

    # ---- one trial, one control step at a time (shared by rollout and vicjax.sim.rl) ----
    def trial_start(self, key: jax.Array, cond: Condition, var: Variation, trials: int | None = None) -> TrialState:
        """The :class:`TrialState` of one trial before its first control step (pure, vmappable).

        All of the trial's randomisation comes from ``key`` exactly as in :meth:`rollout`: the
        trial model and start angles from its first split, the F/T noise of all ``T`` steps from
        its second (the third, the policy's ``eps``, is the rollout's).

        Args:
          key: the trial's PRNG key (one of ``jax.random.split(rollout_key, N)``).
          cond: a :class:`Condition` (unbatched).
          var: the randomisation scales (:meth:`default_variation`).
          trials: under ``impl="warp"``, how many trials the program steps together
            (``None``: as many as the ``jax.vmap`` around ``key`` holds).
        """
        k_model, k_sense, _ = jax.random.split(key, 3)
        model, q0 = self._trial_model(k_model, cond, var)
        std = jnp.asarray(self.ft_noise_std, jnp.float32) * var.ft_noise
        sense_noise = jax.random.normal(k_sense, (self.T, 6)) * std
        ft0 = jnp.zeros(6, jnp.float32)
        t0 = jnp.zeros((), jnp.int32)
        if self.impl == "native":
            t = self.task
            qpos = jnp.asarray(t.mj_model.qpos0, jnp.float32).at[jnp.array(t.qpos_adr)].set(q0.astype(jnp.float32))
            if t.work_qpos_adr:
                qpos = qpos.at[jnp.array(t.work_qpos_adr)].add(self.work_angles(k_model, var))
            nat = self._native
            state = jnp.concatenate([qpos, jnp.zeros(nat.state_size - t.mj_model.nq, jnp.float32)])
            x0, tip0, tilt0 = nat.observe(self._native_pose(model.body_pos, model.body_quat), state)
            x0 = jnp.concatenate([x0, ft0]) if self.augmented else x0
            return TrialState(state, ft0, x0, tip0, tilt0, t0, model.body_pos, model.body_quat, cond, sense_noise)
        warp = self.impl == "warp"
        if warp and trials is None:
            trials = _enclosing_vmap_size(key)
        d = self._initial_data(model, q0, self.work_angles(k_model, var), self._warp_data(trials) if warp else None)
        tip0, tilt0 = self._tip_in_goal(d)
        return TrialState(d, ft0, self.observe(d, ft0), tip0, tilt0, t0, model.body_pos, model.body_quat, cond,
                          sense_noise)

    def _native_pose(self, body_pos: jax.Array, body_quat: jax.Array) -> jax.Array:
        """``[10]`` what :mod:`vicjax.sim.native` needs of a trial's model: the work body's
        position, the held body's position and orientation."""
        t = self.task
        return jnp.concatenate([body_pos[t.work_body], body_pos[t.held_body], body_quat[t.held_body]])

    def trial_step(self, s: TrialState, u: jax.Array) -> tuple[TrialState, jax.Array, jax.Array]:
        """One control step of one trial: the action through the controller and the physics.

        The policy's action ``u [dU]`` is clipped to :attr:`action_limit`, the scripted
        strategy's wrench (``search``) is added, the controller's torque law runs at each of the
        ``n_substeps`` physics steps with it, and the filtered F/T reading, the state ``x`` and
        the tip in the goal frame are updated (:attr:`impl`'s physics). :meth:`rollout` is a
        ``lax.scan`` of this function; so is ``vicjax.sim.rl.RLEnv.step``.

        Returns:
          ``(s', u_applied [dU], min_dist [])``: the next state, the action as applied (after
          the limit: what :class:`vicjax.types.Samples` records) and the most negative contact
          distance over the substeps (m; positive when nothing touches).
        """
        cond = s.cond
        u = ctl.limit_action(u, self.action_limit)
        search_fn = self._search_fn()
        # with ``search`` the controller gets the scripted wrench plus the residual u
        u_cmd = u if search_fn is None else u + search_fn(cond.search, s.x, s.ft, s.t, jnp.zeros_like(u))
        alpha = self.dt_control / (self.ft_filter_tau + self.dt_control)
        noise_t = s.sense_noise[s.t]
        if self.impl == "native":
            pose = self._native_pose(s.body_pos, s.body_quat)
            state, ft_mean, mind, x_next, tip_next, tilt_next = self._native.step(
                pose, s.data, u_cmd.astype(jnp.float32), jnp.asarray(cond.q_star, jnp.float32))
            ft_next = s.ft + alpha * (ft_mean + noise_t - s.ft)
            x_next = jnp.concatenate([x_next, ft_next]) if self.augmented else x_next
            return s._replace(data=state, ft=ft_next, x=x_next, tip=tip_next, tilt=tilt_next, t=s.t + 1), u, mind
        model = self._physics_model.replace(body_pos=s.body_pos, body_quat=s.body_quat)
        arm, control, gains = self.arm, self.control, self.gains

        def substep(c, _):
            d, ft_sum, mind = c
            tau = ctl.command(control, d, u_cmd, cond.q_star, arm, gains)
            d = mjx.step(model, d.replace(ctrl=tau.astype(d.ctrl.dtype)))
            mind = jnp.minimum(mind, _min_contact_dist(d))
            return (d, ft_sum + self.ft_reading(model, d), mind), None

        d = s.data
        init = (_batched_data(d, u_cmd),) + _batched_like((jnp.zeros(6, d.qpos.dtype), jnp.asarray(1.0, d.qpos.dtype)), u_cmd)
        (d, ft_sum, mind), _ = jax.lax.scan(substep, init, None, length=self.n_substeps)
        d = mjx.com_pos(model, mjx.kinematics(model, d))
        meas = ft_sum / self.n_substeps + noise_t
        ft_next = s.ft + alpha * (meas - s.ft)
        tip_next, tilt_next = self._tip_in_goal(d)
        return s._replace(data=d, ft=ft_next, x=self.observe(d, ft_next), tip=tip_next, tilt=tilt_next, t=s.t + 1), u, mind

    def _single(self, policy_fn: PolicyFn, params, key, cond: Condition, noise_scale, var: Variation,
                trials: int = 1):
        s = self.trial_start(key, cond, var, trials)
        eps_all = jax.random.normal(jax.random.split(key, 3)[2], (self.T, self.dU)) * noise_scale
        # every carry batched from the start (_batched_like)
        data = s.data if self.impl == "native" else _batched_data(s.data, s.x, params, eps_all)
        s = s._replace(data=data, **_batched_like(dict(ft=s.ft, x=s.x, tip=s.tip, tilt=s.tilt), s.x, params, eps_all))

        # the scan carries what changes, every carry batched; the step count comes in as the
        # scanned-over time index and the trial's constants stay outside the scan
        n = TrialState._fields.index("t")
        const = s[n + 1:]

        def control_step(carry, inp):
            t, eps_t = inp
            s = TrialState(*carry, t, *const)
            u = policy_fn(params, s.x, s.ft, s.t, eps_t)
            s_next, u, mind = self.trial_step(s, u)
            return tuple(s_next[:n]), (s.x, u, s.ft, s.tip, s.tilt, mind)

        ts = jnp.arange(self.T, dtype=jnp.int32)
        carry, (xs, us, fts, tips, tilts, minds) = jax.lax.scan(control_step, tuple(s[:n]), (ts, eps_all))
        s = TrialState(*carry, jnp.asarray(self.T, jnp.int32), *const)
        samples = Samples(x=xs, u=us, ft=fts, success=self.success(s.tip, s.tilt))
        final_qpos = s.data[:self.task.mj_model.nq] if self.impl == "native" else s.data.qpos
        info = RolloutInfo(
            tip_local=jnp.concatenate([tips, s.tip[None]]),
            tilt_deg=jnp.concatenate([tilts, s.tilt[None]]),
            min_dist=minds,
            final_qpos=final_qpos,
        )
        return samples, info

    def _check_search(self, cond: Condition) -> None:
        """Refuse a condition made by an environment with other search settings."""
        if self.search is None and cond.search is not None:
            raise ValueError("the condition carries search parameters but the environment has search=None: "
                             "make the condition with this environment's make_condition")
        if self.search is not None and cond.search is None:
            raise ValueError(f"the environment has search={self.search!r} but the condition has no search "
                             "parameters: make it with this environment's make_condition (or default_condition)")

    def _search_fn(self):
        """The scripted strategy's ``policy_fn`` for ``search``, or None without one (the
        condition's match is checked by :meth:`_check`)."""
        if self.search is None:
            return None
        return SEARCHES[self.search].policy(self.dt_control)

    def _check(self, key, num_samples, cond):
        if not isinstance(num_samples, (int, np.integer)) or num_samples < 1:
            raise ValueError(f"num_samples must be a positive int, got {num_samples!r}")
        check_shape("cond.plate_offset", cond.plate_offset, (3,))
        check_shape("cond.q0", cond.q0, (7,))
        check_shape("cond.q_star", cond.q_star, (7,))
        check_shape("cond.points_target", cond.points_target, (9,))
        self._check_search(cond)  # a condition of another environment (search / no search): refused before any work

    @full_precision
    def rollout_info(self, policy_fn: PolicyFn, params, key: jax.Array, num_samples: int, cond: Condition,
                     noise_scale=1.0, variation: Variation | None = None) -> tuple[Samples, RolloutInfo]:
        """:meth:`rollout` plus :class:`RolloutInfo` diagnostics (same randomness).

        ``variation`` overrides the randomisation scales (default
        :meth:`default_variation`; :meth:`nominal_variation` switches it all off).
        """
        self._check(key, num_samples, cond)
        var = self.default_variation() if variation is None else variation
        keys = jax.random.split(key, num_samples)
        ns = jnp.asarray(noise_scale, jnp.float32)
        # Warp steps every trial of the program together: under an enclosing jax.vmap (over
        # conditions, say) its contact buffer holds all of them.
        trials = num_samples * (_enclosing_vmap_size(params, key, cond, ns, var) if self.impl == "warp" else 1)
        return jax.vmap(lambda k: self._single(policy_fn, params, k, cond, ns, var, trials))(keys)

    def rollout(self, policy_fn: PolicyFn, params, key: jax.Array, num_samples: int, cond: Condition,
                noise_scale=1.0) -> Samples:
        """``num_samples`` rollouts of ``policy_fn`` from condition ``cond``.

        Pure and jittable (``policy_fn`` and ``num_samples`` static), deterministic in
        ``key``.

        Args:
          policy_fn: ``(params, x_t [dX], ft_t [6], t int32, eps_t [dU]) -> u_t [dU]``.
          params: the policy's pytree.
          key: PRNG key; all trial randomisation is drawn from it.
          num_samples: N.
          cond: a :class:`Condition`.
          noise_scale: multiplies the policy's ``eps ~ N(0, I)`` (0 = mean action).

        Returns:
          :class:`vicjax.types.Samples` with ``x [N, T, dX]``, ``u [N, T, dU]``,
          ``ft [N, T, 6]`` (the filtered reading the policy saw at t), ``success [N]``.
        """
        return self.rollout_info(policy_fn, params, key, num_samples, cond, noise_scale)[0]


def _batched_like(tree, *refs):
    """``tree`` with its values unchanged, but batched under ``jax.vmap`` wherever a leaf of ``refs`` is.

    ``lax.scan``'s batching rule finds which carries are batched by a fixpoint: it batches
    the body with the carries batched so far, promotes those that come out batched and
    repeats, and every round re-batches the whole body (here every MJX physics step of a
    control step). ``mjx.make_data``'s state starts with most leaves constant, so a rollout
    would take three to four rounds per ``vmap`` level (1, 19, 58 then 61 of the outer body's
    711 inputs batched); with every carry batched from the start it takes one, and the ``peg``
    train step traces in 13.6 s instead of 21.8 s on a 2-core CPU. ``select(p, a, a)`` is
    ``a`` whatever ``p`` (XLA folds it), so only the carries' batching changes, not a value.
    """
    flags = [jnp.all(leaf.ravel()[:1] == leaf.ravel()[:1]) for leaf in jax.tree.leaves(refs)
             if getattr(leaf, "size", 0) and not jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)]
    same = functools.reduce(jnp.logical_and, flags, jnp.asarray(True))
    # lax.select, not jnp.where, which returns a zero-size leaf as it is (then unbatched)
    return jax.tree.map(lambda a: jax.lax.select(jnp.broadcast_to(same, jnp.shape(a)), a, a), tree)


def _batched_data(d: mjx.Data, *refs) -> mjx.Data:
    """:func:`_batched_like` for MJX data: under the Warp backend the fields that all trials
    share (the contact buffer, its counts and sizes: ``mujoco.mjx.warp.types.DATA_NON_VMAP``)
    stay unbatched, as Warp's batching rule needs them."""
    if d.impl.value != "warp":
        return _batched_like(d, *refs)
    from mujoco.mjx._src.types import tree_path_to_attr_str
    from mujoco.mjx.warp.types import DATA_NON_VMAP

    paths, treedef = jax.tree_util.tree_flatten_with_path(d)
    shared = [tree_path_to_attr_str(p) in DATA_NON_VMAP for p, _ in paths]
    leaves = [leaf for _, leaf in paths]
    own = _batched_like([leaf for leaf, s in zip(leaves, shared) if not s], *refs)
    it = iter(own)
    return jax.tree_util.tree_unflatten(treedef, [leaf if s else next(it) for leaf, s in zip(leaves, shared)])


def _min_contact_dist(d: mjx.Data) -> jax.Array:
    """Most negative contact distance (m) of one trial's data after a step; 1 when there is none.

    JAX backend: over MJX's fixed list of candidate contacts (``d._impl.contact.dist``). Warp
    backend: its contact list is shared by all trials, so the trial's own contacts are read
    from its constraint rows instead (``efc_pos`` is the contact's distance on contact rows),
    which cover the contacts within their margin.
    """
    one = jnp.asarray(1.0, d.qpos.dtype)
    if d.impl.value != "warp":
        dist = d._impl.contact.dist
        return jnp.min(dist).astype(one.dtype) if dist.size else one
    im = d._impl
    typ = im.efc__type
    contact = ((typ == int(mujoco.mjtConstraint.mjCNSTR_CONTACT_FRICTIONLESS))
               | (typ == int(mujoco.mjtConstraint.mjCNSTR_CONTACT_PYRAMIDAL))
               | (typ == int(mujoco.mjtConstraint.mjCNSTR_CONTACT_ELLIPTIC)))
    live = jnp.arange(typ.shape[-1]) < im.nefc
    return jnp.min(jnp.where(contact & live, im.efc__pos.astype(one.dtype), one), initial=one)


def _enclosing_vmap_size(*trees) -> int:
    """The number of programs that the ``jax.vmap`` transformations around this call run at
    once (1 outside any): the product of the sizes of the distinct vmaps that batch a leaf of
    ``trees``."""
    from jax._src.interpreters import batching

    sizes = {}
    for leaf in jax.tree.leaves(trees):
        t = leaf
        while isinstance(t, batching.BatchTracer):
            if isinstance(t.batch_dim, int):  # an int axis of t.val; None (not mapped) otherwise
                sizes[id(getattr(t, "_trace", t))] = int(t.val.shape[t.batch_dim])
            t = t.val
    return math.prod(sizes.values())


def _axis_angle_quat(rv: jax.Array) -> jax.Array:
    angle = jnp.linalg.norm(rv)
    axis = rv / jnp.maximum(angle, 1e-12)
    return jnp.concatenate([jnp.cos(angle / 2)[None], jnp.sin(angle / 2) * axis])


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def make_env(task: str | Task = "peg", control: str = "opspace", state: str = "plain", impl: str = "auto",
             **kwargs) -> MJXEnv:
    """Build an :class:`MJXEnv` by names.

    Args:
      task: a task name (loaded with :func:`vicjax.sim.load_task`) or a loaded Task.
      control: ``"opspace"`` | ``"torque"`` | ``"joint_pd"``.
      state: ``"plain"`` (dX 32) | ``"augmented"`` (dX 38).
      impl: the rollouts' physics backend (:attr:`MJXEnv.impl`, resolved by :func:`resolve_impl`):

        - ``"auto"`` (default): MJX's Warp backend on an NVIDIA GPU where ``mujoco-warp`` and
          ``warp-lang`` are installed, else MJX's JAX backend (always on the CPU). With
          ``VICJAX_GPU_DETERMINISTIC=1`` set explicitly it picks the JAX backend.
        - ``"jax"``: MJX's JAX backend, the deterministic reference: the same seed on the same
          machine gives bit-identical rollouts (on GPUs with vicjax's deterministic XLA
          kernels, the default; see :mod:`vicjax._xla`).
        - ``"warp"``: MJX's Warp backend (in contact about 3-4x faster than the JAX backend at
          4 trials and 5-9x at 1,000-8,000 on one H100:
          ``python benchmarks/bench_mjx_backends.py``; a rollout of 4 ``peg`` / ``gear`` trials
          with ``search="twist"`` took 0.85 / 0.82 s against 2.88 / 4.00 s there, with the
          insertion outcome the same in 3 of the 4 trials each:
          ``benchmarks/bench_mjx_backends.py --rollouts``; one ``peg`` MDGPS train step took
          1.14 s against 3.9-4.4 s: ``benchmarks/bench_train_step.py --impls warp,jax``); its kernels accumulate in parallel, so
          two runs of the same seed agree to float tolerance, not bit for bit, and
          the first call builds its kernels (a minute or two). Needs
          ``pip install "vicjax[warp]"`` (NVIDIA Warp, ``warp-lang``: MJX carries its own copy
          of MuJoCo Warp, ``mujoco.mjx.third_party.mujoco_warp``) and a CUDA build of JAX
          (``pip install "vicjax[warp,cuda12]"``); without them it raises a ``RuntimeError``
          saying so.
        - ``"native"``: MuJoCo's own C engine (float64) stepping each control step of every
          trial from one host callback of the jitted rollout (:mod:`vicjax.sim.native`); the
          policy, search, sensing and everything after the rollout stay in JAX. On the 2-core
          CPU a rollout of 4 ``peg`` trials takes about a fifth of the JAX backend's time and
          the train step compiles in a third (``python benchmarks/bench_train_step.py --impls
          native,jax``). Deterministic; in free motion it follows the JAX backend to float32
          rounding, in contact MuJoCo's collision and solver differ from MJX's, so outcomes
          can differ trial by trial. Never chosen by ``"auto"``: the stored tables use MJX.
      **kwargs: further :class:`MJXEnv` fields (T, dt_control, gains, ...).
    """
    if state not in ("plain", "augmented"):
        raise ValueError(f"state must be 'plain' or 'augmented', got {state!r}")
    resolve_impl(impl)  # a bad impl is refused before the task loads
    if isinstance(task, str):
        task = load_task(task)
    return MJXEnv(task=task, control=control, augmented=(state == "augmented"), impl=impl, **kwargs)


def with_options(env: MJXEnv, **changes) -> MJXEnv:
    """A copy of ``env`` with fields replaced (e.g. ``T=20``)."""
    return dataclasses.replace(env, **changes)
