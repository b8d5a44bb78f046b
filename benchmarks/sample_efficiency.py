"""Sample efficiency: MDGPS against brax's model-free PPO and SAC on the same tasks.

Success rate against environment steps and against wall time for

- **MDGPS**: the paper's learner (``vicjax.mdgps``: iLQG on the operational-space wrench, the
  force-aware network, 4 rollouts of ``T`` steps per iteration), trained with
  :func:`vicjax.run.train_loop`; success of its network (mean action);
- **PPO** and **SAC**: ``brax.training.agents.ppo.train`` / ``...sac.train`` on the same task as
  an RL environment (:func:`vicjax.sim.make_rl_env`: the paper's state as observation, the
  operational-space wrench as action, minus the paper's cost as reward), with the settings
  mujoco_playground uses for its manipulation tasks (:data:`PPO_SETTINGS`,
  :data:`SAC_SETTINGS`); success of the deterministic policy over brax's evaluation episodes;

on ``peg`` and ``gear``, several seeds, one device. A trial succeeds when the part reaches the
task's success region (depth, lateral offset, tilt: ``MJXEnv.success``) at some control step of
its ``T`` (the RL environment's ``done``; for MDGPS read from the rollout's tip trajectory), with
the tasks' trial randomisation (grasp, goal error, start posture, F/T noise) on the nominal
condition. Environment steps count control steps (each ``n_substeps`` physics steps) of
training only; wall time is training time, compilation included, evaluation excluded. MDGPS's
seeds train together in one ``jax.vmap``-ed program (as ``vicjax-train --seeds`` does), so its
seconds are those of the batch of seeds; PPO and SAC train one seed at a time.

Writes ``--out FILE.json`` (every curve: steps, seconds, success of each evaluation, per task,
method and seed; rewritten after each evaluation, so a run stopped early keeps what it reached),
the plot (``--plot``, default ``benchmarks/sample_efficiency.png``) and prints the Markdown table
of environment steps and seconds to reach each ``--target`` success (default 80% and 90%): the
median over seeds, [min, max] over the seeds that reach it, and how many do; then the last and the
best evaluation's success, pooled over seeds. ``--from`` merges runs made in
parts (one per task, method or seed range: ``--first-seed``) and draws the table and plot.

Full setting (one GPU with the Warp backend; needs brax: ``pip install -e ".[rl,warp]"``)::

    python benchmarks/sample_efficiency.py --physics warp --out benchmarks/results/sample_efficiency_gpu.json

CPU-sized check of the script (a few iterations / steps at ``T = 5``, 2 seeds, 4 trials)::

    python benchmarks/sample_efficiency.py --quick --out /tmp/sample_efficiency_quick.json
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import vicjax  # first: sets the XLA flags before JAX starts

import jax
import jax.numpy as jnp
import numpy as np

from vicjax import config as C
from vicjax.experiments import machine
from vicjax.jobs import build_job
from vicjax.mdgps import make_train, network_policy_fn
from vicjax.run import train_loop
from vicjax.rundir import write_json_atomic
from vicjax.sim import make_rl_env
from vicjax.sim.env import with_options
from vicjax.sim.rl import brax_setup
from vicjax.stats import proportion_ci

METHODS = ("mdgps", "ppo", "sac")
#: brax PPO settings of mujoco_playground's manipulation tasks (``manipulation_params.brax_ppo_config``:
#: 2048 environments, unrolls of 10, 32 minibatches of 512, 8 epochs, discount 0.97, learning rate
#: 1e-3, entropy cost 1e-2, observation normalisation, policy 4 x 32, value 5 x 256).
PPO_SETTINGS = dict(num_envs=2048, batch_size=512, num_minibatches=32, unroll_length=10, num_updates_per_batch=8,
                    discounting=0.97, learning_rate=1e-3, entropy_cost=1e-2, reward_scaling=1.0,
                    normalize_observations=True, max_grad_norm=1.0, num_evals=20)
PPO_NETWORK = dict(policy_hidden_layer_sizes=(32, 32, 32, 32), value_hidden_layer_sizes=(256, 256, 256, 256, 256))
#: brax SAC settings of mujoco_playground's (dm_control suite ``dm_control_suite_params.brax_sac_config``:
#: 128 environments, batch 512, 8 gradient updates per step, discount 0.99, learning rate 1e-3,
#: replay buffer 2^20 with 8192 prefill, observation normalisation, networks 2 x 256 (brax's default)).
SAC_SETTINGS = dict(num_envs=128, batch_size=512, grad_updates_per_step=8, discounting=0.99, learning_rate=1e-3,
                    reward_scaling=1.0, normalize_observations=True, max_replay_size=1 << 20, min_replay_size=8192,
                    num_evals=20)
#: the stored run's budgets: MDGPS twice the paper's 10 iterations; PPO a quarter of playground's 20M
#: steps (its success levels off within 2M here); SAC a tenth of playground's 5M (device time)
FULL = dict(tasks=("peg", "gear"), seeds=3, T=None, trials=100, mdgps_iterations=20, ppo_steps=5_000_000,
            sac_steps=500_000)
QUICK = dict(tasks=("peg", "gear"), seeds=2, T=5, trials=4, mdgps_iterations=2, ppo_steps=160, sac_steps=96)
QUICK_PPO = dict(num_envs=4, batch_size=4, num_minibatches=2, unroll_length=5, num_updates_per_batch=1, num_evals=3)
QUICK_SAC = dict(num_envs=4, batch_size=8, grad_updates_per_step=1, max_replay_size=256, min_replay_size=16,
                 num_evals=3)


# ------------------------------------------------------------------------------ MDGPS
def _success_anywhere(env, info) -> jax.Array:
    """``[N]`` whether each trial's part reached the success region after some control step."""
    return jnp.any(env.success(info.tip_local[:, 1:], info.tilt_deg[:, 1:]), axis=-1)


def run_mdgps(task: str, seeds: list[int], args) -> list[list[dict]]:
    """MDGPS runs of ``seeds`` (consecutive), trained together in one ``jax.vmap``-ed program as
    ``vicjax-train --seeds`` does: for each seed a curve point (steps, seconds, success) after
    each iteration. The seconds are those of the batch of seeds, which at the paper's 4 rollouts
    is latency-bound and about what one seed alone takes."""
    job = build_job(C.job_config(task=task, method="opspace", policy="nn", rollouts=4, iterations=args.mdgps_iterations,
                                 seed=seeds[0], physics=args.physics))
    env = job.env if args.T is None else with_options(job.env, T=args.T)
    conds = jax.tree.map(lambda a: a[None], env.default_condition())
    init, step = make_train(job.mdgps_config, env, conds)
    policy_fn = network_policy_fn(job.mdgps_config, env)
    cond = env.default_condition()
    eval_keys = jnp.stack([jax.random.split(jax.random.key(10_000 + s), args.trials) for s in seeds])

    def evaluate_one(params, keys):
        info = jax.vmap(lambda k: jax.tree.map(lambda a: a[0], env.rollout_info(policy_fn, params, k, 1, cond, 0.0)[1]))(keys)
        return _success_anywhere(env, info)

    evaluate = jax.jit(jax.vmap(evaluate_one))  # [S] params -> [S, trials]
    steps_per_iteration = job.mdgps_config.num_samples * env.T
    curves, clock = [[] for _ in seeds], {"train_s": 0.0, "t": time.perf_counter()}

    def after_step(i, previous, state, metrics):
        clock["train_s"] += time.perf_counter() - clock["t"]
        succ = np.asarray(evaluate(state.policy, eval_keys))
        for s, curve in enumerate(curves):
            curve.append(dict(steps=(i + 1) * steps_per_iteration, seconds=clock["train_s"],
                              successes=int(succ[s].sum()), trials=int(succ[s].size)))
        print(f"  mdgps {task} seeds {seeds}: iteration {i + 1}, {curves[0][-1]['steps']} steps, "
              f"{clock['train_s']:.1f} s, success {' '.join(f'{r:.2f}' for r in succ.mean(1))}", flush=True)
        clock["t"] = time.perf_counter()
        return state, False

    clock["t"] = time.perf_counter()
    train_loop(None, init, step, seed=seeds[0], seeds=len(seeds), iterations=args.mdgps_iterations,
               after_step=after_step)
    return curves


# ------------------------------------------------------------------------------ PPO / SAC
def _rl_env(task: str, args):
    options = {} if args.T is None else {"T": args.T}
    force, moment = args.action_scale
    return make_rl_env(task, impl=args.physics, action_scale=(force,) * 3 + (moment,) * 3, **options)


def run_brax(method: str, task: str, seed: int, args, curve: list[dict], on_point=lambda: None) -> list[dict]:
    """One PPO or SAC run: a point appended to ``curve`` at each of brax's evaluations, then
    ``on_point()`` (the script writes its results there, so a run stopped by a time limit keeps
    the evaluations it reached). Returns ``curve``."""
    brax_setup()
    env = _rl_env(task, args)

    def progress(num_steps, metrics):
        if "eval/episode_success" not in metrics:
            return
        rate = float(metrics["eval/episode_success"])
        curve.append(dict(steps=int(num_steps), seconds=float(metrics.get("training/walltime", 0.0)),
                          successes=int(round(rate * args.trials)), trials=int(args.trials)))
        print(f"  {method} {task} seed {seed}: {num_steps} steps, {curve[-1]['seconds']:.1f} s, success {rate:.2f}",
              flush=True)
        on_point()

    common = dict(episode_length=env.episode_length, num_eval_envs=args.trials, deterministic_eval=True, seed=seed,
                  progress_fn=progress)
    if method == "ppo":
        from brax.training.agents.ppo import networks as ppo_networks
        from brax.training.agents.ppo import train as ppo

        settings = {**PPO_SETTINGS, **(QUICK_PPO if args.quick else {})}
        factory = functools.partial(ppo_networks.make_ppo_networks, **PPO_NETWORK)
        ppo.train(env, num_timesteps=args.ppo_steps, network_factory=factory, **settings, **common)
    else:
        from brax.training.agents.sac import train as sac

        settings = {**SAC_SETTINGS, **(QUICK_SAC if args.quick else {})}
        sac.train(env, num_timesteps=args.sac_steps, **settings, **common)
    return curve


# ------------------------------------------------------------------------------ summary
def first_reaching(curve: list[dict], target: float) -> dict | None:
    """The first curve point whose success rate is at least ``target``, or None."""
    for p in curve:
        if p["successes"] >= target * p["trials"] - 1e-9:
            return p
    return None


def _interval(values: list[float]) -> str:
    if not values:
        return "not reached"
    v = sorted(values)
    med = float(np.median(v))
    fmt = (lambda x: f"{x:.3g}") if max(v) < 1e4 else (lambda x: f"{x:.2e}")
    return f"{fmt(med)} [{fmt(v[0])}, {fmt(v[-1])}]"


def _pooled(points: list[dict]) -> str:
    k, n = sum(q["successes"] for q in points), sum(q["trials"] for q in points)
    if not n:
        return "-"
    lo, hi = proportion_ci(k, n)
    return f"{100 * k / n:.0f}% [{100 * lo:.0f}, {100 * hi:.0f}]"


def summary_table(results: dict, targets: list[float]) -> str:
    """Markdown: per task and method, environment steps and seconds to each of ``targets``
    success (median [min, max] over the seeds that reach it, and how many do), and the success of
    the last evaluation and of the best one, pooled over seeds with a 95% Wilson interval (the
    best of a run's evaluations is an optimistic pick)."""
    head = ["task", "method", "seeds"]
    for t in targets:
        pct = f"{100 * t:.0f}%"
        head += [f"env steps to {pct} (seeds reaching)", f"seconds to {pct}"]
    head += ["final success", "best evaluation"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for task, by_method in results["curves"].items():
        for method, runs in by_method.items():
            runs = [c for c in runs if c]
            row = [task, method, str(len(runs))]
            for t in targets:
                reached = [h for h in (first_reaching(c, t) for c in runs) if h is not None]
                row += [f"{_interval([h['steps'] for h in reached])} ({len(reached)}/{len(runs)})",
                        _interval([h["seconds"] for h in reached])]
            row += [_pooled([c[-1] for c in runs]),
                    _pooled([max(c, key=lambda q: q["successes"] / q["trials"]) for c in runs])]
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _rate_at(curve: list[dict], xkey: str, x: float) -> float:
    """The success rate of ``curve``'s latest point at or before ``x`` (0 before the first)."""
    done = [p for p in curve if p[xkey] <= x]
    return done[-1]["successes"] / done[-1]["trials"] if done else 0.0


def plot(results: dict, path: Path, targets: list[float]) -> None:
    """Success rate against environment steps and wall time: the mean over seeds, the band between the
    lowest and highest seed, one row per task."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(results["curves"])
    fig, axes = plt.subplots(len(tasks), 2, figsize=(11, 3.6 * len(tasks)), squeeze=False)
    for r, task in enumerate(tasks):
        for method, runs in results["curves"][task].items():
            runs = [c for c in runs if c]
            if not runs:
                continue
            for col, xkey in enumerate(("steps", "seconds")):
                ax = axes[r, col]
                grid = np.unique(np.concatenate([[p[xkey] for p in c] for c in runs]))
                grid = grid[grid > 0] if np.any(grid > 0) else grid
                # each seed's success as a step function of x (its latest evaluation at or before x)
                ys = np.array([[_rate_at(c, xkey, x) for x in grid] for c in runs])
                line, = ax.step(grid, ys.mean(0), where="post", label=method)
                ax.fill_between(grid, ys.min(0), ys.max(0), step="post", alpha=0.2, color=line.get_color())
        for col, label in enumerate(("environment steps (control steps)", "wall time of training (s)")):
            ax = axes[r, col]
            ax.set_xscale("log")
            for t in targets:
                ax.axhline(t, color="grey", lw=0.8, ls="--")
            ax.set_ylim(-0.02, 1.02)
            ax.set_xlabel(label)
            ax.set_ylabel(f"{task}: success rate")
            ax.legend(loc="center right")
    fig.suptitle(f"MDGPS vs brax PPO / SAC ({results['machine'].get('device', '')}; mean and range over seeds)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def merge(files: list[Path]) -> dict:
    """The results of several runs of this script (``--out`` files) as one: their curves per task
    and method, in the order given (so the seeds of a later file follow an earlier one's); the
    machine is the first file's, and each file's name, machine, settings and time are in
    ``"parts"``."""
    parts = [json.loads(Path(f).read_text()) for f in files]
    results = {"machine": parts[0]["machine"], "ppo": parts[0].get("ppo"), "sac": parts[0].get("sac"), "curves": {},
               "parts": [{"file": Path(f).name, "machine": r["machine"], "settings": r["settings"],
                          "total_s": r.get("total_s")} for f, r in zip(files, parts)]}
    for r in parts:
        for task, by_method in r["curves"].items():
            for method, runs in by_method.items():
                results["curves"].setdefault(task, {}).setdefault(method, []).extend(runs)
    return results


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, help="write every curve and the settings to this JSON file (after each run)")
    p.add_argument("--plot", type=Path, default=Path(__file__).with_name("sample_efficiency.png"),
                   help="the figure (default: benchmarks/sample_efficiency.png)")
    p.add_argument("--from", dest="from_files", type=Path, nargs="+", metavar="FILE",
                   help="run nothing: merge these --out files (e.g. runs made in parts, one per task or seed range) "
                        "into --out and draw the table and plot from them")
    p.add_argument("--quick", action="store_true", help="CPU-sized check of the script: T = 5, 2 seeds, 4 trials, a few "
                                                         "iterations / steps, small PPO / SAC batches")
    p.add_argument("--tasks", help="comma-separated tasks (default: peg,gear)")
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated methods of {', '.join(METHODS)}")
    p.add_argument("--seeds", type=int, help=f"seeds per task and method (default: {FULL['seeds']})")
    p.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0): seeds first-seed, "
                                                              "first-seed + 1, ...")
    p.add_argument("--T", type=int, help="control steps per trial (default: the task's, 100)")
    p.add_argument("--trials", type=int, help=f"evaluation trials per curve point (default: {FULL['trials']})")
    p.add_argument("--mdgps-iterations", type=int,
                   help=f"MDGPS iterations (default: {FULL['mdgps_iterations']}, twice the paper's budget)")
    p.add_argument("--ppo-steps", type=int, help=f"PPO environment steps (default: {FULL['ppo_steps']:.0e})")
    p.add_argument("--sac-steps", type=int, help=f"SAC environment steps (default: {FULL['sac_steps']:.0e})")
    p.add_argument("--physics", default="jax", choices=C.PHYSICS, help="the physics of every method (default: jax, "
                                                                       "MJX's bit-reproducible backend)")
    p.add_argument("--action-scale", type=float, nargs=2, default=(10.0, 1.0), metavar=("FORCE", "MOMENT"),
                   help="PPO / SAC act in [-1, 1]: the wrench they command is this times the action (N, N m; "
                        "default 10 1)")
    p.add_argument("--target", type=float, nargs="+", default=[0.8, 0.9],
                   help="the success rates of the table (default 0.8 0.9)")
    args = p.parse_args(argv)
    if not all(0 < t <= 1 for t in args.target):
        p.error(f"--target must be in (0, 1], got {args.target}")
    if args.from_files:
        missing = [str(f) for f in args.from_files if not f.is_file()]
        if missing:
            p.error(f"--from: no such file(s): {', '.join(missing)}")
        try:
            results = merge(args.from_files)
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            p.error(f"--from: not the output of this script ({type(e).__name__}: {e})")
        return _finish(results, args)
    base = QUICK if args.quick else FULL
    for k, v in base.items():
        if getattr(args, k, None) is None:
            setattr(args, k, v)
    if isinstance(args.tasks, str):
        args.tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    bad = [m for m in methods if m not in METHODS]
    if bad:
        p.error(f"unknown method(s) {bad}; known: {', '.join(METHODS)}")
    if args.seeds < 1 or args.first_seed < 0:
        p.error(f"--seeds must be >= 1 and --first-seed >= 0, got {args.seeds} and {args.first_seed}")

    dev = jax.devices()[0]
    results = {"machine": {**machine(), "device": f"{dev.platform}: {dev.device_kind}"},
               "settings": {k: (list(v) if isinstance(v, tuple) else v) for k, v in vars(args).items()
                            if k not in ("out", "plot", "from_files")},
               "ppo": {**PPO_SETTINGS, **(QUICK_PPO if args.quick else {}), "network": PPO_NETWORK},
               "sac": {**SAC_SETTINGS, **(QUICK_SAC if args.quick else {})},
               "curves": {}}
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    t0 = time.perf_counter()
    for task in args.tasks:
        results["curves"][task] = {}
        for method in methods:
            runs = results["curves"][task][method] = []
            if method == "mdgps":
                runs.extend(run_mdgps(task, seeds, args))
                _write(results, args.out)
                continue
            for seed in seeds:
                runs.append([])
                run_brax(method, task, seed, args, runs[-1], on_point=lambda: _write(results, args.out))
    results["total_s"] = time.perf_counter() - t0
    return _finish(results, args)


def _write(results: dict, out: Path | None) -> None:
    """Write ``results`` to ``out`` (atomically, keys in their order: tasks and methods as run)."""
    if out:
        out.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out, results, sort_keys=False)


def _finish(results: dict, args) -> int:
    """Add the table to ``results``, write them and the plot, print the table."""
    table = summary_table(results, args.target)
    results["table_md"] = table
    _write(results, args.out)
    plot(results, args.plot, args.target)
    print(table)
    print(f"\nplot: {args.plot}" + (f"; curves: {args.out}" if args.out else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
