"""The configuration of a training job: one frozen dataclass tree, each option declared once.

``JobConfig(env=EnvConfig(...), algorithm=AlgorithmConfig(...), train=TrainConfig(...))``
holds every choice a user makes for a job; each field's docstring is its help text.
Everything else derives from this tree:

- ``vicjax-train`` is ``tyro`` reading the tree (``vicjax.cli.TrainArgs``); the flags are
  the field names (``--task``, ``--action-weight``, ...), unprefixed.
- ``vicjax.jobs.build_job(config)`` resolves it into an environment and a train step; the
  run's ``config.json`` records ``config.flat()`` plus the resolved settings (``to_jsonable``),
  and ``config_diff`` between a saved record and this vicjax's refuses a run made by another
  version.
- ``vicjax.experiments.Settings`` takes its job options from the tree (every field but the
  grid axes task / method / policy / conditions).
- ``benchmarks/experiments.py`` adds one flag per option, with its help text from here
  (:func:`option_help`).

Validation happens in one place, :func:`validate` (run by ``JobConfig.__post_init__``):
a bad or unsupported combination raises ``ValueError`` naming the command-line flag.

``DistributedConfig`` (``--coordinator``, ``--num-processes``, ...) is not part of the job:
it says how many processes train it (``vicjax.sharding.initialize_distributed``), which
changes no number, so it is neither saved with a run nor compared on ``--resume``.

Example:
  >>> from vicjax.config import job_config
  >>> cfg = job_config(task="linear", policy="lg", iterations=2)
  >>> cfg.env.task, cfg.algorithm.policy, cfg.train.iterations
  ('linear', 'lg', 2)
  >>> cfg.replace(seeds=3).train.seeds
  3
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import textwrap
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, Optional, Tuple

import jax
import numpy as np

from vicjax.cost import ACTION_REFS, COST_POINTS

MJX_TASKS = ("peg", "gear", "square", "mesh")
TASKS = MJX_TASKS + ("linear",)
METHODS = ("kinematic", "torque", "torque-ft", "opspace", "opspace-ft")
"""The ``--method`` choices: the paper's Table I rows."""
METHOD_CONTROL = {
    "kinematic": ("joint_pd", "plain"),
    "torque": ("torque", "plain"),
    "torque-ft": ("torque", "augmented"),
    "opspace": ("opspace", "plain"),
    "opspace-ft": ("opspace", "augmented"),
}
"""``method -> (control, state)``: the ``vicjax.sim.make_env`` controller and state of each method."""
POLICIES = ("lg", "nn", "nn-ft-first")
SEARCHES = ("twist",)
"""The ``--search`` choices (``vicjax.sim.env.SEARCHES``; a test checks they agree)."""

Task = Literal["peg", "gear", "square", "mesh", "linear"]
Method = Literal["kinematic", "torque", "torque-ft", "opspace", "opspace-ft"]
Policy = Literal["lg", "nn", "nn-ft-first"]
Physics = Literal["auto", "jax", "warp", "native"]
Protocol = Literal["unknown-angle", "paper"]
PROTOCOLS = ("unknown-angle", "paper")
"""The ``--protocol`` choices (``vicjax.sim.env.PROTOCOLS``; a test checks they agree)."""
PHYSICS = ("auto", "jax", "warp", "native")
"""The ``--physics`` choices (``vicjax.sim.env.IMPLS``; a test checks they agree)."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The task, its controller and the physics."""

    task: Task = "peg"
    """Assembly task: peg (round peg in hole), gear, square, mesh (the paper's tasks 1-4), or linear (a
    point-mass test system that trains in seconds)."""
    method: Method = "opspace"
    """Controller the local policies act through (Table I rows): kinematic = kinematics-only motion to the
    goal, nothing learned; torque = iLQG on joint torques; torque-ft = the same with the state augmented by
    force/torque; opspace = iLQG on the operational-space wrench (the paper's); opspace-ft = the same,
    F/T-augmented."""
    conditions: int = 1
    """Initial conditions (base-plate positions) trained at once; 1 is the paper's setting, more generalise
    better."""
    search: Optional[Literal["twist"]] = None
    """Beyond the paper: twist = the task's scripted press-and-search strategy (a spiral for peg/gear, a
    yaw sweep for square/mesh) runs in the operational-space controller and a residual wrench is learned
    on top. opspace methods on MJX tasks only. Default: off."""
    action_limit: Optional[Tuple[float, ...]] = None
    """Clip what the learned controller commands (and record it clipped): with opspace methods a wrench
    limit, 2 numbers (force N, moment N m; e.g. --action-limit 20 2) or 6; with torque methods 1
    number (N m) or 7. With --search it bounds the residual. Default: off (the joints' torque limits only)."""
    solver_iterations: Optional[int] = None
    """The physics' Newton iterations per 2 ms step, for training and the run's evaluations: 8 keeps a
    first contact of many box-box points (the gear on its shaft) from kicking the part off. MJX tasks
    only. Default: the scene's own, 6."""
    protocol: Protocol = "paper"
    """The reset protocol (square, mesh): paper = what the paper's resets leave: the shaft aligned with
    the lifted gear's bore and the mating gear in mesh, each within 3 deg; unknown-angle = the work piece
    starts at any orientation (square's shaft, U(-45, 45) deg) or tooth phase (mesh's mating gear,
    U(-9, 9) deg). The same for peg and gear."""
    physics: Physics = "auto"
    """The rollouts' physics engine (MJX tasks): jax = MJX's JAX backend (bit-reproducible; the tables'
    physics); warp = MJX's Warp backend (NVIDIA GPUs, the warp extra; several times faster, not
    bit-reproducible); native = MuJoCo's own C engine called back from the jitted rollout (CPU: about 5x
    faster rollouts and a 3x faster compile; MuJoCo's contact model, not MJX's); auto = warp where
    it is usable, else jax."""


@dataclasses.dataclass(frozen=True)
class AlgorithmConfig:
    """What is learned, and from which cost and samples."""

    policy: Policy = "nn"
    """What is trained: lg = local linear-Gaussian controllers only (trajectory-optimisation GPS); nn = also
    the force-aware network by MDGPS (F/T joins the second-last layer, the paper's); nn-ft-first = the
    Table II ablation with F/T at the first layer."""
    rollouts: int = 4
    """Rollouts per iteration and initial condition (the paper: 4)."""
    action_weight: Optional[float] = None
    """The cost's action penalty w_u of 1/2 w_u |u|^2 (u: a wrench in N and N m, or joint torques).
    Default: vicjax.cost.CostConfig's, 1e-3."""
    action_ref: Optional[Literal["zero", "init"]] = None
    """What the action penalty is measured from: zero (the reference's |u|^2) or init (the initial
    controller's constant action, the contact preload). Default: zero."""
    cost_points: Optional[Literal["plane", "axis"]] = None
    """What the cost's point terms measure: plane (the paper's three tool points) or axis (two points on
    the tool axis, blind to the turn about it: for square/mesh at an unknown angle). Default: plane."""
    reject_outliers: Optional[float] = None
    """Leave a training sample costing more than this multiple of its iteration's median (e.g. 10) out
    of what the iteration learns from (it still counts in the reported cost and success;
    vicjax.mdgps.MDGPSConfig.outlier_factor). Default: off (the reference learns from every sample)."""
    goal_relative: bool = False
    """The learned controllers act on the state relative to their condition's goal, so told of a moved
    goal (vicjax-eval --tell-controller) they follow it. Not with --method kinematic. Default: off."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """How long, with which seeds, on which devices."""

    iterations: int = 10
    """Training iterations (the paper converges in about 5). May be raised on --resume to train further."""
    seed: int = 0
    """PRNG seed; a run is deterministic given its options and seed."""
    seeds: int = 1
    """Train this many seeds (seed, seed+1, ...) in parallel with jax.vmap in one run."""
    devices: Optional[int] = None
    """Devices to split the seeds (or, with one seed, the conditions) over. Default: as many of
    jax.devices() as divide that batch."""


@dataclasses.dataclass(frozen=True)
class DistributedConfig:
    """Several processes training one job together (one per host, through jax.distributed).

    Not part of the job: a run of P processes gives the numbers of one process with as many
    devices, so these options are not saved with the run and may differ on --resume."""

    coordinator: Optional[str] = None
    """HOST:PORT of the job's coordinator: the address of process 0's host and a free port on it, the same on
    every process (e.g. 10.0.0.1:8476). With --num-processes and --process-id this process joins a job of
    several processes that splits the seeds (or conditions) over all their devices; process 0 alone writes
    the run directory. Default: one process."""
    num_processes: Optional[int] = None
    """Processes of the job (with --coordinator): start vicjax-train with the same options on each."""
    process_id: Optional[int] = None
    """This process's number in the job, 0 .. --num-processes - 1 (with --coordinator); process 0 runs the
    coordinator and writes the run directory."""
    heartbeat_timeout: int = 100
    """Seconds: when a process of the job stops responding for this long (it died, was killed, lost the
    network), the others stop with an error instead of waiting for it."""
    join_timeout: int = 300
    """Seconds each process waits at the start for all --num-processes processes to join."""

    def validate(self) -> None:
        """Check the options (``vicjax-train`` does before it starts JAX).

        Raises:
          ValueError: naming the flag: some but not all of --coordinator, --num-processes and
            --process-id, a coordinator without a port, a process id out of range, a timeout < 1.
        """
        from vicjax.sharding import check_process_args

        check_process_args(self.coordinator, self.num_processes, self.process_id)
        for name in ("heartbeat_timeout", "join_timeout"):
            _check_int(getattr(self, name), name, 1, " seconds")

    @property
    def enabled(self) -> bool:
        """Whether this process joins a multi-process job (``--coordinator`` given)."""
        return self.coordinator is not None


@dataclasses.dataclass(frozen=True)
class JobConfig:
    """One training job: the task and controller (``env``), what is learned (``algorithm``), the
    budget and seeds (``train``). Hashable; validated on construction (:func:`validate`)."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    algorithm: AlgorithmConfig = dataclasses.field(default_factory=AlgorithmConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)

    def __post_init__(self):
        if self.env.action_limit is not None and not isinstance(self.env.action_limit, tuple):
            try:
                lim = tuple(self.env.action_limit)
            except TypeError:
                raise ValueError(f"--action-limit must be a list of positive numbers, got {self.env.action_limit!r}") from None
            object.__setattr__(self, "env", dataclasses.replace(self.env, action_limit=lim))
        validate(self)

    def flat(self) -> dict:
        """``{option: value}`` of every option (the command-line names with ``_``), as ``config.json`` records them."""
        return {name: getattr(getattr(self, section), name) for name, section in OPTIONS.items()}

    def replace(self, **options) -> "JobConfig":
        """A copy with the given options (flat names, as :meth:`flat`) replaced; validated.

        Raises:
          ValueError: an unknown option name, or an invalid result (:func:`validate`).
        """
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise ValueError(f"unknown job option(s) {', '.join(unknown)} (known: {', '.join(OPTIONS)})")
        parts = {}
        for section in SECTIONS:
            kw = {k: v for k, v in options.items() if OPTIONS[k] == section}
            parts[section] = dataclasses.replace(getattr(self, section), **kw) if kw else getattr(self, section)
        return JobConfig(**parts)


SECTIONS = {"env": EnvConfig, "algorithm": AlgorithmConfig, "train": TrainConfig}
OPTIONS: dict[str, str] = {f.name: section for section, cls in SECTIONS.items() for f in dataclasses.fields(cls)}
"""``{option: section}`` of every job option, in the tree's order."""


def job_config(**options) -> JobConfig:
    """``JobConfig()`` with the given options (flat names: ``task``, ``rollouts``, ``seeds``, ...) set.

    Raises:
      ValueError: an unknown option name or an invalid combination (naming the flag).
    """
    return JobConfig().replace(**options)


def from_flat(record: dict) -> JobConfig:
    """The ``JobConfig`` of a ``config.json`` record (``JobConfig.flat()``, lists for tuples).

    Raises:
      ValueError: the record lacks an option (it was written by another vicjax version) or
        holds an invalid one.
    """
    missing = [k for k in OPTIONS if k not in record]
    if missing:
        raise ValueError(f"the run configuration lacks the option(s) {', '.join(missing)}: it was made by another "
                         "vicjax version; load it with the version that trained it, or train it again")
    opts = {k: (tuple(record[k]) if isinstance(record[k], list) else record[k]) for k in OPTIONS}
    return job_config(**opts)


def flag(name: str) -> str:
    """The command-line flag of option ``name``: ``"action_weight"`` -> ``"--action-weight"``."""
    return "--" + name.replace("_", "-")


@functools.lru_cache(maxsize=None)
def _field_docs(cls) -> dict[str, str]:
    """``{field: docstring}`` of a dataclass whose fields are documented by a string after them (as tyro reads them)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for a, b in zip(body, body[1:]):
        if (isinstance(a, ast.AnnAssign) and isinstance(a.target, ast.Name) and isinstance(b, ast.Expr)
                and isinstance(b.value, ast.Constant) and isinstance(b.value.value, str)):
            docs[a.target.id] = " ".join(inspect.cleandoc(b.value.value).split())
    return docs


def option_help(name: str) -> str:
    """The help text of job option ``name`` (its field docstring in the tree)."""
    return _field_docs(SECTIONS[OPTIONS[name]])[name]


# ------------------------------------------------------------------------------ records


def to_jsonable(obj: Any) -> Any:
    """Convert ``obj`` (dataclasses, NamedTuples, numpy/jax scalars and arrays) to plain JSON types.

    Non-finite floats become ``None`` (strict JSON has no NaN/inf).
    """
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple) and hasattr(obj, "_fields"):
        return {k: to_jsonable(v) for k, v in zip(obj._fields, obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (str, bool)) or obj is None:
        return obj
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.ndarray, jax.Array)):
        arr = np.asarray(obj)
        if arr.dtype == np.bool_:
            return arr.tolist()
        if arr.ndim == 0:
            return to_jsonable(arr.item())
        return [to_jsonable(v) for v in arr]
    raise TypeError(f"cannot write {type(obj).__name__} to JSON")


def _flatten(d: Mapping, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, Mapping) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def config_diff(saved: Mapping, current: Mapping, ignore: Iterable[str] = ()) -> list[str]:
    """The settings that differ between two configuration records, as ``"key: saved -> current"``.

    Nested mappings are compared leaf by leaf (keys joined with ``.``; a key only one side
    has counts as ``<absent>`` on the other); top-level keys in ``ignore`` (and everything
    below them) are skipped.
    """
    ignore = set(ignore)
    saved = {k: v for k, v in _flatten(saved).items() if k.split(".")[0] not in ignore}
    current = {k: v for k, v in _flatten(current).items() if k.split(".")[0] not in ignore}
    keys = sorted(set(saved) | set(current))
    missing = object()
    return [
        f"{k}: {saved.get(k, '<absent>')!r} -> {current.get(k, '<absent>')!r}"
        for k in keys
        if saved.get(k, missing) != current.get(k, missing)
    ]


# ------------------------------------------------------------------------------ validation


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_choice(value, choices, name: str, note: str = "") -> None:
    if value is not None and value not in choices:
        raise ValueError(f"{flag(name)} must be one of {', '.join(choices)}{note}, got {value!r}")


def _positive_bounds(action_limit, name: str) -> tuple:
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


def resolve_action_limit(action_limit, task: str, method: str) -> tuple | None:
    """The per-action bounds ``[dU]`` of ``--action-limit`` for ``task`` / ``method``, or ``None``.

    The limit clips what the learned controller commands before the controller sees it
    (``vicjax.sim.MJXEnv.action_limit``): with ``opspace`` / ``opspace-ft`` a commanded-wrench
    limit (:func:`wrench_limit`); with ``torque`` / ``torque-ft`` joint torques (N m), 1
    number for every joint or 7.

    Returns:
      ``None``, or a tuple of ``dU`` (6 or 7) positive floats.

    Raises:
      ValueError: a non-positive or non-finite bound, the wrong count, or a task / method
        without such an action (``linear``, ``kinematic``).
    """
    name = "--action-limit"
    if action_limit is None:
        return None
    lim = _positive_bounds(action_limit, name)
    if task == "linear" or method == "kinematic":
        raise ValueError(f"{name} bounds the wrench or joint torques an MJX task's learned controller commands: "
                         f"use it with --method opspace, opspace-ft, torque or torque-ft on {', '.join(MJX_TASKS)}, "
                         f"not --task {task} --method {method}")
    if METHOD_CONTROL[method][0] == "opspace":
        return wrench_limit(lim, name, f" with --method {method}")
    if len(lim) == 1:
        return lim * 7
    if len(lim) == 7:
        return lim
    raise ValueError(f"{name} with --method {method} takes 1 number (every joint torque, N m) or 7, got {len(lim)}")


def _check_int(value, name: str, low: int, what: str = "") -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{flag(name)} must be an integer, got {value!r}")
    if value < low:
        raise ValueError(f"{flag(name)} must be >= {low}{what}, got {value}")


def validate(config: JobConfig) -> None:
    """Check every option of ``config`` and their combinations.

    Raises:
      ValueError: the first problem found, naming the command-line flag and what to use instead.
    """
    env, alg, tr = config.env, config.algorithm, config.train
    task, method = env.task, env.method
    _check_choice(task, TASKS, "task")
    _check_choice(method, METHODS, "method")
    _check_choice(alg.policy, POLICIES, "policy")
    _check_int(env.conditions, "conditions", 1)
    _check_int(alg.rollouts, "rollouts", 2, " (a Gaussian dynamics fit needs 2 rollouts)")
    _check_int(tr.iterations, "iterations", 0)
    _check_int(tr.seeds, "seeds", 1)
    if not _is_number(tr.seed) or isinstance(tr.seed, float):
        raise ValueError(f"--seed must be an integer, got {tr.seed!r}")
    if tr.devices is not None:
        _check_int(tr.devices, "devices", 1)
    w = alg.action_weight
    if w is not None and not (_is_number(w) and math.isfinite(w) and w >= 0):
        raise ValueError(f"--action-weight must be a finite number >= 0, got {w!r}")
    _check_choice(alg.action_ref, ACTION_REFS, "action_ref")
    _check_choice(alg.cost_points, COST_POINTS, "cost_points")
    _check_choice(env.search, SEARCHES, "search", " (or left out)")
    if not isinstance(alg.goal_relative, bool):
        raise ValueError(f"--goal-relative must be True or False, got {alg.goal_relative!r}")
    f = alg.reject_outliers
    if f is not None:
        if not _is_number(f):
            raise ValueError(f"--reject-outliers must be a number, got {f!r}")
        if not (f == 0 or (f > 1 and math.isfinite(f))):
            raise ValueError("--reject-outliers must be 0 (off) or a finite multiple > 1 of the median sample cost "
                             f"(e.g. 10), got {f}")
    n = env.solver_iterations
    if n is not None:
        from vicjax.sim.tasks import MAX_SOLVER_ITERATIONS  # only when set: importing vicjax.sim loads MuJoCo

        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_SOLVER_ITERATIONS:
            raise ValueError(f"--solver-iterations must be an integer from 1 to {MAX_SOLVER_ITERATIONS} (Newton "
                             f"iterations per physics step; the scenes' own: 6), got {n!r}")
        if task == "linear":
            raise ValueError("--solver-iterations sets the MuJoCo physics' Newton cap; the linear test system has no "
                             "physics: use it with an MJX task")
    _check_choice(env.physics, PHYSICS, "physics")
    _check_choice(env.protocol, PROTOCOLS, "protocol")
    if task == "linear" and env.protocol != EnvConfig.protocol:
        raise ValueError(f"--protocol {env.protocol} sets the work piece's start angle; the linear test system has "
                         "none: use it with an MJX task")
    if task == "linear" and env.physics != "auto":
        raise ValueError(f"--physics {env.physics} picks the MuJoCo physics engine; the linear test system has no "
                         "physics: use it with an MJX task")
    resolve_action_limit(env.action_limit, task, method)
    if task == "linear" and method not in ("opspace", "kinematic"):
        raise ValueError("the linear test system has one action space (a force): use --method opspace or kinematic")
    if env.search is not None and (task == "linear" or METHOD_CONTROL[method][0] != "opspace"):
        raise ValueError(f"--search {env.search} adds the scripted wrench of an MJX task's operational-space "
                         f"controller: use it with --method opspace or opspace-ft on {', '.join(MJX_TASKS)}, "
                         f"not --task {task} --method {method}")
    if method == "kinematic":
        if alg.goal_relative:
            raise ValueError("--goal-relative makes the learned controllers act on the state relative to the goal; "
                             "--method kinematic learns none (its way-points are planned for each condition's goal)")
        if alg.reject_outliers:
            raise ValueError("--reject-outliers leaves runaway samples out of what a training iteration learns from; "
                             "--method kinematic learns nothing")


__all__ = ["ACTION_REFS", "AlgorithmConfig", "COST_POINTS", "DistributedConfig", "EnvConfig", "JobConfig", "METHODS", "METHOD_CONTROL",
           "MJX_TASKS", "OPTIONS", "POLICIES", "SEARCHES", "TASKS", "TrainConfig", "config_diff", "flag", "from_flat",
           "job_config", "option_help", "resolve_action_limit", "to_jsonable", "validate", "wrench_limit"]
