"""Task registry and model loading.

A task is a :class:`TaskSpec` (its MJCF file under ``mjcf/``, the start/goal geometry and
the success tolerances) registered by name in :data:`TASKS`. :func:`load_task` parses
the model with MuJoCo, puts it on the device with ``mjx.put_model`` and resolves the
names the simulator needs into static indices (:class:`Task`).

Model files are found in the installed wheel (``vicjax/mjcf/``) or, in an editable
checkout, in the repository's ``mjcf/`` folder (:func:`mjcf_path`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from vicjax._mjx import mjx

ARM_JOINTS = tuple(f"j{i}" for i in range(7))


#: Largest accepted :attr:`TaskSpec.solver_iterations` (MuJoCo's own default cap).
MAX_SOLVER_ITERATIONS: int = 100


@dataclass(frozen=True)
class TaskSpec:
    """Static description of one assembly task.

    Attributes:
      name: registry name.
      file: MJCF file name inside ``mjcf/``.
      work_body: the body that carries the goal (the base plate): moved by the
        condition's plate offset and by the per-trial goal error.
      goal_site: site at the goal's entrance; its z axis points out of the goal (up),
        the held part goes in along ``-z``.
      start_height: nominal start: the part's tip this far above the goal site (m).
      goal_depth: nominal goal: the part's tip this far below the goal site (m) — the
        target end-effector pose of the cost and of ``q*``.
      success_depth: success needs the true tip at least this deep (m).
      success_lateral: ... and its distance from the goal axis at most this (m).
      success_tilt_deg: ... and the part axis within this angle of the goal axis.
      goal_offset_std: std (m) of the goal's true position off nominal, per trial, in x
        and y (calibration/tracking error of the real arm).
      grasp_pos_std: std (m) of the part's position in the gripper (x, y, z).
      grasp_rot_std_deg: std (deg) of the part's orientation in the gripper (about x, y, z).
      q0_std: std (rad) of the initial joint angles around the condition's ``q0``.
      work_angle_range_deg: the work piece's hinges (the ``square`` task's shaft, the
        ``mesh`` task's mating gear) start at their nominal angle plus ``U(-r, r)``
        degrees, per trial and per hinge: the shaft's faces / the mating gear's tooth phase
        are unknown to the policy (no effect on a scene without work-piece hinges).
      paper_work_angle_deg: ``(centre, half width)`` (deg) of the work-piece hinges' start
        angles under the paper's reset protocol (``MJXEnv(protocol="paper")``): the variation a
        real reset leaves (``square``: lifting the gear off the free-turning shaft leaves the
        shaft where it was aligned with the gear's bore; ``mesh``: the mounted gear stays where
        it meshed with the held one; both within a few degrees of the reset's play); empty: the
        same as ``work_angle_range_deg`` (no effect on a scene without work-piece hinges).
      rest_posture: joint angles the IK null-space pulls towards (Sawyer's neutral pose).
      loop_task_kp: the ``opspace`` controller's weak position loop as a task-space
        stiffness ``[6]`` (N/m for world x, y, z; N m/rad about them), i.e.
        :attr:`vicjax.control.WeakHybridGains.task_kp`; empty: the diagonal joint loop.
      loop_kn: the null-space stiffness (N m/rad, every joint) that goes with ``loop_task_kp``.
      search_joint_loop: with a scripted strategy (``MJXEnv(search=...)``) the controller keeps the
        diagonal joint loop instead of ``loop_task_kp`` / ``loop_kn``: the loop the task's strategy
        is tuned on (``square`` / ``mesh``: their yaw sweeps seat none of the test cases on the
        task-space loop).
      init_wrench: ``[6]`` constant tool wrench (world frame, N and N m, as the ``opspace``
        action) of the initial local controller (:meth:`vicjax.sim.MJXEnv.init_controller`;
        the ``torque`` baseline starts with the same wrench as joint torques); empty: zero,
        the reference's. A contact preload: once the part is in the bore the samples show
        no response to pushing (the fitted dynamics are flat there), so iLQG cannot learn
        to push where a late entry needs it; the KL bound keeps what the first controller
        did where the data says nothing.
      solver_iterations: the cap on MuJoCo's Newton solver iterations per physics step
        (``mjModel.opt.iterations``); ``0`` (the default): the model file's (6 in the shipped
        scenes). At a first contact of many coincident box-box points a float32 step stopped
        at 6 iterations can leave an impulse of hundreds of newtons that throws the part off
        (a rare runaway sample of the ``gear`` task); 8 gives a nearly converged step there
        (``python benchmarks/bench_mjx_profile.py``, variants ``mcp_it8`` / ``mcp_it12``). More iterations cost time in contact on a GPU.
    """

    name: str
    file: str
    work_body: str = "plate"
    goal_site: str = "goal"
    start_height: float = 0.03
    goal_depth: float = 0.02
    success_depth: float = 0.018
    success_lateral: float = 0.0005
    success_tilt_deg: float = 2.0
    goal_offset_std: float = 0.0003
    grasp_pos_std: float = 0.0002
    grasp_rot_std_deg: float = 0.2
    q0_std: float = 0.0005
    work_angle_range_deg: float = 0.0
    paper_work_angle_deg: tuple = ()
    rest_posture: tuple = (0.0, -1.18, 0.0, 2.18, 0.0, 0.57, 3.3161)
    loop_task_kp: tuple = ()
    loop_kn: float = 0.0
    search_joint_loop: bool = False
    init_wrench: tuple = ()
    solver_iterations: int = 0

    def __post_init__(self):
        w = tuple(float(v) for v in self.init_wrench)
        if w and (len(w) != 6 or not all(np.isfinite(w))):
            raise ValueError(f"TaskSpec {self.name!r}: init_wrench must be 6 finite numbers (Fx, Fy, Fz in N; "
                             f"Mx, My, Mz in N m) or empty, got {self.init_wrench}")
        object.__setattr__(self, "init_wrench", w)
        n = self.solver_iterations
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 0 <= n <= MAX_SOLVER_ITERATIONS:
            raise ValueError(f"TaskSpec {self.name!r}: solver_iterations must be an integer from 1 to "
                             f"{MAX_SOLVER_ITERATIONS} (Newton iterations per physics step), or 0 for the model "
                             f"file's, got {n!r}")
        object.__setattr__(self, "solver_iterations", int(n))


TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec) -> TaskSpec:
    """Add ``spec`` to :data:`TASKS` (replacing a task of the same name); returns it."""
    TASKS[spec.name] = spec
    return spec


# peg: the weak loop stiff across the bore axis (3 kN/m) and in tilt (400 N m/rad), soft along
# it (316 N/m, the diagonal loop's) and in twist: it lands the peg within the edge break's
# ~0.5 mm window and presses it in gently.
PEG_LOOP_TASK_KP = (3000.0, 3000.0, 316.0, 400.0, 400.0, 10.8)
# The contact preload of the first local controller (``TaskSpec.init_wrench``), 5 N down: a part
# that finds the bore late (trial errors beyond the lead-in's window) is still pushed home.
PRELOAD_WRENCH = (0.0, 0.0, -5.0, 0.0, 0.0, 0.0)
#: The controller settings of every shipped task (``TaskSpec`` fields): peg's task-space loop with its
#: null-space term, and the preload.
PEG_CONTROLLER = dict(loop_task_kp=PEG_LOOP_TASK_KP, loop_kn=30.0, init_wrench=PRELOAD_WRENCH)
register_task(TaskSpec(name="peg", file="peg.xml", **PEG_CONTROLLER))


def mjcf_dir() -> Path:
    """The folder holding the model files: ``vicjax/mjcf`` in a wheel, else ``<repo>/mjcf``.

    Raises:
      FileNotFoundError: when neither exists.
    """
    here = Path(__file__).resolve().parent.parent  # the vicjax package
    for cand in (here / "mjcf", here.parent / "mjcf"):
        if cand.is_dir():
            return cand
    raise FileNotFoundError(f"vicjax model folder not found: looked for {here / 'mjcf'} and {here.parent / 'mjcf'}")


def mjcf_path(file: str) -> Path:
    """Absolute path of model ``file`` (see :func:`mjcf_dir`)."""
    return mjcf_dir() / file


def load_mj_model(path: str | Path) -> mujoco.MjModel:
    """Parse an MJCF file into an ``MjModel`` with a clear error when missing or malformed.

    Raises:
      FileNotFoundError: the file does not exist.
      ValueError: MuJoCo could not parse/compile it (the message names the file and
        carries MuJoCo's).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"model file not found: {path}")
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except Exception as e:  # mujoco raises ValueError with the parser's message
        raise ValueError(f"could not load model file {path}: {e}") from e


@dataclass(frozen=True, eq=False)
class Task:
    """A loaded task: the MuJoCo model, its MJX copy on the device and static indices.

    Attributes:
      spec: the :class:`TaskSpec` (with any parameter overrides).
      mj_model: the ``mujoco.MjModel`` (host).
      model: the ``mjx.Model`` (device).
      qpos_adr, dof_adr: ``[7]`` tuples, the arm joints' qpos / dof addresses.
      dof_mask: ``[nv]`` tuple of bools, the arm's dofs (for Jacobians).
      tcp_site, ft_site, part_tip_site, goal_site: site ids.
      ft_body, held_body, work_body: body ids.
      ft_adr: address of the 6 F/T readings in ``sensordata`` (force 3, torque 3).
      torque_limit: ``[7]`` tuple (N m).
      work_qpos_adr: qpos addresses of the work piece's hinges (every hinge that is not an
        arm joint; ``()`` in ``peg`` / ``gear``), randomised by ``work_angle_range_deg``.
    """

    spec: TaskSpec
    mj_model: mujoco.MjModel
    model: mjx.Model
    qpos_adr: tuple
    dof_adr: tuple
    dof_mask: tuple
    tcp_site: int
    ft_site: int
    part_tip_site: int
    goal_site: int
    ft_body: int
    held_body: int
    work_body: int
    ft_adr: int
    torque_limit: tuple
    work_qpos_adr: tuple = ()


def task_from_model(spec: TaskSpec, mj_model: mujoco.MjModel) -> Task:
    """Resolve names of ``mj_model`` into a :class:`Task` and put it on the device.

    A non-zero ``spec.solver_iterations`` is written into ``mj_model.opt.iterations`` first
    (the host model and its device copy then agree).

    Raises:
      ValueError: a required joint/site/body/sensor is missing from the model.
    """

    def _id(kind, name):
        i = mujoco.mj_name2id(mj_model, kind, name)
        if i < 0:
            raise ValueError(f"task {spec.name!r}: model has no {kind.name[6:].lower()} named {name!r}")
        return i

    jids = [_id(mujoco.mjtObj.mjOBJ_JOINT, j) for j in ARM_JOINTS]
    qpos_adr = tuple(int(mj_model.jnt_qposadr[j]) for j in jids)
    dof_adr = tuple(int(mj_model.jnt_dofadr[j]) for j in jids)
    mask = np.zeros(mj_model.nv, bool)
    mask[list(dof_adr)] = True
    sid = _id(mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")
    tid = _id(mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")
    ft_adr = int(mj_model.sensor_adr[sid])
    if int(mj_model.sensor_adr[tid]) != ft_adr + 3:
        raise ValueError(f"task {spec.name!r}: ft_torque must follow ft_force in the sensor list")
    act_lim = []
    for j in jids:
        rng = mj_model.jnt_actfrcrange[j]
        act_lim.append(float(rng[1]))
    work = tuple(int(mj_model.jnt_qposadr[j]) for j in range(mj_model.njnt)
                 if j not in jids and mj_model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE)
    if spec.solver_iterations:
        mj_model.opt.iterations = spec.solver_iterations
    try:
        model = mjx.put_model(mj_model)
    except NotImplementedError as e:
        raise ValueError(f"task {spec.name!r}: model uses a feature MJX lacks: {e}") from e
    return Task(
        spec=spec,
        mj_model=mj_model,
        model=model,
        qpos_adr=qpos_adr,
        dof_adr=dof_adr,
        dof_mask=tuple(bool(b) for b in mask),
        tcp_site=_id(mujoco.mjtObj.mjOBJ_SITE, "tcp"),
        ft_site=_id(mujoco.mjtObj.mjOBJ_SITE, "ft"),
        part_tip_site=_id(mujoco.mjtObj.mjOBJ_SITE, "part_tip"),
        goal_site=_id(mujoco.mjtObj.mjOBJ_SITE, spec.goal_site),
        ft_body=_id(mujoco.mjtObj.mjOBJ_BODY, "ft_sensor"),
        held_body=_id(mujoco.mjtObj.mjOBJ_BODY, "held"),
        work_body=_id(mujoco.mjtObj.mjOBJ_BODY, spec.work_body),
        ft_adr=ft_adr,
        torque_limit=tuple(act_lim),
        work_qpos_adr=work,
    )


def load_task(name: str, *, path: str | Path | None = None, **params) -> Task:
    """Load task ``name`` (from :data:`TASKS`), optionally overriding spec fields.

    Args:
      name: task name, e.g. ``"peg"``.
      path: load this MJCF file instead of the task's shipped one.
      **params: :class:`TaskSpec` fields to override (e.g. ``goal_offset_std=0.0``).

    Returns:
      a :class:`Task`.

    Raises:
      KeyError: unknown task name (the message lists the known tasks).
      TypeError: an unknown parameter.
      FileNotFoundError / ValueError: missing or malformed model file.
    """
    if name not in TASKS:
        raise KeyError(f"unknown task {name!r}; known tasks: {', '.join(sorted(TASKS))}")
    spec = TASKS[name]
    fields = {f.name for f in dataclasses.fields(TaskSpec)} - {"name"}
    bad = sorted(set(params) - fields)
    if bad:
        raise TypeError(f"load_task({name!r}): unknown parameter(s) {bad}; valid: {sorted(fields)}")
    spec = dataclasses.replace(spec, **params)
    mj_model = load_mj_model(path if path is not None else mjcf_path(spec.file))
    return task_from_model(spec, mj_model)
