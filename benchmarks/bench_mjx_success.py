"""Success rates of the scripted strategies under trial randomisation, with Wilson intervals.

For every task, ``--trials`` rollouts (T = 100 control steps, 5 s) of

- ``force``: the task's scripted press-and-search strategy in an ``opspace`` env
  (:func:`vicjax.sim.scripted.task_strategy`, the strategy ``--search twist`` trains on;
  ``peg``'s is a spiral, not :func:`vicjax.sim.scripted.spiral_search`, whose 0.2 mm
  "inserted" threshold stops the search of a part still on the face), mean action;
- ``kinematic``: the kinematics-only baseline of a ``joint_pd`` env (``peg``:
  :func:`vicjax.sim.scripted.kinematic_baseline`; the others:
  :func:`vicjax.sim.scripted.waypoint_baseline`),

under three randomisation settings (traced :class:`vicjax.sim.Variation` scales, so one
compile per task and controller): ``nominal`` (none), ``default-fixed-angle`` (the task's
default goal / grasp / joint / F/T randomisation, work-piece hinges at their nominal
angles), ``default`` (also the hinges' start angles, ``U(+-45 deg)`` for the
square shaft, ``U(+-9 deg)`` = any tooth phase for the mating gear). Success is the
environment's rule (``Samples.success``). Each rate comes with its 95% Wilson score
interval.

    python benchmarks/bench_mjx_success.py --quick --out /tmp/s.json     # CPU: 4 trials
    python benchmarks/bench_mjx_success.py --trials 64 --out succ.json   # GPU

``--variants JSON``: a paired sweep of the task strategy's parameters instead (the tasks
of :data:`vicjax.sim.scripted.STRATEGY`: ``peg``, ``gear``, ``square``, ``mesh``; the strategy
``search="twist"`` runs, :func:`vicjax.sim.scripted.task_strategy`, ``default`` randomisation): a JSON
list of keyword overrides of :func:`vicjax.sim.scripted.task_strategy` (SI units; a key
ending in ``_deg`` is given in degrees, e.g. ``yaw_amp_deg``), every variant on the same
trials (one compiled program, the strategy's parameters are its argument), each reported
with the trials it gained and lost against the first variant:

    python benchmarks/bench_mjx_success.py --tasks square --trials 64 --seed 1 \
        --variants '[{}, {"yaw_rate_deg": 40, "yaw_amp_deg": 60}]'

Device-agnostic (``jax.devices()[0]``). Defaults: 8 trials per setting on the CPU, 256 on
a GPU; ``--quick``: 4 trials, ``square`` and ``mesh``, the ``force`` strategy only.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import math
import os
import time
from pathlib import Path

import vicjax  # noqa: F401  (XLA flags before jax starts)

import jax
import jax.numpy as jnp
import numpy as np

from vicjax.sim import load_task, scripted
from vicjax.sim.env import make_env

TASK_NAMES = ("peg", "gear", "square", "mesh")


def wilson(k: int, n: int, z: float = 1.959963985) -> tuple[float, float]:
    """95% Wilson score interval ``(lo, hi)`` of a binomial rate ``k / n``."""
    if n <= 0:
        raise ValueError("n must be positive")
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def strategy(task, kind: str):
    """``(env, policy_fn, params)`` of the ``force`` or ``kinematic`` strategy for ``task``."""
    name = task.spec.name
    if kind == "force":
        env = scripted.strategy_env(make_env(task, control="opspace", T=100, protocol="unknown-angle"))
        pol, p = scripted.task_strategy(env)
    else:
        env = make_env(task, control="joint_pd", T=100, protocol="unknown-angle")
        pol, p = scripted.kinematic_baseline(env) if name == "peg" else scripted.waypoint_baseline(env)
    return env, pol, p


def settings(env) -> dict:
    nom, dflt = env.nominal_variation(), env.default_variation()
    out = {"nominal": nom, "default-fixed-angle": dflt._replace(work_angle_deg=jnp.float32(0.0)), "default": dflt}
    if not env.task.work_qpos_adr:  # no work-piece hinge: the two default settings are the same
        del out["default-fixed-angle"]
    return out


def write_json(path, dev, seed: int, rows: list, **extra) -> None:
    """Write the run's rows with the device, JAX version and seed to ``path``."""
    Path(path).write_text(json.dumps(dict(device=str(dev.device_kind), jax=jax.__version__, seed=seed, rows=rows, **extra),
                                     indent=1))
    print("wrote", path)


def variant_kwargs(over: dict) -> dict:
    """``task_strategy`` keywords of one ``--variants`` entry (``*_deg`` keys to radians)."""
    if not isinstance(over, dict):
        raise SystemExit(f"--variants: every entry must be a JSON object of task_strategy keywords, got {over!r}")
    out = {}
    for k, v in over.items():
        if k.endswith("_deg"):
            out[k[:-4]] = math.radians(float(v))
        else:
            out[k] = v
    return out


def run_variants(tasks, variants, n: int, seed: int):
    """Rows of the paired sweep (see the module docstring)."""
    rows = []
    for name in tasks:
        if name not in scripted.STRATEGY:
            raise SystemExit(f"--variants applies to the tasks with a search strategy {sorted(scripted.STRATEGY)}, "
                             f"not {name!r}")
        env = scripted.strategy_env(make_env(load_task(name), control="opspace", T=100, protocol="unknown-angle"))
        pol = scripted.make_twist_policy(env.dt_control)  # task_strategy's, as the "force" rows
        cond, var = env.default_condition(), env.default_variation()
        fn = jax.jit(lambda p, k, env=env, pol=pol, cond=cond, var=var: env.rollout_info(pol, p, k, n, cond, 0.0, var)[0].success)
        key = jax.random.key(seed)
        first = None
        for over in variants:
            try:
                _, p = scripted.task_strategy(env, **variant_kwargs(over))
            except TypeError as e:
                raise SystemExit(f"--variants: {over} is not a set of task_strategy keywords ({e})") from None
            t0 = time.perf_counter()
            ok = np.asarray(jax.block_until_ready(fn(p, key)))
            first = ok if first is None else first
            k = int(ok.sum())
            lo, hi = wilson(k, n)
            row = dict(task=name, variant=over, trials=n, successes=k, rate=k / n, wilson_lo=lo, wilson_hi=hi,
                       gained=int((ok & ~first).sum()), lost=int((~ok & first).sum()), seconds=time.perf_counter() - t0)
            rows.append(row)
            print(f"{name:6s} {json.dumps(over):60s} {k:3d}/{n:<3d} [{lo:.2f}, {hi:.2f}]  +{row['gained']} -{row['lost']} "
                  f"vs the first  ({row['seconds']:.0f} s incl. compile)", flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default=None, help="comma-separated task names")
    ap.add_argument("--kinds", default=None, help="force,kinematic")
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=str, default=None)
    ap.add_argument("--variants", type=str, default=None,
                    help="JSON list of task_strategy overrides: a paired sweep (module docstring)")
    args = ap.parse_args(argv)
    dev = jax.devices()[0]
    gpu = dev.platform != "cpu"
    n = args.trials or (4 if args.quick else (256 if gpu else 8))
    tasks = args.tasks.split(",") if args.tasks else (["square", "mesh"] if args.quick else list(TASK_NAMES))
    if args.variants is not None:
        try:
            variants = json.loads(args.variants)
        except json.JSONDecodeError as e:
            raise SystemExit(f"--variants is not valid JSON: {e}") from None
        if not isinstance(variants, list) or not variants:
            raise SystemExit("--variants must be a non-empty JSON list of objects")
        rows = run_variants(tasks if args.tasks else ["square", "mesh"], variants, n, args.seed)
        if args.out:
            write_json(args.out, dev, args.seed, rows)
        return rows
    kinds = args.kinds.split(",") if args.kinds else (["force"] if args.quick else ["force", "kinematic"])

    # compile every (task, strategy) program first, concurrently (XLA compiles outside the GIL)
    progs = {}
    for name in tasks:
        task = load_task(name)
        for kind in kinds:
            env, pol, p = strategy(task, kind)
            cond = env.default_condition()
            fn = jax.jit(lambda k, v, env=env, pol=pol, p=p, cond=cond: env.rollout_info(pol, p, k, n, cond, 0.0, v))
            progs[name, kind] = (env, fn)
    t0 = time.perf_counter()
    workers = max(1, min((os.cpu_count() or 1) - 2, len(progs)))
    with cf.ThreadPoolExecutor(max_workers=workers) as pool:
        futs = {k: pool.submit(lambda env=env, fn=fn: fn.lower(jax.random.key(0), env.default_variation()).compile())
                for k, (env, fn) in progs.items()}
        exes = {k: f.result() for k, f in futs.items()}
    print(f"compiled {len(exes)} rollout programs in {time.perf_counter() - t0:.0f} s ({workers} threads)", flush=True)

    rows = []
    for (name, kind), (env, _) in progs.items():
        exe = exes[name, kind]
        t0 = time.perf_counter()
        for i, (sname, var) in enumerate(settings(env).items()):
            key = jax.random.fold_in(jax.random.key(args.seed), i)
            s, info = jax.block_until_ready(exe(key, var))
            ok = np.asarray(s.success)
            k = int(ok.sum())
            lo, hi = wilson(k, n)
            depth = -np.asarray(info.tip_local)[:, -1, 2]
            row = dict(task=name, strategy=kind, setting=sname, trials=n, successes=k, rate=k / n,
                       wilson_lo=lo, wilson_hi=hi, depth_mm_median=1e3 * float(np.median(depth)),
                       finite=bool(np.all(np.isfinite(np.asarray(s.x)))))
            if env.task.work_qpos_adr:  # where the work piece's hinge ended (deg off nominal)
                fin = np.degrees(np.asarray(info.final_qpos)[:, list(env.task.work_qpos_adr)])
                row["work_angle_final_deg_absmax"] = float(np.abs(fin).max())
            rows.append(row)
            print(f"{name:6s} {kind:9s} {sname:19s} {k:3d}/{n:<3d} = {k / n:.2f}  [{lo:.2f}, {hi:.2f}]  "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    lines = ["| task | strategy | randomisation | successes / trials | rate | 95% Wilson interval |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['task']} | {r['strategy']} | {r['setting']} | {r['successes']} / {r['trials']} | "
                     f"{r['rate']:.2f} | [{r['wilson_lo']:.2f}, {r['wilson_hi']:.2f}] |")
    table = "\n".join(lines)
    print()
    print(f"device: {dev.device_kind}; seed {args.seed}")
    print(table)
    if args.out:
        write_json(args.out, dev, args.seed, rows, table=table)
    return rows


if __name__ == "__main__":
    main()
