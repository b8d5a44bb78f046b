"""The paper's Table I and Table II in simulation: train every cell, evaluate, tabulate.

Used by ``benchmarks/experiments.py`` (command line) and notebooks 03/04. Each cell is a
``vicjax.config.JobConfig`` (``cell_config``: the ``Settings``' job options plus the cell's
task, method, policy and conditions), built by ``vicjax.jobs.build_job`` and trained by
``vicjax.run.train_loop``, the loop of ``vicjax-train``; confidence intervals come from
``vicjax.stats.proportion_ci`` (Wilson score, 95%).

Protocol (Luo et al. 2019, Sec. V):

- **Table I**: every (method, task) cell trains ``seeds`` seeds at once (``jax.vmap`` over
  the batched ``TrainState``, one jit; ``--devices`` splits the seed axis with
  ``vicjax.sharding.shard_seeds``) with the paper's budget: ``rollouts`` (4) samples per
  iteration, at most ``iterations`` (10), a seed stops at convergence (its state is frozen
  from then on, by masking, in ``train_loop``'s ``after_step``). The Table I rows are iLQG rows, so the trained controller
  is the local linear-Gaussian one (``policy="lg"``, ``MDGPSConfig.algorithm="traj_opt"``).
  ``kinematic`` learns nothing (its plan is evaluated as is).
- **Convergence** (``convergence``): iteration ``i`` (0-based) converges a seed when the
  sample success rate was 100% at iterations ``i - window + 1 .. i`` and the mean sample
  cost changed by less than ``rel_cost_tol`` (relative) between each consecutive pair of
  them; ``iterations to convergence = i + 1``. ``iterations to first success`` = the
  first iteration (1-based) with at least one successful training sample.
- **Evaluation**: each trained controller runs ``trials`` randomised trials (the env's
  trial variation: initial joints, grasp offset, hole position error, F/T noise) with its
  mean action (``eps = 0``); one jit per cell, vmapped over seeds and trials. The rate is
  pooled over seeds (``seeds * trials`` trials) with a Wilson 95% interval; per-seed
  rates are kept too (seed-to-seed spread is not in the pooled interval).
- **Table II**: task ``gear``, ``opspace``, trained with the base fixed (one condition) for
  ``lg`` (iLQG), ``nn`` (the force-aware network) and ``nn-ft-first`` (the F/T first-layer ablation);
  then the base plate is moved by 1, 2 and 5 cm in a random horizontal direction per
  trial. **The controller is not told**: the moved condition keeps the trained start
  ``q0``, the weak position loop's target ``q*`` and the cost target (``moved_condition``);
  only the plate moves. Every policy sees the same trial keys and directions (paired).
- **Beyond the paper**: the same, trained on ``beyond_conditions`` base positions at once
  (``vicjax-train --conditions M``: the nominal one and ``M - 1`` on a 2 cm circle), evaluated
  at 5 and 10 cm.

Example:
  >>> settings = REDUCED
  >>> results = run_experiments(settings, progress=print)
  >>> print(results_markdown(results))
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import datetime
import json
import math
import os
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from vicjax import config as C
from vicjax import jobs, sharding
from vicjax.cost import CostConfig
from vicjax.jobs import moved_condition
from vicjax.config import to_jsonable
from vicjax.rundir import write_json_atomic
from vicjax.run import train_loop
from vicjax.stats import RUNAWAY_FACTOR, best_iteration, proportion_ci, runaway_iterations

TABLE1_METHODS = C.METHODS  # the paper's Table I rows
TABLE1_TASKS = C.MJX_TASKS  # its tasks 1-4
TABLE2_POLICIES = ("lg", "nn", "nn-ft-first")
METHOD_LABELS = {
    "kinematic": "kinematics only (baseline 1)",
    "torque": "iLQG, torque control (baseline 2)",
    "torque-ft": "iLQG, torque, F/T-augmented state (baseline 3)",
    "opspace": "ours: iLQG + operational-space force control",
    "opspace-ft": "ours, F/T-augmented state",
}
POLICY_LABELS = {"lg": "iLQG controller", "nn": "force-aware network (F/T at second-last layer)",
                 "nn-ft-first": "F/T input to first layer"}
# The paper's counts (successes, trials) on the real robot.
PAPER_TABLE1 = {
    "kinematic": [(0, 5)] * 4,
    "torque": [(1, 5), (0, 5), (0, 5), (0, 5)],
    "torque-ft": [(0, 5)] * 4,
    "opspace": [(5, 5), (5, 5), (2, 5), (4, 5)],
    "opspace-ft": [(5, 5), (5, 5), (3, 5), (3, 5)],
}
PAPER_TABLE2_OFFSETS = (0.01, 0.02, 0.05)
PAPER_TABLE2 = {"lg": [(8, 10), (5, 10), (6, 10)], "nn": [(9, 10), (8, 10), (6, 10)],
                "nn-ft-first": [(0, 10)] * 3}
RESULTS_FORMAT = 1
SECTION_ROLES = (None, "pool", "variant")  # of a RESULTS.md section in ``results_summary``


SELECTS = ("last", "best")
"""``Settings.select``: which controllers of a trained seed are evaluated."""

CELL_AXES = ("task", "method", "policy", "conditions")
"""The job options each cell sets itself (``planned_cells``); every other option of
``vicjax.config.JobConfig`` is a field of ``Settings``, the same for every cell."""
_JOB_DEFAULTS = C.JobConfig().replace(seeds=3)  # the paper's protocol with 3 seeds per cell
_JobOptions = dataclasses.make_dataclass(
    "_JobOptions",
    [(f.name, f.type, dataclasses.field(default=getattr(getattr(_JOB_DEFAULTS, section), f.name)))
     for section, cls in C.SECTIONS.items() for f in dataclasses.fields(cls) if f.name not in CELL_AXES],
    frozen=True)
_JobOptions.__doc__ = "The job options of ``vicjax.config.JobConfig`` but the cell axes (``CELL_AXES``)."


@dataclasses.dataclass(frozen=True)
class Settings(_JobOptions):
    """What to run (hashable; recorded in the results).

    The job options (``rollouts``, ``iterations``, ``seed``, ``seeds``, ``devices``,
    ``action_weight``, ``action_ref``, ``cost_points``, ``search``, ``action_limit``,
    ``solver_iterations``, ``reject_outliers``, ``goal_relative``: every field of
    ``vicjax.config.JobConfig`` but ``CELL_AXES``, with its meaning and defaults there;
    ``seeds`` defaults to 3) apply to every cell as ``cell_config`` resolves them:
    ``iterations`` is the most a seed trains (it stops at convergence); ``search`` and
    ``action_limit`` (a commanded-wrench limit) apply to the operational-space cells (ours)
    only, ``goal_relative`` and ``reject_outliers`` to the learning cells (not kinematic).

    Attributes:
      tasks, methods: the Table I grid.
      table1_policy: the controller trained and evaluated for Table I (``lg``: iLQG).
      trials: evaluation trials per seed and setting.
      rel_cost_tol, window: the convergence rule (``convergence``).
      table2: run Table II; table2_task: its task; table2_policies: its rows.
      offsets: Table II base offsets (m).
      table2_tell_controller: ``False`` (default, the paper's test): Table II's and the
        beyond run's evaluations move only the plate; ``True``: the controller is told, i.e. a
        fresh condition for the moved plate (IK re-solved: the start ``q0``, the position
        loop's ``q*`` and the cost target move with it; ``Job.eval_condition``): the learned
        wrench and network then meet a translated problem, not a lost hole.
      beyond: run the multi-condition training; beyond_conditions: ``M``;
      beyond_offsets: its evaluation offsets (m).
      eval_seed: seed of the evaluation trials.
      select: which of a seed's controllers is evaluated: ``"last"`` (default, the paper's:
        the controllers after the last iteration, or after convergence) or ``"best"``: the
        ones that were rolled out at the iteration with the highest sample success, the
        lowest mean sample cost among those (``vicjax.stats.best_iteration``; the earliest on a tie).
        Selection uses only the training samples; the evaluation trials are fresh.

    Raises:
      ValueError: a bad grid field, or a planned cell whose job options ``vicjax.config``
        refuses (the message names the cell and the flag).
    """

    tasks: tuple[str, ...] = TABLE1_TASKS
    methods: tuple[str, ...] = TABLE1_METHODS
    table1_policy: str = "lg"
    trials: int = 100
    rel_cost_tol: float = 0.05
    window: int = 2
    table2: bool = True
    table2_task: str = "gear"
    table2_policies: tuple[str, ...] = TABLE2_POLICIES
    offsets: tuple[float, ...] = PAPER_TABLE2_OFFSETS
    table2_tell_controller: bool = False
    beyond: bool = True
    beyond_conditions: int = 5
    beyond_offsets: tuple[float, ...] = (0.05, 0.10)
    eval_seed: int = 1000
    select: str = "last"

    def __post_init__(self):
        for t in self.tasks + (self.table2_task,):
            if t not in C.TASKS:
                raise ValueError(f"unknown task {t!r} (known: {', '.join(C.TASKS)})")
        for m in self.methods:
            if m not in C.METHODS:
                raise ValueError(f"unknown method {m!r} (known: {', '.join(C.METHODS)})")
        for p in self.table2_policies + (self.table1_policy,):
            if p not in C.POLICIES:
                raise ValueError(f"unknown policy {p!r} (known: {', '.join(C.POLICIES)})")
        if self.trials < 1:
            raise ValueError(f"need trials >= 1, got {self.trials}")
        if self.window < 1 or not self.rel_cost_tol >= 0:
            raise ValueError(f"need window >= 1 and rel_cost_tol >= 0, got {self.window}, {self.rel_cost_tol}")
        if any(o < 0 for o in self.offsets + self.beyond_offsets):
            raise ValueError("offsets must be >= 0 metres")
        if not isinstance(self.table2_tell_controller, bool):
            raise ValueError(f"table2_tell_controller must be True or False, got {self.table2_tell_controller!r}")
        if self.select not in SELECTS:
            raise ValueError(f"select must be one of {', '.join(SELECTS)}, got {self.select!r}")
        if self.beyond_conditions < 2:
            raise ValueError(f"beyond_conditions must be >= 2, got {self.beyond_conditions}")
        if self.action_limit is not None and not isinstance(self.action_limit, tuple):
            try:
                object.__setattr__(self, "action_limit", tuple(float(v) for v in self.action_limit))
            except (TypeError, ValueError):
                raise ValueError(f"--action-limit must be a list of positive numbers, got {self.action_limit!r}") from None
        base = job_options(self)
        C.job_config(**base)  # the options' own values (also without any cell)
        for cell in planned_cells(self):
            try:
                cell_config(self, *cell[1:5])
            except ValueError as e:
                raise ValueError(f"cell {cell_key(cell)}: {e}") from None


def job_options(settings: Settings) -> dict:
    """``{option: value}`` of the job options of ``settings`` (every ``JobConfig`` option but ``CELL_AXES``)."""
    return {k: getattr(settings, k) for k in C.OPTIONS if k not in CELL_AXES}


def cell_config(settings: Settings, task: str, method: str, policy: str, conditions: int = 1) -> C.JobConfig:
    """The ``vicjax.config.JobConfig`` of one cell: ``settings``' job options, with ``search`` and
    ``action_limit`` for the operational-space methods (ours) only and ``goal_relative`` /
    ``reject_outliers`` for the learning methods only (the baselines have no wrench to add a
    search to or limit, the kinematic one learns nothing)."""
    opts = job_options(settings)
    learns = method != "kinematic"
    opts.update(search=cell_search(settings, method), action_limit=cell_action_limit(settings, method),
                goal_relative=opts["goal_relative"] and learns,
                reject_outliers=opts["reject_outliers"] if learns else None)
    return C.job_config(task=task, method=method, policy=policy, conditions=conditions, **opts)


def settings_to_dict(settings: Settings) -> dict:
    """``settings`` as its JSON form (tuples as lists): what a ``results.json`` stores and
    what resuming and merging compare against; ``settings_from_dict`` inverts it."""
    return json.loads(json.dumps(dataclasses.asdict(settings)))


#: Settings fields a results file written before the field existed means, where that is not the
#: field's default: before ``protocol`` every cell ran under the unknown-angle protocol.
LEGACY_SETTINGS = {"protocol": "unknown-angle"}


def settings_from_dict(d: dict) -> Settings:
    """``Settings`` from ``dataclasses.asdict(settings)`` or its JSON (lists become tuples); a
    field the dict lacks takes :data:`LEGACY_SETTINGS`' value, else its default.

    Raises:
      ValueError: an unknown field, or a value ``Settings`` rejects.
    """
    fields = {f.name for f in dataclasses.fields(Settings)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise ValueError(f"unknown Settings fields: {', '.join(unknown)}")
    d = {**{k: v for k, v in LEGACY_SETTINGS.items() if k not in d}, **d}
    return Settings(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def same_settings(d: dict | None, settings: Settings) -> bool:
    """Whether a results file's ``settings`` dict ``d`` means ``settings`` (fields added since
    the file was written take their defaults, so older files still resume and merge)."""
    if not isinstance(d, dict):
        return False
    try:
        return settings_to_dict(settings_from_dict(d)) == settings_to_dict(settings)
    except (TypeError, ValueError):
        return False


# ------------------------------------------------------------------------------ bookkeeping


def convergence(success: Sequence[float], cost: Sequence[float], rel_cost_tol: float = 0.05,
                window: int = 2) -> tuple[int | None, int | None]:
    """Iterations to first success and to convergence of one seed's training history.

    Args:
      success: ``[I]`` sample success rate per iteration (0..1).
      cost: ``[I]`` mean sample cost per iteration.
      rel_cost_tol: relative cost change counted as "no change".
      window: iterations in a row with 100% success (and, between each consecutive pair,
        ``|c_i - c_{i-1}| <= rel_cost_tol |c_{i-1}|``).

    Returns:
      ``(first_success, converged)``, 1-based iteration counts, or ``None`` when not reached.
    """
    s = np.asarray(success, float).reshape(-1)
    c = np.asarray(cost, float).reshape(-1)
    if s.shape != c.shape:
        raise ValueError(f"success and cost need the same length, got {s.shape} and {c.shape}")
    hits = np.nonzero(s > 0)[0]
    first = int(hits[0]) + 1 if hits.size else None
    conv = None
    for i in range(window - 1, s.size):
        span = slice(i - window + 1, i + 1)
        if not np.all(s[span] >= 1.0):
            continue
        ok = all(abs(c[j] - c[j - 1]) <= rel_cost_tol * abs(c[j - 1]) for j in range(i - window + 2, i + 1))
        if ok:
            conv = i + 1
            break
    return first, conv


def pooled(per_seed: Sequence[dict]) -> dict:
    """Pool per-seed ``{"successes", "trials"}`` into one rate with a Wilson 95% interval."""
    k = int(sum(r["successes"] for r in per_seed))
    n = int(sum(r["trials"] for r in per_seed))
    lo, hi = proportion_ci(k, n)
    rates = [r["successes"] / r["trials"] for r in per_seed]
    return {"successes": k, "trials": n, "success_rate": k / n, "ci95": [lo, hi], "ci_method": "wilson",
            "seed_rates": rates}


def _cpu_model() -> str:
    """The host CPU's model name, with ``avx512`` appended where it has AVX-512 (simulated
    contacts round differently with and without it), or ``""`` where unknown."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return platform.processor()
    lines = text.splitlines()
    name = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), "")
    flags = next((ln.split(":", 1)[1].split() for ln in lines if ln.startswith("flags")), [])
    return f"{name}, avx512" if "avx512f" in flags else name


def machine() -> dict:
    """The device and host this process runs on (and the MuJoCo and JAX versions).

    ``xla_flags`` is the process's ``XLA_FLAGS`` (with vicjax's additions, ``vicjax._xla``): on
    a GPU it says whether the run had deterministic kernels (``--xla_gpu_deterministic_ops``).
    """
    import mujoco  # here: only its version is recorded, and importing it is slow

    d = jax.devices()[0]
    return {"platform": d.platform, "device_kind": getattr(d, "device_kind", d.platform),
            "devices": jax.device_count(), "host_cpus": os.cpu_count(), "python": platform.python_version(),
            "jax": jax.__version__, "mujoco": mujoco.__version__, "cpu": _cpu_model(), "host": platform.node(),
            "xla_flags": os.environ.get("XLA_FLAGS", "")}


# ------------------------------------------------------------------------------ training


@jax.jit
def _freeze(done, old, new):
    """Keep ``old`` where ``done [S]`` (converged seeds stop training)."""
    def sel(o, n):
        m = done.reshape(done.shape + (1,) * (n.ndim - 1))
        return jnp.where(m, o, n)
    return jax.tree.map(sel, old, new)


class _Convergence:
    """The ``after_step`` of ``vicjax.run.train_loop`` for a cell: per-seed histories, convergence
    (a converged seed's state is frozen from then on, and the loop stops when every seed has
    converged) and, with ``select="best"``, each seed's best state so far."""

    def __init__(self, settings: Settings, progress: Callable[[str], None] | None, start: int = 0):
        S = settings.seeds
        self.settings, self.progress, self.start = settings, progress, start
        self.history = [[] for _ in range(S)]
        self.first, self.conv, self.selected = [None] * S, [None] * S, [None] * S
        self.done = np.zeros(S, bool)
        self.best_state = None  # the initial state until an iteration improves on it
        self.t = time.perf_counter()

    def __call__(self, i: int, previous, new, metrics):
        st, S = self.settings, self.settings.seeds
        cost = np.asarray(metrics["cost_mean"], float)
        succ = np.asarray(metrics["success_rate"], float)
        rej = np.asarray(metrics["rejected"], float) if "rejected" in metrics else np.zeros(S)
        if self.best_state is None:
            self.best_state = previous
        if st.select == "best":  # the controllers just rolled out are those of ``previous`` (before the update)
            improved = np.zeros(S, bool)
            for s in range(S):
                if not self.done[s]:
                    h = (self.history[s] + [{"cost": float(cost[s]), "success": float(succ[s])}])[self.start:]
                    improved[s] = bool(h) and best_iteration([x["success"] for x in h], [x["cost"] for x in h]) == len(h) - 1
                    self.selected[s] = self.start + len(h) if improved[s] else self.selected[s]
            if improved.any():
                self.best_state = _freeze(jnp.asarray(~improved), self.best_state, previous)
        state = _freeze(jnp.asarray(self.done), previous, new) if self.done.any() else new
        for s in range(S):
            if self.done[s]:
                continue
            self.history[s].append({"cost": float(cost[s]), "success": float(succ[s]),
                                    **({"rejected": int(rej[s])} if rej[s] > 0 else {})})
            f, c = convergence([h["success"] for h in self.history[s]], [h["cost"] for h in self.history[s]],
                               st.rel_cost_tol, st.window)
            self.first[s], self.conv[s] = f, c
            self.done[s] = c is not None
        now = time.perf_counter()
        dt, self.t = now - self.t, now
        if self.progress:
            self.progress(f"    iteration {i + 1}: cost {np.array2string(cost, precision=4)}, sample success "
                          f"{np.array2string(succ, precision=2)}, {dt:.1f} s" + (" (incl. compile)" if i == 0 else "")
                          + (f", runaway samples left out {rej.astype(int).tolist()}" if rej.any() else ""))
        return state, bool(self.done.all())


def train_seeds(job, settings: Settings, progress: Callable[[str], None] | None = None) -> dict:
    """Train ``settings.seeds`` seeds of ``job`` at once through ``vicjax.run.train_loop`` (in
    memory), each until convergence or the budget.

    Seed ``s`` of a cell computes what ``vicjax-train --seed s`` with the cell's options does
    until it converges; from then on its state is frozen.

    Returns:
      ``{"state": batched state [S, ...], "history": [S][I] {"cost", "success"} (and
      "rejected", the samples left out, where ``--reject-outliers`` left any out),
      "first_success": [S], "converged": [S], "iterations_run": [S], "selected": [S],
      "train_s", "first_step_s"}`` (``first_step_s`` includes compilation). With
      ``settings.select == "best"`` each seed's ``state`` is the one whose controllers were
      rolled out at its ``vicjax.stats.best_iteration`` (the state before that iteration's update;
      from the second iteration on where a network is trained, whose initial state holds it
      untrained) and ``selected`` that iteration (1-based); with ``"last"``, the final state and ``None``.
    """
    # asynchronous XLA:CPU dispatch intermittently deadlocked a train step here (a global
    # setting; no effect on GPUs)
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    S = settings.seeds
    mesh = sharding.mesh_for_batch(settings.devices, S) if job.step is not None else None
    t0 = time.perf_counter()
    # a network is trained from iteration 0 on: checkpoint 0's (the initial state's) is untrained
    conv = _Convergence(settings, progress, start=1 if getattr(job, "has_network", False) else 0)
    iterations = settings.iterations if job.step is not None else 0
    result = train_loop(None, job.init, job.step, seed=settings.seed, iterations=iterations, seeds=S, mesh=mesh,
                        after_step=conv)
    best = settings.select == "best" and conv.best_state is not None
    state = conv.best_state if best else result.state
    jax.block_until_ready(state)
    return {"state": state, "history": conv.history, "first_success": conv.first, "converged": conv.conv,
            "iterations_run": [len(h) for h in conv.history], "selected": conv.selected,
            "train_s": time.perf_counter() - t0, "first_step_s": result.rows[0]["wall_s"] if result.rows else None}


# ------------------------------------------------------------------------------ evaluation


def _seed(tree, s):
    return jax.tree.map(lambda a: a[s], tree)


def make_evaluator(job, state, which: str, trials: int, tell_controller: bool = False,
                   inputs_cache: dict | None = None):
    """A compiled evaluator of one trained cell: ``evaluate(offset_m, seed) -> [S] successes``.

    ``tell_controller``: how a trial's plate offset reaches the condition: ``False``,
    :func:`moved_condition` (only the plate moves); ``True``, ``job.eval_condition(...,
    tell_controller=True)`` (a fresh condition for the moved plate, IK re-solved per trial
    on the host).

    ``state`` carries a seed axis ``S``. All seeds and trials run in one vmapped call,
    compiled ahead of time once (the first call, or ``evaluate.compile(offset_m, seed)``;
    every offset reuses it). Trial ``j`` of seed ``s`` has its own key and, with an offset,
    direction (from ``fold_in(key(seed), s)``): distinct across seeds (so the ``S * trials``
    pooled trials are distinct trials, also for a plan that ignores the seed), the same for
    every policy and cell (paired comparisons).

    ``inputs_cache``: a dict shared by the evaluators of one trained state (the rows of a
    cell): the trials' keys and conditions of an ``(offset_m, seed)`` are made once (with
    ``tell_controller`` that is ``S * trials`` host IK solves) and reused by every row.
    ``evaluate.compile`` may run in a thread, beside other rows' compiles; fill the cache
    first (``evaluate.inputs(offset_m, seed)``), as :func:`run_cell` does.
    """
    S = jax.tree.leaves(state)[0].shape[0]
    policy_fn, _ = job.policy(_seed(state, 0), which)
    params = jax.tree.map(lambda *xs: jnp.stack(xs), *[job.policy(_seed(state, s), which)[1] for s in range(S)])
    nominal = jax.tree.map(lambda a: a[0, 0], state.conditions)
    state0 = _seed(state, 0)
    env = job.env
    cache = {} if inputs_cache is None else inputs_cache
    exe = []

    def condition(o):
        if tell_controller:
            return job.eval_condition(state0, o, tell_controller=True)
        return moved_condition(job, nominal, o)

    def run(p, keys, conds):
        # a goal-relative controller is bound to each trial's goal (job.retarget; a no-op otherwise)
        one = lambda pp, k, c: env.rollout(policy_fn, job.retarget(pp, c), k, 1, c, noise_scale=0.0).success[0]  # noqa: E731
        return jax.vmap(lambda pp, ks, cs: jax.vmap(lambda k, c: one(pp, k, c))(ks, cs))(p, keys, conds)

    def inputs(offset_m: float, seed: int):
        """``(keys [S, trials], conds [S, trials, ...])`` of the trials at ``offset_m`` (cached)."""
        key = (float(offset_m), int(seed), S, int(trials), bool(tell_controller))
        if key not in cache:
            keys, conds = [], []
            for s in range(S):
                kdir, ktrial = jax.random.split(jax.random.fold_in(jax.random.key(seed), s))
                angles = np.asarray(jax.random.uniform(kdir, (trials,), minval=0.0, maxval=2 * math.pi))
                offs = offset_m * np.stack([np.cos(angles), np.sin(angles), np.zeros(trials)], 1)
                conds.append(jax.tree.map(lambda *xs: jnp.stack(xs), *[condition(o) for o in offs]))
                keys.append(jax.random.split(ktrial, trials))
            cache[key] = (jnp.stack(keys), jax.tree.map(lambda *xs: jnp.stack(xs), *conds))
        return cache[key]

    def compiled(offset_m: float = 0.0, seed: int = 0):
        """Compile the evaluation program (once) for the shapes of these trials."""
        if not exe:
            keys, conds = inputs(offset_m, seed)
            exe.append(jax.jit(run).lower(params, keys, conds).compile())
        return exe[0]

    def evaluate(offset_m: float, seed: int):
        keys, conds = inputs(offset_m, seed)
        succ = np.asarray(compiled(offset_m, seed)(params, keys, conds))  # [S, trials]
        return succ.sum(1).astype(int)

    evaluate.inputs = inputs
    evaluate.compile = compiled
    return evaluate


# ------------------------------------------------------------------------------ cells


def _cell_record(kind, task, method, policy, settings, train, per_seed_eval, offsets, t_eval, conditions=1,
                 controller_told=False):
    S = settings.seeds
    rec = {"table": kind, "task": task, "method": method, "policy": policy, "conditions": conditions,
           "controller_told": bool(controller_told),
           "seeds": list(range(settings.seed, settings.seed + S)), "trials_per_seed": settings.trials,
           "first_success": train["first_success"], "converged": train["converged"],
           "iterations_run": train["iterations_run"], "history": train["history"],
           "selected": train["selected"],
           "train_s": train["train_s"], "first_step_s": train["first_step_s"], "eval_s": t_eval,
           "eval": {}}
    for off, succ in zip(offsets, per_seed_eval):
        per = [{"seed": settings.seed + s, "successes": int(succ[s]), "trials": settings.trials} for s in range(S)]
        rec["eval"][f"{off:g}"] = {"offset_m": off, **pooled(per), "per_seed": per}
    rec["wall_s"] = rec["train_s"] + t_eval
    return rec


def cell_search(settings: Settings, method: str) -> str | None:
    """``settings.search`` for a cell of ``method``: it applies to the operational-space
    methods (ours) only; the kinematic and torque baselines have no wrench to add it to."""
    return settings.search if C.METHOD_CONTROL[method][0] == "opspace" else None


def cell_action_limit(settings: Settings, method: str) -> tuple | None:
    """``settings.action_limit`` for a cell of ``method``: a commanded-wrench limit, so it
    applies to the operational-space methods (ours) only."""
    return settings.action_limit if C.METHOD_CONTROL[method][0] == "opspace" else None


def run_cell(kind: str, task: str, method: str, policy: str, settings: Settings, offsets: Sequence[float],
             conditions: int = 1, progress: Callable[[str], None] | None = None, evaluate_policies=None) -> list[dict]:
    """Train one cell (all seeds at once) and evaluate it at ``offsets`` (m).

    ``evaluate_policies``: which controllers of the trained state to evaluate (default:
    ``[policy]``; ``"lg"`` evaluates the local controller of condition 0, anything else the
    network): Table II's network and iLQG rows are one training run, as in the paper. The
    rows share their trials (:func:`make_evaluator`'s ``inputs_cache``) and their programs
    compile at once, in threads; a row's ``eval_s`` includes that shared compile.

    Returns:
      one record per evaluated policy (see ``_cell_record``).
    """
    say = progress or (lambda s: None)
    job = jobs.build_job(cell_config(settings, task, method, policy, conditions))
    say(f"  [{kind}] {task} / {method} / {policy}" + (f" / {conditions} conditions" if conditions > 1 else "")
        + f": training {settings.seeds} seeds (<= {settings.iterations} iterations)")
    train = train_seeds(job, settings, progress)
    out = []
    told = settings.table2_tell_controller and kind in ("table2", "beyond")
    rows, cache = list(evaluate_policies or [policy]), {}
    t0 = time.perf_counter()
    evs = [make_evaluator(job, train["state"], "lg" if which == "lg" or method == "kinematic" else "nn",
                          settings.trials, tell_controller=told, inputs_cache=cache) for which in rows]
    if len(evs) > 1:  # the rows' programs compile at once (XLA compiles outside the GIL), on shared trials
        evs[0].inputs(offsets[0], settings.eval_seed)
        with concurrent.futures.ThreadPoolExecutor(len(evs)) as pool:
            list(pool.map(lambda ev: ev.compile(offsets[0], settings.eval_seed), evs))
    t_shared = time.perf_counter() - t0
    for which, ev in zip(rows, evs):
        t0 = time.perf_counter()
        results = [ev(off, settings.eval_seed) for off in offsets]
        t_eval = t_shared + time.perf_counter() - t0  # a row's evaluation time includes the shared compile
        rec = _cell_record(kind, task, method, which, settings, train, results, list(offsets), t_eval, conditions,
                           controller_told=told)
        rates = ", ".join(f"{o * 100:g} cm: {rec['eval'][f'{o:g}']['successes']}/{rec['eval'][f'{o:g}']['trials']}"
                          for o in offsets)
        say(f"    -> {rates}; train {train['train_s']:.1f} s, eval {t_eval:.1f} s")
        out.append(rec)
    return out


def cell_id(rec: dict) -> str:
    """The key that names one results cell: ``"table:task:method:policy:conditions"`` (resume matches on it)."""
    return f"{rec['table']}:{rec['task']}:{rec['method']}:{rec['policy']}:{rec['conditions']}"


def planned_cells(settings: Settings) -> list[tuple]:
    """Every training run ``settings`` makes, in order.

    Returns:
      ``(table, task, method, train_policy, conditions, offsets, eval_policies)`` tuples.
      Table II's iLQG row is, as in the paper, the local controller the network was trained
      with: the ``nn`` run is evaluated as ``nn`` and as ``lg`` (one training run, two rows).
    """
    cells = [("table1", t, m, "lg" if m == "kinematic" else settings.table1_policy, 1, (0.0,),
              ("lg" if m == "kinematic" else settings.table1_policy,))
             for t in settings.tasks for m in settings.methods]
    offs2 = tuple(dict.fromkeys((0.0,) + tuple(settings.offsets)))
    if settings.table2:
        pols = settings.table2_policies
        if "nn" in pols:
            cells.append(("table2", settings.table2_task, "opspace", "nn", 1, offs2,
                          tuple(p for p in ("nn", "lg") if p in pols)))
        elif "lg" in pols:
            cells.append(("table2", settings.table2_task, "opspace", "lg", 1, offs2, ("lg",)))
        if "nn-ft-first" in pols:
            cells.append(("table2", settings.table2_task, "opspace", "nn-ft-first", 1, offs2, ("nn-ft-first",)))
    if settings.beyond:
        offs = tuple(dict.fromkeys(offs2 + tuple(settings.beyond_offsets)))
        cells.append(("beyond", settings.table2_task, "opspace", "nn", settings.beyond_conditions, offs, ("nn", "lg")))
    return cells


FULL = Settings()
"""The paper's protocol with 3 seeds x 100 mean-action trials per cell: 5 x 4 Table I cells, Table II, beyond."""

REDUCED = Settings(tasks=("peg",), methods=("kinematic", "opspace"), seeds=2, trials=16, iterations=2,
                   table2=False, beyond=False, action_weight=1e-4, search="twist")
"""The CI-sized setting: task 1 (``peg``), ours against kinematics only, 2 seeds x 16
trials, 2 iterations, with the settings of the published Table I ``peg`` cell of ours
(``benchmarks/RESULTS.md``: trained as a residual on the task's scripted press-and-search
strategy, ``search="twist"``, cost action weight 1e-4; the kinematics-only baseline has no
wrench to add it to and does not use the cost). On the 2-core CI CPU: ours 32/32 against
kinematics only 21/32, 5-6 minutes from an empty compilation cache
(``tests/test_experiments_peg.py`` runs it). Without the search (3 iterations) ours gives
about 30/32, a 95% interval that touches kinematics only's."""


def cell_key(cell: tuple) -> str:
    """``"table:task:method:train_policy:conditions"`` of a ``planned_cells`` tuple (the
    ``group`` of its records; what ``--cells`` of the command line takes)."""
    table, task, method, policy, conds = cell[:5]
    return f"{table}:{task}:{method}:{policy}:{conds}"


def select_cells(settings: Settings, only: Sequence[str] | None = None) -> list[tuple]:
    """``planned_cells(settings)``, restricted to the keys ``only`` (``None``: all).

    Raises:
      ValueError: a key of ``only`` is not planned by ``settings`` (the message lists the
        planned keys).
    """
    cells = planned_cells(settings)
    if only is None:
        return cells
    keys = [cell_key(c) for c in cells]
    unknown = [k for k in only if k not in keys]
    if unknown:
        raise ValueError(f"cells {', '.join(map(repr, unknown))} are not planned by these settings; "
                         f"planned: {', '.join(keys)}")
    return [c for c, k in zip(cells, keys) if k in set(only)]


def merge_results(settings: Settings, parts: Sequence[dict], total_s: float | None = None,
                  workers: int | None = None) -> dict:
    """One results dict from the results of runs that each made some of ``settings``' cells.

    Used by ``benchmarks/experiments.py --workers N`` (one process per cell). Records keep
    their own ``machine``, ``wall_s`` and ``cell_wall_s``; cells come in ``planned_cells``
    order, each taken from the first part that has it. A part made with other settings is an
    error (its cells would not belong to these tables).

    Args:
      settings: the settings every part was run with.
      parts: results dicts (``run_experiments`` / ``load_results``).
      total_s: wall time of the whole parallel run (kept as ``total_s``).
      workers: how many ran at once (kept as ``workers``).

    Returns:
      a results dict like ``run_experiments``'s; cells no part has are simply absent
      (``results_markdown`` shows them as "not run").
    """
    settings_d = settings_to_dict(settings)
    groups: dict[str, list] = {}
    started = []
    for i, part in enumerate(parts):
        if part.get("format") != RESULTS_FORMAT:
            raise ValueError(f"part {i}: not a vicjax experiments results dict (format {part.get('format')!r})")
        if not same_settings(part.get("settings"), settings):
            diff = sorted(k for k in settings_d if part.get("settings", {}).get(k) != settings_d[k])
            raise ValueError(f"part {i} was run with other settings (differ in: {', '.join(diff)})")
        started.append(part.get("started", ""))
        mine: dict[str, list] = {}
        for c in part.get("cells", []):
            mine.setdefault(c.get("group", cell_id(c)), []).append(c)
        for g, recs in mine.items():
            groups.setdefault(g, recs)  # the first part with a cell gives all its records
    cells = [c for cell in planned_cells(settings) for c in groups.get(cell_key(cell), [])]
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    out = {"format": RESULTS_FORMAT, "settings": settings_d,
           "machine": parts[0].get("machine") if parts else machine(),
           "started": min((s for s in started if s), default=now), "cells": cells}
    if total_s is not None:
        out["total_s"] = float(total_s)
    if workers is not None:
        out["workers"] = int(workers)
    return out


def run_experiments(settings: Settings, progress: Callable[[str], None] | None = print,
                    previous: dict | None = None, on_cell: Callable[[dict], None] | None = None,
                    only: Sequence[str] | None = None) -> dict:
    """Run every planned cell (skipping those already in ``previous`` with the same settings).

    Args:
      settings: what to run.
      progress: called with progress lines.
      previous: an earlier results dict (to resume a run cut off by a time limit).
      on_cell: called with the results dict after every cell (write it to disk there).
      only: run only these cell keys (``cell_key``; ``None``: every planned cell).

    Returns:
      ``{"format", "settings", "machine", "started", "cells": [record, ...]}``.
    """
    say = progress or (lambda s: None)
    settings_d = settings_to_dict(settings)
    results = {"format": RESULTS_FORMAT, "settings": settings_d, "machine": machine(),
               "started": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "cells": []}
    done: dict[str, list] = {}
    if previous and same_settings(previous.get("settings"), settings):
        for c in previous.get("cells", []):
            done.setdefault(c.get("group", cell_id(c)), []).append(c)
        results["started"] = previous.get("started", results["started"])
    elif previous:
        say("  (previous results were made with other settings: not reused)")
    cells = select_cells(settings, only)
    t_all = time.perf_counter()
    say(f"{len(cells)} cells on {results['machine']['device_kind']} ({results['machine']['platform']})")
    for n, (table, task, method, policy, conds, offsets, evals) in enumerate(cells, 1):
        key = cell_key((table, task, method, policy, conds))
        if key in done:
            results["cells"] += done[key]
            say(f"  [{n}/{len(cells)}] {key}: done earlier, kept")
            continue
        t0 = time.perf_counter()
        say(f"[{n}/{len(cells)}] {key} ({time.perf_counter() - t_all:.0f} s so far)")
        recs = run_cell(table, task, method, policy, settings, offsets, conds, progress, list(evals))
        for r in recs:
            r.update(group=key, train_policy=policy, cell_wall_s=time.perf_counter() - t0,
                     machine=results["machine"]["device_kind"])
        results["cells"] += recs
        if on_cell:
            on_cell(results)
    results["total_s"] = time.perf_counter() - t_all
    return results


# ------------------------------------------------------------------------------ tables


def _fmt_rate(e: dict | None) -> str:
    if e is None:
        return "not run"
    lo, hi = e["ci95"]
    return f"{100 * e['success_rate']:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] ({e['successes']}/{e['trials']})"


def _fmt_iters(v: Sequence[int | None], budget: int) -> str:
    return "/".join("-" if x is None else str(x) for x in v) if v else "-"


def _fmt_runaways(cell: dict) -> str:
    """Per seed, the 1-based iterations of ``cell``'s training history that ran away
    (``vicjax.stats.runaway_iterations``), ``'-'`` for none: ``'-/10/7'``."""
    hist = cell.get("history") or []
    return "/".join(",".join(str(t + 1) for t in runaway_iterations([h["cost"] for h in seed])) or "-"
                    for seed in hist) or "-"


def _runaway_words() -> str:
    """What the tables' runaways column means (the factor from ``vicjax.stats.RUNAWAY_FACTOR``)."""
    return (f"runaways: the iterations whose samples cost over {RUNAWAY_FACTOR:g} times the seed's median so far "
            "(`vicjax.stats.runaway_iterations`; '-': none)")



def _find(results: dict, table: str, task: str, method: str, policy: str | None = None, conditions: int = 1):
    for c in results["cells"]:
        if (c["table"], c["task"], c["method"], c["conditions"]) == (table, task, method, conditions) and (
                policy is None or c["policy"] == policy):
            return c
    return None


def _sci(v: float) -> str:
    """``1e-3`` style (one significant digit as written in the docs), e.g. ``_sci(0.001) == '1e-3'``."""
    m, e = f"{v:.0e}".split("e")
    return f"{m}e{int(e)}"


_ACTION_REF_WORDS = {"init": "the initial controller's action (preload)", "zero": "zero"}


def _limit_words(limit) -> str:
    """``(F, F, F, M, M, M)`` -> ``'F N / M N m'``; other wrench limits listed."""
    lim = C.wrench_limit(limit, "action_limit")
    if len(set(lim[:3])) == 1 and len(set(lim[3:])) == 1:
        return f"{lim[0]:g} N / {lim[3]:g} N m"
    return "(" + ", ".join(f"{v:g}" for v in lim) + ") N, N m"


def results_markdown(results: dict, title: str | None = None) -> str:
    """Markdown tables of one results dict (Table I, Table II, beyond), paper numbers side by side."""
    st, mach = results["settings"], results["machine"]
    lines = []
    if title:
        lines += [f"### {title}", ""]
    lines += [f"Machine: {mach['device_kind']} ({mach['platform']}, {mach['devices']} device(s), "
              f"{mach['host_cpus']} host CPUs{'; ' + mach['cpu'] if mach.get('cpu') else ''}), JAX {mach['jax']}"
              f"{', MuJoCo ' + mach['mujoco'] if mach.get('mujoco') else ''}; started {results.get('started', '?')}; "
              + (f"total {results['total_s']:.0f} s." if "total_s" in results
                 else "the run did not finish (cells written so far)."),
              f"Settings: {st['seeds']} seeds x {st['trials']} mean-action trials per cell, <= {st['iterations']} "
              f"iterations x {st['rollouts']} rollouts; convergence = 100% sample success and < "
              f"{100 * st['rel_cost_tol']:g}% cost change over {st['window']} iterations"
              + (f"; cost action weight {st['action_weight']:g} (default {_sci(CostConfig().action_weight)})" if st.get("action_weight") is not None
                 else "")
              + (f"; action penalty measured from {_ACTION_REF_WORDS.get(st['action_ref'], st['action_ref'])}"
                 f" (default {CostConfig().action_ref})" if st.get("action_ref") is not None else "")
              + (f"; cost points {st['cost_points']} (default {CostConfig().points})" if st.get("cost_points") is not None else "")
              + (f"; square / mesh under the {settings_from_dict(st).protocol} reset protocol"
                 if {"square", "mesh"} & set(st.get("tasks", ())) else "")
              + ("; ours trained as a residual on the task's scripted press-and-search strategy (search "
                 f"{st['search']})" if st.get("search") is not None else "")
              + ("; learned controllers act on the state relative to the goal (goal-relative)" if st.get("goal_relative") else "")
              + (f"; ours' commanded wrench limited to {_limit_words(st['action_limit'])}"
                 if st.get("action_limit") is not None else "")
              + (f"; physics Newton solver capped at {st['solver_iterations']} iterations per step (the scenes' "
                 "own: 6)" if st.get("solver_iterations") is not None else "")
              + (f"; training samples costing over {st['reject_outliers']:g}x their iteration's median left out of "
                 "what it learns from (reject outliers)" if st.get("reject_outliers") else "")
              + ("; each seed evaluated with the controllers of its best training iteration (select best: highest "
                 "sample success, then lowest sample cost)" if st.get("select", "last") == "best" else "")
              + ". Rates are pooled over "
              "seeds with Wilson 95% intervals; 'seeds' lists the per-seed rates.", ""]
    has = {k: any(c["table"] == k for c in results["cells"]) for k in ("table1", "table2", "beyond")}
    if (st["tasks"] and st["methods"]) or has["table1"]:
        lines += _table1_lines(results, st)
    else:
        lines += ["(Table I: not in these settings.)"]
    offs = tuple(dict.fromkeys((0.0,) + tuple(st["offsets"])))
    skipped = [name for k, name, on in (("table2", "Table II", st["table2"]), ("beyond", "beyond the paper", st["beyond"]))
               if not on and not has[k]]
    if skipped:
        lines += ["", f"({' and '.join(skipped)}: not in these settings.)"]
    if st["table2"] or has["table2"]:
        lines += _table2_lines(results, st, offs)
    if st["beyond"] or has["beyond"]:
        lines += _beyond_lines(results, st, offs)
    return "\n".join(lines) + "\n"


def _table1_lines(results: dict, st: dict) -> list[str]:
    lines = []
    tasks = list(TABLE1_TASKS) + [t for t in st["tasks"] if t not in TABLE1_TASKS]
    lines += ["**Table I** (success rate [95% CI] (successes/trials); paper: real robot, 5 trials)", "",
              "| method | " + " | ".join(f"task {i + 1} `{t}`" if t in TABLE1_TASKS else f"`{t}` (test system)"
                                   for i, t in enumerate(tasks)) + " |",
              "|---|" + "---|" * len(tasks)]
    for m in TABLE1_METHODS:
        row = []
        for i, t in enumerate(tasks):
            c = _find(results, "table1", t, m)
            paper = "%d/%d" % PAPER_TABLE1[m][i] if t in TABLE1_TASKS else "-"
            if c is None:
                reason = ("not in these settings" if (t not in st["tasks"] or m not in st["methods"])
                          else "the run was cut off before this cell")
                row.append(f"not run ({reason}); paper {paper}")
            else:
                e = c["eval"]["0"]
                seeds = ", ".join(f"{100 * r:.0f}" for r in e["seed_rates"])
                row.append(f"{_fmt_rate(e)}; seeds {seeds}%; paper {paper}")
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(row) + " |")
    lines += ["", "Iterations to first successful training sample / to convergence, per seed ('-': not reached "
              f"within {st['iterations']}), {_runaway_words()}, training wall time (incl. compile) and evaluation time:", "",
              "| method | task | first success | convergence | runaways | train s | eval s | cell s |",
              "|---|---|---|---|---|---|---|---|"]
    for m in TABLE1_METHODS:
        for t in tasks:
            c = _find(results, "table1", t, m)
            if c is None:
                continue
            if m == "kinematic":
                lines.append(f"| {m} | {t} | (nothing learned) | - | - | {c['train_s']:.1f} | {c['eval_s']:.1f} | "
                             f"{c.get('cell_wall_s', c['wall_s']):.1f} |")
                continue
            sel = c.get("selected") or []
            sel = f" (selected: {'/'.join('-' if v is None else str(v) for v in sel)})" if any(v is not None for v in sel) else ""
            lines.append(f"| {m} | {t} | {_fmt_iters(c['first_success'], st['iterations'])} | "
                         f"{_fmt_iters(c['converged'], st['iterations'])}{sel} | {_fmt_runaways(c)} | {c['train_s']:.1f} | "
                         f"{c['eval_s']:.1f} | "
                         f"{c.get('cell_wall_s', c['wall_s']):.1f} |")
    return lines


def _table2_lines(results: dict, st: dict, offs: tuple) -> list[str]:
    lines = []
    lines += ["", f"**Table II** (task `{st['table2_task']}`, trained with the base fixed, base moved in a random "
              "horizontal direction; " + ("the controller is TOLD (IK re-solved for the moved plate: start, position-loop "
              "target and cost target move with it)" if st.get("table2_tell_controller") else "the controller is not told")
              + "; 0 cm = the trained position; the iLQG row is the local controller the network was trained with; "
              + _runaway_words() + ")", "",
              "| policy | " + " | ".join(f"{o * 100:g} cm" for o in offs) + " | first success | convergence | runaways | cell s |",
              "|---|" + "---|" * (len(offs) + 4)]
    for p in TABLE2_POLICIES:
        c = _find(results, "table2", st["table2_task"], "opspace", p)
        paper = PAPER_TABLE2[p]
        cells = []
        for j, o in enumerate(offs):
            pp = ("%d/%d" % paper[PAPER_TABLE2_OFFSETS.index(o)]) if o in PAPER_TABLE2_OFFSETS else "-"
            e = None if c is None else c["eval"].get(f"{o:g}")
            cells.append(("not run" + ("" if st["table2"] else " (table2 off in these settings)") if e is None
                          else _fmt_rate(e)) + f"; paper {pp}")
        tail = ("- | - | - | -" if c is None else f"{_fmt_iters(c['first_success'], 0)} | {_fmt_iters(c['converged'], 0)} | "
                f"{_fmt_runaways(c)} | {c.get('cell_wall_s', c['wall_s']):.1f}")
        lines.append(f"| {POLICY_LABELS[p]} | " + " | ".join(cells) + f" | {tail} |")
    return lines


def _beyond_lines(results: dict, st: dict, offs: tuple) -> list[str]:
    lines = []
    boffs = tuple(dict.fromkeys(tuple(offs) + tuple(st["beyond_offsets"])))
    lines += ["", f"**Beyond the paper**: task `{st['table2_task']}`, trained on {st['beyond_conditions']} base "
              f"positions at once (nominal + a 2 cm circle; {_runaway_words()})", "",
              "| policy | " + " | ".join(f"{o * 100:g} cm" for o in boffs) + " | runaways | cell s |",
              "|---|" + "---|" * (len(boffs) + 2)]
    for p in ("lg", "nn"):
        c = _find(results, "beyond", st["table2_task"], "opspace", p, st["beyond_conditions"])
        if c is None:
            lines.append(f"| {POLICY_LABELS[p]} | " + " | ".join(
                "not run" + ("" if st["beyond"] else " (beyond off in these settings)") for _ in boffs) + " | - | - |")
            continue
        lines.append(f"| {POLICY_LABELS[p]} | " + " | ".join(_fmt_rate(c["eval"].get(f"{o:g}")) for o in boffs)
                     + f" | {_fmt_runaways(c)} | {c.get('cell_wall_s', c['wall_s']):.1f} |")
    return lines


def write_results(results: dict, out: str | os.PathLike) -> tuple[Path, Path]:
    """Write ``out/results.json`` and ``out/results.md`` (atomic JSON)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    js = out / "results.json"
    write_json_atomic(js, to_jsonable(results))
    md = out / "results.md"
    md.write_text(results_markdown(results))
    return js, md


def load_results(path: str | os.PathLike) -> dict:
    """Read a ``results.json`` written by ``write_results``."""
    with open(path) as f:
        res = json.load(f)
    if res.get("format") != RESULTS_FORMAT:
        raise ValueError(f"{path}: not a vicjax experiments results file (format {res.get('format')!r})")
    return res


def _pooled_eval(found: Sequence[tuple[int, dict]], offset: str) -> tuple[dict | None, list[int]]:
    """Pool one offset's evaluation over ``(section number, cell)`` pairs (Wilson interval)."""
    parts = [(i, c["eval"][offset]) for i, c in found if offset in c["eval"]]
    if not parts:
        return None, []
    return pooled([e for _, e in parts]), [i for i, _ in parts]


def _refs(ids: Sequence[int]) -> str:
    return "§" + "+".join(str(i) for i in ids)


def _summary_cell(e: dict | None, ids: Sequence[int]) -> str:
    """A summary cell: the pooled rate with its sections, or ``not measured``."""
    return "not measured" if e is None else f"{_fmt_rate(e)} {_refs(ids)}"


def results_summary(sections: Sequence[tuple]) -> str:
    """The headline tables of ``RESULTS.md``: every cell from the first section that measured it.

    Args:
      sections: ``(title, results or None, note[, role])`` in document order (the first that measures a cell gives it)
        (as ``results_document`` takes them). ``role`` is ``None`` (the default: a candidate
        for the summary), ``"pool"`` (the previous section's protocol with other seeds:
        ``settings`` equal but for ``seed``, checked; its cells are pooled with that
        section's) or ``"variant"`` (an ablation or a variant other than the headline
        configuration: left out of the summary, kept in the document).

    Returns:
      Markdown: a Table I grid (per cell the first section that measured it, numbered ``§i``
      as in ``results_document``), a Table II grid (the first told and not-told sections)
      and the first beyond-the-paper section, each rate with its Wilson 95% interval.

    Raises:
      ValueError: a pooled section's settings differ from the previous section's beyond the
        seed, or a role is unknown.
    """
    groups: list[list[tuple[int, dict]]] = []  # sections pooled together, in order
    variants: list[int] = []
    for i, sec in enumerate(sections, 1):
        res = sec[1]
        role = sec[3] if len(sec) > 3 else None
        if role not in SECTION_ROLES:
            raise ValueError(f"section {i} ({sec[0]!r}): role must be one of {SECTION_ROLES}, got {role!r}")
        if role == "variant":
            variants.append(i)
        elif role == "pool":
            # the previous section must be in the last group (it has results and is no variant)
            if res is None or not groups or groups[-1][-1][0] != i - 1:
                raise ValueError(f"section {i} ({sec[0]!r}) is pooled with the previous one, but one of them has no "
                                 "results or the previous one is a variant")
            # fields added since a file was written take their defaults (same_settings)
            prev, cur = (settings_to_dict(settings_from_dict(g)) for g in (groups[-1][0][1]["settings"], res["settings"]))
            diff = sorted(k for k in set(prev) | set(cur) if k != "seed" and prev.get(k) != cur.get(k))
            if diff:
                raise ValueError(f"section {i} ({sec[0]!r}) is pooled with the previous one but its settings differ "
                                 f"in {', '.join(diff)}; only the seed may differ")
            if res["settings"].get("seed") == prev.get("seed"):
                raise ValueError(f"section {i} ({sec[0]!r}) is pooled with the previous one but has the same seed")
            groups[-1].append((i, res))
        elif res is not None:
            groups.append([(i, res)])

    def first(table, task, method, policy=None, conditions=1, when=lambda res: True):
        """``(section, cell)`` pairs of the first group that measured the cell (``[]`` if none)."""
        for g in groups:
            found = [(i, c) for i, r in g if when(r) and (c := _find(r, table, task, method, policy, conditions))]
            if found:
                return found
        return []

    lines = ["## Summary: every cell from the first section that measured it", "",
             "Each cell comes from the first section (below, numbered) that measured it, pooled over the seeds of "
             "sections that repeat one protocol; sections of variants and ablations ("
             + (", ".join(f"§{i}" for i in variants) or "none") + ") are left out. Settings differ between cells (see each section). Success rate "
             "[95% CI] (successes/trials) with the mean action; paper: real robot.", "",
             "**Table I** (targets: ours >= 95% on every task within 10 iterations)", "",
             "| method | " + " | ".join(f"task {i + 1} `{t}`" for i, t in enumerate(TABLE1_TASKS)) + " |",
             "|---|" + "---|" * len(TABLE1_TASKS)]
    for m in TABLE1_METHODS:
        row = []
        for j, t in enumerate(TABLE1_TASKS):
            found = first("table1", t, m)
            e, ids = _pooled_eval(found, "0")
            paper = "paper %d/%d" % PAPER_TABLE1[m][j]
            row.append(f"{_summary_cell(e, ids)}; {paper}")
        lines.append(f"| {METHOD_LABELS[m]} | " + " | ".join(row) + " |")
    lines += ["", "**Table II** (task `gear`, base moved; targets: >= 90% at 1 and 2 cm, >= 80% at 5 cm)", "",
              "| policy | controller | " + " | ".join(f"{o * 100:g} cm" for o in (0.0,) + PAPER_TABLE2_OFFSETS) + " |",
              "|---|---|" + "---|" * (1 + len(PAPER_TABLE2_OFFSETS))]
    for mode in _CONTROLLER_MODES:
        for pol in TABLE2_POLICIES:
            found = first("table2", "gear", "opspace", pol, when=lambda r, mode=mode: _controller_mode(r["settings"]) == mode)
            if not found and mode == _CONTROLLER_MODES[-1]:
                continue  # goal-relative rows only where measured
            cells = []
            for o in (0.0,) + PAPER_TABLE2_OFFSETS:
                e, ids = _pooled_eval(found, f"{o:g}")
                pp = ("; paper %d/%d" % PAPER_TABLE2[pol][PAPER_TABLE2_OFFSETS.index(o)]) if o in PAPER_TABLE2_OFFSETS else ""
                cells.append(_summary_cell(e, ids) + pp)
            lines.append(f"| {POLICY_LABELS[pol]} | {mode} | " + " | ".join(cells) + " |")
    # beyond: the first section of each controller mode
    first_of_mode = {}
    for g in groups:
        mode = _controller_mode(g[0][1]["settings"])
        if mode not in first_of_mode and any(c["table"] == "beyond" for _, r in g for c in r["cells"]):
            first_of_mode[mode] = g
    if first_of_mode:
        modes = [m for m in _CONTROLLER_MODES if m in first_of_mode]
        st = first_of_mode[modes[0]][0][1]["settings"]
        boffs = tuple(dict.fromkeys((0.0,) + tuple(st["offsets"]) + tuple(st["beyond_offsets"])))
        lines += ["", f"**Beyond the paper** (task `{st['table2_task']}`, trained on {st['beyond_conditions']} base "
                  "positions at once)", "",
                  "| policy | controller | " + " | ".join(f"{o * 100:g} cm" for o in boffs) + " |",
                  "|---|---|" + "---|" * len(boffs)]
        for mode in modes:
            g = first_of_mode[mode]
            gst = g[0][1]["settings"]
            for pol in ("lg", "nn"):
                found = [(i, c) for i, r in g
                         if (c := _find(r, "beyond", gst["table2_task"], "opspace", pol, gst["beyond_conditions"]))]
                cells = []
                for o in boffs:
                    e, ids = _pooled_eval(found, f"{o:g}")
                    cells.append(_summary_cell(e, ids))
                lines.append(f"| {POLICY_LABELS[pol]} | {mode} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


_CONTROLLER_MODES = ("not told (paper)", "told", "told, goal-relative")


def _controller_mode(settings: dict) -> str:
    """How a section's Table II / beyond evaluations reach the controller (``_CONTROLLER_MODES``):
    not told, told (absolute state), or told with goal-relative controllers (the same as not
    told when the controller is not told: its goal does not move)."""
    if not settings.get("table2_tell_controller"):
        return _CONTROLLER_MODES[0]
    return _CONTROLLER_MODES[2] if settings.get("goal_relative") else _CONTROLLER_MODES[1]


def results_document(sections: Sequence[tuple]) -> str:
    """The text of ``benchmarks/RESULTS.md``: the summary (``results_summary``), then each
    ``(title, results or None, note[, role])`` section numbered ``§1, §2, ...`` in the given
    order, then a pointer to ``benchmarks/FINDINGS.md`` (what the tables mean)."""
    lines = ["# Table I and Table II in simulation", "",
             "Generated by `bash benchmarks/regenerate_results_md.sh` (`python benchmarks/experiments.py --results-md "
             "benchmarks/RESULTS.md --from TITLE=results.json ...`) from the stored runs in `benchmarks/results/`; "
             "do not edit the tables by hand.", "", results_summary(sections)]
    for i, (title, res, note, *_) in enumerate(sections, 1):
        lines += [f"## §{i} {title}", ""]
        if note:
            lines += [note, ""]
        lines.append(results_markdown(res) if res is not None else "not run.\n")
    lines += ["## What the tables mean", "",
              "The conclusions drawn from these tables, each with the command that shows it, are in "
              "`benchmarks/FINDINGS.md`.", ""]
    return "\n".join(lines)


__all__ = ["CELL_AXES", "FULL", "PAPER_TABLE1", "PAPER_TABLE2", "REDUCED", "Settings", "TABLE1_METHODS", "TABLE1_TASKS",
           "TABLE2_POLICIES", "cell_action_limit", "cell_config", "cell_id", "cell_key", "cell_search", "job_options", "convergence", "load_results", "machine", "make_evaluator",
           "merge_results", "moved_condition", "planned_cells", "pooled", "results_document", "results_markdown",
           "results_summary",
           "run_cell", "run_experiments", "same_settings", "select_cells", "settings_from_dict", "settings_to_dict",
           "train_seeds", "write_results"]
