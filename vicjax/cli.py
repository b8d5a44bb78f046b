"""Command-line entry points: ``vicjax-train``, ``vicjax-eval``, ``vicjax-render`` (tyro + rich).

``vicjax-train`` with no arguments trains the default job (task ``peg``, the paper's method:
the operational-space force controller with iLQG local controllers and the force-aware
network trained by MDGPS, 4 rollouts per iteration) and prints where the results are.
``vicjax-eval DIR`` evaluates a run's policy on randomised trials with its mean action and
prints one JSON line; ``vicjax-render DIR`` writes an MP4 of one rollout.

The options of ``vicjax-train`` are the configuration tree of ``vicjax.config`` (read by tyro);
the job it stands for is assembled by ``vicjax.jobs``; the training loop is ``vicjax.run``, run
directories and checkpoints ``vicjax.rundir``, statistics ``vicjax.stats``, plots
``vicjax.plots``, rendering ``vicjax.render``.
"""

from __future__ import annotations

import os

# jaxlib's CPU LAPACK kernels call SciPy's OpenBLAS, and XLA runs several of them at once
# on its own threads; OpenBLAS's thread server then intermittently deadlocks (seen here: a
# train step never finishing, a thread waiting in OpenBLAS's exec_blas_async_wait, 4 of 10
# runs of the linear job). One BLAS thread per call avoids it. Must precede SciPy's import.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Annotated, Literal, Optional, Union

import tyro


def _prose_help() -> None:
    """Read the options' help texts as wrapped prose.

    tyro keeps a field docstring's line break wherever the next source line starts with a
    non-letter, and the continuation lines of an indented docstring start with spaces; the
    help texts here are paragraphs, so they are dedented (``inspect.cleandoc``) first.
    """
    import inspect

    from tyro import _strings

    keep = getattr(_strings, "remove_single_line_breaks", None)
    if keep is None or getattr(keep, "dedents", False):
        return

    def remove_single_line_breaks(helptext: str) -> str:
        return keep(inspect.cleandoc(helptext))

    remove_single_line_breaks.dedents = True
    _strings.remove_single_line_breaks = remove_single_line_breaks


_prose_help()

import jax
import jax.numpy as jnp
import numpy as np

import vicjax
from vicjax import jobs, plots, render, rundir, run as R, sharding, stats  # none imports MuJoCo (render.select_gl_backend)
from vicjax.config import DistributedConfig, JobConfig, Protocol, to_jsonable

@dataclasses.dataclass
class TrainArgs:
    """Train a controller for one assembly task and save it, with metrics, checkpoints and plots, in a run directory.

    With no arguments: task peg, --method opspace --policy nn (the paper's method), 10 MDGPS
    iterations of 4 rollouts each, seed 0, results under runs/. A run killed at any moment
    continues where it stopped with --resume (same options) and ends exactly as an
    uninterrupted run would.
    """

    job: Annotated[JobConfig, tyro.conf.OmitArgPrefixes, tyro.conf.arg(name="")] = dataclasses.field(
        default_factory=JobConfig)
    out: Optional[Path] = None
    """Run directory (default: runs/<time>-<task>-<method>-<policy>). Must be empty or absent, unless --resume
    or --force."""
    resume: bool = False
    """Continue the run in --out from its last completed iteration; the options must match the saved ones."""
    force: bool = False
    """Overwrite the run in --out (only files a run writes are removed)."""
    keep: int = 3
    """Checkpoints to keep: the latest ones, and besides them each seed's best iteration (vicjax-eval
    --iteration best)."""
    progress: bool = True
    """Show a live progress bar (cost, success rate, KL per iteration)."""
    plots: bool = True
    """Write the plots (training curves, policy_action, ftdata) at the end."""
    distributed: Annotated[DistributedConfig, tyro.conf.OmitArgPrefixes] = dataclasses.field(
        default_factory=DistributedConfig)


@dataclasses.dataclass
class EvalArgs:
    """Evaluate a trained run's policy on randomised trials with its mean action; print one JSON object as the last line.

    The JSON object (also written to DIR/eval-<policy>-<offset>.json) has success_rate, successes,
    trials and a 95% confidence interval (Wilson score interval; per seed too when the run trained
    several seeds). With --base-offset this is the paper's generalisation test (Table II): the base
    plate moves and the controller is not told (--tell-controller: it is).
    """

    dir: tyro.conf.Positional[Path]
    """The run directory written by vicjax-train."""
    trials: int = 100
    """Randomised trials (each draws its own initial joint, grasp and goal errors)."""
    base_offset: float = 0.0
    """Move the base plate (the goal) by this many metres in a horizontal direction (Table II: 0.01, 0.02,
    0.05). The controller is not told (the paper's generalisation test, as benchmarks/experiments.py does
    it): the start, the position loop's target q* and the cost target stay the trained ones; only the
    plate moves."""
    direction: Optional[float] = None
    """Direction of --base-offset in radians in the horizontal plane (default: random per trial)."""
    tell_controller: bool = False
    """Tell the controller where the moved plate is: re-solve IK for it, so the start, q* and the cost target
    follow the plate (an easier test than Table II's; for comparison); a run trained with --goal-relative
    then acts on the state relative to the moved goal."""
    policy: Optional[Literal["lg", "nn"]] = None
    """Evaluate the network (nn) or the local controller of condition 0 (lg). Default: nn where one was trained,
    else lg."""
    seed: int = 1000
    """PRNG seed of the trials (independent of the training seed)."""
    protocol: Optional[Protocol] = None
    """Evaluate under this reset protocol instead of the run's (square, mesh; see vicjax-train --protocol):
    e.g. a run trained with the work piece at any angle, tested where a real reset leaves it. Default: the
    run's."""
    iteration: Union[Literal["last", "best"], int] = "last"
    """Which controllers to evaluate: last (after the last completed iteration), best (those rolled out at the
    training iteration with the highest sample success, then the lowest sample cost, each seed's own, with the
    network trained towards them; from iteration 1 on for the network; a run whose training ran away at its
    end keeps them), or N (after N completed iterations; 0 is the initial controllers and an untrained
    network), where that checkpoint is kept (see vicjax-train --keep)."""
    output: Optional[Path] = None
    """Where to write the JSON (default DIR/eval-<policy>-<offset>cm[-told][-<protocol>][-best|-itN].json; the
    protocol only where --protocol differs from the run's, the iteration only where it is not the last)."""
    video: bool = False
    """Also write an MP4 of the first trial (as vicjax-render does)."""


@dataclasses.dataclass
class RenderArgs:
    """Render one rollout of a trained run's policy (mean action) to an MP4 with MuJoCo's offscreen renderer.

    Uses MUJOCO_GL=egl where it works (GPU, or Mesa's software EGL), else osmesa; says what to install
    when neither works.
    """

    dir: tyro.conf.Positional[Path]
    """The run directory written by vicjax-train."""
    policy: Optional[Literal["lg", "nn"]] = None
    """Policy to render (default: nn where one was trained, else lg)."""
    base_offset: float = 0.0
    """Move the base plate by this many metres; the controller is not told (see vicjax-eval)."""
    direction: float = 0.0
    """Direction of --base-offset in radians."""
    tell_controller: bool = False
    """Re-solve IK for the moved plate, so the controller knows where it is (see vicjax-eval)."""
    seed: int = 1000
    """PRNG seed of the rollout's randomisation."""
    iteration: Union[Literal["last", "best"], int] = "last"
    """Which checkpoint's controllers to render: last, best or N (see vicjax-eval --iteration)."""
    output: Optional[Path] = None
    """MP4 to write (default DIR/rollout-<policy>.mp4)."""
    width: int = 480
    """Frame width in pixels."""
    height: int = 360
    """Frame height in pixels."""


def _fail(prog: str, err: Exception) -> None:
    print(f"{prog}: error: {err}", file=sys.stderr)
    raise SystemExit(1)


def _enable_cache() -> None:
    """JAX's persistent compilation cache (``vicjax.enable_compilation_cache``): a second run skips compiling."""
    vicjax.enable_compilation_cache()


def _default_out(job: JobConfig) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{stamp}-{job.env.task}-{job.env.method}-{job.algorithm.policy}"


# --------------------------------------------------------------------------- vicjax-train


def train_main(argv: list[str] | None = None) -> None:
    """Entry point of ``vicjax-train``."""
    try:
        args = tyro.cli(TrainArgs, args=argv, prog="vicjax-train")
    except ValueError as e:  # vicjax.config.validate: an invalid combination of options
        _fail("vicjax-train", e)
    dist = args.distributed
    try:
        dist.validate()
    except ValueError as e:
        _fail("vicjax-train", e)
    if dist.enabled:
        # before any other JAX call; a process that cannot join within --join-timeout stops with JAX's error
        sharding.initialize_distributed(dist.coordinator, dist.num_processes, dist.process_id,
                                        heartbeat_timeout_s=dist.heartbeat_timeout,
                                        initialization_timeout_s=dist.join_timeout,
                                        shutdown_timeout_s=SHUTDOWN_TIMEOUT_S)
        try:
            _train(args)
        except SystemExit:
            raise  # an error every process met (bad options, a run directory process 0 refused): all stop together
        except BaseException as e:
            import traceback

            traceback.print_exc()
            if sharding.failed_on_every_process(e):
                raise SystemExit(1) from None
            # met by this process alone: stop at once, so that the others' heartbeat check ends them
            # (--heartbeat-timeout) rather than JAX's exit waiting for them
            print(f"vicjax-train: process {dist.process_id} of {dist.num_processes} stopped on the error above (one "
                  "naming a collective or a lost connection means another process of the job died first: see its "
                  f"output); the others stop within --heartbeat-timeout ({dist.heartbeat_timeout} s)",
                  file=sys.stderr, flush=True)
            sys.stdout.flush()
            os._exit(1)
    else:
        _train(args)


SHUTDOWN_TIMEOUT_S = 1800
"""How long a process of a multi-process job that has finished waits at exit for the others (process 0
writes the plots after training): a dead process ends the wait sooner (``--heartbeat-timeout``)."""


def _train(args: TrainArgs) -> None:
    """Train ``args``'s job: on one process, or as this process of a multi-process job (``jax.distributed``
    initialised), where process 0 alone writes the run directory and prints the results."""
    _enable_cache()
    primary = sharding.is_primary()
    try:
        if args.keep < 1:
            raise ValueError(f"--keep must be >= 1, got {args.keep}")
        job = jobs.build_job(args.job)
        # every process must run the same programs (and --resume's collectives), or they would wait on each other
        odd = sharding.differing_processes(json.dumps(to_jsonable({"job": job.config, "resume": args.resume}),
                                                      sort_keys=True))
        if odd:
            raise ValueError(f"process(es) {', '.join(map(str, odd))} of the job were started with other job options "
                             "(or --resume) than process 0: start every process with the same options (--out, --force, "
                             "--keep, --plots and --progress are process 0's)")
        tr = args.job.train
        batch = tr.seeds if tr.seeds > 1 else args.job.env.conditions
        mesh = sharding.mesh_for_batch(tr.devices, batch) if job.step is not None else None
        if job.step is None and jax.process_count() > 1:
            raise ValueError(f"--method {args.job.env.method} learns nothing, so it has nothing to split over "
                             "several processes: run it as one process (without --coordinator)")
        out = args.out or _default_out(args.job)
        run = sharding.primary_first(
            lambda: rundir.prepare_run_dir(out, job.config, resume=args.resume, force=args.force,
                                           resume_may_change=("iterations", "devices")),
            "prepare the run directory")
    except (ValueError, rundir.RunError, sharding.PeerError) as e:
        _fail("vicjax-train", e)
    if not primary:  # a process of a multi-process job other than 0: it reads and writes no files
        run = rundir.RunDir(Path(out))
        print(f"vicjax-train: process {jax.process_index()} of {jax.process_count()}: {job.describe()} on "
              f"{sharding.describe(mesh)}; process 0 writes the run directory", flush=True)
    else:
        where = f" on {sharding.describe(mesh)}" if jax.process_count() > 1 else ""
        print(f"vicjax-train: {job.describe()}{where} -> {run.path}", flush=True)
    try:
        result = _train_with_progress(run, job, args, mesh)
    except (rundir.RunError, sharding.PeerError) as e:
        if not sharding.failed_on_every_process(e):
            raise  # this process alone: train_main stops it at once
        _fail("vicjax-train", e)
    rows = result.rows
    if not primary:
        print(f"vicjax-train: process {jax.process_index()}: done, {result.resumed_from + len(rows)} iterations"
              + (f" (resumed after {result.resumed_from})" if result.resumed_from else ""), flush=True)
        return
    plots = _write_plots(run, job, result.state, rows) if args.plots else []
    last = rows[-1] if rows else {}
    print(
        f"vicjax-train: done, {len(rows)} iterations"
        + (f" (resumed after {result.resumed_from})" if result.resumed_from else "")
        + (f"; last: cost {last.get('cost_mean')}, success rate {last.get('success_rate')}" if rows else "")
    )
    print(f"  configuration   {run.config_path}")
    print(f"  metrics         {run.metrics_path}")
    print(f"  checkpoints     {run.checkpoint_path}")
    for p in plots:
        print(f"  plot            {p}")
    best = stats.best_checkpoints(rows, start=1 if job.default_policy() == "nn" else 0)
    if best:
        rates = [stats.row_metric(rows[b], "success_rate")[i] for i, b in enumerate(best)]
        print(f"  best iteration  {'/'.join(map(str, best))} (sample success "
              f"{'/'.join(_fmt(r, '.2f') for r in rates)}): vicjax-eval {run.path} --iteration best")
    print(f"  evaluate with   vicjax-eval {run.path}")
    print(f"  render with     vicjax-render {run.path}")
    print(f"results in {run.path}")


def _fmt(v, spec: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _train_with_progress(run, job, args: TrainArgs, mesh=None):

    iterations = job.config["iterations"]
    seeds = job.config["seeds"] if job.config["seeds"] > 1 else None
    seen: list[dict] = []

    def runaway_lines(row) -> list[str]:
        seen.append(row)
        return [_runaway_words(r, job.config["seed"]) for r in stats.runaway_seeds(seen)]

    if not sharding.is_primary():  # process 0 reports
        return R.train_loop(run, job.init, job.step, seed=job.config["seed"], iterations=iterations, seeds=seeds,
                            resume=args.resume, keep=args.keep, mesh=mesh)
    if not args.progress:
        def report(row):
            print(
                f"iteration {row['iteration']}: cost {_fmt(row.get('cost_mean'), '.4g')}, success "
                f"{_fmt(row.get('success_rate'), '.2f')}, kl {_fmt(row.get('kl'), '.3g')}, {row['wall_s']:.1f} s"
                + _rejected_words(row),
                flush=True,
            )
            for line in runaway_lines(row):
                print(line, flush=True)

        return R.train_loop(run, job.init, job.step, seed=job.config["seed"], iterations=iterations, seeds=seeds,
                            resume=args.resume, keep=args.keep, on_iteration=report, mesh=mesh)

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TextColumn("cost {task.fields[cost]}  success {task.fields[success]}  KL {task.fields[kl]}"),
    )
    with Progress(*columns, transient=False) as progress:
        bar = progress.add_task("training (compiling)", total=iterations, cost="-", success="-", kl="-")

        def update(row):
            progress.update(
                bar, completed=row["iteration"] + 1, description="training",
                cost=_fmt(row.get("cost_mean"), ".4g"), success=_fmt(row.get("success_rate"), ".2f"),
                kl=_fmt(row.get("kl"), ".3g"),
            )
            for line in runaway_lines(row):
                progress.console.print(line, markup=False)

        result = R.train_loop(run, job.init, job.step, seed=job.config["seed"], iterations=iterations, seeds=seeds,
                              resume=args.resume, keep=args.keep, on_iteration=update, mesh=mesh)
        progress.update(bar, completed=iterations, description="training")
    return result


def _rejected_words(row: dict) -> str:
    """``", 1 runaway sample left out"`` for an iteration whose ``rejected`` metric (summed over
    seeds) is positive (``--reject-outliers``), else ``""``."""

    v = stats.row_metric(row, "rejected")
    n = None if v is None else float(np.sum(v))
    if n is None or not np.isfinite(n) or int(round(n)) <= 0:
        return ""
    n = int(round(float(n)))
    return f", {n} runaway sample{'s' if n != 1 else ''} left out"


def _runaway_words(flag: dict, first_seed: int) -> str:
    """The warning line of one ``vicjax.stats.runaway_seeds`` entry."""
    return (f"warning: iteration {flag['iteration']}: seed {first_seed + flag['seed']}'s samples cost "
            f"{flag['cost']:.4g}, {flag['cost'] / flag['median']:.0f}x its median {flag['median']:.3g} so far: a "
            "runaway iteration (the next one usually recovers; the run keeps the controllers of each seed's best "
            "iteration, which vicjax-eval --iteration best evaluates). "
            "Causes and containments: --reject-outliers 10 (keeps it out of what the next controllers learn from), "
            "--solver-iterations 8 (a contact kick), --action-limit (benchmarks/FINDINGS.md, runaway samples)")


def _first_seed(tree, seeds: int):

    return jax.tree.map(lambda x: x[0], tree) if seeds > 1 else tree


def _write_plots(run, job, state, rows) -> list[Path]:
    """Training curves, and the paper's policy_action and ftdata figures from one mean-action rollout."""


    run.plots_path.mkdir(exist_ok=True)
    paths = []
    if rows:
        paths.append(plots.plot_training(rows, run.plots_path / "training.png"))
    state = _first_seed(state, job.config["seeds"])
    which = job.default_policy()
    cond = job.eval_condition(state, np.zeros(3))
    policy_fn, params = job.policy(state, which, cond=cond)
    samples = jax.jit(lambda p, k, c: job.env.rollout(policy_fn, p, k, 8, c, noise_scale=0.0))(
        params, jax.random.key(job.config["seed"] + 777), cond
    )
    success = np.asarray(samples.success)
    i = int(np.argmax(success)) if success.any() else 0
    note = "successful rollout" if success.any() else "no successful rollout among 8 trials; first trial shown"
    mean, var = plots.policy_action_stats(policy_fn, params, samples.x[i], samples.ft[i], job.env.dU)
    paths.append(
        plots.plot_policy_action(mean, var, job.env.dt_control, run.plots_path / "policy_action.png",
                             labels=job.action_labels, title=f"policy action ({which}, {note})")
    )
    paths.append(plots.plot_ftdata(samples.ft[i], job.env.dt_control, run.plots_path / "ftdata.png",
                               title=f"force/torque ({which}, {note})"))
    return paths


# --------------------------------------------------------------------------- vicjax-eval


def load_run(path: Path, iteration: str | int = "last", policy: str | None = None):
    """``(run, job, state, step)`` of the ``vicjax-train`` run directory ``path``: its
    :class:`vicjax.rundir.RunDir`, the job rebuilt from its ``config.json``, the state of a
    checkpoint (with a leading seed axis where the run trained several seeds) and that checkpoint's
    number (completed iterations; with ``"best"`` and several seeds, a list, one per seed).

    Args:
      path: the run directory.
      iteration: ``"last"`` (the latest checkpoint), ``"best"`` (each seed's best training
        iteration from ``metrics.jsonl``, ``vicjax.stats.best_checkpoints``; from iteration 1 on
        for the network, which checkpoint 0 holds untrained) or a checkpoint number.
      policy: the policy to be evaluated (``"nn"`` or ``"lg"``; ``None``: the job's default).

    Raises:
      vicjax.rundir.RunError: ``path`` holds no run, or the checkpoint is not kept or does not restore.
      ValueError: the saved configuration is not one this vicjax builds, or ``iteration`` is none of these.
    """
    run = rundir.RunDir(Path(path))
    config = run.read_config()
    job = jobs.job_from_config(config)
    seeds = config["seeds"] if config["seeds"] > 1 else None
    if iteration == "last":
        step = None
    elif iteration == "best":
        rows = rundir.MetricsLog(run.metrics_path).read()
        best = stats.best_checkpoints(rows, start=1 if (policy or job.default_policy()) == "nn" else 0)
        if not best:
            raise rundir.RunError(f"{run.metrics_path} records no training iteration (with success and cost) to pick "
                                  "the best one from; evaluate --iteration last")
        step = best if seeds else best[0]
    elif isinstance(iteration, (int, np.integer)) and not isinstance(iteration, bool) and iteration >= 0:
        step = int(iteration)
    else:
        raise ValueError(f"iteration must be 'last', 'best' or a checkpoint number >= 0, got {iteration!r}")
    state, step = R.restore_final(run, job.init, seed=config["seed"], seeds=seeds, step=step)
    return run, job, state, step


def _load(prog: str, path: Path, iteration: str | int = "last", policy: str | None = None):
    _enable_cache()

    try:
        return load_run(path, iteration, policy)
    except (ValueError, rundir.RunError) as e:
        _fail(prog, e)


def evaluate(job, state, *, trials: int, base_offset: float, direction: float | None, policy: str, seed: int,
             tell_controller: bool = False) -> dict:
    """Run ``trials`` mean-action trials of one single-seed ``state``; returns a success summary dict.

    Args:
      job, state: the run's job and a trained state without a seed axis.
      trials: number of randomised trials.
      base_offset: plate displacement (m), in direction ``direction`` (radians) or, if ``None``, a random
        horizontal direction per trial.
      policy: ``"nn"`` or ``"lg"``.
      seed: PRNG seed of the trials (directions and the env's trial randomisation).
      tell_controller: see ``vicjax.jobs.Job.eval_condition`` (default: the controller is not told).

    Returns:
      ``vicjax.stats.success_summary`` of the ``[trials]`` successes.
    """


    policy_fn, params = job.policy(state, policy)
    key = jax.random.key(seed)
    kdir, ktrial = jax.random.split(key)
    if direction is None:
        angles = np.asarray(jax.random.uniform(kdir, (trials,), minval=0.0, maxval=2 * math.pi))
    else:
        angles = np.full((trials,), float(direction))
    offsets = base_offset * np.stack([np.cos(angles), np.sin(angles), np.zeros(trials)], 1)
    conds = jax.tree.map(lambda *xs: jnp.stack(xs), *[job.eval_condition(state, o, tell_controller) for o in offsets])

    @jax.jit
    def run_trials(p, keys, cs):
        # a goal-relative controller is bound to each trial's goal (job.retarget; a no-op otherwise)
        return jax.vmap(lambda k, c: job.env.rollout(policy_fn, job.retarget(p, c), k, 1, c,
                                                     noise_scale=0.0).success[0])(keys, cs)

    success = np.asarray(run_trials(params, jax.random.split(ktrial, trials), conds))
    return stats.success_summary(success)


def eval_main(argv: list[str] | None = None) -> None:
    """Entry point of ``vicjax-eval``."""
    args = tyro.cli(EvalArgs, args=argv, prog="vicjax-eval")
    if args.trials < 1:
        _fail("vicjax-eval", ValueError(f"--trials must be >= 1, got {args.trials}"))
    if args.base_offset < 0:
        _fail("vicjax-eval", ValueError(f"--base-offset must be >= 0 metres (use --direction), got {args.base_offset}"))
    if args.video:

        try:
            render.select_gl_backend()  # before anything imports mujoco
        except render.RenderError as e:
            _fail("vicjax-eval", e)
    run, job, state, step = _load("vicjax-eval", args.dir, args.iteration, args.policy)

    which = args.policy or job.default_policy()
    if which == "nn" and not job.has_network:
        _fail("vicjax-eval", ValueError(f"{run.path} trained no network (--policy {job.config['policy']}); use --policy lg"))
    trained_protocol = getattr(job.env, "protocol", None)  # None: the linear test system has none
    if args.protocol is not None and trained_protocol is None:
        _fail("vicjax-eval", ValueError(f"--protocol: the {job.config['task']} task has no reset protocol; only the MJX "
                                        "tasks (peg, gear, square, mesh) have one"))
    protocol = args.protocol or trained_protocol
    if protocol != trained_protocol:
        job = dataclasses.replace(job, env=dataclasses.replace(job.env, protocol=protocol))
    seeds = job.config["seeds"]
    per_seed = []
    for s in range(seeds):
        st = _first_seed(state, 1) if seeds == 1 else jax.tree.map(lambda x, s=s: x[s], state)
        per_seed.append(evaluate(job, st, trials=args.trials, base_offset=args.base_offset, direction=args.direction,
                                 policy=which, seed=args.seed + s, tell_controller=args.tell_controller))
    k = sum(r["successes"] for r in per_seed)
    n = sum(r["trials"] for r in per_seed)
    lo, hi = stats.proportion_ci(k, n)
    result = {
        "success_rate": k / n, "successes": k, "trials": n, "ci95": [lo, hi], "ci_method": "wilson",
        "policy": which, "base_offset_m": args.base_offset, "direction_rad": args.direction,
        "controller_told": args.tell_controller,
        "run": str(run.path), "iterations_trained": step if args.iteration == "last" else _latest_step(run), "checkpoint": step,
        "checkpoint_choice": args.iteration, "task": job.config["task"],
        "method": job.config["method"], "eval_seed": args.seed, "protocol": protocol,
        "trained_protocol": trained_protocol,
    }
    if seeds > 1:
        result["per_seed"] = per_seed
    told = "-told" if args.tell_controller and args.base_offset > 0 else ""
    other = f"-{protocol}" if protocol != trained_protocol else ""
    when = "" if args.iteration == "last" else f"-{args.iteration}" if args.iteration == "best" else f"-it{args.iteration}"
    output = args.output or run.path / f"eval-{which}-{round(args.base_offset * 100, 3):g}cm{told}{other}{when}.json"
    rundir.write_json_atomic(output, result)
    if args.video:
        path = _render(job, state if seeds == 1 else jax.tree.map(lambda x: x[0], state), which,
                       args.base_offset, args.direction or 0.0, args.seed, run.path / f"rollout-{which}.mp4", 480, 360,
                       args.tell_controller)
        print(f"video: {path}", file=sys.stderr)
    print(json.dumps(to_jsonable(result), sort_keys=True))


def _latest_step(run) -> int | None:
    """The number of ``run``'s latest checkpoint (its completed iterations)."""
    ckpt = rundir.Checkpointer(run.checkpoint_path)
    try:
        return ckpt.latest_step()
    finally:
        ckpt.close()


# --------------------------------------------------------------------------- vicjax-render


def _render(job, state, which, base_offset, direction, seed, output, width, height, tell_controller=False) -> Path:


    policy_fn, params = job.policy(state, which)
    offset = base_offset * np.array([math.cos(direction), math.sin(direction), 0.0])
    model, qpos, fps = job.render_trajectory(policy_fn, params, seed, job.eval_condition(state, offset, tell_controller))
    frames = render.render_frames(model, qpos, width=width, height=height)
    return render.write_mp4(frames, output, fps=fps)


def render_main(argv: list[str] | None = None) -> None:
    """Entry point of ``vicjax-render``."""
    args = tyro.cli(RenderArgs, args=argv, prog="vicjax-render")

    try:
        backend = render.select_gl_backend()  # before anything imports mujoco
    except render.RenderError as e:
        _fail("vicjax-render", e)
    run, job, state, _ = _load("vicjax-render", args.dir, args.iteration, args.policy)
    which = args.policy or job.default_policy()
    if job.config["seeds"] > 1:
        state = _first_seed(state, job.config["seeds"])
    try:
        path = _render(job, state, which, args.base_offset, args.direction, args.seed,
                       args.output or run.path / f"rollout-{which}.mp4", args.width, args.height, args.tell_controller)
    except (render.RenderError, ValueError) as e:
        _fail("vicjax-render", e)
    print(f"vicjax-render: wrote {path} (MUJOCO_GL={backend})")


__all__ = ["EvalArgs", "RenderArgs", "TrainArgs", "eval_main", "evaluate", "load_run", "render_main", "train_main"]
